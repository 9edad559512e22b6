"""PETSc options from the command line of the script that imports pdcouple.

petsc4py reads the command line only when initialised with it (``petsc4py.init(sys.argv)``
before ``from petsc4py import PETSc``), and dolfinx 0.5 imports PETSc without: a user's
``python run.py -pdcouple_snes_monitor`` printed nothing (fresh user). Imported first by
``pdcouple/__init__.py``: PETSc starts with the command line when nothing has imported it
yet; when something has (``import dolfinx`` before pdcouple), the command line's options
are added to its database, where every solver made later reads them (the few that PETSc
reads only when it starts, such as ``-log_view``, then need ``PETSC_OPTIONS``).
"""

from __future__ import annotations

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
    if "petsc4py.PETSc" not in sys.modules:
        petsc4py.init(argv[:1] + tokens)
        return
    from petsc4py import PETSc

    # the database parses a string: a token with white space in it would be split (a value such
    # as a file name with a space is then not given: PETSC_OPTIONS quotes it)
    tokens = [a for a in tokens if not any(c.isspace() or c in "\"'" for c in a)]
    if any(a.startswith("-") for a in tokens):
        PETSc.Options().insertString(" ".join(tokens))


read_petsc_command_line()
