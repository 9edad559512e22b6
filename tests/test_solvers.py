"""Reused LU factorisation with exact low-rank corrections, and the damage solve around it."""

from __future__ import annotations

import math
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from _support import cantilever_problem, cantilever_stepper, expect_error, load_demo, mpirun, run, serial_only
from mpi4py import MPI
from petsc4py import PETSc

import pdcouple as pdc
from pdcouple import _dolfinx as dfx
from pdcouple.assembly import CoupledOperator
from pdcouple.errors import PdcoupleWarning
from pdcouple.laws import PMB, Bilinear
from pdcouple.nonlinear import DamageProblem
from pdcouple.solvers import LowRankLU
from pdcouple.stepping import LoadStepper, StepControl

ROOT = Path(__file__).resolve().parents[1]
comm = MPI.COMM_WORLD


def small_model(length=3e-4, height=2e-4, pd_box=(0.5e-4, 0.5e-4, 2.5e-4, 1.5e-4), pd_zone="PD", **kw):
    domain = pdc.mesh_from_script(
        ROOT / "meshes" / "rectangle.py", comm, length=length, height=height, dx=1e-5, pd_box=pd_box
    )
    return pdc.CoupledModel(domain, pdc.Material(72e9, 1 / 3), pd_zone=pd_zone, **kw)


