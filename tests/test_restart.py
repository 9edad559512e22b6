"""Faults: a run killed with SIGKILL resumes from its checkpoint to the same answer (issue 7).

The kill tests start the coarse cantilever demo (pure PD, 24 x 16 nodes, 30
steps, bonds breaking from step 14) as a subprocess, kill it once its curve
holds step 20, restart it with
``--restart`` and compare curve and final state with an uninterrupted run:
serially, on 2 ranks, and a 2-rank checkpoint resumed on 1 rank (node and bond
keys do not depend on the partition). A checkpoint of another mesh or
parameter set is refused, and the checkpoint file is never partial.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from _support import (
    COARSE_CASES,
    MPI_ENV,
    ROOT,
    compare_runs,
    demo_command,
    expect_error,
    kill_session,
    load_demo,
    read_checkpoint,
    read_curve,
    read_xdmf,
    run,
    serial_only,
)
from mpi4py import MPI

import pdcouple as pdc
from pdcouple.checkpoint import Checkpoint
from pdcouple.errors import PdcoupleError
from pdcouple.laws import PMB
from pdcouple.material import critical_stretch
from pdcouple.nonlinear import DamageProblem
from pdcouple.runner import run_steps
from pdcouple.stepping import Curve, StepControl, StepRecord

pytestmark = pytest.mark.mpi

COMM = MPI.COMM_WORLD
KILL_AT = 20  # of 30 steps
RESTART_TOL = 1e-12


def completed_steps(out: Path) -> int:
    """Highest step in curve.csv (replaced atomically, so never read half-written); -1 if none."""
    try:
        lines = (out / "curve.csv").read_text().splitlines()
    except FileNotFoundError:
        return -1
    rows = [line for line in lines if line[:1].isdigit()]
    return int(rows[-1].split(",", 1)[0]) if rows else -1


def kill_after(cmd: list[str], out: Path, step: int, timeout: float = 180) -> None:
    """Start `cmd`, SIGKILL it (mpirun and every rank) once `out`/curve.csv holds `step`."""
    log = out.parent / f"{out.name}.log"
    with open(log, "w") as err:
        proc = subprocess.Popen(
            cmd, stdout=err, stderr=subprocess.STDOUT, env=MPI_ENV, start_new_session=True
        )
        t0 = time.monotonic()
        try:
            while completed_steps(out) < step:
                if proc.poll() is not None:
                    tail = log.read_text()[-2000:]  # a convergence failure is told on stdout
                    pytest.fail(f"run ended (status {proc.returncode}) before step {step}: {tail}")
                if time.monotonic() - t0 > timeout:
                    pytest.fail(f"step {step} not reached after {timeout} s")
                time.sleep(0.005)
        finally:
            kill_session(proc)


@pytest.fixture(scope="module")
def killed(tmp_path_factory):
    """Output directories of pure PD runs killed after step 20, by rank count (made once)."""
    done = {}

    def get(ranks: int) -> Path:
        if ranks not in done:
            out = tmp_path_factory.mktemp(f"killed_{ranks}") / "out"
            kill_after(demo_command(ranks, out, *COARSE_CASES["pd"]), out, KILL_AT)
            done[ranks] = out
        return done[ranks]

    return get


@serial_only
@pytest.mark.slow
@pytest.mark.parametrize("killed_ranks, restart_ranks", [(1, 1), (2, 2), (2, 1)], ids=["1-1", "2-2", "2-1"])
def test_killed_run_resumes_to_the_same_answer(
    tmp_path, killed, cantilever_runs, killed_ranks, restart_ranks
):
    out = tmp_path / "out"
    shutil.copytree(killed(killed_ranks), out)
    stopped = read_checkpoint(out)["meta"]["curve"][-1]["step"]
    # a step's checkpoint is written before its curve row: at least the step the curve showed
    assert KILL_AT <= stopped < 30, f"the kill was not mid-way (checkpoint after step {stopped})"
    proc = run(demo_command(restart_ranks, out, *COARSE_CASES["pd"], "--restart"), timeout=180)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["completed"] and summary["resumed_from_step"] == stopped
    # the last line gives the whole run's wall time too (it gave the resumed part alone: a fresh user)
    total = summary["wall_time_s"] + summary["wall_time_before_restart_s"]
    assert f" since the restart, {total:.2f} s in all;" in proc.stdout.strip().splitlines()[-1]
    assert (out / f"fields_from_step{stopped}.xdmf").is_file()
    # in the copy, not in the directory the killed run wrote
    assert summary["files"]["fields_before_restart"] == [str(out / "fields.xdmf")]
    for ranks in sorted({killed_ranks, restart_ranks}):
        reference = cantilever_runs("pd", ranks)
        diff = compare_runs(out, reference)
        print(
            f"killed at step {stopped} on {killed_ranks} rank(s), resumed on {restart_ranks}, "
            f"vs {ranks}: {diff}"
        )
        assert diff.pop("broken bonds differing") == 0
        assert max(diff.values()) <= RESTART_TOL, diff
        ref = json.loads((reference / "summary.json").read_text())
        assert summary["bonds_broken"] == ref["bonds_broken"]
        assert abs(summary["peak_force"] - ref["peak_force"]) <= RESTART_TOL * abs(ref["peak_force"])
    check_fields_of_killed_run(out, stopped, cantilever_runs("pd", killed_ranks))


ADAPTIVE = ROOT / "demos" / "adaptive.py"


@serial_only
@pytest.mark.slow
@pytest.mark.parametrize("killed_ranks, restart_ranks", [(1, 1), (2, 1)], ids=["1-1", "2-1"])
def test_killed_adaptive_run_resumes_with_its_zone(tmp_path, killed_ranks, restart_ranks):
    """The adaptive cantilever (the zone grows at steps 33, 37, 42, 46, 51 and 57 of 60) killed
    after step 44 resumes with its grown zone and ends as the uninterrupted run: same zone, same
    growths, curve and bond state to round-off. Adaptive runs had no restart."""
    reference = tmp_path / "whole"
    proc = run(demo_command(1, reference, script=ADAPTIVE), timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = tmp_path / "out"
    kill_after(demo_command(killed_ranks, out, script=ADAPTIVE), out, 44)
    stored = read_checkpoint(out)
    stopped = stored["meta"]["curve"][-1]["step"]
    # after the growth of step 42 (the checkpoint may be a step behind the curve), before the last
    assert 43 <= stopped < 57, f"the kill was not between two growths (checkpoint after step {stopped})"
    zone_then = stored["meta"]["problem"]["adaptive"]["generation"]
    proc = run(demo_command(restart_ranks, out, "--restart", script=ADAPTIVE), timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    ref = json.loads((reference / "summary.json").read_text())
    assert summary["completed"] and summary["resumed_from_step"] == stopped
    assert summary["generations"] == ref["generations"] > zone_then  # it grew after the restart too
    for key in ("n_pd_nodes", "growths", "n_bonds", "bonds_broken"):
        assert summary[key] == ref[key], key
    assert np.array_equal(read_curve(out)["n_pd"], read_curve(reference)["n_pd"])
    diff = compare_runs(out, reference)
    assert diff.pop("broken bonds differing") == 0
    assert max(diff.values()) <= RESTART_TOL, diff


def by_position(step: dict) -> np.ndarray:
    """A step's displacement in the order of its points' coordinates (partition independent)."""
    x = step["points"]
    return step["point"]["displacement"][np.lexsort((x[:, 1], x[:, 0])), :2]


def check_fields_of_killed_run(out: Path, stopped: int, reference: Path) -> None:
    """The killed run's fields.xdmf, finished by the restart, and the resumed file hold every step.

    Before stop 17 (fields closed after every step, since stop 18 raw blocks) the killed run's
    .h5 could not be opened at all (HDF5 keeps its index in memory until the file is closed).
    """
    assert not list(out.glob("*.steps.jsonl")), "the restart left a step index behind"
    U = read_curve(out)["displacement"]
    t_old, old = read_xdmf(out / "fields.xdmf")
    t_new, new = read_xdmf(out / f"fields_from_step{stopped}.xdmf")
    # every step once: the killed file steps 0, 1, ... up to the one before the checkpoint's (it may
    # have written a step or two more, computed again by the restart: they went), the resumed one
    # from the checkpoint's step to the end
    assert np.array_equal(t_old, U[:stopped]), (len(t_old), stopped)
    assert np.array_equal(t_new, U[stopped:])
    t_ref, ref = read_xdmf(reference / "fields.xdmf")
    assert np.array_equal(t_ref, U)
    for k in (1, len(old) - 1):
        assert (
            np.abs(by_position(old[k]) - by_position(ref[k])).max()
            <= RESTART_TOL * np.abs(by_position(ref[k])).max()
        )
    assert (
        np.abs(by_position(new[-1]) - by_position(ref[-1])).max()
        <= RESTART_TOL * np.abs(by_position(ref[-1])).max()
    )


# --- refusing a checkpoint of another run (in-process, every rank raises) ----------------------
@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    """A finished 3-step pure PD demo run (its checkpoint is at step 3)."""
    path = str(tmp_path_factory.mktemp("short")) if COMM.rank == 0 else None
    out = Path(COMM.bcast(path, root=0)) / "out"
    base = [*COARSE_CASES["pd"], "--steps", "3", "--no-pictures", "--quiet", "--out", str(out)]
    assert load_demo("cantilever").main(base) == 0
    return out, base


@pytest.mark.parametrize(
    "change, key",
    [
        (["--dx", "2e-5"], "args.dx is 3e-05 there but 2e-05 here"),
        (["--law", "bilinear"], "args.law is 'pmb' there but 'bilinear' here"),
        (["--G0", "6"], "args.G0 is 5.0 there but 6.0 here"),
        (["--steps", "4"], "args.steps is 3 there but 4 here"),
        (["--petsc-option", "snes_rtol=1e-3"], "args.petsc_option is [] there but ['snes_rtol=1e-3'] here"),
    ],
    ids=["dx", "law", "G0", "steps", "petsc option"],
)
def test_restart_refuses_another_parameter_set(short_run, change, key):
    out, base = short_run
    demo = load_demo("cantilever")
    expect_error(
        PdcoupleError,
        lambda: demo.main(base + change + ["--restart"]),
        f"checkpoint {out / 'checkpoint.npz'} belongs to another model or parameter set: {key}",
        "use another directory, or remove the checkpoint to start over",
    )


def test_restart_of_a_finished_run_is_accepted(short_run):
    """The counterpart: same parameters resume (here: nothing left to do)."""
    out, base = short_run
    assert load_demo("cantilever").main(base + ["--restart"]) == 0
    summary = COMM.bcast(json.loads((out / "summary.json").read_text()) if COMM.rank == 0 else None, root=0)
    assert summary["resumed_from_step"] == 3 and summary["load_steps"] == 3
    assert summary["files"]["fields_before_restart"] == [str(out / "fields.xdmf")]
    # no new fields file holding only the mesh: the run's fields are its last file's
    assert summary["files"]["fields"] == str(out / "fields.xdmf")
    assert not COMM.bcast(list(map(str, out.glob("fields_from_step*"))) if COMM.rank == 0 else None)


def test_restart_with_other_output_options_is_accepted(short_run):
    """Output options (runner.OUTPUT_OPTIONS) are not part of the fingerprint: resuming with others works;
    so are PETSc options that only report (a monitor added to see why a resumed run is slow)."""
    out, base = short_run
    more = ["--fields-every", "2", "--stress", "--petsc-option", "snes_monitor="]
    more += ["--petsc-option", "ksp_view="]
    assert load_demo("cantilever").main(base + more + ["--restart"]) == 0
    summary = COMM.bcast(json.loads((out / "summary.json").read_text()) if COMM.rank == 0 else None, root=0)
    assert summary["resumed_from_step"] == 3


SMALL = {
    "E": 2e11,
    "nu": 1 / 3,
    "thickness": 1.0,
    "crack": [(0.007, 0.0065), (0.0095, 0.0065)],
    "pull": 2e-5,
    "no_fail": None,
    "loads": (),
}


def small_problem(length: float, **change) -> DamageProblem:
    c = {**SMALL, **change}
    domain = pdc.mesh_from_script(
        ROOT / "meshes" / "rectangle.py",
        COMM,
        length=length,
        height=0.012,
        dx=1e-3,
        pd_box=(0.007, 0.004, 0.013, 0.008),
    )
    material = pdc.Material(c["E"], c["nu"])
    model = pdc.CoupledModel(domain, material, thickness=c["thickness"], band_poisson=c["nu"] != 1 / 3)
    bcs = [pdc.Dirichlet("left", ux=0.0, uy=0.0), pdc.Dirichlet("right", ux=c["pull"], uy=0.0)]
    law = PMB(critical_stretch(100.0, 2e11, model.horizon, model.plane))  # the same s0 throughout
    return DamageProblem(model, law, bcs, c["loads"], cracks=[c["crack"]], no_fail=c["no_fail"])


def test_runner_refuses_a_checkpoint_of_another_mesh(shared_tmp):
    """With no fingerprint from the caller, the runner's own (counts, law, control) tells meshes apart."""
    kw = dict(reaction="right", component=0, quiet=True)
    first = small_problem(0.02)
    assert run_steps(first, StepControl(steps=2), shared_tmp, **kw).ok
    first.destroy()
    other = small_problem(0.021)
    expect_error(
        PdcoupleError,
        lambda: run_steps(other, StepControl(steps=2), shared_tmp, restart=True, **kw),
        "belongs to another model or parameter set: model.n_cells is 240 there but 252 here",
    )
    other.destroy()


