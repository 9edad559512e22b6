"""pdcouple.plot: every picture is a PNG of the requested size with something drawn on it."""

from pathlib import Path

import numpy as np
import pytest
from _support import small_plate
from mpi4py import MPI

from pdcouple import _dolfinx as dfx
from pdcouple import plot
from pdcouple.errors import PdcoupleError

COMM = MPI.COMM_WORLD
SIZE = (640, 400)


@pytest.fixture(scope="module")
def model():
    return small_plate(COMM, "quad", coarse=4e-3)


def picture(path) -> dict:
    """Size and colour count of a PNG, read on rank 0 and broadcast."""
    info = None
    if COMM.rank == 0:
        from PIL import Image

        with Image.open(path) as im:
            rgb = np.asarray(im.convert("RGB")).reshape(-1, 3)
            info = {
                "bytes": Path(path).stat().st_size,
                "size": im.size,
                "colours": len(np.unique(rgb, axis=0)),
                "non_white": float(np.mean(np.any(rgb < 250, axis=1))),
            }
    return COMM.bcast(info, root=0)


def check(info, size=SIZE):
    assert info["bytes"] > 1000
    assert tuple(info["size"]) == size
    assert info["colours"] > 20  # not blank: mesh, colours, text
    assert info["non_white"] > 0.02


def fields(model):
    x = model.nodes.x
    phi = np.where(model.nodes.is_pd & (x[:, 0] < 0.03), np.exp(-(((x[:, 1] - 0.02) / 0.003) ** 2)), 0.0)
    u = np.column_stack([1e-4 * x[:, 0] * x[:, 1], -2e-3 * x[:, 0] ** 2])
    return phi, u


@pytest.mark.mpi
def test_plot_model(model, shared_tmp):
    path = plot.plot_model(model, shared_tmp / "model.png", size=SIZE)
    assert path == shared_tmp / "model.png"
    check(picture(path))
    check(
        picture(plot.plot_model(model, shared_tmp / "node.png", node=(0.03, 0.02), size=(800, 500))),
        (800, 500),
    )
    # a damaged state: the family draws its intact bonds (it drew those a crack had cut)
    fam = model.family
    broken = fam.x[fam.i, 1] > fam.x[fam.j, 1]  # every bond pointing down
    cut = plot.plot_model(model, shared_tmp / "cut.png", node=(0.03, 0.02), size=(800, 500), broken=broken)
    check(picture(cut), (800, 500))
    drawn = COMM.bcast([_bond_pixels(p) for p in (shared_tmp / "node.png", cut)] if COMM.rank == 0 else None)
    assert 0 < drawn[1] < 0.8 * drawn[0], drawn


def _bond_pixels(path) -> int:
    """Pixels of the PD-PD bond colour in a PNG."""
    from matplotlib.colors import to_rgb
    from PIL import Image

    from pdcouple.figure import BOND_COLOUR

    with Image.open(path) as im:
        rgb = np.asarray(im.convert("RGB")).reshape(-1, 3).astype(int)
    target = np.round(np.array(to_rgb(BOND_COLOUR)) * 255).astype(int)
    return int(np.sum(np.all(np.abs(rgb - target) <= 12, axis=1)))


@pytest.mark.mpi
def test_plot_damage_with_crack(model, shared_tmp):
    phi, u = fields(model)
    crack = np.array([[0.02, 0.02], [0.028, 0.02]])
    check(picture(plot.plot_damage(model, phi, shared_tmp / "damage.png", cracks=[crack], size=SIZE)))
    path = plot.plot_damage(model, phi, shared_tmp / "damage_u.png", [crack], u=u, scale=20.0, size=SIZE)
    check(picture(path))


def test_plot_damage_names_its_cracks_as_asked(model, shared_tmp, monkeypatch):
    """A traced crack path was labelled "initial crack" in the legend; the continuum was drawn in
    the colour of zero damage (fresh users)."""
    phi, _ = fields(model)
    labels, real = [], plot.handles
    monkeypatch.setattr(plot, "handles", lambda spec: labels.extend(s[2] for s in spec) or real(spec))
    path = np.array([[0.02, 0.02], [0.028, 0.021]])
    out = plot.plot_damage(model, phi, shared_tmp / "path.png", [path], size=SIZE, crack_label="crack path")
    check(picture(out))
    if COMM.rank == 0:  # the picture is drawn there
        assert "crack path" in labels and "initial crack" not in labels
        # the continuum in a colour of its own, not in that of zero damage (fresh user)
        assert "continuum (no bonds)" in labels
        from PIL import Image

        grey = tuple(int(plot.UNDEFINED_COLOUR[k : k + 2], 16) for k in (1, 3, 5))
        with Image.open(out) as im:
            rgb = np.asarray(im.convert("RGB")).reshape(-1, 3).astype(int)
        assert np.all(np.abs(rgb - grey) <= 3, axis=1).sum() > 0.05 * len(rgb)


