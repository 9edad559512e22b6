"""pdcouple.io: XDMF time series, JSON/CSV tables, gathers, progress lines."""

import io as stdio
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from _support import PYTHON, ROOT, expect_error, mpirun, read_xdmf, run, serial_only, small_plate
from mpi4py import MPI

import pdcouple as pdc
from pdcouple import _dolfinx as dfx
from pdcouple.fields import FieldWriter, finish_fields, steps_path
from pdcouple.io import (
    CsvLog,
    Progress,
    atomic_write,
    element_kinds,
    gather_bonds,
    gather_mesh,
    gather_nodes,
    read_csv,
    write_csv,
    write_json,
)

COMM = MPI.COMM_WORLD


@pytest.fixture(scope="module")
def model():
    return small_plate(COMM, "tri")


def on_root(fn):
    """Run fn() on rank 0 and broadcast its result (so every rank asserts the same)."""
    result = None
    if COMM.rank == 0:
        try:
            result = fn()
        except Exception as err:  # noqa: BLE001 - turned into a failure on every rank
            result = err
    result = COMM.bcast(result, root=0)
    if isinstance(result, Exception):
        raise result
    return result


def displacement(x, k):
    return np.column_stack([1e-4 * (k + 1) * x[:, 0] + 2e-5 * x[:, 1], -3e-5 * x[:, 0] + 5e-5 * k * x[:, 1]])


@pytest.mark.mpi
def test_xdmf_time_series_reads_back(model, shared_tmp):
    nodes = model.nodes
    u = dfx.Function(model.V)
    times = [0.0, 0.25, 0.25 + 1e-9, 1.0 / 3.0]  # times that 6 printed digits would not tell apart
    with FieldWriter(model, shared_tmp / "fields.xdmf") as out:
        for k, t in enumerate(times):
            dfx.function_array(u)[:] = displacement(nodes.x, k).ravel()
            damage = np.where(nodes.is_pd, 0.1 * k + nodes.x[:, 0], 0.0)
            out.write(t, u=u, fields={"damage": damage, "twice_x": 2.0 * nodes.x[: nodes.n_owned]})
        assert out.n_steps == len(times)
    kinds = COMM.allreduce(
        np.bincount(element_kinds(model)[: dfx.num_owned(model.domain.mesh, 2)], minlength=3)
    )

    def check():
        files = sorted(p.name for p in shared_tmp.iterdir())
        t_read, steps = read_xdmf(shared_tmp / "fields.xdmf")
        errors = []
        for k, s in enumerate(steps):
            x = s["points"]
            U = s["point"]["displacement"][:, :2]
            errors.append(np.abs(U - displacement(x, k)).max() / np.abs(displacement(x, k)).max())
            is_pd = s["point"]["is_pd"] > 0.5
            expected = np.where(is_pd, 0.1 * k + x[:, 0], 0.0)
            errors.append(np.abs(s["point"]["damage"] - expected).max())
            errors.append(np.abs(s["point"]["twice_x"][:, :2] - 2 * x).max() / x.max())
        last = steps[-1]
        return {
            "files": files,
            "times": t_read,
            "n_points": len(last["points"]),
            "error": max(errors),
            "n_pd": int(np.count_nonzero(last["point"]["is_pd"] > 0.5)),
            "kinds": np.bincount(last["cell"]["element_kind"].astype(int), minlength=3).tolist(),
            "fields": sorted(last["point"]),
        }

    r = on_root(check)
    assert r["files"] == ["fields.bin", "fields.h5", "fields.xdmf"]  # one set per run, also under MPI
    assert r["times"] == pytest.approx(times, rel=1e-15)
    assert r["n_points"] == model.n_nodes
    assert r["error"] < 1e-12
    assert r["n_pd"] == model.n_pd
    assert r["kinds"] == kinds.tolist()
    assert r["fields"] == ["damage", "displacement", "is_pd", "twice_x"]


