"""Linear coupled solve through PETSc KSP.

The default solver depends on the size: MUMPS LU (fine for the non-symmetric
coupled matrix) below :data:`ITERATIVE_FROM` dofs, GMRES with algebraic
multigrid above, where LU's fill costs twice the memory and scales poorly
over ranks; a multigrid solve that does not converge is done again by LU.
"""

from __future__ import annotations

import functools
import os
import sys
import warnings
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from petsc4py import PETSc

from . import _command_line
from . import _dolfinx as dfx
from .assembly import CoupledOperator
from .bcs import (
    Dirichlet,
    Load,
    external_force,
    out_of_balance,
    pd_against_rollers,
    reactions,
    resolve_dirichlet,
)
from .errors import ConvergenceError, PdcoupleError, PdcoupleWarning, on_every_rank

if TYPE_CHECKING:
    from .model import CoupledModel

DEFAULT_PREFIX = "pdcouple_"
KSP_DEFAULTS = {"ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": "mumps"}
# GMRES (the matrix is not symmetric), for any preconditioner other than a factorisation
ITERATIVE_KSP = {"ksp_type": "gmres", "ksp_rtol": 1e-12, "ksp_max_it": 400, "ksp_gmres_restart": 100}
# ... with smoothed-aggregation multigrid on the rigid-body modes
ITERATIVE_DEFAULTS = {
    **ITERATIVE_KSP,
    "pc_type": "gamg",
    "pc_gamg_threshold": 0.02,
    "mg_levels_ksp_type": "chebyshev",
    "mg_levels_pc_type": "jacobi",
}
SOLVERS = {"lu": KSP_DEFAULTS, "iterative": ITERATIVE_DEFAULTS}
# Global dofs from which solver="auto" takes the iterative solver (bench/README.md "Two ranks", 1 rank,
# mesh read to solution: at 181,000 dofs MUMPS is 11 % faster and at 322,000 4 %, in twice the memory;
# at a million both take 20 s, GMRES + GAMG in 0.4 of the memory and 1.4 times faster on two ranks).
ITERATIVE_FROM = 500_000
FACTOR_KEYS = ("pc_factor_", "mat_mumps_", "mat_superlu")  # options that only a factorisation reads
# preconditioners that solve exactly (preonly is right around them); ILU and ICC are incomplete: GMRES
FACTORISATIONS = ("lu",)
# refused: the matrix is never symmetric (the coupling, and the Dirichlet rows are replaced by identity
# rows with their columns kept), so a Cholesky factor solved another system and preonly reported success
NOT_SYMMETRIC = ("cholesky",)
# PETSc's own incomplete factorisations take a sequential matrix only: on more ranks they failed
# inside the solve with "error code 92" (fresh user); their parallel forms are other pc_types
SERIAL_ONLY = ("ilu", "icc")
# the backward error |b - A x| / (|A| |x| + |b|) (infinity norms) above which a preonly solve is refused
# as not a solve: MUMPS' LU leaves round-off, an ILU or Jacobi application under preonly 0.1 to 0.3
PREONLY_RESIDUAL = 1e-8


def ksp_reason(reason: int) -> str:
    """PETSc's name of a KSP converged reason (-5: DIVERGED_BREAKDOWN)."""
    names = {v: k for k, v in vars(PETSc.KSP.ConvergedReason).items() if isinstance(v, int) and k.isupper()}
    return names.get(int(reason), "unknown")


def user_options(prefix: str, options: dict | None) -> dict:
    """The options the user set for solvers under `prefix`: the command line's, then the dict's."""
    db = PETSc.Options().getAll()
    chosen = {k[len(prefix) :]: v for k, v in db.items() if k.startswith(prefix)}
    chosen.update({k: str(v) for k, v in (options or {}).items()})
    return chosen


def same_options(comm, prefix: str, options: dict | None) -> dict:
    """:func:`user_options`, checked to be the same on every rank (collective).

    The options choose collective set-ups (a low-rank LU or a multigrid): a
    per-rank dict that differs would leave the ranks in different calls, and
    mpirun would hang. Raises on every rank, naming the options that differ.
    """
    chosen = user_options(prefix, options)
    if comm.size > 1:
        everyone = comm.allgather(chosen)
        keys = sorted({k for o in everyone for k in o if any(other.get(k) != o[k] for other in everyone)})
        if keys:
            given = "; ".join(
                f"{prefix}{k}: " + ", ".join(f"rank {r} {o.get(k)!r}" for r, o in enumerate(everyone))
                for k in keys
            )
            raise PdcoupleError(f"PETSc options differ between ranks ({given})")
    return chosen


