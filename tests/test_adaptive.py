"""Adaptive PD zone (issue 8): growth criterion, incremental families, history, patch test, ranks.

Small grids (dx = 2 mm, horizon 3 dx). The expected node sets are counted by
hand from the geometry or found by a plain loop over all cells; every
assertion is on gathered (global) values, so it holds on every rank.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
from _support import expect_error, read_checkpoint
from mpi4py import MPI

import pdcouple as pdc
from pdcouple import _dolfinx as dfx
from pdcouple.adaptive import AdaptiveProblem, AdaptiveStepper, OutsideRegionError, bond_keys, run_adaptive
from pdcouple.growth import Decision, Growth
from pdcouple.io import read_csv
from pdcouple.laws import PMB, Elastic
from pdcouple.model import CoupledModel
from pdcouple.runner import FINGERPRINT_KEYS
from pdcouple.stepping import StepControl
from pdcouple.zone import AdaptiveModel

COMM = MPI.COMM_WORLD
MESH = Path(__file__).resolve().parents[1] / "meshes" / "adaptive_rectangle.py"
DX = 0.002
PD_BOX = (0.016, 0.010, 0.024, 0.014)
CANDIDATE = (0.006, 0.006, 0.034, 0.018)
pytestmark = pytest.mark.mpi


def plate(comm=COMM, pd=(PD_BOX,), candidate=(CANDIDATE,), length=0.04, height=0.024, **options):
    domain = pdc.mesh_from_script(
        MESH, comm, length=length, height=height, dx=DX, pd_boxes=pd, candidate_boxes=candidate
    )
    return AdaptiveModel(domain, pdc.Material(2e11, 1 / 3), **options)


def pd_set(model) -> set:
    """Grid indices (ix, iy) of all PD nodes (every rank)."""
    nodes = model.nodes
    idx = np.rint(nodes.x[nodes.pd_owned] / DX).astype(int)
    return {tuple(p) for p in np.concatenate(model.comm.allgather(idx))}


def grid_box(x0, y0, x1, y1) -> set:
    """Grid indices of the nodes in a box given in units of dx."""
    return {(i, j) for i in range(x0, x1 + 1) for j in range(y0, y1 + 1)}


def set_displacement(problem, f) -> None:
    """u = f(x) (n, 2) on every local node."""
    U = f(problem.model.nodes.x)
    dfx.function_array(problem.u)[:] = U.ravel()


def problem_for(model, law=None, growth=None, bcs=None, **kw):
    bcs = bcs or [pdc.Dirichlet("left", ux=0.0, uy=0.0)]
    return AdaptiveProblem(model, law or Elastic(), bcs, growth=growth or Growth(critical_stretch=1.0), **kw)


# --- the growth criterion ----------------------------------------------------------------
def test_damage_criterion_adds_exactly_the_expected_nodes():
    """Node (12, 6) fully damaged, distance dx, no margin: the 2 x 2 cells around (13, 6) turn PD."""
    model = plate()
    growth = Growth(strain_fraction=None, damage_distance=1.01 * DX, damage_threshold=0.5, margin=0.0)
    problem = problem_for(model, growth=growth)
    fam = model.family
    target = np.flatnonzero(np.all(np.isclose(fam.x, [0.024, 0.012]), axis=1))
    hit = np.isin(fam.i, target) | np.isin(fam.j, target)
    problem.state.broken[hit] = True
    problem.state.damage[hit] = 1.0
    before = pd_set(model)
    decision = problem.decide()
    assert decision.by_damage == 1 and decision.by_strain == 0 and len(decision.outside) == 0
    problem.grow(decision)
    added = pd_set(problem.model) - before
    assert added == grid_box(13, 5, 14, 7)
    assert problem.model.n_pd == len(before) + 6
    problem.destroy()


def test_strain_criterion_adds_exactly_the_expected_nodes():
    """u_x = x^2 / 2: cell-centre strain = x there; with threshold 0.026 only column 13 asks."""
    model = plate()
    growth = Growth(strain_fraction=0.026, critical_stretch=1.0, margin=0.0, reach=1.01 * DX)
    problem = problem_for(model, growth=growth)
    set_displacement(problem, lambda x: np.column_stack([0.5 * x[:, 0] ** 2, 0 * x[:, 0]]))
    before = pd_set(model)
    decision = problem.decide()
    assert decision.by_strain == 3 and decision.max_strain_ratio == pytest.approx(0.027)
    problem.grow(decision)
    assert pd_set(problem.model) - before == grid_box(12, 4, 14, 8) - before
    assert len(pd_set(problem.model) - before) == 12
    problem.destroy()


def _brute_force(model, asking: np.ndarray, margin: float) -> set:
    """New PD nodes: every candidate cell (loop) with a vertex within margin of an asking node."""
    nodes = model.nodes
    x0, y0, x1, y1 = CANDIDATE
    cells = np.concatenate(model.comm.allgather(nodes.x[nodes.cells]))
    new = set()
    for xc in cells:
        centre = xc.mean(axis=0)
        if not (x0 < centre[0] < x1 and y0 < centre[1] < y1):
            continue
        if any(np.linalg.norm(v - a) <= margin + 1e-9 * DX for v in xc for a in asking):
            new |= {tuple(p) for p in np.rint(xc / DX).astype(int)}
    return new


@pytest.mark.parametrize("margin", [0.0, 1.0, 2.5])
def test_margin_takes_whole_cells(margin):
    """Grown zone = old zone + all candidate cells within the margin of the asking nodes (a loop)."""
    model = plate()
    growth = Growth(strain_fraction=0.026, critical_stretch=1.0, margin=margin * DX, reach=1.01 * DX)
    problem = problem_for(model, growth=growth)
    set_displacement(problem, lambda x: np.column_stack([0.5 * x[:, 0] ** 2, 0 * x[:, 0]]))
    before = pd_set(model)
    decision = problem.decide()
    expected = _brute_force(model, decision.asking, margin * DX) | before
    problem.grow(decision)
    assert pd_set(problem.model) == expected
    problem.destroy()


def test_no_growth_below_the_threshold():
    model = plate()
    problem = problem_for(model, growth=Growth(strain_fraction=0.5, critical_stretch=1.0))
    set_displacement(problem, lambda x: np.column_stack([0.4 * x[:, 0], 0 * x[:, 0]]))
    decision = problem.decide()
    assert decision.n_cells == 0 and decision.by_strain == 0
    assert decision.max_strain_ratio == pytest.approx(0.4)
    problem.destroy()


# --- the candidate region ----------------------------------------------------------------
SMALL_REGION = (0.014, 0.008, 0.026, 0.016)  # the PD box and one cell around it


def _uniaxial(model, strain):
    L = 0.04
    return [
        pdc.Dirichlet("left", ux=0.0, name="left"),
        pdc.Dirichlet("bottom", uy=0.0, name="bottom"),
        pdc.Dirichlet("right", ux=strain * L, name="right"),
    ]


def _edge_run(stop: bool):
    model = plate(candidate=(SMALL_REGION,))
    growth = Growth(
        strain_fraction=0.5, critical_stretch=1e-3, margin=0.0, reach=1.01 * DX, stop_outside=stop
    )
    problem = problem_for(model, growth=growth, bcs=_uniaxial(model, 1e-3))
    messages = []
    stepper = AdaptiveStepper(
        problem,
        StepControl(steps=1),
        reaction="right",
        component=0,
        notify=lambda text, always=False: messages.append(text),
    )
    return problem, stepper, messages


def test_growth_stops_at_the_region_edge_with_a_message():
    """Uniform strain above the threshold: the zone fills the region, then nodes outside ask."""
    problem, stepper, messages = _edge_run(stop=False)
    stepper.run()
    region = grid_box(7, 4, 13, 8)
    assert pd_set(problem.model) == region
    assert problem.model.n_pd == problem.model.region_nodes == 35
    assert len(stepper.outside) == 1 and stepper.outside[0]["by_strain"] > 0
    notes = [m for m in messages if "outside the candidate region" in m]
    assert len(notes) == 1 and "they stay FEM" in notes[0]
    assert len(stepper.curve.records) == 2 and stepper.pd_nodes[-1] == 35
    problem.destroy()


def test_stop_outside_ends_the_run_after_the_step():
    problem, stepper, messages = _edge_run(stop=True)
    with pytest.raises(OutsideRegionError, match="outside the candidate region"):
        stepper.run()
    assert len(stepper.curve.records) == 2  # the step was recorded before stopping
    assert stepper.outside[0]["stopped"]
    problem.destroy()


def test_the_step_that_stops_at_the_region_edge_is_grown_inside_it():
    """Nodes inside and outside the region ask in the same round: the zone still grew inside at the
    step where the run stops (it did not: the last step held a zone that asked to grow, review)."""
    region = (PD_BOX[0], PD_BOX[1], PD_BOX[2] + 2 * DX, PD_BOX[3])  # one cell more on the right only

    def run(stop):
        model = plate(candidate=(region,))
        growth = Growth(
            strain_fraction=0.5, critical_stretch=1e-3, margin=0.0, reach=1.01 * DX, stop_outside=stop
        )
        problem = problem_for(model, growth=growth, bcs=_uniaxial(model, 1e-3))
        stepper = AdaptiveStepper(
            problem, StepControl(steps=2), reaction="right", component=0, notify=lambda *a, **k: None
        )
        try:
            stepper.run()
        except OutsideRegionError:
            assert stop
        record = stepper.curve.records[1]
        out = stepper.pd_nodes[1], record.reaction, len(problem.events)
        problem.destroy()
        return out

    free, stopped = run(False), run(True)
    assert stopped[2] == free[2] == 1 and stopped[0] == free[0] > 15
    assert stopped[1] == pytest.approx(free[1], rel=1e-12)


def test_the_region_edge_message_names_the_criteria_of_the_new_nodes():
    """A node that asked by strain asks again while a new one asks by damage only: 'by the damage
    criterion', not 'strain and damage' (counted over all nodes outside, review)."""
    problem = problem_for(plate())
    messages = []
    stepper = AdaptiveStepper(
        problem, reaction=problem.constraints.labels[0], notify=lambda t, always=False: messages.append(t)
    )
    a, b = np.array([[0.0, 0.0]]), np.array([[0.002, 0.0]])
    none, no_points = np.zeros(0, dtype=np.int64), np.zeros((0, 2))
    first = Decision(none, 0, no_points, a, 1, 0, 0.6, np.array([[True, False]]))
    stepper._check_outside(first, 0.1)
    both = np.array([[True, False], [False, True]])
    stepper._check_outside(Decision(none, 0, no_points, np.vstack([a, b]), 1, 1, 0.6, both), 0.2)
    assert "1 more FEM node(s)" in messages[-1] and "by the damage criterion" in messages[-1]
    assert stepper.outside[-1]["new_nodes"] == 1 and stepper.outside[-1]["nodes"] == 2
    assert (stepper.outside[-1]["by_strain"], stepper.outside[-1]["by_damage"]) == (0, 1)
    problem.destroy()


