"""The body's outline: point-in-body tests, bond visibility, segment crossings.

The boundary facets of the distributed mesh are gathered on every rank (a 2D
outline is small), so every rank can decide for any point or bond whether it
lies in the body. Bonds must "see" each other through the body: a bond whose
segment leaves the body (across a notch or a hole, around a re-entrant corner)
is not created.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def cross2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def segments_cross(p, q, a, b, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Intersections of segments pq with segments ab (arrays of equal length).

    A point closer than `tol` to the other segment's line counts as on it.

    Returns:
        proper: the two segments cross at a single point interior to both.
        touch: they meet in some other way (an end point on the other segment,
            or collinear overlap).
    """
    d, e = q - p, b - a
    o1, o2 = cross2(d, a - p), cross2(d, b - p)
    o3, o4 = cross2(e, p - a), cross2(e, q - a)
    ld = tol * np.linalg.norm(d, axis=-1)
    le = tol * np.linalg.norm(e, axis=-1)
    s1 = np.where(np.abs(o1) <= ld, 0, np.sign(o1))
    s2 = np.where(np.abs(o2) <= ld, 0, np.sign(o2))
    s3 = np.where(np.abs(o3) <= le, 0, np.sign(o3))
    s4 = np.where(np.abs(o4) <= le, 0, np.sign(o4))
    proper = (s1 * s2 < 0) & (s3 * s4 < 0)
    straddle_ab = (s1 * s2 <= 0) & (s3 * s4 <= 0)
    collinear = (s1 == 0) & (s2 == 0)
    if np.any(collinear):
        t = np.stack([_param(p, d, a), _param(p, d, b)], axis=-1)
        overlap = (t.max(axis=-1) >= -1e-12) & (t.min(axis=-1) <= 1 + 1e-12)
        straddle_ab = np.where(collinear, overlap, straddle_ab)
    return proper, straddle_ab & ~proper


def _param(p, d, x):
    return np.einsum("...i,...i->...", x - p, d) / np.einsum("...i,...i->...", d, d)


# the length units labels can name, in metres (CoupledModel(length_unit=...): labels only)
LENGTH_UNITS = {"km": 1e3, "m": 1.0, "cm": 1e-2, "mm": 1e-3, "um": 1e-6, "nm": 1e-9}