def ksp_defaults(prefix: str, options: dict | None, ranks: int = 1) -> dict:
    """KSP defaults when the user's options choose the preconditioner (``pc_type``) themselves.

    A preconditioner that is not a factorisation needs a Krylov method around it: with
    ``preonly`` a multigrid ``pc_type`` alone would apply one cycle and report success.
    On more than one rank (`ranks`) PETSc's own ILU and ICC are refused, naming their
    parallel forms.
    """
    chosen = user_options(prefix, options)
    pc = str(chosen.get("pc_type", "lu")).strip()
    if ranks > 1 and pc in SERIAL_ONLY and "pc_factor_mat_solver_type" not in chosen:
        raise PdcoupleError(
            f"PETSc option {prefix}pc_type = {pc!r} works on one rank only (PETSc's own {pc.upper()} "
            f"takes a sequential matrix), and this run has {ranks}: use {prefix}pc_type bjacobi "
            f"({pc.upper()} in each rank's block: {prefix}sub_pc_type {pc}) or asm, or run on one rank"
        )
    if pc in NOT_SYMMETRIC:  # the same options on every rank (same_options): raised on every rank
        raise PdcoupleError(
            f"PETSc option {prefix}pc_type = {pc!r}: the matrix is not symmetric (a PD-FEM bond writes "
            "its PD row only, and the Dirichlet rows are identity rows), so a symmetric factorisation "
            "solves another system; use pc_type lu"
        )
    if pc not in FACTORISATIONS:  # a user's ksp_type replaces GMRES; never MUMPS as an ILU's solver
        return dict(ITERATIVE_KSP)  # type (pc_type ilu with ksp_type gmres refused it, review)
    return dict(KSP_DEFAULTS)


def check_prefix(prefix) -> None:
    """Refuse an options prefix that is empty (the house rule: solvers read their own options only),
    not a string, or that PETSc would not take (a leading '-', white space)."""
    if not (isinstance(prefix, str) and prefix and prefix[0] != "-" and not any(c.isspace() for c in prefix)):
        raise PdcoupleError(
            f"parameter prefix = {prefix!r}: PETSc options need a non-empty prefix without a leading "
            "'-' or white space, e.g. 'pdcouple_'"
        )


