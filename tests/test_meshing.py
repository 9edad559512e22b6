"""gmshtools.grid_body meshes what a user draws: here a narrow edge notch in quadrilaterals.

This file is also the gmsh script of its meshes (``build``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from _support import PYTHON, run, serial_only, small_plate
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
    assert_uniform_tension(model, 0.06)


def assert_uniform_tension(model, length: float) -> None:
    """A traction 1e-3 on the right side (E = 1, nu = 1/3): u = (1e-3 x, -1e-3 y / 3) to round-off."""
    bcs = [pdc.Dirichlet("left", ux=0.0), pdc.Dirichlet(lambda x: np.isclose(x[1], 0.0), uy=0.0)]
    with pdc.LinearProblem(model, bcs, [pdc.Traction("right", (1e-3, 0.0))]) as problem:
        u = problem.solve()
        n = model.nodes.n_owned
        x, U = model.nodes.x[:n], u.x.array.reshape(-1, 2)[:n]
    exact = np.column_stack([1e-3 * x[:, 0], -1e-3 / 3 * x[:, 1]])
    assert COMM.allreduce(float(np.abs(U - exact).max(initial=0.0)), op=MPI.MAX) < 1e-12 * 1e-3 * length


RECTANGLE = Path(__file__).parents[1] / "meshes" / "rectangle.py"


def _plate(**mesh):
    """A 0.2 x 0.1 m plate of meshes/rectangle.py."""
    return pdc.mesh_from_script(RECTANGLE, COMM, **{"length": 0.2, "height": 0.1, **mesh})


def _graded_plate(growth):
    """dx = 2 mm, PD square of 2 cm at its centre, 8 mm band, elements to 2 cm."""
    kw = dict(dx=2e-3, pd_box=(0.09, 0.04, 0.11, 0.06), band=0.008, cell="tri", coarse=0.02)
    return _plate(**kw, growth=growth)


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
    assert_uniform_tension(model, 0.2)


@pytest.mark.mpi
@pytest.mark.parametrize("growth", [0.0, -0.5, 1.5, float("nan"), True, "0.5"])
def test_a_growth_outside_0_1_is_refused_by_name(growth):
    with pytest.raises(pdc.PdcoupleError, match=r"parameter growth = .* must be a number in \(0, 1\]"):
        _graded_plate(growth)


@pytest.mark.mpi
def test_a_growth_without_a_band_is_refused():
    """The whole body one grid: growth changed nothing, silently (fresh user)."""
    with pytest.raises(pdc.PdcoupleError, match="growth has no effect without a band"):
        pdc.mesh_from_script(
            RECTANGLE,
            COMM,
            length=0.02,
            height=0.01,
            dx=1e-3,
            growth=0.5,
        )


DISC = """
import math

from pdcouple.gmshtools import grid_body

def build(gmsh, n=64, box=(-0.004, -0.018, 0.004, 0.018)):
    r = 0.025  # a polygonal disc, its vertices off the grid lines, the PD strip inside it
    outline = [(r * math.cos(2 * math.pi * k / n), r * math.sin(2 * math.pi * k / n)) for k in range(n)]
    grid_body(gmsh, outline, 1e-3, [box], 3e-3, "tri")
