"""Pictures of models and results: PNG files drawn off screen on rank 0.

Every function here is collective (call it on every rank): the data are
gathered on rank 0 (:mod:`pdcouple.io`), drawn there and the path is returned
on every rank; a failure while drawing is raised on every rank. Files are
written atomically.

Meshes are rendered by pyvista (VTK, off screen) into an image whose pixels
map exactly onto matplotlib axes in metres; matplotlib adds the titles, axes,
colour bars and legends (:mod:`pdcouple.figure` holds that machinery).

* :func:`plot_model`: FEM elements, hybrid elements (FEM elements touching PD
  nodes), PD nodes, and the family of one PD node with its hybrid (PD-FEM)
  bonds highlighted, beside a zoom on that node (thesis Figs 3.10-3.11).
* :func:`plot_damage`: node damage with the initial crack(s).
* :func:`plot_deformed`: the deformed configuration, magnified.
* :func:`plot_error`: a node field such as the relative error of a patch test.
* :func:`plot_curves`: x-y curves (reaction against displacement with
  reference curves) as PNG and CSV.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from . import _dolfinx as dfx
from .errors import PdcoupleError
from .figure import (
    BOND_COLOUR,
    CHOSEN_COLOUR,
    CRACK_COLOUR,
    DPI,
    EDGE_COLOUR,
    FEM_COLOUR,
    HORIZON_COLOUR,
    HYBRID_BOND_COLOUR,
    HYBRID_COLOUR,
    OUTLINE_COLOUR,
    PD_CELL_COLOUR,
    PD_NODE_COLOUR,
    Panel,
    Size,
    View,
    boundary_edges,
    box_of,
    cell_px,
    check_size,
    crack_overlay,
    draw_on_root,
    handles,
    interpolate_at,
    lines_overlay,
    node_squares,
    outline_of,
    point_cloud,
    point_size,
    polylines,
    segment_lines,
    vtk_grid,
    zone_entries,
    zone_overlays,
)
from .io import (
    FEM,
    HYBRID,
    PD_CELL,
    BondData,
    MeshData,
    atomic_write,
    gather_bonds,
    gather_mesh,
    gather_nodes,
    node_values,
    run_on_root,
    write_csv,
)
from .nodes import extent


# --- the model ------------------------------------------------------------------------
def plot_model(
    model,
    path: str | os.PathLike,
    node: Sequence[float] | None = None,
    *,
    size: Size = (1800, 800),
    title: str | None = None,
    broken: np.ndarray | None = None,
) -> Path:
    """Draw the model and the family of one PD node (thesis Figs 3.10-3.11).

    Left: the whole body; FEM elements grey, hybrid elements (FEM elements
    touching PD nodes) orange, PD nodes blue. Right (if there is a PD zone): a
    zoom on the chosen PD node with its bonds, hybrid bonds (to FEM nodes) red,
    and its horizon.

    Args:
        model: the :class:`~pdcouple.model.CoupledModel`.
        path: PNG file.
        node: a point; the closest PD node is shown. Default: the PD node with
            the most hybrid bonds (the interface is where the coupling acts).
        size: picture size in pixels (width, height).
        title: title of the overview (default: the counts).
        broken: broken flag of every local bond (``problem.state.broken``): the family shows its
            intact bonds and counts the broken ones (a damaged run's picture drew the bonds the
            crack had cut, fresh user).
    """
    size = check_size(size)
    intact = None if broken is None else ~np.asarray(broken, dtype=bool)
    mesh, bonds, summary = gather_mesh(model), gather_bonds(model, intact=intact), model.summary()

    def build():
        has_pd = bool(mesh.is_pd.any())
        overview = Panel(
            title or _model_title(summary, model.length_unit), box_of(mesh.x), _overview_drawer(mesh)
        )
        entries = [("patch", FEM_COLOUR, "FEM element")] if (mesh.kind == FEM).any() else []
        if (mesh.kind == HYBRID).any():
            entries.append(("patch", HYBRID_COLOUR, "hybrid element (FEM touching PD nodes)"))
        if not has_pd:
            return [overview], {"legend": handles(entries)}
        entries += [("patch", PD_CELL_COLOUR, "PD zone"), ("point", PD_NODE_COLOUR, "PD node")]
        n = _choose_node(mesh, bonds, node)
        zoom = _zoom_box(mesh, n)
        cut = int(((bonds.i == n) & ~bonds.intact).sum())
        shown = BondData(bonds.i[bonds.intact], bonds.j[bonds.intact], bonds.intact[bonds.intact])
        own = shown.i == n
        hybrid = int((~mesh.is_pd[shown.j[own]]).sum())
        family = Panel(
            f"family of the PD node at ({mesh.x[n, 0]:.4g}, {mesh.x[n, 1]:.4g}) {model.length_unit}: "
            f"{int(own.sum())} bonds, {hybrid} hybrid" + (f", {cut} broken (not drawn)" if cut else ""),
            zoom,
            _family_drawer(mesh, shown, n),
            margin=0.0,
        )
        overview.extra.append(lambda ax: _zoom_frame(ax, family.view))
        entries.append(("line", BOND_COLOUR, "PD-PD bond"))
        if hybrid:
            entries.append(("thick", HYBRID_BOND_COLOUR, "hybrid bond (PD-FEM)"))
        entries.append(("line", HORIZON_COLOUR, "horizon"))
        return [overview, family], {"legend": handles(entries)}

    return draw_on_root(model.comm, path, size, build, model.length_unit)


def _model_title(s: Mapping, unit: str = "m") -> str:
    text = (
        f"{s['n_nodes']} nodes ({s['n_pd_nodes']} PD), {s['n_cells']} {s['cell_type']}s, {s['n_bonds']} bonds"
    )
    if s["dx"]:
        text += f"\ndx = {s['dx']:.3g} {unit}, horizon $\\delta$ = {s['horizon'] / s['dx']:.3g} dx"
    return text


def _choose_node(mesh: MeshData, bonds, node) -> int:
    pd = np.flatnonzero(mesh.is_pd)
    if node is not None:
        d = np.linalg.norm(mesh.x[pd] - np.asarray(node, dtype=float)[None, :2], axis=1)
        return int(pd[np.argmin(d)])
    hybrid = ~mesh.is_pd[bonds.j]
    count = np.bincount(bonds.i[hybrid], minlength=mesh.n_nodes)[pd]
    best = pd[count == count.max()]
    centre = mesh.x[pd].mean(axis=0)
    return int(best[np.argmin(np.linalg.norm(mesh.x[best] - centre, axis=1))])


def _zoom_box(mesh: MeshData, n: int) -> View:
    r = 1.6 * mesh.horizon + mesh.dx
    c = mesh.x[n]
    x0, x1, y0, y1 = box_of(mesh.x)
    pad = 0.5 * mesh.dx
    return (
        max(c[0] - r, x0 - pad),
        min(c[0] + r, x1 + pad),
        max(c[1] - r, y0 - pad),
        min(c[1] + r, y1 + pad),
    )


def _zoom_frame(ax, box: View) -> None:
    from matplotlib.patches import Rectangle

    ax.add_patch(
        Rectangle(
            (box[0], box[2]),
            box[1] - box[0],
            box[3] - box[2],
            fill=False,
            edgecolor=HYBRID_BOND_COLOUR,
            linewidth=1.8,
        )
    )


def _draw_cells(p, grid, mesh: MeshData, edge_width: float) -> None:
    for kind, colour in ((FEM, FEM_COLOUR), (HYBRID, HYBRID_COLOUR), (PD_CELL, PD_CELL_COLOUR)):
        cells = np.flatnonzero(mesh.kind == kind)
        if len(cells):
            show = edge_width > 0 and kind != PD_CELL
            p.add_mesh(
                grid.extract_cells(cells),
                color=colour,
                show_edges=show,
                edge_color=EDGE_COLOUR,
                line_width=edge_width,
                lighting=False,
            )


def _overview_drawer(mesh: MeshData) -> Callable:
    def draw(p, pv, view, px):
        grid = vtk_grid(pv, mesh)
        h = cell_px(mesh, px, np.flatnonzero(mesh.kind != PD_CELL))
        _draw_cells(p, grid, mesh, edge_width=0.7 if h > 6 else 0.0)
        p.add_mesh(outline_of(grid), color=OUTLINE_COLOUR, line_width=1.5)
        if mesh.is_pd.any():
            size = point_size(mesh.dx * px, lo=1.0, hi=7.0)
            p.add_mesh(
                point_cloud(pv, mesh.x[mesh.is_pd]),
                color=PD_NODE_COLOUR,
                point_size=size,
                render_points_as_spheres=size >= 4,
            )

    return draw


def _family_drawer(mesh: MeshData, bonds, n: int) -> Callable:
    def draw(p, pv, view, px):
        grid = vtk_grid(pv, mesh)
        _draw_cells(p, grid, mesh, edge_width=1.0)
        p.add_mesh(outline_of(grid), color=OUTLINE_COLOUR, line_width=2.5)
        own = bonds.i == n
        j = bonds.j[own]
        hybrid = ~mesh.is_pd[j]
        size = point_size(mesh.dx * px, lo=3.0, hi=11.0)
        pd = mesh.is_pd & _in_view(mesh.x, view)
        if pd.any():
            p.add_mesh(
                point_cloud(pv, mesh.x[pd]),
                color=PD_NODE_COLOUR,
                point_size=size,
                render_points_as_spheres=True,
            )
        if np.any(~hybrid):
            p.add_mesh(segment_lines(pv, mesh.x[n], mesh.x[j[~hybrid]]), color=BOND_COLOUR, line_width=1.8)
        if np.any(hybrid):
            p.add_mesh(
                segment_lines(pv, mesh.x[n], mesh.x[j[hybrid]]), color=HYBRID_BOND_COLOUR, line_width=3.0
            )
            p.add_mesh(
                point_cloud(pv, mesh.x[j[hybrid]]),
                color=HYBRID_BOND_COLOUR,
                point_size=size,
                render_points_as_spheres=True,
            )
        circle = pv.Circle(radius=mesh.horizon, resolution=240).translate(
            (mesh.x[n, 0], mesh.x[n, 1], 0.0), inplace=False
        )
        p.add_mesh(outline_of(circle), color=HORIZON_COLOUR, line_width=1.5)
        p.add_mesh(
            point_cloud(pv, mesh.x[[n]]),
            color=CHOSEN_COLOUR,
            point_size=2.0 * size,
            render_points_as_spheres=True,
        )

    return draw


def _in_view(x: np.ndarray, v: View) -> np.ndarray:
    return (x[:, 0] >= v[0]) & (x[:, 0] <= v[1]) & (x[:, 1] >= v[2]) & (x[:, 1] <= v[3])


# --- node fields on the mesh ----------------------------------------------------------
UNDEFINED_COLOUR = "#e4e4e4"  # where a node field of the PD zone (damage) has no value: the continuum


def _node_array(model, values):
    if isinstance(values, dfx.Function):
        values = node_values(model, values)
    return gather_nodes(model, values)


def _field_map(
    model,
    path,
    values,
    *,
    title: str,
    label: str,
    cmap: str,
    clim: tuple[float, float] | None,
    size: Size,
    U=None,
    scale: float = 0.0,
    cracks=(),
    crack_label: str = "initial crack",
    edges: bool | None = None,
    undeformed: bool = False,
    sci: bool = False,
    squares: bool = False,
    broken: np.ndarray | None = None,
    window: Sequence[float] | None = None,
) -> Path:
    size = check_size(size)
    view = None if window is None else _window(window)
    cracks = polylines(cracks)
    mesh = whole = gather_mesh(model)
    if broken is not None:  # the undeformed outline stays the body's
        bonds = gather_bonds(model, intact=~np.asarray(broken, dtype=bool))
        mesh = None if mesh is None else _without_cracked_cells(mesh, bonds)
    v = _node_array(model, values)
    U_all = None if U is None else _node_array(model, U)

    def build():
        x = mesh.x if U_all is None else mesh.x + scale * U_all
        lo, hi = _colour_limits(v, clim)
        bounds = box_of(np.vstack([x, mesh.x]) if undeformed else x) if view is None else view
        style = dict(
            cmap=cmap,
            clim=(lo, hi),
            lighting=False,
            show_scalar_bar=False,
            edge_color="#000000",
            edge_opacity=0.3,
            line_width=0.6,
        )

        def draw(p, pv, view, px):
            grid = vtk_grid(pv, mesh, U_all, scale)
            grid.point_data["values"] = v
            shown = {**style, "show_edges": cell_px(mesh, px) > 9 if edges is None else edges}
            if squares and mesh.is_pd.any():
                _add_node_squares(p, pv, view, grid, mesh, x, v, shown, UNDEFINED_COLOUR)
            else:
                p.add_mesh(grid, scalars="values", interpolate_before_map=True, **shown)

        panel = Panel(title, bounds, draw)
        entries = _add_overlays(panel, mesh, x, U_all, scale, cracks, undeformed, whole, crack_label)
        if squares and mesh.is_pd.any() and not mesh.is_pd.all():  # the continuum has no such field
            entries = handles([("patch", UNDEFINED_COLOUR, "continuum (no bonds)")]) + entries
        options = {
            "colorbar": {"cmap": cmap, "clim": (lo, hi), "label": label, "sci": sci},
            "legend": entries,
        }
        return [panel], options

    return draw_on_root(model.comm, path, size, build, model.length_unit)


def _window(window) -> tuple[float, float, float, float]:
    """A picture's window (x0, y0, x1, y1) as a view (x0, x1, y0, y1), refused unless x0 < x1, y0 < y1."""
    w = np.asarray(window, dtype=float).ravel()
    if w.shape != (4,) or not np.all(np.isfinite(w)) or not (w[0] < w[2] and w[1] < w[3]):
        raise PdcoupleError(f"window = {window!r} must be (x0, y0, x1, y1) with x0 < x1 and y0 < y1")
    return float(w[0]), float(w[2]), float(w[1]), float(w[3])