def test_the_interface_is_checked_after_a_damage_relaxation(monkeypatch):
    """A step that ends in a relaxation bypassed the adaptive stepper's growth round and its
    interface check (commit() leaves it to the stepper): damage at the zone's edge went unnamed
    (review). The relaxation itself is stubbed: the path to it is the stepper's."""
    from pdcouple.laws import Bilinear
    from pdcouple.nonlinear import SolveResult

    problem = problem_for(plate(), law=Bilinear(1e-3, 3.0))
    stepper = AdaptiveStepper(
        problem, StepControl(steps=1, min_fraction=1.0), reaction=problem.constraints.labels[0]
    )
    checks = []
    monkeypatch.setattr(stepper, "_hold", lambda target: (False, 0, 1, 1, 1.0))  # the smallest step fails

    def relax(target):  # the state stays, the load moves on (as a relaxation that converged)
        problem.load = target
        return SolveResult(True, 3, 0.0, 2)

    monkeypatch.setattr(problem, "relax", relax)
    monkeypatch.setattr(problem, "check_interface", lambda: checks.append(problem.load))
    stepper.run()
    assert stepper.relaxed == 1 and len(checks) == 1
    problem.destroy()


def test_growth_outside_the_region_is_refused():
    model = plate()
    outside = np.flatnonzero(~model.region)
    with pytest.raises(pdc.MeshError, match="outside the candidate region"):
        model.grow(outside[:1] if COMM.rank == 0 else outside[:0])


