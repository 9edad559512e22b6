"""Errors that name the problem, raised on every rank at once.

Under MPI a check that fails on one rank only must not leave the others
waiting in the next collective call. Checks therefore collect a local message
(or ``None``) and call :func:`raise_on_all`, which every rank reaches: if any
rank found a problem, all of them raise the same error.
"""

from __future__ import annotations

import math
import numbers
import sys
import time
import traceback
from collections.abc import Callable, Iterable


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


class ConvergenceError(RuntimeError):
    """A solver did not converge: the nonlinear one after the allowed step cuts, or a linear solve."""


def raise_on_all(comm, message: str | None, kind: type[Exception] = PdcoupleError) -> None:
    """Raise `kind` on every rank if any rank passes a message.

    The first message (lowest rank) is raised; with several failing ranks the
    error also says how many.
    """
    if comm.size == 1:
        if message is not None:
            raise kind(message)
        return
    messages = comm.allgather(message)
    bad = [m for m in messages if m is not None]
    if bad:
        extra = f" (and {len(bad) - 1} more rank(s) failed)" if len(bad) > 1 else ""
        raise kind(bad[0] + extra)


def is_finite_number(value) -> bool:
    """A finite real number: Python or numpy scalar (np.float32, np.int64, ...), not a bool."""
    real = isinstance(value, numbers.Real) and not isinstance(value, bool)
    return real and math.isfinite(float(value))


def check_positive(name: str, value: float, *, strict: bool = True) -> None:
    """Raise if `value` is not a finite number > 0 (or >= 0)."""
    ok = is_finite_number(value)
    ok = ok and (value > 0 if strict else value >= 0)
    if not ok:
        bound = "> 0" if strict else ">= 0"
        raise MaterialError(f"parameter {name} = {value!r} must be a finite number {bound}")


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


def run_program(main: Callable[[], int | None], comm, grace: float = 2.0) -> int | None:
    """Run a program's ``main()`` so that an error on some ranks ends the MPI job.

    pdcouple raises its errors on every rank, but an unexpected one (a bug, a
    full disk on one rank) leaves the other ranks waiting in their next
    collective call and mpirun hangs. Here an exception is printed on its rank
    and, under MPI, the job is aborted `grace` seconds later (meanwhile the
    other ranks that raised print theirs). Serially it is simply raised.
    ``SystemExit`` (argparse, an exit status) passes through.

    Example:
        >>> if __name__ == "__main__":
        ...     sys.exit(run_program(main, MPI.COMM_WORLD))
    """
    try:
        return main()
    except SystemExit:
        raise
    except BaseException:
        if comm.size == 1:
            raise
        traceback.print_exc()
        sys.stderr.flush()
        sys.stdout.flush()
        time.sleep(grace)
        comm.Abort(1)
        raise  # not reached