def _without_cracked_cells(mesh: MeshData, bonds: BondData) -> MeshData:
    """The mesh without the cells that have a broken bond between two of their own nodes."""
    n = np.int64(mesh.n_nodes)
    ends = np.sort(np.column_stack([bonds.i, bonds.j])[~bonds.intact], axis=1)
    cut = np.unique(ends[:, 0] * n + ends[:, 1])
    k = mesh.cells.shape[1]
    a, b = np.triu_indices(k, 1)
    pairs = np.sort(np.stack([mesh.cells[:, a], mesh.cells[:, b]], axis=2), axis=2).astype(np.int64)
    cracked = np.isin(pairs[..., 0] * n + pairs[..., 1], cut).any(axis=1)
    return replace(mesh, cells=mesh.cells[~cracked], kind=mesh.kind[~cracked])


def _colour_limits(v: np.ndarray, clim: tuple[float, float] | None) -> tuple[float, float]:
    """The colour range: `clim`, or the values' range (widened when all values are equal)."""
    lo, hi = (float(np.nanmin(v)), float(np.nanmax(v))) if clim is None else clim
    if hi <= lo:
        lo, hi = lo - 0.5 * max(abs(lo), 1e-300), hi + 0.5 * max(abs(hi), 1e-300)
    return lo, hi