def test_bad_growth_parameters():
    with pytest.raises(pdc.MaterialError, match="strain_fraction or damage_distance"):
        Growth(strain_fraction=None)
    with pytest.raises(pdc.MaterialError, match="margin"):
        Growth(margin=-1.0)
    with pytest.raises(pdc.MeshError, match="initial PD zone"):
        plate(pd_zone=None)


# --- families and history ----------------------------------------------------------------
def _grow_box(problem, box) -> None:
    """Grow the zone by the local region cells whose centre lies in box."""
    model = problem.model
    c = model.nodes.x[model.nodes.cells].mean(axis=1)
    inside = (c[:, 0] > box[0]) & (c[:, 0] < box[2]) & (c[:, 1] > box[1]) & (c[:, 1] < box[3])
    cells = np.flatnonzero(inside & model.region & ~model.pd_cell)
    n = COMM.allreduce(int(np.count_nonzero(cells < dfx.num_owned(model.domain.mesh, 2))))
    problem.grow(Decision(cells, n, np.zeros((0, 2)), np.zeros((0, 2)), 0, 0, 0.0))


def test_grown_family_equals_a_fresh_build():
    model = plate()
    grown = model.grow(
        np.flatnonzero(model.region & (model.nodes.x[model.nodes.cells].mean(axis=1)[:, 0] > 0.02))
    )

    class Fresh(CoupledModel):
        def _pd_cells(self, pd_zone):
            return np.flatnonzero(grown.pd_cell)

    fresh = Fresh(model.domain, pdc.Material(2e11, 1 / 3), pd_zone="given")
    a, b = grown.family, fresh.family
    same = all(
        np.array_equal(getattr(a, k), getattr(b, k)) for k in ("i", "j", "kind", "global_index", "is_pd", "x")
    )
    assert COMM.allreduce(int(not same)) == 0
    assert grown.n_bonds == fresh.n_bonds and grown.n_pd == fresh.n_pd > model.n_pd


def _global_state(problem) -> dict:
    keys = bond_keys(problem.model)
    st = problem.state
    parts = COMM.allgather((keys, st.smax, st.broken))
    return {int(k): (float(s), bool(b)) for p in parts for k, s, b in zip(*p)}


def test_bond_history_survives_growth():
    """Old bonds keep their history, new reverse bonds inherit it, other new bonds start intact."""
    model = plate()
    problem = problem_for(model)
    keys = bond_keys(model)
    problem.state.smax[:] = (keys % 97) * 1e-5
    problem.state.broken[:] = keys % 5 == 0
    old = _global_state(problem)
    snap = problem.snapshot()
    N = model.n_nodes
    _grow_box(problem, (0.024, 0.008, 0.030, 0.016))
    new = _global_state(problem)
    assert len(new) > len(old)
    inherited = fresh = 0
    for k, value in new.items():
        reverse = (k % N) * N + k // N
        if k in old:
            assert value == old[k]
        elif reverse in old:
            assert value == old[reverse]
            inherited += 1
        else:
            assert value == (0.0, False)
            fresh += 1
    assert inherited > 0 and fresh > 0
    # Going back to a snapshot of the earlier zone keeps the grown zone and maps the history again.
    problem.state.broken[:] = True
    problem.restore(snap)
    assert _global_state(problem) == new
    # ... and the snapshot now describes the grown zone (the stepper compares its bonds).
    assert len(snap[1].broken) == len(problem.state.broken) and snap[-3] == problem.model.generation
    problem.state.broken[:] = True
    problem.restore(snap)
    assert _global_state(problem) == new
    problem.destroy()


def test_solver_settings_survive_growth():
    """secant_fallback and the low-rank options reach the problem rebuilt at every growth."""
    problem = problem_for(plate(), secant_fallback=True, petsc_options={"lowrank_max_rank": 7})
    assert problem.secant_fallback and problem._lowrank.max_rank == 7
    _grow_box(problem, (0.024, 0.008, 0.030, 0.016))
    assert problem.model.generation > 0
    assert problem.secant_fallback and problem._lowrank.max_rank == 7
    problem.destroy()


