"""One run at a time in an output directory, and the mark of a run that did not end.

A run takes ``OUT/.pdcouple.lock`` (host, process, start time) before it
writes anything there and removes it when it returns. A second run in the
same directory is refused while the first is alive: both wrote the same
checkpoint and fields files, and the first run's fields came out as zeros.

A lock whose process is gone marks a run that did not end (killed, or it
raised): its checkpoint is what the run saved, and a new run without
``--restart`` would delete it. That run is refused and told how to resume
or start over. A run refused later in its set-up (another parameter set,
say) puts the mark back.
"""

from __future__ import annotations

import atexit
import json
import os
import socket
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

from .errors import PdcoupleError, PdcoupleWarning, raise_on_all

LOCK = ".pdcouple.lock"
ENDED_GRACE = 60.0  # seconds a program whose run ended keeps the directory (its summary, pictures)


@dataclass
class RunLock:
    """The lock of a run's output directory (rank 0 holds the file)."""

    path: Path
    held: bool = False  # on rank 0: this run wrote the lock file
    previous: str | None = None  # the lock of the run that did not end, taken over
    text: str = ""  # what this run wrote (a file with other content is another run's)

    def release(self, started: bool = True) -> None:
        """Remove the lock file (not collective: also on error paths; a no-op on the other ranks).

        Args:
            started: whether the run started; if not, the lock it took over (the mark of a
                run that did not end) is put back.
        """
        if not self.held:
            return
        self.held = False
        try:
            if self.path.read_text() != self.text:  # taken over since (this process's next run)
                return
            if self.previous is not None and not started:
                self.path.write_text(self.previous)
            else:
                self.path.unlink()
        except OSError:
            pass

    def end(self) -> None:
        """The run ended: mark the lock so, and remove it when the program exits (rank 0).

        The program still writes into the directory after the run (a demo's summary.json and
        pictures): a run started meanwhile was accepted, and its clean-up undone. A later run of
        this process, one after this process ended, or one :data:`ENDED_GRACE` seconds after the
        run ended (a notebook goes on) takes an ended lock over.
        """
        if not self.held:
            return
        try:
            if self.path.read_text() != self.text:
                return
            self.text = json.dumps({**json.loads(self.text), "ended": time.time()})
            self.path.write_text(self.text)
        except OSError:
            return
        atexit.register(self.release)


def take(out: Path, comm, restart: bool, checkpoint: Path) -> RunLock:
    """Take `out`'s lock for a run (collective); refused on every rank while another run uses `out`,
    or when `out` holds the checkpoint of a run that did not end and `restart` is false."""
    lock = RunLock(out / LOCK)
    message = None
    if comm.rank == 0:
        try:
            message = _refusal(lock, restart, checkpoint) or _write(lock)
        except OSError as err:
            message = f"cannot take the lock {lock.path}: {err}"
    raise_on_all(comm, comm.bcast(message, root=0), PdcoupleError)
    return lock


def refusal(out: Path, restart: bool, checkpoint: Path) -> str | None:
    """Why a run may not use `out` now, its lock left as it is (rank 0, not collective): the check
    of :func:`take` made before the model is built (:func:`pdcouple.runner.check_output`)."""
    try:
        return _refusal(RunLock(out / LOCK), restart, checkpoint, take=False)
    except OSError as err:
        return f"cannot read the lock {out / LOCK}: {err}"


