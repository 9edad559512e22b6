"""One run at a time in an output directory, and the mark of a run that did not end.

A run takes ``OUT/.pdcouple.lock`` (host, process, start time) before it
writes anything there and removes it when it returns. A second run in the
same directory is refused while the first is alive: both wrote the same
checkpoint and fields files, and the first run's fields came out as zeros.

A lock whose process is gone marks a run that was killed (or raised): its
checkpoint is what the run saved, and a new run without ``--restart`` would
delete it. That run is refused and told how to resume or start over.
"""

from __future__ import annotations

import json
import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path

from .errors import PdcoupleError, raise_on_all

LOCK = ".pdcouple.lock"


@dataclass
class RunLock:
    """The lock of a run's output directory (rank 0 holds the file)."""

    path: Path
    held: bool = False  # on rank 0: this run wrote the lock file

    def release(self) -> None:
        """Remove the lock file (not collective: also on error paths; a no-op on the other ranks)."""
        if self.held:
            self.held = False
            try:
                self.path.unlink()
            except OSError:
                pass


def take(out: Path, comm, restart: bool, checkpoint: Path) -> RunLock:
    """Take `out`'s lock for a run (collective); refused on every rank while another run uses `out`,
    or when `out` holds the checkpoint of a run that did not end and `restart` is false."""
    lock = RunLock(out / LOCK)
    message = None
    if comm.rank == 0:
        try:
            message = _refusal(lock.path, restart, checkpoint) or _write(lock)
        except OSError as err:
            message = f"cannot take the lock {lock.path}: {err}"
    raise_on_all(comm, comm.bcast(message, root=0), PdcoupleError)
    return lock


def _refusal(path: Path, restart: bool, checkpoint: Path) -> str | None:
    """Why a run may not use the directory of lock `path` (None: it may, the lock taken over)."""
    try:
        other = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError):  # half written (killed as it wrote), or not ours: no process named
        other = {}
    who = f"process {other.get('pid', '?')} on {other.get('host', '?')}, started {other.get('started', '?')}"
    if _alive(other):
        return (
            f"output directory {path.parent} is in use by another run ({who}): two runs there would "
            "overwrite each other's checkpoint and fields; wait for it, or choose another --out"
        )
    if other.get("host") not in (None, socket.gethostname()):
        return (
            f"output directory {path.parent} is locked by a run on another host ({who}); if no run "
            f"uses it any more, remove {path}"
        )
    if checkpoint.is_file() and not restart:
        return (
            f"output directory {path.parent} holds the checkpoint of a run that did not end ({who}): "
            f"--restart resumes it (restart=True); to start over, remove {checkpoint}"
        )
    path.unlink()  # the killed run's: taken over
    return None


def _alive(other: dict) -> bool:
    """Whether the lock's process runs on this host (this process: a run of it that raised)."""
    pid = other.get("pid")
    if other.get("host") != socket.gethostname() or not isinstance(pid, int) or pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _write(lock: RunLock) -> str | None:
    """Create the lock file, unless another run created it first (then: why not)."""
    try:
        fd = os.open(lock.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        return f"output directory {lock.path.parent} is in use by another run that started just now"
    mine = {"host": socket.gethostname(), "pid": os.getpid(), "started": time.strftime("%Y-%m-%d %H:%M:%S")}
    with os.fdopen(fd, "w") as f:
        json.dump(mine, f)
    lock.held = True
    return None