def test_patch_test_holds_after_growth():
    """A linear field imposed on the boundary is reproduced to round-off by the grown model."""
    A = np.array([[1e-4, 3e-5], [-2e-5, 5e-5]])
    exact = lambda x: x @ A.T + np.array([1e-6, -2e-6])  # noqa: E731
    bcs = [
        pdc.Dirichlet(side, ux=lambda x: exact(x.T)[:, 0], uy=lambda x: exact(x.T)[:, 1], name=side)
        for side in ("left", "right", "bottom", "top")
    ]
    model = plate(pd=((0.016, 0.012, 0.020, 0.016),), candidate=((0.01, 0.01, 0.03, 0.02),), height=0.03)
    problem = problem_for(model, bcs=bcs)
    _grow_box(problem, (0.018, 0.010, 0.030, 0.020))
    assert problem.model.n_pd > model.n_pd
    assert problem.solve(1.0).converged
    U = dfx.function_array(problem.u).reshape(-1, 2)
    ref = exact(problem.model.nodes.x)
    err = COMM.allreduce(float(np.abs(U - ref).max()), op=MPI.MAX)
    scale = COMM.allreduce(float(np.abs(ref).max()), op=MPI.MAX)
    assert err <= 1e-9 * scale
    problem.destroy()


# --- a crack run on 1 and on all ranks ---------------------------------------------------
CRACK_ZONE = ((0.0, 0.010, 0.012, 0.012), (0.008, 0.006, 0.016, 0.016))
CRACK_REGION = (0.0, 0.004, 0.036, 0.018)


def _crack_problem(comm, zone=CRACK_ZONE, region=CRACK_REGION):
    crack_y = 0.011
    model = plate(comm, pd=zone, candidate=(region,))
    growth = Growth(strain_fraction=0.7, damage_distance=model.horizon, margin=0.5 * model.horizon)
    bcs = [pdc.Dirichlet("bottom", ux=0.0, uy=0.0), pdc.Dirichlet("top", uy=2e-5, name="top")]
    return AdaptiveProblem(model, PMB(1e-3), bcs, growth=growth, cracks=[[(0.0, crack_y), (0.012, crack_y)]])


def crack_run(comm) -> dict:
    """Notched plate opened at the top: the zone follows the crack from a box at its tip."""
    problem = _crack_problem(comm)
    stepper = AdaptiveStepper(
        problem, StepControl(steps=8), reaction="top", notify=lambda text, always=False: None
    )
    curve = stepper.run()
    out = {
        "reaction": curve.column("reaction"),
        "broken": curve.column("broken"),
        "n_pd": np.array(stepper.pd_nodes),
        "zone": pd_set(problem.model),
        "growths": len(problem.events),
        "interface_load": problem.interface_load,
        "outside_loads": [o["load"] for o in stepper.outside],
    }
    problem.destroy()
    return out


def test_crack_run_is_the_same_on_one_and_on_all_ranks():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        here = crack_run(COMM)
    # the zone grows where damage reaches its edge, so the interface is checked after the growth
    # (at the commit, the warning came before the growth that answers it): here it comes once the
    # crack reaches the candidate region's edge (FEM nodes outside it asked to turn PD and stay FEM)
    texts = [str(w.message) for w in caught if "PD-FEM interface" in str(w.message)]
    assert len(texts) == int(COMM.rank == 0)
    assert here["outside_loads"] and here["interface_load"] >= min(here["outside_loads"])
    alone = crack_run(MPI.COMM_SELF)
    assert here["growths"] >= 2 and here["broken"][-1] > 0
    assert here["n_pd"][-1] > here["n_pd"][0]
    np.testing.assert_array_equal(here["n_pd"], alone["n_pd"])
    np.testing.assert_array_equal(here["broken"], alone["broken"])
    np.testing.assert_allclose(here["reaction"], alone["reaction"], rtol=1e-8, atol=1e-12)
    assert here["zone"] == alone["zone"]


# --- restart: the zone comes back from the checkpoint ----------------------------------------
class _StopError(Exception):
    """Raised after a chosen step, as a kill would end the run there (the checkpoint is on disk)."""


def _adaptive_run(out, restart=False, stop_after=None, **setup):
    problem = _crack_problem(COMM, **setup)
    after = AdaptiveStepper._after

    def stopping(self, rec):
        after(self, rec)
        if rec.step == stop_after:
            raise _StopError(f"after step {rec.step}")

    AdaptiveStepper._after = stopping
    try:
        run = run_adaptive(problem, StepControl(steps=8), out, reaction="top", quiet=True, restart=restart)
    finally:
        AdaptiveStepper._after = after
    result = {
        "run": run,
        "zone": pd_set(problem.model),
        "events": len(problem.events),
        "generation": problem.model.generation,
        "factorisations": problem.factorisations,
        "summary": problem.summary(),
    }
    problem.destroy()
    return result


def test_an_adaptive_run_resumes_with_its_zone_to_the_same_answer(tmp_path_factory):
    """Stopped after step 6 (the zone has grown once), resumed from the checkpoint with a problem built
    with the initial zone: it grows to the checkpoint's zone, and the run ends as the
    uninterrupted one, to round-off (1-3 ranks). Adaptive runs had no restart."""
    base = Path(COMM.bcast(str(tmp_path_factory.mktemp("adaptive_restart")) if COMM.rank == 0 else None))
    whole = _adaptive_run(base / "whole")
    with pytest.raises(_StopError):
        _adaptive_run(base / "stopped", stop_after=6)
    stored = COMM.bcast(read_checkpoint(base / "stopped")["meta"] if COMM.rank == 0 else None)
    assert stored["curve"][-1]["step"] == 6 and stored["problem"]["adaptive"]["generation"] >= 1
    resumed = _adaptive_run(base / "stopped", restart=True)
    a, b = resumed["run"], whole["run"]
    assert a.resumed_from == 6 and a.ok and b.ok
    cols_a, cols_b = a.curve.columns(), b.curve.columns()
    np.testing.assert_array_equal(cols_a["broken"], cols_b["broken"])
    np.testing.assert_allclose(cols_a["reaction"], cols_b["reaction"], rtol=1e-10, atol=1e-12)
    assert a.stepper.pd_nodes == b.stepper.pd_nodes and resumed["zone"] == whole["zone"]
    assert whole["generation"] > stored["problem"]["adaptive"]["generation"]  # it grew after the stop too
    for k in ("events", "generation"):
        assert resumed[k] == whole[k], k
    assert resumed["factorisations"] == whole["factorisations"] + 1  # the resumed run factorises afresh
    assert resumed["summary"]["growths"] == whole["summary"]["growths"]


