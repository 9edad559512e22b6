"""Crack growth with a PD zone that follows the crack.

The run starts from a small PD zone (e.g. a few horizons around a notch or
crack tip) inside a larger candidate region. After every converged load step
the growth criterion (:mod:`pdcouple.growth`) picks the FEM nodes the crack
is approaching; their cells (with a margin) turn PD, the model, the bond
arrays and the matrices are rebuilt for the grown zone (families of existing
PD nodes are kept, :mod:`pdcouple.zone`), the bond history is carried over,
and the step is solved again at the same load, until the zone stops growing.

Carrying the history over:

* a bond that existed keeps its history (largest stretch, broken, damage);
* a new bond j -> i of a node j that turned PD takes the history of the
  reverse bond i -> j when i was PD already: it is the same physical bond
  (a PD-FEM bond broken before j turned PD stays broken);
* other new bonds start intact, except those an initial crack cuts.

:class:`AdaptiveProblem` is a :class:`~pdcouple.nonlinear.DamageProblem`
that can grow its zone in place (the same object, so a
:class:`~pdcouple.stepping.LoadStepper` keeps working with it);
:class:`AdaptiveStepper` adds the growth rounds to every load step;
:func:`run_adaptive` writes fields, curve and progress around it.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from . import _dolfinx as dfx
from .bcs import Dirichlet, Load
from .cracks import crack_cuts
from .errors import ConvergenceError, MaterialError, PdcoupleError, raise_on_all
from .growth import Decision, Growth, decide
from .io import to_builtin
from .laws import BondLaw, BondState
from .linear import DEFAULT_PREFIX
from .nonlinear import DamageProblem
from .runner import (
    FINGERPRINT_KEYS,
    Run,
    RunResult,
    check_fingerprint,
    curve_columns,
    interface_summary,
    run_steps,
)
from .stepping import LoadStepper
from .zone import AdaptiveModel


class OutsideRegionError(RuntimeError):
    """The growth criterion asks for nodes outside the candidate region and the run was told to stop."""


def _print_on_root(comm, text: str) -> None:
    if comm.rank == 0:
        print(text, flush=True)


def bond_keys(model) -> np.ndarray:
    """Key gi * N + gj of every local bond (N = global node count)."""
    fam = model.family
    if fam is None:
        return np.zeros(0, dtype=np.int64)
    N = np.int64(model.n_nodes)
    return fam.global_index[fam.i].astype(np.int64) * N + fam.global_index[fam.j].astype(np.int64)


def carry_history(
    model, keys: np.ndarray, state: BondState, keys_old: np.ndarray, state_old: BondState, pd_old: np.ndarray
) -> None:
    """Give the bonds of `model` the history of the bonds of an earlier zone (collective).

    Args:
        model: the current model; `state` (its bonds, keys `keys`) starts fresh.
        keys_old, state_old: the bonds of the earlier zone, on this rank.
        pd_old: global numbers of the earlier zone's PD nodes (sorted, every rank).
    """
    comm, N = model.comm, np.int64(model.n_nodes)
    hit, src = _match(keys, keys_old)
    _copy(state, hit, state_old, src)
    # Reverse bonds: i -> j held (maybe elsewhere) for nodes j that turned PD since.
    gj_old = keys_old % N
    new_pd = np.setdiff1d(model.pd_nodes_global, pd_old)
    send = np.flatnonzero(np.isin(gj_old, new_pd))
    rev_keys = gj_old[send] * N + keys_old[send] // N  # the key j -> i of the reverse bond
    parts = comm.allgather((rev_keys, state_old.smax[send], state_old.broken[send], state_old.damage[send]))
    rk = np.concatenate([p[0] for p in parts])
    if len(rk) == 0:
        return
    got = BondState(
        np.concatenate([p[1] for p in parts]),
        np.concatenate([p[2] for p in parts]),
        np.zeros(len(rk), bool),
        np.concatenate([p[3] for p in parts]),
    )
    todo = np.flatnonzero(~hit)
    hit2, src2 = _match(keys[todo], rk)
    mask = np.zeros(len(keys), bool)
    mask[todo[hit2]] = True
    _copy(state, mask, got, src2)


def _rows_in(rows: np.ndarray, pool: np.ndarray) -> np.ndarray:
    """Mask of the rows of `rows` (n, k) that are rows of `pool` (m, k), integer arrays."""
    if len(pool) == 0 or len(rows) == 0:
        return np.zeros(len(rows), bool)
    k = rows.shape[1]
    as_one = lambda a: np.ascontiguousarray(a, dtype=np.int64).view(np.dtype((np.void, 8 * k))).ravel()  # noqa: E731
    return np.isin(as_one(rows), as_one(pool))


def _match(keys: np.ndarray, pool: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mask of `keys` found in `pool` and their positions there."""
    if len(pool) == 0 or len(keys) == 0:
        return np.zeros(len(keys), bool), np.zeros(0, dtype=np.int64)
    order = np.argsort(pool, kind="stable")
    pos = np.minimum(np.searchsorted(pool[order], keys), len(pool) - 1)
    hit = pool[order][pos] == keys
    return hit, order[pos[hit]]