def _add_node_squares(p, pv, view, grid, mesh, x, v, style: dict, base: str) -> None:
    """The mesh in the colour `base`, and each PD node's value as the square of its volume
    (side dx) on top of it (the continuum in the colour of zero damage read as undamaged PD,
    a fresh user: it has no bonds)."""
    plain = ("lighting", "show_edges", "edge_color", "edge_opacity", "line_width")
    # the base under the continuum's cells only: deformed, a PD cell across an opened crack filled
    # the gap in the continuum's colour (fresh user); the squares cover the PD cells
    keep = ~mesh.is_pd[mesh.cells].all(axis=1)
    if keep.any():
        base_grid = grid.extract_cells(np.flatnonzero(keep)) if not keep.all() else grid
        p.add_mesh(base_grid, color=base, **{k: style[k] for k in plain})
    sq = node_squares(pv, mesh, x, v, np.flatnonzero(mesh.is_pd))
    lifted = sq.translate((0, 0, 1e-4 * (view[1] - view[0])), inplace=False)
    p.add_mesh(lifted, scalars="values", **{**style, "show_edges": False})


def _add_overlays(
    panel, mesh, x, U_all, scale: float, cracks, undeformed: bool, whole=None, crack_label="initial crack"
) -> list:
    """Outline, zones and cracks (named `crack_label` in the legend) over the field map (moved with
    the displacement); their legend entries. The undeformed outline is that of `whole` (default: `mesh`)."""
    entries = []
    if undeformed:
        dashed = dict(linewidths=1.2, linestyles=(0, (5, 3)))
        whole = mesh if whole is None else whole
        panel.extra.append(lines_overlay(whole.x, boundary_edges(whole), colors="#7a7a7a", **dashed))
        from matplotlib.lines import Line2D

        outline = dict(color="#7a7a7a", linewidth=1.2, linestyle=(0, (5, 3)), label="undeformed outline")
        entries.append(Line2D([], [], **outline))
    panel.extra += zone_overlays(mesh, x)
    entries += zone_entries(mesh)
    for line in cracks:
        moved = line if U_all is None else line + scale * interpolate_at(mesh.x, U_all, line)
        panel.extra.append(crack_overlay(moved))
    if cracks:
        entries += handles([("thick", CRACK_COLOUR, crack_label)])
    return entries


