"""Pictures of models and results: PNG files drawn off screen on rank 0.

Every function here is collective (call it on every rank): the data are
gathered on rank 0 (:mod:`pdcouple.io`), drawn there and the path is returned
on every rank; a failure while drawing is raised on every rank. Files are
written atomically.

Meshes are rendered by pyvista (VTK, off screen) into an image whose pixels
map exactly onto matplotlib axes in metres; matplotlib adds the titles, axes,
colour bars and legends (it has the fonts and the Greek letters).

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

import contextlib
import os
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import _dolfinx as dfx
from .io import (
    FEM,
    HYBRID,
    PD_CELL,
    MeshData,
    _on_root,
    atomic_write,
    gather_bonds,
    gather_mesh,
    gather_nodes,
    node_values,
    write_csv,
)

Size = tuple[int, int]
View = tuple[float, float, float, float]  # x0, x1, y0, y1

FEM_COLOUR = "#d4d4d4"
HYBRID_COLOUR = "#f4a259"
PD_CELL_COLOUR = "#e3eefa"
EDGE_COLOUR = "#7a7a7a"
PD_NODE_COLOUR = "#1f4e9c"
BOND_COLOUR = "#3b8bd0"
HYBRID_BOND_COLOUR = "#d62728"
CHOSEN_COLOUR = "#ffd000"
OUTLINE_COLOUR = "#202020"
CRACK_COLOUR = "#000000"
HORIZON_COLOUR = "#404040"
DPI = 100


# --- VTK off screen -------------------------------------------------------------------
@contextlib.contextmanager
def vtk_loading():
    """Load VTK libraries bound to their own C++ symbols while in this context.

    dolfinx 0.5 loads its libraries with RTLD_GLOBAL, and VTK wheels loaded
    after it then pick up dolfinx's instances of C++ templates (std::regex),
    built for another string ABI: rendering a scalar field aborts with
    std::bad_alloc. RTLD_DEEPBIND makes every VTK library loaded in this
    context prefer its own symbols (pyvista loads them lazily, so all drawing
    happens inside). Not needed where VTK is imported before dolfinx.
    """
    flags = sys.getdlopenflags()
    sys.setdlopenflags(flags | getattr(os, "RTLD_DEEPBIND", 0))
    try:
        yield
    finally:
        sys.setdlopenflags(flags)


def _pyvista():
    import pyvista as pv

    pv.OFF_SCREEN = True
    try:  # VTK warns about the missing X server: harmless off screen
        from vtkmodules.vtkCommonCore import vtkLogger

        vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_ERROR)
    except (ImportError, AttributeError):
        pass
    return pv


def _scene(pv, size: Size, view: View, draw: Callable) -> np.ndarray:
    """Render `draw(plotter)` with a parallel camera showing exactly `view`; RGB image."""
    w, h = size
    p = pv.Plotter(off_screen=True, window_size=[w, h])
    try:
        p.set_background("white")
        draw(p)
        x0, x1, y0, y1 = view
        cx, cy, span = 0.5 * (x0 + x1), 0.5 * (y0 + y1), max(x1 - x0, y1 - y0)
        p.camera_position = [(cx, cy, 10.0 * span), (cx, cy, 0.0), (0.0, 1.0, 0.0)]
        p.enable_parallel_projection()
        p.camera.parallel_scale = 0.5 * (y1 - y0)
        p.camera.clipping_range = (5.0 * span, 15.0 * span)
        with contextlib.suppress(Exception):
            p.enable_anti_aliasing("msaa")
        return np.asarray(p.screenshot(return_img=True))
    finally:
        p.close()


def _check_size(size) -> Size:
    w, h = (int(v) for v in size)
    if w < 200 or h < 150:
        raise ValueError(f"picture size {size!r} must be at least 200 x 150 pixels")
    return w, h


# --- figure layout --------------------------------------------------------------------
@dataclass
class Panel:
    """One map in a figure: a VTK scene shown in axes in metres."""

    title: str
    bounds: View  # the region that must be visible
    draw: Callable  # draw(plotter, pv, view, px_per_m)
    margin: float = 0.04
    box: tuple[int, int, int, int] = (0, 0, 0, 0)  # left, bottom, width, height (pixels)
    view: View = (0.0, 1.0, 0.0, 1.0)
    extra: list = field(default_factory=list)  # matplotlib callables ax -> None


def _fit_view(bounds: View, w: int, h: int, margin: float) -> View:
    """`bounds` grown by `margin` and to the aspect ratio w / h."""
    x0, x1, y0, y1 = bounds
    W, H = max(x1 - x0, 1e-300), max(y1 - y0, 1e-300)
    W, H = W * (1 + 2 * margin), H * (1 + 2 * margin)
    if W / H < w / h:
        W = H * w / h
    else:
        H = W * h / w
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    return cx - W / 2, cx + W / 2, cy - H / 2, cy + H / 2


def _font_px(size: Size) -> float:
    """Base font size in pixels for a picture size."""
    return float(np.clip(min(size[0] / 1.4, size[1]) / 48.0, 12.0, 20.0))


def _pt(font_px: float, scale: float = 1.0) -> float:
    return scale * font_px * 72.0 / DPI


def _layout(size: Size, panels: Sequence[Panel], colorbar: bool, legend_px: float, font: float):
    """Pixel boxes (left, bottom, width, height) of the panels' axes."""
    W, H = size
    lines = max(p.title.count("\n") + 1 for p in panels)
    left, right = int(5.2 * font), int((7.5 if colorbar else 1.2) * font)
    top = int((1.6 * lines + 1.6) * font)
    bottom = int(3.6 * font + legend_px + (0.6 * font if legend_px else 0.0))
    n = len(panels)
    gap = int(6.0 * font) if n > 1 else 0
    w = (W - left - right - gap * (n - 1)) // n
    return [(left + k * (w + gap), bottom, w, H - top - bottom) for k in range(n)]