def _copy(state: BondState, mask: np.ndarray, src_state: BondState, src: np.ndarray) -> None:
    state.smax[mask] = np.maximum(state.smax[mask], src_state.smax[src])
    state.broken[mask] |= src_state.broken[src]
    state.damage[mask] = np.maximum(state.damage[mask], src_state.damage[src])


class AdaptiveProblem(DamageProblem):
    """A damage problem whose PD zone grows where the growth criterion asks.

    Args:
        model: an :class:`~pdcouple.zone.AdaptiveModel`.
        law, bcs, loads, cracks, no_fail, petsc_options, prefix,
            reuse_factorisation, secant_fallback: as for
            :class:`~pdcouple.nonlinear.DamageProblem`.
        growth: the :class:`~pdcouple.growth.Growth` criterion.

    Attributes:
        initial_cut: per local bond of the current zone, cut by an initial crack.
        events: one dict per growth (load, nodes and cells added, PD nodes after).
    """

    # damage reaching the zone's edge grows the zone: the interface is checked after the growth
    # (AdaptiveStepper), at the commit it would come before the growth that answers it
    _interface_at_commit = False

    def __init__(
        self,
        model: AdaptiveModel,
        law: BondLaw | None = None,
        bcs: Sequence[Dirichlet] = (),
        loads: Sequence[Load] = (),
        *,
        growth: Growth | None = None,
        cracks: Sequence[Sequence[tuple[float, float]]] = (),
        no_fail: tuple[Sequence, float] | None = None,
        petsc_options: dict | None = None,
        prefix: str = DEFAULT_PREFIX,
        reuse_factorisation: bool = True,
        secant_fallback: bool = False,
    ):
        if not isinstance(model, AdaptiveModel):
            raise PdcoupleError("an AdaptiveProblem needs an AdaptiveModel (pdcouple.zone.AdaptiveModel)")
        self.growth = growth if growth is not None else Growth()
        self._setup = (
            law,
            list(bcs),
            list(loads),
            {
                "cracks": cracks,
                "no_fail": no_fail,
                "petsc_options": petsc_options,
                "prefix": prefix,
                "reuse_factorisation": reuse_factorisation,
                "secant_fallback": secant_fallback,
            },
        )
        self._before = {"relaxations": 0, "secant_solves": 0, "factorisations": 0}
        self.events: list[dict] = []
        self.rebuild_time = 0.0
        s0 = self.growth.critical_stretch or getattr(law, "s0", None)
        if self.growth.strain_fraction is not None and s0 is None:
            raise MaterialError("the strain criterion needs a critical stretch: Growth(critical_stretch=...)")
        self.s0 = s0
        self._start(model)
        self.initial_pd_nodes = model.n_pd

    def _start(self, model: AdaptiveModel) -> None:
        law, bcs, loads, kw = self._setup
        DamageProblem.__init__(self, model, law, bcs, loads, **kw)
        self._keys = bond_keys(model)
        self._pd_global = model.pd_nodes_global

    # --- growth -----------------------------------------------------------------------
    def decide(self) -> Decision:
        """Apply the growth criterion to the current (converged) state (collective)."""
        return decide(self, self.growth, self.initial_cut, self.s0)

    def grow(self, decision: Decision) -> dict:
        """Turn the decided cells PD, rebuild, carry the state over (collective); returns the event."""
        n_before = self.model.n_pd
        self._grow_to(decision.cells)
        new_model = self.model
        event = {
            "load": self.load,
            "generation": new_model.generation,
            "cells_added": decision.n_cells,
            "nodes_added": new_model.n_pd - n_before,
            "n_pd_nodes": new_model.n_pd,
            "n_bonds": new_model.n_bonds,
            "asking_nodes": len(decision.asking),
            "by_strain": decision.by_strain,
            "by_damage": decision.by_damage,
            "max_strain_ratio": decision.max_strain_ratio,
        }
        self.events.append(event)
        return event

    def _grow_to(self, cells: np.ndarray) -> None:
        """Turn the local `cells` PD, rebuild, carry the state over (collective)."""
        t0 = time.perf_counter()
        old = self.model
        new_model = old.grow(cells)
        raise_on_all(
            self.comm,
            None
            if np.array_equal(new_model.nodes.global_index, old.nodes.global_index)
            else "the grown model numbers its nodes differently",
            PdcoupleError,
        )
        u = dfx.function_array(self.u).copy()
        keys, pd_old, state = self._keys, self._pd_global, self.state.copy()
        saved = (self.load, self._converged_residual, self._scale)
        self._before["relaxations"] += self.relaxations
        self._before["secant_solves"] += self.secant_solves
        self._before["factorisations"] += self._lowrank.factorisations if self._lowrank else 0
        self.destroy()
        hook, iterations = self.on_iteration, self._iterations  # a run's progress lines go on (review)
        self._start(new_model)
        self.on_iteration, self._iterations = hook, iterations
        self.relaxations, self.secant_solves = self._before["relaxations"], self._before["secant_solves"]
        self._before["relaxations"] = self._before["secant_solves"] = 0
        dfx.assign(self.u, u)
        self.load, self._converged_residual, self._scale = saved
        carry_history(new_model, self._keys, self.state, keys, state, pd_old)
        self._cache = None
        self.rebuild_time += time.perf_counter() - t0

    # --- checkpoints ----------------------------------------------------------------
    def _cell_keys(self) -> np.ndarray:
        """Per local cell, the sorted mesh-file indices of its nodes: a key independent of the partition."""
        nodes = self.model.nodes
        key = dfx.input_node_index(self.model.domain.mesh, nodes.cells)
        return np.sort(key[nodes.cells], axis=1)

    def zone_fingerprint(self) -> dict:
        """The candidate region and the current zone, independent of the partition (collective).

        Counts and a digest of the sorted cell keys of each: the model's counts
        do not tell two regions (or two zones) of the same size apart.
        """
        n = dfx.num_owned(self.model.domain.mesh, 2)
        keys = self._cell_keys()[:n]
        out = {"candidate": list(self.model.candidate)}
        for name, mask in (("region", self.model.region[:n]), ("zone", self.model.pd_cell[:n])):
            cells = np.concatenate(self.comm.allgather(keys[mask])).reshape(-1, keys.shape[1])
            cells = cells[np.lexsort(cells.T[::-1])]
            out[name] = {
                "cells": len(cells),
                "sha256": hashlib.sha256(cells.astype("<i8").tobytes()).hexdigest(),
            }
        return out

    def checkpoint_arrays(self) -> dict[str, np.ndarray]:
        """What a checkpoint keeps of the zone: the keys of this rank's owned PD cells."""
        n = dfx.num_owned(self.model.domain.mesh, 2)
        return {"pd_cells": self._cell_keys()[:n][self.model.pd_cell[:n]]}

    def restore_checkpoint_arrays(self, arrays: Mapping[str, np.ndarray]) -> None:
        """Grow the zone to the PD cells of a checkpoint (collective; before its bond history is read)."""
        keys = self._cell_keys()
        cells = np.flatnonzero(_rows_in(keys, arrays["pd_cells"]) & ~self.model.pd_cell)
        if self.comm.allreduce(len(cells)):
            self._grow_to(cells)

    def state_dict(self) -> dict:
        """:meth:`DamageProblem.state_dict` and the zone's history (growths, counts)."""
        zone = {
            "events": self.events,
            "generation": self.model.generation,
            "rebuild_time": self.rebuild_time,
        }
        return {**super().state_dict(), "adaptive": to_builtin(zone)}

    def load_state_dict(self, d: dict) -> None:
        super().load_state_dict(d)
        zone = d["adaptive"]
        self.events = list(zone["events"])
        self.model.generation = zone["generation"]
        self.rebuild_time = zone["rebuild_time"]
        done = d.get("factorisations") or zone.get("factorisations") or 0  # (in the zone until stop 18)
        self._before["factorisations"] = done - (self._lowrank.factorisations if self._lowrank else 0)

    @property
    def factorisations(self) -> int | None:
        """LU factorisations of all zones so far; None without the low-rank solver (as
        :attr:`DamageProblem.factorisations`)."""
        if self._lowrank is None and not self._before["factorisations"]:
            return None
        return self._before["factorisations"] + (self._lowrank.factorisations if self._lowrank else 0)

    # --- snapshots across zones -------------------------------------------------------
    def snapshot(self) -> list:
        """The state of :meth:`DamageProblem.snapshot` (same items first) and the zone it belongs to."""
        return [*super().snapshot(), self.model.generation, self._keys, self._pd_global]

    def restore(self, snap: list) -> None:
        """Go back to a snapshot; one of an earlier zone keeps the grown zone and maps its history.

        The snapshot is then rewritten as one of the current zone (its items
        describe the same state), so whoever holds it can compare bond arrays.
        """
        generation, keys, pd_old = snap[-3:]
        if generation == self.model.generation:
            return super().restore(tuple(snap[:-3]))
        u, state = snap[:2]
        dfx.assign(self.u, u)
        fresh = BondState.intact(len(self._keys))
        if self.model.family is not None:
            fresh.broken |= crack_cuts(self.model, self.cracks)
            fresh.no_fail[:] = self.state.no_fail
            fresh.damage[:] = fresh.broken
        carry_history(self.model, self._keys, fresh, keys, state, pd_old)
        st = self.state
        st.smax[:], st.broken[:], st.damage[:] = fresh.smax, fresh.broken, fresh.damage
        self._restore_scalars(snap)
        snap[:] = self.snapshot()

    def summary(self) -> dict:
        """Counts of the adaptive zone (identical on every rank)."""
        m = self.model
        return {
            "n_pd_nodes": m.n_pd,
            "initial_pd_nodes": self.initial_pd_nodes,
            "region_nodes": m.region_nodes,
            "generations": m.generation,
            "growths": len(self.events),
            "rebuild_time_s": self.rebuild_time,
            "growth": self.growth.parameters(),
        }