def plot_damage(
    model,
    phi,
    path: str | os.PathLike,
    cracks: Sequence | None = None,
    *,
    u=None,
    scale: float = 0.0,
    title: str = "damage",
    size: Size = (1200, 900),
    cmap: str = "YlOrRd",
    window: Sequence[float] | None = None,
    crack_label: str = "initial crack",
) -> Path:
    """Node damage (0 intact, 1 every bond broken) with the initial crack(s) in black.

    Each PD node is drawn as the square of its volume (side dx) in the colour
    of its damage; FEM nodes carry no damage.

    Args:
        model: the coupled model.
        phi: node damage over the local nodes (n_local or n_owned entries).
        path: PNG file.
        cracks: polylines, each an (n, 2) array of points.
        u, scale: draw on the configuration displaced by scale * u.
        title: text above the map (e.g. the load step).
        size: picture size in pixels.
        cmap: matplotlib colour map name.
        window: the region (x0, y0, x1, y1) to show, such as the PD zone of a large body
            (default: the whole body).
        crack_label: the legend's name of `cracks` (``"crack path"`` for a traced
            :func:`~pdcouple.crackpath.crack_path`, say).
    """
    return _field_map(
        model,
        path,
        phi,
        window=window,
        title=title,
        label=r"damage $\varphi$",
        cmap=cmap,
        clim=(0.0, 1.0),
        size=size,
        U=u,
        scale=scale,
        cracks=cracks or (),
        crack_label=crack_label,
        edges=False,
        squares=True,
    )