# A process writing 3 steps of the small plate's fields, then killed (SIGKILL) with the file open.
KILLED_WRITER = """
import os, signal, sys
import numpy as np
from mpi4py import MPI
sys.path.insert(0, {tests!r})
from _support import small_plate
from pdcouple.fields import FieldWriter
model = small_plate(MPI.COMM_WORLD, "tri")
out = FieldWriter(model, {path!r})
for k in range({steps}):
    x = model.nodes.x
    u = np.column_stack([x[:, 0] * (k + 1), -x[:, 1]])
    out.write(0.5 * k + 0.25, u=u, fields={{"damage": x[:, 0] + k}})
MPI.COMM_WORLD.barrier()
os.kill(os.getpid(), signal.SIGKILL)
"""


@serial_only
@pytest.mark.parametrize("ranks, steps", [(1, 3), (2, 3), (1, 0)], ids=["1-rank", "2-ranks", "before-step-1"])
def test_fields_of_a_killed_writer_are_kept_and_finished(tmp_path, ranks, steps):
    script = tmp_path / "writer.py"
    path = tmp_path / "fields.xdmf"
    script.write_text(KILLED_WRITER.format(tests=str(ROOT / "tests"), path=str(path), steps=steps))
    cmd = [PYTHON, str(script)] if ranks == 1 else mpirun(ranks, str(script))
    proc = run(cmd)
    assert proc.returncode != 0 and (tmp_path / "fields.steps.jsonl").exists(), proc.stderr[-2000:]
    assert finish_fields(tmp_path) == [path]
    assert not (tmp_path / "fields.steps.jsonl").exists()
    if steps == 0:  # killed before its first step: the mesh, in an .h5 that opens (it did not)
        dfx.xdmf_file(MPI.COMM_SELF, path, "r").close()
        assert "Collection" not in path.read_text()  # the mesh alone: VTK's reader crashed on an empty one
        return
    times, written = read_xdmf(path)
    assert times == [0.25, 0.75, 1.25]
    for k, step in enumerate(written):
        x = step["points"]
        assert (
            np.abs(
                step["point"]["displacement"][:, :2] - np.column_stack([x[:, 0] * (k + 1), -x[:, 1]])
            ).max()
            < 1e-15
        )
        assert np.abs(step["point"]["damage"] - (x[:, 0] + k)).max() < 1e-15
    assert finish_fields(tmp_path) == []  # nothing left to finish


def _write_and_keep_index(model, path, times):
    """Write the steps; a copy of the index the writer removes on closing (as a killed run leaves it)."""
    with FieldWriter(model, path) as out:
        for t in times:
            out.write(t, u=model.nodes.x)
        kept = steps_path(path).read_text() if COMM.rank == 0 else None
    return kept


@pytest.mark.mpi
def test_finishing_a_damaged_fields_file_names_it_on_every_rank(model, shared_tmp):
    index = _write_and_keep_index(model, shared_tmp / "cut.xdmf", [1.0, 2.0])
    if COMM.rank == 0:  # the index of a killed run, and its data cut short (disk full, say)
        steps_path(shared_tmp / "cut.xdmf").write_text(index)
        data = shared_tmp / "cut.bin"
        data.write_bytes(data.read_bytes()[:-8])
    COMM.barrier()
    expect_error(
        pdc.PdcoupleError,
        lambda: finish_fields(shared_tmp, COMM),
        "cannot finish a fields file",
        str(shared_tmp / "cut.steps.jsonl"),
        "cut.bin holds",
        "its step 2 needs",
        "cut.xdmf keeps the first 1 of 2 steps",
    )
    times = COMM.bcast(read_xdmf(shared_tmp / "cut.xdmf")[0] if COMM.rank == 0 else None)
    assert list(times) == [1.0]  # the whole step; the .xdmf pointed past the end of the file