class AdaptiveStepper(LoadStepper):
    """A :class:`~pdcouple.stepping.LoadStepper` that grows the PD zone after every converged step.

    Args:
        problem: the :class:`AdaptiveProblem`.
        notify: ``f(text, always=False)`` for growth and region-edge messages (default: print on
            rank 0); `always` marks those that say why the run stops (printed also when quiet).
        on_grow: ``f(stepper, event)`` after each growth (e.g. relabel a field writer).
        **kwargs: as for :class:`~pdcouple.stepping.LoadStepper`.

    Attributes:
        pd_nodes: PD node count of every record of the curve.
        outside: one dict per load level where new nodes outside the candidate region asked.
    """

    def __init__(self, problem: AdaptiveProblem, control=None, *, notify=None, on_grow=None, **kwargs):
        super().__init__(problem, control, **kwargs)
        self.notify = notify or (lambda text, always=False: _print_on_root(problem.comm, text))
        self.on_grow = on_grow
        self.pd_nodes: list[int] = []
        self.outside: list[dict] = []
        self._seen_outside = np.zeros((0, 2))
        self._stop: str | None = None

    def _record(self, *args):
        rec = super()._record(*args)
        self.pd_nodes.append(self.problem.model.n_pd)
        return rec

    def state_dict(self) -> dict:
        more = {"pd_nodes": self.pd_nodes, "outside": self.outside, "stop": self._stop}
        return {**super().state_dict(), **to_builtin(more), "seen_outside": self._seen_outside.tolist()}

    def load_state_dict(self, d: dict, curve: list[dict]) -> None:
        super().load_state_dict(d, curve)
        self.pd_nodes = [int(n) for n in d["pd_nodes"]]
        self.outside, self._stop = list(d["outside"]), d["stop"]
        self._seen_outside = np.array(d["seen_outside"], dtype=float).reshape(-1, 2)

    def run(self):
        if self._stop is not None:  # resumed from the step where the run stopped at the region edge
            self.notify(f"the run stopped at the region edge before the restart: {self._stop}", always=True)
            raise OutsideRegionError(self._stop)
        return super().run()

    def _hold(self, target: float):
        p = self.problem
        ok, new, newton, solves, residual = super()._hold(target)
        rounds = 0
        while ok:  # a stop at the region edge ends the run after this step, grown as asked inside
            decision = p.decide()
            self._check_outside(decision, target)
            if decision.n_cells == 0:
                break
            rounds += 1
            if rounds > p.growth.max_rounds:
                raise ConvergenceError(
                    f"the PD zone grew {p.growth.max_rounds} times at load factor {target:.6g} "
                    "and still asks to grow (raise Growth.max_rounds or the margin)"
                )
            event = p.grow(decision)
            event["displacement"] = float(self.displacement(target))
            self.notify(
                f"  PD zone +{event['nodes_added']} nodes ({event['cells_added']} cells) -> "
                f"{event['n_pd_nodes']} PD nodes at U = {event['displacement']:.4e}; solving again"
            )
            if self.on_grow is not None:
                self.on_grow(self, event)
            ok, n2, it2, s2, residual = super()._hold(target)
            new, newton, solves = new + n2, newton + it2, solves + s2
        if ok:  # after the growth: damage at the zone's edge it could not answer (stopped, not let)
            p.check_interface()
        return ok, new, newton, solves, residual

    def _relax(self, target: float):
        # no growth after a relaxation (docs/adaptive.md), but its damage at the zone's edge is named
        res = super()._relax(target)
        if res.converged:
            self.problem.check_interface()
        return res

    def _check_outside(self, decision: Decision, target: float) -> None:
        """Report (once per node) FEM nodes outside the candidate region that ask to turn PD."""
        pts = decision.outside
        if len(pts) == 0:
            return
        dx = self.problem.model.grid.dx
        seen = self._seen_outside
        new = np.ones(len(pts), bool)
        if len(seen):
            new = np.min(np.linalg.norm(pts[:, None, :] - seen[None], axis=2), axis=1) > 1e-9 * dx
        if not new.any():
            return
        fresh = pts[new]
        by_strain, by_damage = (int(n) for n in np.count_nonzero(decision.outside_criteria[new], axis=0))
        self._seen_outside = np.concatenate([seen, fresh])
        first = fresh[np.lexsort((fresh[:, 1], fresh[:, 0]))[0]]
        first = np.where(np.abs(first) < 1e-9 * dx, 0.0, first)
        stop = self.problem.growth.stop_outside
        info = {
            "load": float(target),
            "displacement": float(self.displacement(target)),
            "new_nodes": len(fresh),
            "nodes": len(pts),
            "by_strain": by_strain,  # of the new nodes, as the message
            "by_damage": by_damage,
            "first": [float(first[0]), float(first[1])],
            "stopped": stop,
        }
        self.outside.append(info)
        why = " and ".join(w for w, n in (("strain", by_strain), ("damage", by_damage)) if n)
        text = (
            f"  adaptive PD zone: {len(fresh)} more FEM node(s) outside the candidate region "
            f"{self.problem.model.candidate} ask to turn PD by the {why} criterion (first at "
            f"({first[0]:.6g}, {first[1]:.6g}) m, U = {info['displacement']:.4e}): the crack or its strain "
            "field reaches the edge of the region; "
            + ("stopping after this step" if stop else "they stay FEM (enlarge the region to let PD follow)")
        )
        self.notify(text, always=stop)
        if stop and self._stop is None:  # the first edge reached is why the run stops
            self._stop = text.strip()

    def _after(self, rec) -> None:
        super()._after(rec)
        if self._stop is not None:
            raise OutsideRegionError(self._stop)


