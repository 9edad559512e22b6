"""PETSc options from the command line of the script that imports pdcouple.

petsc4py reads the command line only when initialised with it (``petsc4py.init(sys.argv)``
before ``from petsc4py import PETSc``), and dolfinx 0.5 imports PETSc without: a user's
``python run.py -pdcouple_snes_monitor`` printed nothing (fresh user). Imported first by
``pdcouple/__init__.py``: PETSc starts with the command line when nothing has imported it
yet; when something has (``import dolfinx`` before pdcouple), the command line's options
are added to its database, where every solver made later reads them (the few that PETSc
reads only when it starts, such as ``-log_view``, then need ``PETSC_OPTIONS``).

PETSc ignores an option no solver reads, so a misspelt ``-pdcouple_snes_rtoll`` changed nothing
silently (fresh user). Each pdcouple solver, after its first solve, has its options prefix watched
(:func:`watch`); when the program ends, the options of the command line and of ``PETSC_OPTIONS``
under a watched prefix that nothing has read are named on standard error (:func:`report_unread`).
"""

from __future__ import annotations

import atexit
import os
import sys

import petsc4py
from mpi4py import MPI  # noqa: F401  (MPI starts as mpi4py starts it, not as PETSc would: threads)


def read_petsc_command_line(argv: list[str] | None = None) -> None:
    """Give PETSc the options of `argv`.

    Tokens with a dash are option names, the others values (PETSc's rule); ``--name=value``
    tokens, which PETSc never reads (pytest's ``--tb=short``), are left out.

    Args:
        argv: the command line, the program first (default ``sys.argv``).
    """
    argv = list(getattr(sys, "argv", None) or [""]) if argv is None else list(argv)  # embedded: no argv
    tokens = [a for a in argv[1:] if a and not (a.startswith("-") and "=" in a)]
    GIVEN.update(option_names(tokens + os.environ.get("PETSC_OPTIONS", "").split()))
    if "petsc4py.PETSc" not in sys.modules:
        petsc4py.init(argv[:1] + tokens)
        return
    from petsc4py import PETSc

    # the database parses a string: a token with white space in it would be split (a value such
    # as a file name with a space is then not given: PETSC_OPTIONS quotes it)
    tokens = [a for a in tokens if not any(c.isspace() or c in "\"'" for c in a)]
    if any(a.startswith("-") for a in tokens):
        PETSc.Options().insertString(" ".join(tokens))


# option names (without the dash) of the command line and PETSC_OPTIONS
GIVEN: set[str] = set()
# watched prefix -> the keys a solver's dict gave under it (a dict value replaces the command line's:
# the command line's then goes back unread, and is not reported)
_WATCHED: dict[str, set[str]] = {}
_REPORT = {"root": False, "registered": False}


def option_names(tokens: list[str]) -> set[str]:
    """The option names among command-line tokens: a dash and a letter (``-1e-3`` is a value)."""
    return {t.lstrip("-") for t in tokens if t.startswith("-") and len(t) > 1 and t.lstrip("-")[:1].isalpha()}


def watch(prefix: str, dict_keys, root: bool) -> None:
    """Report at exit the command line's options under `prefix` that nothing read.

    Args:
        prefix: a solver's options prefix.
        dict_keys: the option names (without the prefix) its dict gave.
        root: whether this process is rank 0 of the solver's communicator (which writes the report).
    """
    _WATCHED.setdefault(prefix, set()).update(dict_keys)
    _REPORT["root"] |= bool(root)
    if not _REPORT["registered"]:
        _REPORT["registered"] = True
        atexit.register(report_unread)  # after petsc4py's and mpi4py's: runs before their finalisers


def unread() -> list[str]:
    """The command line's options under a watched prefix that PETSc has not read (so far)."""
    from .linear import _petsc_used  # PetscOptionsUsed (linear imports PETSc)

    def watched(name: str) -> bool:
        return any(name.startswith(p) and name[len(p) :] not in keys for p, keys in _WATCHED.items())

    return sorted(n for n in GIVEN if watched(n) and _petsc_used(n) is False)


def _options_left() -> bool:
    """Whether PETSc lists the unread options itself at its end (-options_left, not "0" or "no")."""
    if "options_left" not in GIVEN:
        return False
    from petsc4py import PETSc

    try:
        return PETSc.Options().getBool("options_left", True)
    except PETSc.Error:  # a value that is not a boolean: PETSc's own business
        return True


def report_unread() -> None:
    """At exit, on rank 0: name the command line's options that no solver read."""
    if not _REPORT["root"] or _options_left():  # -options_left: PETSc lists them itself
        return
    names = unread()
    if names:
        sys.stderr.write(
            "pdcouple: PETSc options on the command line or in PETSC_OPTIONS that no solver read: "
            + ", ".join("-" + n for n in names)
            + " (misspelt, or for a solver this program did not use); they changed nothing\n"
        )


read_petsc_command_line()