@pytest.mark.parametrize(
    "setup",
    [
        {"region": (0.0, 0.006, 0.036, 0.020)},  # the region a cell higher: as many cells
        {"zone": ((0.0, 0.010, 0.012, 0.012), (0.008, 0.008, 0.016, 0.018))},  # one box a cell higher
    ],
    ids=["other-region", "moved-zone"],
)
def test_an_adaptive_checkpoint_of_another_region_or_zone_is_refused(shared_tmp, setup):
    """Same counts of nodes, PD nodes and bonds, another candidate region or initial zone: the
    restart is refused naming the zone (it was accepted, and the zone grew elsewhere)."""
    with pytest.raises(_StopError):
        _adaptive_run(shared_tmp, stop_after=2)
    problem = _crack_problem(COMM, **setup)
    assert problem.model.summary() == _crack_problem(COMM).model.summary()  # the counts match
    expect_error(
        pdc.PdcoupleError,
        lambda: run_adaptive(
            problem, StepControl(steps=8), shared_tmp, reaction="top", quiet=True, restart=True
        ),
        "belongs to another model or parameter set: zone.",
    )
    problem.destroy()


@pytest.mark.parametrize("key", ["zone", "growth", "law"])
def test_an_adaptive_run_refuses_a_fingerprint_that_would_replace_its_own(shared_tmp, key):
    """The zone and growth entries of the fingerprint are checked on restart: a caller's key of the
    same name would have replaced them (as run_steps' own, fresh user)."""
    problem = _crack_problem(COMM)
    out = shared_tmp / "fingerprint"
    own = ", ".join(("growth", "zone", *FINGERPRINT_KEYS))
    expect_error(
        pdc.PdcoupleError,
        lambda: run_adaptive(problem, StepControl(steps=8), out, reaction="top", fingerprint={key: 1}),
        f"fingerprint key {key!r} is one of pdcouple's own ({own})",
    )
    problem.destroy()
    assert not out.exists()


# --- the L-panel: the zone follows the crack from the re-entrant corner --------------------
def test_lpanel_adaptive_zone_matches_the_fixed_zone():
    """dx = 10 mm to just past the peak: same curve as the fixed zone with far fewer PD nodes.

    Starting from a box of two horizons around the corner, the zone grows only
    inside the candidate region (the fixed zone of demos/lpanel.py); the peak
    is within 2 % of the fixed-zone run, the final zone under 3/4 of it, and
    the most damaged node lies within two horizons of the corner.
    """
    from _support import load_demo

    from pdcouple.stepping import LoadStepper

    lp, lpa = load_demo("lpanel"), load_demo("lpanel_adaptive")
    argv = ["--dx", "10e-3", "--u-max", "0.2e-3", "--steps", "10"]
    fixed_model, fixed, _, _ = lp.build(lp.parser().parse_args(argv), COMM)
    ref = LoadStepper(fixed, StepControl(steps=10, min_fraction=1 / 64), reaction="load").run()
    _, region, model, problem = lpa.build(lpa.parser().parse_args(argv), COMM)
    stepper = AdaptiveStepper(
        problem,
        StepControl(steps=10, min_fraction=1 / 64),
        reaction="load",
        notify=lambda text, always=False: None,
    )
    curve = stepper.run()
    model = problem.model
    assert len(problem.events) >= 3 and model.n_pd > problem.initial_pd_nodes
    assert curve.peak()[0] == pytest.approx(ref.peak()[0], rel=0.02)
    assert model.n_pd < 0.75 * fixed_model.n_pd
    tol = 1e-9
    nodes = model.nodes
    x = np.concatenate(COMM.allgather(nodes.x[nodes.pd_owned, :2]))
    assert np.all((x[:, 0] >= region[0] - tol) & (x[:, 0] <= region[2] + tol))
    assert np.all((x[:, 1] >= region[1] - tol) & (x[:, 1] <= region[3] + tol))
    phi = problem.node_damage()
    n = model.nodes.n_owned
    k = int(np.argmax(phi[:n])) if n else 0
    local = (phi[k], *model.nodes.x[k, :2]) if n else (-1.0, 0.0, 0.0)
    best = max(COMM.allgather(local))
    assert best[0] > 0.0
    assert np.hypot(best[1] - 0.25, best[2] - 0.25) <= 2 * model.horizon + tol
    problem.destroy()
    fixed.destroy()


def test_field_file_follows_the_growing_zone(tmp_path_factory):
    """The node labels in fields.xdmf are those of each step's zone (rewritten only after a growth)."""
    from test_io import on_root, read_xdmf

    from pdcouple.fields import FieldWriter

    out = Path(COMM.bcast(str(tmp_path_factory.mktemp("zone")) if COMM.rank == 0 else None))
    problem = problem_for(plate())
    counts = []
    with FieldWriter(problem.model, out / "fields.xdmf") as writer:
        for k, box in enumerate([None, None, (0.010, 0.008, 0.030, 0.016), None]):
            if box is not None:
                _grow_box(problem, box)
                writer.relabel(problem.model)
            writer.write(float(k), u=problem.u, fields={"damage": problem.node_damage()})
            counts.append(problem.model.n_pd)
    assert counts[2] > counts[1]

    def labels():
        _, steps = read_xdmf(out / "fields.xdmf")
        return [int(np.count_nonzero(s["point"]["is_pd"] > 0.5)) for s in steps]

    assert on_root(labels) == counts
    problem.destroy()