def run_adaptive(
    problem: AdaptiveProblem,
    control,
    out: str | Path,
    *,
    fingerprint: dict | None = None,
    load_unit: str | None = None,
    **options,
) -> RunResult:
    """Run the load history of an adaptive problem, writing results under `out`.

    As :func:`~pdcouple.runner.run_steps`, whose keyword arguments it takes
    (checkpoint after every step, ``restart``, ``fields.xdmf``), with the PD
    node count of every step in ``curve.csv`` and the growth and region-edge
    messages in the progress stream. A convergence failure or a stop at the
    region edge ends the run after everything so far is written
    (``RunResult.failure`` says why). To resume, build the problem as for the
    first run (the initial zone): it grows to the checkpoint's zone before the
    bond history is read.
    """

    def configure(stepper: AdaptiveStepper, rec, progress) -> None:
        unit, length = (
            problem.model.length_unit if load_unit is None else load_unit,
            problem.model.length_unit,
        )
        rec.columns, rec.header = _columns, _HEADER.format(unit=unit, length=length)
        stepper.notify = progress.note
        stepper.on_grow = lambda *_: rec.writer.relabel(problem.model)

    driver = Run(
        AdaptiveStepper,
        configure=configure,
        stops=(ConvergenceError, OutsideRegionError),
        announced=(OutsideRegionError,),
    )
    check_fingerprint(problem.comm, fingerprint, ("growth", "zone", *FINGERPRINT_KEYS))
    fp = {"growth": problem.growth.parameters(), "zone": problem.zone_fingerprint(), **(fingerprint or {})}
    return run_steps(problem, control, out, fingerprint=fp, load_unit=load_unit, driver=driver, **options)


