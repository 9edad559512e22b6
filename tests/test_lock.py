"""One run at a time in an output directory (pdcouple/lock.py), and the checkpoint of a run that
did not end is not thrown away by a run that forgot --restart.

Two runs in one directory overwrote each other: the second emptied the first's
fields file (the first then ended "completed" with every field zero) and
removed its checkpoint. The lock file names its process; a lock whose process
is gone is a killed run's.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import time
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from _support import COARSE_CASES, expect_error, load_demo
from mpi4py import MPI

from pdcouple.errors import PdcoupleError
from pdcouple.lock import ENDED_GRACE, LOCK, _process_start, take
from pdcouple.runner import Run, _step_to_end, check_output

pytestmark = pytest.mark.mpi

COMM = MPI.COMM_WORLD


@pytest.fixture
def out(tmp_path) -> Path:
    path = Path(COMM.bcast(str(tmp_path), root=0)) / "out"
    if COMM.rank == 0:
        path.mkdir()
    COMM.barrier()
    return path


@pytest.fixture
def live_pid():
    """The process number of a live process that is not a run (on every rank)."""
    sleeper = subprocess.Popen(["sleep", "120"]) if COMM.rank == 0 else None
    try:
        yield on_root(lambda: sleeper.pid)
    finally:
        if sleeper is not None:
            sleeper.kill()
            sleeper.wait()


def on_root(work):
    value = work() if COMM.rank == 0 else None
    return COMM.bcast(value, root=0)


def write_lock(out: Path, pid: int, host: str | None = None, **more) -> None:
    mine = {"host": host or socket.gethostname(), "pid": pid, "started": "2026-12-17 12:00:00", **more}
    on_root(lambda: (out / LOCK).write_text(json.dumps(mine)))


def dead_pid() -> int:
    def work():
        proc = subprocess.Popen(["true"])
        proc.wait()
        return proc.pid

    return on_root(work)


def test_a_second_run_in_a_directory_in_use_is_refused(out, live_pid):
    write_lock(out, live_pid)
    expect_error(
        PdcoupleError,
        lambda: take(out, COMM, False, out / "checkpoint.npz"),
        "in use by another run",
        str(live_pid),
    )
    argv = [*COARSE_CASES["pd"], "--steps", "2", "--quiet", "--no-pictures", "--out", str(out)]
    expect_error(PdcoupleError, lambda: load_demo("cantilever").main(argv), "in use by another run")
    assert on_root(lambda: json.loads((out / LOCK).read_text())["pid"]) == live_pid  # the other run's, kept
    assert on_root(lambda: sorted(p.name for p in out.iterdir())) == [LOCK]  # nothing written


def test_the_checkpoint_of_a_killed_run_is_kept_until_restart(out):
    write_lock(out, dead_pid())
    checkpoint = out / "checkpoint.npz"
    on_root(lambda: checkpoint.write_bytes(b"the killed run's"))
    for _ in range(2):  # refused, and refused again: nothing was removed
        expect_error(
            PdcoupleError,
            lambda: take(out, COMM, False, checkpoint),
            "did not end",
            "--restart",
            str(checkpoint),
        )
    assert on_root(checkpoint.read_bytes) == b"the killed run's"
    lock = take(out, COMM, True, checkpoint)  # --restart: the lock taken over
    assert on_root(lambda: json.loads((out / LOCK).read_text())["pid"]) == on_root(os.getpid)
    lock.release()
    assert not on_root((out / LOCK).exists)


def test_a_killed_run_without_a_checkpoint_is_taken_over(out):
    write_lock(out, dead_pid())
    take(out, COMM, False, out / "checkpoint.npz").release()
    assert not on_root((out / LOCK).exists)


def test_a_lock_from_another_host_is_named_and_taken_over_by_a_restart(out):
    """Another host's process cannot be asked: refused, naming the lock, unless --restart says the
    run is gone (a requeued batch job, a new container)."""
    write_lock(out, 12345, host="another-host")
    checkpoint = out / "checkpoint.npz"
    expect_error(
        PdcoupleError, lambda: take(out, COMM, False, checkpoint), "another host", "another-host", LOCK
    )
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        take(out, COMM, True, checkpoint).release()
    assert COMM.rank != 0 or any("another host" in str(w.message) for w in seen)


def test_a_lock_from_another_host_over_a_checkpoint_points_to_restart(out):
    """'remove the lock' alone, then a run without --restart, deleted the killed run's checkpoint
    (a fresh user followed the message): with a checkpoint there it says --restart first."""
    write_lock(out, 12345, host="another-host")
    checkpoint = out / "checkpoint.npz"
    if COMM.rank == 0:
        checkpoint.write_bytes(b"")
    COMM.barrier()
    expect_error(
        PdcoupleError,
        lambda: take(out, COMM, False, checkpoint),
        "holds its checkpoint: if that run is gone (a requeued job on a new node), --restart resumes it",
        f"to start over instead, remove {out / LOCK} and {checkpoint}",
    )
    take(out, COMM, True, checkpoint).release()


def test_a_reused_process_number_is_not_the_run(out, live_pid):
    """The lock keeps when its process started: another process with the same number since is not
    the run (a lock naming pid 1 was 'in use' for ever)."""
    start = on_root(lambda: _process_start(live_pid))
    write_lock(out, live_pid, pid_start=start)
    expect_error(PdcoupleError, lambda: take(out, COMM, False, out / "checkpoint.npz"), "in use", LOCK)
    write_lock(out, live_pid, pid_start=start - 1)
    take(out, COMM, False, out / "checkpoint.npz").release()


def test_a_refused_restart_keeps_the_mark_of_the_killed_run(out):
    """A restart refused in its set-up (another parameter set) had removed the killed run's lock:
    the next run without --restart then deleted the checkpoint without a word."""
    write_lock(out, dead_pid())
    killed = on_root(lambda: (out / LOCK).read_text())
    checkpoint = out / "checkpoint.npz"
    on_root(lambda: checkpoint.write_bytes(b"the killed run's"))
    take(out, COMM, True, checkpoint).release(started=False)  # as run_steps after a refused set-up
    assert on_root(lambda: (out / LOCK).read_text()) == killed
    expect_error(PdcoupleError, lambda: take(out, COMM, False, checkpoint), "did not end")


def test_an_ended_run_keeps_its_directory_while_its_program_writes_there(out, live_pid):
    """A demo writes its summary.json and pictures after the run: a run started meanwhile was
    accepted (and its clean-up undone). Another process's ended lock is refused for ENDED_GRACE s."""
    write_lock(out, live_pid, ended=on_root(lambda: time.time() - 1.0))
    msg = expect_error(PdcoupleError, lambda: take(out, COMM, False, out / "checkpoint.npz"), "still writing")
    assert 55 <= float(msg.split("at most ")[1].split(" s more")[0]) <= ENDED_GRACE  # how long (fresh user)
    write_lock(out, live_pid, ended=on_root(lambda: time.time() - 2 * ENDED_GRACE))
    take(out, COMM, False, out / "checkpoint.npz").release()


