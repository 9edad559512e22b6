"""Authoring pdcouple meshes with the gmsh Python API.

A pdcouple mesh is a regular grid of spacing ``dx`` over the PD zone and a band
at least one horizon wide around it; elsewhere it may be unstructured and
coarser. :func:`grid_body` builds such a mesh for a body whose outline is an
axis-aligned polygon:

* the structured region (the PD boxes grown by ``band``, or the whole body) is
  cut into rectangles at every box edge and every outline vertex, each meshed
  transfinite on the grid;
* the rest of the body is meshed unstructured, from ``dx`` at the band out to
  ``coarse``, the element size growing by ``growth`` per unit distance;
* physical groups: surfaces ``PD`` (PD zone), ``band`` (structured, not PD),
  ``outer`` (unstructured); boundary curves named by the caller's predicates.
* optional candidate boxes (an adaptive PD zone may grow there, see
  :mod:`pdcouple.adaptive`): structured like the PD zone, with the band
  around them, their cells outside the PD boxes form the group ``candidate``.

Scripts under ``meshes/`` use it; any other gmsh model with the same physical
group conventions works as well.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from contextlib import contextmanager

import numpy as np

from .errors import MeshError
from .nodes import _fmt

Box = tuple[float, float, float, float]  # xmin, ymin, xmax, ymax


def _inside_polygon(p, poly) -> bool:
    x, y = p
    inside = False
    n = len(poly)
    for k in range(n):
        (x0, y0), (x1, y1) = poly[k], poly[(k + 1) % n]
        if (y0 > y) != (y1 > y) and x < x0 + (y - y0) * (x1 - x0) / (y1 - y0):
            inside = not inside
    return inside


def _off_grid(v: float, origin: float, dx: float) -> bool:
    """Whether coordinate v lies off the grid lines of spacing dx from origin (by > 1e-6 dx)."""
    return abs(origin + round((v - origin) / dx) * dx - v) > 1e-6 * dx


def _on_grid(v: float, origin: float, dx: float) -> float:
    if _off_grid(v, origin, dx):
        raise ValueError(f"coordinate {v} is not on the grid of spacing {dx} from {origin}")
    return origin + round((v - origin) / dx) * dx


def _snap_out(v: float, origin: float, dx: float, down: bool) -> float:
    q = (v - origin) / dx
    k = np.floor(q + 1e-9) if down else np.ceil(q - 1e-9)
    return origin + k * dx


def _breaks(values, lo, hi, origin, dx):
    vals = {_on_grid(v, origin, dx) for v in values if lo - 1e-9 * dx <= v <= hi + 1e-9 * dx}
    return sorted(vals | {lo, hi})


def grid_body(
    gmsh,
    outline: Sequence[tuple[float, float]],
    dx: float,
    pd_boxes: Sequence[Box] = (),
    band: float | None = None,
    cell: str = "quad",
    diagonal: str = "right",
    coarse: float | None = None,
    curves: dict[str, Callable[[float, float], bool]] | None = None,
    origin: tuple[float, float] = (0.0, 0.0),
    seed: int = 0,
    candidate_boxes: Sequence[Box] = (),
    refine: Sequence[tuple[float, float, float]] = (),
    growth: float | None = None,
    holes: Sequence[Sequence[tuple[float, float]]] = (),
) -> None:
    """Create the gmsh model of a body with a structured PD zone and band.

    Args:
        gmsh: the initialised gmsh module.
        outline: polygon vertices (axis-aligned edges, on the grid), counter-clockwise.
        dx: grid spacing of the PD zone and band.
        pd_boxes: rectangles of the PD zone; ``()`` for a pure FEM mesh.
        band: width of the structured band around the PD boxes; ``None``
            meshes the whole body as one grid.
        cell: ``"quad"`` (Q4) or ``"tri"`` (TRI).
        diagonal: for ``tri`` on the grid: ``"right"``, ``"left"``,
            ``"alternate"`` or ``"random"``.
        coarse: element size far from the band (default ``10 * dx``).
        curves: boundary curve group name -> predicate on the curve midpoint.
        origin: a grid point.
        seed: random seed for ``diagonal="random"``.
        candidate_boxes: rectangles where the PD zone may grow (group
            ``candidate``, cells inside a PD box stay ``PD``); the band
            surrounds them as it surrounds the PD boxes.
        refine: extra points ``(x, y, size)`` of the unstructured part where the
            element size is at most `size`, growing to `coarse` as from the band
            (e.g. a loading patch far from the band; put the point on the outline
            as a vertex so that a node lies there).
        growth: increase of the element size per unit distance from the band
            (and the `refine` points), in (0, 1]: the size is ``dx + growth * d``
            up to `coarse`. Default: `coarse` is reached at the distance
            ``4 * coarse`` (a growth just under 1/4). A steeper growth leaves
            fewer nodes in the continuum and a coarser, stiffer far field.
        holes: polygons cut out of the body (inside the outline, not touching it).
            Where a hole meets the structured grid its edges must follow grid
            lines (a staircase of grid cells: :func:`staircase_circle`);
            elsewhere any polygon (a circle as a many-sided one). Name its curves
            with `curves`.
    """
    if growth is not None and band is None:
        raise MeshError("parameter growth has no effect without a band: the whole body is one grid")
    if growth is not None and (
        isinstance(growth, bool) or not isinstance(growth, (int, float)) or not 0 < growth <= 1
    ):
        raise MeshError(
            f"parameter growth = {growth!r} must be a number in (0, 1]: the element size's increase "
            "per unit distance"
        )
    _check_boxes(pd_boxes, "PD box", dx, origin)
    _check_boxes(candidate_boxes, "candidate box", dx, origin)
    xs, ys = [p[0] for p in outline], [p[1] for p in outline]
    body_box = (min(xs), min(ys), max(xs), max(ys))
    structured = list(pd_boxes) + list(candidate_boxes)
    region = _structured_region(body_box, structured, band, origin, dx)
    _check_outline(outline, region, dx)
    holes = [list(h) for h in holes]
    for k, hole in enumerate(holes):
        _check_outline(hole, region, dx, f"hole {k}")
        _check_hole(hole, k, outline, holes[:k])
    # only the vertices of edges that meet the grid must lie on its lines (a polygonal disc's
    # vertices beside the grid were refused as off them, fresh user)
    near = _touching(outline, region, dx)
    vertices = [(f"outline vertex {k} at {_fmt(outline[k])}", outline[k]) for k in near]
    _check_vertices_on_grid(vertices, region, origin, dx, OUTLINE_REMEDY)
    xh, yh = _hole_breaks(holes, region, dx, origin)
    # every vertex cuts it where it lies on a grid line, as before (meshes stay node for node what
    # they were, review); those refused above are the off-grid ones the grid meets
    xo = [v[0] for v in outline if not _off_grid(v[0], origin[0], dx)]
    yo = [v[1] for v in outline if not _off_grid(v[1], origin[1], dx)]
    xb = _breaks(xo + [v for b in structured for v in (b[0], b[2])], region[0], region[2], origin[0], dx)
    yb = _breaks(yo + [v for b in structured for v in (b[1], b[3])], region[1], region[3], origin[1], dx)
    local = (
        _breaks(xh, region[0], region[2], origin[0], dx),
        _breaks(yh, region[1], region[3], origin[1], dx),
    )
    with _occ_resolves(dx):
        blocks, kinds = _grid_blocks(gmsh, outline, xb, yb, pd_boxes, candidate_boxes, holes, local)
        covered = band is None or (
            all(abs(a - b) < 1e-9 * dx for a, b in zip(region, body_box)) and _is_rectangle(outline)
        )
        blocks, outer = _fragment(gmsh, outline, blocks, covered, holes)
        _constrain_blocks(gmsh, blocks, dx, cell, diagonal)
        if outer:
            _size_field(gmsh, blocks, dx, coarse or 10 * dx, refine, growth)
            if cell == "quad":
                for t in outer:
                    gmsh.model.mesh.setRecombine(2, t)
        _generate(gmsh, cell, outer)
    tags = [t for t, _ in blocks]
    groups = {
        "PD": [t for t, k in zip(tags, kinds) if k == "PD"],
        "candidate": [t for t, k in zip(tags, kinds) if k == "candidate"],
        "band": [t for t, k in zip(tags, kinds) if k == "band"],
        "outer": outer,
    }
    for name, group in groups.items():
        if group:
            gmsh.model.setPhysicalName(2, gmsh.model.addPhysicalGroup(2, group), name)
    _name_curves(gmsh, curves or {})
    if cell == "tri" and diagonal == "random":
        _randomise_diagonals(gmsh, tags, np.random.default_rng(seed))


OCC_TOLERANCE = 1e-7  # OpenCASCADE's geometric tolerance, in the model's length unit whatever it is


@contextmanager
def _occ_resolves(dx: float):
    """Name OpenCASCADE's absolute tolerance when gmsh fails on a grid of spacing near it (at dx =
    3e-8 it raised "list index out of range" or "BRep_API: command not done", fresh user in SI)."""
    try:
        yield
    except MeshError:
        raise
    except Exception as err:
        if dx < 10 * OCC_TOLERANCE:
            raise MeshError(
                f"gmsh failed on the grid of dx = {dx:g} ({err}): OpenCASCADE's geometric tolerance is "
                f"{OCC_TOLERANCE:g} in the model's length unit, whatever that is, and it does not resolve a "
                "grid this fine; draw the geometry in a smaller unit (mm or um, with E, G0, the thickness "
                "and the loads in consistent units: the results scale exactly)"
            ) from err
        raise


def _check_boxes(boxes, name: str, dx: float, origin=(0.0, 0.0)) -> None:
    """Refuse a box that is not (x0, y0, x1, y1) with x0 < x1 and y0 < y1 (given as x0 y0 x1 y1 with
    x0 > x1, gmsh aborted the process: a C++ exception Python cannot catch, fresh user), one
    narrower than a grid cell (dx in mm with the geometry in m) or off the grid lines, naming it."""
    for k, box in enumerate(boxes):
        ok = len(box) == 4 and all(isinstance(v, (int, float)) and np.isfinite(v) for v in box)
        if not (ok and box[2] - box[0] > 1e-9 * dx and box[3] - box[1] > 1e-9 * dx):
            raise MeshError(
                f"{name} {k} = {tuple(box)!r} must be (x0, y0, x1, y1) with x0 < x1 and y0 < y1 "
                "(its lower left corner first)"
            )
        size = (box[2] - box[0], box[3] - box[1])
        if min(size) < dx * (1 - 1e-9):
            raise MeshError(
                f"{name} {k} = {tuple(box)!r} is {size[0]:g} x {size[1]:g}, smaller than one grid "
                f"cell of dx = {dx:g}: are dx and the geometry in the same units?"
            )
        for v, axis in zip(box, "xyxy"):
            o = origin[0] if axis == "x" else origin[1]
            if _off_grid(v, o, dx):
                raise MeshError(
                    f"{name} {k} = {tuple(box)!r}: its {axis} = {v:g} is not on a grid line (spacing "
                    f"dx = {dx:g} from {o:g}); put its edges on grid lines"
                )


def _structured_region(body_box: Box, structured: list, band: float | None, origin, dx: float) -> Box:
    """The rectangle meshed as a grid: the body's box, or the structured boxes grown by `band`
    (within the body's box, snapped outwards to the grid)."""
    if band is None:
        return body_box
    grown = [(b[0] - band, b[1] - band, b[2] + band, b[3] + band) for b in structured]
    region = (
        max(body_box[0], min(b[0] for b in grown)),
        max(body_box[1], min(b[1] for b in grown)),
        min(body_box[2], max(b[2] for b in grown)),
        min(body_box[3], max(b[3] for b in grown)),
    )
    return tuple(_snap_out(v, origin[k % 2], dx, k < 2) for k, v in enumerate(region))


def _check_outline(outline, region: Box, dx: float, name: str = "outline") -> None:
    """Refuse an outline gmsh cannot mesh with a grid in `region`: too few vertices, a repeated
    vertex (a zero-length edge), an edge that is not axis-aligned through the region (gmsh aborted
    the process there, fresh user)."""
    if len(outline) < 3:
        raise MeshError(f"the {name} needs at least 3 vertices, got {len(outline)}")
    tol = 1e-9 * dx
    for k, a in enumerate(outline):
        b = outline[(k + 1) % len(outline)]
        edge = f"{name} edge {k} from {_fmt(a)} to {_fmt(b)}"
        if abs(b[0] - a[0]) <= tol and abs(b[1] - a[1]) <= tol:
            raise MeshError(f"{edge} has zero length (a repeated vertex; a cut needs a width)")
        slanted = abs(b[0] - a[0]) > tol and abs(b[1] - a[1]) > tol
        if slanted and _crosses_box(a, b, region, tol):
            raise MeshError(
                f"{edge} is not axis-aligned and passes through the structured grid (PD zone and "
                f"band, x {region[0]:.6g} to {region[2]:.6g}, y {region[1]:.6g} to {region[3]:.6g}): "
                "edges there must follow grid lines (a slanted edge may run in the unstructured part "
                "only; model a slanted or curved edge in the grid as a staircase)"
            )


def _check_vertices_on_grid(vertices, region: Box, origin, dx: float, remedy: str) -> None:
    """Refuse a vertex whose x (or y) lies in the structured grid's range off its grid lines: the
    grid is cut into blocks along those coordinates (it said only "coordinate 0.4675 is not on the
    grid", for a load patch's edge inside an L-panel's band, and for a hole's staircase made with
    another dx, fresh users). `vertices`: (how a message names it, point) pairs."""
    for subject, v in vertices:
        for axis, name in ((0, "x"), (1, "y")):
            lo, hi, o = region[axis], region[axis + 2], origin[axis]
            if lo - 1e-9 * dx <= v[axis] <= hi + 1e-9 * dx and _off_grid(v[axis], o, dx):
                raise MeshError(
                    f"{subject}: its {name} lies within the structured grid ({name} {lo:.6g} to "
                    f"{hi:.6g}: the PD zone and its band) but off its grid lines (spacing dx = "
                    f"{dx:.6g} from {o:.6g}), and the grid is cut into blocks along it; {remedy}"
                )


def _check_hole(hole, k: int, outline, before) -> None:
    """Refuse hole `k` unless it lies inside the outline and apart from the holes `before` it
    (gmsh aborted the process on crossing holes and on a hole crossing a re-entrant outline)."""
    for p in hole:
        if not _inside_polygon(p, outline) or _on_polygon(p, outline):
            raise MeshError(
                f"hole {k} has its vertex {_fmt(p)} outside the outline or on it (a hole must lie "
                "inside the body; a cut from the edge is a notch of the outline)"
            )
    if _edges_meet(hole, outline):
        raise MeshError(f"hole {k} crosses the outline (a hole must lie inside the body)")
    for j, other in enumerate(before):
        inside = _inside_polygon(hole[0], other) or _inside_polygon(other[0], hole)
        if inside or _edges_meet(hole, other):
            raise MeshError(f"holes {j} and {k} overlap, one inside the other or crossing: join them")


def _edges_meet(a, b) -> bool:
    """Whether an edge of polygon `a` meets (crosses or touches) an edge of polygon `b`: two edges
    cross properly, or a vertex of one lies on the other (touching and overlapping edges)."""
    p, q = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    p0, p1 = p[:, None, :], np.roll(p, -1, axis=0)[:, None, :]
    q0, q1 = q[None, :, :], np.roll(q, -1, axis=0)[None, :, :]

    def side(o, u, v):  # sign of the turn o -> u -> v
        return np.sign(
            (u[..., 0] - o[..., 0]) * (v[..., 1] - o[..., 1])
            - (u[..., 1] - o[..., 1]) * (v[..., 0] - o[..., 0])
        )

    proper = (side(q0, q1, p0) * side(q0, q1, p1) < 0) & (side(p0, p1, q0) * side(p0, p1, q1) < 0)
    return bool(proper.any() or any(_on_polygon(v, b) for v in p) or any(_on_polygon(v, a) for v in q))


def _on_polygon(p, poly, tol: float = 1e-12) -> bool:
    """Whether p lies on an edge of `poly` (to `tol` relative to the polygon's size)."""
    pts = np.asarray(poly, dtype=float)
    scale = tol * max(float(np.ptp(pts, axis=0).max()), 1e-300)
    a, b = pts, np.roll(pts, -1, axis=0)
    d = b - a
    t = np.clip(
        ((p[0] - a[:, 0]) * d[:, 0] + (p[1] - a[:, 1]) * d[:, 1]) / np.maximum((d**2).sum(1), 1e-300), 0, 1
    )
    near = a + t[:, None] * d
    return bool(np.any(np.hypot(near[:, 0] - p[0], near[:, 1] - p[1]) <= scale))


# what the off-grid vertex messages of _check_vertices_on_grid advise
OUTLINE_REMEDY = (
    "move the vertex (a load patch's edge, say) onto a grid line, or the PD zone and its band away from it"
)
HOLE_REMEDY = (
    "a hole there must follow them, as gmshtools.staircase_circle(centre, radius, dx, origin) makes "
    "one with this dx and origin"
)


def _touching(polygon, region: Box, dx: float) -> list[int]:
    """The vertices (indices, in order) of the edges of `polygon` that meet the structured region,
    its boundary included."""
    tol = 1e-9 * dx
    grown = (region[0] - tol, region[1] - tol, region[2] + tol, region[3] + tol)
    n, near = len(polygon), set()
    for k, a in enumerate(polygon):
        b = polygon[(k + 1) % n]
        if _crosses_box(a, b, grown, 0.0) or _inside_any(a, [grown]) or _inside_any(b, [grown]):
            near |= {k, (k + 1) % n}
    return sorted(near)


def _hole_breaks(holes, region: Box, dx: float, origin) -> tuple[list[float], list[float]]:
    """Grid breaks of the holes: the coordinates of their edges that meet the structured region."""
    xs, ys = [], []
    for h, hole in enumerate(holes):
        near = [hole[k] for k in _touching(hole, region, dx)]
        _check_vertices_on_grid(
            [(f"hole {h}: vertex {_fmt(v)}", v) for v in near], region, origin, dx, HOLE_REMEDY
        )
        xs += [v[0] for v in near]
        ys += [v[1] for v in near]
    return xs, ys


def staircase_circle(
    centre: tuple[float, float], radius: float, dx: float, origin: tuple[float, float] = (0.0, 0.0)
) -> list[tuple[float, float]]:
    """The hole made of the grid cells whose centres lie within the circle, as a polygon on grid lines.

    For :func:`grid_body`'s `holes` where a circular hole meets the grid (the
    PD zone and band): the grid nodes on its edge stay, those inside go. Each
    row of cells is one run (a disc is convex), so the polygon goes up the
    right-hand ends of the rows and down the left-hand ones.
    """
    check = radius > 0 and dx > 0 and all(np.isfinite([*centre, radius, dx, *origin]))
    if not check:
        raise MeshError(f"staircase_circle: radius = {radius!r} and dx = {dx!r} must be finite numbers > 0")
    cx, cy = (centre[0] - origin[0]) / dx, (centre[1] - origin[1]) / dx
    r = radius / dx
    rows = []
    for j in range(int(np.floor(cy - r)) - 1, int(np.ceil(cy + r)) + 1):
        h = r**2 - (j + 0.5 - cy) ** 2  # cell row j spans y in [j, j + 1] (grid units)
        if h <= 0:
            continue
        # strictly inside: lo + 0.5 > cx - sqrt(h), hi + 0.5 < cx + sqrt(h)
        lo, hi = int(np.floor(cx - np.sqrt(h) - 0.5)) + 1, int(np.ceil(cx + np.sqrt(h) - 0.5)) - 1
        if lo <= hi:
            rows.append((j, lo, hi + 1))  # cells lo..hi: x from lo to hi + 1
    if not rows:
        small = radius < dx
        units = "; it is smaller than a cell: are dx and the geometry in the same units?" if small else ""
        raise MeshError(
            f"staircase_circle: the circle of radius {radius!r} at {_fmt(centre)} holds no cell centre "
            f"of the grid of spacing {dx!r}{units}"
        )
    right = [pt for j, _, x1 in rows for pt in ((x1, j), (x1, j + 1))]
    left = [pt for j, x0, _ in reversed(rows) for pt in ((x0, j + 1), (x0, j))]
    poly = _drop_collinear(right + left)
    return [(origin[0] + x * dx, origin[1] + y * dx) for x, y in poly]


def _drop_collinear(pts: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """The polygon without repeated vertices and vertices in the middle of straight edges."""
    out = [p for k, p in enumerate(pts) if p != pts[k - 1]]
    keep = []
    n = len(out)
    for k, p in enumerate(out):
        a, b = out[k - 1], out[(k + 1) % n]
        if (p[0] - a[0]) * (b[1] - p[1]) - (p[1] - a[1]) * (b[0] - p[0]) != 0:
            keep.append(p)
    return keep


def _crosses_box(a, b, box: Box, tol: float) -> bool:
    """True if segment ab meets the interior of `box` (Liang-Barsky clipping)."""
    t0, t1 = 0.0, 1.0
    d = (b[0] - a[0], b[1] - a[1])
    for k in (0, 1):
        lo, hi = box[k] + tol, box[k + 2] - tol
        if abs(d[k]) < 1e-300:
            if not lo < a[k] < hi:
                return False
            continue
        ta, tb = sorted(((lo - a[k]) / d[k], (hi - a[k]) / d[k]))
        t0, t1 = max(t0, ta), min(t1, tb)
    return t0 < t1


def _inside_any(c: tuple[float, float], boxes: Sequence[Box]) -> bool:
    return any(b[0] <= c[0] <= b[2] and b[1] <= c[1] <= b[3] for b in boxes)


def _grid_blocks(
    gmsh, outline, xb, yb, pd_boxes, candidate_boxes, holes=(), hole_breaks=((), ())
) -> tuple[list, list[str]]:
    """The rectangles between the grid breaks that lie in the body: [(surface tag, box)], and
    the kind of each ("PD", "candidate" (not PD) or "band").

    A rectangle that a hole reaches into is divided further at the holes' `hole_breaks`, and
    only it: carried across the whole grid they cut the grid's outer edges into pieces, and an
    odd piece facing the unstructured part stopped quadrilaterals (a fresh user's L-plate with
    a hole inside the PD zone: an edge of 7 cells, 1 cell on moving the box).
    """
    occ = gmsh.model.occ
    blocks, kinds = [], []
    for x0, x1 in zip(xb[:-1], xb[1:]):
        for y0, y1 in zip(yb[:-1], yb[1:]):
            if _hole_reaches(holes, (x0, y0, x1, y1)):
                xs = [x0, *(v for v in hole_breaks[0] if x0 < v < x1), x1]
                ys = [y0, *(v for v in hole_breaks[1] if y0 < v < y1), y1]
            else:
                xs, ys = [x0, x1], [y0, y1]
            for a0, a1 in zip(xs[:-1], xs[1:]):
                for b0, b1 in zip(ys[:-1], ys[1:]):
                    c = (0.5 * (a0 + a1), 0.5 * (b0 + b1))
                    if not _inside_polygon(c, outline) or any(_inside_polygon(c, h) for h in holes):
                        continue
                    blocks.append((occ.addRectangle(a0, b0, 0.0, a1 - a0, b1 - b0), (a0, b0, a1, b1)))
                    pd, candidate = _inside_any(c, pd_boxes), _inside_any(c, candidate_boxes)
                    kinds.append("PD" if pd else "candidate" if candidate else "band")
    return blocks, kinds


def _hole_reaches(holes, box: Box) -> bool:
    """A hole's edge meets the interior of `box`, or one of its vertices lies inside it."""
    inside = lambda p: box[0] < p[0] < box[2] and box[1] < p[1] < box[3]  # noqa: E731
    return any(
        inside(a) or _crosses_box(a, hole[(k + 1) % len(hole)], box, 0.0)
        for hole in holes
        for k, a in enumerate(hole)
    )


def _fragment(gmsh, outline, blocks: list, covered: bool, holes=()) -> tuple[list, list[int]]:
    """Make the blocks (and the rest of the body, unless the blocks cover it) one conforming
    model: the blocks' new tags, and the tags of the unstructured rest ("outer")."""
    occ = gmsh.model.occ
    outer = []
    if not covered:

        def loop(polygon):
            pts = [occ.addPoint(x, y, 0.0) for x, y in polygon]
            return occ.addCurveLoop([occ.addLine(pts[k], pts[(k + 1) % len(pts)]) for k in range(len(pts))])

        body = occ.addPlaneSurface([loop(outline)] + [loop(h) for h in holes])
        _, out_map = occ.fragment([(2, body)], [(2, t) for t, _ in blocks])
        block_tags = {t for m in out_map[1:] for _, t in m}
        outer = [t for _, t in out_map[0] if t not in block_tags]
        blocks = [(out_map[1 + k][0][1], box) for k, (_, box) in enumerate(blocks)]
    elif len(blocks) > 1:
        _, out_map = occ.fragment([(2, blocks[0][0])], [(2, t) for t, _ in blocks[1:]])
        blocks = [(out_map[k][0][1], box) for k, (_, box) in enumerate(blocks)]
    occ.synchronize()
    return blocks, outer


def _generate(gmsh, cell: str, outer: list[int]) -> None:
    """Mesh the model in 2D; a quad mesh must hold quads only."""
    gmsh.option.setNumber("Mesh.Algorithm", 6)  # 8 (quads) crashes in gmsh 4.8
    gmsh.option.setNumber("Mesh.RecombinationAlgorithm", 1)
    if cell == "quad" and outer:
        _even_boundaries(gmsh, outer)
    gmsh.model.mesh.generate(2)
    if cell == "quad" and set(gmsh.model.mesh.getElementTypes(2)) != {3}:
        # blossom left triangles (an even boundary is necessary, not sufficient): its full-quad
        # variant splits the unstructured part's elements into quads; the grid blocks keep theirs
        gmsh.model.mesh.clear()
        gmsh.option.setNumber("Mesh.RecombinationAlgorithm", 3)
        _even_curves(gmsh, outer)  # else gmsh 4.8 may abort the process ("cannot be divided by 2")
        gmsh.model.mesh.generate(2)
    if cell == "quad" and set(gmsh.model.mesh.getElementTypes(2)) != {3}:
        raise MeshError(
            "gmsh's recombination left triangles in a quad mesh of the unstructured part outside "
            "the band (also with blossom full-quad): try another coarse size (--coarse of "
            "meshes/rectangle.py), another band width or outline, or triangles (cell='tri')"
        )


def _even_boundaries(gmsh, outer: list[int]) -> None:
    """Give every unstructured piece an even number of mesh edges on its boundary.

    A quad-only recombination needs it; the grid blocks fix the counts on their curves, the
    size field the others, so notches and holes outside the band often left one piece odd (a
    fresh user found no coarse size or band width that meshed a 2 dx edge notch in quads). An odd
    piece gets one more edge on the outline curve that is its own and whose edges are the most
    even in length (that curve is then divided evenly).
    """
    mesh = gmsh.model.mesh
    mesh.generate(1)
    owners = _curve_owners(gmsh)
    edges, spread = {}, {}
    for c in owners:
        _, tags, nodes = mesh.getElements(1, c)
        edges[c] = len(tags[0]) if len(tags) else 0
        if edges[c]:
            xyz = np.array([mesh.getNode(int(n))[0] for n in np.asarray(nodes[0])]).reshape(-1, 2, 3)
            h = np.linalg.norm(xyz[:, 1] - xyz[:, 0], axis=1)
            spread[c] = h.max() / max(h.min(), 1e-300)
    for t in outer:
        curves = [abs(c) for _, c in gmsh.model.getBoundary([(2, t)], oriented=False)]
        own = [c for c in curves if len(owners[c]) == 1 and c in spread]  # changes no other piece
        if sum(edges[c] for c in curves) % 2 and own:
            c = min(own, key=lambda c: (spread[c], -edges[c]))
            mesh.setTransfiniteCurve(c, edges[c] + 2)  # nodes: one more edge
    mesh.clear()


def _even_curves(gmsh, outer: list[int]) -> None:
    """An even number of mesh edges on every curve that bounds unstructured pieces only (the grid
    blocks' curves keep theirs): blossom full-quad aborted the process on a plate with a polygonal
    hole outside the band ("1D mesh cannot be divided by 2", a C++ exception Python cannot catch)."""
    mesh, pieces = gmsh.model.mesh, set(outer)
    owners = _curve_owners(gmsh)
    mesh.generate(1)
    for c, by in owners.items():
        _, tags, _ = mesh.getElements(1, c)
        n = len(tags[0]) if len(tags) else 0
        if n % 2 and by <= pieces:
            mesh.setTransfiniteCurve(c, n + 2)  # nodes: one more edge
        elif n % 2 and by & pieces:  # a grid curve the unstructured part meets: its count is the grid's
            a, b = (gmsh.model.getValue(0, abs(t), [])[:2] for _, t in gmsh.model.getBoundary([(1, c)]))
            mesh.clear()
            raise MeshError(
                f"quadrilaterals: gmsh's recombination left triangles, and its full-quad fallback needs "
                f"an even number of grid cells along every edge the unstructured part meets; the edge "
                f"from {_fmt(a)} to {_fmt(b)} has {n}: use triangles (cell='tri'), or place the PD box, "
                "band so that the grid's edges facing the unstructured part hold even numbers of cells "
                "(the corners of the outline and of the PD boxes cut those edges into pieces, and a hole "
                "in the outermost grid blocks)"
            )
    mesh.clear()


def _curve_owners(gmsh) -> dict[int, set[int]]:
    """Curve -> the surfaces it bounds (grid blocks and unstructured pieces alike)."""
    owners: dict[int, set[int]] = {}
    for _, t in gmsh.model.getEntities(2):
        for _, c in gmsh.model.getBoundary([(2, t)], oriented=False):
            owners.setdefault(abs(c), set()).add(t)
    return owners


def _is_rectangle(outline) -> bool:
    xs, ys = {p[0] for p in outline}, {p[1] for p in outline}
    return len(outline) == 4 and len(xs) == 2 and len(ys) == 2


def _constrain_blocks(gmsh, blocks, dx, cell, diagonal):
    arrangement = {"right": "Right", "left": "Left", "alternate": "AlternateRight"}.get(diagonal, "Right")
    for tag, (x0, y0, x1, y1) in blocks:
        # lengths and corners from the points themselves: OpenCASCADE grows a bounding box by its
        # tolerance, 1e-7 in whatever unit the model is drawn (at dx = 1e-7 the edge counts came
        # out wrong, a grid of 3,848 nodes for 3,220, fresh user), and an absolute 1e-9 box missed
        # the corners of a model drawn in km
        points = {abs(p) for _, p in gmsh.model.getBoundary([(2, tag)], oriented=False, recursive=True)}
        at = {p: np.asarray(gmsh.model.getValue(0, p, []))[:2] for p in points}
        for _, c in gmsh.model.getBoundary([(2, tag)], oriented=False):
            a, b = (at[abs(p)] for _, p in gmsh.model.getBoundary([(1, c)], oriented=False))
            gmsh.model.mesh.setTransfiniteCurve(c, int(round(float(np.abs(b - a).max()) / dx)) + 1)
        corners = [
            min(at, key=lambda p, x=x, y=y: float(np.hypot(*(at[p] - (x, y)))))
            for x, y in ((x0, y0), (x1, y0), (x1, y1), (x0, y1))
        ]
        gmsh.model.mesh.setTransfiniteSurface(tag, arrangement, corners)
        if cell == "quad" or diagonal == "random":
            gmsh.model.mesh.setRecombine(2, tag)


def _size_field(gmsh, blocks, dx, coarse, refine=(), growth=None):
    curves = sorted({c for t, _ in blocks for _, c in gmsh.model.getBoundary([(2, t)], oriented=False)})
    f = gmsh.model.mesh.field
    dist = f.add("Distance")
    f.setNumbers(dist, "CurvesList", curves)
    f.setNumber(dist, "NumPointsPerCurve", 50)  # "Sampling" in gmsh >= 4.9
    fields = [_threshold(f, dist, dx, coarse, growth)]
    for x, y, size in refine:
        d = f.add("MathEval")  # distance to the point, without adding a geometric entity
        f.setString(d, "F", f"Sqrt((x - ({x!r}))^2 + (y - ({y!r}))^2)")
        fields.append(_threshold(f, d, size, coarse, growth))
    if len(fields) > 1:
        both = f.add("Min")
        f.setNumbers(both, "FieldsList", fields)
        fields = [both]
    f.setAsBackgroundMesh(fields[0])
    gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
    gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)
    gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 0)