"""


@pytest.mark.mpi
def test_a_polygonal_disc_with_the_grid_inside_meshes(tmp_path_factory):
    """Only the vertices of edges that meet the grid must lie on its lines: a Brazilian disc's
    64-gon, its PD strip 7 mm from the rim, was refused ("outline vertex 1 at (0.0248796,
    0.00245043): its y lies within the structured grid", 18 mm from it; fresh user). An edge that
    runs through the grid is still refused."""
    d = Path(COMM.bcast(str(tmp_path_factory.mktemp("disc")) if COMM.rank == 0 else None, root=0))
    if COMM.rank == 0:
        (d / "disc.py").write_text(DISC)
    COMM.barrier()
    domain = pdc.mesh_from_script(d / "disc.py", COMM)
    assert pdc.CoupledModel(domain, pdc.Material(30e9, 1 / 3)).n_pd == 9 * 37
    with pytest.raises(pdc.MeshError, match="is not axis-aligned and passes through the structured grid"):
        pdc.mesh_from_script(d / "disc.py", COMM, box=(-0.004, -0.018, 0.004, 0.024))


def test_staircase_circle_is_the_grid_cells_whose_centres_lie_in_the_circle():
    """Its area is the count of those cells (counted independently), its vertices lie on the grid
    and none sits in the middle of a straight edge."""
    from pdcouple.gmshtools import staircase_circle

    dx, origin = 1e-3, (0.0005, -0.002)
    for centre, r in [((0.1, 0.05), 0.01), ((0.1003, 0.0498), 0.0071), ((0.0, 0.0), 0.0025)]:
        poly = np.array(staircase_circle(centre, r, dx, origin))
        x, y = poly[:, 0], poly[:, 1]
        area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
        i = np.arange(-200, 200)
        cx, cy = origin[0] + (i + 0.5) * dx, origin[1] + (i + 0.5) * dx
        cells = int((np.hypot(cx[:, None] - centre[0], cy[None, :] - centre[1]) < r).sum())
        assert area == pytest.approx(cells * dx**2, rel=1e-9)
        k = (poly - origin) / dx
        assert np.allclose(k, np.round(k), atol=1e-9)
        d_in, d_out = poly - np.roll(poly, 1, axis=0), np.roll(poly, -1, axis=0) - poly
        assert np.all(np.abs(d_in[:, 0] * d_out[:, 1] - d_in[:, 1] * d_out[:, 0]) > 0)  # true corners
    with pytest.raises(pdc.PdcoupleError, match="holds no cell centre") as err:
        staircase_circle((0.0, 0.0), 1e-4, dx)  # the nearest cell centres lie 0.7 mm away
    assert "same units" in str(err.value)  # a radius below dx (dx in mm with the geometry in m)


def test_a_staircase_of_another_grid_is_named():
    """A staircase made with dx = 0.7 mm in a 1 mm grid: the hole and its first vertex off the grid
    lines are named, and the remedy (a fresh user got "coordinate 0.1043 is not on the grid")."""
    import gmsh

    from pdcouple.gmshtools import grid_body, staircase_circle

    hole = staircase_circle((0.1, 0.05), 0.01, 0.7e-3)
    gmsh.initialize()
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("other-dx")
        outline = [(0.0, 0.0), (0.2, 0.0), (0.2, 0.1), (0.0, 0.1)]
        with pytest.raises(pdc.PdcoupleError) as err:
            grid_body(gmsh, outline, 1e-3, pd_boxes=[(0.0, 0.045, 0.2, 0.055)], band=4e-3, holes=[hole])
    finally:
        gmsh.finalize()
    text = str(err.value)
    assert "hole 0: vertex (0.1043, 0.0406)" in text and "dx = 0.001" in text
    assert "staircase_circle(centre, radius, dx, origin)" in text


def _holed_plate(holes, cell="quad"):
    """dx = 1 mm, PD square of 4 cm at the centre, 4 mm band, elements to 5 mm."""
    return _plate(dx=1e-3, pd_box=(0.08, 0.03, 0.12, 0.07), band=4e-3, cell=cell, coarse=5e-3, holes=holes)


@pytest.mark.mpi
@pytest.mark.parametrize(
    "hole, cell",
    [((0.1, 0.05, 0.01), "quad"), ((0.1, 0.05, 0.01), "tri"), ((0.04, 0.05, 0.01), "quad")],
    ids=["in-the-pd-zone", "in-the-pd-zone-tri", "outside-the-band-quad"],
)
def test_a_plate_with_a_hole_meshes_and_its_bonds_go_round_it(hole, cell):
    """A circular hole: a staircase of grid cells in the PD zone (the grid nodes inside it gone,
    no bond through it), a 64-sided polygon outside the band (in quads gmsh's full-quad fallback
    aborted the process there, fresh user). The coupled plate pulled in x is as stiff as a pure
    FEM model of the same mesh to 0.1 % (fresh user: 342.52 against 342.64 N) and balances."""
    domain = _holed_plate([hole], cell)
    model = pdc.CoupledModel(domain, pdc.Material(72e9, 1 / 3), pd_zone="PD", thickness=1e-3)
    xc, yc, r = hole
    inside = 0
    if hole[0] > 0.07:  # the staircase: the PD grid less the nodes strictly inside the hole
        from pdcouple.gmshtools import _inside_polygon, _on_polygon, staircase_circle

        poly = staircase_circle((xc, yc), r, 1e-3)
        gx, gy = np.meshgrid(np.arange(80, 121) * 1e-3, np.arange(30, 71) * 1e-3)
        pts = np.column_stack([gx.ravel(), gy.ravel()])
        inside = sum(_inside_polygon(p, poly) and not _on_polygon(p, poly) for p in pts)
    assert model.n_pd == 41 * 41 - inside
    fam = model.family
    a, b = fam.x[fam.i], fam.x[fam.j]
    t = np.linspace(0.0, 1.0, 21)[1:-1]
    pts = a[:, None, :] + t[None, :, None] * (b - a)[:, None, :]
    through = np.hypot(pts[..., 0] - xc, pts[..., 1] - yc) < r - 1.5e-3  # well inside the staircase
    assert COMM.allreduce(int(through.any(axis=1).sum())) == 0
    pin = pdc.Dirichlet(lambda x: np.isclose(x[0], 0.0) & np.isclose(x[1], 0.05), uy=0.0, name="pin")
    bcs = [pdc.Dirichlet("left", ux=0.0), pin, pdc.Dirichlet("right", ux=1e-5)]
    forces = []
    for m in (model, pdc.CoupledModel(domain, pdc.Material(72e9, 1 / 3), pd_zone=None, thickness=1e-3)):
        with pdc.LinearProblem(m, bcs) as problem:
            problem.solve()
            R = problem.reactions()
        forces.append(R["right"][0])
        assert abs(R["right"][0] + R["left"][0]) < 2e-3 * R["right"][0]
    assert forces[0] == pytest.approx(forces[1], rel=1e-3)
    assert 300 < forces[1] < 345  # 0.2 x 0.1 x 1 mm plate at 5e-5 strain: 360 N without the hole


L_PLATE = """
import math