@pytest.mark.mpi
def test_finishing_goes_on_past_a_damaged_file_and_a_finished_one(model, shared_tmp):
    """Three indexes: a damaged file (first in order) is named, its index kept as .unfinished, and
    does not stop the others; a file already finished (killed before its index was removed) is
    finished again to the same steps; an index of the older layout (dolfinx's functions) is named.
    Before, the first failure stopped the loop, on every restart."""
    kept = {
        n: _write_and_keep_index(model, shared_tmp / f"{n}.xdmf", [1.0, 2.0]) for n in ("a_cut", "b_done")
    }
    if COMM.rank == 0:
        for name, index in kept.items():
            steps_path(shared_tmp / f"{name}.xdmf").write_text(index)
        (shared_tmp / "a_cut.bin").write_bytes(b"")
        step = json.dumps([1.0, ["displacement", "is_pd", "element_kind"], ["displacement"]])
        (shared_tmp / "c_old.steps.jsonl").write_text(f'{{"file": "c_old.xdmf"}}\n{step}\n')
    COMM.barrier()
    expect_error(
        pdc.PdcoupleError,
        lambda: finish_fields(shared_tmp, COMM),
        "a_cut.steps.jsonl: PdcoupleError",
        "c_old.steps.jsonl: PdcoupleError: index of format 1, not 2",
    )
    names = COMM.bcast(sorted(p.name for p in shared_tmp.glob("*.steps.jsonl*")) if COMM.rank == 0 else None)
    assert names == ["a_cut.steps.jsonl.unfinished", "c_old.steps.jsonl.unfinished"]
    times = COMM.bcast(read_xdmf(shared_tmp / "b_done.xdmf")[0] if COMM.rank == 0 else None)
    assert times == [1.0, 2.0]


@serial_only
def test_fields_of_a_running_writer_open_in_paraview(tmp_path):
    """The .xdmf is brought up to date after every step: a killed run's file opens with every step
    even before finish_fields (dolfinx's HDF5 file opened only once closed)."""
    script = tmp_path / "writer.py"
    script.write_text(KILLED_WRITER.format(tests=str(ROOT / "tests"), path=str(tmp_path / "f.xdmf"), steps=3))
    assert run([PYTHON, str(script)]).returncode != 0
    times, written = read_xdmf(tmp_path / "f.xdmf")
    assert times == [0.25, 0.75, 1.25]
    x = written[2]["points"]
    assert np.abs(written[2]["point"]["damage"] - (x[:, 0] + 2)).max() < 1e-15


@pytest.mark.mpi
def test_field_writer_rejects_wrong_length_on_every_rank(model, shared_tmp):
    with FieldWriter(model, shared_tmp / "bad.xdmf") as out:
        with pytest.raises(pdc.PdcoupleError, match="damage.*local nodes"):
            out.write(0.0, fields={"damage": np.zeros(model.nodes.n_local + 1)})
        with pytest.raises(pdc.PdcoupleError, match="reserved|not one of"):
            out.write(0.0, fields={"is_pd": np.zeros(model.nodes.n_local)})
        out.write(0.0)  # still usable
        with pytest.raises(pdc.PdcoupleError, match="does not exceed the previous"):
            out.write(0.0)
        assert out.n_steps == 1