def test_a_run_ends_with_its_lock_marked_ended(out):
    argv = [*COARSE_CASES["pd"], "--steps", "2", "--quiet", "--no-pictures", "--out", str(out)]
    assert load_demo("cantilever").main(argv) == 0
    # the run ended, its program goes on writing there (summary, pictures): marked so until it exits
    assert on_root(lambda: isinstance(json.loads((out / LOCK).read_text()).get("ended"), float))
    on_root(lambda: (out / "fields_from_step1.xdmf").write_text("an earlier run's restart"))
    assert load_demo("cantilever").main(argv) == 0  # a finished run's directory: started afresh
    assert not on_root((out / "fields_from_step1.xdmf").exists)  # not a part of this run


def test_the_first_error_of_a_run_is_the_one_raised():
    """A full disk failed the checkpoint, then closing the fields: the second error hid the first
    (shown only with PDCOUPLE_TRACEBACK=1). The second is a note of the first now."""

    def fail(message, kind=PdcoupleError):
        def raise_it(*args, **kwargs):
            raise kind(message)

        return raise_it

    problem = SimpleNamespace(comm=COMM)
    stepper = SimpleNamespace(run=fail("cannot write checkpoint: No space left on device"), problem=problem)
    rec = SimpleNamespace(close=fail("cannot finish fields.xdmf: No space left on device", OSError))
    checkpoint = SimpleNamespace(close=lambda: None)
    with pytest.raises(PdcoupleError, match="cannot write checkpoint") as err:
        _step_to_end(Run(), stepper, rec, SimpleNamespace(note=print), checkpoint)
    assert any("cannot finish fields.xdmf" in note for note in err.value.__notes__)


