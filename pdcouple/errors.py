"""Errors that name the problem, raised on every rank at once.

Under MPI a check that fails on one rank only must not leave the others
waiting in the next collective call. Checks therefore collect a local message
(or ``None``) and call :func:`raise_on_all`, which every rank reaches: if any
rank found a problem, all of them raise the same error.
"""

from __future__ import annotations

import math
import numbers
import os
import signal
import sys
import time
import traceback
import warnings
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from mpi4py import MPI


class PdcoupleError(ValueError):
    """Bad input or an unusable model: the message says what and where."""


class MeshError(PdcoupleError):
    """The mesh, its physical groups or its grid are not what pdcouple needs."""


class FamilyError(MeshError):
    """A PD family is incomplete or holds nodes that are not on the PD grid."""


class MaterialError(PdcoupleError):
    """Material or model parameters are missing or out of range."""


class BoundaryConditionError(PdcoupleError):
    """Dirichlet or load data select nothing or leave the problem singular."""


class PdcoupleWarning(UserWarning):
    """Input that runs but probably does not do what was meant (issued on rank 0)."""


def _format_warning(message, category, filename, lineno, line=None, _default=warnings.formatwarning):
    """A PdcoupleWarning as its message alone: the file, line and source line it was issued from
    are pdcouple's internals (fresh user: 'stepping.py:233: ... n = p.commit(...)')."""
    if issubclass(category, PdcoupleWarning):
        return f"{category.__name__}: {message}\n"
    return _default(message, category, filename, lineno, line)


warnings.formatwarning = _format_warning
# Each run's warnings, not only the first run's of a process: Python's default shows a warning once
# per text and line of code, so the second case of a loop (a notebook cell run again) with the same
# interface or option note said nothing (fresh user). pdcouple gives each note once per problem
# itself; appended, the user's own filters (-W error, "ignore") come first.
warnings.filterwarnings("always", category=PdcoupleWarning, append=True)


class ConvergenceError(RuntimeError):
    """A solver did not converge: the nonlinear one after the allowed step cuts, or a linear solve."""


# Raised on every rank alike (PdcoupleError by raise_on_all, ConvergenceError after a collective
# solve): after them collective clean-up is safe. After anything else some ranks may be elsewhere.
EVERY_RANK = (PdcoupleError, ConvergenceError)


def on_every_rank(err: BaseException | None) -> bool:
    """Whether the ranks can all be in the same place after `err` (None: no error)."""
    return err is None or isinstance(err, EVERY_RANK)


def raise_on_all(
    comm: MPI.Comm, message: str | None, kind: type[Exception] = PdcoupleError, key=None
) -> None:
    """Raise `kind` on every rank if any rank passes a message.

    The first message (lowest rank) is raised; if other ranks failed with
    other messages, the error also says how many. With a `key` (comparable, such as the
    gmsh tag of the node the message names), the message of the smallest key is raised
    instead, alone: the same error on any number of ranks (the lowest rank's named
    another node on 2 ranks than on 1: fresh user).
    """
    if comm.size == 1:
        if message is not None:
            raise kind(message)
        return
    both = [kv for kv in comm.allgather((key, message)) if kv[1] is not None]
    if both and all(k is not None for k, _ in both):
        raise kind(min(both, key=lambda kv: kv[0])[1])
    bad = [m for _, m in both]
    if bad:
        # a check of global data finds the same on every rank: no "more ranks failed" then
        others = sum(m != bad[0] for m in bad)
        extra = f" (and {others} more rank(s) failed)" if others else ""
        raise kind(bad[0] + extra)


def same_on_every_rank(comm: MPI.Comm, what: str, value, kind: type[Exception] = PdcoupleError) -> None:
    """Refuse input that differs between ranks, on every rank (collective): the ranks would take
    different collective calls and mpirun would hang (a NaN traction on one rank did). `value`:
    what must agree, comparable with ``==`` (reprs of the input, say)."""
    if comm.size == 1:
        return
    everyone = comm.allgather(value)
    r = next((r for r, other in enumerate(everyone) if other != everyone[0]), None)
    if r is not None:
        raise kind(
            f"{what} differ between ranks: rank 0 has {everyone[0]}, rank {r} has {everyone[r]}; "
            "give every rank the same"
        )


def is_finite_number(value) -> bool:
    """A finite real number: Python or numpy scalar (np.float32, np.int64, ...), not a bool."""
    real = isinstance(value, numbers.Real) and not isinstance(value, bool)
    return real and math.isfinite(float(value))


def check_positive(
    name: str, value: float, *, strict: bool = True, error: type[Exception] | None = None
) -> None:
    """Raise `error` (:class:`MaterialError`, a model parameter, by default) if `value` is not a
    finite number > 0 (or >= 0)."""
    ok = is_finite_number(value)
    ok = ok and (value > 0 if strict else value >= 0)
    if not ok:
        bound = "> 0" if strict else ">= 0"
        raise (error or MaterialError)(f"parameter {name} = {value!r} must be a finite number {bound}")