@pytest.mark.parametrize(
    "given, needle",
    [
        ({"problem": "tension"}, "fingerprint key 'problem' is one of pdcouple's own (model, problem, law"),
        ({"demo": "x", "law": "bilinear"}, "fingerprint key 'law' is one of pdcouple's own"),
        ("tension", "fingerprint must be a dict, got str"),
    ],
)
def test_runner_refuses_a_fingerprint_that_would_replace_its_own(shared_tmp, given, needle):
    """A caller's {"problem": ...} replaced the runner's problem digest: a checkpoint of another
    Young's modulus resumed without a word (fresh user). Refused before anything is written."""
    problem = small_problem(0.02)
    out = shared_tmp / "fingerprint"
    run = lambda: run_steps(problem, StepControl(steps=2), out, reaction="right", fingerprint=given)  # noqa: E731
    expect_error(PdcoupleError, run, needle)
    problem.destroy()
    assert not out.exists()


@pytest.mark.parametrize(
    "change, key",
    [
        ({"crack": [(0.007, 0.0055), (0.0095, 0.0055)]}, "problem.bonds cut by the initial cracks"),
        ({"pull": 3e-5}, "problem.Dirichlet values"),
        ({"E": 2.1e11}, "problem.bond stiffness"),
        ({"nu": 0.3}, "problem.continuum stiffness"),
        ({"thickness": 0.5}, "problem.bond stiffness"),
        ({"no_fail": (["right"], 8e-3)}, "problem.no-fail bonds"),
        ({"loads": [pdc.Traction("top", (0.0, 1e5))]}, "problem.loads"),
    ],
    ids=["crack", "dirichlet", "E", "nu", "thickness", "no-fail", "load"],
)
def test_runner_refuses_a_checkpoint_of_another_problem_on_the_same_mesh(shared_tmp, change, key):
    """A crack, condition, load or material the caller's fingerprint does not mention is still
    told apart (the run resumed with the old crack's bonds and the old pull before), 1-3 ranks."""
    kw = dict(reaction="right", component=0, quiet=True)
    first = small_problem(0.02)
    assert run_steps(first, StepControl(steps=2), shared_tmp, **kw).ok
    first.destroy()
    other = small_problem(0.02, **change)
    expect_error(
        PdcoupleError,
        lambda: run_steps(other, StepControl(steps=2), shared_tmp, restart=True, **kw),
        f"belongs to another model or parameter set: {key}",
    )
    other.destroy()
    same = small_problem(0.02)  # and the same problem resumes
    assert run_steps(same, StepControl(steps=2), shared_tmp, restart=True, **kw).resumed_from == 2
    same.destroy()