def _wrap(text: str, width_px: float, font_px: float) -> str:
    """Wrap each line of a title to the panel width (about 0.55 font sizes per character)."""
    import textwrap

    chars = max(12, int(width_px / (0.55 * font_px)))
    return "\n".join(textwrap.fill(line, chars) for line in text.splitlines())


def _unit(extent: float) -> tuple[float, str]:
    """Length unit that puts the extent between 1 and 1000."""
    if extent >= 1.0:
        return 1.0, "m"
    if extent >= 1e-3:
        return 1e-3, "mm"
    return 1e-6, "\u00b5m"


def _add_legend(fig, size: Size, handles: Sequence, font: float) -> float:
    """Legend centred under the axes, as many columns as fit; returns its height in pixels."""
    if not handles:
        return 0.0
    for ncol in range(min(4, len(handles)), 0, -1):
        leg = fig.legend(
            handles=list(handles),
            loc="lower center",
            ncol=ncol,
            frameon=False,
            fontsize=_pt(font, 0.95),
            bbox_to_anchor=(0.5, 0.25 * font / size[1]),
            columnspacing=1.6,
            handlelength=2.2,
        )
        fig.canvas.draw()
        box = leg.get_window_extent()
        if box.width <= 0.96 * size[0] or ncol == 1:
            return float(box.height)
        leg.remove()
    return 0.0