def auto_scale(model, u, fraction: float = 0.1) -> float:
    """Magnification making the largest displacement about `fraction` of the body size, to one
    significant digit (a title said "x 999" for one mesh and "x 1e+03" for another; collective)."""
    from mpi4py import MPI

    U = node_values(model, u) if isinstance(u, dfx.Function) else np.asarray(u, dtype=float)
    comm, x = model.comm, model.nodes.x
    umax = comm.allreduce(
        float(np.linalg.norm(U[: model.nodes.n_owned], axis=1).max(initial=0.0)), op=MPI.MAX
    )
    return float(f"{fraction * extent(comm, x) / umax:.1g}") if umax > 0 else 1.0


def plot_deformed(
    model,
    u,
    path: str | os.PathLike,
    scale: float | None = None,
    *,
    title: str | None = None,
    size: Size = (1200, 900),
    cmap: str = "viridis",
    edges: bool | None = None,
    broken: np.ndarray | None = None,
) -> Path:
    """Deformed configuration magnified by `scale`, coloured by |u|, over the undeformed outline.

    Args:
        model: the coupled model.
        u: dolfinx Function on ``model.V`` or (n_local, 2) node displacements.
        path: PNG file.
        scale: magnification; ``None`` makes the largest displacement 10% of the body.
        title: text above the map.
        size: picture size in pixels.
        cmap: colour map of |u|.
        edges: draw element edges (default: when they are large enough to see).
        broken: broken flag of every local bond (``problem.state.broken``): cells with a broken
            bond between two of their own nodes are left out, so that cracks open (drawn, they
            were stretched across the opening).
    """
    scale = auto_scale(model, u) if scale is None else float(scale)
    U = node_values(model, u) if isinstance(u, dfx.Function) else np.asarray(u, dtype=float)
    return _field_map(
        model,
        path,
        np.linalg.norm(U, axis=1),
        title=title or f"deformed configuration (displacements \u00d7 {scale:.3g})",
        label=f"|u| ({model.length_unit})",
        cmap=cmap,
        clim=None,
        size=size,
        U=U,
        scale=scale,
        edges=edges,
        undeformed=True,
        sci=True,
        broken=broken,
    )


def plot_error(
    model,
    values,
    path: str | os.PathLike,
    title: str = "relative error",
    *,
    log: bool = False,
    size: Size = (1200, 900),
    cmap: str = "viridis",
    label: str | None = None,
) -> Path:
    """A node field such as the relative error of a patch test, with its colour bar.

    Args:
        model: the coupled model.
        values: node values over the local nodes.
        path: PNG file.
        title: text above the map.
        log: colour by log10(|value|) (values below 1e-300 clipped).
        size: picture size in pixels.
        cmap: colour map.
        label: colour bar label (default "relative error" or its log10).
    """
    v = np.asarray(values, dtype=float)
    if log:
        v = np.log10(np.maximum(np.abs(v), 1e-300))
    label = label or (r"$\log_{10}$ relative error" if log else "relative error")
    return _field_map(
        model,
        path,
        v,
        title=title,
        label=label,
        cmap=cmap,
        clim=None,
        size=size,
        sci=not log,
    )


