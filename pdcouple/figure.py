"""Drawing machinery for :mod:`pdcouple.plot`: VTK off screen, panels in matplotlib axes.

A picture is a list of :class:`Panel` objects. Each panel's mesh scene is
rendered by pyvista (VTK, off screen) into an image whose pixels map exactly
onto matplotlib axes in metres (parallel camera, the view grown to the axes'
aspect ratio); matplotlib then adds titles, axes in mm or um, colour bars,
legends and line overlays (dashed lines, cracks), which VTK draws poorly or
not at all (VTK's text has no Greek letters). Everything here runs on rank 0.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .geometry import LENGTH_UNITS
from .io import PD_CELL, MeshData, atomic_write, run_on_root

Size = tuple[int, int]
View = tuple[float, float, float, float]  # x0, x1, y0, y1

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
DPI = 100  # matplotlib figures: size in pixels / DPI inches, saved at DPI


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


def _import_pyvista():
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


def check_size(size) -> Size:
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


def _unit(extent: float, base: str = "m") -> tuple[float, str]:
    """Length unit that puts the extent between 1 and 1000: (its size in `base` units, its name)."""
    metres = extent * LENGTH_UNITS[base]
    shown = next((u for u in (("m", 1.0), ("mm", 1e-3)) if metres >= u[1]), ("\u00b5m", 1e-6))
    return shown[1] / LENGTH_UNITS[base], shown[0]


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
    length_unit: str = "m",
) -> None:
    """Render the panels and lay them out with matplotlib; save the PNG atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pv = _import_pyvista()
    font = _font_px(size)
    fig = plt.figure(figsize=(size[0] / DPI, size[1] / DPI), dpi=DPI)
    try:
        legend_px = _add_legend(fig, size, legend, font)
        boxes = _layout(size, panels, colorbar is not None, legend_px, font)
        for panel, box in zip(panels, boxes, strict=True):
            panel.title = _wrap(panel.title, box[2], _pt(font, 1.1) * DPI / 72)
        boxes = _layout(size, panels, colorbar is not None, legend_px, font)
        extent = max(max(p.bounds[1] - p.bounds[0], p.bounds[3] - p.bounds[2]) for p in panels)
        unit = _unit(extent, length_unit)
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


def handles(entries: Sequence[tuple[str, str, str]]) -> list:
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


def draw_on_root(comm, path, size: Size, build: Callable, length_unit: str = "m") -> Path:
    """Run `build()` -> (panels, options) on rank 0 and compose the PNG there (axes in units
    chosen from `length_unit`, the coordinates' own)."""
    path = Path(path)

    def work():
        with vtk_loading():
            panels, options = build()
            _compose(path, size, panels, length_unit=length_unit, **options)

    run_on_root(comm, work, f"cannot draw {path}")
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


def outline_of(grid, cells=None):
    part = grid if cells is None else grid.extract_cells(cells)
    return part.extract_feature_edges(
        boundary_edges=True, feature_edges=False, manifold_edges=False, non_manifold_edges=False
    )


def point_cloud(pv, x: np.ndarray):
    return pv.PolyData(np.column_stack([x, np.zeros(len(x))]))


def segment_lines(pv, a: np.ndarray, b: np.ndarray):
    seg = np.zeros((2 * len(b), 3))
    seg[0::2, :2], seg[1::2, :2] = a, b
    return pv.line_segments_from_points(seg)


def box_of(x: np.ndarray) -> View:
    lo, hi = x.min(axis=0), x.max(axis=0)
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def cell_px(mesh: MeshData, px_per_m: float, cells: np.ndarray | None = None) -> float:
    """Typical element size in pixels (from the mean element area)."""
    x = mesh.x[mesh.cells if cells is None else mesh.cells[cells]]
    d1, d2 = x[:, 1] - x[:, 0], x[:, -1] - x[:, 0]
    area = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])
    return float(np.sqrt(np.mean(area)) * px_per_m) if len(area) else 0.0


def point_size(px_per_dx: float, lo: float, hi: float) -> float:
    return float(np.clip(0.38 * px_per_dx, lo, hi))


def polylines(cracks) -> list[np.ndarray]:
    """The polylines to draw: (n, 2) arrays; a path of one point (``crack_path``'s result where no
    crack grew from `start`) draws nothing (it raised a ValueError, fresh user)."""
    from .errors import PdcoupleError

    out = []
    for k, pts in enumerate(cracks or ()):
        try:
            a = np.asarray(pts, dtype=float)
        except (TypeError, ValueError) as err:
            raise PdcoupleError(f"crack {k} is not a list of (x, y) points: {err}") from None
        if a.ndim != 2 or a.shape[1] != 2:
            raise PdcoupleError(f"crack {k} must be an (n, 2) array of points; got shape {a.shape}")
        if len(a) >= 2:
            out.append(a)
    return out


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


def _chain_edges(edges: np.ndarray) -> list[np.ndarray]:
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


def lines_overlay(x: np.ndarray, edges: np.ndarray, **style) -> Callable:
    """matplotlib overlay drawing the edges x[edges], joined into polylines."""
    paths = [x[line] for line in _chain_edges(edges)]

    def draw(ax):
        from matplotlib.collections import LineCollection

        ax.add_collection(LineCollection(paths, capstyle="butt", joinstyle="miter", **style))

    return draw


def crack_overlay(line: np.ndarray) -> Callable:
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


def zone_overlays(mesh: MeshData, x: np.ndarray) -> list[Callable]:
    """Body outline, and the PD zone boundary dashed black on white (visible on any colour)."""
    out = [lines_overlay(x, boundary_edges(mesh), colors=OUTLINE_COLOUR, linewidths=1.4)]
    if mesh.is_pd.any() and not mesh.is_pd.all():
        zone = boundary_edges(mesh, np.flatnonzero(mesh.kind == PD_CELL))
        out.append(lines_overlay(x, zone, colors="white", linewidths=1.6))
        out.append(lines_overlay(x, zone, colors="black", linewidths=1.2, linestyles=(0, (4, 3))))
    return out


def zone_entries(mesh: MeshData) -> list:
    from matplotlib.lines import Line2D

    if mesh.is_pd.any() and not mesh.is_pd.all():
        return [Line2D([], [], color="black", linewidth=1.2, linestyle=(0, (4, 3)), label="PD zone boundary")]
    return []


def node_squares(pv, mesh: MeshData, x: np.ndarray, values: np.ndarray, nodes: np.ndarray):
    """One square of side dx around each node in `nodes` (its PD volume), with cell values."""
    h = 0.5 * mesh.dx
    corners = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    pts = np.zeros((4 * len(nodes), 3))
    pts[:, :2] = (x[nodes][:, None, :] + corners[None]).reshape(-1, 2)
    faces = np.column_stack([np.full(len(nodes), 4), np.arange(4 * len(nodes)).reshape(-1, 4)]).ravel()
    sq = pv.PolyData(pts, faces=faces)
    sq.cell_data["values"] = values[nodes]
    return sq


def interpolate_at(x: np.ndarray, values: np.ndarray, points: np.ndarray, k: int = 4) -> np.ndarray:
    """Node values at points by inverse-distance weighting of the k nearest nodes."""
    from scipy.spatial import cKDTree

    d, idx = cKDTree(x).query(points, k=min(k, len(x)))
    d, idx = d.reshape(len(points), -1), idx.reshape(len(points), -1)
    w = 1.0 / np.maximum(d, 1e-12 * max(float(d.max()), 1e-300))
    return np.einsum("pk,pk...->p...", w, values[idx]) / w.sum(axis=1).reshape(
        (-1,) + (1,) * (values.ndim - 1)
    )