def _compose(
    path: Path,
    size: Size,
    panels: Sequence[Panel],
    *,
    colorbar: dict | None = None,
    legend: Sequence = (),
) -> None:
    """Render the panels and lay them out with matplotlib; save the PNG atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pv = _pyvista()
    font = _font_px(size)
    fig = plt.figure(figsize=(size[0] / DPI, size[1] / DPI), dpi=DPI)
    try:
        legend_px = _add_legend(fig, size, legend, font)
        boxes = _layout(size, panels, colorbar is not None, legend_px, font)
        for panel, box in zip(panels, boxes, strict=True):
            panel.title = _wrap(panel.title, box[2], _pt(font, 1.1) * DPI / 72)
        boxes = _layout(size, panels, colorbar is not None, legend_px, font)
        extent = max(max(p.bounds[1] - p.bounds[0], p.bounds[3] - p.bounds[2]) for p in panels)
        unit = _unit(extent)
        for panel, box in zip(panels, boxes, strict=True):
            panel.box = box
            panel.view = _fit_view(panel.bounds, box[2], box[3], panel.margin)
        for panel, box in zip(panels, boxes, strict=True):
            px = box[3] / (panel.view[3] - panel.view[2])
            image = _scene(pv, box[2:], panel.view, lambda p, pn=panel, s=px: pn.draw(p, pv, pn.view, s))
            fig.figimage(image, xo=box[0], yo=box[1], origin="upper", zorder=-10)
            ax = fig.add_axes(
                [box[0] / size[0], box[1] / size[1], box[2] / size[0], box[3] / size[1]], facecolor="none"
            )
            ax.set_xlim(panel.view[:2])
            ax.set_ylim(panel.view[2:])
            ax.set_title(panel.title, fontsize=_pt(font, 1.1))
            _axes_style(ax, font, unit)
            for extra in panel.extra:
                extra(ax)
        if colorbar is not None:
            _colorbar(fig, size, boxes[-1], colorbar, font)
        atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=DPI, format="png"))
    finally:
        plt.close(fig)


def _axes_style(ax, font: float, unit: tuple[float, str]) -> None:
    from matplotlib.ticker import FuncFormatter, MaxNLocator

    factor, name = unit
    ax.set_xlabel(f"x ({name})", fontsize=_pt(font))
    ax.set_ylabel(f"y ({name})", fontsize=_pt(font))
    ax.tick_params(labelsize=_pt(font, 0.9))
    for axis in (ax.xaxis, ax.yaxis):
        axis.set_major_locator(MaxNLocator(nbins="auto", steps=[1, 2, 2.5, 5, 10]))
        axis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v / factor:.6g}"))


def _colorbar(fig, size: Size, box, spec: dict, font: float) -> None:
    import matplotlib as mpl

    left = (box[0] + box[2] + 1.2 * font) / size[0]
    cax = fig.add_axes([left, box[1] / size[1], 1.2 * font / size[0], box[3] / size[1]])
    norm = mpl.colors.Normalize(*spec["clim"])
    bar = fig.colorbar(mpl.cm.ScalarMappable(norm=norm, cmap=spec["cmap"]), cax=cax)
    bar.set_label(spec["label"], fontsize=_pt(font))
    bar.ax.tick_params(labelsize=_pt(font, 0.9))
    if spec.get("sci"):
        bar.formatter.set_powerlimits((-2, 3))
        bar.formatter.set_useMathText(True)
        bar.ax.yaxis.get_offset_text().set_fontsize(_pt(font, 0.9))
        bar.update_ticks()


def _handles(entries: Sequence[tuple[str, str, str]]) -> list:
    """Legend entries (kind, colour, label); kind: patch, line, thick, point."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    out = []
    for kind, colour, label in entries:
        if kind == "patch":
            out.append(Patch(facecolor=colour, edgecolor=EDGE_COLOUR, label=label))
        elif kind == "point":
            out.append(Line2D([], [], color=colour, marker="o", linestyle="none", markersize=8, label=label))
        else:
            out.append(Line2D([], [], color=colour, linewidth=3.5 if kind == "thick" else 2.0, label=label))
    return out


def _draw(comm, path, size: Size, build: Callable) -> Path:
    """Run `build()` -> (panels, options) on rank 0 and compose the PNG there."""
    path = Path(path)

    def work():
        with vtk_loading():
            panels, options = build()
            _compose(path, size, panels, **options)

    _on_root(comm, work, f"cannot draw {path}")
    return path


# --- VTK geometry ---------------------------------------------------------------------
def vtk_grid(pv, mesh: MeshData, U: np.ndarray | None = None, scale: float = 0.0):
    """pyvista UnstructuredGrid of the gathered mesh (optionally displaced by scale * U)."""
    x = np.zeros((mesh.n_nodes, 3))
    x[:, :2] = mesh.x if U is None else mesh.x + scale * U
    if mesh.cell_type == "quadrilateral":  # dolfinx: tensor-product order; VTK: counter-clockwise
        conn, vtk_type = mesh.cells[:, [0, 1, 3, 2]], pv.CellType.QUAD
    else:
        conn, vtk_type = mesh.cells, pv.CellType.TRIANGLE
    k = conn.shape[1]
    cells = np.column_stack([np.full(len(conn), k), conn]).ravel()
    return pv.UnstructuredGrid(cells, np.full(len(conn), vtk_type, dtype=np.uint8), x)


def _outline(grid, cells=None):
    part = grid if cells is None else grid.extract_cells(cells)
    return part.extract_feature_edges(
        boundary_edges=True, feature_edges=False, manifold_edges=False, non_manifold_edges=False
    )


def _points(pv, x: np.ndarray):
    return pv.PolyData(np.column_stack([x, np.zeros(len(x))]))


def _segments(pv, a: np.ndarray, b: np.ndarray):
    seg = np.zeros((2 * len(b), 3))
    seg[0::2, :2], seg[1::2, :2] = a, b
    return pv.line_segments_from_points(seg)