class Options:
    """Apply options under a prefix: defaults unless already set (command line wins),
    user values always. :meth:`restore` removes what was set here, so the next
    solver sees only the command line again (a default left behind would look
    like the user's choice).

    PETSc reads some options only when a solver is set up, not at ``setFromOptions``:
    a MUMPS factor's ``mat_mumps_*`` when the first factorisation is made, a
    multigrid's ``mg_levels_*`` when its levels are built. Solvers therefore hold
    on to their Options and put them back for every solve (``with options:``)."""

    def __init__(self, prefix: str, user: dict | None, defaults: dict):
        check_prefix(prefix)
        self.prefix, self.db = prefix, PETSc.Options()
        user = user or {}
        self._given, self._read = set(user), set()  # the user's keys, and those PETSc has read
        self._warned = False
        # what is set (the command line's): read with getAll, which does not count as PETSc reading
        # them (hasName and getString do: a misspelt dict key also on the command line went unnamed)
        present = self.db.getAll()
        # defaults the command line has not set, then the user's values (which win over both)
        self.values = {k: v for k, v in defaults.items() if prefix + k not in present and k not in user}
        self.values.update(user)
        # command-line values that the user's override while applied, put back by restore()
        self._command_line = {k: present[prefix + k] for k in user if prefix + k in present}
        self.apply()

    def apply(self) -> None:
        for key, value in self.values.items():
            self.db.setValue(self.prefix + key, value)

    def restore(self) -> None:
        self._read |= {k for k in self._given - self._read if _petsc_used(self.prefix + k)}
        for key in self.values:
            self.db.delValue(self.prefix + key)
        for key, value in self._command_line.items():
            self.db.setValue(self.prefix + key, value)

    def unused(self) -> list[str]:
        """The user's options that no solver has read so far (misspelt, or for a solver not used);
        [] where PETSc cannot be asked."""
        return [] if _options_used_function() is None else sorted(self._given - self._read)

    def warn_unused(self, comm) -> None:
        """Once, after the first solve: a warning on rank 0 naming the user's options no solver read
        (the dict's; the command line's are named when the program ends, ``_command_line.watch``)."""
        if self._warned:
            return
        self._warned = True
        _command_line.watch(self.prefix, self._given, comm.rank == 0)
        given = sorted(self._command_line.items())
        replaced = [(k, v) for k, v in given if not _same_value(self.values[k], v)]
        if replaced and comm.rank == 0:  # a cluster job's command line could not tune them (fresh user)
            shown = [(f"-{self.prefix}{k}" + ("" if v is None else f" {v}"), k) for k, v in replaced]
            listed = ", ".join(f"{option} (kept: {self.values[k]})" for option, k in shown)
            warnings.warn(
                f"PETSc options on the command line that the script's petsc_options replace: {listed}; "
                "petsc_options win over the command line, which sets what they leave out",
                PdcoupleWarning,
                stacklevel=4,
            )
        unused = ", ".join(self.prefix + k for k in self.unused())
        if unused and comm.rank == 0:
            warnings.warn(
                f"PETSc options given but not read by the solver: {unused} "
                "(misspelt, or for a solver this problem does not use); they change nothing",
                PdcoupleWarning,
                stacklevel=4,
            )

    def __enter__(self) -> Options:
        self.apply()
        return self

    def __exit__(self, *exc) -> None:
        self.restore()


def refused_options(prefix: str, given: dict, err: PETSc.Error) -> PdcoupleError:
    """The error for options PETSc refused at set-up (a bad value): which of the user's options
    (`given`, read before the defaults were applied), not only an error code."""
    listed = ", ".join(f"{prefix}{k}={v}" for k, v in sorted(given.items())) or "(none given)"
    return PdcoupleError(
        f"PETSc refused the solver options ({listed}): {err}; PETSc's message above names the value "
        "(an unknown type, a number that does not parse)"
    )


def _same_value(a, b) -> bool:
    """Whether two option values mean the same: 1e-8 and 1e-08, a flag (None) and True or ""."""

    def parsed(v):
        text = "" if v is None else str(v).strip()
        if text.lower() in ("", "true", "yes", "on"):  # only the booleans' case: a file name keeps its
            return True
        if text.lower() in ("false", "no", "off"):
            return False
        try:
            return float(text)
        except ValueError:
            return text

    return parsed(a) == parsed(b)


@functools.lru_cache(maxsize=1)
def _options_used_function():
    """libpetsc's PetscOptionsUsed through ctypes (petsc4py 3.18 does not offer it), or None."""
    import ctypes
    import ctypes.util

    import petsc4py

    names = [
        os.path.join(petsc4py.get_config().get("PETSC_DIR", ""), "lib", n)
        for n in ("libpetsc_real.so", "libpetsc.so")
    ]
    names += [
        "libpetsc_real.so.3.18",
        ctypes.util.find_library("petsc_real"),
        ctypes.util.find_library("petsc"),
    ]
    for name in filter(None, names):
        try:
            f = ctypes.CDLL(name).PetscOptionsUsed
        except (OSError, AttributeError):
            continue
        f.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.POINTER(ctypes.c_int)]
        f.restype = ctypes.c_int
        return f
    return None


def _petsc_used(name: str) -> bool | None:
    """Whether PETSc has read option `name` (without '-') in the global database; None if unknown."""
    import ctypes

    f = _options_used_function()
    if f is None:
        return None
    flag = ctypes.c_int(0)
    if f(None, name.lstrip("-").encode(), ctypes.byref(flag)) != 0:
        return None
    return bool(flag.value)