@pytest.mark.parametrize("demo", ["adaptive", "lpanel_adaptive"])
def test_a_reference_run_is_found_before_the_run_and_may_be_its_directory_or_summary(shared_tmp, demo):
    """A wrong --reference failed after the whole run (no summary.json written); the two demos
    wanted one a file, the other a directory. Both take either now, and refuse a wrong one first."""
    from _support import load_demo

    quick = {
        "adaptive": ["--dx", "3e-5", "--steps", "2"],
        "lpanel_adaptive": ["--dx", "10e-3", "--u-max", "0.02e-3", "--steps", "2"],
    }[demo]
    main = load_demo(demo).main
    out = shared_tmp / "run"
    expect_error(
        pdc.PdcoupleError,
        lambda: main(
            [*quick, "--quiet", "--no-pictures", "--out", str(out), "--reference", str(shared_tmp / "no")]
        ),
        "--reference",
        "neither a summary.json nor a directory holding one",
    )
    assert not COMM.bcast(out.exists() if COMM.rank == 0 else None, root=0)  # nothing ran
    fixed = shared_tmp / "fixed"
    if COMM.rank == 0:
        fixed.mkdir()
        (fixed / "summary.json").write_text(
            '{"peak_force": 1.0, "displacement_at_peak": 1e-5, "n_pd_nodes": 10, "wall_time_s": 1.0}'
        )
        (fixed / "curve.csv").write_text("displacement,reaction\n0,0\n1e-5,1\n")
    COMM.barrier()
    bad = [*quick, "--quiet", "--no-pictures", "--out", str(out), "--reference", str(fixed / "curve.csv")]
    expect_error(pdc.PdcoupleError, lambda: main(bad), "not a summary.json")  # failed after the run
    for given in (fixed, fixed / "summary.json"):
        assert main([*quick, "--quiet", "--out", str(out), "--reference", str(given)]) == 0
        summary = COMM.bcast(json.loads((out / "summary.json").read_text()) if COMM.rank == 0 else None)
        assert summary["reference"]["file"] == str(fixed / "summary.json")


def test_the_restart_fingerprint_holds_no_fail_nodes_the_initial_zone_does_not_reach():
    """The digests covered the initial zone's bonds only: a no-fail zone in the candidate region
    but away from the initial zone left them unchanged, so its checkpoint resumed the other run."""
    from pdcouple.checkpoint import _first_difference, problem_fingerprint

    def fingerprint(**kw):
        model = plate(COMM, pd=CRACK_ZONE, candidate=(CRACK_REGION,))
        growth = Growth(strain_fraction=0.7, damage_distance=model.horizon, margin=0.5 * model.horizon)
        bcs = [pdc.Dirichlet("bottom", ux=0.0, uy=0.0), pdc.Dirichlet("top", uy=2e-5, name="top")]
        p = AdaptiveProblem(
            model, PMB(1e-3), bcs, growth=growth, cracks=[[(0.0, 0.011), (0.012, 0.011)]], **kw
        )
        out = (problem_fingerprint(p), int(COMM.allreduce(int(p.state.no_fail.sum()))))
        p.destroy()
        return out

    far = lambda x: (x[0] > 0.024) & (x[0] < 0.034) & (np.abs(x[1] - 0.011) < 0.004)  # noqa: E731
    (without, _), (with_far, bonds) = fingerprint(), fingerprint(no_fail=([far], 1e-3))
    assert bonds == 0  # no bond of the initial zone is held: only the nodes tell the runs apart
    assert _first_difference(without, with_far)[0] == "no-fail nodes"


def test_a_reference_of_another_grid_spacing_or_law_is_refused(shared_tmp):
    """--reference: a fixed-zone summary of another dx (or law) was compared without a word
    (docs review); the same run's values, through a JSON round trip, are accepted."""
    from pdcouple.adaptive import check_reference

    law = PMB(1.23456789e-3).parameters()
    ours = {"demo": "cantilever", "dx": 1e-5, "horizon": 3e-5, "law": law}
    path = shared_tmp / "summary.json"
    if MPI.COMM_WORLD.rank == 0:
        path.write_text(json.dumps({**ours, "dx": 3e-5, "peak_force": 1.0}))
    MPI.COMM_WORLD.barrier()
    expect_error(
        pdc.PdcoupleError,
        lambda: check_reference(path, ours, MPI.COMM_WORLD),
        f"--reference {path}: its dx is 3e-05, this run's 1e-05",
    )
    MPI.COMM_WORLD.barrier()
    if MPI.COMM_WORLD.rank == 0:
        path.write_text(json.dumps({**ours, "horizon": 3e-5 * (1 + 1e-12), "peak_force": 1.0}))
    MPI.COMM_WORLD.barrier()
    check_reference(path, ours, MPI.COMM_WORLD)
    other = {**ours, "law": PMB(2e-3).parameters()}
    expect_error(pdc.PdcoupleError, lambda: check_reference(path, other, MPI.COMM_WORLD), "its law is")
    MPI.COMM_WORLD.barrier()
    if MPI.COMM_WORLD.rank == 0:  # one written by hand (or another code): what it holds is compared
        path.write_text(json.dumps({"dx": 1e-5, "peak_force": 1.0}))
    MPI.COMM_WORLD.barrier()
    check_reference(path, other, MPI.COMM_WORLD)


