"""Initial cracks (polylines that cut bonds) and zones where bonds never fail."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial import cKDTree

from . import _dolfinx as dfx
from .errors import PdcoupleError, raise_on_all
from .family import _gather
from .geometry import segments_cross, separates
from .nodes import _fmt


def _segments(polylines: Sequence) -> tuple[np.ndarray, np.ndarray]:
    """All crack segments (m, 2, 2) and the polyline each belongs to."""
    segs, owner = [], []
    for k, line in enumerate(polylines):
        pts = np.asarray(line, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise PdcoupleError(f"crack {k} must be a polyline of at least two (x, y) points")
        if not np.all(np.isfinite(pts)):
            raise PdcoupleError(f"crack {k} has non-finite coordinates")
        segs.append(np.stack([pts[:-1], pts[1:]], axis=1))
        owner.append(np.full(len(pts) - 1, k))
    if not segs:
        return np.zeros((0, 2, 2)), np.zeros(0, int)
    return np.concatenate(segs), np.concatenate(owner)


def _pairs(mid_a, half_a, mid_b, half_b):
    if len(mid_a) == 0 or len(mid_b) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    r = float(half_a.max()) + float(half_b.max())
    pairs = cKDTree(mid_a).sparse_distance_matrix(cKDTree(mid_b), r * (1 + 1e-9), output_type="ndarray")
    return pairs["i"].astype(np.int64), pairs["j"].astype(np.int64)


def check_crack_path(model, polylines: Sequence) -> None:
    """Refuse a crack that crosses a FEM element (the continuum cannot open there)."""
    segs, owner = _segments(polylines)
    nodes = model.nodes
    n_own = dfx.num_owned(model.domain.mesh, 2)
    fem = np.flatnonzero(model.fem_cells[:n_own])
    message = None
    if model.family is None and len(segs):
        message = "an initial crack needs a PD zone (the model is pure FEM)"
    elif len(fem) and len(segs):
        xc = nodes.x[nodes.cells[fem]]  # (n, k, 2)
        centre = xc.mean(axis=1)
        radius = np.linalg.norm(xc - centre[:, None], axis=2).max(axis=1)
        smid = segs.mean(axis=1)
        shalf = 0.5 * np.linalg.norm(segs[:, 1] - segs[:, 0], axis=1)
        ic, js = _pairs(centre, radius, smid, shalf)
        hit = _crosses_cell(xc[ic], segs[js], model.domain.cell_type, 1e-6 * model.grid.dx)
        if np.any(hit):
            k = np.flatnonzero(hit)[0]
            message = (
                f"initial crack {owner[js[k]]} crosses the FEM element centred at {_fmt(centre[ic[k]])}: "
                "a crack may only run through the PD zone, where bonds can break (enlarge the PD zone)"
            )
    raise_on_all(model.comm, message, PdcoupleError)


def _crosses_cell(xc: np.ndarray, segs: np.ndarray, cell_type: str, tol: float) -> np.ndarray:
    order = [0, 1, 3, 2] if cell_type == "quadrilateral" else [0, 1, 2]
    poly = xc[:, order]
    hit = np.zeros(len(xc), bool)
    for k in range(len(order)):
        a, b = poly[:, k], poly[:, (k + 1) % len(order)]
        proper, _ = segments_cross(segs[:, 0], segs[:, 1], a, b, tol)
        hit |= proper
    return hit


def crack_cuts(model, polylines: Sequence) -> np.ndarray:
    """Bonds (local) whose end points an initial crack separates."""
    fam = model.family
    segs, _ = _segments(polylines)
    cut = np.zeros(fam.n_bonds, bool)
    if fam.n_bonds == 0 or len(segs) == 0:
        return cut
    xa, xb = fam.x[fam.i], fam.x[fam.j]
    ib, js = _pairs(0.5 * (xa + xb), 0.5 * fam.length, segs.mean(axis=1),
                    0.5 * np.linalg.norm(segs[:, 1] - segs[:, 0], axis=1))
    sep = separates(xa[ib], xb[ib], segs[js, 0], segs[js, 1], 1e-6 * model.grid.dx)
    cut[ib[sep]] = True
    return cut


def no_fail_bonds(model, where: Sequence, distance: float) -> np.ndarray:
    """Bonds (local) with an end within `distance` of the nodes picked by `where`.

    Args:
        where: node selectors (curve group names or predicates, see
            :func:`pdcouple.bcs.select_nodes`).
        distance: e.g. one horizon.
    """
    from .bcs import select_nodes

    fam, nodes = model.family, model.nodes
    picked = [select_nodes(model, w) for w in where]
    own = np.unique(np.concatenate(picked)) if picked else np.zeros(0, int)
    own = own[own < nodes.n_owned]
    (x,) = _gather(model.comm, nodes.x[own])
    mask = np.zeros(fam.n_bonds, bool)
    if len(x) == 0 or fam.n_bonds == 0:
        return mask
    tree = cKDTree(x)
    r = distance * (1 + 1e-9)
    for end in (fam.x[fam.i], fam.x[fam.j]):
        d, _ = tree.query(end, distance_upper_bound=r)
        mask |= np.isfinite(d)
    return mask