def _threshold(f, dist: int, size: float, coarse: float, growth: float | None = None) -> int:
    thr = f.add("Threshold")
    f.setNumber(thr, "InField", dist)
    f.setNumber(thr, "SizeMin", size)
    f.setNumber(thr, "SizeMax", coarse)
    f.setNumber(thr, "DistMin", 0.0)
    f.setNumber(thr, "DistMax", 4 * coarse if growth is None else max(coarse - size, 0.0) / growth)
    return thr


def _name_curves(gmsh, curves):
    upward = {}
    for _, s in gmsh.model.getEntities(2):
        for _, c in gmsh.model.getBoundary([(2, s)], oriented=False):
            upward[c] = upward.get(c, 0) + 1
    boundary = [c for c, n in upward.items() if n == 1]
    for name, inside in curves.items():
        tags = []
        for c in boundary:
            bb = gmsh.model.getBoundingBox(1, c)
            if inside(0.5 * (bb[0] + bb[3]), 0.5 * (bb[1] + bb[4])):
                tags.append(c)
        if tags:
            gmsh.model.setPhysicalName(1, gmsh.model.addPhysicalGroup(1, tags), name)


def _randomise_diagonals(gmsh, surfaces, rng):
    """Split the grid quads of `surfaces` into triangles along random diagonals.

    gmsh 4.8 cannot delete elements, so the mesh is copied into a new model of
    discrete entities with the same physical groups.
    """
    mesh = gmsh.model.mesh
    node_tags, coords, _ = mesh.getNodes()
    groups = {
        (d, t): (gmsh.model.getPhysicalName(d, t), gmsh.model.getEntitiesForPhysicalGroup(d, t))
        for d, t in gmsh.model.getPhysicalGroups()
    }
    entities = {}
    for dim in (1, 2):
        for _, tag in gmsh.model.getEntities(dim):
            types, _, nodes = mesh.getElements(dim, tag)
            entities[(dim, tag)] = list(zip(types, nodes))
    name = gmsh.model.getCurrent()
    gmsh.model.add(name + "_random")
    gmsh.model.addDiscreteEntity(0, 1)
    mesh = gmsh.model.mesh
    mesh.addNodes(0, 1, node_tags, coords)
    for (dim, tag), blocks in entities.items():
        gmsh.model.addDiscreteEntity(dim, tag)
        for etype, nodes in blocks:
            if dim == 2 and etype == 3 and tag in surfaces:
                q = np.asarray(nodes).reshape(-1, 4)
                flip = rng.random(len(q)) < 0.5
                a = np.where(flip[:, None], q[:, [0, 1, 2]], q[:, [0, 1, 3]])
                b = np.where(flip[:, None], q[:, [0, 2, 3]], q[:, [1, 2, 3]])
                mesh.addElementsByType(tag, 2, [], np.concatenate([a, b], axis=1).reshape(-1))
            else:
                mesh.addElementsByType(tag, etype, [], nodes)
    for (d, _), (gname, ents) in groups.items():
        gmsh.model.setPhysicalName(d, gmsh.model.addPhysicalGroup(d, list(ents)), gname)
    gmsh.model.setCurrent(name + "_random")


def rectangle_curves(box: Box, tol: float) -> dict[str, Callable[[float, float], bool]]:
    """Predicates naming the four sides of a rectangle left/right/bottom/top."""
    x0, y0, x1, y1 = box
    return {
        "left": lambda x, y: abs(x - x0) < tol,
        "right": lambda x, y: abs(x - x1) < tol,
        "bottom": lambda x, y: abs(y - y0) < tol,
        "top": lambda x, y: abs(y - y1) < tol,
    }