def test_a_reference_of_another_load_history_is_refused(shared_tmp):
    """adaptive.py --steps 20 compared itself with a 60-step fixed-zone run without a word (fresh
    user): the cantilever's summary holds its nominal steps, and another number is refused."""
    from _support import load_demo

    fixed = shared_tmp / "fixed"
    quick = ["--dx", "3e-5", "--quiet", "--no-pictures"]
    assert load_demo("cantilever").main([*quick, "--steps", "3", "--out", str(fixed)]) == 0
    main = load_demo("adaptive").main
    expect_error(
        pdc.PdcoupleError,
        lambda: main([*quick, "--steps", "2", "--out", str(shared_tmp / "a"), "--reference", str(fixed)]),
        "its steps is 3, this run's 2",
    )


def test_the_time_ratio_counts_whole_runs(tmp_path):
    """A resumed run's wall_time_s counts from its restart: the ratio read 0.44 for 1.44 (fresh user)."""
    from pdcouple.adaptive import compare_with_fixed

    ref = tmp_path / "summary.json"
    ref.write_text(json.dumps({"peak_force": 100.0, "n_pd_nodes": 50, "wall_time_s": 4.0}))
    resumed = {"peak_force": 101.0, "n_pd_nodes": 25, "wall_time_s": 2.0, "wall_time_before_restart_s": 3.0}
    out = compare_with_fixed(ref, resumed)
    assert out["time_ratio"] == pytest.approx(5.0 / 4.0)
    assert out["peak_difference"] == pytest.approx(0.01) and out["pd_node_ratio"] == 0.5


def test_an_adaptive_run_whose_zone_cannot_follow_the_crack_warns_about_the_interface(shared_tmp):
    """With growth switched off (no damage criterion, an unreachable strain one) the crack runs
    out of the starting zone: the load climbed back to 2078 N at the last step (the fixed zone's
    peak is 1689 N) without a word, the adaptive problem having switched the interface warning
    off (fresh user). It is checked after the growth now: the warning, and the summary's place."""
    from _support import load_demo

    main = load_demo("adaptive").main
    out = shared_tmp / "still"
    argv = ["--damage-distance", "-1", "--strain-fraction", "10", "--quiet", "--no-pictures"]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert main([*argv, "--out", str(out)]) == 0
    texts = [str(w.message) for w in caught if "PD-FEM interface" in str(w.message)]
    assert len(texts) == int(COMM.rank == 0)
    # the adaptive zone's advice, not "let it grow" (fresh user)
    assert all("take smaller load steps" in s and "AdaptiveProblem" not in s for s in texts)
    summary = COMM.bcast(json.loads((out / "summary.json").read_text()) if COMM.rank == 0 else None)
    assert summary["growth_events"] == [] and summary["n_pd_nodes"] == 250
    assert 0 < summary["interface_damage_at_displacement"] < summary["displacement_at_peak"]
    # the peak before it is the model's: the curve's largest load below that displacement
    force, at = summary["peak_before_interface"]
    assert at < summary["interface_damage_at_displacement"] and force < summary["peak_force"]
    curve = COMM.bcast(read_csv(out / "curve.csv") if COMM.rank == 0 else None)
    below = curve["displacement"] < summary["interface_damage_at_displacement"]
    assert force == pytest.approx(np.abs(curve["reaction"][below]).max(), rel=1e-12)


@pytest.mark.parametrize(
    "flag, value, what",
    [
        ("--reach", "-1", "a number >= 0 (in horizons)"),
        ("--margin", "nan", "a number >= 0 (in horizons)"),
        ("--damage-distance", "inf", "a number > 0 in horizons, or < 0: off"),
        ("--damage-distance", "0", "a number > 0 in horizons, or < 0: off"),
        ("--strain-fraction", "-1", "a number > 0"),
        ("--damage-threshold", "nan", "a number in [0, 1)"),
    ],
)
def test_a_bad_growth_option_is_named_as_given(shared_tmp, flag, value, what):
    """--reach -1 said 'MaterialError: parameter reach = -3.0000000000000004e-05' (converted to
    metres and called a material parameter, fresh user)."""
    from _support import load_demo

    main = load_demo("adaptive").main
    expect_error(
        pdc.PdcoupleError,
        lambda: main([flag, value, "--quiet", "--out", str(shared_tmp / "bad")]),
        f"{flag} {value}: must be {what}",
    )


def test_an_empty_start_box_is_named(shared_tmp):
    """--start-box 0.1 ended in the mesh script's 'PD box 0 = (0.25, 0.25, 0.25, 0.25) must be ...
    x0 < x1', and 0 or -1 the same (review)."""
    from _support import load_demo

    main = load_demo("lpanel_adaptive").main
    expect_error(
        pdc.PdcoupleError,
        lambda: main(["--start-box", "0.1", "--quiet", "--out", str(shared_tmp / "bad")]),
        "--start-box 0.1: the initial PD zone (0.25, 0.25, 0.25, 0.25) spans no grid cell at dx = 0.005 m",
    )
    with pytest.raises(SystemExit):
        main(["--start-box", "0", "--quiet", "--out", str(shared_tmp / "bad")])


def test_a_rejected_try_does_not_repeat_the_set_up_warnings_of_its_growth():
    """A try's growth gave the rollers warning; the try was rejected, the restore kept the grown
    zone but put back the warnings given before it, and the next growth gave it again (review)."""
    domain = pdc.mesh_from_script(
        MESH,
        COMM,
        length=0.04,
        height=0.024,
        dx=0.002,
        pd_boxes=[(0.016, 0.010, 0.024, 0.014)],
        candidate_boxes=[(0.006, 0.0, 0.034, 0.018)],
    )
    model = AdaptiveModel(domain, pdc.Material(2e11, 1 / 3))
    bcs = [
        pdc.Dirichlet("left", ux=0.0, uy=0.0),
        pdc.Dirichlet("bottom", uy=0.0),
        pdc.Dirichlet("right", ux=1e-6),
    ]
    problem = AdaptiveProblem(model, Elastic(), bcs, growth=Growth(critical_stretch=1.0))

    def near_the_roller(k):  # local cells of the region below y = 4 mm, not PD yet
        cells = problem.model.nodes.cells
        centre = problem.model.nodes.x[cells].mean(axis=1)
        pick = (
            problem.model.region[: len(cells)] & (centre[:, 1] < 0.004) & ~problem.model.pd_cell[: len(cells)]
        )
        return np.flatnonzero(pick)[k : k + 10]

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        snap = problem.snapshot()  # a try starts
        problem._grow_to(near_the_roller(0))  # its growth reaches the roller
        problem.restore(snap)  # the try is rejected; the zone stays grown
        problem._grow_to(near_the_roller(0))  # the next try grows again
    rollers = [w for w in caught if "within one horizon of the roller" in str(w.message)]
    assert len(rollers) == int(COMM.rank == 0)
    problem.destroy()


