"""Quasi-static coupled FEM-PD problem with bond damage, solved by PETSc SNES.

Residual at load factor lambda::

    r(u) = element forces (FEM rows) + bond forces (PD rows) - lambda f_ext
    r_c  = u_c - lambda g_c                  (constrained dofs, identity rows)

with the exact Jacobian: the continuum part is linear and fixed, each bond
contributes its law's tangent (zero when broken). Within a solve a bond's damage
follows the largest of its stored history and its current stretch; the stored
history changes only when a converged state is committed
(:meth:`DamageProblem.commit`).
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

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
from .cracks import (
    bonds_near,
    breakable_near_loads,
    check_crack_path,
    crack_cuts,
    crack_polylines,
    interface_damage,
    no_fail_nodes,
)
from .errors import MaterialError, PdcoupleError, PdcoupleWarning, on_every_rank, raise_on_all
from .fragments import FreeParts, mechanism
from .laws import BondLaw, BondState, Elastic, breaks_error, check_law, first_evaluation
from .limits import ContinuumWatch
from .linear import (
    DEFAULT_PREFIX,
    FACTOR_KEYS,
    KSP_DEFAULTS,
    Options,
    check_prefix,
    ksp_defaults,
    refused_options,
    release_dropped,
    rigid_body_modes,
    same_options,
    user_options,
)
from .nodes import _fmt, ghost_reduce

if TYPE_CHECKING:
    from .model import CoupledModel

_DEBUG = bool(os.environ.get("PDC_DEBUG"))  # PDC_DEBUG=1 traces the damage relaxation on rank 0
# damage from which a PD -> FEM bond counts as the crack reaching the interface: a softening bond
# 0.9 % past s0 at k_r = 7 (a bond 1.4e-6 past s0 by round-off, at a free edge 4 horizons from the
# crack, set off the warning and the summary's interface displacement: fresh user); PMB: broken
INTERFACE_DAMAGE = 0.01
# the warnings that solve() and commit() give (the others: at set-up)
COMMIT_NOTES = {"interface", "continuum", "free part", "null pivots"}
# MUMPS's null pivot detection (ICNTL(24)), a pivot row below CNTL(3) = 1e-9 times the matrix's
# norm counting as null: a singular Jacobian (a part free to slide) is then factorised with that
# motion fixed, and counted. Without it MUMPS stopped on an exactly zero pivot ("numerically
# singular", INFOG(1) = -10) and the step failed with a NaN residual (a pure PD Griffith plate
# held in x at one corner, once its crack had cut it in two); a round-off pivot it kept, silently.
# The round-off pivots of such slides measured 1e-12 to 1e-10 of the norm; a node's own stiffness
# counts as detached below 1e-8 of its intact value (assembly's guard)
NULL_PIVOTS = {"mat_mumps_icntl_24": "1", "mat_mumps_cntl_3": "1e-9"}
SNES_DEFAULTS = {
    "snes_type": "newtonls",
    "snes_rtol": 1e-9,
    "snes_stol": 0.0,
    "snes_max_it": 20,
    **KSP_DEFAULTS,
}


@dataclass
class SolveResult:
    converged: bool
    iterations: int
    residual: float
    reason: int


class DamageProblem:
    """Coupled model + bond law + boundary conditions, one SNES solve per load level.

    Args:
        model: the :class:`~pdcouple.model.CoupledModel`.
        law: a bond law: ``PMB``, ``Bilinear`` or one of your own with the members of
            :class:`pdcouple.laws.BondLaw` (``Elastic()`` if ``None``).
        bcs: Dirichlet conditions; their values are scaled by the load factor.
        loads: tractions / body / nodal forces at load factor 1.
        cracks: initial cracks, polylines of (x, y) points; every bond they
            cross is broken from the start. They must run through the PD zone.
        no_fail: ``(selectors, distance)``: bonds with an end within `distance`
            of the selected nodes never break.
        petsc_options: SNES/KSP options without the prefix. Newton's absolute tolerance is
            1e-10 of the largest residual or external force norm seen (the scale of the
            problem), unless ``snes_atol`` is given: then that.
        prefix: PETSc options prefix.
        reuse_factorisation: keep one LU factorisation while bonds change and
            correct it exactly (:mod:`pdcouple.solvers`), unless the options
            choose another preconditioner.
        secant_fallback: softening laws: when Newton fails, retry the solve
            with the secant stiffness (Picard) before the step is cut.

    Attributes:
        initial_cut: per local bond, cut by an initial crack.
        on_iteration: ``f(n)`` called at every Newton iteration, n counting them since the
            problem was made (a runner prints a line while a long step is being solved).
    """

    _interface_at_commit = True  # commit() checks the PD-FEM interface (an adaptive zone: its stepper)

    def __init__(
        self,
        model: CoupledModel,
        law: BondLaw | None = None,
        bcs: Sequence[Dirichlet] = (),
        loads: Sequence[Load] = (),
        *,
        cracks: Sequence[Sequence[tuple[float, float]]] = (),
        no_fail: tuple[Sequence, float] | None = None,
        petsc_options: dict | None = None,
        prefix: str = DEFAULT_PREFIX,
        reuse_factorisation: bool = True,
        secant_fallback: bool = False,
    ):
        self.model, self.comm = model, model.comm
        check_prefix(prefix)
        self._destroyed = False
        # per-bond constants of count(), _detached_dofs() and commit(), made at first use
        self._pair_weight = self._bonded = self._interface = None
        # load factor of the first commit with a damaged PD -> FEM bond (the curve beyond it
        # overestimates the load: the elements there never break), None if none yet
        self.interface_load: float | None = getattr(self, "interface_load", None)
        # ... and of the first with an element strained past s0 away from PD nodes and loads
        # (pdcouple.limits: a crack that left the zone through a free edge damages no such bond)
        self.continuum_load: float | None = getattr(self, "continuum_load", None)
        self._continuum = None  # its ContinuumWatch, made at the first commit
        dfx.collect_garbage(model.comm)  # what petsc4py queued of objects Python dropped (collective)
        try:
            self._lowrank_options = lowrank_options(prefix, petsc_options, model.comm)
            same_options(model.comm, prefix, petsc_options)  # before any set-up that they choose
            self.law = law if law is not None else Elastic()
            check_law(self.law)
            self._law_checked = False  # its first evaluate's output (evaluate_error), collectively
            if hasattr(self.law, "check_model"):
                self.law.check_model(model)
            self.cracks = crack_polylines(cracks)
            notes = [check_crack_path(model, self.cracks)]  # warnings: issued after the set-up
            self.constraints = resolve_dirichlet(model, bcs)
            # each warning once: an adaptive problem sets itself up again at every growth (the same
            # on every rank)
            self._warned = getattr(self, "_warned", set())
            # the set-up's own notes, once a problem too (not checkpointed: a resumed run in a new
            # process gives them again); Python's once-a-line default had hidden their repeats
            self._noted = getattr(self, "_noted", set())
            if "crack nodes" in self._noted:
                notes = []
            elif notes[0]:
                self._noted.add("crack nodes")
            self._held = getattr(self, "_held", None)  # see notes_held (kept across a zone's growth)
            if "rollers" not in self._warned:
                notes.append(pd_against_rollers(model, self.constraints))
                self._warned |= {"rollers"} if notes[-1] else set()
            self.op = CoupledOperator(model, self.constraints.dofs)
            self._near_null = rigid_body_modes(model, self.op.A)  # for pc_type gamg; LU ignores it
            self.op.A.setNearNullSpace(self._near_null)
            self._loads = tuple(loads)  # first (an iterator is used up once), for the continuum watch
            self.f_ext = external_force(model, self._loads)
            n = self.op.n_bonds
            self.state = BondState.intact(n)
            self.no_fail = no_fail  # (selectors, distance)
            # the selected nodes, owned: their bonds never break; the restart fingerprint holds them
            self.no_fail_nodes = None if no_fail is None else no_fail_nodes(model, no_fail[0])
            if model.family is not None:
                self.state.broken |= crack_cuts(model, self.cracks, check=True)
                if no_fail is not None:
                    self.state.no_fail |= bonds_near(model, self.no_fail_nodes, no_fail[1])
                if not isinstance(self.law, Elastic) and "near loads" not in self._warned:
                    kept = self.state.no_fail | self.state.broken
                    notes.append(breakable_near_loads(model, self.constraints, kept))
                    self._warned |= {"near loads"} if notes[-1] else set()
                self.state.damage[:] = self.state.broken
            self.initial_cut = self.state.broken.copy()  # per local bond: cut by an initial crack
            self.n_initially_cut = self.count(self.state.broken)
            self.u = dfx.Function(model.V)
            self.u.name = "displacement"
            self.load = 0.0
            self._r = self.f_ext.duplicate()
            self._cache = None
            self._evaluations = 0  # bond-state evaluations at a new x (cache misses)
            self._residuals_computed = 0  # residuals computed (not copied from the last one)
            self._iterations = 0  # Newton iterations (Jacobians asked for)
            self.on_iteration = None
            self._F, self._F_of = (
                self.f_ext.duplicate(),
                (-1, None),
            )  # the last residual, its (evaluation, load)
            self._scale = 0.0
            self._atol = 0.0
            self._converged_residual = 0.0
            self._lowrank = None
            self._free_parts = None  # pdcouple.fragments.FreeParts, made at the first broken bond
            self._free_checked = 0  # broken bonds at its last check
            self._secant = False
            self.secant_fallback = bool(secant_fallback)
            self._rate = 1.0
            self.secant_solves = 0
            self.relaxations = 0
            self.null_pivots = 0  # the most null pivots of a factorisation (:meth:`_check_null_pivots`)
            self._mechanism = None  # (moving nodes, centre) of the first singular Jacobian
            self._factorised_before = 0  # factorisations of the run before a restart
            self.snes = self._make_snes(prefix, petsc_options, reuse_factorisation)
            if "free part" not in self._warned:  # an initial crack across the body
                notes.append(self._check_free_parts())
                self._warned |= {"free part"} if notes[-1] else set()
        except BaseException as err:  # refused input: the PETSc objects made so far go too
            if on_every_rank(err):
                self.destroy()
            raise
        # rank 0's, after the last collective call: as errors (-W error) they would otherwise
        # leave the other ranks waiting in the next one
        for note in filter(None, notes if self.comm.rank == 0 else ()):
            warnings.warn(note, PdcoupleWarning, stacklevel=2)

    # --- SNES -----------------------------------------------------------------------
    def _make_snes(self, prefix: str, options: dict | None, reuse: bool) -> PETSc.SNES:
        chosen = user_options(prefix, options)  # the same on every rank (same_options)
        if reuse and "pc_type" not in chosen and self.op.has_bonds:
            options = inner_lu_options(prefix, options, chosen)
        defaults = dict(SNES_DEFAULTS)
        # Softening laws: the step length where the residual is orthogonal to the Newton step
        # ("cp", a secant on F(x + l dx) . dx). Backtracking on the residual norm ("bt") crept on
        # at a tenth of the step wherever the norm grew over a step that still led to the solution;
        # full steps ("basic") cycled where many bonds switch state. Measured in DEVELOPERS.md.
        defaults["snes_linesearch_type"] = "basic" if self.law.smooth else "cp"
        user_pc = "pc_type" in user_options(prefix, options)
        if user_pc:  # a refused pc_type raises here, before any PETSc object is made
            # GMRES around a multigrid, say; without the LU defaults (MUMPS as the solver type of
            # pc_type ilu refused the factorisation, fresh user)
            defaults = {k: v for k, v in defaults.items() if k not in KSP_DEFAULTS}
            defaults.update(ksp_defaults(prefix, options, self.comm.size))
        elif not any(k.endswith("mat_mumps_icntl_8") for k in chosen):
            # the factorisation's (the low-rank solver's own LU, or the KSP's), with MUMPS's own
            # scaling only: unscaled, a Dirichlet row's unit diagonal is 1e-12 of the stiffness
            # and counted as null (a user's ICNTL(8) = 1 gave wrong reactions, review)
            lu = "lu_" if reuse and self.op.has_bonds else ""
            defaults.update({lu + k: v for k, v in NULL_PIVOTS.items()})
        snes = PETSc.SNES().create(self.comm)
        snes.setOptionsPrefix(prefix)
        opts = Options(prefix, options, defaults)
        try:
            snes.setFunction(self._residual, self._r)
            snes.setJacobian(self._jacobian, self.op.A)
            snes.setFromOptions()
            ksp = snes.getKSP()
            ksp.setFromOptions()
            if reuse and not user_pc and self.op.has_bonds:
                from .solvers import LowRankLU

                self._lowrank = LowRankLU(self.op, prefix, **self._lowrank_options)
                _mark_used(prefix, [*LOWRANK_OPTIONS, *(k for k in chosen if k.startswith(FACTOR_KEYS))])
                # the KSP around it stays the options' (preonly by default; a user's ksp_type kept)
                pc = ksp.getPC()
                pc.setType("python")
                pc.setPythonContext(self._lowrank)
        except BaseException as err:  # a bad value (unknown snes_type, say): nothing left behind
            snes.destroy()
            if isinstance(err, PETSc.Error):  # "error code 86" alone did not say which option
                raise refused_options(prefix, chosen, err) from err
            raise
        finally:  # the database as it was (see linear.make_ksp)
            opts.restore()
        self._options = opts  # applied again around every SNES solve (see linear.Options)
        # a user's snes_atol replaces the scaled one (it was overridden at every solve: review)
        self._user_atol = snes.getTolerances()[1] if "snes_atol" in chosen else None
        return snes

    def _alive(self, what: str) -> None:
        # the PETSc objects are gone: using them would crash the process, not raise
        if self._destroyed:
            raise PdcoupleError(f"DamageProblem.{what}: the problem was destroyed (destroy() was called)")

    def _evaluate(self, x: PETSc.Vec):
        self._alive("evaluate")
        arr = x.getArray(readonly=True)
        hit = self._cache is not None and np.array_equal(self._cache[0], arr)
        if self.comm.size > 1:
            # Every rank must take the same branch: a miss gathers ghost values (collective).
            # Late in Newton a rank far from the crack can see its part of x unchanged to the
            # last bit while another's moved; deciding locally then hung mpirun.
            hit = self.comm.allreduce(int(hit), op=MPI.MIN) == 1
        if hit:
            return self._cache[1:]
        U = self.op.gather(x)
        s = self.op.stretch(U)
        if self._law_checked:
            phi, dphi = self.law.evaluate(s, self.state, rate=self._rate)
        else:  # a law of one's own may fail or return another thing, on some ranks only
            out, message = first_evaluation(self.law, s, self.state, self._rate)
            raise_on_all(self.comm, message, MaterialError)  # one rank's failure alone hung mpirun
            (phi, dphi), self._law_checked = out, True
        self._cache = (arr.copy(), U, s, phi, dphi)
        self._evaluations += 1
        return U, s, phi, dphi

    def _residual(self, snes, x: PETSc.Vec, F: PETSc.Vec) -> None:
        U, _, phi, _ = self._evaluate(x)
        # SNES asks again for the residual that solve() has just computed (its start, and the
        # final state after convergence): the same x (the cache entry) at the same load.
        if self._F_of == (self._evaluations, self.load):
            self._F.copy(F)
            return
        self.op.internal_force(x, F, phi, U)
        F.axpy(-self.load, self.f_ext)
        c = self.constraints
        F.getArray()[c.dofs] = x.getArray(readonly=True)[c.dofs] - self.load * c.values
        F.copy(self._F)
        self._F_of = (self._evaluations, self.load)
        self._residuals_computed += 1

    def _jacobian(self, snes, x, J, P) -> None:
        self._iterations += 1
        if self.on_iteration is not None:
            self.on_iteration(self._iterations)
        _, s, phi, dphi = self._evaluate(x)
        if self._secant:
            # Secant stiffness phi/s: positive on the softening branch (Picard iteration).
            with np.errstate(divide="ignore", invalid="ignore"):
                dphi = np.where(np.abs(s) > 0, phi / s, dphi)
        self.op.jacobian(dphi)

    def solve(self, load: float, fallback: bool = True, max_it: int | None = None) -> SolveResult:
        """Equilibrium at load factor `load`, starting from the scaled current state.

        Every load scales the Dirichlet values and forces alike, so while the
        bond states do not change the solution is linear in the load factor:
        the predictor ``u * load / load_old`` is then already converged and no
        Newton iteration is spent (all elastic and PMB steps without new breaks).
        A PD node whose bonds have all broken feels no force, so Newton never
        moves it: the predictor leaves it where it was (scaled, it drifted
        further at every step). Inside the PD zone nothing else sees it; a node
        on the zone's edge is also a vertex of hybrid elements, which then pull
        its FEM neighbours along with a position nothing determines: the crack
        has reached the PD-FEM interface, and a warning says so.

        Args:
            load: the load factor (it scales every Dirichlet value and load).
            fallback: a softening law with ``secant_fallback``: retry a failed Newton solve
                with the secant stiffness.
            max_it: Newton iterations at most (default: ``snes_max_it``, 20).

        Returns:
            converged or not, Newton iterations, residual norm and SNES's reason. The bond
            history is not changed: :meth:`commit` records the state.
        """
        self._alive("solve")
        x = dfx.function_vector(self.u)
        c = self.constraints
        old, self.load = self.load, float(load)
        if old > 0:
            held = self._detached_dofs()
            u_held = x.getArray()[held]
            x.scale(self.load / old)
            x.getArray()[held] = u_held
        else:
            x.getArray()[c.dofs] = self.load * c.values
        self._cache = None
        self._residual(None, x, self._r)
        r0 = self._r.norm()
        self._scale = max(self._scale, r0, abs(self.load) * self.f_ext.norm())
        atol = self._atol = 1e-10 * self._scale if self._user_atol is None else self._user_atol
        if old > 0 and r0 <= max(atol, 1.01 * abs(self.load / old) * self._converged_residual):
            self._converged_residual = r0
            dfx.scatter_forward(self.u)
            return SolveResult(True, 0, r0, 0)
        rtol, _, stol, maxit = self.snes.getTolerances()
        self.snes.setTolerances(rtol=rtol, atol=atol, stol=stol, max_it=max_it or maxit)
        start = x.copy()
        try:
            reason, its = self._newton(x, start, fallback, rtol, atol, stol, maxit)
        finally:  # also when a callback raised inside SNES
            self.snes.setTolerances(rtol=rtol, atol=atol, stol=stol, max_it=maxit)
            start.destroy()
        dfx.scatter_forward(self.u)
        self._residual(None, x, self._r)
        r = self._r.norm()
        self._converged_residual = r
        return SolveResult(reason > 0, its, r, reason)

    def _detached_dofs(self) -> np.ndarray:
        """Free dofs of the owned PD nodes that have bonds, all of them broken."""
        fam, n = self.model.family, self.model.nodes.n_owned
        if fam is None or not fam.n_bonds:
            return np.zeros(0, dtype=np.int64)
        if self._bonded is None or self._bonded[0] is not fam:  # what does not change: once
            free = np.ones(2 * n, bool)
            free[self.constraints.dofs] = False
            self._bonded = fam, np.bincount(fam.i, minlength=n) > 0, free
        _, bonded, free = self._bonded
        intact = np.bincount(fam.i, ~self.state.broken, minlength=n)
        nodes = np.flatnonzero((intact == 0) & bonded)
        dofs = (2 * nodes[:, None] + np.arange(2)).ravel()
        return dofs[free[dofs]]

    def _newton(self, x, start, fallback: bool, rtol, atol, stol, maxit) -> tuple[int, int]:
        """SNES from x; where Newton fails on a softening law, the secant iteration from `start`."""
        with self._options:
            self.snes.solve(None, x)
        if "options" not in self._noted:  # once a problem: a zone's growth makes new Options
            self._options.warn_unused(self.comm)  # the first solve has read every option it will
            self._noted.add("options")
        reason = self.snes.getConvergedReason()
        its = self.snes.getIterationNumber()
        self._check_null_pivots()
        self._after_failure(reason)
        if reason <= 0 and fallback and self.secant_fallback and not self.law.smooth:
            # Where bonds soften together the exact tangent can be indefinite and
            # Newton stalls; the secant (Picard) iteration from the same start is
            # slower but keeps the matrix positive along the softening branch.
            start.copy(x)
            self._secant, self._cache = True, None
            self.snes.setTolerances(rtol=rtol, atol=atol, stol=stol, max_it=2 * maxit)
            try:
                with self._options:
                    self.snes.solve(None, x)
            finally:
                self._secant, self._cache = False, None
            self.secant_solves += 1
            reason = self.snes.getConvergedReason()
            its += self.snes.getIterationNumber()
            self._check_null_pivots()
            self._after_failure(reason)
        return reason, its

    def _check_null_pivots(self) -> None:
        """Warn (once) when the last factorisation found null pivots: the Jacobian is singular.

        The free-part check names a part that broken bonds cut off; this can also see a part
        joined to the rest only by bonds that cannot hold it (a hinge, a slider), where round-off
        leaves its pivot below the threshold (not on every rank count: README).
        """
        n = self._null_pivots()
        self.null_pivots = max(self.null_pivots, n)
        if n and "null pivots" not in self._warned:
            if self._mechanism is None:  # once a run: a factorisation of its own (the same n everywhere)
                self._mechanism = mechanism(self.model, self.op.A, self.op.constrained)
            self._post({"null pivots": null_pivot_note(n, self.load, *self._mechanism)})

    def _null_pivots(self) -> int:
        """Null pivots of the last factorisation (MUMPS INFOG(28); the same on every rank)."""
        if self._lowrank is not None:
            return self._lowrank.null_pivots
        pc = self.snes.getKSP().getPC()
        if pc.getType() != "lu" or pc.getFactorSolverType() != "mumps":
            return 0
        try:  # a SNES that failed before its first linear solve has no factor
            F = pc.getFactorMatrix()
            return int(F.getMumpsInfog(28)) if F.getMumpsInfog(1) >= 0 else 0
        except PETSc.Error:
            return 0

    def _after_failure(self, reason: int) -> None:
        """After a failed solve, the next one sets the linear solver up afresh.

        MUMPS does not recover from a failed factorisation (a singular Jacobian,
        say a piece of the body come loose): every later factorisation through the
        same PC raised PETSc error 76, so a cut step could never be solved.
        (:class:`~pdcouple.solvers.LowRankLU` resets its own LU.)
        """
        if reason <= 0 and self._lowrank is None:
            self.snes.getKSP().reset()

    def relax(self, load: float, max_rounds: int = 400) -> SolveResult:
        """Equilibrium at a fixed load when the damaged state must jump (pseudo-time continuation).

        When the load step cannot be cut further the equilibrium branch has
        turned back (a local snap-back) and the state has to jump to more
        damage. The history then moves in pseudo-time: each round solves the
        equilibrium with the history allowed to grow only the fraction `rate`
        of the way to the new stretches, t = smax + rate (s - smax) (with rate
        small every tangent is positive and Newton converges), records that
        history, and doubles the rate after easy rounds (quarters it after a
        failed one). A round at rate 1 is the law itself: its converged state
        is committed, an equilibrium with a consistent history. Damage only
        grows on the way, as in the break-and-solve rounds of PMB.

        Args:
            load: the load factor held.
            max_rounds: rounds at most before giving up (converged False).
        """
        self._alive("relax")
        law = self.law
        its, rate, ceiling = 0, 0.05, 1.0
        self.relaxations += 1
        for _ in range(max_rounds):
            snap = self.snapshot()
            self._rate, self._cache = rate, None
            try:
                res = self.solve(load, fallback=False, max_it=12)
            finally:
                self._rate, self._cache = 1.0, None
            its += res.iterations
            if _DEBUG and self.comm.rank == 0:
                print(f"relax rate {rate:.3g} converged {res.converged} its {res.iterations}", flush=True)
            if not res.converged:
                self.restore(snap)
                ceiling, rate = 0.5 * rate, 0.25 * rate
                if rate < 1e-6:
                    return SolveResult(False, its, res.residual, res.reason)
                continue
            if rate >= 1.0:
                self.commit()
                return SolveResult(True, its, res.residual, res.reason)
            law.advance(self.stretch(), self.state, rate)
            ceiling = min(1.0, 1.25 * ceiling)
            if res.iterations <= 6:
                rate = min(ceiling, 2.0 * rate)
        return SolveResult(False, its, res.residual, 0)

    # --- history --------------------------------------------------------------------
    def stretch(self) -> np.ndarray:
        """Stretch of every local bond at the current displacement (collective)."""
        return self.op.stretch(self.op.gather(dfx.function_vector(self.u)))

    def commit(self, min_ratio: float = 1.0) -> int:
        """Record the converged state in the bond history; returns bonds broken now (global).

        Args:
            min_ratio: a brittle law breaks only bonds with s / s0 at least this (the
                sequential scheme passes the worst one's).
        """
        new = self.law.commit(self.stretch(), self.state, min_ratio)
        # a law of one's own may return another thing (on some ranks: collective)
        raise_on_all(self.comm, breaks_error(self.law, new, self.op.n_bonds), MaterialError)
        self._cache = None
        notes = {}
        if self._interface_at_commit:
            notes["interface"] = self._interface_note()
            notes["continuum"] = self._continuum_note()
        n = self.count(new)
        if n == 0 and self.comm.allreduce(int(new.any()), op=MPI.MAX):
            n = 1  # one direction of a PD-PD pair, half a bond: it broke (rounded, "nothing broke")
        if "free part" not in self._warned and not (n and self.law.brittle):
            # PMB bonds break in rounds, each followed by a solve and a commit: the commit that
            # breaks none holds the step's state (a part cut free in a round stays free)
            notes["free part"] = self._check_free_parts()
        self._post(notes)
        return n

    @contextmanager
    def notes_held(self):
        """Inside, :meth:`commit`'s warnings wait for :meth:`release_notes`, and a :meth:`restore`
        drops them: a load stepper releases them when it accepts the step, so that a try it
        rejects (too many bonds broken, a later round that fails) warns of nothing."""
        self._held = {}
        try:
            yield
        finally:
            self._held = None

    def release_notes(self) -> None:
        """Give the warnings held since the last release (or restore); not collective."""
        if self._held is not None:  # else not inside notes_held: commit has warned already
            held, self._held = self._held, {}
            self._warn(held)

    def warn_once(self, kind: str, note: str | None) -> None:
        """Warn (rank 0) of `note` now unless a warning of this `kind` was given in the run (a
        resumed one too); for an accepted step's note, never held (held, a note of a run's last
        step, or of one a rejected try followed, was lost: review). Give it the same on every rank."""
        if note:
            self._warn({kind: note})

    def _post(self, notes: dict) -> None:
        """Warn (rank 0) of each kind of note once a run, or hold it (:meth:`notes_held`)."""
        notes = {k: v for k, v in notes.items() if v and k not in self._warned}
        if self._held is None:
            self._warn(notes)
        else:
            self._held.update({k: v for k, v in notes.items() if k not in self._held})

    def _warn(self, notes: dict) -> None:
        notes = {k: v for k, v in notes.items() if k not in self._warned}
        self._warned |= set(notes)
        for note in notes.values() if self.comm.rank == 0 else ():
            warnings.warn(note, PdcoupleWarning, stacklevel=4)

    def check_interface(self) -> None:
        """Warn (once, on rank 0) if a bond from a PD node to a FEM node is damaged (collective).

        :meth:`commit` does it itself; an adaptive problem's stepper does it after the zone's
        growth in a step (a damaged bond at the zone's edge asks the zone to grow first).
        """
        self._post({"interface": self._interface_note()})

    def _interface_note(self) -> str | None:
        """The interface warning the first time bonds from PD to FEM nodes are damaged (collective)."""
        fam = self.model.family
        warned = "interface" in self._warned
        if fam is None or (warned and self.interface_load is not None):
            return None
        if self._interface is None or self._interface[0] is not fam:  # PD -> FEM bonds: once
            self._interface = fam, np.flatnonzero(~fam.is_pd[fam.j])
        b = self._interface[1]
        hit = b[(self.state.damage[b] >= INTERFACE_DAMAGE) & ~self.initial_cut[b]]
        adaptive = not self._interface_at_commit  # its zone grows: other advice
        note = interface_damage(self.model, hit, self.state.damage[hit], adaptive=adaptive)
        if note:  # the same on every rank; the load again after a rejected try (restore), once warned
            self.interface_load = self.load if self.interface_load is None else self.interface_load
        return None if warned else note

    def _continuum_note(self) -> str | None:
        """The warning the first time an element away from PD nodes and loads is strained as far as
        bonds fail (collective; :mod:`pdcouple.limits`)."""
        warned = "continuum" in self._warned
        if warned and self.continuum_load is not None:
            return None
        if self._continuum is None:
            self._continuum = ContinuumWatch(self.model, self.constraints, self._loads, self.law)
        note = self._continuum.note(self.u)
        if note:  # as the interface's: the load again after a rejected try, once warned
            self.continuum_load = self.load if self.continuum_load is None else self.continuum_load
        return None if warned else note

    def _check_free_parts(self) -> str | None:
        """The free-part warning if the broken bonds changed since the last check (collective).

        Bonds also break outside :meth:`commit` (the relaxation's rounds), and a restored
        snapshot mends them: the count of broken bonds, not the last commit's, decides.
        """
        broken = self.count(self.state.broken)  # 0 without bonds: never checked
        if broken == self._free_checked:  # the same on every rank
            return None
        self._free_checked = broken
        if self._free_parts is None:  # built at the first broken bond: a run without any pays nothing
            self._free_parts = FreeParts(self.model, self.constraints)
        return self._free_parts.check(self.state.broken)

    def worst_excess(self) -> float:
        """Largest s / s0 among bonds that would break now (0 if none), over all ranks."""
        ex = self.law.excess(self.stretch(), self.state)
        return self.comm.allreduce(float(ex.max()) if len(ex) else 0.0, op=MPI.MAX)

    def count(self, mask: np.ndarray) -> int:
        """Global number of physical bonds in a per-bond mask (PD-PD pairs once).

        Collective: every rank calls it (``if comm.rank == 0: print(problem.broken)`` hangs mpirun).
        """
        fam = self.model.family
        if fam is None:
            return 0
        if self._pair_weight is None or self._pair_weight[0] is not fam:
            self._pair_weight = fam, np.where(fam.is_pd[fam.j], 0.5, 1.0)
        return int(round(self.comm.allreduce(float(self._pair_weight[1][mask].sum()))))

    @property
    def broken(self) -> int:
        """Global number of broken physical bonds (collective: read it on every rank, see :meth:`count`)."""
        return self.count(self.state.broken)

    def snapshot(self) -> tuple:
        """The state a failed step goes back to: displacement, bond state, load, converged residual,
        where the crack first reached the PD-FEM interface (a rejected try's does not count), the
        residual scale (a rejected try's raised the later solves' tolerance) and the warnings
        given (one a try gave by its commit, outside a stepper, is given again when it recurs)."""
        u, s = dfx.function_array(self.u).copy(), self.state.copy()
        scalars = self.load, self._converged_residual, self.interface_load, self._scale
        return u, s, *scalars, set(self._warned), self.continuum_load

    def restore(self, snap: tuple) -> None:
        """Go back to a :meth:`snapshot`."""
        dfx.assign(self.u, snap[0])
        s = snap[1]
        self.state.smax[:], self.state.broken[:], self.state.damage[:] = s.smax, s.broken, s.damage
        self._restore_scalars(snap)

    def _restore_scalars(self, snap) -> None:
        """The snapshot's scalars; the rejected try's held warnings go."""
        self.load, self._converged_residual, self.interface_load, self._scale = snap[2:6]
        self.continuum_load = snap[7]
        # the commits' warnings as they were (the set-up's stay: an adaptive zone kept its growth)
        self._warned = (self._warned - COMMIT_NOTES) | (set(snap[6]) & COMMIT_NOTES)
        self._cache = None
        if self._held is not None:
            self._held.clear()

    def state_dict(self) -> dict:
        """Scalars of the solver state and its counts (arrays are checkpointed separately)."""
        return {
            "load": self.load,
            "converged_residual": self._converged_residual,
            "scale": self._scale,
            "relaxations": self.relaxations,
            "secant_solves": self.secant_solves,
            "factorisations": self.factorisations,
            "interface_load": self.interface_load,
            "continuum_load": self.continuum_load,
            "warned": sorted(self._warned),  # a resumed run does not warn of the same again (review)
        }

    def load_state_dict(self, d: dict) -> None:
        self.load, self._converged_residual, self._scale = d["load"], d["converged_residual"], d["scale"]
        # a resumed run reports the counts of the whole run (checkpoints before stop 18 lack them)
        self.relaxations, self.secant_solves = d.get("relaxations", 0), d.get("secant_solves", 0)
        self.interface_load = d.get("interface_load", self.interface_load)
        self.continuum_load = d.get("continuum_load", self.continuum_load)
        self._warned |= set(d.get("warned", ()))
        done = d.get("factorisations")  # a resumed run said 1 where the whole run made 2
        if done is not None and self._lowrank is not None:
            self._factorised_before = done - self._lowrank.factorisations
        self._cache = None

    @property
    def factorisations(self) -> int | None:
        """LU factorisations of the whole run (also those before a restart); None without
        the low-rank solver (another preconditioner chosen)."""
        if self._lowrank is None:
            return None
        return self._factorised_before + self._lowrank.factorisations

    # --- results --------------------------------------------------------------------
    def residual_force(self) -> np.ndarray:
        """Internal minus external force at the owned dofs (reactions at constrained ones)."""
        self._alive("residual_force")
        r = self.f_ext.duplicate()
        U, _, phi, _ = self._evaluate(dfx.function_vector(self.u))
        self.op.internal_force(dfx.function_vector(self.u), r, phi, U)
        out = r.getArray() - self.load * self.f_ext.getArray(readonly=True)
        r.destroy()
        return out

    def reactions(self) -> dict[str, list[float]]:
        """Total reaction (Fx, Fy) of every Dirichlet condition at the current state (collective)."""
        return reactions(self.constraints, self.residual_force(), self.comm)

    def out_of_balance(self, residual: np.ndarray | None = None) -> dict:
        """Sum of all internal forces against loads and reactions (collective).

        Args:
            residual: :meth:`residual_force` of the current state, if at hand.

        Returns:
            see :func:`pdcouple.bcs.out_of_balance` (``force``, ``relative``, ...).
        """
        self._alive("out_of_balance")
        applied = self.load * self.f_ext.getArray(readonly=True)
        r = self.residual_force() if residual is None else residual
        return out_of_balance(self.constraints, r, applied, self.comm)

    def displacement_norm(self) -> float:
        """The 2-norm of the displacement over all dofs (collective): the demos' last line, to
        compare runs on different rank counts."""
        return dfx.function_vector(self.u).norm()

    def node_damage(self, softening: bool = False) -> np.ndarray:
        """phi = 1 - intact beta V / all beta V of each local node's family (0 for FEM nodes).

        With `softening`, each bond counts by what is left of it, 1 - d (d: its damage, 1 once
        broken) instead of broken or not: the process zone of a softening law, where few bonds
        have broken yet (a fresh user's bilinear plate showed 11 broken bonds at its peak).

        Args:
            softening: count each bond by its damage, not only broken or intact.

        Returns:
            phi of every local node (owned and ghosts; collective: ghosts are updated).
        """
        nodes, fam = self.model.nodes, self.model.family
        phi = np.zeros(nodes.n_local)
        if fam is not None and fam.n_bonds:
            beta = fam.beta
            total = np.bincount(fam.i, beta, minlength=nodes.n_owned)
            left = 1.0 - self.state.damage if softening else ~self.state.broken
            intact = np.bincount(fam.i, beta * left, minlength=nodes.n_owned)
            with np.errstate(invalid="ignore", divide="ignore"):
                phi[: nodes.n_owned] = np.where(total > 0, 1.0 - intact / total, 0.0)
        phi[nodes.n_owned :] = 0.0
        return ghost_reduce(nodes.imap, phi)

    def destroy(self) -> None:
        """Destroy the PETSc objects (collective); the state arrays stay readable, solving raises."""
        if self._destroyed:
            return
        self._destroyed = True
        for name in ("snes", "_r", "_F", "f_ext", "_near_null", "_lowrank", "op"):
            obj = getattr(self, name, None)
            if obj is not None:
                obj.destroy()
        if getattr(self, "u", None) is not None:
            dfx.release(self.u)
        dfx.collect_garbage(self.comm)

    def __del__(self) -> None:
        release_dropped(self, "DamageProblem")

    def __enter__(self) -> DamageProblem:
        return self

    def __exit__(self, kind, err, tb) -> None:
        if on_every_rank(err):  # else the job aborts: a collective destroy would hang it (run_program)
            self.destroy()


# LowRankLU's settings as PETSc options under the problem's prefix (its defaults where not set)
LOWRANK_OPTIONS = {"lowrank_max_rank": "max_rank", "lowrank_chunk": "chunk", "lowrank_rows": "rows"}


def lowrank_options(prefix: str, options: dict | None, comm) -> dict:
    """:class:`~pdcouple.solvers.LowRankLU` keywords from ``<prefix>lowrank_*`` (command line or dict).

    ``lowrank_max_rank`` (columns before a refactorisation, >= 0: fewer columns,
    less memory, more factorisations), ``lowrank_chunk`` (columns per solve,
    >= 1) and ``lowrank_rows`` (``auto``, ``all``, ``bond-ends``). A bad value
    on any rank raises on every rank (collective).
    """
    from .solvers import ROWS

    chosen = user_options(prefix, options)
    out, message = {}, None
    for key, name in LOWRANK_OPTIONS.items():
        if key not in chosen:
            continue
        value = str(chosen[key]).strip()
        if name == "rows":
            if value not in ROWS:
                message = f"PETSc option {prefix}{key} = {value!r} is not one of {', '.join(ROWS)}"
                break
            out[name] = value
            continue
        low = 0 if name == "max_rank" else 1
        if not (value.isascii() and value.isdecimal() and int(value) >= low):
            message = f"PETSc option {prefix}{key} = {value!r}: expected an integer >= {low}"
            break
        out[name] = int(value)
    raise_on_all(comm, message, PdcoupleError)
    return out  # values that differ between ranks: refused by linear.same_options


def null_pivot_note(n: int, load: float, moving: int, centre) -> str:
    """The warning of a singular Jacobian: `n` null pivots at load factor `load`, the motion moving
    `moving` nodes around `centre` (:func:`pdcouple.fragments.mechanism`)."""
    return (
        f"the Jacobian is singular: its factorisation found {n} null pivot{'s' if n > 1 else ''} at "
        f"load factor {load:.6g}, a motion of {moving} node{'s' if moving > 1 else ''} around "
        f"{_fmt(centre)}. A part of the body moves without resistance: broken bonds cut it "
        "off (a warning then names the part), or joined to the rest only by bonds that cannot hold it (all "
        "through one point: a hinge; all parallel: a slider). The solver fixes that motion and goes "
        "on; forces and damage do not depend on it, but the displacement along it is arbitrary and "
        "differs between rank counts: hold such parts with a Dirichlet condition to compare displacements"
    )


def inner_lu_options(prefix: str, options: dict | None, chosen: dict) -> dict:
    """`options` with the factorisation options (``pc_factor_*``, ``mat_mumps_*``) also given to the
    low-rank solver's own LU (``lu_*``), which alone factorises (they were silently ignored).

    The low-rank corrections need MUMPS (sparse right-hand sides): another
    ``pc_factor_mat_solver_type`` is refused here, on every rank alike (the
    options are the same everywhere), instead of failing at the first correction.
    """
    key = "pc_factor_mat_solver_type"
    solver = str(chosen.get(f"lu_{key}", chosen.get(key, "mumps")))
    if solver != "mumps":
        raise PdcoupleError(
            f"PETSc option {prefix}{key} = {solver!r}: the damage solver's low-rank corrections of "
            f"its LU need MUMPS; pass reuse_factorisation=False to factorise with {solver!r} at "
            "every Newton iteration"
        )
    inner = {f"lu_{k}": v for k, v in chosen.items() if k.startswith(FACTOR_KEYS) and f"lu_{k}" not in chosen}
    return {**(options or {}), **inner}


def _mark_used(prefix: str, keys) -> None:
    """Read `keys` (the lowrank_* options, the factorisation options given to the inner LU as
    lu_*) in the database, so that PETSc counts them as used (-options_left named them)."""
    db = PETSc.Options(prefix)
    for key in keys:
        if db.hasName(key):
            db.getString(key)