@pytest.mark.mpi
def test_plot_damage_window_shows_the_region_asked_for(model, shared_tmp):
    """A window on the PD zone draws the damaged band larger than the whole-body picture."""
    phi, _ = fields(model)
    whole = plot.plot_damage(model, phi, shared_tmp / "whole.png", size=SIZE)
    zoom = plot.plot_damage(model, phi, shared_tmp / "zoom.png", window=(0.02, 0.015, 0.03, 0.025), size=SIZE)
    check(picture(zoom))
    red = COMM.bcast([_damaged_pixels(p) for p in (whole, zoom)] if COMM.rank == 0 else None)
    assert red[1] > 4 * red[0] > 0, red  # the window is a sixth of the PD zone's width
    for bad in [(0.03, 0.0, 0.02, 0.01), (0.0, 0.0, 1.0), (0.0, np.nan, 1.0, 1.0)]:
        with pytest.raises(PdcoupleError, match="window"):
            plot.plot_damage(model, phi, shared_tmp / "bad.png", window=bad)


def _damaged_pixels(path) -> int:
    """Pixels of a damage map in the colours of damage above 0.6 (YlOrRd's reds)."""
    from PIL import Image

    with Image.open(path) as im:
        rgb = np.asarray(im.convert("RGB")).reshape(-1, 3).astype(int)
    return int(np.sum((rgb[:, 0] > 150) & (rgb[:, 1] < 90) & (rgb[:, 2] < 90)))


@pytest.mark.mpi
def test_plot_deformed_takes_functions_and_arrays(model, shared_tmp):
    _, U = fields(model)
    u = dfx.Function(model.V)
    dfx.function_array(u)[:] = U.ravel()
    check(picture(plot.plot_deformed(model, u, shared_tmp / "deformed.png", size=SIZE)))
    check(picture(plot.plot_deformed(model, U, shared_tmp / "deformed_5.png", scale=5.0, size=SIZE)))
    exact = 0.1 * 0.06 / np.linalg.norm([0.06 * 0.04e-4, 2e-3 * 0.06**2])
    assert plot.auto_scale(model, U) == float(f"{exact:.1g}")  # one significant digit, for the title
    assert plot.auto_scale(model, U * exact / 999.3) == 1000.0  # not "x 999"


@pytest.mark.mpi
def test_plot_error(model, shared_tmp):
    x = model.nodes.x
    err = 1e-14 * (1.0 + np.sin(200 * x[:, 0]))
    check(
        picture(
            plot.plot_error(
                model, err, shared_tmp / "error.png", "patch test: |u - u_exact| / |u_exact|", size=SIZE
            )
        )
    )
    check(picture(plot.plot_error(model, err, shared_tmp / "error_log.png", log=True, size=SIZE)))


@pytest.mark.mpi
def test_plot_curves_writes_png_and_csv(shared_tmp):
    U = np.linspace(0.0, 1.2e-6, 13)
    curves = [
        {"label": "coupled", "x": U, "y": 1700 * np.sin(2.5 * U / 1.2e-6)},
        {"label": "thesis", "x": [0.0, 6.5e-7], "y": [0.0, 1650.0], "style": "markers"},
    ]
    path = plot.plot_curves(shared_tmp / "curve.png", curves, "U (m)", "F (N)", title="cantilever", comm=COMM)
    check(picture(path), (1000, 700))
    table = None
    if COMM.rank == 0:
        # not curve.csv: drawn beside a run's output it replaced the load history (user review)
        lines = (shared_tmp / "curve_data.csv").read_text().splitlines()
        table = (lines[0], np.genfromtxt(shared_tmp / "curve_data.csv", delimiter=",", skip_header=1))
    header, data = COMM.bcast(table, root=0)
    assert header == "coupled: U (m),coupled: F (N),thesis: U (m),thesis: F (N)"
    np.testing.assert_allclose(data[:, 0], U, rtol=1e-15)
    assert data[1, 3] == 1650.0 and np.isnan(data[2:, 2]).all()