_HEADER = (
    "load history of an adaptive pdcouple run; displacement in {unit}, reaction in N,\n"
    "broken = physical bonds broken so far (PD-PD pairs once), newton = Newton iterations of the step,\n"
    "imbalance = |sum of internal forces| / load scale, n_pd = PD nodes after the step,\n"
    "work, elastic_energy, dissipated (N {length}): as in a fixed-zone run's curve.csv; a growth changes\n"
    "the elastic energy at a fixed displacement, and the dissipated energy by as much"
)


def _columns(stepper: AdaptiveStepper) -> dict[str, np.ndarray]:
    out = curve_columns(stepper.curve)
    out["n_pd"] = np.array(stepper.pd_nodes)
    return out


def fixed_run_summary(path: str | Path, comm) -> Path:
    """The summary.json of a fixed-zone run, given it or its directory; checked before a run (collective).

    A wrong path failed after the whole adaptive run, which then wrote no summary.
    """
    path = Path(path)
    found, message = None, None
    if comm.rank == 0:
        found = next((p for p in (path / "summary.json", path) if p.is_file()), None)
        message = f"--reference {path}: neither a summary.json nor a directory holding one"
        if found is not None:
            message = _unusable_summary(found)
    found, message = comm.bcast((found, message), root=0)
    raise_on_all(comm, message, PdcoupleError)
    return found


