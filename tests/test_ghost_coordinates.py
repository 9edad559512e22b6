"""Ghost nodes carry their owner's coordinates exactly (the outline gathered from all ranks closes)."""

from pathlib import Path

import numpy as np
import pytest
from mpi4py import MPI

import pdcouple as pdc
from pdcouple.io import gather_nodes

COMM = MPI.COMM_WORLD
RECTANGLE = Path(__file__).parents[1] / "meshes" / "rectangle.py"


@pytest.mark.mpi
def test_ghosts_have_owner_coordinates_and_pure_pd_corner_families_build():
    domain = pdc.mesh_from_script(RECTANGLE, COMM, length=0.02, height=0.01, dx=1e-3, cell="quad")
    # With round-off differences between ranks the corner (0, 0) split the outline and a
    # grid position left of it counted as inside: "incomplete family" at PD node 0.
    model = pdc.CoupledModel(domain, pdc.Material(1.0, 1 / 3), pd_zone="all")
    x = COMM.bcast(gather_nodes(model, model.nodes.x), root=0)
    nodes = model.nodes
    mismatch = COMM.allreduce(float(np.abs(x[nodes.global_index] - nodes.x).max()), op=MPI.MAX)
    assert mismatch == 0.0
    assert model.n_pd == model.n_nodes == 21 * 11