def make_ksp(
    comm, A: PETSc.Mat, prefix: str, options: dict | None, defaults: dict = KSP_DEFAULTS
) -> tuple[PETSc.KSP, Options]:
    """A KSP configured under `prefix`, and its Options (to apply again around its solves)."""
    ksp = PETSc.KSP().create(comm)
    ksp.setOptionsPrefix(prefix)
    given = user_options(prefix, options)  # before the defaults join them in the database
    opts = Options(prefix, options, defaults)
    try:
        ksp.setOperators(A)
        ksp.setFromOptions()
    except BaseException as err:  # a bad value (unknown ksp_type, say): nothing left behind
        ksp.destroy()
        if isinstance(err, PETSc.Error):  # "error code 86" alone did not say which option
            raise refused_options(prefix, given, err) from err
        raise
    finally:  # the database as it was: a value left behind would look like the command line's
        opts.restore()
    return ksp, opts


def rigid_body_modes(model, A: PETSc.Mat) -> PETSc.NullSpace:
    """The three in-plane rigid-body modes as `A`'s near-nullspace, orthonormalised.

    Unused by LU; algebraic multigrid (``pc_type gamg``) builds its coarse spaces
    from them, which is what makes it converge on elasticity. The caller owns
    the returned object.
    """
    n = model.nodes.n_owned
    x = model.nodes.x[:n, :2]
    x = x - model.comm.allreduce(x.sum(axis=0)) / max(model.comm.allreduce(n), 1)
    modes = np.zeros((3, 2 * n))
    modes[0, 0::2] = 1.0
    modes[1, 1::2] = 1.0
    modes[2, 0::2], modes[2, 1::2] = -x[:, 1], x[:, 0]
    vecs = []
    for mode in modes:
        v = A.createVecLeft()
        v.getArray()[:] = mode
        for w in vecs:  # modified Gram-Schmidt
            v.axpy(-v.dot(w), w)
        v.normalize()
        vecs.append(v)
    space = PETSc.NullSpace().create(vectors=vecs, comm=model.comm)
    for v in vecs:
        v.destroy()
    return space


def release_dropped(problem, name: str) -> None:
    """What a problem dropped without ``destroy()`` says (its ``__del__``; rank 0).

    Its solver's Python contexts refer back to its PETSc objects, so they are never freed (a fresh
    user's loop of 16 cases grew from 212 to 911 MB, silently). They are not destroyed here: what a
    caller took from the problem (``system()``'s A, ``u.vector``, a copy's solver) would go with
    them, and its next use crashed the process (review); under MPI a destroy must also come at the
    same point on every rank, which garbage collection does not give. So a warning names the leak.
    """
    if problem.__dict__.get("_destroyed", True) or sys.is_finalizing() or PETSc.Sys.isFinalized():
        return
    comm = problem.__dict__.get("comm") or problem.model.comm
    try:
        if comm.rank == 0:
            warnings.warn(
                f"a {name} was dropped without destroy(): its PETSc objects (matrix, solver, vectors) "
                "stay allocated until the program ends; use a with block, or call destroy()",
                PdcoupleWarning,
                stacklevel=2,
            )
    except Exception:  # noqa: BLE001, S110 - nothing may escape a finaliser
        pass