def check_reference(path: Path, expect: Mapping, comm) -> None:
    """Refuse a fixed-zone summary.json of another run (collective): its values of the keys of
    `expect` (say the demo, dx, horizon and bond law) must be this run's; floats to 1e-9. A key
    it does not hold is not compared (a summary written by hand, or by another code).

    A reference of another grid spacing was compared without a word (review).
    """
    message = None
    if comm.rank == 0:
        try:
            ref = json.loads(Path(path).read_text())
        except (OSError, ValueError) as err:  # changed since fixed_run_summary read it: on every rank
            ref, message = {}, f"--reference {path}: {type(err).__name__}: {err}"
        for key, value in expect.items():
            theirs = ref.get(key)
            if key in ref and not _same_value(theirs, value):
                message = (
                    f"--reference {path}: its {key} is {theirs!r}, this run's {value!r} (compare with "
                    "a fixed-zone run of the same demo, grid spacing, horizon and bond law)"
                )
                break
    raise_on_all(comm, comm.bcast(message, root=0), PdcoupleError)


def _same_value(a, b) -> bool:
    """Equal, with floats to a relative 1e-9 (a JSON round trip), in dicts and lists too."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same_value(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same_value(x, y) for x, y in zip(a, b))
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (a, b)):
        return math.isclose(a, b, rel_tol=1e-9, abs_tol=0.0)
    return a == b


def _unusable_summary(path: Path) -> str | None:
    """Why `path` is not a summary.json that compare_with_fixed can use, or None."""
    try:
        ref = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        return f"--reference {path}: not a summary.json ({type(err).__name__}: {err})"
    need = ("peak_force", "displacement_at_peak", "n_pd_nodes", "wall_time_s")
    bad = [k for k in need if not isinstance(ref, dict) or not isinstance(ref.get(k), (int, float))]
    if bad:
        return f"--reference {path}: no number {bad[0]!r} in it (a fixed-zone run's summary.json)"
    return None


def compare_with_fixed(path: str | Path, summary: Mapping) -> dict:
    """Peak, PD nodes and wall time of a fixed-zone run's summary.json against an adaptive `summary`.

    Both summaries hold ``peak_force``, ``n_pd_nodes`` and ``wall_time_s`` (the demos
    write them); the differences are adaptive / fixed - 1 and adaptive / fixed ratios, the
    time ratio of whole runs (``wall_time_before_restart_s`` added where a run was resumed).
    """
    ref = json.loads(Path(path).read_text())
    keys = ("peak_force", "displacement_at_peak", "n_pd_nodes", "wall_time_s", "ranks", "dx")
    out = {k: ref.get(k) for k in keys}
    out["file"] = str(path)
    out["peak_difference"] = summary["peak_force"] / ref["peak_force"] - 1.0
    out["pd_node_ratio"] = summary["n_pd_nodes"] / ref["n_pd_nodes"]
    # the whole run's: a resumed run's wall_time_s counts from its restart (a fresh user's 0.44 was 1.44)
    total = lambda s: s["wall_time_s"] + (s.get("wall_time_before_restart_s") or 0.0)  # noqa: E731
    out["time_ratio"] = total(summary) / total(ref)
    return out


def run_summary(problem: AdaptiveProblem, run: RunResult) -> dict:
    """What every adaptive run reports in summary.json: curve peak, zone, counts, solver work, status."""
    peak, at = run.curve.peak()
    return {
        "peak_force": peak,
        "displacement_at_peak": at,
        "n_nodes": problem.model.n_nodes,
        **problem.summary(),
        "n_bonds": problem.model.n_bonds,
        "bonds_broken": problem.broken,
        "load_steps": len(run.curve.records) - 1,
        "newton_iterations": run.stepper.newton_total,
        "solves": run.stepper.solves_total,
        "factorisations": problem.factorisations,
        "relaxations": problem.relaxations,
        **interface_summary(run),
        "growth_events": problem.events,
        "outside_region": run.stepper.outside,
        "wall_time_s": run.wall_time,
        "ranks": problem.comm.size,
        "horizon": problem.model.horizon,
        "completed": run.ok,
        "failure": run.failure,
        "resumed_from_step": run.resumed_from,
        "wall_time_before_restart_s": run.wall_time_before,
        "files": run.files,
        "stopped_at_region_edge": any(e["stopped"] for e in run.stepper.outside),
    }
