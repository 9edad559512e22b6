"""Fixtures shared by the test files."""

from pathlib import Path

import pytest
from mpi4py import MPI


@pytest.fixture
def shared_tmp(tmp_path) -> Path:
    """One directory seen by every rank: rank 0's tmp_path, broadcast."""
    return Path(MPI.COMM_WORLD.bcast(str(tmp_path), root=0))