def _refusal(lock: RunLock, restart: bool, checkpoint: Path, take: bool = True) -> str | None:
    """Why a run may not use the directory of `lock` (None: it may, the old lock taken over if
    `take`)."""
    path = lock.path
    try:
        text = path.read_text()
    except FileNotFoundError:
        return None
    try:
        other = json.loads(text)
    except ValueError:  # half written (killed as it wrote): no process named
        other = {}
    if not isinstance(other, dict):  # edited by hand
        other = {}
    who = f"process {other.get('pid', '?')} on {other.get('host', '?')}, started {other.get('started', '?')}"
    remove = f"if no run uses it any more, remove {path}"
    since = time.time() - other["ended"] if isinstance(other.get("ended"), float) else None
    if since is not None and since < ENDED_GRACE and _alive(other):
        return (
            f"output directory {path.parent} is in use: its run ended, and its program ({who}) is "
            f"still writing its outputs there (summary, pictures); wait for it, at most "
            f"{ENDED_GRACE - since:.0f} s more ({remove})"
        )
    if other.get("ended"):  # nothing to protect: the run ended
        return _take_over(lock, text) if take else None
    if _alive(other):
        return (
            f"output directory {path.parent} is in use by another run ({who}): two runs there would "
            f"overwrite each other's checkpoint and fields; wait for it, or choose another --out ({remove})"
        )
    elsewhere = other.get("host") not in (None, socket.gethostname())
    if elsewhere and not restart:
        if checkpoint.is_file():  # removing the lock alone and starting over deleted it (fresh user)
            return (
                f"output directory {path.parent} is locked by a run on another host ({who}) and "
                f"holds its checkpoint: if that run is gone (a requeued job on a new node), "
                f"--restart resumes it (restart=True) and takes the lock over; to start over "
                f"instead, remove {path} and {checkpoint}"
            )
        return f"output directory {path.parent} is locked by a run on another host ({who}); {remove}"
    if checkpoint.is_file() and not restart:
        return (
            f"output directory {path.parent} holds the checkpoint of a run that did not end ({who}): "
            f"--restart resumes it (restart=True); to start over, remove {checkpoint}"
        )
    if not take:
        return None
    if elsewhere:  # a requeued job, a new container: --restart says that run is gone
        warnings.warn(
            f"--restart takes over the lock of a run on another host ({who})", PdcoupleWarning, stacklevel=3
        )
    return _take_over(lock, text)


def _take_over(lock: RunLock, text: str) -> str | None:
    """Move the stale lock (read as `text`) out of the way, atomically: of two runs taking it over
    at once, one renames it and the other finds it gone (or finds another lock, put back)."""
    aside = lock.path.with_name(f"{LOCK}.{os.getpid()}.stale")
    busy = f"output directory {lock.path.parent} was taken by another run just now"
    try:
        os.rename(lock.path, aside)
    except FileNotFoundError:
        return busy
    if aside.read_text() != text:  # another run's new lock: not ours to take
        os.rename(aside, lock.path)
        return busy
    aside.unlink()
    lock.previous = text
    return None


def _alive(other: dict) -> bool:
    """Whether the lock's process runs on this host (this process: a run of it that raised; a pid
    reused by another process since: not the run)."""
    pid = other.get("pid")
    if (
        other.get("host") != socket.gethostname()
        or not isinstance(pid, int)
        or pid <= 0
        or pid == os.getpid()
    ):
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        pass
    state, began = _process_state(pid)
    if state in ("Z", "X"):  # killed, not yet reaped (an mpirun rank a moment after the kill)
        return False
    return began is None or other.get("pid_start") in (None, began)


def _process_state(pid: int) -> tuple[str | None, int | None]:
    """State letter of process `pid` and when it started (clock ticks since boot), from Linux's
    /proc; None where unknown."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return fields[0], int(fields[19])
    except (OSError, ValueError, IndexError):
        return None, None


def _process_start(pid: int) -> int | None:
    """When process `pid` started (clock ticks since boot; Linux), None where unknown."""
    return _process_state(pid)[1]


def _write(lock: RunLock) -> str | None:
    """Create the lock file, unless another run created it first (then: why not)."""
    try:
        fd = os.open(lock.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        return f"output directory {lock.path.parent} was taken by another run just now"
    mine = {
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "pid_start": _process_start(os.getpid()),
        "started": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    lock.text = json.dumps(mine)
    with os.fdopen(fd, "w") as f:
        f.write(lock.text)
    lock.held = True
    return None
