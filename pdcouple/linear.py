"""Linear coupled solve through PETSc KSP.

The default solver depends on the size: MUMPS LU (fine for the non-symmetric
coupled matrix) below :data:`ITERATIVE_FROM` dofs, GMRES with algebraic
multigrid above, where LU's fill costs twice the memory and scales poorly
over ranks; a multigrid solve that does not converge is done again by LU.
"""

from __future__ import annotations

import numpy as np
from petsc4py import PETSc

from . import _dolfinx as dfx
from .assembly import CoupledOperator
from .bcs import Dirichlet, external_force, out_of_balance, reactions, resolve_dirichlet

DEFAULT_PREFIX = "pdcouple_"
KSP_DEFAULTS = {"ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": "mumps"}
# GMRES (the matrix is not symmetric) with smoothed-aggregation multigrid on the rigid-body modes.
ITERATIVE_DEFAULTS = {
    "ksp_type": "gmres",
    "ksp_rtol": 1e-12,
    "ksp_max_it": 400,
    "ksp_gmres_restart": 100,
    "pc_type": "gamg",
    "pc_gamg_threshold": 0.02,
    "mg_levels_ksp_type": "chebyshev",
    "mg_levels_pc_type": "jacobi",
}
SOLVERS = {"lu": KSP_DEFAULTS, "iterative": ITERATIVE_DEFAULTS}
# Global dofs from which solver="auto" takes the iterative solver (bench/README.md "Two ranks": at
# a million dofs GMRES + GAMG is as fast as MUMPS on one rank, 1.3 times faster on two, in 0.4 of its
# memory; at 0.3 M dofs MUMPS is still 20 % faster, in twice the memory).
ITERATIVE_FROM = 500_000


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
        if not prefix:
            raise ValueError("PETSc options need a non-empty prefix")
        self.prefix, self.db = prefix, PETSc.Options()
        user = user or {}
        # defaults the command line has not set, then the user's values (which win over both)
        self.values = {k: v for k, v in defaults.items() if not self.db.hasName(prefix + k) and k not in user}
        self.values.update(user)
        self.apply()

    def apply(self) -> None:
        for key, value in self.values.items():
            self.db.setValue(self.prefix + key, value)

    def restore(self) -> None:
        for key in self.values:
            self.db.delValue(self.prefix + key)

    def __enter__(self) -> Options:
        self.apply()
        return self

    def __exit__(self, *exc) -> None:
        self.restore()


def make_ksp(
    comm, A: PETSc.Mat, prefix: str, options: dict | None, defaults: dict = KSP_DEFAULTS
) -> tuple[PETSc.KSP, Options]:
    """A KSP configured under `prefix`, and its Options (to apply again around its solves)."""
    ksp = PETSc.KSP().create(comm)
    ksp.setOptionsPrefix(prefix)
    opts = Options(prefix, options, defaults)
    ksp.setOperators(A)
    ksp.setFromOptions()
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


class LinearProblem:
    """K u = f for a coupled model with Dirichlet conditions and loads.

    Args:
        model: the :class:`~pdcouple.model.CoupledModel`.
        bcs: Dirichlet conditions.
        loads: tractions, body forces, nodal forces.
        petsc_options: KSP/PC options (without the prefix); a ``ksp_type`` or
            ``pc_type`` here or on the command line chooses the solver itself.
        prefix: PETSc options prefix.
        solver: ``"lu"`` (MUMPS), ``"iterative"`` (GMRES + GAMG, to relative
            residual 1e-12) or ``"auto"``: iterative from :data:`ITERATIVE_FROM`
            global dofs, LU below, and LU again if the iterative solve fails.

    Attributes:
        solver: the solver the last solve used (``"lu"``, ``"iterative"``, or
            ``"options"`` when the PETSc options chose it).
        fallbacks: iterative solves that did not converge and were redone by LU.
    """

    def __init__(
        self,
        model,
        bcs: list[Dirichlet],
        loads=(),
        *,
        petsc_options=None,
        prefix=DEFAULT_PREFIX,
        solver: str = "auto",
    ):
        if solver not in ("auto", *SOLVERS):
            raise ValueError(f"solver must be 'auto', 'lu' or 'iterative', not {solver!r}")
        self.model = model
        self.constraints = resolve_dirichlet(model, list(bcs))
        self.operator = CoupledOperator(model, self.constraints.dofs)
        self._near_null = rigid_body_modes(model, self.operator.A)
        self.operator.A.setNearNullSpace(self._near_null)
        self.f_ext = external_force(model, list(loads))
        self._prefix, self._petsc_options = prefix, petsc_options
        db = PETSc.Options()
        chosen = any(k in (petsc_options or {}) or db.hasName(prefix + k) for k in ("ksp_type", "pc_type"))
        if chosen:
            self.solver = "options"
        elif solver == "auto":
            self.solver = "iterative" if self.operator.A.getSize()[0] >= ITERATIVE_FROM else "lu"
        else:
            self.solver = solver
        self._may_fall_back = solver == "auto" and self.solver == "iterative"
        self.fallbacks = 0
        defaults = SOLVERS.get(self.solver, KSP_DEFAULTS)
        self.ksp, self._options = make_ksp(model.comm, self.operator.A, prefix, petsc_options, defaults)
        self.u = dfx.Function(model.V)
        self.u.name = "displacement"
        self._residual = None

    def solve(self) -> dfx.Function:
        A = self.operator.jacobian()
        b = self.f_ext.copy()
        b.getArray()[self.constraints.dofs] = self.constraints.values
        x = dfx.function_vector(self.u)
        reason = self._solve(A, b, x)
        if reason < 0 and self._may_fall_back:
            # GMRES stalled: the LU answer is exact, at LU's price in time and memory.
            self.fallbacks += 1
            self.ksp.destroy()
            self._options.restore()
            self.solver, self._may_fall_back = "lu", False
            self.ksp, self._options = make_ksp(
                self.model.comm, A, self._prefix, self._petsc_options, KSP_DEFAULTS
            )
            reason = self._solve(A, b, x)
        b.destroy()
        if reason < 0:
            raise RuntimeError(f"linear solve failed ({self.solver}): KSP converged reason {reason}")
        dfx.scatter_forward(self.u)
        self._residual = None
        return self.u

    def _solve(self, A: PETSc.Mat, b: PETSc.Vec, x: PETSc.Vec) -> int:
        self.ksp.setOperators(A)
        with self._options:  # the factorisation (or multigrid set-up) reads its options now
            self.ksp.solve(b, x)
        return self.ksp.getConvergedReason()

    def residual(self) -> np.ndarray:
        """Internal minus external force at the owned dofs of the current solution."""
        if self._residual is None:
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
        return out_of_balance(
            self.constraints, self.residual(), self.f_ext.getArray(readonly=True), self.model.comm
        )

    def applied_load(self) -> np.ndarray:
        F = self.f_ext.getArray(readonly=True).reshape(-1, 2).sum(axis=0)
        return np.asarray(self.model.comm.allreduce(F))

    def destroy(self) -> None:
        self.ksp.destroy()
        self.operator.destroy()
        self._near_null.destroy()
        self.f_ext.destroy()