@pytest.mark.mpi
def test_bad_input_raises_on_every_rank(model, shared_tmp):
    phi, _ = fields(model)
    with pytest.raises(PdcoupleError, match="crack 0 must be an"):  # a one-point path draws nothing
        plot.plot_damage(model, phi, shared_tmp / "x.png", cracks=[np.zeros(3)])
    with pytest.raises(ValueError, match="style"):
        plot.plot_curves(shared_tmp / "c.png", [{"x": [0], "y": [0], "style": "zigzag"}], "x", "y", comm=COMM)
    with pytest.raises(ValueError, match="at least"):
        plot.plot_model(model, shared_tmp / "tiny.png", size=(50, 50))
    with pytest.raises(PdcoupleError, match="yscale = 'symlog' must be 'linear' or 'log'"):
        plot.plot_curves(shared_tmp / "c.png", [{"x": [0], "y": [1]}], "x", "y", comm=COMM, yscale="symlog")
    assert not any(p.name.startswith(".") for p in shared_tmp.iterdir())


def test_plot_curves_on_a_log_axis(shared_tmp):
    """Values spanning decades (the equilibrium demo: 1e-9 against 0.5) on a log y axis."""
    curves = [
        {"label": "a", "x": [2, 3, 4], "y": [0.5, 0.2, 0.05]},
        {"label": "b", "x": [2, 3, 4], "y": [5e-8, 1e-8, 2e-9]},
    ]
    path = plot.plot_curves(shared_tmp / "log.png", curves, "m", "ratio", comm=COMM, csv=False, yscale="log")
    assert COMM.bcast(path.stat().st_size > 10_000 if COMM.rank == 0 else None)


def test_plot_curves_marks_where_the_crack_reached_the_interface(shared_tmp):
    """A labelled vertical line at each mark (the demos: where the crack reached the PD-FEM
    interface, beyond which the load is overestimated; a fresh user wished to see it)."""
    from types import SimpleNamespace

    from pdcouple.runner import interface_marks

    curves = [{"label": "run", "x": [0.0, 1.0, 2.0, 3.0], "y": [0.0, 2.0, 3.0, 1.0]}]
    grey = tuple(int(plot.MARK_COLOUR[k : k + 2], 16) for k in (1, 3, 5))

    def greys(marks) -> int:
        path = plot.plot_curves(shared_tmp / "marks.png", curves, "U", "F", comm=COMM, csv=False, marks=marks)
        if COMM.rank != 0:
            return COMM.bcast(None, root=0)
        from PIL import Image

        with Image.open(path) as im:
            rgb = np.asarray(im.convert("RGB")).reshape(-1, 3)
        return COMM.bcast(int(np.all(np.abs(rgb.astype(int) - grey) <= 8, axis=1).sum()), root=0)

    none = dict(interface_displacement=None, continuum_displacement=None)
    assert interface_marks(SimpleNamespace(**none)) == []
    marks = interface_marks(SimpleNamespace(**{**none, "interface_displacement": 1.5e-3}), 1e3)
    assert marks == [(1.5, "crack reached the PD-FEM interface")]
    assert greys(marks) > greys([]) + 200  # the dashed line, and its legend entry
    both = interface_marks(SimpleNamespace(interface_displacement=1.5e-3, continuum_displacement=2e-3), 1e3)
    assert both == [*marks, (2.0, "continuum strained as far as bonds fail")]
    same = interface_marks(SimpleNamespace(interface_displacement=2e-3, continuum_displacement=2e-3), 1e3)
    assert same == [(2.0, "crack reached the PD-FEM interface; continuum strained as far as bonds fail")]


