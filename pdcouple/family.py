"""PD families: which nodes each PD node is bonded to, and with what partial volume.

On the regular grid every family is the same set of grid offsets (the
*template*), so the partial volume ``beta`` of a bond depends only on its
offset. A family is complete when every template position that lies inside the
body and is visible through it holds a mesh node; anything else (a band
narrower than the horizon, a coarse or unstructured mesh inside the horizon)
is refused with the node and the position named.

Bonds are *directed*: the bond i -> j belongs to PD node i and writes row i
only. A PD-PD pair therefore appears twice (once in each family), a PD-FEM pair
once. Each rank holds the bonds of the PD nodes it owns; family nodes owned by
other ranks become extra ghosts of an extended index map.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from . import _dolfinx as dfx
from .errors import FamilyError, choose, raise_on_all
from .geometry import Boundary, cross2
from .nodes import Grid, Nodes, _fmt

RULES = ("exact", "linear", "none")
_KEY = np.int64(1) << np.int64(31)
_SHIFT = np.int64(1) << np.int64(30)


# --- partial volumes ----------------------------------------------------------------
def _sector(u: np.ndarray, v: np.ndarray, r: float) -> np.ndarray:
    return 0.5 * r * r * np.arctan2(cross2(u, v), np.einsum("...i,...i->...", u, v))


def _disc_triangle(a: np.ndarray, b: np.ndarray, r: float) -> np.ndarray:
    """Signed area of disc(0, r) intersected with the triangle (0, a, b)."""
    d = b - a
    qa = np.einsum("...i,...i->...", d, d)
    qb = np.einsum("...i,...i->...", a, d)
    qc = np.einsum("...i,...i->...", a, a) - r * r
    disc = qb * qb - qa * qc
    sq = np.sqrt(np.maximum(disc, 0.0))
    t1 = np.where(disc > 0, (-qb - sq) / qa, 1.0)
    t2 = np.where(disc > 0, (-qb + sq) / qa, 1.0)
    p1 = a + np.clip(t1, 0.0, 1.0)[..., None] * d
    p2 = a + np.clip(t2, 0.0, 1.0)[..., None] * d
    return _sector(a, p1, r) + 0.5 * cross2(p1, p2) + _sector(p2, b, r)


def disc_square_area(centres: np.ndarray, r: float) -> np.ndarray:
    """Exact area of disc(0, r) intersected with unit squares centred at `centres`."""
    c = np.asarray(centres, dtype=float).reshape(-1, 2)
    corners = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])
    v = c[:, None, :] + corners[None]
    return sum(_disc_triangle(v[:, k], v[:, (k + 1) % 4], r) for k in range(4))


def partial_volume(offsets: np.ndarray, horizon_factor: float, rule: str = "exact") -> np.ndarray:
    """Fraction beta of the grid cell at `offsets` (units of dx) inside the horizon.

    Rules: ``exact`` (area of the circle/cell intersection), ``linear``
    (1 up to delta - dx/2, linear to 0 at delta + dx/2), ``none`` (1 within delta).
    """
    choose("partial_volume", rule, RULES)
    m = float(horizon_factor)
    L = np.linalg.norm(np.asarray(offsets, dtype=float).reshape(-1, 2), axis=1)
    if rule == "exact":
        # |offset|: the area is the same for o and -o, so bonds i->j and j->i get the same beta bit for bit
        return np.clip(disc_square_area(np.abs(np.asarray(offsets, dtype=float)), m), 0.0, 1.0)
    if rule == "linear":
        return np.clip(m + 0.5 - L, 0.0, 1.0)
    return (L <= m + 1e-12).astype(float)


@dataclass(frozen=True)
class Template:
    """Grid offsets of a complete family and their bond geometry (units of dx)."""

    offsets: np.ndarray  # (T, 2) int
    beta: np.ndarray  # (T,)
    length: np.ndarray  # (T,) |offset|
    direction: np.ndarray  # (T, 2) unit vectors
    opposite: np.ndarray  # (T,) index of -offset
    factor: np.ndarray | None = None  # (T,) bond stiffness correction, None = 1

    @classmethod
    def make(cls, horizon_factor: float, rule: str, correct: bool = False) -> Template:
        n = int(np.ceil(horizon_factor + 1.0))
        a, b = np.meshgrid(np.arange(-n, n + 1), np.arange(-n, n + 1), indexing="ij")
        off = np.column_stack([a.ravel(), b.ravel()])
        off = off[np.any(off != 0, axis=1)]
        # beta from the canonical offset (|a| >= |b| >= 0): exactly symmetric in i, j.
        canon = np.sort(np.abs(off), axis=1)[:, ::-1]
        beta = partial_volume(canon, horizon_factor, rule)
        keep = beta > 1e-12
        off, beta = off[keep], beta[keep]
        length = np.linalg.norm(off, axis=1)
        e = off / length[:, None]
        factor = moment_correction(beta, length, e, horizon_factor) if correct else None
        key = _keys(off)
        order = np.argsort(key)
        opposite = order[np.searchsorted(key[order], _keys(-off))]
        return cls(off.astype(np.int64), beta, length, e, opposite, factor)

    @property
    def reach(self) -> float:
        return float(self.length.max())


def moment_correction(beta: np.ndarray, length: np.ndarray, e: np.ndarray, m: float) -> np.ndarray:
    """Bond factors g = a + b (e_x^4 + e_y^4) matching the horizon's fourth moment.

    The elastic response of a full family, for linear and for quadratic
    fields alike, is set by the moment M = sum_j g beta L e e e e; the
    continuum value is the integral over the horizon disc (units of dx):
    M_xxxx = pi m^3 / 4, M_xxyy = pi m^3 / 12. On the square grid the
    discrete sum has cubic symmetry and misses both by a few percent, which
    makes PD a slightly stiffer, slightly anisotropic material: harmless in a
    patch test, but seen in bending and in the overall equilibrium of the
    coupling. Two cubic-symmetric factors fix both components exactly.
    """
    q = e[:, 0] ** 4 + e[:, 1] ** 4
    w = beta * length
    xxxx, xxyy = e[:, 0] ** 4, e[:, 0] ** 2 * e[:, 1] ** 2
    A = np.array([[w @ xxxx, w @ (q * xxxx)], [w @ xxyy, w @ (q * xxyy)]])
    a, b = np.linalg.solve(A, np.array([np.pi * m**3 / 4.0, np.pi * m**3 / 12.0]))
    return a + b * q


# Relative error of a full family's elastic constants beyond which a model warns: 2 % and
# -1 % at m = 3 (exact partial volumes), 5 % at m = 2, 30 % and -57 % at m = 1.
MOMENT_TOLERANCE = 0.10


def elastic_moment_error(tmpl: Template, horizon_factor: float) -> tuple[float, float]:
    """Relative errors of a full family's fourth moments against the horizon disc's.

    M_xxxx and M_xxyy (see :func:`moment_correction`, its factors included) set the
    elastic constants C11 and C12 = C66 of bond-based PD; the continuum values for which
    the micromodulus is derived are pi m^3 / 4 and pi m^3 / 12.
    """
    m = float(horizon_factor)
    w = tmpl.beta * tmpl.length * (1.0 if tmpl.factor is None else tmpl.factor)
    ex, ey = tmpl.direction.T
    return float(w @ ex**4 / (np.pi * m**3 / 4.0) - 1.0), float(
        w @ (ex * ey) ** 2 / (np.pi * m**3 / 12.0) - 1.0
    )


# --- families -------------------------------------------------------------------------
@dataclass
class Family:
    """Directed bonds of the PD nodes owned by this rank, sorted by ``i``.

    Attributes:
        i: local owned PD node of each bond.
        j: local node of the other end, in the extended numbering.
        kind: template index of each bond (gives beta, length, direction).
        template: the family template.
        grid: the PD grid.
        horizon: delta = m * dx.
        imap: extended index map (the space's nodes plus bond-family ghosts).
        x, is_pd, global_index: per extended local node.
        n_cut_invisible: bonds dropped because they leave the body (this rank).
    """

    i: np.ndarray
    j: np.ndarray
    kind: np.ndarray
    template: Template
    grid: Grid
    horizon: float
    imap: object
    x: np.ndarray
    is_pd: np.ndarray
    global_index: np.ndarray
    n_cut_invisible: int = 0

    @property
    def n_bonds(self) -> int:
        return len(self.i)

    @property
    def beta(self) -> np.ndarray:
        return self.template.beta[self.kind]

    @property
    def length(self) -> np.ndarray:
        return self.template.length[self.kind] * self.grid.dx

    @property
    def direction(self) -> np.ndarray:
        return self.template.direction[self.kind]

    @property
    def factor(self) -> np.ndarray:
        """Bond stiffness correction (ones without the moment correction)."""
        f = self.template.factor
        return np.ones(self.n_bonds) if f is None else f[self.kind]

    @property
    def n_ext(self) -> int:
        return len(self.x)


def _keys(index: np.ndarray) -> np.ndarray:
    return (index[..., 0] + _SHIFT) * _KEY + (index[..., 1] + _SHIFT)


def _gather(comm, *arrays):
    if comm.size == 1:
        return arrays
    parts = comm.allgather(arrays)
    return tuple(np.concatenate([p[k] for p in parts]) for k in range(len(arrays)))


def build_family(
    nodes: Nodes,
    grid: Grid,
    horizon_factor: float,
    boundary: Boundary,
    rule: str,
    comm,
    correct: bool = False,
) -> Family:
    """Find the families of the owned PD nodes, checking they are complete.

    Args:
        correct: apply :func:`moment_correction` to the bond stiffness.
    """
    tmpl = Template.make(horizon_factor, rule, correct)
    dx, n_own = grid.dx, nodes.n_owned
    # a margin of the grid's own tolerance (off_grid's 1e-6 dx): the nodes' coordinates are exact to
    # their last bits only, 1.4e-9 dx at 100 m from the origin with dx = 1e-5 m, where 1e-9 of the
    # reach left a family's farthest members out ("no mesh node at grid position", fresh user)
    reach = (tmpl.reach + 1e-6) * dx
    pd_own = nodes.pd_owned
    (x_pd_all,) = _gather(comm, nodes.x[pd_own])

    # Family candidates: owned nodes within reach of some PD node.
    dist, _ = cKDTree(x_pd_all).query(nodes.x[:n_own], distance_upper_bound=reach)
    cand = np.flatnonzero(np.isfinite(dist))
    off = cand[grid.off_grid(nodes.x[cand])]
    owner = _family_cell_owner(grid, tmpl, x_pd_all, nodes.x[off])
    message = key = None
    if np.any(owner >= 0):
        hits = np.flatnonzero(owner >= 0)
        first = hits[np.argmin(nodes.gmsh_tag[off[hits]])]  # by tag: the same node on any rank count
        k, x_i = off[first], x_pd_all[owner[first]]
        key = int(nodes.gmsh_tag[k])
        distance = np.linalg.norm(nodes.x[k] - x_i) / dx
        message = (
            f"node {nodes.gmsh_tag[k]} (gmsh node tag) at {_fmt(nodes.x[k])} lies in a family cell of "
            f"PD node at {_fmt(x_i)} ({distance:.3f} dx from it) but is not on the PD grid "
            f"(dx = {dx:.6g}, origin {_fmt(grid.origin)}): the mesh must be a regular grid over the PD "
            f"zone and a band of at least one horizon ({horizon_factor:g} dx) around it, to the farthest "
            f"family cell ({tmpl.reach:.3f} dx)"
        )
    raise_on_all(comm, message, FamilyError, key)
    cand = cand[~grid.off_grid(nodes.x[cand])]  # the rest lie in no family cell: never a member

    g_c, x_c, pd_c, tag_c = _gather(
        comm, nodes.global_index[cand], nodes.x[cand], nodes.is_pd[cand], nodes.gmsh_tag[cand]
    )
    keys = _keys(grid.index(x_c))
    order = np.argsort(keys, kind="stable")
    keys, g_c, x_c, pd_c, tag_c = keys[order], g_c[order], x_c[order], pd_c[order], tag_c[order]
    dup = np.flatnonzero(keys[1:] == keys[:-1])
    message = None
    if len(dup):
        a, b = tag_c[dup[0]], tag_c[dup[0] + 1]
        message = f"two mesh nodes ({a}, {b}) at the same grid position {_fmt(x_c[dup[0]])}"
    raise_on_all(comm, message, FamilyError)

    ix = grid.index(nodes.x[pd_own])
    q = _keys(ix[:, None, :] + tmpl.offsets[None, :, :])
    pos = np.minimum(np.searchsorted(keys, q), max(len(keys) - 1, 0))
    found = keys[pos] == q if len(keys) else np.zeros(q.shape, bool)
    message, key = _missing_message(nodes, grid, tmpl, boundary, pd_own, ix, found)
    raise_on_all(comm, message, FamilyError, key)

    bi, bt = np.nonzero(found)
    src = pos[bi, bt]
    i_loc = pd_own[bi]
    visible = _visible(boundary, nodes.x[pd_own], bi, x_c[src], reach)
    i_loc, src, bt = i_loc[visible], src[visible], bt[visible]
    n_invisible = int(np.count_nonzero(~visible))
    return _extend(nodes, grid, tmpl, horizon_factor * dx, i_loc, src, bt, g_c, x_c, pd_c, n_invisible, comm)


def _visible(
    boundary: Boundary, x_pd: np.ndarray, bi: np.ndarray, xb: np.ndarray, reach: float
) -> np.ndarray:
    """Visibility of bonds from PD node bi (coordinates x_pd[bi]) to xb.

    Only bonds of PD nodes within reach of the boundary can leave the body:
    the near-boundary search runs over the PD nodes, not over every bond.
    """
    ok = np.ones(len(bi), dtype=bool)
    if len(bi) == 0:
        return ok
    ip, _ = boundary.near_pairs(x_pd, reach + boundary.tol)
    near = np.zeros(len(x_pd), dtype=bool)
    near[ip] = True
    test = np.flatnonzero(near[bi])
    if len(test):
        ok[test] = boundary.visible(x_pd[bi[test]], xb[test])
    return ok


def _family_cell_owner(grid, tmpl: Template, x_pd: np.ndarray, x: np.ndarray) -> np.ndarray:
    """For each point x, the nearest PD node (index into x_pd) in one of whose family cells it
    lies, or -1; ties go to the lowest coordinates, so that the error names the same PD node
    whatever the order of x_pd (gathered from the ranks: 1 and 2 ranks named different ones).

    A point lies in the cell (dx square) of its nearest grid position; that cell
    belongs to PD node i's family when the offset from i is a template offset.
    An off-grid node there means the mesh is not the regular grid the family
    needs; off-grid nodes beyond every family cell are fine (a coarser mesh).
    """
    out = np.full(len(x), -1, dtype=np.int64)
    if len(x) == 0 or len(x_pd) == 0:
        return out
    near = cKDTree(x_pd).query_ball_point(x, (tmpl.reach + 0.75) * grid.dx)
    k = np.repeat(np.arange(len(x)), [len(n) for n in near])
    i = np.fromiter((j for n in near for j in n), dtype=np.int64, count=len(k))
    member = np.isin(_keys(grid.index(x[k]) - grid.index(x_pd[i])), _keys(tmpl.offsets))
    k, i = k[member], i[member]
    d = np.linalg.norm(x[k] - x_pd[i], axis=1)
    order = np.lexsort((x_pd[i, 1], x_pd[i, 0], d, k))
    k, i = k[order], i[order]
    first = np.r_[True, k[1:] != k[:-1]] if len(k) else np.zeros(0, bool)
    out[k[first]] = i[first]
    return out


def _missing_message(nodes, grid, tmpl, boundary, pd_own, ix, found) -> tuple[str | None, tuple | None]:
    """The error for the first PD node (by gmsh tag, then template offset) missing a family member
    inside the body, and that (tag, offset) as its key; (None, None) if none is."""
    mi, mt = np.nonzero(~found)
    if len(mi) == 0:
        return None, None
    pts = grid.point(ix[mi] + tmpl.offsets[mt])
    inside = boundary.contains(pts)
    bad = np.flatnonzero(inside)
    if len(bad):
        bad = bad[boundary.visible(nodes.x[pd_own[mi[bad]]], pts[bad])]
    if len(bad) == 0:
        return None, None
    k = bad[np.lexsort((mt[bad], nodes.gmsh_tag[pd_own[mi[bad]]]))[0]]
    node = pd_own[mi[k]]
    return (
        f"incomplete family: PD node {nodes.gmsh_tag[node]} (gmsh node tag) at {_fmt(nodes.x[node])} has "
        f"no mesh node at grid position {_fmt(pts[k])} (offset {tuple(map(int, tmpl.offsets[mt[k]]))} dx), "
        f"which lies inside the body within the horizon; the mesh must be a regular grid of spacing "
        f"{grid.dx:.6g} over at least one horizon around the PD zone (band too narrow or mesh coarsened "
        f"too early)"
    ), (int(nodes.gmsh_tag[node]), int(mt[k]))


def extended_numbering(nodes, j_glob: np.ndarray, comm) -> tuple[np.ndarray, np.ndarray, object]:
    """Local numbers of family members given by global number, past the mesh's ghosts where needed.

    Members no rank-local node holds (bonds reach beyond dolfinx's one-cell ghost
    layer) become extra ghosts numbered after ``nodes.n_local`` in global order.

    Returns:
        (local numbers of `j_glob`, the extra ghosts' global numbers, the index
        map of owned + ghosts + extra ghosts).
    """
    j_loc = nodes.to_local(j_glob)
    extra = np.unique(j_glob[j_loc < 0])
    if len(extra):
        j_loc[j_loc < 0] = nodes.n_local + np.searchsorted(extra, j_glob[j_loc < 0])
    imap = nodes.imap
    if comm.size > 1:
        ghosts = np.concatenate([nodes.global_index[nodes.n_owned :], extra])
        owners = np.concatenate([nodes.owner[nodes.n_owned :], nodes.owner_of(extra)])
        imap = dfx.new_index_map(comm, nodes.n_owned, ghosts, owners)
    return j_loc, extra, imap


def _extend(nodes, grid, tmpl, horizon, i_loc, src, kind, g_c, x_c, pd_c, n_invisible, comm) -> Family:
    j_loc, extra, imap = extended_numbering(nodes, g_c[src], comm)
    pos_extra = np.zeros(0, dtype=np.int64)
    if len(extra):  # g_c is sorted by grid key, not by global number
        by_g = np.argsort(g_c)
        pos_extra = by_g[np.searchsorted(g_c[by_g], extra)]
    x = np.concatenate([nodes.x, x_c[pos_extra]])
    is_pd = np.concatenate([nodes.is_pd, pd_c[pos_extra]])
    gidx = np.concatenate([nodes.global_index, extra])
    return Family(
        i_loc.astype(np.int32),
        j_loc.astype(np.int32),
        kind.astype(np.int32),
        tmpl,
        grid,
        horizon,
        imap,
        x,
        is_pd,
        gidx,
        n_invisible,
    )