def test_a_killed_process_not_yet_reaped_is_not_a_run():
    """An mpirun rank killed a moment ago can linger as a zombie: os.kill(pid, 0) still succeeds."""
    from pdcouple.lock import _alive

    pid = os.fork()
    if pid == 0:
        os._exit(0)
    try:
        for _ in range(200):  # until it has exited (a zombie: nobody waited for it yet)
            if (
                _process_start(pid) is None
                or open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0] == "Z"
            ):
                break
            time.sleep(0.01)
        assert not _alive({"host": socket.gethostname(), "pid": pid, "pid_start": _process_start(pid)})
    finally:
        os.waitpid(pid, 0)


def test_check_output_names_an_unusable_directory_and_changes_nothing(out, live_pid):
    """A demo's --out is checked as it starts: a typo was named only after the mesh, the families
    and the problem were built (minutes for a large model)."""
    f = out / "a file"
    on_root(lambda: f.write_text("x"))
    expect_error(PdcoupleError, lambda: check_output(f, COMM), f"output directory {f} is a file")
    expect_error(PdcoupleError, lambda: check_output(f / "sub", COMM), f"{f} is a file")
    assert check_output(out / "new" / "dir", COMM) == out / "new" / "dir"
    assert not on_root((out / "new").exists)  # nothing created
    write_lock(out, live_pid)
    before = on_root(lambda: (out / LOCK).read_text())
    expect_error(PdcoupleError, lambda: check_output(out, COMM), "in use by another run", str(live_pid))
    write_lock(out, dead_pid())
    checkpoint = out / "checkpoint.npz"
    on_root(lambda: checkpoint.write_bytes(b"the killed run's"))
    expect_error(PdcoupleError, lambda: check_output(out, COMM), "did not end", "--restart")
    killed = on_root(lambda: (out / LOCK).read_text())
    assert check_output(out, COMM, restart=True) == out
    assert on_root(lambda: (out / LOCK).read_text()) == killed != before  # not taken over
    expect_error(
        PdcoupleError,
        lambda: check_output(out, COMM, restart=True, fingerprint={"demo": "x"}),
        f"cannot read checkpoint {checkpoint}",
    )


def test_check_output_compares_the_callers_fingerprint_with_the_checkpoints(out):
    checkpoint = out / "checkpoint.npz"
    stored = {"model": {"n_nodes": 10}, "demo": "plate", "args": {"steps": 6, "dx": 1e-3}}
    on_root(lambda: np.savez(checkpoint, meta=np.array(json.dumps({"fingerprint": stored}))))
    same = {"demo": "plate", "args": {"steps": 6, "dx": 1e-3}}
    assert check_output(out, COMM, restart=True, fingerprint=same) == out
    assert check_output(out, COMM, restart=True, fingerprint={**same, "args": {**same["args"], "new": None}})
    other = {"demo": "plate", "args": {"steps": 8, "dx": 1e-3}}
    expect_error(
        PdcoupleError,
        lambda: check_output(out, COMM, restart=True, fingerprint=other),
        f"checkpoint {checkpoint} belongs to another model or parameter set",
        "args.steps is 6 there but 8 here",
    )
    expect_error(
        PdcoupleError, lambda: check_output(out, COMM, restart=True, fingerprint={"law": 1}), "pdcouple's own"
    )


def test_a_demo_checks_its_output_directory_before_it_builds(out, monkeypatch):
    demo = load_demo("cantilever")

    def build(*args):
        raise AssertionError("the model was built")

    monkeypatch.setattr(demo, "build", build)
    f = out / "a file"
    on_root(lambda: f.write_text("x"))
    argv = [*COARSE_CASES["pd"], "--quiet", "--no-pictures", "--out", str(f)]
    expect_error(PdcoupleError, lambda: demo.main(argv), "is a file")