def test_cells_a_crack_opens_are_left_out_of_the_deformed_picture(model, shared_tmp):
    """Bonds across y = 0.021 (between node rows) broken where they cross it at 0.024 <= x <= 0.036:
    exactly the cells with two of their nodes on a broken bond go (they were drawn stretched across
    the opening); the picture is still drawn."""
    from pdcouple.io import gather_bonds, gather_mesh

    fam, y0, lo, hi = model.family, 0.021, 0.024, 0.036
    a, b = fam.x[fam.i], fam.x[fam.j]
    crosses = (a[:, 1] - y0) * (b[:, 1] - y0) < 0
    t = (y0 - a[:, 1]) / np.where(crosses, b[:, 1] - a[:, 1], 1.0)
    at = a[:, 0] + t * (b[:, 0] - a[:, 0])
    broken = crosses & (at >= lo - 1e-12) & (at <= hi + 1e-12)
    mesh, bonds = gather_mesh(model), gather_bonds(model, intact=~broken)
    if COMM.rank == 0:
        kept = plot._without_cracked_cells(mesh, bonds)
        x = mesh.x[mesh.cells]  # (cells, k, 2): a cell goes if two of its nodes straddle y0 where
        k = mesh.cells.shape[1]  # the segment between them crosses it in [lo, hi] (bonds join them)
        gone = np.zeros(len(mesh.cells), bool)
        for p, q in zip(*np.triu_indices(k, 1)):
            ya, yb = x[:, p, 1], x[:, q, 1]
            across = (ya - y0) * (yb - y0) < 0
            xc = x[:, p, 0] + (y0 - ya) / np.where(across, yb - ya, 1.0) * (x[:, q, 0] - x[:, p, 0])
            gone |= across & (xc >= lo - 1e-12) & (xc <= hi + 1e-12)
        assert 0 < gone.sum() < len(gone)
        assert len(kept.cells) == len(mesh.cells) - gone.sum()
        assert np.array_equal(kept.cells, mesh.cells[~gone]) and np.array_equal(kept.kind, mesh.kind[~gone])
    check(
        picture(
            plot.plot_deformed(
                model,
                np.zeros((model.nodes.n_local, 2)),
                shared_tmp / "c.png",
                scale=1.0,
                size=SIZE,
                broken=broken,
            )
        )
    )


def test_a_crack_path_of_one_point_draws_nothing_and_a_bad_one_is_named():
    """crack_path's documented result where no crack grew (its start alone) raised a ValueError in
    plot_damage, not a PdcoupleError (fresh user)."""
    from pdcouple.errors import PdcoupleError
    from pdcouple.figure import polylines

    lines = polylines([[(0.0, 0.0)], [(0.0, 0.0), (1.0, 0.0)]])
    assert len(lines) == 1 and lines[0].shape == (2, 2)
    with pytest.raises(PdcoupleError, match=r"crack 0 must be an \(n, 2\) array of points; got shape \(3,\)"):
        polylines([[0.0, 1.0, 2.0]])
    with pytest.raises(PdcoupleError, match="crack 1 is not a list of"):
        polylines([[(0.0, 0.0), (1.0, 0.0)], [(0.0, "a", 1)]])


@pytest.mark.mpi
def test_pictures_and_the_curve_label_lengths_in_the_models_unit(tmp_path):
    """A 0.69 mm plate drawn in mm had axes "x (mm)" running to 690, its colour bar "|u| (m)" and
    dx "0.01 m" (fresh user working in mm-N-MPa): labels take the model's length_unit."""
    import pdcouple as pdc
    from pdcouple.figure import _unit
    from pdcouple.nonlinear import DamageProblem
    from pdcouple.runner import run_steps
    from pdcouple.stepping import StepControl

    assert _unit(0.69, "m") == (1e-3, "mm") and _unit(690.0, "mm") == (1.0, "mm")
    factor, name = _unit(0.69, "mm")
    assert name == "\u00b5m" and factor == pytest.approx(1e-3)
    assert _unit(2.0, "km") == (1e-3, "m") and _unit(5.0, "m") == (1.0, "m")  # 1 m = 1e-3 km
    plate = small_plate(COMM, "quad", coarse=4e-3)  # in m: read as mm below, the labels alone change
    mm = pdc.CoupledModel(plate.domain, pdc.Material(2e11, 1 / 3), length_unit="mm")
    with pytest.raises(pdc.MaterialError, match="length_unit = 'inch' is not one of 'km', 'm'"):
        pdc.CoupledModel(plate.domain, pdc.Material(2e11, 1 / 3), length_unit="inch")
    bcs = [pdc.Dirichlet("left", ux=0.0, uy=0.0, name="clamp"), pdc.Dirichlet("right", ux=1e-6, name="pull")]
    out = Path(COMM.bcast(str(tmp_path), root=0))
    with DamageProblem(mm, pdc.PMB(1.0), bcs) as problem:
        run_steps(problem, StepControl(steps=1), out, reaction="pull", component=0, quiet=True)
    head = COMM.bcast((out / "curve.csv").read_text()[:1200] if COMM.rank == 0 else None, root=0)
    assert "displacement in mm, reaction in N" in head and "all three in N mm" in head