def _bounds(x: np.ndarray) -> View:
    lo, hi = x.min(axis=0), x.max(axis=0)
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def _cell_px(mesh: MeshData, px_per_m: float, cells: np.ndarray | None = None) -> float:
    """Typical element size in pixels (from the mean element area)."""
    x = mesh.x[mesh.cells if cells is None else mesh.cells[cells]]
    d1, d2 = x[:, 1] - x[:, 0], x[:, -1] - x[:, 0]
    area = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])
    return float(np.sqrt(np.mean(area)) * px_per_m) if len(area) else 0.0


def _point_size(px_per_dx: float, lo: float, hi: float) -> float:
    return float(np.clip(0.38 * px_per_dx, lo, hi))


def _polylines(cracks) -> list[np.ndarray]:
    out = []
    for k, pts in enumerate(cracks or ()):
        a = np.asarray(pts, dtype=float)
        if a.ndim != 2 or a.shape[1] != 2 or len(a) < 2:
            raise ValueError(f"crack {k} must be an (n >= 2, 2) array of points; got shape {a.shape}")
        out.append(a)
    return out


# --- the model ------------------------------------------------------------------------
def plot_model(
    model,
    path: str | os.PathLike,
    node: Sequence[float] | None = None,
    *,
    size: Size = (1800, 800),
    title: str | None = None,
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
    """
    size = _check_size(size)
    mesh, bonds, summary = gather_mesh(model), gather_bonds(model), model.summary()

    def build():
        has_pd = bool(mesh.is_pd.any())
        overview = Panel(title or _model_title(summary), _bounds(mesh.x), _overview_drawer(mesh))
        entries = [("patch", FEM_COLOUR, "FEM element")] if (mesh.kind == FEM).any() else []
        if (mesh.kind == HYBRID).any():
            entries.append(("patch", HYBRID_COLOUR, "hybrid element (FEM touching PD nodes)"))
        if not has_pd:
            return [overview], {"legend": _handles(entries)}
        entries += [("patch", PD_CELL_COLOUR, "PD zone"), ("point", PD_NODE_COLOUR, "PD node")]
        n = _choose_node(mesh, bonds, node)
        zoom = _zoom_box(mesh, n)
        own = bonds.i == n
        hybrid = int((~mesh.is_pd[bonds.j[own]]).sum())
        family = Panel(
            f"family of PD node {n} at ({mesh.x[n, 0]:.4g}, {mesh.x[n, 1]:.4g}) m: "
            f"{int(own.sum())} bonds, {hybrid} hybrid",
            zoom,
            _family_drawer(mesh, bonds, n),
            margin=0.0,
        )
        overview.extra.append(lambda ax: _zoom_frame(ax, family.view))
        entries.append(("line", BOND_COLOUR, "PD-PD bond"))
        if hybrid:
            entries.append(("thick", HYBRID_BOND_COLOUR, "hybrid bond (PD-FEM)"))
        entries.append(("line", HORIZON_COLOUR, "horizon"))
        return [overview, family], {"legend": _handles(entries)}

    return _draw(model.comm, path, size, build)


def _model_title(s: Mapping) -> str:
    text = (
        f"{s['n_nodes']} nodes ({s['n_pd_nodes']} PD), {s['n_cells']} {s['cell_type']}s, {s['n_bonds']} bonds"
    )
    if s["dx"]:
        text += f"\ndx = {s['dx']:.3g} m, horizon $\\delta$ = {s['horizon'] / s['dx']:.3g} dx"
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
    x0, x1, y0, y1 = _bounds(mesh.x)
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
        h = _cell_px(mesh, px, np.flatnonzero(mesh.kind != PD_CELL))
        _draw_cells(p, grid, mesh, edge_width=0.7 if h > 6 else 0.0)
        p.add_mesh(_outline(grid), color=OUTLINE_COLOUR, line_width=1.5)
        if mesh.is_pd.any():
            size = _point_size(mesh.dx * px, lo=1.0, hi=7.0)
            p.add_mesh(
                _points(pv, mesh.x[mesh.is_pd]),
                color=PD_NODE_COLOUR,
                point_size=size,
                render_points_as_spheres=size >= 4,
            )

    return draw


def _family_drawer(mesh: MeshData, bonds, n: int) -> Callable:
    def draw(p, pv, view, px):
        grid = vtk_grid(pv, mesh)
        _draw_cells(p, grid, mesh, edge_width=1.0)
        p.add_mesh(_outline(grid), color=OUTLINE_COLOUR, line_width=2.5)
        own = bonds.i == n
        j = bonds.j[own]
        hybrid = ~mesh.is_pd[j]
        size = _point_size(mesh.dx * px, lo=3.0, hi=11.0)
        pd = mesh.is_pd & _in_view(mesh.x, view)
        if pd.any():
            p.add_mesh(
                _points(pv, mesh.x[pd]), color=PD_NODE_COLOUR, point_size=size, render_points_as_spheres=True
            )
        if np.any(~hybrid):
            p.add_mesh(_segments(pv, mesh.x[n], mesh.x[j[~hybrid]]), color=BOND_COLOUR, line_width=1.8)
        if np.any(hybrid):
            p.add_mesh(_segments(pv, mesh.x[n], mesh.x[j[hybrid]]), color=HYBRID_BOND_COLOUR, line_width=3.0)
            p.add_mesh(
                _points(pv, mesh.x[j[hybrid]]),
                color=HYBRID_BOND_COLOUR,
                point_size=size,
                render_points_as_spheres=True,
            )
        circle = pv.Circle(radius=mesh.horizon, resolution=240).translate(
            (mesh.x[n, 0], mesh.x[n, 1], 0.0), inplace=False
        )
        p.add_mesh(_outline(circle), color=HORIZON_COLOUR, line_width=1.5)
        p.add_mesh(
            _points(pv, mesh.x[[n]]),
            color=CHOSEN_COLOUR,
            point_size=2.0 * size,
            render_points_as_spheres=True,
        )

    return draw


def _in_view(x: np.ndarray, v: View) -> np.ndarray:
    return (x[:, 0] >= v[0]) & (x[:, 0] <= v[1]) & (x[:, 1] >= v[2]) & (x[:, 1] <= v[3])


# --- node fields on the mesh ----------------------------------------------------------
def _node_array(model, values):
    if isinstance(values, dfx.Function):
        values = node_values(model, values)
    return gather_nodes(model, values)


def boundary_edges(mesh: MeshData, cells: np.ndarray | None = None) -> np.ndarray:
    """(m, 2) node pairs of the edges that belong to one cell only of `cells` (default all)."""
    c = mesh.cells if cells is None else mesh.cells[cells]
    if mesh.cell_type == "quadrilateral":
        pairs = [(0, 1), (1, 3), (3, 2), (2, 0)]
    else:
        pairs = [(0, 1), (1, 2), (2, 0)]
    e = np.sort(np.concatenate([c[:, list(q)] for q in pairs]), axis=1)
    e, count = np.unique(e, axis=0, return_counts=True)
    return e[count == 1]


def chain_edges(edges: np.ndarray) -> list[np.ndarray]:
    """Join edges (node pairs) into polylines of nodes (closed loops end at their start).

    Dashed lines need whole polylines: a dash pattern restarts on every segment.
    """
    remaining = {tuple(e) for e in np.asarray(edges).tolist()}
    neighbours: dict[int, list[int]] = {}
    for a, b in remaining:
        neighbours.setdefault(a, []).append(b)
        neighbours.setdefault(b, []).append(a)
    lines = []
    while remaining:
        a, b = remaining.pop()
        line = [a, b]
        for forward in (True, False):
            while True:
                end = line[-1] if forward else line[0]
                nxt = next(
                    (n for n in neighbours[end] if (end, n) in remaining or (n, end) in remaining), None
                )
                if nxt is None:
                    break
                remaining.discard((end, nxt))
                remaining.discard((nxt, end))
                if forward:
                    line.append(nxt)
                else:
                    line.insert(0, nxt)
        lines.append(np.array(line))
    return lines


def _lines(x: np.ndarray, edges: np.ndarray, **style) -> Callable:
    """matplotlib overlay drawing the edges x[edges], joined into polylines."""
    paths = [x[line] for line in chain_edges(edges)]

    def draw(ax):
        from matplotlib.collections import LineCollection

        ax.add_collection(LineCollection(paths, capstyle="butt", joinstyle="miter", **style))

    return draw


def _crack_overlay(line: np.ndarray) -> Callable:
    def draw(ax):
        import matplotlib.patheffects as pe

        ax.plot(
            line[:, 0],
            line[:, 1],
            color=CRACK_COLOUR,
            linewidth=3.0,
            solid_capstyle="butt",
            path_effects=[pe.Stroke(linewidth=5.0, foreground="white"), pe.Normal()],
        )

    return draw


def _zone_overlays(mesh: MeshData, x: np.ndarray) -> list[Callable]:
    """Body outline, and the PD zone boundary dashed black on white (visible on any colour)."""
    out = [_lines(x, boundary_edges(mesh), colors=OUTLINE_COLOUR, linewidths=1.4)]
    if mesh.is_pd.any() and not mesh.is_pd.all():
        zone = boundary_edges(mesh, np.flatnonzero(mesh.kind == PD_CELL))
        out.append(_lines(x, zone, colors="white", linewidths=1.6))
        out.append(_lines(x, zone, colors="black", linewidths=1.2, linestyles=(0, (4, 3))))
    return out


def _zone_entries(mesh: MeshData) -> list:
    from matplotlib.lines import Line2D

    if mesh.is_pd.any() and not mesh.is_pd.all():
        return [Line2D([], [], color="black", linewidth=1.2, linestyle=(0, (4, 3)), label="PD zone boundary")]
    return []


def _node_squares(pv, mesh: MeshData, x: np.ndarray, values: np.ndarray, nodes: np.ndarray):
    """One square of side dx around each node in `nodes` (its PD volume), with cell values."""
    h = 0.5 * mesh.dx
    corners = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    pts = np.zeros((4 * len(nodes), 3))
    pts[:, :2] = (x[nodes][:, None, :] + corners[None]).reshape(-1, 2)
    faces = np.column_stack([np.full(len(nodes), 4), np.arange(4 * len(nodes)).reshape(-1, 4)]).ravel()
    sq = pv.PolyData(pts, faces=faces)
    sq.cell_data["values"] = values[nodes]
    return sq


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
    edges: bool | None = None,
    undeformed: bool = False,
    sci: bool = False,
    squares: bool = False,
) -> Path:
    size = _check_size(size)
    cracks = _polylines(cracks)
    mesh = gather_mesh(model)
    v = _node_array(model, values)
    U_all = None if U is None else _node_array(model, U)

    def build():
        x = mesh.x if U_all is None else mesh.x + scale * U_all
        lo, hi = (float(np.nanmin(v)), float(np.nanmax(v))) if clim is None else clim
        if hi <= lo:
            lo, hi = lo - 0.5 * max(abs(lo), 1e-300), hi + 0.5 * max(abs(hi), 1e-300)
        bounds = _bounds(np.vstack([x, mesh.x]) if undeformed else x)

        def draw(p, pv, view, px):
            grid = vtk_grid(pv, mesh, U_all, scale)
            grid.point_data["values"] = v
            show = _cell_px(mesh, px) > 9 if edges is None else edges
            style = dict(
                cmap=cmap,
                clim=(lo, hi),
                lighting=False,
                show_scalar_bar=False,
                show_edges=show,
                edge_color="#000000",
                edge_opacity=0.3,
                line_width=0.6,
            )
            if squares and mesh.is_pd.any():
                p.add_mesh(
                    grid,
                    color=_cmap_colour(cmap, lo, hi, 0.0),
                    **{
                        k: style[k]
                        for k in ("lighting", "show_edges", "edge_color", "edge_opacity", "line_width")
                    },
                )
                sq = _node_squares(pv, mesh, x, v, np.flatnonzero(mesh.is_pd))
                p.add_mesh(
                    sq.translate((0, 0, 1e-4 * (view[1] - view[0])), inplace=False),
                    scalars="values",
                    **{**style, "show_edges": False},
                )
            else:
                p.add_mesh(grid, scalars="values", interpolate_before_map=True, **style)

        panel = Panel(title, bounds, draw)
        entries = []
        if undeformed:
            panel.extra.append(
                _lines(mesh.x, boundary_edges(mesh), colors="#7a7a7a", linewidths=1.2, linestyles=(0, (5, 3)))
            )
            from matplotlib.lines import Line2D

            entries.append(
                Line2D(
                    [], [], color="#7a7a7a", linewidth=1.2, linestyle=(0, (5, 3)), label="undeformed outline"
                )
            )
        panel.extra += _zone_overlays(mesh, x)
        entries += _zone_entries(mesh)
        for line in cracks:
            panel.extra.append(
                _crack_overlay(line if U_all is None else line + scale * _at(mesh.x, U_all, line))
            )
        if cracks:
            entries += _handles([("thick", CRACK_COLOUR, "initial crack")])
        options = {
            "colorbar": {"cmap": cmap, "clim": (lo, hi), "label": label, "sci": sci},
            "legend": entries,
        }
        return [panel], options

    return _draw(model.comm, path, size, build)


def _at(x: np.ndarray, values: np.ndarray, points: np.ndarray, k: int = 4) -> np.ndarray:
    """Node values at points by inverse-distance weighting of the k nearest nodes."""
    from scipy.spatial import cKDTree

    d, idx = cKDTree(x).query(points, k=min(k, len(x)))
    d, idx = d.reshape(len(points), -1), idx.reshape(len(points), -1)
    w = 1.0 / np.maximum(d, 1e-12 * max(float(d.max()), 1e-300))
    return np.einsum("pk,pk...->p...", w, values[idx]) / w.sum(axis=1).reshape(
        (-1,) + (1,) * (values.ndim - 1)
    )


def _cmap_colour(cmap: str, lo: float, hi: float, value: float):
    import matplotlib as mpl

    return mpl.colormaps[cmap]((value - lo) / (hi - lo))[:3]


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
    """
    return _field_map(
        model,
        path,
        phi,
        title=title,
        label=r"damage $\varphi$",
        cmap=cmap,
        clim=(0.0, 1.0),
        size=size,
        U=u,
        scale=scale,
        cracks=cracks or (),
        edges=False,
        squares=True,
    )


def auto_scale(model, u, fraction: float = 0.1) -> float:
    """Magnification making the largest displacement `fraction` of the body size (collective)."""
    from mpi4py import MPI

    U = node_values(model, u) if isinstance(u, dfx.Function) else np.asarray(u, dtype=float)
    comm, x = model.comm, model.nodes.x
    umax = comm.allreduce(
        float(np.linalg.norm(U[: model.nodes.n_owned], axis=1).max(initial=0.0)), op=MPI.MAX
    )
    extent = max(
        comm.allreduce(float(x[:, k].max(initial=-np.inf)), op=MPI.MAX)
        - comm.allreduce(float(x[:, k].min(initial=np.inf)), op=MPI.MIN)
        for k in range(2)
    )
    return fraction * extent / umax if umax > 0 else 1.0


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
    """
    scale = auto_scale(model, u) if scale is None else float(scale)
    U = node_values(model, u) if isinstance(u, dfx.Function) else np.asarray(u, dtype=float)
    return _field_map(
        model,
        path,
        np.linalg.norm(U, axis=1),
        title=title or f"deformed configuration (displacements \u00d7 {scale:.3g})",
        label="|u| (m)",
        cmap=cmap,
        clim=None,
        size=size,
        U=U,
        scale=scale,
        edges=edges,
        undeformed=True,
        sci=True,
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
) -> Path:
    """x-y curves with matplotlib as PNG, and their data as CSV beside it (same name, .csv).

    Args:
        path: PNG file.
        curves: dicts with ``label``, ``x``, ``y`` and optionally ``style``
            (``line``, ``markers``, ``line+markers``, ``dashed``, ``dotted``) and
            ``color``; e.g. the computed curve as a line, thesis points as markers.
        xlabel, ylabel: axis labels with units.
        title: text above the plot.
        comm: communicator; only its rank 0 draws (``None``: the calling process).
        size: picture size in pixels.
        csv: also write the CSV (columns ``<label>: <xlabel>``, ``<label>: <ylabel>``).
    """
    size = _check_size(size)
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
            ax.set_xlabel(xlabel, fontsize=13)
            ax.set_ylabel(ylabel, fontsize=13)
            ax.tick_params(labelsize=11)
            if title:
                ax.set_title(title, fontsize=14)
            ax.grid(True, color="#dddddd", linewidth=0.8)
            ax.ticklabel_format(axis="both", style="sci", scilimits=(-3, 4), useMathText=True)
            ax.legend(frameon=False, fontsize=12)
            atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=DPI, format="png"))
        finally:
            plt.close(fig)

    _on_root(comm, work, f"cannot draw {path}")
    if csv:
        columns = {}
        for c in curves:
            columns[f"{c['label']}: {xlabel}"] = c["x"]
            columns[f"{c['label']}: {ylabel}"] = c["y"]
        write_csv(path.with_suffix(".csv"), columns, comm)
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