@pytest.mark.parametrize(
    "change, key",
    [
        ({"reaction": "left"}, "curve.reaction is 'right' there but 'left' here"),
        ({"component": 1}, "curve.component is 0 there but 1 here"),
        ({"displacement": lambda lam: 2e-5 * lam}, "curve.displacement is [0.5, 1.0] there"),
    ],
    ids=["reaction", "component", "displacement"],
)
def test_a_restart_with_another_force_or_displacement_is_refused(shared_tmp, change, key):
    """The curve's force went on from another reaction (its sign flipped mid-curve) or its
    displacement with another scale (a fresh user), without a word; 1-3 ranks."""
    kw = dict(reaction="right", component=0, quiet=True)
    first = small_problem(0.02)
    assert run_steps(first, StepControl(steps=2), shared_tmp, **kw).ok
    first.destroy()
    other = small_problem(0.02)
    expect_error(
        PdcoupleError,
        lambda: run_steps(other, StepControl(steps=2), shared_tmp, restart=True, **(kw | change)),
        f"belongs to another model or parameter set: {key}",
    )
    other.destroy()


def _older_checkpoint(out, entry: str, **kw) -> None:
    """A finished 2-step run's checkpoint in `out` without the fingerprint's `entry`, as an older
    version wrote it."""
    first = small_problem(0.02)
    assert run_steps(first, StepControl(steps=2), out, **kw).ok
    first.destroy()
    if COMM.rank == 0:
        path = out / "checkpoint.npz"
        with np.load(path) as z:
            data = {k: z[k] for k in z.files}
        meta = json.loads(str(data["meta"]))
        del meta["fingerprint"][entry]
        data["meta"] = np.array(json.dumps(meta))
        np.savez(path, **data)
    COMM.barrier()


