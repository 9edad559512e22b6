"""Initial cracks (polylines that cut bonds) and zones where bonds never fail."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from mpi4py import MPI
from scipy.spatial import cKDTree

from . import _dolfinx as dfx
from .errors import BoundaryConditionError, PdcoupleError, check_positive, raise_on_all
from .family import _gather
from .geometry import Boundary, cross2, separates, side
from .nodes import _fmt


def crack_polylines(cracks: Sequence) -> list[np.ndarray]:
    """Crack polylines as (n, 2) float arrays; a clear error for anything else."""
    out = []
    if len(cracks) >= 2 and all(_is_point(p) for p in cracks):  # [(x0, y0), (x1, y1)]: points
        raise PdcoupleError(
            "cracks is a list of polylines, each a list of (x, y) points; it was given points: "
            "wrap the polyline in a list, cracks=[[(x0, y0), (x1, y1), ...]]"
        )
    for k, line in enumerate(cracks):
        try:
            pts = np.asarray(line, dtype=float)
        except (TypeError, ValueError) as err:
            raise PdcoupleError(f"crack {k} is not a list of (x, y) points: {err}") from None
        out.append(pts)
    _segments(out)
    return out


def _is_point(p) -> bool:
    """`p` is one (x, y) pair of numbers."""
    try:
        return len(p) == 2 and all(np.ndim(v) == 0 and np.isreal(v) for v in p)
    except TypeError:  # a number: no len()
        return False


def _segments(polylines: Sequence) -> tuple[np.ndarray, np.ndarray]:
    """All crack segments (m, 2, 2) and the polyline each belongs to."""
    segs, owner = [], []
    for k, line in enumerate(polylines):
        pts = np.asarray(line, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise PdcoupleError(f"crack {k} must be a polyline of at least two (x, y) points")
        if not np.all(np.isfinite(pts)):
            raise PdcoupleError(f"crack {k} has non-finite coordinates")
        pair = np.stack([pts[:-1], pts[1:]], axis=1)
        pair = pair[np.any(pair[:, 0] != pair[:, 1], axis=1)]  # a repeated point is no segment
        segs.append(pair)
        owner.append(np.full(len(pair), k))
    if not segs:
        return np.zeros((0, 2, 2)), np.zeros(0, int)
    return np.concatenate(segs), np.concatenate(owner)


def _pairs(mid_a, half_a, mid_b, half_b):
    if len(mid_a) == 0 or len(mid_b) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    r = float(half_a.max()) + float(half_b.max())
    pairs = cKDTree(mid_a).sparse_distance_matrix(cKDTree(mid_b), r * (1 + 1e-9), output_type="ndarray")
    return pairs["i"].astype(np.int64), pairs["j"].astype(np.int64)


def check_crack_path(model, polylines: Sequence) -> str | None:
    """Refuse a crack that leaves the PD zone through FEM elements (the continuum cannot open there).

    Every part of a crack inside the body must lie in the closed PD zone (the
    cells whose nodes are all PD): a crack through the interior of a FEM
    element, or along an edge between two FEM elements, is an error naming the
    crack, the point where it leaves the PD zone and the element. Parts
    outside the body are allowed (a crack drawn from just outside an edge).
    Returns the warning for a crack through a node (rank 0; None elsewhere), for the caller
    to issue after its last collective call: raised as an error (``-W error``) on rank 0 in
    the middle of a constructor, it left the other ranks in the next collective call.
    """
    segs, owner = _segments(polylines)
    message = None
    if model.family is None and len(segs):
        message = "an initial crack needs a PD zone (the model is pure FEM)"
    elif len(segs) and model.comm.allreduce(int(np.any(model.fem_cells))):
        message = _leaves_pd_zone(model, segs, owner)
    raise_on_all(model.comm, message, PdcoupleError)
    if len(segs):
        return _through_nodes(model, segs, owner)
    return None


def _through_nodes(model, segs: np.ndarray, owner: np.ndarray) -> str | None:
    """The warning (rank 0) for a crack through nodes: it stays bonded across there (a bond ending
    on a crack is not cut). Names the first crack that does, its node count and first node, and
    the others that do too (a fresh user's two notches, both drawn on node rows: it named one)."""
    nodes = model.nodes
    x = nodes.x[: nodes.n_owned]
    mine = {}  # crack -> (nodes on it here, distance from the crack's start of the nearest, it)
    for k in np.unique(owner):
        crack = segs[owner == k]
        on = np.flatnonzero(Boundary(crack, 1e-6 * model.grid.dx).on_boundary(x))
        if len(on):
            d = np.hypot(*(x[on] - crack[0, 0]).T)
            mine[int(k)] = (len(on), float(d.min()), tuple(x[on[np.argmin(d)]]))
    found = model.comm.gather(mine, root=0)
    if model.comm.rank != 0 or not any(found):
        return None
    k = min(c for part in found for c in part)
    count = sum(part[k][0] for part in found if k in part)
    first = min((part[k][1:] for part in found if k in part), key=lambda t: t[0])[1]  # along the crack
    where = f"the node at {_fmt(first)}" if count == 1 else f"{count} nodes (the first at {_fmt(first)})"
    others = sorted({c for part in found for c in part} - {k})
    also = f" (and so do initial crack(s) {', '.join(map(str, others))})" if others else ""
    return (
        f"initial crack {k} passes through {where}{also}: bonds that end on a crack are not cut, so "
        "the crack is bridged at such nodes; draw it between node rows (for instance dx / 2 off the "
        "grid lines) for a clean cut"
    )


def _leaves_pd_zone(model, segs: np.ndarray, owner: np.ndarray) -> str | None:
    """The first place where a crack runs through FEM elements, or None (same on every rank)."""
    nodes = model.nodes
    n_own = dfx.num_owned(model.domain.mesh, 2)
    xc = nodes.x[nodes.cells[:n_own]]  # (n, k, 2)
    fem = model.fem_cells[:n_own]
    tol = 1e-6 * model.grid.dx
    centre = xc.mean(axis=1)
    radius = np.linalg.norm(xc - centre[:, None], axis=2).max(axis=1) if n_own else np.zeros(0)
    ic, js = _pairs(centre, radius, segs.mean(axis=1), 0.5 * np.linalg.norm(segs[:, 1] - segs[:, 0], axis=1))
    t0, t1 = _clip(segs[js], xc[ic], model.domain.cell_type, tol)
    keep = t1 > t0
    local = np.column_stack([js, fem[ic], t0, t1, centre[ic]])[keep]
    rows = np.concatenate(model.comm.allgather(local)) if model.comm.size > 1 else local
    found = []  # (segment, t where the crack leaves the PD zone, element centre)
    for s in np.unique(rows[:, 0]).astype(int):
        mine = rows[rows[:, 0] == s]
        pd_union = _union(mine[mine[:, 1] == 0, 2:4])
        eps = 10 * tol / np.linalg.norm(segs[s, 1] - segs[s, 0])
        for r in mine[mine[:, 1] == 1]:
            t = _first_gap(r[2], r[3], pd_union, eps)
            if t is not None:
                found.append((s, t, r[4], r[5]))
    if not found:
        return None
    s, t, cx, cy = min(found)
    snap = 1e-4 * model.grid.dx  # the cells were grown by tol: do not print -1e-09 for 0
    at = np.round((segs[s, 0] + t * (segs[s, 1] - segs[s, 0])) / snap) * snap + 0.0
    first = t <= 0.0 and (s == 0 or owner[s - 1] != owner[s])  # at the crack's first point
    where = "starts outside the PD zone, at" if first else "leaves the PD zone at"
    return (
        f"initial crack {owner[s]} {where} {_fmt(at)}: it runs through the FEM element "
        f"centred at {_fmt((cx, cy))}; a crack may only run through the PD zone, where bonds can break "
        "(enlarge the PD zone)"
    )


def _clip(segs: np.ndarray, xc: np.ndarray, cell_type: str, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Parameter interval [t0, t1] of each segment inside its (convex) cell grown by `tol`."""
    order = [0, 1, 3, 2] if cell_type == "quadrilateral" else [0, 1, 2]
    poly = xc[:, order]
    a, d = segs[:, 0], segs[:, 1] - segs[:, 0]
    v, w = poly, np.roll(poly, -1, axis=1) - poly  # vertices and edge vectors
    area = cross2(w[:, :-1], w[:, 1:]).sum(axis=1)  # sign of the orientation
    n = np.stack([w[..., 1], -w[..., 0]], axis=-1) * np.sign(area)[:, None, None]
    n /= np.linalg.norm(n, axis=-1, keepdims=True)  # outward unit normals
    num = tol - np.einsum("pkc,pkc->pk", n, a[:, None] - v)
    den = np.einsum("pkc,pc->pk", n, d)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = num / den
    t0 = np.max(np.where(den < 0, ratio, 0.0), axis=1, initial=0.0)
    t1 = np.min(np.where(den > 0, ratio, 1.0), axis=1, initial=1.0)
    outside = np.any((den == 0) & (num < 0), axis=1)
    return t0, np.where(outside, -1.0, t1)


def _union(intervals: np.ndarray) -> list[tuple[float, float]]:
    out: list[list[float]] = []
    for a, b in sorted(map(tuple, intervals)):
        if out and a <= out[-1][1]:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return [tuple(x) for x in out]


def _first_gap(a: float, b: float, union: list[tuple[float, float]], eps: float) -> float | None:
    """Start of the first part of [a, b] longer than `eps` outside `union` (sorted, disjoint)."""
    cursor = a
    for u0, u1 in union:
        if u1 <= cursor:
            continue
        if min(u0, b) - cursor > eps:
            return cursor
        cursor = max(cursor, u1)
        if cursor >= b:
            return None
    return cursor if b - cursor > eps else None


def crack_cuts(model, polylines: Sequence, check: bool = False) -> np.ndarray:
    """Bonds (local) whose end points an initial crack separates.

    Args:
        check: refuse (on every rank: collective) a crack that cuts no bond at
            all, say drawn outside the body or in other units than the mesh.
    """
    fam = model.family
    segs, owner = _segments(polylines)
    cut = np.zeros(fam.n_bonds, bool)
    if fam.n_bonds == 0 or len(segs) == 0:
        if check:
            _check_each_cuts(model, polylines, np.zeros(len(polylines), np.int64))
        return cut
    xa, xb = fam.x[fam.i], fam.x[fam.j]
    ib, js = _pairs(
        0.5 * (xa + xb),
        0.5 * fam.length,
        segs.mean(axis=1),
        0.5 * np.linalg.norm(segs[:, 1] - segs[:, 0], axis=1),
    )
    tol = 1e-6 * model.grid.dx
    sep = separates(xa[ib], xb[ib], segs[js, 0], segs[js, 1], tol)
    ib, js = ib[sep], js[sep]
    keep = ~_kink_touch(xa[ib], xb[ib], segs, owner, js, tol)
    cut[ib[keep]] = True
    if check:
        _check_each_cuts(model, polylines, np.bincount(owner[js[keep]], minlength=len(polylines)))
    return cut


def _check_each_cuts(model, polylines: Sequence, counts: np.ndarray) -> None:
    """Refuse, on every rank, a crack that cuts no bond (`counts`: this rank's cuts per crack)."""
    counts = model.comm.allreduce(np.asarray(counts, dtype=np.int64))
    message = None
    if np.any(counts == 0):  # the same on every rank (global counts)
        outline = model.boundary.segments.reshape(-1, 2)  # the whole body's, on every rank
        lo, hi = outline.min(axis=0), outline.max(axis=0)
        lo, hi = (np.where(np.abs(v) < 1e-9 * np.abs(hi - lo).max(), 0.0, v) for v in (lo, hi))  # -5e-20: 0
        k = int(np.flatnonzero(counts == 0)[0])
        line = np.asarray(polylines[k], dtype=float)
        message = (
            f"initial crack {k} (from {_fmt(line[0])} to {_fmt(line[-1])}) cuts no bond: it lies outside "
            f"the body (nodes from {_fmt(lo)} to {_fmt(hi)}; coordinates in the mesh's units?) or away "
            "from every bond"
        )
    raise_on_all(model.comm, message, PdcoupleError)


def _kink_touch(p, q, segs, owner, js, tol: float) -> np.ndarray:
    """Bond pq touched by crack segment js at a polyline vertex that does not cross it.

    A crack end touching a bond's interior cuts it (a tip, a mouth on an edge);
    an interior vertex of a polyline on the bond cuts it only where the polyline
    passes to the other side there, not at a kink whose two arms stay on one side.
    """
    out = np.zeros(len(js), bool)
    for end, step in ((0, -1), (1, 1)):  # the segment's start (neighbour before), its end (after)
        nb = js + step
        interior = (nb >= 0) & (nb < len(segs))
        interior[interior] = owner[nb[interior]] == owner[js[interior]]
        k = np.flatnonzero(interior & (side(p, q, segs[js, end], tol) == 0))
        far_own = side(p[k], q[k], segs[js[k], 1 - end], tol)  # this segment's other end
        far_next = side(p[k], q[k], segs[nb[k], end], tol)  # the neighbour's other end
        out[k] |= far_own * far_next >= 0  # both on one side (or on the line)
    return out


def no_fail_nodes(model, where) -> np.ndarray:
    """Owned nodes picked by the no-fail selectors `where` (one, or a sequence; collective).

    Refused on every rank: no selector at all, or one that selects no node (a
    mistyped selector would silently let bonds fail next to a clamp).
    """
    from .bcs import select_nodes

    if isinstance(where, (str, int)) or callable(where):  # one selector, not a sequence of them
        where = [where]
    where = list(where)
    if not where:
        raise BoundaryConditionError("no-fail zone: no selector given (a curve group or a predicate)")
    nodes = model.nodes
    picked = [select_nodes(model, w, f"no-fail zone {w!r}") for w in where]
    owned = [p[p < nodes.n_owned] for p in picked]
    empty = [w for w, p in zip(where, owned) if model.comm.allreduce(len(p)) == 0]
    raise_on_all(
        model.comm, f"no-fail zone {empty[0]!r} selects no node" if empty else None, BoundaryConditionError
    )
    return np.unique(np.concatenate(owned))


def no_fail_bonds(model, where: Sequence, distance: float) -> np.ndarray:
    """Bonds (local) with an end within `distance` of the nodes picked by `where`.

    Args:
        where: node selectors (curve group names or predicates, see
            :func:`pdcouple.bcs.select_nodes`).
        distance: e.g. one horizon.
    """
    return bonds_near(model, no_fail_nodes(model, where), distance)


def breakable_near_loads(model, constraints, no_fail: np.ndarray) -> str | None:
    """The warning (the same on every rank) if bonds that may break start from a PD node within
    one horizon of a node whose displacement is imposed non-zero, else None (collective).

    Bonds next to imposed displacements carry the largest stretches and fail there first
    (the pure PD demos keep them with a no-fail zone; an adaptive zone started next to the
    loaded nodes of a coarse cantilever broke them and the load rose 3.6 times, review).
    The message names the conditions of the loaded nodes those bonds start next to.
    """
    if model.family is None:
        return None
    imposed = constraints.values != 0.0
    loaded, first = np.unique(constraints.dofs[imposed] // 2, return_index=True)
    x, owner = _gather(model.comm, model.nodes.x[loaded], constraints.owner[imposed][first])
    if len(x) == 0:
        return None
    fam = model.family
    d, nearest = cKDTree(x).query(fam.x[fam.i], distance_upper_bound=model.horizon * (1 + 1e-9))
    near = np.isfinite(d) & ~no_fail
    counts = model.comm.allgather(int(np.count_nonzero(near)))
    if sum(counts) == 0:
        return None
    mine = np.flatnonzero(near)
    first = tuple(float(v) for v in fam.x[fam.i[mine[0]]]) if len(mine) else None
    first = next(f for f in model.comm.allgather(first) if f is not None)
    kinds = set().union(*model.comm.allgather({int(k) for k in owner[nearest[near]]}))
    labels = ", ".join(repr(constraints.labels[k]) for k in sorted(kinds))
    return (
        f"{sum(counts)} bonds that may break start within one horizon of nodes whose displacement "
        f"is imposed non-zero ({labels}; the first from the node at {_fmt(first)}; supports held at "
        "zero are not counted, though their bonds can fail too): they "
        "fail there first. Keep them with a no-fail zone (no_fail=([selector], horizon)) or keep "
        "the PD zone a horizon away"
    )


def interface_damage(model, damaged: np.ndarray, damage: np.ndarray, adaptive: bool = False) -> str | None:
    """The warning (the same on every rank) if the `damaged` bonds (local bond indices) include
    bonds from PD nodes to FEM nodes, else None (collective); `damage`: theirs (the largest is named).

    The coupling has no crack model on the FEM side: an element touching a PD node stays intact,
    so once the bonds across the interface fail the elements pull on their FEM nodes with nothing
    pulling back, the reactions stop balancing and the load rises (a review's plate pulled until
    its crack reached the interface: 161 such bonds broke in one step, the secant stiffness rose
    to 1.55 times the elastic one and the overall imbalance to 0.59).

    Args:
        model: the coupled model.
        damaged: local bond indices of the damaged bonds.
        damage: their damage (the largest is named; below 1 the note says softening only).
        adaptive: the zone grows (an AdaptiveProblem): advise smaller steps or a wider
            candidate region instead of a larger zone.
    """
    fam = model.family
    bonds = np.asarray(damaged, dtype=np.int64)
    to_fem = ~fam.is_pd[fam.j[bonds]]
    hit = bonds[to_fem]
    n = model.comm.allreduce(len(hit))
    if n == 0:
        return None
    local = np.asarray(damage, dtype=float)[to_fem]
    most = model.comm.allreduce(float(local.max()) if len(local) else 0.0, op=MPI.MAX)
    ends = np.concatenate([fam.x[fam.i[hit]], fam.x[fam.j[hit]]], axis=1)  # (xi, yi, xj, yj)
    first = ends[np.lexsort(ends.T[::-1])[0]] if len(hit) else None  # the same on any partition
    first = min(tuple(f) for f in model.comm.allgather(first) if f is not None)
    i, j = np.array(first[:2]), np.array(first[2:])
    what = "bonds from PD nodes to FEM nodes are" if n > 1 else "bond from a PD node to a FEM node is"
    # softening alone (a bond 2 % damaged where the zone's edge met a hole's free edge: no crack
    # near, a fresh user took the warning for one)
    soft = (
        " (softening only, no bond there broken: if no crack is near, the zone's edge meets a stress "
        "concentration, such as a free edge at a hole; let the zone wrap it)"
        if most < 1.0
        else ""
    )
    # 0.99995 is not broken: "largest damage 1" beside "no bond there broken" read as a contradiction
    largest = f"{most:.3g}" if most >= 1.0 or f"{most:.3g}" != "1" else "just under 1"
    advice = (
        "The zone did not grow ahead of the damage: take smaller load steps (the damage outran the "
        "growth within a step) or widen the candidate region, where the growth stops"
        if adaptive
        else "Extend the PD zone beyond where the crack can go, or let it grow "
        "(pdcouple.adaptive.AdaptiveProblem)"
    )
    return (
        f"{n} {what} damaged (the first from the PD node at {_fmt(i)} to the FEM node at {_fmt(j)}; "
        f"the largest damage {largest}): damage has reached the PD-FEM interface{soft}, where the "
        "elements stay intact, so the reactions no longer balance and the load is overestimated "
        f"from here on (it may even change sign). {advice}"
    )


def bonds_near(model, own: np.ndarray, distance: float) -> np.ndarray:
    """Bonds (local) with an end within `distance` of the owned nodes `own` of any rank (collective)."""
    check_positive("no_fail distance", distance, strict=False)  # on every rank, before any gather
    fam, nodes = model.family, model.nodes
    (x,) = _gather(model.comm, nodes.x[own])
    mask = np.zeros(fam.n_bonds, bool)
    if fam.n_bonds == 0:
        return mask
    tree = cKDTree(x)
    r = distance * (1 + 1e-9) + 1e-9 * model.grid.dx  # the bound is exclusive: 0 kept nothing
    for end in (fam.x[fam.i], fam.x[fam.j]):
        d, _ = tree.query(end, distance_upper_bound=r)
        mask |= np.isfinite(d)
    return mask