@pytest.mark.mpi
def test_json_and_csv_read_back(shared_tmp):
    data = {
        "peak_force": np.float64(1650.5),
        "steps": np.int64(60),
        "curve": np.linspace(0, 1, 3),
        "nan": np.nan,
    }
    write_json(shared_tmp / "out" / "summary.json", data, COMM)
    x, y = np.linspace(0.0, 1.2e-6, 7), np.array([0, 1, 2, 3, 2, 1, 0.5]) * 1e3
    write_csv(
        shared_tmp / "out" / "curve.csv",
        {"U (m)": x, "F (N)": y, "short": [1, 2], "missing": [None, 3.0, *[None] * 5]},
        COMM,
        header="units: m, N",
    )

    def read():
        d = json.loads((shared_tmp / "out" / "summary.json").read_text())
        text = (shared_tmp / "out" / "curve.csv").read_text()
        table = np.genfromtxt(shared_tmp / "out" / "curve.csv", delimiter=",", skip_header=2)
        names = text.splitlines()[1].split(",")
        return d, text.splitlines()[0], names, table, sorted(p.name for p in (shared_tmp / "out").iterdir())

    d, first, names, table, files = on_root(read)
    assert d == {"peak_force": 1650.5, "steps": 60, "curve": [0.0, 0.5, 1.0], "nan": None}
    assert first == "# units: m, N"
    assert names == ["U (m)", "F (N)", "short", "missing"]
    assert "None" not in on_root(lambda: (shared_tmp / "out" / "curve.csv").read_text())  # it wrote None
    np.testing.assert_array_equal(table[:, 0], x)  # repr() keeps every digit
    np.testing.assert_array_equal(table[:, 1], y)
    assert table[:2, 2].tolist() == [1, 2] and np.isnan(table[2:, 2]).all()
    assert files == ["curve.csv", "summary.json"]  # no temporary files left
    back = read_csv(shared_tmp / "out" / "curve.csv")  # every rank reads it
    assert list(back) == ["U (m)", "F (N)", "short", "missing"]
    assert np.isnan(back["missing"][0]) and back["missing"][1] == 3.0
    np.testing.assert_array_equal(back["U (m)"], x)
    np.testing.assert_array_equal(back["F (N)"], y)
    assert back["short"][:2].tolist() == [1, 2] and np.isnan(back["short"][2:]).all()


@pytest.mark.mpi
def test_csv_log_grows_like_write_csv(shared_tmp):
    """A CsvLog written after every row holds what write_csv writes from the whole columns."""
    x, y = np.linspace(0.0, 1.0, 9), np.arange(9) ** 2
    log = CsvLog(shared_tmp / "log" / "grown.csv", header=["first line", "second"])
    for n in (1, 2, 5, 9):
        log.write({"x": x[:n], "y": y[:n]}, COMM)
    write_csv(shared_tmp / "log" / "whole.csv", {"x": x, "y": y}, COMM, header=["first line", "second"])
    grown = on_root(lambda: (shared_tmp / "log" / "grown.csv").read_bytes())
    assert grown == on_root(lambda: (shared_tmp / "log" / "whole.csv").read_bytes())
    # fewer rows or other columns (a curve replaced, as at a restart): written from scratch
    # (read on rank 0: a rank still reading must not see the next write)
    log.write({"x": x[:3], "y": y[:3]}, COMM)
    np.testing.assert_array_equal(on_root(lambda: read_csv(shared_tmp / "log" / "grown.csv"))["y"], y[:3])
    log.write({"x": x[:4], "z": -y[:4]}, COMM)
    back = on_root(lambda: read_csv(shared_tmp / "log" / "grown.csv"))
    assert list(back) == ["x", "z"]
    np.testing.assert_array_equal(back["z"], -y[:4])
    # the same number of rows with another last one: written again too
    log.write({"x": x[:4], "z": np.r_[-y[:3], 99.0]}, COMM)
    back = on_root(lambda: read_csv(shared_tmp / "log" / "grown.csv"))
    np.testing.assert_array_equal(back["z"], np.r_[-y[:3], 99.0])


def test_atomic_write_leaves_nothing_when_writing_fails(tmp_path):
    target = tmp_path / "table.csv"
    target.write_text("old\n")

    def fail(tmp):
        Path(tmp).write_text("half a fi")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(target, fail)
    assert target.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["table.csv"]


@pytest.mark.mpi
def test_write_json_failure_is_raised_on_every_rank(shared_tmp):
    (shared_tmp / "blocker").write_text("") if COMM.rank == 0 else None
    COMM.barrier()
    with pytest.raises(pdc.PdcoupleError, match="cannot write"):
        write_json(shared_tmp / "blocker" / "x.json", {"a": 1}, COMM)  # parent is a file