def test_a_coarse_family_is_named_once_for_an_adaptive_model():
    """An adaptive model of m = 1.5 warned twice (its own family and the candidate region's check),
    and would again at every growth (review)."""
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        model = plate(horizon_factor=1.5)
        model.grow(np.flatnonzero(model.region & ~model.pd_cell)[:4])
    texts = [
        str(w.message)
        for w in seen
        if issubclass(w.category, pdc.PdcoupleWarning) and "horizon_factor" in str(w.message)
    ]
    assert len(texts) == (1 if COMM.rank == 0 else 0), texts


def test_progress_lines_go_on_after_the_zone_grows(shared_tmp, monkeypatch, capsys):
    """A growth rebuilds the problem in place, which dropped the runner's Newton hook: the lines
    printed while a step is solved stopped at the first growth (review). Every line here
    (BUSY_EVERY = 0): the last step that took Newton iterations, after the growths, prints them."""
    import json

    from _support import load_demo

    import pdcouple.io as pio
    from pdcouple.io import read_csv

    monkeypatch.setattr(pio, "BUSY_EVERY", 0.0)
    out = shared_tmp / "busy"
    load_demo("adaptive").main(["--dx", "3e-5", "--no-pictures", "--out", str(out)])
    printed = capsys.readouterr().out
    if COMM.rank:
        assert "still solving" not in printed
        return
    summary = json.loads((out / "summary.json").read_text())
    rows = read_csv(out / "curve.csv")
    newton_steps = [int(s) for s, n in zip(rows["step"], rows["newton"]) if n > 0]
    busy_steps = {int(line.split()[1]) for line in printed.splitlines() if "still solving" in line}
    assert summary["growths"] >= 1
    assert max(newton_steps) in busy_steps


def test_a_comparison_with_a_run_on_other_ranks_says_so():
    """A fixed zone's 2-rank wall time beside a serial adaptive run read as a 2.4 times speed-up."""
    from pdcouple.runner import ranks_note

    assert ranks_note(2, 1) == " on 2 ranks (this run on 1)"
    assert ranks_note(1, 2) == " on 1 rank (this run on 2)"
    assert ranks_note(2, 2) == "" and ranks_note(None, 1) == ""


@pytest.mark.mpi
def test_a_growing_zone_gives_its_set_up_notes_once():
    """Every growth sets the problem up again: with warnings shown for every run (not once a line),
    the unread option and the crack through nodes were named at each of the 6 growths (review)."""
    model = plate(COMM, pd=CRACK_ZONE, candidate=(CRACK_REGION,))
    growth = Growth(strain_fraction=0.7, damage_distance=model.horizon, margin=0.5 * model.horizon)
    bcs = [pdc.Dirichlet("bottom", ux=0.0, uy=0.0), pdc.Dirichlet("top", uy=2e-5, name="top")]
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        problem = AdaptiveProblem(
            model, PMB(1e-3), bcs, growth=growth, cracks=[[(0.0, 0.010), (0.012, 0.010)]],
            petsc_options={"snes_bogus_option": 1},
        )  # fmt: skip
        stepper = AdaptiveStepper(problem, StepControl(steps=8), reaction="top", notify=lambda *a, **k: None)
        stepper.run()
        growths = len(problem.events)
        problem.destroy()
    said = [str(w.message) for w in seen if issubclass(w.category, pdc.PdcoupleWarning)]
    assert growths >= 2
    if COMM.rank == 0:
        assert sum("snes_bogus_option" in m for m in said) == 1, said
        assert sum("passes through" in m and "nodes" in m for m in said) == 1, said


def test_a_failed_relaxation_is_told_apart_from_the_steps_last_try(monkeypatch):
    """The failure message named the relaxation's target as where the step failed ("at load
    factor 0.5 ... to an increment of 0.0625") and did not say that a relaxation was tried
    (review, and a Brazilian disc user's bilinear run). Both are stubbed to fail here."""
    from pdcouple.errors import ConvergenceError
    from pdcouple.laws import Bilinear
    from pdcouple.nonlinear import SolveResult

    problem = problem_for(plate(), law=Bilinear(1e-3, 3.0))
    stepper = AdaptiveStepper(
        problem, StepControl(steps=4, min_fraction=0.25), reaction=problem.constraints.labels[0]
    )
    monkeypatch.setattr(stepper, "_hold", lambda target: (False, 0, 1, 1, 1.0))
    monkeypatch.setattr(problem, "relax", lambda target: SolveResult(False, 3, 2.5, -5))
    with pytest.raises(ConvergenceError) as err:
        stepper.run()
    msg = str(err.value)
    assert (
        "no convergence at load factor 0.0625 after 3 cut(s) of this step, to an increment of 0.0625" in msg
    )
    relax = stepper.control.relax_overshoot * 0.0625  # from the last accepted load, 0
    assert f"a damage relaxation past the limit point, to load factor {relax:g}, did not converge" in msg
    problem.destroy()