class LinearProblem:
    """K u = f for a coupled model with Dirichlet conditions and loads.

    Args:
        model: the :class:`~pdcouple.model.CoupledModel`.
        bcs: Dirichlet conditions.
        loads: tractions, body forces, nodal forces.
        petsc_options: KSP/PC options (without the prefix); a ``ksp_type`` or
            ``pc_type`` here or on the command line chooses the solver itself
            (a ``pc_type`` that is not a factorisation gets GMRES around it).
        prefix: PETSc options prefix.
        solver: ``"lu"`` (MUMPS), ``"iterative"`` (GMRES + GAMG, to relative
            residual 1e-12) or ``"auto"``: LU if the options only set factorisation
            options (``pc_factor_*``, ``mat_mumps_*``), else iterative from
            :data:`ITERATIVE_FROM` global dofs and LU below; an iterative solve
            chosen so that does not converge is done again by LU.

    Attributes:
        solver: the solver of the next solve (``"lu"``, ``"iterative"``, or
            ``"options"`` when the PETSc options chose it); ``"lu"`` after a fallback.
        fallbacks: iterative solves that did not converge and were redone by LU.
    """

    def __init__(
        self,
        model: CoupledModel,
        bcs: Sequence[Dirichlet],
        loads: Sequence[Load] = (),
        *,
        petsc_options: dict | None = None,
        prefix: str = DEFAULT_PREFIX,
        solver: str = "auto",
    ):
        check_prefix(prefix)
        if solver not in ("auto", *SOLVERS):
            raise PdcoupleError(f"parameter solver = {solver!r} is not one of 'auto', 'lu', 'iterative'")
        self._destroyed = False
        self.model = model
        dfx.collect_garbage(model.comm)  # what petsc4py queued of objects Python dropped (collective)
        try:
            self._build(bcs, loads, petsc_options, prefix, solver)
            note = pd_against_rollers(model, self.constraints)
        except BaseException as err:  # refused input: the PETSc objects made so far go too
            if on_every_rank(err):
                self.destroy()
            raise
        if note and model.comm.rank == 0:  # after the last collective call (see DamageProblem)
            warnings.warn(note, PdcoupleWarning, stacklevel=2)

    def _build(self, bcs, loads, petsc_options, prefix: str, solver: str) -> None:
        model = self.model
        self.constraints = resolve_dirichlet(model, bcs)
        self.operator = CoupledOperator(model, self.constraints.dofs)
        self._near_null = rigid_body_modes(model, self.operator.A)
        self.operator.A.setNearNullSpace(self._near_null)
        self.f_ext = external_force(model, loads)
        self._prefix, self._petsc_options = prefix, petsc_options
        self.solver = self._choose(solver, same_options(model.comm, prefix, petsc_options))
        self._may_fall_back = solver == "auto" and self.solver == "iterative"
        self.fallbacks = 0
        if self.solver in SOLVERS:
            defaults = SOLVERS[self.solver]
        else:
            defaults = ksp_defaults(prefix, petsc_options, model.comm.size)
        self.ksp, self._options = make_ksp(model.comm, self.operator.A, prefix, petsc_options, defaults)
        self.u = dfx.Function(model.V)
        self.u.name = "displacement"
        self._residual = None

    def _choose(self, solver: str, chosen: dict) -> str:
        if "ksp_type" in chosen or "pc_type" in chosen:
            return "options"
        if solver != "auto":
            return solver
        if any(k.startswith(FACTOR_KEYS) for k in chosen):
            return "lu"
        return "iterative" if self.operator.A.getSize()[0] >= ITERATIVE_FROM else "lu"

    def _alive(self, what: str) -> None:
        # the PETSc objects are gone: using them would crash the process, not raise
        if self._destroyed:
            raise PdcoupleError(f"LinearProblem.{what}: the problem was destroyed (destroy() was called)")

    def system(self) -> tuple[PETSc.Mat, PETSc.Vec]:
        """The system A u = b that :meth:`solve` solves (collective), assembled.

        A holds the element stiffness in the FEM rows, the bond stiffness in the PD rows
        and identity rows at the Dirichlet dofs (their columns kept: A is not symmetric);
        b the loads, with the Dirichlet values at those dofs. Row ``2 n + c`` is component c
        of node n, numbered as ``model.nodes`` (owned nodes first, at ``model.nodes.x``;
        ``model.nodes.global_index`` across ranks). A belongs to the problem (it goes with
        :meth:`destroy`); b is the caller's to destroy. On one rank, as scipy::

            A, b = problem.system()
            indptr, indices, values = A.getValuesCSR()
            K = scipy.sparse.csr_matrix((values, indices, indptr), shape=A.getSize())

        Returns:
            (A, b), both distributed by rows as the problem's PETSc objects.
        """
        self._alive("system")
        A = self.operator.jacobian()
        b = self.f_ext.copy()
        b.getArray()[self.constraints.dofs] = self.constraints.values
        return A, b

    def solve(self) -> dfx.Function:
        """Solve K u = f with the Dirichlet values (collective); returns the displacement ``u``.

        Raises:
            ConvergenceError: the KSP did not converge (after the LU fallback of ``solver="auto"``).
        """
        self._alive("solve")
        A, b = self.system()
        x = dfx.function_vector(self.u)
        try:
            reason = self._solve(A, b, x)
            if reason < 0 and self._may_fall_back:
                # GMRES stalled: the LU answer is exact, at LU's price in time and memory.
                self.fallbacks += 1
                self.ksp.destroy()
                self.solver, self._may_fall_back = "lu", False
                self.ksp, self._options = make_ksp(
                    self.model.comm, A, self._prefix, self._petsc_options, KSP_DEFAULTS
                )
                reason = self._solve(A, b, x)
        finally:
            b.destroy()
        if reason < 0:
            raise ConvergenceError(
                f"linear solve failed ({self.solver}): KSP converged reason {reason} ({ksp_reason(reason)})"
            )
        dfx.scatter_forward(self.u)
        self._residual = None
        self._options.warn_unused(self.model.comm)
        return self.u

    def _solve(self, A: PETSc.Mat, b: PETSc.Vec, x: PETSc.Vec) -> int:
        self.ksp.setOperators(A)
        try:
            with self._options:  # the factorisation (or multigrid set-up) reads its options now
                self.ksp.solve(b, x)
        except PETSc.Error as err:  # error 92 of an ILU on 2 ranks said nothing of the options
            given = user_options(self._prefix, self._petsc_options)
            raise refused_options(self._prefix, given, err) from err
        reason = self.ksp.getConvergedReason()
        if reason > 0 and self.ksp.getType() == "preonly":
            self._check_exact(A, b, x)
        return reason

    def _check_exact(self, A: PETSc.Mat, b: PETSc.Vec, x: PETSc.Vec) -> None:
        """A preonly solve has no convergence test: its residual must be round-off (collective)."""
        r, inf = b.duplicate(), PETSc.NormType.INFINITY
        try:
            A.mult(x, r)
            r.aypx(-1.0, b)
            # the normwise backward error: round-off of an exact solve, whatever the scales of A and b
            # (|b| alone can be tiny against the terms of A x that cancel in it)
            scale = A.norm(inf) * x.norm(inf) + b.norm(inf)
            ratio = r.norm(inf) / max(scale, 1e-300)
        finally:
            r.destroy()
        if not ratio <= PREONLY_RESIDUAL:  # NaN too
            pc = self.ksp.getPC().getType()
            raise ConvergenceError(
                f"linear solve by ksp_type preonly with pc_type {pc!r} left a backward error |b - A x| / "
                f"(|A| |x| + |b|) of {ratio:.3g}: that preconditioner does not solve the system exactly; "
                "use pc_type lu, or a Krylov ksp_type around it"
            )

    def residual(self) -> np.ndarray:
        """Internal minus external force at the owned dofs of the current solution."""
        if self._residual is None:
            self._alive("residual")
            r = self.f_ext.duplicate()
            self.operator.internal_force(dfx.function_vector(self.u), r)
            self._residual = r.getArray() - self.f_ext.getArray(readonly=True)
            r.destroy()
        return self._residual

    def reactions(self) -> dict[str, list[float]]:
        """Total reaction (Fx, Fy) of every Dirichlet condition."""
        return reactions(self.constraints, self.residual(), self.model.comm)

    def out_of_balance(self) -> dict:
        """Sum of all internal forces against loads and reactions.

        See :func:`pdcouple.bcs.out_of_balance`.
        """
        self._alive("out_of_balance")
        return out_of_balance(
            self.constraints, self.residual(), self.f_ext.getArray(readonly=True), self.model.comm
        )

    def applied_load(self) -> np.ndarray:
        """The total load (Fx, Fy) of the loads at load factor 1 (collective)."""
        self._alive("applied_load")
        F = self.f_ext.getArray(readonly=True).reshape(-1, 2).sum(axis=0)
        return np.asarray(self.model.comm.allreduce(F))

    def destroy(self) -> None:
        """Destroy the PETSc objects (collective; again: nothing); ``u``'s values stay readable."""
        if self._destroyed:
            return
        self._destroyed = True
        for name in ("ksp", "operator", "_near_null", "f_ext"):
            obj = getattr(self, name, None)
            if obj is not None:
                obj.destroy()
        if getattr(self, "u", None) is not None:
            dfx.release(self.u)
        dfx.collect_garbage(self.model.comm)

    def __del__(self) -> None:
        release_dropped(self, "LinearProblem")

    def __enter__(self) -> LinearProblem:
        return self

    def __exit__(self, kind, err, tb) -> None:
        if on_every_rank(err):  # else the job aborts: a collective destroy would hang it (run_program)
            self.destroy()