def test_a_checkpoint_from_before_the_curve_entry_resumes(shared_tmp):
    """Checkpoints written before the curve's reaction and displacement were kept resume as before."""
    kw = dict(reaction="right", component=0, quiet=True)
    _older_checkpoint(shared_tmp, "curve", **kw)
    again = small_problem(0.02)
    assert run_steps(again, StepControl(steps=2), shared_tmp, restart=True, **kw).resumed_from == 2
    again.destroy()


def test_a_checkpoint_from_before_the_problem_digests_resumes_with_a_warning(shared_tmp):
    """Checkpoints of stop 18 and earlier hold no problem digests: refused ('problem is (missing)
    there'), they would have had to be thrown away (review); they resume, saying what is unchecked."""
    kw = dict(reaction="right", component=0, quiet=True)
    _older_checkpoint(shared_tmp, "problem", **kw)
    again = small_problem(0.02)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        assert run_steps(again, StepControl(steps=2), shared_tmp, restart=True, **kw).resumed_from == 2
    again.destroy()
    said = [str(w.message) for w in seen if issubclass(w.category, pdc.PdcoupleWarning)]
    assert (COMM.rank != 0) or any("written before the problem digests" in m for m in said)


def _owned_norm(problem) -> float:
    u = problem.u.x.array[: 2 * problem.model.nodes.n_owned]
    return float(np.sqrt(COMM.allreduce(float(u @ u))))


def test_restored_and_resumed_states_drop_petscs_cached_norm(shared_tmp):
    """After a restore (a failed step) u.vector.norm() gave the norm of the diverged iterate:
    the demos' final |u| after a convergence failure was wrong, and differed between rank counts."""
    p = small_problem(0.02)
    snap = p.snapshot()
    p.solve(0.5)
    moved = p.u.vector.norm()
    assert moved > 0 and np.isclose(moved, _owned_norm(p), rtol=1e-12)
    p.restore(snap)
    assert p.u.vector.norm() == _owned_norm(p) == 0.0
    p.destroy()
    kw = dict(reaction="right", component=0, quiet=True)
    first = small_problem(0.02)
    assert run_steps(first, StepControl(steps=2), shared_tmp, **kw).ok
    final = _owned_norm(first)
    first.destroy()
    again = small_problem(0.02)
    again.u.vector.norm()  # cached at zero
    assert run_steps(again, StepControl(steps=2), shared_tmp, restart=True, **kw).resumed_from == 2
    assert np.isclose(again.u.vector.norm(), final, rtol=1e-12) and final > 0
    again.destroy()


@pytest.mark.parametrize(
    "displacement, time_is", [(lambda lam: 2e-5 * lam, "displacement"), (lambda lam: -2e-5 * lam, "load")]
)
def test_fields_time_axis_increases_for_any_displacement_map(shared_tmp, displacement, time_is):
    """The XDMF time is the displacement where it increases with the load, else the load factor.

    A decreasing map (a displacement imposed in the negative direction) was written as the time
    and refused at step 1 (the time must increase), which ended the run.
    """
    problem = small_problem(0.02)
    kw = dict(reaction="right", component=0, quiet=True, displacement=displacement)
    run = run_steps(problem, StepControl(steps=3), shared_tmp, **kw)
    problem.destroy()
    assert run.ok, run.failure
    records = run.curve.records
    expected = [r.displacement if time_is == "displacement" else r.load for r in records]
    times = COMM.bcast(read_xdmf(shared_tmp / "fields.xdmf")[0] if COMM.rank == 0 else None, root=0)
    assert times == pytest.approx(expected, rel=1e-15, abs=0.0)
    assert len(times) == 4 and (time_is == "load") == (times[-1] == 1.0)


def _failing_second_write(monkeypatch) -> list:
    """On rank 0, the second checkpoint write (of step 1: step 0 is the first) fails (a full disk);
    the calls."""
    calls = []
    write = Checkpoint._write_file

    def failing(self, *args):
        calls.append(1)
        if len(calls) == 2:
            raise OSError("No space left on device")
        write(self, *args)

    if COMM.rank == 0:
        monkeypatch.setattr(Checkpoint, "_write_file", failing)
    return calls


def _failing_solve(problem, error: Exception, at_load: float) -> None:
    """problem.solve raises `error` from load factor `at_load` on (every rank)."""
    solve = problem.solve

    def failing(load, *args, **kw):
        if load > at_load:
            raise error
        return solve(load, *args, **kw)

    problem.solve = failing


KW = dict(reaction="right", component=0, quiet=True)


def test_a_failed_checkpoint_write_stops_the_run_on_every_rank(shared_tmp, monkeypatch):
    """The checkpoint is written on rank 0 at each step: its failure (a full disk, here at the
    second write) is raised on every rank at once, before another step is solved."""
    calls = _failing_second_write(monkeypatch)
    problem = small_problem(0.02)
    loads = []
    solve = problem.solve
    problem.solve = lambda load, *a, **kw: loads.append(load) or solve(load, *a, **kw)
    expect_error(
        PdcoupleError,
        lambda: run_steps(problem, StepControl(steps=4), shared_tmp, **KW),
        f"cannot write checkpoint {shared_tmp / 'checkpoint.npz'}: OSError: No space left on device",
    )
    problem.destroy()
    assert COMM.bcast(len(calls)) == 2  # no write after the failed one
    assert max(loads) == 0.25  # step 1's load: step 2 was never started


