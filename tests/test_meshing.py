"""gmshtools.grid_body meshes what a user draws: here a narrow edge notch in quadrilaterals.

This file is also the gmsh script of its meshes (``build``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from _support import small_plate
from mpi4py import MPI

import pdcouple as pdc

COMM = MPI.COMM_WORLD
L, DX = 0.05, 5e-4


def build(gmsh, width, coarse=None, band=2e-3):
    """Square [0, L]^2 with an edge notch from the left at mid-height, `width` wide, 10 mm deep;
    a PD strip from just before the notch tip to the right edge, its band partly unstructured."""
    from pdcouple.gmshtools import grid_body, rectangle_curves

    y, a = 0.5 * L, 0.01
    outline = [(0, 0), (L, 0), (L, L), (0, L), (0, y + width / 2), (a, y + width / 2), (a, y - width / 2)]
    outline.append((0, y - width / 2))
    box = (a - 4 * DX, y - 0.005, L, y + 0.005)
    sides = rectangle_curves((0, 0, L, L), 1e-9)
    grid_body(gmsh, outline, DX, [box], band, "quad", coarse=coarse, curves=sides)


@pytest.mark.mpi
@pytest.mark.parametrize(
    "width, coarse, band", [(1e-3, None, 2e-3), (1e-3, 1.5e-3, 3e-3), (2e-3, 4e-3, 1.5e-3)]
)
def test_a_narrow_notch_meshes_in_quadrilaterals(width, coarse, band):
    """The unstructured piece around a 2 dx notch had an odd number of boundary edges for every
    coarse size and band width a fresh user tried (refused: triangles left); it is evened out."""
    domain = pdc.mesh_from_script(Path(__file__), COMM, width=width, coarse=coarse, band=band)
    assert domain.cell_type == "quadrilateral"
    model = pdc.CoupledModel(domain, pdc.Material(1.0, 1 / 3), pd_zone="PD")  # the PD grid is checked
    columns, rows = round((L - 0.01) / DX) + 5, round(0.01 / DX) + 1  # the PD box, x 8 to 50 mm
    assert model.n_pd == columns * rows - 4 * (round(width / DX) - 1)  # less the notch's inner nodes
    x = model.nodes.x[: model.nodes.n_owned]
    in_notch = (x[:, 0] < 0.01 - 1e-9) & (np.abs(x[:, 1] - 0.5 * L) < 0.5 * width - 1e-9)
    assert COMM.allreduce(int(np.count_nonzero(in_notch))) == 0


@pytest.mark.mpi
def test_quad_recombination_falls_back_to_full_quad_and_passes_the_patch_test():
    """The 0.06 x 0.04 plate (dx = 2 mm, 8 mm band, default coarse size) has an even boundary,
    yet blossom left triangles (refused); its full-quad variant meshes the unstructured part in
    quads, the PD grid untouched, and the coupled model reproduces a uniform field."""
    model = small_plate(COMM, "quad")  # default coarse size
    assert model.domain.cell_type == "quadrilateral"
    assert model.n_pd == 11 * 11
    bcs = [pdc.Dirichlet("left", ux=0.0), pdc.Dirichlet(lambda x: np.isclose(x[1], 0.0), uy=0.0)]
    with pdc.LinearProblem(model, bcs, [pdc.Traction("right", (1e-3, 0.0))]) as problem:
        u = problem.solve()
        n = model.nodes.n_owned
        x, U = model.nodes.x[:n], u.x.array.reshape(-1, 2)[:n]
    exact = np.column_stack([1e-3 * x[:, 0], -1e-3 / 3 * x[:, 1]])
    assert COMM.allreduce(float(np.abs(U - exact).max(initial=0.0)), op=MPI.MAX) < 1e-12 * 1e-3 * 0.06


def _graded_plate(growth):
    """0.2 x 0.1 m plate, dx = 2 mm, PD square of 2 cm at its centre, 8 mm band, elements to 2 cm."""
    return pdc.mesh_from_script(
        Path(__file__).parents[1] / "meshes" / "rectangle.py",
        COMM,
        length=0.2,
        height=0.1,
        dx=2e-3,
        pd_box=(0.09, 0.04, 0.11, 0.06),
        band=0.008,
        cell="tri",
        coarse=0.02,
        growth=growth,
    )


@pytest.mark.mpi
def test_a_steeper_growth_leaves_fewer_nodes_and_the_patch_test_holds():
    """`growth` (element size increase per unit distance from the band) grades the continuum:
    growth 1 leaves fewer nodes than the default (about 1/4) and 1/2 lies between, the PD grid
    is the same, and a uniform field is still reproduced to round-off."""
    counts, n_pd = [], []
    for growth in (None, 0.5, 1.0):
        model = pdc.CoupledModel(_graded_plate(growth), pdc.Material(1.0, 1 / 3), pd_zone="PD")
        counts.append(model.n_nodes)
        n_pd.append(model.n_pd)
    assert n_pd == [11 * 11] * 3
    assert counts[0] > counts[1] > counts[2]
    assert counts[2] < 0.8 * counts[0]
    bcs = [pdc.Dirichlet("left", ux=0.0), pdc.Dirichlet(lambda x: np.isclose(x[1], 0.0), uy=0.0)]
    with pdc.LinearProblem(model, bcs, [pdc.Traction("right", (1e-3, 0.0))]) as problem:
        u = problem.solve()
        n = model.nodes.n_owned
        x, U = model.nodes.x[:n], u.x.array.reshape(-1, 2)[:n]
    exact = np.column_stack([1e-3 * x[:, 0], -1e-3 / 3 * x[:, 1]])
    assert COMM.allreduce(float(np.abs(U - exact).max(initial=0.0)), op=MPI.MAX) < 1e-12 * 1e-3 * 0.2


@pytest.mark.mpi
@pytest.mark.parametrize("growth", [0.0, -0.5, 1.5, float("nan"), True, "0.5"])
def test_a_growth_outside_0_1_is_refused_by_name(growth):
    with pytest.raises(pdc.PdcoupleError, match=r"parameter growth = .* must be a number in \(0, 1\]"):
        _graded_plate(growth)
