"""Fixtures shared by the test files."""

import getpass
import hashlib
import sys
import tempfile
from pathlib import Path

import pytest
from _support import COARSE_CASES, demo_command, run
from mpi4py import MPI


def _import_pdcouple_without_pytests_command_line() -> None:
    """pdcouple gives PETSc the command line (pdcouple/_command_line.py), and pytest's (-q,
    -k expr, --tb=short) is not a PETSc one: the tests find the options database as the
    environment (PETSC_OPTIONS) leaves it."""
    argv, sys.argv = sys.argv, sys.argv[:1]
    try:
        import pdcouple  # noqa: F401
    finally:
        sys.argv = argv


_import_pdcouple_without_pytests_command_line()


def pytest_configure(config) -> None:
    """Under mpirun, a temporary directory root of each rank's own: the ranks' pytest processes
    shared /tmp/pytest-of-<user> and each cleaned the others' old directories as they wrote in
    them ("OSError: Directory not empty: .../garbage-...", exit status 1 after every test had
    passed on 3 ranks). Named after the checkout, so that runs of two clones do not meet either;
    pytest empties it as it starts."""
    comm = MPI.COMM_WORLD
    if comm.size > 1 and not config.option.basetemp:
        root = Path(tempfile.gettempdir()) / f"pytest-of-{getpass.getuser()}"
        root.mkdir(mode=0o700, exist_ok=True)  # pytest makes the basetemp without its parents
        tag = hashlib.sha1(str(config.rootpath).encode()).hexdigest()[:8]
        config.option.basetemp = str(root / f"mpi-{tag}-rank{comm.rank}-of-{comm.size}")


@pytest.fixture
def shared_tmp(tmp_path) -> Path:
    """One directory seen by every rank: rank 0's tmp_path, broadcast."""
    return Path(MPI.COMM_WORLD.bcast(str(tmp_path), root=0))


@pytest.fixture(scope="session")
def cantilever_runs(tmp_path_factory):
    """Uninterrupted coarse cantilever runs, made once per session (serial pytest only).

    ``cantilever_runs("pd", 2)`` is the output directory of the pure PD case run on 2 ranks.
    """
    done = {}

    def get(case: str, ranks: int) -> Path:
        if (case, ranks) not in done:
            out = tmp_path_factory.mktemp(f"cantilever_{case}_{ranks}")
            proc = run(demo_command(ranks, out, *COARSE_CASES[case]), timeout=240)
            assert proc.returncode == 0, proc.stderr[-3000:]
            done[case, ranks] = out
        return done[case, ranks]

    return get