@pytest.mark.parametrize("every, expected", [(1e9, 2), (0.0, 5)], ids=["throttled", "every-step"])
def test_the_checkpoint_goes_to_the_disk_every_sync_every_seconds_and_at_the_end(
    shared_tmp, monkeypatch, every, expected
):
    """fsync at the first write, then when SYNC_EVERY seconds have passed, and once at the end of
    the run if the last write was not synced: 2 for a 4-step run with a long interval (steps 0 and
    the end), 5 when every write syncs (steps 0-4, none at the end). The file holds the last step."""
    import pdcouple.checkpoint as checkpoint

    synced = []
    fsync = os.fsync
    monkeypatch.setattr(checkpoint, "SYNC_EVERY", every)
    monkeypatch.setattr(os, "fsync", lambda fd: synced.append(fd) or fsync(fd))
    problem = small_problem(0.02)
    run = run_steps(problem, StepControl(steps=4), shared_tmp, **KW)
    problem.destroy()
    assert run.ok
    assert COMM.bcast(len(synced)) == expected
    saved = read_checkpoint(shared_tmp)
    assert [r["step"] for r in saved["meta"]["curve"]] == [0, 1, 2, 3, 4]


def test_a_resumed_run_keeps_the_counts_of_the_whole_run(shared_tmp, monkeypatch):
    """Relaxations, secant solves and factorisations of the steps before the checkpoint are counted
    after a restart (they started again from 0, so summary.json of a resumed run said fewer than
    happened)."""
    problem = small_problem(0.02)
    solve = problem.solve

    def counting(load, *args, **kw):  # as if every solve had needed a relaxation and a secant solve
        problem.relaxations += 1
        problem.secant_solves += 2
        return solve(load, *args, **kw)

    problem.solve = counting
    _failing_solve(problem, RuntimeError("killed"), at_load=0.6)  # stops in step 3 of 4
    with pytest.raises(RuntimeError, match="killed"):
        run_steps(problem, StepControl(steps=4), shared_tmp, **KW)
    before = (problem.relaxations, problem.secant_solves)
    factorised = problem.factorisations  # those of steps 1-2 and of the failed step 3
    problem.destroy()
    resumed = small_problem(0.02)
    run = run_steps(resumed, StepControl(steps=4), shared_tmp, restart=True, **KW)
    assert run.ok and run.resumed_from == 2
    assert before[0] >= 2 and (resumed.relaxations, resumed.secant_solves) == before
    assert run.wall_time_before > 0  # the time of steps 1-2 (summary.json said only the resumed part's)
    # factorisations too (a resumed cantilever said 1 where the whole run made 2): at least those of
    # the checkpointed steps and the resumed run's own
    assert factorised >= 1 and resumed.factorisations >= resumed._lowrank.factorisations + 1
    resumed.destroy()


def test_checkpoint_without_this_meshs_nodes_is_refused(shared_tmp):
    """Same fingerprint, but the stored node keys are not this mesh's: refused on every rank, no hang."""
    kw = dict(reaction="right", component=0, quiet=True)
    problem = small_problem(0.02)
    assert run_steps(problem, StepControl(steps=2), shared_tmp, **kw).ok
    path = shared_tmp / "checkpoint.npz"
    if COMM.rank == 0:
        with np.load(path) as z:
            data = {k: z[k] for k in z.files}
        data["node_key"] = data["node_key"] + 10_000
        np.savez(path, **data)
    COMM.barrier()
    expect_error(
        PdcoupleError,
        lambda: run_steps(problem, StepControl(steps=2), shared_tmp, restart=True, **kw),
        f"checkpoint {path} holds no node with key",
        "it was written for another mesh",
    )
    problem.destroy()


def test_corrupt_checkpoint_is_refused_on_every_rank(shared_tmp):
    """A checkpoint cut short (a disk filled up, a copy stopped): np.load raises BadZipFile on
    rank 0, which must reach every rank as a PdcoupleError naming the file (else the others
    wait in the broadcast forever)."""
    kw = dict(reaction="right", component=0, quiet=True)
    problem = small_problem(0.02)
    assert run_steps(problem, StepControl(steps=2), shared_tmp, **kw).ok
    path = shared_tmp / "checkpoint.npz"
    if COMM.rank == 0:
        path.write_bytes(path.read_bytes()[:200])
    COMM.barrier()
    expect_error(
        PdcoupleError,
        lambda: run_steps(problem, StepControl(steps=2), shared_tmp, restart=True, **kw),
        f"cannot read checkpoint {path}: BadZipFile",
    )
    problem.destroy()


# --- the write is atomic -------------------------------------------------------------------------
def _fake_stepper(k: int) -> SimpleNamespace:
    """What Checkpoint._write reads from a stepper, tagged with the write number k."""
    return SimpleNamespace(
        state_dict=lambda: {"k": k},
        problem=SimpleNamespace(state_dict=lambda: {"load": k}),
        curve=SimpleNamespace(to_json=lambda: json.dumps([{"step": s} for s in range(k + 1)])),
    )