# --- curves ---------------------------------------------------------------------------
MARK_COLOUR = "#7f7f7f"  # plot_curves' vertical marks
_STYLES = {
    "line": {"linestyle": "-", "marker": None},
    "markers": {"linestyle": "none", "marker": "o"},
    "line+markers": {"linestyle": "-", "marker": "o"},
    "dashed": {"linestyle": "--", "marker": None},
    "dotted": {"linestyle": ":", "marker": None},
}


def plot_curves(
    path: str | os.PathLike,
    curves: Sequence[Mapping],
    xlabel: str,
    ylabel: str,
    *,
    title: str | None = None,
    comm=None,
    size: Size = (1000, 700),
    csv: bool = True,
    yscale: str = "linear",
    marks: Sequence[tuple[float, str]] = (),
) -> Path:
    """x-y curves with matplotlib as PNG, and their data as CSV beside it (``<name>_data.csv``).

    Args:
        path: PNG file.
        curves: dicts with ``label``, ``x``, ``y`` and optionally ``style``
            (``line``, ``markers``, ``line+markers``, ``dashed``, ``dotted``) and
            ``color``; e.g. the computed curve as a line, thesis points as markers.
        xlabel, ylabel: axis labels with units.
        title: text above the plot.
        comm: communicator; only its rank 0 draws (``None``: the calling process).
        size: picture size in pixels.
        csv: also write the CSV (columns ``<label>: <xlabel>``, ``<label>: <ylabel>``); named
            ``curve_data.csv`` for ``curve.png``, so that it never replaces a run's ``curve.csv``.
        yscale: ``"linear"`` or ``"log"`` (values spanning decades: the out-of-balance forces).
        marks: ``(x, label)`` pairs drawn as labelled vertical dashed lines (where the crack
            reached the PD-FEM interface, say: :func:`pdcouple.runner.interface_marks`).
    """
    size = check_size(size)
    if yscale not in ("linear", "log"):
        raise PdcoupleError(f"yscale = {yscale!r} must be 'linear' or 'log'")
    path = Path(path)
    curves = [_curve(k, c) for k, c in enumerate(curves)]

    def work():
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(size[0] / DPI, size[1] / DPI), dpi=DPI, layout="constrained")
        try:
            for c in curves:
                style = dict(_STYLES[c["style"]])
                if style["marker"]:
                    style.update(markersize=6, markerfacecolor="none", markeredgewidth=1.4)
                ax.plot(c["x"], c["y"], label=c["label"], color=c["color"], linewidth=1.8, **style)
            for x, label in marks:
                ax.axvline(float(x), color=MARK_COLOUR, linestyle="--", linewidth=1.4, label=label)
            ax.set_xlabel(xlabel, fontsize=13)
            ax.set_ylabel(ylabel, fontsize=13)
            ax.tick_params(labelsize=11)
            if title:
                ax.set_title(title, fontsize=14)
            ax.grid(True, color="#dddddd", linewidth=0.8)
            ax.set_yscale(yscale)
            ax.ticklabel_format(
                axis="x" if yscale == "log" else "both", style="sci", scilimits=(-3, 4), useMathText=True
            )
            ax.legend(frameon=False, fontsize=12)
            atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=DPI, format="png"))
        finally:
            plt.close(fig)

    run_on_root(comm, work, f"cannot draw {path}")
    if csv:
        columns = {}
        for c in curves:
            columns[f"{c['label']}: {xlabel}"] = c["x"]
            columns[f"{c['label']}: {ylabel}"] = c["y"]
        write_csv(path.with_name(f"{path.stem}_data.csv"), columns, comm)
    return path


def _curve(k: int, c: Mapping) -> dict:
    x, y = np.asarray(c["x"], dtype=float).ravel(), np.asarray(c["y"], dtype=float).ravel()
    if len(x) != len(y):
        raise ValueError(f"curve {k} ({c.get('label', '')!r}): x has {len(x)} values, y has {len(y)}")
    style = c.get("style", "line")
    if style not in _STYLES:
        raise ValueError(f"curve {k}: style {style!r} is not one of {', '.join(_STYLES)}")
    return {
        "label": str(c.get("label", f"curve {k}")),
        "x": x,
        "y": y,
        "style": style,
        "color": c.get("color"),
    }