@pytest.mark.mpi
@pytest.mark.parametrize("chunk, rows", [(64, "all"), (3, "all"), (64, "bond-ends"), (3, "bond-ends")])
def test_lowrank_equals_fresh_lu(chunk, rows):
    """Woodbury-corrected solves equal fresh LU solves; `chunk` 3 splits every batch of new columns;
    "bond-ends" keeps W at the bond ends only and applies W z by one more solve. One PD node is
    clamped (both dofs): its bonds' columns of U are empty (its rows are identity rows)."""
    model = small_model()
    clamped = model.family.i[:1]  # a PD node with bonds, if this rank holds any
    clamp = (2 * clamped[:, None] + np.arange(2)).ravel()
    op = CoupledOperator(model, np.union1d(np.arange(0, 2 * model.nodes.n_owned, 37), clamp))
    t = np.ones(op.n_bonds)
    op.jacobian(t)
    lr = LowRankLU(op, "test_lowrank_", chunk=chunk, rows=rows)
    n_rows = model.family.n_ext if rows == "all" else len(np.unique(np.r_[model.family.i, model.family.j]))
    lr.setUp(None)
    ref = PETSc.KSP().create(comm)
    ref.setType("preonly")
    ref.getPC().setType("lu")
    ref.getPC().setFactorSolverType("mumps")
    rng = np.random.default_rng(7 + comm.rank)
    b = op.A.createVecLeft()
    b.setArray(rng.random(b.getLocalSize()))
    x, xr = b.duplicate(), b.duplicate()
    most = 0
    for rnd in range(4):
        # break whole PD-PD pairs (merged into one column) and single directions
        pick = rng.random(op.n_bonds) < 0.004
        mates = op.partner[pick]
        pick[mates[(mates >= 0) & (rng.random(len(mates)) < 0.5)]] = True
        if rnd == 0:  # the clamped node's bonds alone, not their reverse bonds: empty columns
            own = np.isin(model.family.i, clamped)
            pick[op.partner[own][op.partner[own] >= 0]] = False
            pick |= own
        t[pick] = 0.0 if rnd % 2 == 0 else 0.37
        op.jacobian(t)
        lr.setUp(None)
        for page, k in lr._used_pages()[-1:]:
            page[:, :, k:] = np.nan  # unused slots of W's pages (kept across factorisations) never count
        for page in lr._pages[len(lr._used_pages()) :]:
            page[:] = np.nan
        lr.apply(None, b, x)
        ref.setOperators(op.A)
        ref.solve(b, xr)
        xr.axpy(-1.0, x)
        assert xr.norm() <= 1e-12 * x.norm()
        # W in pages of `chunk` columns: as many as its rank has ever needed, kept across factorisations
        most = max(most, lr.rank)
        assert lr.rank <= lr.max_rank and len(lr._pages) == -(-most // chunk)
        assert all(page.shape[0] == n_rows for page in lr._pages)
    # a pair broken in one direction after both broke together forces one refactorisation
    assert lr.factorisations <= 2
    ref.destroy()
    lr.destroy()
    op.destroy()


@pytest.mark.mpi
@pytest.mark.parametrize("eps, refactorised", [(1e-6, False), (1e-12, True)])
def test_lowrank_refactorises_when_the_capacitance_is_ill_conditioned(eps, refactorised):
    """A reference factorisation made while the right part of a pure PD plate hung by bonds of
    tangent eps (no node's block near zero, so no guard) and then corrected back to intact bonds:
    at eps = 1e-12 the capacitance matrix has rcond 2.4e-13 and the corrected solve was 6e-7 off a
    fresh LU; now it refactorises instead. At 1e-6 (rcond 2.4e-7) the corrections stay."""
    model = small_model(pd_zone="all")
    left = np.flatnonzero(model.nodes.x[: model.nodes.n_owned, 0] < 1e-9)
    op = CoupledOperator(model, (2 * left[:, None] + np.arange(2)).ravel())
    fam = model.family
    cross = (fam.x[fam.i][:, 0] - 1.55e-4) * (fam.x[fam.j][:, 0] - 1.55e-4) < 0
    t = np.where(cross, eps, 1.0)
    op.jacobian(t)
    lr = LowRankLU(op, "test_rcond_", max_rank=100000)
    ref = PETSc.KSP().create(comm)
    try:
        lr.setUp(None)
        op.jacobian(np.ones(op.n_bonds))
        lr.setUp(None)
        assert lr.factorisations == 1 + refactorised
        assert lr.reasons["conditioning"] == int(refactorised)
        assert (lr.rank == 0) == refactorised
        b = op.A.createVecLeft()
        b.setArray(np.random.default_rng(1 + comm.rank).random(b.getLocalSize()))
        x, xr = b.duplicate(), b.duplicate()
        lr.apply(None, b, x)
        ref.setType("preonly")
        ref.getPC().setType("lu")
        ref.getPC().setFactorSolverType("mumps")
        ref.setOperators(op.A)
        ref.solve(b, xr)
        xr.axpy(-1.0, x)
        assert xr.norm() <= 1e-11 * x.norm()
        for v in (b, x, xr):
            v.destroy()
    finally:
        ref.destroy()
        lr.destroy()
        op.destroy()


@pytest.mark.mpi
def test_max_rank_counts_columns_not_bonds():
    """A PD-PD pair broken together is one column: 10 pairs fill max_rank = 10 without a new
    factorisation (the pairs counted twice and forced one, here and wherever a batch was large)."""
    model = small_model()
    p = DamageProblem(
        model,
        PMB(1.0),
        [pdc.Dirichlet("left", ux=0.0, uy=0.0)],
        prefix="maxrank_",
        petsc_options={"lowrank_max_rank": 10},
    )
    try:
        op, lr, ksp = p.op, p._lowrank, p.snes.getKSP()
        b = op.A.createVecLeft()
        b.set(1.0)
        x = b.duplicate()
        t = np.ones(op.n_bonds)
        for step in range(2):
            if step:
                pairs = np.flatnonzero(op.partner > np.arange(op.n_bonds))[: 10 if comm.rank == 0 else 0]
                t[pairs] = t[op.partner[pairs]] = 0.0
            op.jacobian(t)
            ksp.setOperators(op.A, op.A)
            ksp.solve(b, x)
        assert (lr.rank, lr.factorisations) == (10, 1)
        b.destroy()
        x.destroy()
    finally:
        p.destroy()


@pytest.mark.mpi
@pytest.mark.parametrize("detect", [False, True], ids=["failing", "null-pivots"])
@pytest.mark.parametrize("reuse", [True, False], ids=["lowrank", "plain-lu"])
def test_a_failed_factorisation_does_not_poison_the_next_solves(reuse, detect):
    """A singular Jacobian fails MUMPS' factorisation; the cut steps after it must still solve.

    MUMPS does not recover through the same PC: before, the low-rank solver hid the failure (an
    infinite step) and kept the failed factor as its reference, and the next solve on either
    path raised PETSc error 76 (not a convergence failure the stepper can cut). With null pivot
    detection (the default, ``detect``) the factorisation does not fail: it counts the null pivot,
    and the cuts go the same way.
    """
    model = small_model(pd_zone="all")
    bcs = [
        pdc.Dirichlet("left", ux=0.0, uy=0.0, name="clamp"),
        pdc.Dirichlet("bottom", uy=0.0, name="roll"),
        pdc.Dirichlet("right", ux=5e-7, name="pull"),
    ]
    loads = [pdc.Traction("top", (1e6, -3e6)), pdc.NodalForce("right", (5.0, 11.0))]
    law = Bilinear(model.critical_stretch(5.0), 3.0)
    options = {} if detect else {"mat_mumps_icntl_24": "0"}
    p = DamageProblem(
        model, law, bcs, loads, prefix="failed_lu_", reuse_factorisation=reuse, petsc_options=options
    )
    try:
        assert p.solve(0.5).converged
        p.commit()
        snap = p.snapshot()
        outcome = []
        for load in (0.7, 0.6, 0.55):  # as the stepper cuts a step: back to the last state, a smaller load
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", PdcoupleWarning)  # the null pivot's
                r = p.solve(load)
            outcome.append(r.converged)
            if r.converged:
                break
            p.restore(snap)
        assert outcome == [False, False, True]
        if reuse:  # the first cut failed on a singular factorisation (the case this test is about)
            assert p._lowrank.failed_factorisations == (0 if detect else 1)
            # a factor with a null pivot fixed is not corrected: the next iteration factorises again
            assert (p._lowrank.reasons["null pivots"] > 0) == detect
        assert p.null_pivots == int(detect)
        assert np.all(np.isfinite(dfx.function_array(p.u)))
    finally:
        p.destroy()


@pytest.mark.mpi
def test_jacobian_written_in_part_equals_written_whole():
    """Writing only the changed bonds (and their nodes' diagonal blocks) gives A to the last bit:
    a few bonds, a node detached (its guard on) and attached again, half of all bonds, and back."""
    model = small_model()
    constrained = np.arange(0, 2 * model.nodes.n_owned, 37)
    op, fresh = CoupledOperator(model, constrained), CoupledOperator(model, constrained)
    rng = np.random.default_rng(3 + comm.rank)
    t = np.ones(op.n_bonds)
    op.jacobian(t)
    lone = op._owner == (op._owner[0] if op.n_bonds else -1)  # the bonds of one PD node
    for rnd in range(6):
        t = t.copy()
        if rnd in (0, 3):
            t[rng.random(op.n_bonds) < 0.01] = rng.choice([0.0, -0.05, 0.4])
        elif rnd == 1:
            t[lone] = 0.0
        elif rnd == 2:
            t[lone] = 1.0
        elif rnd == 4:
            t[rng.random(op.n_bonds) < 0.5] = 0.2
        else:
            t = None
        op.jacobian(t)
        fresh._written = None  # forget what it wrote: the whole matrix again
        fresh.jacobian(t)
        assert np.array_equal(op.guarded, fresh.guarded)
        if rnd == 1 and op.n_bonds:
            assert op.guarded.any()
        for a, b in zip(op.A.getValuesCSR(), fresh.A.getValuesCSR()):
            assert np.array_equal(a, b)
    op.destroy()
    fresh.destroy()


def test_lowrank_keeps_bond_end_rows_for_a_small_zone_in_a_large_mesh(monkeypatch):
    """rows="auto": W on all nodes unless the bond ends are at most half of them and W would be
    big; a damage run is the same either way (to round-off)."""
    from pdcouple import solvers

    model = small_model(length=6e-4, height=4e-4, pd_box=(2.0e-4, 1.5e-4, 4.0e-4, 2.5e-4))
    bcs = [pdc.Dirichlet("bottom", ux=0.0, uy=0.0), pdc.Dirichlet("top", uy=2e-7, name="pull")]
    crack = [(2.5e-4, 2.05e-4), (3.5e-4, 2.05e-4)]  # opened by the pull: bonds break at its tips
    runs = {}
    for budget in (solvers.ROWS_BUDGET, 0):
        monkeypatch.setattr(solvers, "ROWS_BUDGET", budget)
        problem = DamageProblem(model, PMB(1e-3), bcs, cracks=[crack])
        lr = problem._lowrank
        assert (lr._row_of is None) == (budget > 0)
        stepper = LoadStepper(problem, StepControl(steps=12), reaction="pull")
        stepper.run()
        assert problem.broken > problem.n_initially_cut and stepper.curve.records[-1].load == pytest.approx(
            1.0
        )
        # the corrections were used, not only fresh factorisations
        assert lr.factorisations < stepper.newton_total and len(lr._pages) > 0
        if budget == 0:
            ends = comm.allreduce(len(lr._kept))
            assert 2 * ends <= comm.allreduce(model.family.n_ext)
            assert all(page.shape[0] == len(lr._kept) for page in lr._pages)
            assert lr._w is not None  # x -= A0^{-1} (U z) ran
        runs[budget] = (pdc._dolfinx.function_vector(problem.u).copy(), problem.broken)
        problem.destroy()
    (u_all, broken_all), (u_ends, broken_ends) = runs.values()
    assert broken_all == broken_ends
    u_ends.axpy(-1.0, u_all)
    assert u_ends.norm() <= 1e-10 * u_all.norm()


@pytest.mark.mpi
def test_lowrank_keeps_all_rows_when_the_bond_ends_are_most_nodes(monkeypatch):
    """rows="auto" over the budget but with bond ends on more than half of the nodes: all rows;
    a bad `rows` raises before anything is made."""
    from pdcouple import solvers

    monkeypatch.setattr(solvers, "ROWS_BUDGET", 0)
    model = small_model()  # the zone and its band: most of the plate
    op = CoupledOperator(model, np.zeros(0, dtype=np.int64))
    fam = model.family
    ends = comm.allreduce(len(np.unique(np.r_[fam.i, fam.j])))
    assert 2 * ends > comm.allreduce(fam.n_ext)
    lr = LowRankLU(op, "test_rows_")
    assert lr._row_of is None and lr._n_rows == fam.n_ext
    lr.destroy()
    with pytest.raises(ValueError, match="rows"):
        LowRankLU(op, "test_rows_", rows="some")
    op.destroy()


@pytest.mark.mpi
def test_singularity_guard_only_for_detached_directions():
    """A node whose bonds are all dead, or dead in one direction, is guarded; one whose block is
    negative (softening) is not."""
    model = small_model()
    op = CoupledOperator(model, np.zeros(0, dtype=np.int64))
    fam = model.family
    owner = op._owner  # PD node (index into pd_nodes) of each bond
    counts = np.bincount(owner, minlength=len(op.pd_nodes))
    t = np.ones(op.n_bonds)
    have = np.flatnonzero(counts)
    dead, soft, half = (have[0], have[-1], have[len(have) // 2]) if len(have) >= 3 else (None,) * 3
    if dead is not None:
        t[owner == dead] = 0.0
        t[owner == soft] = -0.05  # every bond of the node on the softening branch
        # negative along x, detached across: only its horizontal bonds are left, softening
        e = op.e
        t[owner == half] = np.where(np.abs(e[owner == half, 1]) < 1e-12, -0.05, 0.0)
    op.jacobian(t)
    expect = np.zeros(len(op.pd_nodes), bool)
    if dead is not None:
        expect[[dead, half]] = True
    assert np.array_equal(op.guarded, expect)
    if soft is not None:
        # the softening node's diagonal block is the plain sum of its bond tangents, unguarded
        sel = owner == soft
        block = (op._kee[sel] * t[sel, None]).sum(0)
        row = 2 * fam.global_index[op.pd_nodes[soft]]
        got = op.A.getValues([row, row + 1], [row, row + 1]).ravel()
        assert np.allclose(got, block, rtol=0, atol=1e-12 * np.abs(block).max())
    assert comm.allreduce(int(expect.sum())) >= 1
    op.destroy()


@pytest.mark.mpi
def test_singularity_guard_of_a_node_on_a_roller():
    """With one dof constrained (an identity row), a node's pivot is its free dof's diagonal entry:
    x fixed and only vertical bonds left is not singular (the whole block's smallest eigenvalue is
    zero: guarding it forced a refactorisation for nothing); x fixed and only horizontal bonds left
    detaches y: guarded; y fixed and only horizontal bonds left: not guarded."""
    model = small_model()
    probe = CoupledOperator(model, np.zeros(0, dtype=np.int64))
    owner, e = probe._owner, probe.e
    have = np.flatnonzero(np.bincount(owner, minlength=len(probe.pd_nodes)))
    probe.destroy()
    picks = (have[0], have[len(have) // 2], have[-1]) if len(have) >= 3 else ()
    dofs = [2 * probe.pd_nodes[n] + k for n, k in zip(picks, (0, 0, 1))]  # x, x, y fixed
    op = CoupledOperator(model, np.array(dofs, dtype=np.int64))
    t = np.ones(op.n_bonds)
    vertical, horizontal = np.abs(e[:, 0]) < 1e-12, np.abs(e[:, 1]) < 1e-12
    for n, alive in zip(picks, (vertical, horizontal, horizontal)):
        t[(owner == n) & ~alive] = 0.0
    op.jacobian(t)
    expect = np.zeros(len(op.pd_nodes), bool)
    if picks:
        expect[picks[1]] = True
    assert np.array_equal(op.guarded, expect)
    assert comm.allreduce(len(picks)) >= 3
    # the matrix is regular: LU solves it (backward stable: residual at round-off of |A| |x|)
    ksp = PETSc.KSP().create(comm)
    ksp.setType("preonly")
    ksp.getPC().setType("lu")
    ksp.getPC().setFactorSolverType("mumps")
    ksp.setOperators(op.A)
    b = op.A.createVecLeft()
    b.set(1.0)
    x = b.duplicate()
    ksp.solve(b, x)
    r = b.duplicate()
    op.A.mult(x, r)
    r.axpy(-1.0, b)
    assert ksp.getConvergedReason() > 0 and r.norm() <= 1e-12 * op.A.norm(PETSc.NormType.INFINITY) * x.norm()
    for obj in (ksp, b, x, r):
        obj.destroy()
    op.destroy()


def _cantilever_run(model: str, law: str, petsc_option=(), on_step=None):
    """The demo's cantilever at dx = 3e-5 (24 x 16 nodes), 60 load steps: (problem, stepper, curve)."""
    _, _, problem, _ = cantilever_problem(comm, model, law=law, petsc_option=petsc_option)
    stepper = cantilever_stepper(problem, StepControl(steps=60))
    stepper.on_step = on_step
    return problem, stepper, stepper.run()


def _free_residual_ratio(problem) -> float:
    """|residual at the free dofs| / |reactions|: an accepted state is in equilibrium."""
    r = problem.residual_force()
    fixed = np.zeros(len(r), bool)
    fixed[problem.constraints.dofs] = True
    free, reaction = comm.allreduce(float(r[~fixed] @ r[~fixed])), comm.allreduce(float(r[fixed] @ r[fixed]))
    return math.sqrt(free / reaction) if reaction > 0 else 0.0


@pytest.mark.mpi
def test_pure_pd_cantilever_coarse_peak():
    """The thesis' pure PD cantilever at dx = 3e-5 (24 x 16 nodes): peak near 1650-1700 N."""
    ratios = []
    problem, _, curve = _cantilever_run(
        "pd", "pmb", on_step=lambda st, rec: ratios.append(_free_residual_ratio(st.problem))
    )
    peak, at = curve.peak()
    # every accepted step is in equilibrium after its last breaks (re-solved: without it the peak
    # moved by 8 %, inside the tolerance below, mutation review)
    assert len(ratios) == len(curve.records) and max(ratios) <= 1e-8, max(ratios)
    assert abs(peak - 1700.0) <= 0.10 * 1700.0
    assert 4.5e-7 <= at <= 7.5e-7
    # the crack grew: bonds beyond the initial cut broke
    assert problem.broken > problem.n_initially_cut + 100
    # identical on every rank
    assert comm.allgather(round(peak, 9)) == [round(peak, 9)] * comm.size
    problem.destroy()


@pytest.mark.mpi
def test_softening_newton_does_not_creep():
    """Bilinear cantilever at dx = 3e-5 past its peak: the default line search (cp) reaches the
    backtracking search's curve in a fraction of its iterations (92 against 453 serially) and
    without its damage relaxations (bt creeps on at a tenth of the step where the norm grows)."""
    runs = {}
    for name, options in (("default", []), ("bt", ["snes_linesearch_type=bt"])):
        problem, stepper, curve = _cantilever_run("coupled", "bilinear", options)
        runs[name] = (curve.peak(), stepper.newton_total, problem.broken, problem.relaxations)
        problem.destroy()
    (peak, at), newton, broken, relaxations = runs["default"]
    (peak_bt, at_bt), newton_bt, broken_bt, relaxations_bt = runs["bt"]
    assert broken > 300 and broken == broken_bt  # the crack grew, alike
    assert abs(peak - peak_bt) <= 1e-6 * peak_bt and at == at_bt
    assert newton <= 0.3 * newton_bt
    assert relaxations == 0 < relaxations_bt


@pytest.mark.mpi
def test_lowrank_settings_from_petsc_options():
    """lowrank_max_rank / lowrank_chunk / lowrank_rows under the prefix reach LowRankLU: a small
    max_rank refactorises more often for the same curve (bilinear cantilever, dx = 3e-5); bad
    values are refused by name; nothing is left in the options database."""
    runs = {}
    for name, options in (
        ("default", []),
        ("small", ["lowrank_max_rank=8", "lowrank_chunk=3", "lowrank_rows=all"]),
    ):
        problem, stepper, curve = _cantilever_run("coupled", "bilinear", options)
        lr = problem._lowrank
        runs[name] = (curve.peak(), problem.broken, lr.factorisations, (lr.max_rank, lr.chunk, lr._row_of))
        problem.destroy()
    (peak, at), broken, lu, settings = runs["small"]
    assert settings == (8, 3, None)
    assert runs["default"][3][:2] == (400, 64)
    assert broken == runs["default"][1] and abs(peak - runs["default"][0][0]) <= 1e-6 * peak
    assert lu > 2 * runs["default"][2]
    for bad, what in (
        ("lowrank_max_rank=many", "lowrank_max_rank = 'many'"),
        ("lowrank_chunk=0", "lowrank_chunk"),
        ("lowrank_chunk=\u00b2", "lowrank_chunk = '\u00b2': expected an integer"),  # isdigit() took it
        ("lowrank_rows=some", "lowrank_rows = 'some' is not one of"),
    ):
        with pytest.raises(pdc.PdcoupleError, match=what):
            _cantilever_run("coupled", "bilinear", [bad])
    assert not [k for k in PETSc.Options().getAll() if "lowrank" in k]
    # from the command line (the options database) too
    PETSc.Options()["pdcouple_lowrank_max_rank"] = "5"
    try:
        problem = DamageProblem(small_model(), PMB(1.0), [pdc.Dirichlet("left", ux=0.0, uy=0.0)])
        assert problem._lowrank.max_rank == 5
        problem.destroy()
    finally:
        PETSc.Options().delValue("pdcouple_lowrank_max_rank")


@pytest.mark.mpi
def test_lowrank_settings_that_differ_between_ranks_are_refused():
    """A per-rank petsc_options dict with another max_rank on one rank would make the ranks decide
    differently when to refactorise (a hang later): refused on every rank, naming the option."""
    if comm.size == 1:
        pytest.skip("needs two ranks")
    model = small_model()
    options = {"lowrank_max_rank": 100 if comm.rank == 0 else 200}
    expected = r"PETSc options differ between ranks \(pdcouple_lowrank_max_rank: rank 0 '100', rank 1 '200'"
    with pytest.raises(pdc.PdcoupleError, match=expected):
        DamageProblem(model, PMB(1.0), [pdc.Dirichlet("left", ux=0.0, uy=0.0)], petsc_options=options)
    # a bad value on one rank only is raised on all of them
    options = {"lowrank_chunk": "0" if comm.rank == 1 else "8"}
    with pytest.raises(pdc.PdcoupleError, match="lowrank_chunk = '0'"):
        DamageProblem(model, PMB(1.0), [pdc.Dirichlet("left", ux=0.0, uy=0.0)], petsc_options=options)


@pytest.mark.mpi
@pytest.mark.parametrize("kind", ["linear", "damage"])
def test_options_that_differ_between_ranks_are_refused_on_every_rank(kind):
    """A per-rank dict choosing another solver on one rank left the ranks in different set-ups
    (mpirun hung: rank 0 built no low-rank LU, rank 1 waited in its collectives)."""
    if comm.size == 1:
        pytest.skip("needs two ranks")
    model = small_model()
    bcs = [pdc.Dirichlet("left", ux=0.0, uy=0.0), pdc.Dirichlet("right", ux=1e-8)]
    options = {"pc_type": "jacobi"} if comm.rank == 0 else None
    make = {
        "linear": lambda: pdc.LinearProblem(model, bcs, petsc_options=options, prefix="perrank_"),
        "damage": lambda: DamageProblem(model, PMB(1.0), bcs, petsc_options=options, prefix="perrank_"),
    }[kind]
    expect_error(
        pdc.PdcoupleError,
        make,
        "PETSc options differ between ranks (perrank_pc_type: rank 0 'jacobi', rank 1 None",
    )


@pytest.mark.parametrize("kind", ["linear", "damage"])
def test_a_bad_option_value_leaves_the_options_database_as_it_was(kind):
    """The options set for a solver are removed also when its set-up fails (they stayed, and every
    later solver under the prefix failed on them as if they came from the command line)."""
    model = small_model()
    bcs = [pdc.Dirichlet("left", ux=0.0, uy=0.0), pdc.Dirichlet("right", ux=1e-8, name="pull")]
    bad = {"linear": {"ksp_type": "no_such_ksp"}, "damage": {"snes_type": "no_such_snes", "snes_max_it": 3}}[
        kind
    ]
    make = {
        "linear": lambda o: pdc.LinearProblem(model, bcs, petsc_options=o, prefix="badvalue_"),
        "damage": lambda o: DamageProblem(model, PMB(1.0), bcs, petsc_options=o, prefix="badvalue_"),
    }[kind]
    before = PETSc.Options().getAll()
    with pytest.raises(pdc.PdcoupleError, match="PETSc refused the solver options") as refused:
        make(bad)  # a bare "error code 86" before: the message now lists the options given
    assert all(f"badvalue_{k}={v}" in str(refused.value) for k, v in bad.items())
    assert "badvalue_pc_type" not in str(refused.value)  # the defaults are not the user's (review)
    assert PETSc.Options().getAll() == before
    problem = make(None)  # the same prefix works again
    try:
        problem.solve() if kind == "linear" else problem.solve(1.0)
    finally:
        problem.destroy()


@pytest.mark.mpi
def test_damage_problem_keeps_a_user_ksp_type_around_the_lowrank_lu():
    """ksp_type without pc_type: the user's Krylov method around the low-rank-corrected LU (it was
    replaced by preonly without a word); the same answer as the default."""
    bcs = [pdc.Dirichlet("left", ux=0.0, uy=0.0), pdc.Dirichlet("right", ux=1e-8, name="pull")]
    model, answers = small_model(), []  # one model: two meshes may be partitioned differently
    for options in (None, {"ksp_type": "gmres", "ksp_rtol": 1e-12}):
        problem = DamageProblem(model, PMB(1.0), bcs, petsc_options=options)
        assert problem.solve(1.0).converged
        ksp = problem.snes.getKSP()
        assert ksp.getType() == ("gmres" if options else "preonly") and ksp.getPC().getType() == "python"
        assert problem._lowrank is not None
        answers.append(pdc._dolfinx.function_vector(problem.u).copy())
        problem.destroy()
    answers[1].axpy(-1.0, answers[0])
    assert answers[1].norm() <= 1e-10 * answers[0].norm()
    assert not PETSc.Options().getAll()


@pytest.mark.mpi
def test_relaxation_reaches_a_consistent_state():
    """At a load well past the elastic limit, relax() ends in equilibrium with no bond past its history."""
    model = small_model()
    tol = 1e-9
    bcs = [
        pdc.Dirichlet("left", ux=0.0, uy=0.0, name="clamp"),
        pdc.Dirichlet(lambda x: np.abs(x[0] - 3e-4) < tol, ux=6.5e-7, name="pull"),
    ]
    law = Bilinear(model.critical_stretch(5.0), 3.0)
    problem = DamageProblem(model, law, bcs)
    res = problem.relax(1.0)
    assert res.converged
    s = problem.stretch()
    assert problem.count(law.loading(s, problem.state)) == 0
    assert problem.count(problem.state.damage > 0) > 0
    r = problem.residual_force()
    free = np.setdiff1d(np.arange(len(r)), problem.constraints.dofs)
    scale = max(np.abs(r).max(), 1e-300)
    assert comm.allreduce(np.abs(r[free]).max() if len(free) else 0.0, op=MPI.MAX) <= 1e-7 * comm.allreduce(
        scale, op=MPI.MAX
    )
    problem.destroy()


def test_elastic_steps_need_no_solve():
    """With unchanged bond states the scaled previous solution is already converged."""
    model = small_model()
    bcs = [pdc.Dirichlet("left", ux=0.0, uy=0.0), pdc.Dirichlet("right", ux=1e-8, name="pull")]
    problem = DamageProblem(model, PMB(1.0), bcs)
    first = problem.solve(0.5)
    second = problem.solve(1.0)
    assert first.converged and first.iterations >= 1
    assert second.converged and second.iterations == 0
    problem.destroy()


@pytest.mark.mpi
def test_residual_is_reused_only_at_the_same_x_and_load():
    """SNES asks again for the residual solve() computed: copied then, recomputed when x, the load
    or the bond state changed (each checked against a fresh problem's residual)."""
    model = small_model()
    bcs = [pdc.Dirichlet("left", ux=0.0, uy=0.0), pdc.Dirichlet("right", ux=1e-8, name="pull")]
    problem = DamageProblem(model, PMB(1.0), bcs)
    fresh = DamageProblem(model, PMB(1.0), bcs)
    x, F, G = problem.f_ext.duplicate(), problem.f_ext.duplicate(), problem.f_ext.duplicate()
    x.setArray(np.random.default_rng(3 + comm.rank).random(x.getLocalSize()) * 1e-9)

    def check(load, computed):
        before = problem._residuals_computed
        problem.load = fresh.load = load
        problem._residual(None, x, F)
        fresh._cache = None
        fresh.state = problem.state
        fresh._residual(None, x, G)
        G.axpy(-1.0, F)
        assert G.norm() <= 1e-14 * max(F.norm(), 1e-300)
        assert problem._residuals_computed - before == computed

    check(1.0, 1)
    check(1.0, 0)  # same x, same load: copied
    check(0.5, 1)  # same x, other load
    x.getArray()[0] += 1e-10 if comm.rank == 0 else 0.0
    check(0.5, 1)  # x changed (on one rank: decided on all)
    problem.state.broken[: problem.op.n_bonds // 2] = True
    problem._cache = None  # what every change of the bond state does
    check(0.5, 1)
    for v in (x, F, G):
        v.destroy()
    problem.destroy()
    fresh.destroy()


GAMG = {"ksp_type": "gmres", "pc_type": "gamg", "ksp_rtol": 1e-12, "ksp_gmres_restart": 100}


def _patch_problem(petsc_options=None, **kw):
    patch = load_demo("patch_tests")
    case = patch.Case("uniaxial", "coupled", "grid-TRI-random")
    model = patch.make_model(patch.make_domain(case.load, case.mesh, comm), case)
    loading = patch.make_loading(case)
    return (
        patch,
        model,
        loading,
        pdc.LinearProblem(model, loading.bcs, loading.loads, petsc_options=petsc_options, **kw),
    )


@pytest.mark.mpi
def test_rigid_body_modes_are_the_kernel_of_the_internal_force():
    """The near-nullspace (for algebraic multigrid) is orthonormal and has zero internal force."""
    _, model, _, problem = _patch_problem()
    A = problem.operator.A
    space = A.getNearNullSpace()
    modes = space.getVecs()
    assert len(modes) == 3
    f = A.createVecLeft()
    for a, v in enumerate(modes):
        assert [round(v.dot(w), 12) for w in modes] == [float(a == b) for b in range(3)]
        problem.operator.internal_force(v, f)
        scale = problem.operator.K.norm(PETSc.NormType.INFINITY)
        assert f.norm(PETSc.NormType.INFINITY) <= 1e-12 * scale, a
    f.destroy()
    problem.destroy()


@pytest.mark.mpi
def test_algebraic_multigrid_solves_the_coupled_patch_test():
    """GMRES + GAMG through petsc_options: the linear field to round-off in a few iterations."""
    patch, model, loading, problem = _patch_problem(GAMG)
    X, U = patch._owned(model, problem.solve())
    assert problem.ksp.getType() == "gmres" and problem.ksp.getPC().getType() == "gamg"
    assert problem.ksp.getIterationNumber() <= 40
    assert patch.max_rel_error(U, loading.exact(X.T).T, comm) <= 1e-9
    problem.destroy()


@pytest.mark.mpi
@pytest.mark.parametrize("kind", ["linear", "damage"])
def test_a_cholesky_factorisation_is_refused(kind):
    """The matrix is never symmetric: pc_type cholesky under preonly solved another system and
    reported success (a reviewer's plate: reactions -1552 N for 100 N applied)."""
    options = {"pc_type": "cholesky"}
    model = small_model()
    bcs = [pdc.Dirichlet("left", ux=0.0, uy=0.0)]
    with pytest.raises(pdc.PdcoupleError, match="not symmetric"):
        if kind == "linear":
            pdc.LinearProblem(model, bcs, petsc_options=options, prefix="chol_")
        else:
            DamageProblem(model, PMB(1.0), bcs, petsc_options=options, prefix="chol_")


@pytest.mark.mpi
def test_incomplete_factorisations_get_a_krylov_method_and_preonly_is_checked():
    """pc_type ilu gets GMRES around it (it was one ILU application under preonly: 0.864 off LU,
    with "converged"); a preonly solve whose residual is not round-off raises."""
    patch, model, loading, exact = _patch_problem()
    u_lu = exact.solve().x.array.copy()
    exact.destroy()
    if comm.size == 1:  # PETSc's own ILU is serial
        _, _, _, ilu = _patch_problem({"pc_type": "ilu"})
        assert ilu.ksp.getType() == "gmres"
        u = ilu.solve().x.array
        assert np.abs(u - u_lu).max() <= 1e-9 * np.abs(u_lu).max()
        ilu.destroy()
    else:  # PETSc's own ILU is serial: refused by name on every rank (it failed inside the solve)
        expect_error(
            pdc.PdcoupleError,
            lambda: _patch_problem({"pc_type": "ilu"}),
            "pdcouple_pc_type = 'ilu' works on one rank only",
            "pdcouple_sub_pc_type ilu",
        )
        _, model2, loading2, blocks = _patch_problem({"pc_type": "bjacobi", "sub_pc_type": "ilu"})  # advised
        X, U = patch._owned(model2, blocks.solve())
        assert patch.max_rel_error(U, loading2.exact(X.T).T, comm) <= 1e-9  # the linear field
        blocks.destroy()
    _, _, _, jacobi = _patch_problem({"ksp_type": "preonly", "pc_type": "jacobi"})
    with pytest.raises(pdc.ConvergenceError, match="does not solve the system exactly"):
        jacobi.solve()
    jacobi.destroy()


@pytest.mark.mpi
def test_a_damage_problem_takes_an_incomplete_factorisation_without_mumps():
    """pc_type ilu in a DamageProblem kept the LU defaults' MUMPS as its solver type, which
    refused the factorisation (fresh user); it gets GMRES as in a LinearProblem, and on more
    than one rank the same refusal by name."""
    model = small_model()
    bcs = [pdc.Dirichlet("left", ux=0.0, uy=0.0), pdc.Dirichlet("right", ux=1e-7)]
    with DamageProblem(model, PMB(1.0), bcs) as lu:
        lu.solve(1.0)
        u_lu = lu.u.x.array.copy()
    for options in ({"pc_type": "ilu"}, {"pc_type": "ilu", "ksp_type": "gmres"}):  # with a ksp_type: review
        make = lambda o=options: DamageProblem(model, PMB(1.0), bcs, petsc_options=o)  # noqa: E731
        if comm.size > 1:
            expect_error(pdc.PdcoupleError, make, "'ilu' works on one rank only", "bjacobi")
            continue
        with make() as ilu:
            assert ilu.solve(1.0).converged
            ksp = ilu.snes.getKSP()
            assert ksp.getType() == "gmres" and ksp.getPC().getFactorSolverType() == "petsc"
            assert np.abs(ilu.u.x.array - u_lu).max() <= 1e-8 * np.abs(u_lu).max()
        if comm.size == 1:
            with pdc.LinearProblem(model, bcs, petsc_options=options) as linear:
                linear.solve()
                assert linear.ksp.getPC().getFactorSolverType() == "petsc"


@pytest.mark.mpi
def test_auto_solver_takes_multigrid_from_the_size_threshold(monkeypatch):
    """solver="auto": LU below ITERATIVE_FROM dofs, GMRES + GAMG from there; both to round-off."""
    from pdcouple import linear

    patch, model, loading, small = _patch_problem()
    n = small.operator.A.getSize()[0]
    assert small.solver == "lu" and small.ksp.getPC().getType() == "lu"
    X, U_lu = patch._owned(model, small.solve())
    small.destroy()
    monkeypatch.setattr(linear, "ITERATIVE_FROM", n)
    big = pdc.LinearProblem(model, loading.bcs, loading.loads)
    assert big.solver == "iterative"
    X, U = patch._owned(model, big.solve())
    assert big.ksp.getType() == "gmres" and big.ksp.getPC().getType() == "gamg"
    assert 1 <= big.ksp.getIterationNumber() <= 40 and big.fallbacks == 0
    assert patch.max_rel_error(U, loading.exact(X.T).T, comm) <= 1e-9
    assert np.abs(U - U_lu).max() <= 1e-9 * np.abs(U_lu).max()
    big.destroy()
    monkeypatch.setattr(linear, "ITERATIVE_FROM", n + 1)
    below = pdc.LinearProblem(model, loading.bcs, loading.loads)
    assert below.solver == "lu"
    below.destroy()
    monkeypatch.setattr(linear, "ITERATIVE_FROM", n)
    # options only a factorisation reads ask for LU at any size
    mumps = pdc.LinearProblem(model, loading.bcs, loading.loads, petsc_options={"mat_mumps_icntl_14": 80})
    assert mumps.solver == "lu"
    mumps.solve()
    assert mumps.ksp.getPC().getType() == "lu"
    mumps.destroy()
    # the user's ksp_type / pc_type choose the solver whatever the size
    chosen = pdc.LinearProblem(model, loading.bcs, loading.loads, petsc_options={"pc_type": "lu"})
    assert chosen.solver == "options"
    chosen.solve()
    assert chosen.ksp.getType() == "preonly" and chosen.ksp.getPC().getType() == "lu"
    chosen.destroy()
    assert not PETSc.Options().hasName("pdcouple_pc_type")
    # a multigrid pc_type alone gets GMRES around it (preonly would apply one cycle and succeed)
    mg = pdc.LinearProblem(model, loading.bcs, loading.loads, petsc_options={"pc_type": "gamg"})
    X, U = patch._owned(model, mg.solve())
    assert mg.ksp.getType() == "gmres" and mg.ksp.getIterationNumber() > 1
    assert patch.max_rel_error(U, loading.exact(X.T).T, comm) <= 1e-9
    mg.destroy()
    assert not PETSc.Options().getAll()


@pytest.mark.mpi
def test_damage_problem_wraps_a_multigrid_pc_type_in_gmres():
    """DamageProblem with pc_type gamg alone: GMRES around it (not preonly: one cycle), LowRankLU
    off, and the elastic answer equals the default LU solver's."""
    model = small_model()
    bcs = [pdc.Dirichlet("left", ux=0.0, uy=0.0), pdc.Dirichlet("right", ux=1e-8, name="pull")]
    answers = []
    for options in (None, {"pc_type": "gamg"}):
        problem = DamageProblem(model, PMB(1.0), bcs, petsc_options=options)
        assert problem.solve(1.0).converged
        if options:
            ksp = problem.snes.getKSP()
            assert problem._lowrank is None and ksp.getType() == "gmres" and ksp.getPC().getType() == "gamg"
        answers.append(pdc._dolfinx.function_vector(problem.u).copy())
        problem.destroy()
    answers[1].axpy(-1.0, answers[0])
    assert answers[1].norm() <= 1e-8 * answers[0].norm()
    assert not PETSc.Options().getAll()


@pytest.mark.mpi
def test_solver_options_from_the_command_line(monkeypatch):
    """A pc_type on the command line chooses the solver; a command-line value that petsc_options
    override for a while is there again afterwards (restore() used to delete it)."""
    from pdcouple import linear

    monkeypatch.setattr(linear, "ITERATIVE_FROM", 0)
    db = PETSc.Options()
    before = db.getAll()
    db.setValue("pdcouple_pc_type", "lu")
    db.setValue("pdcouple_ksp_rtol", "1e-8")
    try:
        _, model, loading, problem = _patch_problem({"ksp_rtol": 1e-11})
        assert problem.solver == "options"
        problem.solve()
        assert problem.ksp.getPC().getType() == "lu"
        assert db.getString("pdcouple_ksp_rtol") == "1e-8"
        problem.destroy()
        damage = DamageProblem(model, PMB(1.0), loading.bcs, petsc_options={"ksp_rtol": 1e-11})
        assert db.getString("pdcouple_ksp_rtol") == "1e-8"
        damage.destroy()
    finally:
        db.delValue("pdcouple_pc_type")
        db.delValue("pdcouple_ksp_rtol")
    assert db.getAll() == before


@pytest.mark.mpi
def test_auto_solver_falls_back_to_lu_when_multigrid_fails(monkeypatch):
    """An iterative solve that does not converge (here: 2 GMRES iterations allowed) is redone by LU;
    one asked for explicitly (solver="iterative") raises instead."""
    from pdcouple import linear

    monkeypatch.setattr(linear, "ITERATIVE_FROM", 0)
    patch, model, loading, problem = _patch_problem({"ksp_max_it": 2})
    assert problem.solver == "iterative"
    X, U = patch._owned(model, problem.solve())
    assert problem.fallbacks == 1 and problem.solver == "lu"
    assert problem.ksp.getPC().getType() == "lu"
    assert patch.max_rel_error(U, loading.exact(X.T).T, comm) <= 1e-9
    problem.destroy()
    assert not PETSc.Options().getAll()  # nothing of either solver left behind
    strict = pdc.LinearProblem(
        model, loading.bcs, loading.loads, petsc_options={"ksp_max_it": 2}, solver="iterative"
    )
    with pytest.raises(RuntimeError, match="iterative"):
        strict.solve()
    strict.destroy()
    with pytest.raises(ValueError, match="solver"):
        pdc.LinearProblem(model, loading.bcs, loading.loads, solver="cg")


_ONE_RANK_UNCHANGED = """
import sys
import numpy as np
from mpi4py import MPI
import pdcouple as pdc
from pdcouple.laws import PMB
from pdcouple.nonlinear import DamageProblem

comm = MPI.COMM_WORLD
domain = pdc.mesh_from_script(
    sys.argv[1], comm, length=3e-4, height=2e-4, dx=1e-5, pd_box=(0.5e-4, 0.5e-4, 2.5e-4, 1.5e-4)
)
model = pdc.CoupledModel(domain, pdc.Material(72e9, 1 / 3), pd_zone="PD")
bcs = [pdc.Dirichlet("left", ux=0.0, uy=0.0), pdc.Dirichlet("right", ux=1e-8, name="pull")]
problem = DamageProblem(model, PMB(1.0), bcs)
x, F = problem.f_ext.duplicate(), problem.f_ext.duplicate()
x.setArray(np.random.default_rng(comm.rank).random(x.getLocalSize()) * 1e-9)
problem._residual(None, x, F)
if comm.rank == comm.size - 1:  # only the last rank's part of x moves (as far from a crack late in Newton)
    x.getArray()[:] *= 1.5
problem._residual(None, x, F)
problem._cache = None
G = F.duplicate()
problem._residual(None, x, G)
G.axpy(-1.0, F)
norm = G.norm()  # collective: one line from rank 0 (two ranks printing may interleave their output)
if comm.rank == 0:
    print("difference", norm)
problem.destroy()
"""


@serial_only
def test_residual_cache_is_decided_on_all_ranks(tmp_path):
    """x unchanged on one rank and changed on another: the residual must neither hang nor go stale."""
    script = tmp_path / "one_rank_unchanged.py"
    script.write_text(_ONE_RANK_UNCHANGED)
    done = run(mpirun(2, script, ROOT / "meshes" / "rectangle.py"), timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    lines = [line for line in done.stdout.splitlines() if line.startswith("difference")]
    assert [float(line.split()[-1]) for line in lines] == [0.0], done.stdout


def _ordering_used(ksp) -> int:
    return ksp.getPC().getFactorMatrix().getMumpsInfog(7)  # INFOG(7): the ordering MUMPS used


@pytest.mark.mpi
@pytest.mark.parametrize("key", ["pc_factor_mat_solver_type", "lu_pc_factor_mat_solver_type"])
def test_the_low_rank_solver_refuses_another_factorisation_package(key):
    """The outer one was silently ignored (MUMPS factorised), the inner one failed at the first
    correction ("Matrix B must be MATDENSE"): both are refused by name, and the plain LU takes it."""
    model = small_model()
    bcs = [pdc.Dirichlet("left", ux=0.0, uy=0.0), pdc.Dirichlet("right", ux=1e-8, name="pull")]
    make = lambda: DamageProblem(model, PMB(1.0), bcs, petsc_options={key: "superlu_dist"})  # noqa: E731
    expect_error(pdc.PdcoupleError, make, "superlu_dist", "need MUMPS", "reuse_factorisation=False")
    if key.startswith("pc_"):
        options = {key: "superlu_dist"}
        problem = DamageProblem(model, PMB(1.0), bcs, petsc_options=options, reuse_factorisation=False)
        assert problem.solve(1.0).converged
        assert problem.snes.getKSP().getPC().getFactorSolverType() == "superlu_dist"
        problem.destroy()


@pytest.mark.mpi
def test_factor_options_reach_the_factorisation():
    """MUMPS reads mat_mumps_* when it factorises, after set-up: options given as petsc_options must
    still be there then (they were removed after setFromOptions and silently ignored)."""
    model = small_model()
    bcs = [pdc.Dirichlet("left", ux=0.0, uy=0.0), pdc.Dirichlet("right", ux=1e-8, name="pull")]
    lin = pdc.LinearProblem(model, bcs)
    lin.solve()
    default = _ordering_used(lin.ksp)
    lin.destroy()
    for ordering in [o for o in (0, 2, 4) if o != default][:2]:  # AMD, AMF, PORD: not the default
        lin = pdc.LinearProblem(model, bcs, petsc_options={"mat_mumps_icntl_7": ordering})
        lin.solve()
        assert _ordering_used(lin.ksp) == ordering
        lin.destroy()
        for key in ("lu_mat_mumps_icntl_7", "mat_mumps_icntl_7"):  # the second was silently ignored
            problem = DamageProblem(model, PMB(1.0), bcs, petsc_options={key: ordering})
            assert problem.solve(1.0).converged
            assert _ordering_used(problem._lowrank.lu) == ordering
            problem.destroy()
    # and nothing is left behind for the next solver under the same prefix
    assert not PETSc.Options().hasName("pdcouple_lu_mat_mumps_icntl_7")
    assert not PETSc.Options().hasName("pdcouple_mat_mumps_icntl_7")


@pytest.mark.parametrize("kind", ["linear", "damage"])
def test_options_no_solver_reads_are_named_after_the_first_solve(kind):
    """A misspelt option (snes_rtoll, ksp_rtoll) was accepted and ignored without a word (fresh
    user): after the first solve a warning names the user's options PETSc did not read, and only
    those (the low-rank solver's own and the factorisation's count as read)."""
    import warnings

    model = small_model()
    bcs = [pdc.Dirichlet("left", ux=0.0, uy=0.0), pdc.Dirichlet("right", ux=1e-6)]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if kind == "linear":
            # (ksp_rtol would be named too: a preonly KSP around LU does not read it)
            options = {"ksp_rtoll": 1e-3, "mat_mumps_icntl_14": 40}
            problem = pdc.LinearProblem(model, bcs, petsc_options=options)
            problem.solve()
            problem.solve()
            wrong = "pdcouple_ksp_rtoll"
        else:
            options = {
                "snes_rtoll": 1e-3,
                "snes_rtol": 1e-9,
                "lowrank_max_rank": 50,
                "mat_mumps_icntl_14": 40,
            }
            problem = DamageProblem(model, PMB(1.0), bcs, petsc_options=options)
            assert problem.solve(1.0).converged
            assert problem.solve(2.0).converged
            wrong = "pdcouple_snes_rtoll"
        problem.destroy()
    texts = [str(w.message) for w in caught if "not read by the solver" in str(w.message)]
    assert len(texts) == int(comm.rank == 0), texts
    if texts:
        assert texts[0].startswith(f"PETSc options given but not read by the solver: {wrong} (")


def test_command_line_options_the_dict_replaces_are_named_and_a_misspelt_one_in_both_too():
    """A cluster job's -pdcouple_snes_max_it 7 was silently replaced by the script's 80, and a
    misspelt snes_rtoll given in both places went unnamed: reading the command line's value (to
    put it back after the solve) counted as PETSc reading it (fresh user)."""
    import warnings

    db = PETSc.Options()
    db.setValue("pdcouple_snes_max_it", "7")  # as the command line sets them
    db.setValue("pdcouple_snes_rtoll", "1e-4")
    db.setValue("pdcouple_snes_rtol", "1e-8")  # the dict's value, written otherwise: not named (review)
    try:
        model = small_model()
        bcs = [pdc.Dirichlet("left", ux=0.0, uy=0.0), pdc.Dirichlet("right", ux=1e-6)]
        options = {"snes_max_it": 80, "snes_rtoll": 1e-3, "snes_rtol": 1e-08}
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            problem = DamageProblem(model, PMB(1.0), bcs, petsc_options=options)
            assert problem.solve(1.0).converged
            max_it = problem.snes.getTolerances()[3]
            problem.destroy()
        assert db.getString("pdcouple_snes_max_it") == "7"  # the command line's, back after the solve
    finally:
        for name in ("pdcouple_snes_max_it", "pdcouple_snes_rtoll", "pdcouple_snes_rtol"):
            db.delValue(name)
    assert max_it == 80
    texts = [str(w.message) for w in caught if issubclass(w.category, PdcoupleWarning)]
    replaced = "PETSc options on the command line that the script's petsc_options replace: "
    named = [t for t in texts if t.startswith(replaced)]
    unread = [t for t in texts if t.startswith("PETSc options given but not read by the solver: ")]
    assert len(named) == len(unread) == int(comm.rank == 0), texts
    if named:
        listed = "-pdcouple_snes_max_it 7 (kept: 80), -pdcouple_snes_rtoll 1e-4 (kept: 0.001); "
        assert "replace: " + listed in named[0]
        assert "pdcouple_snes_rtoll (" in unread[0]


_COMMAND_LINE_SCRIPT = """
import sys
if sys.argv[1] == "dolfinx-first":
    import dolfinx  # PETSc starts without the command line
import pdcouple as pdc
from mpi4py import MPI
sys.path.insert(0, {tests!r})
from test_solvers import small_model
p = pdc.LinearProblem(small_model(), [pdc.Dirichlet("left", ux=0.0, uy=0.0)])
print("KSP", p.ksp.getType(), p.ksp.getPC().getType())
p.destroy()
"""


@serial_only
@pytest.mark.parametrize("order", ["pdcouple-first", "dolfinx-first"])
def test_petsc_options_on_a_scripts_command_line_reach_the_solvers(order, tmp_path):
    """petsc4py reads no command line unless initialised with it, and dolfinx does not: a user's
    `python run.py -pdcouple_snes_monitor` printed nothing (fresh user)."""
    script = tmp_path / "run.py"
    script.write_text(_COMMAND_LINE_SCRIPT.format(tests=str(ROOT / "tests")))
    options = ["--tb=short", "-pdcouple_ksp_type", "gmres", "-pdcouple_pc_type", "jacobi"]
    out = run([sys.executable, str(script), order, *options], cwd=tmp_path).stdout
    assert "KSP gmres jacobi" in out, out


_UNREAD_SCRIPT = """
import os, sys
os.environ["PETSC_OPTIONS"] = "-pdcouple_ksp_monitr"  # read when PETSc starts, at the import below
import pdcouple as pdc
sys.path.insert(0, {tests!r})
from test_solvers import small_model
bcs = [pdc.Dirichlet("left", ux=0.0, uy=0.0)]
p = pdc.LinearProblem(small_model(), bcs, petsc_options={{"ksp_type": "preonly"}})
p.solve()
p.destroy()
"""


@serial_only
@pytest.mark.parametrize("ranks", [1, 2])
def test_command_line_options_that_no_solver_read_are_named_at_exit(ranks, tmp_path):
    """A misspelt -pdcouple_snes_rtoll on the command line changed nothing, silently (fresh user):
    at exit, rank 0 names the command line's and PETSC_OPTIONS' options under a solver's prefix
    that nothing read; not those read (pc_type), replaced by the dict (ksp_type), under no
    solver's prefix (the script's own --model), nor any when -options_left lists them itself."""
    script = tmp_path / "run.py"
    script.write_text(_UNREAD_SCRIPT.format(tests=str(ROOT / "tests")))
    given = ["-pdcouple_ksp_rtoll", "1e-3", "-pdcouple_pc_type", "lu", "-pdcouple_ksp_type", "gmres"]
    given += ["--model", "x"]
    cmd = mpirun(ranks, script) if ranks > 1 else [sys.executable, str(script)]
    err = run([*cmd, *given], cwd=tmp_path).stderr
    named = "PETSC_OPTIONS that no solver read: -pdcouple_ksp_monitr, -pdcouple_ksp_rtoll (misspelt"
    assert err.count(named) == 1, err
    assert "-options_left" not in err and "model" not in err.split(named)[1].split("\n")[0]
    err = run([*cmd, *given, "-options_left"], cwd=tmp_path).stderr
    assert "no solver read" not in err, err
    err = run([*cmd, *given, "-options_left", "0"], cwd=tmp_path).stderr  # PETSc lists none: we do
    assert err.count(named) == 1, err


@serial_only
def test_importing_pdcouple_first_leaves_mpi_its_thread_level():
    """petsc4py.init before mpi4py made PETSc start MPI, at a lower thread level (review)."""
    level = "from mpi4py import MPI; print('LEVEL', MPI.Query_thread())"
    first = run([sys.executable, "-c", "import pdcouple; " + level]).stdout
    alone = run([sys.executable, "-c", level]).stdout
    assert "LEVEL" in first and first.split("LEVEL")[1].split()[0] == alone.split("LEVEL")[1].split()[0]