@serial_only
def test_checkpoint_file_is_never_partial(tmp_path):
    """Kill a process writing checkpoints in a loop at random moments, 40 times.

    The file always loads whole and self-consistent (write k holds k
    everywhere), also when the kill landed inside a write (the temporary file
    is then left behind).
    """
    checkpoint = Checkpoint(tmp_path, {"case": "atomic"})
    n = 300_000  # about 12 MB per file, written with fsync: a kill often lands mid-write
    keys = np.arange(n, dtype=np.int64)
    rng = np.random.default_rng(11)

    def write(k: int) -> None:
        full = np.full(n, float(k))
        order = (np.arange(n), np.arange(n))
        nodes, bonds = (np.column_stack([full, -full]),), (full, full >= 0, full)
        checkpoint._write(_fake_stepper(k), (keys, keys), order, nodes, bonds)

    write(0)  # a complete checkpoint exists before the first kill
    mid_write = 0
    for _ in range(40):
        pid = os.fork()
        if pid == 0:  # the child only writes files (no MPI) until it is killed
            try:
                k = 0
                while True:
                    k += 1
                    write(k)
            finally:
                os._exit(0)
        time.sleep(rng.uniform(0.0, 0.08))
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        tmp = tmp_path / f".checkpoint.npz.{pid}.tmp"  # the writer's
        mid_write += tmp.exists()
        checkpoint.remove_temporaries()  # as the next run does
        assert not tmp.exists()
        data = read_checkpoint(tmp_path)
        k = data["meta"]["stepper"]["k"]
        assert data["meta"]["fingerprint"] == {"case": "atomic"}
        assert data["meta"]["problem"]["load"] == k and len(data["meta"]["curve"]) == k + 1
        assert np.array_equal(data["node_key"], keys) and np.array_equal(data["bond_key"], keys)
        assert np.all(data["u"][:, 0] == k) and np.all(data["u"][:, 1] == -k)
        assert np.all(data["smax"] == k) and np.all(data["damage"] == k) and np.all(data["broken"])
    print(f"40 kills, {mid_write} inside a write: the checkpoint loaded whole every time")
    assert mid_write >= 5, f"only {mid_write} of 40 kills landed inside a write: the test did not test much"


def test_the_peak_is_in_the_direction_of_the_first_reaction():
    """Past the PD-FEM interface a fresh user's beam reversed its reaction (-1561 N at the peak,
    +1875 N later): the largest |reaction| gave +1989 N as the peak."""
    R = [0.0, -500.0, -1561.0, -900.0, 300.0, 1875.0]
    rec = lambda k: StepRecord(k, 0.1 * k, 1e-5 * k, R[k], 0, 0, 1, 1, 0.0, 0, 0.0)  # noqa: E731
    curve = Curve([rec(k) for k in range(len(R))])
    assert curve.peak() == (-1561.0, 2e-5)
    assert Curve([rec(0)]).peak() == (0.0, 0.0)
    R[1:] = [500.0, 1561.0, 900.0, -300.0, -1875.0]
    assert Curve([rec(k) for k in range(len(R))]).peak() == (1561.0, 2e-5)
    R[1:] = [1e-6, -800.0, -1561.0, -900.0, 0.0]  # a round-off first (review): not its sign
    assert Curve([rec(k) for k in range(len(R))]).peak() == (-1561.0, 1e-5 * 3)


def test_curve_columns_and_json_follow_the_records():
    """The curve's cached columns and JSON equal a fresh conversion after appends and a replacement."""
    rec = lambda k: StepRecord(k, 0.1 * k, 1e-7 * k, 10.0 * k, np.int64(k), 1, 2, 3, 1e-9, 0, 0.5 * k)  # noqa: E731
    curve = Curve([rec(0)])
    assert curve.column("reaction").tolist() == [0.0]
    for k in range(1, 5):
        curve.records.append(rec(k))
        assert json.loads(curve.to_json()) == json.loads(json.dumps(curve.as_dicts(), default=float))
    assert curve.column("step").tolist() == [0, 1, 2, 3, 4]
    assert curve.column("broken").dtype == np.int64 and curve.peak() == (40.0, 4e-7)
    curve.records = [rec(7), rec(8)]  # replaced (a restart): the cache starts again
    assert curve.column("step").tolist() == [7, 8]
    assert [r["step"] for r in json.loads(curve.to_json())] == [7, 8]
    curve.records[-1] = rec(9)  # the last record swapped for another object
    assert curve.column("step").tolist() == [7, 9]
    with pytest.raises(KeyError):
        curve.column("no such column")


def _times(path: Path) -> list[float]:
    """The time of every step of an XDMF file (from its index as written)."""
    import re

    return [float(t) for t in re.findall(r'<Time Value="([^"]+)"', path.read_text())]


def test_a_run_that_raised_resumes_with_every_step_in_one_fields_file(shared_tmp):
    """A run that raised closed its fields file (index removed) up to its last step, and its
    restart wrote the checkpoint's step again: twice across the files (re-attack review). The file
    now keeps its index, and the restart cuts it before the checkpoint's step."""
    kw = dict(reaction="right", component=0, quiet=True)
    control = StepControl(steps=6)
    problem = small_problem(0.02)
    solve = problem.solve

    def failing(load, *args, **kwargs):  # on every rank alike, at the fifth step
        if load > 4.5 / 6:
            raise PdcoupleError("stopped by the test")
        return solve(load, *args, **kwargs)

    problem.solve = failing
    with pytest.raises(PdcoupleError, match="stopped by the test"):
        run_steps(problem, control, shared_tmp, **kw)
    problem.destroy()
    resumed = small_problem(0.02)
    run = run_steps(resumed, control, shared_tmp, restart=True, **kw)
    resumed.destroy()
    assert run.ok and run.resumed_from == 4
    times = COMM.bcast(
        [_times(p) for p in sorted(shared_tmp.glob("fields*.xdmf"))] if COMM.rank == 0 else None, root=0
    )
    every = [t for part in times for t in part]
    assert sorted(every) == sorted(set(every)) and len(every) == 7, times  # steps 0..6, each once


