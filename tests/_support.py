"""Helpers shared by the tests: demo modules, shared directories, errors on every rank, subprocesses."""

from __future__ import annotations

import importlib.util
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from mpi4py import MPI

ROOT = Path(__file__).resolve().parent.parent
PYTHON = sys.executable
MPI_ENV = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1")
# A test that starts mpirun itself must run from a serial pytest (not nested under mpirun).
serial_only = pytest.mark.skipif(
    MPI.COMM_WORLD.size > 1, reason="starts processes itself: run from a serial pytest"
)


def load_demo(name: str):
    """Import ``demos/<name>.py`` (its case definitions) without copying code into the tests."""
    module_name = f"demos_{name}"
    if module_name in sys.modules:
        return sys.modules[module_name]
    spec = importlib.util.spec_from_file_location(module_name, ROOT / "demos" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module  # dataclasses look their module up while the class is built
    spec.loader.exec_module(module)
    return module


def shared_dir(comm, tmp_path: Path) -> Path:
    """Rank 0's temporary directory, the same path on every rank."""
    return Path(comm.bcast(str(tmp_path), root=0))


def expect_error(kind: type[Exception], fn, *needles: str, comm=MPI.COMM_WORLD) -> str:
    """Run `fn` on every rank; assert it raised `kind` everywhere with all `needles` in the message.

    Returns the message (identical on every rank).
    """
    try:
        fn()
        outcome = (None, False, "no error")
    except Exception as err:  # noqa: BLE001 - compared on every rank below
        outcome = (type(err).__name__, isinstance(err, kind), str(err))
    seen = comm.allgather(outcome)
    assert all(ok for _, ok, _ in seen), f"expected {kind.__name__} on every rank, got {seen}"
    messages = {m for *_, m in seen}
    assert len(messages) == 1, f"ranks disagree on the message: {messages}"
    message = messages.pop()
    missing = [n for n in needles if n not in message]
    assert not missing, f"message lacks {missing}: {message}"
    return message


def mpirun(n: int, *args, tag: bool = False) -> list[str]:
    """Command line running ``python args`` on n ranks (oversubscribed: the machine may have fewer cores)."""
    cmd = ["mpirun", "-n", str(n), "--oversubscribe"] + (["--tag-output"] if tag else [])
    return cmd + [PYTHON, *map(str, args)]


def run(cmd: list[str], timeout: float = 120) -> subprocess.CompletedProcess:
    """Run `cmd` in its own process group; on a timeout kill the whole group and fail (a hang)."""
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=MPI_ENV, start_new_session=True
    )
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        kill_group(proc)
        out, err = proc.communicate()
        pytest.fail(f"{' '.join(cmd)} hung (killed after {timeout} s)\n{err[-2000:]}")
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)


def kill_group(proc: subprocess.Popen) -> None:
    """SIGKILL a process started with ``start_new_session=True`` and everything in its group."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def rank_streams(text: str) -> dict[int, str]:
    """Split mpirun --tag-output stderr into one stream per rank.

    Open MPI tags every chunk a rank writes with ``[job,rank]<stderr>:``, and a
    Python traceback arrives in many small chunks, interleaved between ranks.
    """
    parts = re.split(r"\[\d+,(\d+)\]<stderr>:", text)
    streams: dict[int, str] = {}
    for rank, chunk in zip(parts[1::2], parts[2::2], strict=True):
        streams[int(rank)] = streams.get(int(rank), "") + chunk
    return streams
