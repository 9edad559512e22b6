"""Load stepping with automatic step control for :class:`~pdcouple.nonlinear.DamageProblem`.

The load factor goes from 0 to ``max_load`` in ``steps`` equal increments.
A step whose SNES solve diverges, or that breaks more than ``max_broken``
bonds (while the increment can still be halved), is undone and retried with
half the increment; after an easy step (few Newton iterations) the increment
grows back towards the nominal one.
With PMB bonds the load is held while solve -> break over-stretched bonds is
repeated until no bond exceeds s0 (``sequential=True`` breaks only the most
stretched bond per solve: the sequentially linear scheme).

Displacement or force control is the same thing here: the load factor scales
the Dirichlet values and the external forces together.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from mpi4py import MPI

from . import _dolfinx as dfx
from .errors import ConvergenceError, PdcoupleError, check_integer, check_positive, is_finite_number

if TYPE_CHECKING:
    from .nonlinear import DamageProblem

# sequential PMB breaks the bonds within this relative distance of the largest s / s0 together
SEQUENTIAL_TIE = 1e-9


# what a convergence failure adds when a damage relaxation past the limit point was tried too
RELAX_FAILED = (
    "; a damage relaxation past the limit point, to {where}, did not converge either (the residual is its)"
)


@dataclass
class StepControl:
    """Parameters of the load stepping.

    Attributes:
        steps: nominal number of equal increments up to `max_load`.
        max_load: final load factor.
        min_fraction: smallest increment, as a fraction of the nominal one.
        growth: increment growth factor after an easy step.
        easy_iterations: Newton iterations at or below which a step is easy.
        max_broken: undo and cut a step breaking more bonds than this, down to the smallest
            increment (`min_fraction`), where such a step is accepted (None: no limit).
        sequential: PMB only: break only the most stretched bond per solve (and those within
            :data:`SEQUENTIAL_TIE` of it: the ties of a symmetric body, whose order round-off and
            so the partition would decide).
        max_rounds: PMB break-and-solve rounds allowed at one load level.
        relax_overshoot: softening laws: where even the smallest step fails, the
            damage is relaxed at this many smallest steps past the last state.
    """

    steps: int = 60
    max_load: float = 1.0
    min_fraction: float = 1.0 / 64
    growth: float = 1.5
    easy_iterations: int = 4
    max_broken: int | None = None
    sequential: bool = False
    max_rounds: int = 100000
    relax_overshoot: float = 8.0

    def __post_init__(self):
        integer = isinstance(self.steps, (int, np.integer)) and not isinstance(self.steps, bool)
        if not (integer and self.steps > 0):
            raise PdcoupleError(f"parameter steps = {self.steps!r} (load steps) must be an integer > 0")
        check_positive("max_load", self.max_load, error=PdcoupleError)  # not a MaterialError
        check_positive("min_fraction", self.min_fraction, error=PdcoupleError)
        if self.min_fraction > 1.0:
            raise PdcoupleError(f"parameter min_fraction = {self.min_fraction!r} must be <= 1")
        check_positive("relax_overshoot", self.relax_overshoot, error=PdcoupleError)
        check_integer("easy_iterations", self.easy_iterations, 0)
        check_integer("max_rounds", self.max_rounds, 1)
        if self.max_broken is not None:
            check_integer("max_broken", self.max_broken, 0)
        if not (is_finite_number(self.growth) and self.growth >= 1.0):
            raise PdcoupleError(f"parameter growth = {self.growth!r} must be a finite number >= 1")


@dataclass
class StepRecord:
    step: int
    load: float
    displacement: float
    reaction: float
    broken: int
    new_broken: int
    newton: int
    solves: int
    residual: float
    cuts: int
    elapsed: float
    imbalance: float = 0.0
    # energies (N m) since the start: NaN in the records of checkpoints written before they were
    work: float = math.nan  # done by the external forces: loads and the reactions of the conditions
    elastic_energy: float = math.nan  # u . f_int / 2: what unloading along the secant gives back
    dissipated: float = math.nan  # work - elastic_energy: spent breaking and softening bonds


@dataclass
class Curve:
    """The load history: one record per accepted step (step 0 is the unloaded state).

    Records are only ever appended; the columns are kept as they grow, so that
    writing the curve after every step costs the new step, not the whole run.
    """

    records: list[StepRecord] = field(default_factory=list)
    _table: dict[str, list] = field(default_factory=dict, init=False, repr=False, compare=False)
    _json: list[str] = field(default_factory=list, init=False, repr=False, compare=False)
    _last: StepRecord | None = field(default=None, init=False, repr=False, compare=False)

    def _sync(self) -> dict[str, list]:
        t, n = self._table, len(self._json)
        if n > len(self.records) or (n and self.records[n - 1] is not self._last):
            t.clear()  # the list was replaced or cut: start again
            self._json.clear()
            n = 0
        for r in self.records[n:]:
            for name, value in vars(r).items():
                t.setdefault(name, []).append(value)
            self._json.append(json.dumps(vars(r), default=float))
        self._last = self.records[-1] if self.records else None
        return t

    def column(self, name: str) -> np.ndarray:
        if name not in StepRecord.__dataclass_fields__:
            raise KeyError(name)
        return np.array(self._sync().get(name, []))

    def columns(self) -> dict[str, np.ndarray]:
        names = list(StepRecord.__dataclass_fields__)
        return {n: self.column(n) for n in names}

    def peak(self, before_load: float | None = None) -> tuple[float, float]:
        """(peak reaction, displacement at the peak), of the steps below load factor `before_load`
        if given (the crack reaching the PD-FEM interface, say: the load beyond it is not the model's).

        The peak is the largest reaction in the direction of the first one (the elastic response):
        a reaction that later reverses (a fresh user's beam, past the PD-FEM interface: -1561 N at
        its peak, +1875 N later) is not a larger peak."""
        records = self.records
        if before_load is not None:
            records = [r for r in records if r.load < before_load * (1 - 1e-12)]
        if not records:
            return 0.0, 0.0
        R = np.array([r.reaction for r in records], dtype=float)
        first = np.flatnonzero(np.abs(R) >= 1e-3 * np.abs(R).max())  # not a round-off's sign
        sign = np.sign(R[first[0]]) if len(first) else 1.0
        k = int(np.argmax(sign * R))
        return float(records[k].reaction), float(records[k].displacement)

    def as_dicts(self) -> list[dict]:
        return [dict(vars(r)) for r in self.records]

    def to_json(self) -> str:
        """The records as a JSON array of objects (numpy integers as floats), as checkpoints store them."""
        self._sync()
        return "[" + ", ".join(self._json) + "]"


class LoadStepper:
    """Drive a damage problem through the load history.

    Args:
        problem: the :class:`~pdcouple.nonlinear.DamageProblem`.
        control: :class:`StepControl`.
        reaction: Dirichlet condition label whose reaction is recorded.
        component: 0 (x) or 1 (y) of that reaction.
        displacement: load-point displacement at a load factor (default: the factor).
        on_step: ``f(stepper, record)`` after each accepted step (writers).
        progress: ``f(record, fraction_done)`` printing a line (rank 0), or None.
        checkpoint: a :class:`~pdcouple.checkpoint.Checkpoint` written after
            every accepted step (before `on_step`).
    """

    def __init__(
        self,
        problem: DamageProblem,
        control: StepControl | None = None,
        *,
        reaction: str,
        component: int = 1,
        displacement: Callable[[float], float] | None = None,
        on_step=None,
        progress=None,
        checkpoint=None,
    ):
        self.problem = problem
        self.control = control or StepControl()
        if reaction not in problem.constraints.labels:
            raise PdcoupleError(
                f"reaction {reaction!r} is not a Dirichlet condition; labels: {problem.constraints.labels}"
            )
        if isinstance(component, bool) or component not in (0, 1):
            raise PdcoupleError(f"parameter component = {component!r} must be 0 (x) or 1 (y)")
        self.reaction, self.component = reaction, component
        self.displacement = displacement or (lambda lam: lam)
        self._displaced = displacement is not None  # else the "displacement" is the load factor
        if self._displaced:
            note = displacement_note(problem, reaction, component, self.displacement, self.control.max_load)
            problem.warn_once("displacement", note)
        self.on_step, self.progress, self.checkpoint = on_step, progress, checkpoint
        self.curve = Curve()
        self.increment = self.control.max_load / self.control.steps
        self.newton_total = 0
        self.solves_total = 0
        self.relaxed = 0
        self.t0 = time.perf_counter()
        self.elapsed_before = 0.0
        self.work = 0.0  # external work up to the last accepted step
        self._accepted = None  # (external forces, displacement) of that step, owned dofs
        self._last, self._work_try = None, 0.0  # the same of the try's last converged solve, its work

    @property
    def nominal(self) -> float:
        return self.control.max_load / self.control.steps

    def _record(self, step, new, newton, solves, residual, cuts) -> StepRecord:
        p = self.problem
        r = p.residual_force()
        balance = p.out_of_balance(r)
        R = balance["reactions"][self.reaction][self.component]
        u = self._displacement()
        elastic = 0.5 * p.comm.allreduce(float(np.dot(u, r + self._applied())))
        # a run started on a loaded problem: what it holds counts as work done before, none of it
        # dissipated (a review's problem solved at 0.3 first began at -4.2e-4 J dissipated)
        work = self.work + self._work_try if step else elastic
        self.work, self._accepted, self._work_try = work, (self._external_force(r), u), 0.0
        # the largest stored energy of the run so far, a resumed run's too (from its curve)
        stored = (abs(r.elastic_energy) for r in self.curve.records if math.isfinite(r.elastic_energy))
        largest = max(max(stored, default=0.0), abs(elastic))
        note = negative_energy_note(step, elastic, largest)
        if note:
            p.warn_once("negative energy", note)
        rec = StepRecord(
            step,
            p.load,
            float(self.displacement(p.load)),
            R,
            p.broken,
            new,
            newton,
            solves,
            residual,
            cuts,
            self.elapsed_before + time.perf_counter() - self.t0,
            balance["relative"],
            work,
            elastic,
            work - elastic,
        )
        self.curve.records.append(rec)
        return rec

    # --- energies: the external work, step by step ----------------------------------------
    # Trapezoids between converged states. Exact for PMB: the bonds are linear during each solve
    # (the boundary data move linearly from the last state) and break between solves, at fixed
    # boundary values, where only the applied loads do work; second order in the step for softening.
    def _displacement(self) -> np.ndarray:
        return dfx.function_vector(self.problem.u).getArray(readonly=True).copy()

    def _applied(self) -> np.ndarray:
        p = self.problem
        return p.load * p.f_ext.getArray(readonly=True)

    def _external_force(self, r: np.ndarray | None = None) -> np.ndarray:
        """The applied loads, and the reactions' counterparts at the constrained dofs (owned dofs):
        f_int there (`r`: the residual f_int - f_ext if at hand)."""
        p = self.problem
        F = self._applied().copy()
        c = p.op.constrained
        F[c] += p.residual_force()[c] if r is None else r[c]
        return F

    def _begin_try(self) -> None:
        if self._accepted is None:  # resumed: the state the checkpoint restored
            self._accepted = (self._external_force(), self._displacement())
            self.work = self.curve.records[-1].work if self.curve.records else 0.0
        self._last, self._work_try = self._accepted, 0.0

    def _advance(self, moved: bool = True) -> None:
        """Add the work from the try's last converged state to the current one; `moved`: the
        boundary values moved in between (else only the applied loads do work)."""
        F_last, u_last = self._last
        u = self._displacement()
        F = self._external_force() if moved else self._applied()
        work = 0.5 * np.dot(F_last + F, u - u_last) if moved else np.dot(F, u - u_last)
        self._work_try += self.problem.comm.allreduce(float(work))
        self._last = (F, u)

    def _hold(self, target: float) -> tuple[bool, int, int, int, float]:
        """Solve at `target` and, for breaking laws, break and re-solve until stable.

        Returns (ok, newly broken, Newton iterations, solves, residual).
        """
        p, c = self.problem, self.control
        res = p.solve(target)
        newton, solves, new = res.iterations, 1, 0
        if not res.converged:
            return False, 0, newton, solves, res.residual
        self._advance(moved=True)
        breaking = p.law.brittle  # break and solve again in rounds (a law named otherwise too)
        for _ in range(c.max_rounds):
            if not breaking:
                new = p.commit()
                return not self._too_many(new), new, newton, solves, res.residual
            # Sequential: only the globally most stretched bond (pair) breaks per solve, with those
            # tied with it to round-off (a symmetric body's mirror bonds): which of a tie came first
            # followed the partition (1 rank peaked 6 % above 2 and 3, review)
            worst = p.worst_excess() * (1.0 - SEQUENTIAL_TIE) if c.sequential else 1.0
            n = p.commit(min_ratio=worst) if worst > 0 else p.commit(min_ratio=np.inf)
            new += n
            if n == 0:
                return True, new, newton, solves, res.residual
            if self._too_many(new):
                return False, new, newton, solves, res.residual
            res = p.solve(target)
            newton, solves = newton + res.iterations, solves + 1
            if not res.converged:
                return False, new, newton, solves, res.residual
            self._advance(moved=False)
        raise ConvergenceError(
            f"more than {c.max_rounds} break-and-solve rounds at {self._where(target)}; "
            f"last residual norm {res.residual:.3e}"
        )

    def _relax(self, target: float):
        """The damage relaxation at `target` (see :meth:`DamageProblem.relax`)."""
        return self.problem.relax(target)

    @property
    def _min_step(self) -> float:
        return self.nominal * self.control.min_fraction

    def _too_many(self, new: int) -> bool:
        """More bonds broke than `max_broken` allows, and the step can still be cut."""
        limit = self.control.max_broken
        can_cut = self.increment * 0.5 >= self._min_step * (1 - 1e-12)
        return limit is not None and new > limit and can_cut

    def run(self) -> Curve:
        """Step to the final load; raises ConvergenceError (after on_step of the last good step).

        A step's warnings (the crack at the PD-FEM interface, a part cut free) are given when the
        step is accepted: a rejected try warns of nothing.
        """
        with self.problem.notes_held():
            return self._run()

    def _run(self) -> Curve:
        p, c = self.problem, self.control
        if not self.curve.records:
            rec = self._record(0, 0, 0, 0, 0.0, 0)
            self._after(rec)
        step = self.curve.records[-1].step
        while p.load < c.max_load * (1 - 1e-12):
            cuts = 0
            while True:
                # the last step lands on max_load exactly (not a round-off short of it)
                target = p.load + self.increment
                target = c.max_load if target >= c.max_load * (1 - 1e-9) else target
                snap = p.snapshot()
                self._begin_try()
                try:
                    ok, new, newton, solves, residual = self._hold(target)
                except ConvergenceError as err:  # back to the last accepted step, which the writers hold
                    p.restore(snap)
                    raise ConvergenceError(f"step {step + 1}: {err}") from err
                self.newton_total += newton
                self.solves_total += solves
                if ok:
                    break
                p.restore(snap)
                cuts += 1
                relaxed = None  # the load factor a damage relaxation was tried to, if one was
                if self.increment * 0.5 < self._min_step * (1 - 1e-12) and not p.law.smooth:
                    # Smallest step and still no convergence: the branch turns back here and
                    # the state jumps. Relax a little past the limit point: right at it the
                    # relaxation crawls (the lost equilibrium is a bottleneck).
                    relaxed = min(p.load + c.relax_overshoot * self._min_step, c.max_load)
                    self._begin_try()
                    res = self._relax(relaxed)
                    self.newton_total += res.iterations
                    ok, new, newton, solves, residual = res.converged, 0, res.iterations, 1, res.residual
                    if ok:
                        self._advance(moved=True)  # a trapezoid over the jump: an estimate
                        new = p.count(p.state.broken) - p.count(snap[1].broken)
                        self.relaxed += 1
                        break
                    p.restore(snap)
                self.increment *= 0.5
                if self.increment < self._min_step * (1 - 1e-12):
                    raise ConvergenceError(
                        f"step {step + 1}: no convergence at {self._where(target)} after {cuts} "
                        f"cut(s) of this step, to an increment of {2 * self.increment:.6g} of the load "
                        f"factor (halved again it would be below the smallest allowed, "
                        f"{self._min_step:.6g}{self._relax_failed(relaxed)}); last residual norm "
                        f"{residual:.3e}{self._force_control_hint()}"
                    )
            step += 1
            p.release_notes()
            rec = self._record(step, new, newton, solves, residual, cuts)
            if cuts == 0 and newton <= c.easy_iterations * solves:
                self.increment = min(self.increment * c.growth, self.nominal)
            self._after(rec)
        return self.curve

    def _relax_failed(self, relaxed: float | None) -> str:
        """The failure message's note of a damage relaxation tried at the smallest step, if one was."""
        return "" if relaxed is None else RELAX_FAILED.format(where=self._where(relaxed))

    def _force_control_hint(self) -> str:
        """Why a run under loads alone can stop at its peak (collective: every rank raises together).

        A fresh user pulled a plate by a traction beyond its strength: the run stopped at the
        limit load with "no convergence" and nothing said that force control cannot pass a peak.
        """
        p = self.problem
        moves = p.comm.allreduce(int(np.any(p.constraints.values != 0.0)), op=MPI.MAX)
        if moves or not p.f_ext.norm() > 0.0:
            return ""
        return (
            "; the load factor scales forces only (no imposed displacement moves): past a limit "
            "load, the peak, there is no equilibrium under force control; impose a displacement "
            "to follow the curve past it"
        )

    def _where(self, load: float) -> str:
        """A load level in a message: the factor, and the displacement where one was given."""
        at = f"load factor {load:.6g}"
        return f"{at} (displacement {self.displacement(load):.6g})" if self._displaced else at

    def state_dict(self) -> dict:
        return {
            "increment": self.increment,
            "newton_total": self.newton_total,
            "solves_total": self.solves_total,
            "elapsed": self.elapsed_before + time.perf_counter() - self.t0,
        }

    def load_state_dict(self, d: dict, curve: list[dict]) -> None:
        self.increment = d["increment"]
        self.newton_total, self.solves_total = d["newton_total"], d["solves_total"]
        self.elapsed_before, self.t0 = d["elapsed"], time.perf_counter()
        self.curve = Curve([StepRecord(**r) for r in curve])

    def resume(self) -> bool:
        """Restore from the checkpoint if there is one; True if resumed."""
        if self.checkpoint is None or not self.checkpoint.exists(self.problem.comm):
            return False
        self.checkpoint.load(self)
        return True

    def _after(self, rec: StepRecord) -> None:
        if self.checkpoint is not None:
            self.checkpoint.save(self)
        if self.on_step is not None:
            self.on_step(self, rec)
        if self.progress is not None:
            self.progress(rec, self.problem.load / self.control.max_load)


# relative to the largest stored energy of the run: below it, round-off of a nearly unloaded body
NEGATIVE_ENERGY = 1e-6


def displacement_note(problem, reaction: str, component: int, displacement, max_load: float) -> str | None:
    """The warning (the same on every rank) when the curve's displacement at the last load factor is
    neither the one the reaction's own condition imposes there nor its motion relative to another
    condition's (two grips pulled apart), else None (collective).

    Checked where that condition imposes one non-zero value on all its nodes in the reaction's
    component (a grip, a platen); signs are the caller's convention. A fresh user's curve came out
    four times too soft: ``displacement=lambda lam: lam * 4e-5`` with ``uy = 1e-5`` imposed.
    """
    cons = problem.constraints
    values = [_uniform_value(problem.comm, cons, k, component) for k in range(len(cons.labels))]
    own = values[cons.labels.index(reaction)]
    if own is None or own == 0.0:
        return None  # nothing imposed there, or not one value (a rotation, a support)
    given = float(displacement(max_load))
    accepted = {abs(max_load * (own - other)) for other in values if other is not None} | {
        abs(max_load * own)
    }
    if any(abs(abs(given) - a) <= 1e-6 * a for a in accepted):
        return None
    imposed = max_load * own
    return (
        f"the curve's displacement at load factor {max_load:g} is {given:.6g}, but condition {reaction!r}, "
        f"whose reaction is the curve's force, imposes u{'xy'[component]} = {imposed:.6g} there: the "
        f"curve's displacement axis is {abs(given / imposed):.4g} times the imposed one (its stiffness "
        f"the inverse); give displacement=lambda lam: lam * {abs(own):.6g} (or its negative, or the "
        "motion relative to another condition's), unless the curve shows another quantity on purpose "
        "(another unit, a strain, a gauge's reading)"
    )


def _uniform_value(comm, cons, k: int, component: int) -> float | None:
    """The value condition `k` imposes on all its nodes in `component` at load factor 1, or None if
    it imposes none there or not one value (collective)."""
    mine = (cons.owner == k) & (cons.dofs % 2 == component)
    v = cons.values[mine]
    lo = comm.allreduce(float(v.min()) if len(v) else math.inf, op=MPI.MIN)
    hi = comm.allreduce(float(v.max()) if len(v) else -math.inf, op=MPI.MAX)
    return lo if math.isfinite(lo) and lo == hi else None


def negative_energy_note(step: int, elastic: float, largest: float) -> str | None:
    """The warning when an accepted step's stored energy (half of u . f_int) is negative, else None.

    A body of bonds and elements stores no negative energy. A fresh user's plate under force
    control, past the step its crack reached the PD-FEM interface, went on to -0.30 J stored and
    -0.98 J of work, shortened under tension, and was accepted for 50 more steps: the interface's
    unbalanced forces had driven the solution where no state of the model is.
    """
    if not (elastic < -NEGATIVE_ENERGY * largest):
        return None
    return (
        f"the stored (elastic) energy is negative at step {step} ({elastic:.4g}, half of u . f_int): no "
        "state of the model has that, so the solution is no longer the model's. Damage at the PD-FEM "
        "interface is the usual cause: its unbalanced forces can drive the body anywhere (under force "
        "control most); read the results of the steps before it and extend the PD zone"
    )