def test_an_interrupted_run_names_its_checkpoint_and_resumes(shared_tmp):
    """Ctrl-C mid-run (a KeyboardInterrupt, here at the fourth step on every rank) leaves the
    checkpoint of the step before, names it and how to resume; the restart resumes from it."""
    control = StepControl(steps=6)
    problem = small_problem(0.02)
    _failing_solve(problem, KeyboardInterrupt(), at_load=3.5 / 6)
    with pytest.raises(KeyboardInterrupt) as info:
        run_steps(problem, control, shared_tmp, **KW)
    problem.destroy()
    notes = getattr(info.value, "__notes__", [])
    assert f"{shared_tmp / 'checkpoint.npz'} holds step 3: run again with --restart" in " ".join(notes)
    resumed = small_problem(0.02)
    run = run_steps(resumed, control, shared_tmp, restart=True, **KW)
    resumed.destroy()
    assert run.ok and run.resumed_from == 3 and run.curve.records[-1].step == 6


@serial_only
def test_ctrl_c_ends_a_serial_program_with_its_notes_and_status_130(capsys):
    """run_program: an interrupted serial program prints one line and the run's notes, no
    traceback, and exits with 128 + SIGINT."""

    def main():
        err = KeyboardInterrupt()
        err.add_note("out/checkpoint.npz holds step 7: run again with --restart (restart=True) to resume")
        raise err

    with pytest.raises(SystemExit) as info:
        pdc.run_program(main, COMM)
    assert info.value.code == 130
    err = capsys.readouterr().err
    assert "interrupted (Ctrl-C)\nout/checkpoint.npz holds step 7" in err and "Traceback" not in err


KILLED_BEFORE_LAST_CHECKPOINT = """
import sys, time
sys.path.insert(0, {tests!r})
import test_restart as T
from pdcouple.checkpoint import Checkpoint
from pdcouple.runner import run_steps
from pdcouple.stepping import StepControl

write, calls = Checkpoint._write_file, []

def stalled_last(self, *args):  # the 7th write (steps 0..6) waits: the process is killed meanwhile
    calls.append(1)
    if len(calls) == 7:
        open({out!r} + ".stalled", "w").close()
        time.sleep(120)
    write(self, *args)

Checkpoint._write_file = stalled_last
run_steps(T.small_problem(0.02), StepControl(steps=6), {out!r}, reaction="right", component=0, quiet=True)
"""


@serial_only
def test_a_kill_between_the_last_step_and_its_checkpoint_resumes_with_each_step_once(tmp_path):
    """Killed while the last step's checkpoint is written (before its fields and curve; the
    fields closed first until stop 20, re-attack review): the restart resumes from step 5, and
    every step is in one fields file once."""
    out = tmp_path / "out"
    script = KILLED_BEFORE_LAST_CHECKPOINT.format(tests=str(ROOT / "tests"), out=str(out))
    with open(tmp_path / "stderr", "w") as err:
        proc = subprocess.Popen(
            [sys.executable, "-c", script], stderr=err, env=MPI_ENV, start_new_session=True, cwd=ROOT
        )
        t0 = time.monotonic()
        try:
            while not Path(f"{out}.stalled").exists():
                assert proc.poll() is None, (tmp_path / "stderr").read_text()[-2000:]
                assert time.monotonic() - t0 < 120, "the last checkpoint write not reached"
                time.sleep(0.005)
        finally:
            kill_session(proc)
    problem = small_problem(0.02)
    run = run_steps(problem, StepControl(steps=6), out, restart=True, **KW)
    problem.destroy()
    assert run.ok and run.resumed_from == 5
    every = [t for p in sorted(out.glob("fields*.xdmf")) for t in _times(p)]
    assert sorted(every) == sorted(set(every)) and len(every) == 7, every  # steps 0..6, each once