def check_integer(name: str, value, low: int) -> None:
    """Raise if `value` is not an integer (Python or numpy, not a bool) >= `low`."""
    integer = isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if not (integer and value >= low):
        raise PdcoupleError(f"parameter {name} = {value!r} must be an integer >= {low}")


def check_range(name: str, value: float, low: float, high: float) -> None:
    """Raise if `value` is not finite and strictly inside (low, high)."""
    ok = is_finite_number(value) and low < value < high
    if not ok:
        raise MaterialError(f"parameter {name} = {value!r} must lie in ({low}, {high})")


def choose(name: str, value: str, allowed: Iterable[str]) -> str:
    """Return `value` if it is one of `allowed` (a model option), else raise MaterialError."""
    allowed = tuple(allowed)
    if value not in allowed:
        raise MaterialError(f"{name} = {value!r} is not one of {', '.join(map(repr, allowed))}")
    return value


def run_program(main: Callable[[], int | None], comm: MPI.Comm, grace: float = 2.0) -> int | None:
    """Run a program's ``main()`` so that an error ends the MPI job, and bad input reads as one line.

    A :class:`PdcoupleError` that every rank raised (pdcouple raises its input
    errors on every rank) is printed once, by rank 0, as ``prog: Kind: message``
    without a traceback, and the program exits with status 1
    (``PDCOUPLE_TRACEBACK=1`` prints the traceback too). Any other error, or one
    that some ranks did not reach within `grace` seconds (a bug, a full disk on
    one rank: the others wait in their next collective call and mpirun would
    hang), is printed with its traceback on its rank, and under MPI the job is
    aborted. ``SystemExit`` (argparse, an exit status) passes through. Ctrl-C
    (``KeyboardInterrupt``) ends a serial program with the interruption's notes
    (the run's checkpoint and how to resume) and status 130; under MPI, on the
    rank it reached, it aborts the job.

    Args:
        main: the program (no arguments); what it returns is the exit status.
        comm: the communicator whose ranks run it (``MPI.COMM_WORLD`` in a script).
        grace: seconds to wait for the other ranks to raise the same error.

    Returns:
        ``main()``'s value, or 1 after bad input, 130 after Ctrl-C.

    Example:
        >>> if __name__ == "__main__":
        ...     sys.exit(run_program(main, MPI.COMM_WORLD))
    """
    # The barrier that tells "every rank raised" runs on a communicator of its own: on the
    # program's, it could match another rank's non-blocking collective (communicator creation
    # in dolfinx and PETSc uses one) and hang both.
    private = comm.Dup() if comm.size > 1 else comm
    try:
        status = main()
    except SystemExit:
        raise
    except PdcoupleError as err:
        if not _every_rank_here(private, grace):
            _abort(comm, 0.0)
        if os.environ.get("PDCOUPLE_TRACEBACK"):
            traceback.print_exc()
        elif comm.rank == 0:
            notes = "".join(f"\n{note}" for note in getattr(err, "__notes__", ()))
            line = f"{Path(sys.argv[0]).name}: {type(err).__name__}: {err}{notes}"
            print(line, file=sys.stderr, flush=True)
        raise SystemExit(1) from None  # also when the caller does not pass the status to sys.exit
    except KeyboardInterrupt as err:
        if comm.size > 1:  # one rank's (mpirun does not pass Ctrl-C on): the others would wait for it
            _abort(comm, grace)
        notes = "".join(f"\n{note}" for note in getattr(err, "__notes__", ()))
        print(f"{Path(sys.argv[0]).name}: interrupted (Ctrl-C){notes}", file=sys.stderr, flush=True)
        raise SystemExit(128 + signal.SIGINT) from None
    except BaseException:
        if comm.size == 1:
            raise
        _abort(comm, grace)
        raise  # not reached
    if private is not comm:
        private.Free()
    return status


def _every_rank_here(comm, grace: float) -> bool:
    """True if every rank reaches this point within `grace` seconds (a non-blocking barrier)."""
    if comm.size == 1:
        return True
    try:
        request, t0 = comm.Ibarrier(), time.monotonic()
        while not request.Test():
            if time.monotonic() - t0 > grace:
                return False  # some rank is elsewhere (in a collective): the caller aborts
            time.sleep(0.005)
    except Exception:  # noqa: BLE001 - an MPI error here: not every rank is here, abort
        return False
    return True


def _abort(comm, grace: float) -> None:
    """Print the exception being handled on this rank and abort the job `grace` seconds later."""
    traceback.print_exc()
    sys.stderr.flush()
    sys.stdout.flush()
    time.sleep(grace)
    comm.Abort(1)
