"""The path of a grown crack, traced along the ridge of the node damage.

A crack leaves damaged PD nodes on both sides of it, in a band about two node
rows wide (node damage phi of about 0.3 to 0.5 next to a straight crack). The
tracer walks that band from a start point, usually the tip of the initial
crack: each step goes `step` (no further than that centre) towards the
damage-weighted centre of the damaged nodes ahead, within ``2 step`` and
``max_turn`` of the current direction (the first step, where a crack kinks,
in the whole half plane ahead). So the path follows a crack that kinks or
curves, and it stops where no damaged node lies ahead. Where a crack branches
it follows the branch with more damage ahead.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.spatial import cKDTree

from .cracks import crack_polylines
from .errors import PdcoupleError, check_positive, raise_on_all
from .geometry import Boundary
from .io import gather_nodes


def crack_path(
    model,
    damage: np.ndarray,
    start,
    direction=None,
    *,
    threshold: float = 0.3,
    step: float | None = None,
    max_turn: float = 60.0,
    stop_at: Sequence = (),
    max_length: float | None = None,
) -> np.ndarray:
    """Polyline of a crack from `start` along the ridge of `damage` (collective).

    Args:
        model: the :class:`~pdcouple.model.CoupledModel`.
        damage: node damage, (n_local,) or (n_owned,) values (``problem.node_damage()``;
            with a softening law ``problem.node_damage(softening=True)``: a softening bond
            counts as intact until it breaks, and a plate cut by softened bonds traced 0.5 mm).
        start: (x, y) where the crack starts, say the tip of the initial crack.
        direction: (dx, dy) of the first step; ``None``: towards the damage-weighted
            centre of the damaged nodes within two steps of `start`. Give it where `start`
            is the tip of an initial crack: the nodes along that crack, behind the tip, are
            damaged too.
        threshold: nodes with damage at least this are on the crack's band.
        step: length of a step (default: the PD grid spacing).
        max_turn: largest angle (degrees) between the direction and a node ahead.
        stop_at: polylines (other initial cracks, say) where the path ends: at its first
            point within a step of one. Two cracks that grew into each other leave one band
            of damage, which the path from either tip follows along the other's notch
            (a fresh user's double-notched plate): stop it at the other notch.
        max_length: the longest path (m); ``None``: no limit.

    Returns:
        (n, 2) points from `start`, the same on every rank; only `start` when no
        damaged node lies near it.
    """
    if model.grid is None:
        raise PdcoupleError("crack_path: the model has no PD zone, so there is no node damage to trace")
    step = model.grid.dx if step is None else step
    check_positive("step", step, error=PdcoupleError)
    check_positive("max_turn", max_turn, error=PdcoupleError)
    start = np.asarray(start, dtype=float)
    if start.shape != (2,) or not np.all(np.isfinite(start)):
        raise PdcoupleError(f"crack_path: start {start.tolist()} is not a point (x, y)")
    if direction is not None:
        direction = np.asarray(direction, dtype=float)
        n = np.linalg.norm(direction) if direction.shape == (2,) else 0.0
        if not (np.isfinite(n) and n > 0):
            raise PdcoupleError(f"crack_path: direction {direction.tolist()} is not a direction (dx, dy)")
        direction = direction / n
    if max_length is not None:
        check_positive("max_length", max_length, error=PdcoupleError)
    stops = crack_polylines(stop_at) if len(stop_at) else []
    x, d = gather_nodes(model, model.nodes.x), gather_nodes(model, np.asarray(damage, dtype=float))
    path = message = None
    if model.comm.rank == 0:
        try:
            on = d >= threshold
            path = _trace(x[on], d[on], start, direction, step, math.radians(max_turn))
            path = _cut(path, stops, step, max_length)
        except Exception as err:  # noqa: BLE001 - to every rank: the others wait in the bcast
            message = f"crack_path failed on rank 0: {type(err).__name__}: {err}"
    path, message = model.comm.bcast((path, message), root=0)
    raise_on_all(model.comm, message)
    return path


def _trace(x: np.ndarray, d: np.ndarray, p: np.ndarray, direction, step: float, turn: float) -> np.ndarray:
    path = [p]
    if len(x) == 0:
        return np.array(path)
    tree = cKDTree(x)
    u = _first_direction(tree, x, d, p, direction, step)
    cos_turn = math.cos(turn)
    while u is not None and len(path) < 10 * len(x) + 2:  # a step per node and more: a loop
        near = np.array(tree.query_ball_point(p, 2.0 * step), dtype=np.int64)
        if len(near) == 0:
            break
        r = x[near] - p
        dist = np.linalg.norm(r, axis=1)
        # the first step looks at the whole half plane ahead: a crack kinks at its start (by 70
        # degrees in pure mode II; a 45-degree crack's path turned by -40 and stopped at once)
        ahead = near[(dist > 0.25 * step) & (r @ u >= (cos_turn if len(path) > 1 else 1e-12) * dist)]
        if len(ahead) == 0:
            break
        centre = np.average(x[ahead], axis=0, weights=d[ahead])
        v = centre - p
        n = np.linalg.norm(v)
        if n < 1e-12 * step:
            break
        u = v / n
        p = p + min(step, n) * u  # at the crack's end no further than the last damaged nodes
        if len(path) > 2 and np.min(np.linalg.norm(np.array(path[:-2]) - p, axis=1)) < 0.5 * step:
            break  # back where it has been: a closed crack (a ring round a hole)
        path.append(p)
    return np.array(path)


def _cut(path: np.ndarray, stops: list[np.ndarray], step: float, max_length: float | None) -> np.ndarray:
    """`path` up to its first point within a step of a `stops` polyline (once two steps away from
    it: the path may start on one), and to `max_length`."""
    n = len(path)
    for line in stops:
        segments = np.stack([line[:-1], line[1:]], axis=1)
        away = np.flatnonzero(~Boundary(segments, 2.0 * step).on_boundary(path))
        if len(away):
            near = np.flatnonzero(Boundary(segments, step).on_boundary(path[away[0] :]))
            if len(near):
                n = min(n, int(away[0] + near[0]) + 1)
    path = path[:n]
    if max_length is not None and len(path) > 1:
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
        path = path[: int(np.searchsorted(s, max_length * (1 + 1e-12), side="right"))]
    return path


def _first_direction(tree, x, d, p, direction, step: float) -> np.ndarray | None:
    if direction is not None:
        return direction
    near = np.array(tree.query_ball_point(p, 2.0 * step), dtype=np.int64)
    if len(near) == 0:
        return None
    v = np.average(x[near], axis=0, weights=d[near]) - p
    n = np.linalg.norm(v)
    return v / n if n > 1e-12 * step else None