@serial_only
def test_importing_pdcouple_keeps_pythons_ctrl_c_handler():
    """gmsh 4.8, imported through dolfinx's gmshio, sets SIGINT to the system default until
    gmsh.finalize() (on the meshing rank only): Ctrl-C killed the other ranks without a word."""
    code = (
        "import signal; signal.signal(signal.SIGINT, signal.default_int_handler); import pdcouple; "
        "print(signal.getsignal(signal.SIGINT) is signal.default_int_handler)"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.stdout.strip() == "True", proc.stdout + proc.stderr[-2000:]


def test_a_fresh_run_removes_the_pictures_its_predecessors_summary_lists(shared_tmp):
    """A finished run's directory is replaced: a run without pictures (--no-pictures) kept the
    earlier run's PNGs beside its own summary (docs review). Files the summary lists outside
    the directory stay."""
    out, outside = shared_tmp / "out", shared_tmp / "mine.png"
    if COMM.rank == 0:
        out.mkdir()
        for name in ("damage.png", "curve.png", "mine.png"):
            (out / name).write_bytes(b"old")
        outside.write_bytes(b"mine")
        files = {
            "damage_png": str(out / "damage.png"),
            "curve_png": os.path.relpath(out / "curve.png"),  # a relative --out (make demo's)
            "user": str(outside),
        }
        (out / "summary.json").write_text(json.dumps({"demo": "test", "files": files}))
    COMM.barrier()
    problem = small_problem(0.02)
    run_steps(problem, StepControl(steps=2), out, **KW)
    problem.destroy()
    left = ["damage.png", "curve.png", "mine.png"]
    left = COMM.bcast([(out / n).exists() for n in left] + [outside.exists()] if COMM.rank == 0 else None)
    assert left == [False, False, True, True]  # out/mine.png: not listed (the user's outside is)


def test_a_run_removes_the_temporaries_of_killed_writes(shared_tmp):
    """A picture write killed midway left .curve.<random>.tmp.png for good (a fresh user)."""
    kw = dict(reaction="right", component=0, quiet=True)
    left = [
        shared_tmp / ".curve.k3j2.tmp.png",
        shared_tmp / ".summary.x8q1.tmp.json",
        shared_tmp / ".checkpoint.npz.77.tmp",
    ]
    mine = shared_tmp / "notes.tmp.txt"  # not a temporary of pdcouple's: kept
    if COMM.rank == 0:
        for path in [*left, mine]:
            path.write_bytes(b"half")
    COMM.barrier()
    problem = small_problem(0.02)
    assert run_steps(problem, StepControl(steps=1), shared_tmp, **kw).ok
    problem.destroy()
    gone = COMM.bcast([not p.exists() for p in left] + [mine.exists()] if COMM.rank == 0 else None, root=0)
    assert all(gone)


@serial_only
def test_ctrl_c_right_after_the_checkpoint_rename_names_the_step_the_file_holds(shared_tmp, monkeypatch):
    """A signal delivered as the rename returns (before the bookkeeping) named the step before
    the one in the file (review): the note reads the step from the file."""
    import pdcouple.checkpoint as checkpoint

    real, calls = os.replace, []

    def replace(a, b):  # step 2's checkpoint is in place when Ctrl-C comes
        real(a, b)
        calls.append(str(b).endswith("checkpoint.npz"))
        if sum(calls) == 3 and calls[-1]:
            raise KeyboardInterrupt

    monkeypatch.setattr(checkpoint.os, "replace", replace)
    problem = small_problem(0.02)
    with pytest.raises(KeyboardInterrupt) as info:
        run_steps(problem, StepControl(steps=6), shared_tmp, **KW)
    problem.destroy()
    assert read_checkpoint(shared_tmp)["meta"]["curve"][-1]["step"] == 2
    assert any("holds step 2: run again with --restart" in n for n in info.value.__notes__)


def test_an_option_added_since_at_its_default_does_not_refuse_an_older_checkpoint():
    """The L-panel demos' new --growth (default None) made every earlier checkpoint 'another
    parameter set' (review): a missing argument that is None here compares equal, a set one not."""
    from pdcouple.checkpoint import _first_difference

    stored = {"args": {"dx": 0.005}, "model": {"n": 3}}
    assert _first_difference(stored, {"args": {"dx": 0.005, "growth": None}, "model": {"n": 3}}) is None
    assert (
        _first_difference(stored, {"args": {"dx": 0.005, "growth": 0.5}, "model": {"n": 3}})[0]
        == "args.growth"
    )
    assert _first_difference(stored, {"args": {"dx": 0.005}, "model": {"n": 3, "m": None}})[0] == "model.m"


def test_an_interrupted_checkpoint_write_leaves_no_zipfile_behind(tmp_path, monkeypatch):
    """Ctrl-C inside np.savez left its ZipFile to the garbage collector, which closed it after the
    file: "Exception ignored in ZipFile.__del__ ... seek of closed file" after the run's two lines
    (review). It is closed at once now (the caller, _write_file, removes the temporary file)."""
    import gc

    unraisable = []
    monkeypatch.setattr(sys, "unraisablehook", unraisable.append)
    real, calls = np.lib.format.write_array, []

    def interrupted(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:  # a third of the way through the arrays
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(np.lib.format, "write_array", interrupted)
    n = np.arange(4)
    arrays = dict(keys=(n, n), order=(n, n), nodes=(np.zeros((4, 2)),), bonds=(n * 0.0, n > 9, n * 0.0))
    tmp = tmp_path / "c.tmp"
    with pytest.raises(KeyboardInterrupt):
        Checkpoint._savez(tmp, text="{}", extra=None, **arrays)
    gc.collect()
    assert not unraisable, [str(u.exc_value) for u in unraisable]


def test_a_resumed_run_calls_its_hook_for_the_checkpoints_step_again(shared_tmp):
    """A kill between a step's checkpoint and the end of its on_step hook lost the hook's record of
    that step for good: the restart called it from the next step on (fresh user: step 14 missing
    from a table of its own). The hook now runs again for the checkpoint's step."""
    control = StepControl(steps=6)
    seen = []

    def interrupted(stepper, record):  # stopped inside the hook of step 3, after its checkpoint
        if record.step == 3:
            raise KeyboardInterrupt
        seen.append(record.step)

    problem = small_problem(0.02)
    with pytest.raises(KeyboardInterrupt):
        run_steps(problem, control, shared_tmp, on_step=interrupted, **KW)
    problem.destroy()
    assert seen == [0, 1, 2]
    resumed = small_problem(0.02)
    hook = lambda stepper, record: seen.append(record.step)  # noqa: E731
    run = run_steps(resumed, control, shared_tmp, restart=True, on_step=hook, **KW)
    resumed.destroy()
    assert run.resumed_from == 3 and seen == [0, 1, 2, 3, 4, 5, 6]


def test_a_checkpoint_write_on_a_full_disk_leaves_no_unraisable_error(tmp_path, monkeypatch):
    """On a full disk the interrupted savez's ZipFile failed again when it closed, from its
    __del__: "Exception ignored in: <function ZipFile.__del__ ...> OSError: [Errno 28]" before the
    run's own message (fresh user). The write's error is raised; the second one is not printed,
    and the hook is the caller's again afterwards."""
    import errno
    import gc
    import io

    from pdcouple import checkpoint

    class Full(io.FileIO):  # room for 100 bytes: the first array fails, and the ZipFile's close
        def write(self, b):
            if self.tell() + len(b) > 100:
                raise OSError(errno.ENOSPC, "No space left on device")
            return super().write(b)

    unraisable = []
    hook = unraisable.append
    monkeypatch.setattr(sys, "unraisablehook", hook)
    monkeypatch.setattr(checkpoint, "open", lambda path, mode: Full(path, mode), raising=False)
    n = np.arange(40)
    arrays = dict(keys=(n, n), order=(n, n), nodes=(np.zeros((40, 2)),), bonds=(n * 0.0, n > 9, n * 0.0))
    with pytest.raises(OSError, match="No space left on device"):
        Checkpoint._savez(tmp_path / "c.tmp", text="{}", extra=None, **arrays)
    gc.collect()
    assert not unraisable, [str(u.exc_value) for u in unraisable]
    assert sys.unraisablehook is hook