class Boundary:
    """Outline of the body as a set of segments, identical on every rank.

    Args:
        segments: (m, 2, 2) end points of the boundary facets.
        tol: length below which a point counts as on the boundary.
    """

    def __init__(self, segments: np.ndarray, tol: float):
        self.segments = np.asarray(segments, dtype=float).reshape(-1, 2, 2)
        self.tol = float(tol)
        mid = self.segments.mean(axis=1)
        half = 0.5 * np.linalg.norm(self.segments[:, 1] - self.segments[:, 0], axis=1)
        self._half = float(half.max()) if len(half) else 0.0
        self._tree = cKDTree(mid) if len(mid) else None
        self._strips = _Strips(self.segments)

    def near_pairs(self, points: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """(point, segment) index pairs with the segment within `radius` of the point."""
        if self._tree is None or len(points) == 0:
            return np.zeros(0, int), np.zeros(0, int)
        pairs = cKDTree(points).sparse_distance_matrix(self._tree, radius + self._half, output_type="ndarray")
        return pairs["i"].astype(np.int64), pairs["j"].astype(np.int64)

    def on_boundary(self, points: np.ndarray) -> np.ndarray:
        points = np.asarray(points, dtype=float).reshape(-1, 2)
        on = np.zeros(len(points), dtype=bool)
        ip, js = self.near_pairs(points, self.tol)
        if len(ip):
            a, b = self.segments[js, 0], self.segments[js, 1]
            t = np.clip(_param(a, b - a, points[ip]), 0.0, 1.0)
            dist = np.linalg.norm(a + t[:, None] * (b - a) - points[ip], axis=1)
            on[ip[dist <= self.tol]] = True
        return on

    def contains(self, points: np.ndarray) -> np.ndarray:
        """True for points inside the body or on its boundary."""
        points = np.asarray(points, dtype=float).reshape(-1, 2)
        inside = self.on_boundary(points)
        rest = np.flatnonzero(~inside)
        # A +x ray in line with a horizontal boundary edge is ambiguous: the edge's end
        # points differ in y by round-off (differently on each rank). Cast it from the
        # point moved up by tol/2, on the same side of the boundary (farther than tol).
        inside[rest] = self._strips.odd_crossings(points[rest] + np.array([0.0, 0.5 * self.tol]))
        return inside

    def visible(self, xa: np.ndarray, xb: np.ndarray) -> np.ndarray:
        """True where the segment xa-xb stays within the (closed) body.

        A segment that properly crosses a boundary facet leaves the body. One
        that only touches the boundary (at vertices, along facets, at its own
        ends) is cut at the touching points; it leaves the body iff the middle
        of one of its pieces lies outside.
        """
        xa, xb = np.asarray(xa, float).reshape(-1, 2), np.asarray(xb, float).reshape(-1, 2)
        ok = np.ones(len(xa), dtype=bool)
        if self._tree is None or len(xa) == 0:
            return ok
        mid, half = 0.5 * (xa + xb), 0.5 * np.linalg.norm(xb - xa, axis=1)
        ib, js = self.near_pairs(mid, float(half.max()) + self.tol)
        if len(ib) == 0:
            return ok
        p, q = xa[ib], xb[ib]
        a, b = self.segments[js, 0], self.segments[js, 1]
        proper, touch = segments_cross(p, q, a, b, self.tol)
        ok[ib[proper]] = False
        # Pieces between touching points: t = 0, 1 for every candidate bond, plus
        # the parameters of facet end points lying on the bond.
        cand = np.unique(ib[~proper])
        cand = cand[ok[cand]]
        params = [np.column_stack([cand, np.zeros(len(cand))]), np.column_stack([cand, np.ones(len(cand))])]
        sel = touch & ok[ib]
        d = q[sel] - p[sel]
        for end in (a[sel], b[sel]):
            t = _param(p[sel], d, end)
            dist = np.abs(cross2(d, end - p[sel])) / np.linalg.norm(d, axis=1)
            keep = (dist <= self.tol) & (t > 0) & (t < 1)
            params.append(np.column_stack([ib[sel][keep], t[keep]]))
        tab = np.concatenate(params)
        tab = tab[np.lexsort((tab[:, 1], tab[:, 0]))]
        same = tab[1:, 0] == tab[:-1, 0]
        bond = tab[1:, 0][same].astype(np.int64)
        tm = 0.5 * (tab[1:, 1] + tab[:-1, 1])[same]
        pts = xa[bond] + tm[:, None] * (xb[bond] - xa[bond])
        out = ~self.contains(pts)
        ok[bond[out]] = False
        return ok


class _Strips:
    """Ray casting (+x direction) with the segments binned in horizontal strips."""

    def __init__(self, segments: np.ndarray, nbins: int | None = None):
        self.seg = segments
        if len(segments) == 0:
            self.edges = None
            return
        y = segments[:, :, 1]
        self.ymin, self.ymax = float(y.min()), float(y.max())
        n = nbins or max(1, min(2048, len(segments) // 4))
        self.edges = np.linspace(self.ymin, self.ymax, n + 1)
        lo = np.clip(np.searchsorted(self.edges, y.min(axis=1), "right") - 1, 0, n - 1)
        hi = np.clip(np.searchsorted(self.edges, y.max(axis=1), "right") - 1, 0, n - 1)
        counts = hi - lo + 1
        seg_ids = np.repeat(np.arange(len(segments)), counts)
        bins = np.repeat(lo, counts) + (
            np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
        )
        order = np.argsort(bins, kind="stable")
        self.bin_seg = seg_ids[order]
        self.bin_ptr = np.searchsorted(bins[order], np.arange(n + 1))
        self.n = n

    def odd_crossings(self, pts: np.ndarray) -> np.ndarray:
        res = np.zeros(len(pts), dtype=bool)
        if self.edges is None or len(pts) == 0:
            return res
        pb = np.searchsorted(self.edges, pts[:, 1], "right") - 1
        valid = (pts[:, 1] >= self.ymin) & (pts[:, 1] <= self.ymax)
        for b in np.unique(pb[valid]):
            b = min(int(b), self.n - 1)
            ip = np.flatnonzero(valid & (np.minimum(pb, self.n - 1) == b))
            s = self.seg[self.bin_seg[self.bin_ptr[b] : self.bin_ptr[b + 1]]]
            x0, y0, x1, y1 = s[:, 0, 0], s[:, 0, 1], s[:, 1, 0], s[:, 1, 1]
            px, py = pts[ip, 0][:, None], pts[ip, 1][:, None]
            straddle = (y0 > py) != (y1 > py)
            with np.errstate(divide="ignore", invalid="ignore"):
                xc = x0 + (py - y0) * (x1 - x0) / (y1 - y0)
            res[ip] = (np.count_nonzero(straddle & (px < xc), axis=1) % 2) == 1
        return res


def side(p, q, x, tol: float) -> np.ndarray:
    """-1, 0 or 1: the side of line pq that x lies on (0: within `tol` of the line)."""
    d = q - p
    o = cross2(d, x - p)
    return np.where(np.abs(o) <= tol * np.linalg.norm(d, axis=-1), 0, np.sign(o))


def separates(p, q, a, b, tol: float) -> np.ndarray:
    """True where segment ab separates the end points of pq.

    p and q lie strictly on opposite sides of the line ab (farther than
    `tol`), and a and b are on opposite sides of line pq or on it. A bond whose
    end point lies on a crack is therefore not cut; one whose interior the
    crack touches (at its tip) is.
    """
    e = b - a
    le = tol * np.linalg.norm(e, axis=-1)
    o3, o4 = cross2(e, p - a), cross2(e, q - a)
    s1, s2 = side(p, q, a, tol), side(p, q, b, tol)
    strict = (np.abs(o3) > le) & (np.abs(o4) > le) & (np.sign(o3) != np.sign(o4))
    return strict & (s1 * s2 <= 0)