from pdcouple.gmshtools import grid_body

OUTLINE = [(0.0, 0.0), (0.1, 0.0), (0.1, 0.05), (0.05, 0.05), (0.05, 0.1), (0.0, 0.1)]


def build(gmsh, square=(0.024, 0.024, 0.035, 0.036)):
    x0, y0, x1, y1 = square
    hole = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    far = [(0.085 + 0.005 * math.cos(math.pi * k / 32), 0.02 + 0.005 * math.sin(math.pi * k / 32))
           for k in range(64)]  # a round hole in the unstructured part
    grid_body(gmsh, OUTLINE, 1e-3, [(0.016, 0.016, 0.064, 0.064)], 4e-3, "quad", coarse=5e-3,
              growth=0.3, holes=[hole, far])
"""


@pytest.mark.mpi
def test_a_hole_in_the_pd_zone_leaves_the_grid_edges_whole(tmp_path_factory):
    """A fresh user's L-plate, Q4, an 11 x 12 cell square hole in the PD zone: the hole's
    coordinates were carried across the whole grid and cut the band's outer edges into pieces,
    an 11-cell one facing the unstructured part, which stopped quadrilaterals ("edge ... has 11").
    Only the grid blocks the hole reaches are divided now: it meshes, in quads."""
    d = Path(COMM.bcast(str(tmp_path_factory.mktemp("lplate")) if COMM.rank == 0 else None, root=0))
    if COMM.rank == 0:
        (d / "lplate.py").write_text(L_PLATE)
    COMM.barrier()
    domain = pdc.mesh_from_script(d / "lplate.py", COMM)
    assert domain.mesh.topology.cell_name() == "quadrilateral"
    model = pdc.CoupledModel(domain, pdc.Material(72e9, 1 / 3), band_poisson=True)
    # the PD grid less the quadrant the L cuts away (x, y > 0.05) and the nodes inside the hole
    assert model.n_pd == 49 * 49 - 14 * 14 - 10 * 11


@pytest.mark.mpi
@pytest.mark.parametrize(
    "holes, needle",
    [
        ([(0.195, 0.05, 0.01)], r"hole 0 has its vertex \(.*\) outside the outline or on it"),
        ([(0.03, 0.05, 0.01), (0.035, 0.05, 0.01)], "holes 0 and 1 overlap"),
    ],
    ids=["outside", "overlapping"],
)
def test_a_hole_outside_the_body_or_over_another_is_refused_by_name(holes, needle):
    with pytest.raises(pdc.PdcoupleError, match=needle):
        _holed_plate(holes)


@pytest.mark.mpi
@pytest.mark.parametrize(
    "mesh, needle",
    [
        (
            {"pd_box": (0.12, 0.03, 0.08, 0.07)},
            r"PD box 0 = \(0.12, 0.03, 0.08, 0.07\) must be \(x0, y0, x1, y1\)",
        ),
        ({"pd_box": (0.08, 0.03, 0.08, 0.07)}, "with x0 < x1 and y0 < y1"),
        (  # dx in mm, the geometry in m: 'outline vertex 1 ... off its grid lines' (fresh user)
            {"dx": 1.0, "band": 4.0},
            r"PD box 0 = \(0.08, 0.03, 0.12, 0.07\) is 0.04 x 0.04, smaller than one grid cell of "
            "dx = 1: are dx and the geometry in the same units",
        ),
        (  # 'coordinate 0.0755 is not on the grid of spacing 0.001 from 0.0' (fresh user)
            {"pd_box": (0.0755, 0.03, 0.12, 0.07)},
            r"PD box 0 = \(0.0755, 0.03, 0.12, 0.07\): its x = 0.0755 is not on a grid line",
        ),
    ],
    ids=["inverted", "zero-width", "units", "off-grid"],
)
def test_an_inverted_box_is_refused_by_name(mesh, needle):
    """Upper corner first, gmsh aborted the whole process (a C++ exception, fresh user). (A coarse
    size below dx is allowed: finer elements beyond the band, test_bad_input.)"""
    kw = dict(length=0.2, height=0.1, dx=1e-3, pd_box=(0.08, 0.03, 0.12, 0.07), band=4e-3, cell="tri")
    with pytest.raises(pdc.PdcoupleError, match=needle):
        pdc.mesh_from_script(RECTANGLE, COMM, **{**kw, **mesh})


@pytest.mark.parametrize(
    "outline, holes, needle",
    [
        (  # a plus sign: no vertex of one inside the other
            [(0, 0), (0.2, 0), (0.2, 0.1), (0, 0.1)],
            [
                [(0.03, 0.045), (0.05, 0.045), (0.05, 0.055), (0.03, 0.055)],
                [(0.035, 0.04), (0.045, 0.04), (0.045, 0.06), (0.035, 0.06)],
            ],
            "holes 0 and 1 overlap",
        ),
        (  # the smaller one first, inside the other
            [(0, 0), (0.2, 0), (0.2, 0.1), (0, 0.1)],
            [
                [(0.035, 0.045), (0.045, 0.045), (0.045, 0.055), (0.035, 0.055)],
                [(0.03, 0.04), (0.05, 0.04), (0.05, 0.06), (0.03, 0.06)],
            ],
            "holes 0 and 1 overlap",
        ),
        (  # every vertex inside an L-shaped body, an edge across its missing quadrant
            [(0, 0), (0.2, 0), (0.2, 0.05), (0.1, 0.05), (0.1, 0.1), (0, 0.1)],
            [[(0.05, 0.02), (0.15, 0.02), (0.15, 0.04), (0.09, 0.09), (0.05, 0.09)]],
            "hole 0 crosses the outline",
        ),
    ],
    ids=["crossing", "nested", "across-a-re-entrant-corner"],
)
def test_holes_that_cross_or_nest_are_refused_before_gmsh_meshes(outline, holes, needle):
    """gmsh aborted the process (a C++ exception) on crossing holes and on a hole crossing a
    re-entrant outline; a hole inside another failed later with a misleading message (review)."""
    import gmsh

    from pdcouple.gmshtools import grid_body

    gmsh.initialize()
    try:
        with pytest.raises(pdc.PdcoupleError, match=needle):
            grid_body(gmsh, outline, 1e-3, [(0.16, 0.01, 0.18, 0.03)], 4e-3, "tri", coarse=5e-3, holes=holes)
    finally:
        gmsh.finalize()


@pytest.mark.mpi
def test_a_quad_mesh_gmsh_cannot_recombine_is_refused_with_the_grid_edge_to_change():
    """An odd count of grid cells on an edge the unstructured part meets (a 41-cell PD box) with a
    64-sided hole outside the band: blossom leaves triangles and the full-quad fallback aborted
    the process (review). Refused now, naming the edge and its count."""
    kw = dict(
        length=0.2, height=0.1, dx=1e-3, band=4e-3, cell="quad", coarse=5e-3, holes=[(0.04, 0.05, 0.01)]
    )
    with pytest.raises(pdc.PdcoupleError, match=r"the edge from \(0.08, 0.026\) to \(0.121, 0.026\) has 41"):
        pdc.mesh_from_script(
            RECTANGLE,
            COMM,
            pd_box=(0.08, 0.03, 0.121, 0.07),
            **kw,
        )


BOXES, HOLE = [(0.06, 0.04, 0.07, 0.06), (0.13, 0.04, 0.14, 0.06)], (0.1, 0.05, 0.01)


def _two_boxes_and_a_hole():
    mesh = dict(dx=1e-3, band=4e-3, coarse=5e-3, holes=[HOLE])
    return pdc.CoupledModel(_plate(pd_box=BOXES, **mesh), pdc.Material(72e9, 1 / 3), pd_zone="PD")


@pytest.mark.mpi
def test_rectangle_takes_several_pd_boxes():
    """PD on both sides of a hole (a fresh user's plate): meshes/rectangle.py took one PD box.
    Two boxes of 11 x 21 nodes, the hole between them."""
    assert _two_boxes_and_a_hole().n_pd == 2 * 11 * 21


@serial_only
def test_rectangle_takes_pd_boxes_and_holes_on_its_command_line(tmp_path):
    """--pd and --hole, repeated: the same mesh as build() with those arguments."""
    cli = ["--length", "0.2", "--height", "0.1", "--dx", "1e-3", "--band", "4e-3", "--coarse", "5e-3"]
    for b in BOXES:
        cli += ["--pd", *map(str, b)]
    path = tmp_path / "holed.msh"
    proc = run([PYTHON, str(RECTANGLE), *cli, "--hole", *map(str, HOLE), "-o", str(path)])
    assert proc.returncode == 0, proc.stderr
    model = _two_boxes_and_a_hole()
    again = pdc.CoupledModel(pdc.read_mesh(path, COMM), pdc.Material(72e9, 1 / 3), pd_zone="PD")
    assert (again.n_pd, again.n_nodes, again.n_bonds) == (model.n_pd, model.n_nodes, model.n_bonds)
    assert "hole" in again.domain.facet_groups


@pytest.mark.mpi
def test_a_grid_near_the_occ_tolerance_is_meshed_right_or_named():
    """OpenCASCADE's tolerance is 1e-7 in the model's unit, and its bounding boxes grow by it: at
    dx = 1e-7 the grid's edge counts came out wrong (3,848 nodes for the cantilever's 3,220,
    refused later as "not a regular grid"), at 3e-8 gmsh raised "list index out of range" (fresh
    user in SI). The counts come from the points now; what gmsh cannot mesh is named."""
    rectangle = Path(__file__).parent.parent / "meshes" / "rectangle.py"
    for dx, nodes in ((1e-5, 3220), (1e-7, 3220), (1e3, 3220)):
        domain = pdc.mesh_from_script(
            rectangle, COMM, length=69 * dx, height=45 * dx, dx=dx,
            pd_box=(0.0, 15 * dx, 65 * dx, 30 * dx),
        )  # fmt: skip
        assert domain.mesh.topology.index_map(0).size_global == nodes, dx
    with pytest.raises(pdc.MeshError, match="OpenCASCADE.s geometric tolerance is 1e-07"):
        dx = 3e-8
        pdc.mesh_from_script(
            rectangle, COMM, length=69 * dx, height=45 * dx, dx=dx,
            pd_box=(0.0, 15 * dx, 65 * dx, 30 * dx),
        )  # fmt: skip


FAR = """
from pdcouple.gmshtools import grid_body

def build(gmsh, off=0.0, dx=1e-5):
    outline = [(off, off), (off + 69 * dx, off), (off + 69 * dx, off + 45 * dx), (off, off + 45 * dx)]
    box = (off, off + 15 * dx, off + 65 * dx, off + 30 * dx)
    grid_body(gmsh, outline, dx, [box], None, origin=(off, off))
"""


@pytest.mark.mpi
def test_a_model_far_from_the_origin_has_the_same_families(tmp_path_factory):
    """At 100 m from the origin the coordinates of a dx = 1e-5 m grid are exact to 1.4e-9 dx, and a
    reach of (1 + 1e-9) times the template's left the farthest members out ("no mesh node at grid
    position", fresh user working in SI; the same plate in mm was fine)."""
    d = Path(COMM.bcast(str(tmp_path_factory.mktemp("far")) if COMM.rank == 0 else None, root=0))
    if COMM.rank == 0:
        (d / "far.py").write_text(FAR)
    COMM.barrier()
    for off in (0.0, 100.0, 1000.0):
        model = pdc.CoupledModel(pdc.mesh_from_script(d / "far.py", COMM, off=off), pdc.Material(1.0, 1 / 3))
        assert model.summary()["n_bonds"] == 45888, off
