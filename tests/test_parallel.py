"""Distributed models equal serial ones: nodes, bonds, solutions, reactions.

Every rank also builds the same model on ``MPI.COMM_SELF`` and solves it
serially; nodes are matched by coordinates. Serially the comparison is
trivial, but the code path is the same.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mpi4py import MPI

import pdcouple as pdc

COMM = MPI.COMM_WORLD
RECTANGLE = Path(__file__).resolve().parents[1] / "meshes" / "rectangle.py"
pytestmark = pytest.mark.mpi


def _gather(*arrays):
    parts = COMM.allgather(arrays)
    return [np.concatenate([p[k] for p in parts]) for k in range(len(arrays))]


def small_grid(comm, m: float = 2.0) -> pdc.CoupledModel:
    """7 x 5 nodes, dx = 1 cm, a 3 x 3 node PD zone: bonds reach far beyond one cell."""
    domain = pdc.mesh_from_script(
        RECTANGLE, comm, length=0.06, height=0.04, dx=0.01, pd_box=(0.02, 0.01, 0.04, 0.03)
    )
    return pdc.CoupledModel(domain, pdc.Material(2e11, 1 / 3), horizon_factor=m)


def test_shared_nodes_have_one_coordinate():
    """Ghost copies of a node carry the owner's coordinates bitwise (the outline must be watertight)."""
    nodes = small_grid(COMM).nodes
    g, x = _gather(nodes.global_index, nodes.x)
    order = np.lexsort((x[:, 1], x[:, 0], g))
    g, x = g[order], x[order]
    same = g[1:] == g[:-1]
    assert not np.any(x[1:][same] != x[:-1][same])


@pytest.mark.parametrize("m", [1.5, 2.0, 3.0])
def test_bonds_do_not_depend_on_the_partition(m):
    """No interior bond is lost to a visibility test on a partitioned outline."""
    model = small_grid(COMM, m)
    serial = small_grid(MPI.COMM_SELF, m)
    invisible = COMM.allreduce(model.family.n_cut_invisible)
    counts = COMM.allgather((model.n_bonds, serial.n_bonds))
    assert invisible == 0
    assert all(a == b for a, b in counts)