@pytest.mark.mpi
def test_gathers_follow_global_numbering(model):
    nodes = model.nodes
    x = COMM.bcast(gather_nodes(model, nodes.x), root=0)
    # every rank's nodes, owned and ghosts, sit where the gathered array puts them (ghost
    # coordinates are tabulated on the ghost's rank: equal to round-off)
    owned = nodes.n_owned
    mismatch = [
        COMM.allreduce(float(np.abs(x[g] - y).max(initial=0.0)), op=MPI.MAX)
        for g, y in (
            (nodes.global_index[:owned], nodes.x[:owned]),
            (nodes.global_index[owned:], nodes.x[owned:]),
        )
    ]
    assert x.shape == (model.n_nodes, 2)
    assert mismatch[0] == 0.0 and mismatch[1] < 1e-14 * np.abs(x).max()
    mesh = COMM.bcast(gather_mesh(model), root=0)
    bonds = COMM.bcast(gather_bonds(model), root=0)
    s = model.summary()
    assert len(mesh.cells) == s["n_cells"] and int(mesh.is_pd.sum()) == s["n_pd_nodes"]
    assert bonds.n_bonds == s["n_bonds"] and bonds.intact.all()
    assert mesh.is_pd[bonds.i].all()  # bonds belong to PD nodes
    length = np.linalg.norm(mesh.x[bonds.j] - mesh.x[bonds.i], axis=1)
    assert length.max() <= model.family.template.reach * model.grid.dx * (1 + 1e-9)
    n_local = model.family.n_bonds
    cut = gather_bonds(model, intact=np.arange(n_local) % 2 == 0)
    counts = COMM.bcast(None if cut is None else int(cut.intact.sum()), root=0)
    assert counts == COMM.allreduce((n_local + 1) // 2)


@pytest.mark.mpi
def test_gather_rejects_wrong_length_on_every_rank(model):
    with pytest.raises(pdc.PdcoupleError, match="one entry per local node"):
        gather_nodes(model, np.zeros(model.nodes.n_local + 3 * (COMM.rank == 0)))


def test_progress_lines_and_time_left(monkeypatch):
    stream = stdio.StringIO()
    p = Progress(COMM, target=1.2e-6, load_name="U", load_unit="m", stream=stream)
    monkeypatch.setattr(p, "elapsed", lambda: 10.0)
    assert p.time_left(0.3e-6) == pytest.approx(30.0)  # a quarter applied in 10 s
    assert p.time_left(1.2e-6) == 0.0
    assert p.time_left(0.0) is None
    line = p.step(5, 0.3e-6, 1650.0, broken=12, iterations=3)
    for part in (
        "step    5",
        "U  3.0000e-07 m",
        "reaction  1.6500e+03 N",
        "broken      12",
        "newton   3",
        "elapsed  10.0 s",
        "left ~ 30.0 s",
    ):
        assert part in line
    assert "cuts" not in line
    printed = stream.getvalue()
    assert printed == (line + "\n" if COMM.rank == 0 else "")
    cut = p.step(6, 0.35e-6, 1600.0, broken=40, iterations=9, cuts=2)  # its rejected tries (fresh user)
    assert "newton   9  cuts 2  elapsed" in cut
    quiet = stdio.StringIO()
    Progress(COMM, 1.0, quiet=True, stream=quiet).step(1, 0.5, [1.0, 2.0])
    assert quiet.getvalue() == ""


def test_a_resumed_run_estimates_the_time_left_from_the_whole_run():
    """Resumed at U = 0.9 of 1.2 after 90 s, the first step after the restart (to 0.95) took 20 s
    (the set-up and a first factorisation): at the whole run's rate the remaining 0.25 take
    110 s * 0.25 / 0.95 = 28.9 s; at that step's rate they took 100 s (a fresh user saw 19
    minutes printed with 4 s to go)."""
    p = Progress(COMM, target=1.2, quiet=True)
    p.restart(0.0, before=90.0)
    p.start -= 20.0  # 20 s since the restart
    assert p.elapsed() == pytest.approx(110.0, abs=0.05)
    assert p.time_left(0.95) == pytest.approx(110.0 * 0.25 / 0.95, rel=1e-3)
    step_rate = Progress(COMM, target=1.2, quiet=True)
    step_rate.restart(0.9)  # what the restart did before
    step_rate.start -= 20.0
    assert step_rate.time_left(0.95) == pytest.approx(100.0, rel=1e-3)


def test_the_time_left_follows_the_recent_steps(monkeypatch):
    """Twenty steps of 0.01 in 1 s each, then ten of 10 s each (past a peak): the estimate takes
    the last ten steps' rate, 10 s a step for the 0.7 left (the mean rate said 140 s)."""
    p = Progress(COMM, target=1.0, quiet=True)
    p.restart(0.0)
    clock = {"t": 0.0}
    monkeypatch.setattr(p, "elapsed", lambda: clock["t"])
    for k in range(1, 31):
        clock["t"] += 1.0 if k <= 20 else 10.0
        p.step(k, 0.01 * k, 0.0)
        if k == 20:
            assert p.time_left(0.2) == pytest.approx(80.0)  # steady: both rates agree
    assert p.time_left(0.3) == pytest.approx(10.0 * 70, rel=1e-9)
    p.restart(0.0, before=120.0)  # resumed (as run_steps does): its first step, the set-up's, does
    clock["t"] += 30.0  # not set the rate; the whole run's mean rate does until ten more steps
    p.step(31, 0.31, 0.0)
    assert p.time_left(0.31) == pytest.approx(150.0 * 0.69 / 0.31)


def test_one_slow_step_does_not_set_the_time_left(monkeypatch):
    """Twenty steps of 0.01 in 1 s, one of 200 s (the body coming apart), three of 1 s again: the
    median of the last ten steps' rates gives 1 s a step for the 0.76 left, 76 s (the mean
    said 21 s a step, 27 minutes: a fresh user saw an hour with 20 s to go)."""
    p = Progress(COMM, target=1.0, quiet=True)
    p.restart(0.0)
    clock = {"t": 0.0}
    monkeypatch.setattr(p, "elapsed", lambda: clock["t"])
    for k in range(1, 25):
        clock["t"] += 200.0 if k == 21 else 1.0
        p.step(k, 0.01 * k, 0.0)
    assert p.time_left(0.24) == pytest.approx(76.0)


def test_a_long_step_prints_a_line_while_it_is_solved(monkeypatch):
    """Nothing printed for BUSY_EVERY seconds while a step is solved: one line with the step's
    Newton iterations so far (a step past a peak took 200 s in silence, fresh user)."""
    import pdcouple.io as pio

    monkeypatch.setattr(pio, "BUSY_EVERY", 30.0)
    stream = stdio.StringIO()
    p = Progress(COMM, target=1.0, stream=stream)
    clock = {"t": 100.0}
    monkeypatch.setattr(pio, "time", SimpleNamespace(perf_counter=lambda: clock["t"]))  # io's clock alone
    p.step(3, 0.3, 0.0)  # at t = 100 s
    for n in range(41, 61):  # iterations 41 .. 60 of the run (the first 40 before step 4), 2 s apart
        clock["t"] += 2.0
        p.busy(4, n)
    lines = stream.getvalue().splitlines()
    if COMM.rank:
        assert lines == []
        return
    busy = [line for line in lines if "still solving" in line]
    assert len(busy) == 1, lines  # at 30 s (15 iterations), then nothing for another 30 s
    assert busy[0].startswith("step    4  still solving: 15 Newton iterations (all tries) in 30.0 s"), busy
    p.step(4, 0.4, 0.0)
    clock["t"] += 31.0
    p.busy(5, 61)  # the next step counts from its own first iteration
    assert "step    5  still solving: 1 Newton iterations (all tries) in 31.0 s" in stream.getvalue()
    quiet = stdio.StringIO()
    q = Progress(COMM, 1.0, quiet=True, stream=quiet)
    clock["t"] += 100.0
    q.busy(1, 1)
    assert quiet.getvalue() == ""


@pytest.mark.mpi
def test_run_steps_prints_busy_lines_from_the_newton_iterations(shared_tmp, monkeypatch, capsys):
    """Through run_steps, the problem's Newton iterations reach Progress.busy (every iteration a
    line here, BUSY_EVERY = 0); the problem is left without the hook after the run."""
    from _support import cantilever_problem

    import pdcouple.io as pio
    from pdcouple.runner import run_steps
    from pdcouple.stepping import StepControl

    monkeypatch.setattr(pio, "BUSY_EVERY", 0.0)
    *_, problem, _ = cantilever_problem(COMM, "coupled", law="bilinear")
    with problem:
        run = run_steps(problem, StepControl(steps=12), shared_tmp / "busy", reaction="top")
        assert problem.on_iteration is None
    out = capsys.readouterr().out
    if COMM.rank:
        return
    busy = [line for line in out.splitlines() if "still solving" in line]
    steps = [int(line.split()[1]) for line in busy]
    assert len(busy) >= sum(r.newton for r in run.curve.records) > 0
    for r in run.curve.records[1:]:  # every iteration of a step printed with its step's number
        if r.cuts:  # the lines count the tries cut too, the step's newton the accepted one's
            assert steps.count(r.step) >= r.newton
        else:
            assert steps.count(r.step) == r.newton


@pytest.mark.mpi
def test_fields_go_on_in_new_data_files_past_the_offset_limit(model, shared_tmp, monkeypatch):
    """ParaView's Xdmf3 readers take offsets as 32-bit integers: past the limit (here made small)
    the steps go on in fields.1.bin, fields.2.bin, ...; every step reads back, also once finished
    from the index of a killed run."""
    from pdcouple import fields

    N, C = model.n_nodes, dfx.cell_range(model.domain.mesh)[2]
    # two steps a file: the first (u, damage, the labels) and one more (u, damage)
    monkeypatch.setattr(fields, "SEEK_LIMIT", 8 * (5 * N + C) + 8 * 4 * N)
    nodes = model.nodes
    with FieldWriter(model, shared_tmp / "fields.xdmf") as out:
        for k in range(5):
            out.write(float(k), u=displacement(nodes.x, k), fields={"damage": nodes.x[:, 0] + k})
        index = steps_path(shared_tmp / "fields.xdmf").read_text() if COMM.rank == 0 else None

    def check():
        times, steps = read_xdmf(shared_tmp / "fields.xdmf")
        errors = [
            max(
                np.abs(s["point"]["displacement"][:, :2] - displacement(s["points"], k)).max(),
                np.abs(s["point"]["damage"] - s["points"][:, 0] - k).max(),
            )
            for k, s in enumerate(steps)
        ]
        return sorted(p.name for p in shared_tmp.glob("*.bin")), times, max(errors)

    r = on_root(check)
    assert r[0] == ["fields.1.bin", "fields.2.bin", "fields.bin"] and r[1] == [0, 1, 2, 3, 4] and r[2] < 1e-12
    if COMM.rank == 0:  # the same from the index of a killed run
        steps_path(shared_tmp / "fields.xdmf").write_text(index)
        (shared_tmp / "fields.xdmf").write_text("<cut")
    COMM.barrier()
    assert finish_fields(shared_tmp, COMM) == [shared_tmp / "fields.xdmf"]
    assert on_root(check)[1:] == r[1:]


@pytest.mark.mpi
def test_field_names_are_escaped_in_the_index(model, shared_tmp):
    name = 'K&C <"x">'
    with FieldWriter(model, shared_tmp / "fields.xdmf") as out:
        out.write(0.0, fields={name: model.nodes.x[:, 0]})
        with pytest.raises(pdc.PdcoupleError, match="printable"):
            out.write(1.0, fields={"a\nb": model.nodes.x[:, 0]})
    fields = on_root(lambda: sorted(read_xdmf(shared_tmp / "fields.xdmf")[1][0]["point"]))
    assert fields == sorted([name, "is_pd"])


class _FailingFile:
    """An MPI file whose first collective write fails (a full disk) on every rank."""

    def __init__(self, fh):
        self.fh, self.failed = fh, False

    def Write_at_all(self, *args):  # noqa: N802 - MPI.File's name
        if not self.failed:
            self.failed = True
            raise MPI.Exception(MPI.ERR_IO)
        self.fh.Write_at_all(*args)

    def Close(self):  # noqa: N802 - MPI.File's name
        self.fh.Close()


@pytest.mark.mpi
def test_a_failed_step_leaves_the_writer_as_it_was(model, shared_tmp):
    """The labels are written again and the file's end does not move: the next step is whole
    (it failed with KeyError 'is_pd')."""
    with FieldWriter(model, shared_tmp / "fields.xdmf") as out:
        out._fh = _FailingFile(out._fh)
        with pytest.raises(pdc.PdcoupleError, match="cannot write displacement to .*fields.bin"):
            out.write(0.0, u=model.nodes.x)
        out.write(1.0, u=model.nodes.x)
        assert out.n_steps == 1
    times, steps = on_root(lambda: read_xdmf(shared_tmp / "fields.xdmf"))
    assert (
        times == [1.0] and np.abs(steps[0]["point"]["displacement"][:, :2] - steps[0]["points"]).max() < 1e-15
    )
    assert sorted(steps[0]["point"]) == ["displacement", "is_pd"] and "element_kind" in steps[0]["cell"]


def test_the_jit_compiler_log_stays_out_of_the_output(caplog):
    """distutils sets the root logger to INFO inside FFCx's compile: its gcc lines came out as
    INFO:root: lines on the first compile of every form and element (fresh user), and the root
    logger stayed at INFO. Inside _quiet_jit nothing below WARNING is logged; after it the root
    level and logging's disable threshold are as they were."""
    import logging

    from pdcouple._dolfinx import _quiet_jit

    root = logging.getLogger()
    before = root.level
    with caplog.at_level(logging.WARNING):
        level = root.level
        with _quiet_jit():
            root.setLevel(logging.INFO)  # what distutils does
            logging.info("gcc -c libffcx_forms_x.c")
            logging.warning("a real warning")
        assert root.level == level and logging.root.manager.disable == 0
        logging.info("after")
    texts = [r.getMessage() for r in caplog.records]
    assert texts == ["a real warning"], texts
    assert root.level == before


def test_a_pdcouple_warning_prints_as_its_message_alone():
    """Every warning came out as 'WARNING:py.warnings:/.../stepping.py:233: PdcoupleWarning: ...'
    and the source line that issued it (FFCx routes warnings into logging; fresh user). Now a
    PdcoupleWarning prints as 'PdcoupleWarning: <message>', other warnings as Python prints them."""
    import logging
    import warnings

    import pdcouple

    assert logging._warnings_showwarning is None  # not captured into logging
    text = warnings.formatwarning("the crack has reached the interface", pdcouple.PdcoupleWarning, "x.py", 3)
    assert text == "PdcoupleWarning: the crack has reached the interface\n"
    other = warnings.formatwarning("deprecated", DeprecationWarning, "x.py", 3, line="f()")
    assert other.startswith("x.py:3: DeprecationWarning: deprecated")


def test_the_last_line_says_whether_the_peak_came_before_the_crack_reached_the_interface():
    """A coarse cantilever peaked at 8e-7 m and reached the interface at 1.2e-6 m: its line read
    'past the PD-FEM interface ... before it: 1294.42 N', the peak itself (second read)."""
    from pdcouple.runner import interface_note

    first = {
        "peak_force": 1294.42,
        "interface_damage_at_displacement": 1.2e-6,
        "peak_before_interface": [1294.42, 8e-7],
    }
    assert interface_note(first) == " (the crack reached the PD-FEM interface after it, at 1.2e-06 m)"
    past = {
        "peak_force": 2078.1,
        "interface_damage_at_displacement": 7.4e-7,
        "peak_before_interface": [1730.0, 6e-7],
    }
    assert (
        interface_note(past)
        == " (past the PD-FEM interface, reached at 7.4e-07 m; before it: 1730 N at 6e-07 m)"
    )
    assert interface_note({"peak_force": 1.0, "interface_damage_at_displacement": None}) == ""
