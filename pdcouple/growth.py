"""When and where an adaptive PD zone grows: the growth criterion.

After a converged load step, a FEM node *asks* to turn PD when

* it lies within ``reach`` of a PD node and the largest principal strain of
  the cells around it reaches ``strain_fraction * s0`` (bond stretch is the
  strain along the bond, so this is the stretch the most stretched bond
  would have there), or
* it lies within ``damage_distance`` of a PD node damaged by the loading
  (bonds cut by the initial cracks do not count).

Every cell of the candidate region with a vertex within ``margin`` of an
asking node turns PD (whole cells, so the zone stays a union of cells; with
``margin=0`` the cells around the node). Nodes that ask but are not in the
candidate region stay FEM and are reported: the crack has reached the edge of
the region.

The decision is taken from globally reduced quantities (node strains reduced
over the ranks sharing a node, asking nodes gathered on every rank, cells
picked geometrically), so it does not depend on the number of ranks.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .errors import MaterialError, PdcoupleError, check_positive
from .family import _gather
from .nodes import ghost_reduce
from .stress import cell_strain, largest_principal


@dataclass
class Growth:
    """Parameters of the growth criterion.

    Attributes:
        strain_fraction: grow where the largest principal strain reaches this
            fraction of the critical stretch (``None``: no strain criterion).
        damage_distance: grow within this distance (m) of PD nodes damaged by
            the loading (``None``: no distance criterion).
        damage_threshold: a node counts as damaged above this damage (0..1).
        margin: cells with a vertex within this distance (m) of an asking node
            turn PD (``None``: one horizon).
        reach: the strain criterion asks only of FEM nodes within this distance (m)
            of a PD node (``None``: one horizon; the damage criterion has its own).
        critical_stretch: s0 of the strain criterion (``None``: the law's s0).
        stop_outside: stop the run when nodes outside the candidate region ask
            (else they stay FEM, are reported, and the run goes on).
        max_rounds: growth and re-solve rounds allowed at one load level.
    """

    strain_fraction: float | None = 0.5
    damage_distance: float | None = None
    damage_threshold: float = 0.0
    margin: float | None = None
    reach: float | None = None
    critical_stretch: float | None = None
    stop_outside: bool = False
    max_rounds: int = 100

    def __post_init__(self):
        if self.strain_fraction is None and self.damage_distance is None:
            raise MaterialError("the growth criterion needs strain_fraction or damage_distance (or both)")
        for name in ("strain_fraction", "damage_distance", "critical_stretch"):
            if getattr(self, name) is not None:
                check_positive(name, getattr(self, name))
        for name in ("margin", "reach"):
            if getattr(self, name) is not None:
                check_positive(name, getattr(self, name), strict=False)
        if not 0.0 <= self.damage_threshold < 1.0:
            raise MaterialError(f"parameter damage_threshold = {self.damage_threshold!r} must lie in [0, 1)")
        if not (isinstance(self.max_rounds, int) and self.max_rounds > 0):
            raise MaterialError(f"parameter max_rounds = {self.max_rounds!r} must be an integer > 0")

    def parameters(self) -> dict:
        return asdict(self)


@dataclass
class Decision:
    """Where the zone grows (identical on every rank except `cells`).

    Attributes:
        cells: local cells (owned and ghost) that turn PD.
        n_cells: cells that turn PD, over all ranks.
        asking: coordinates of the nodes that ask to turn PD (inside the region).
        outside: coordinates of asking nodes outside the candidate region.
        by_strain, by_damage: asking nodes per criterion (a node may count twice).
        outside_criteria: per row of `outside`, whether it asks by strain and by damage (n, 2).
        max_strain_ratio: largest principal strain / s0 among the examined FEM nodes.
    """

    cells: np.ndarray
    n_cells: int
    asking: np.ndarray
    outside: np.ndarray
    by_strain: int
    by_damage: int
    max_strain_ratio: float
    outside_criteria: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), bool))


def cell_strains(model, U: np.ndarray) -> np.ndarray:
    """Largest principal strain at the centre of every local cell for nodal displacements U (n, 2)."""
    return largest_principal(cell_strain(model, U))


def node_strains(model, U: np.ndarray) -> np.ndarray:
    """Largest principal strain (>= 0) of the cells around every local node, over all ranks."""
    nodes = model.nodes
    eps = np.maximum(cell_strains(model, U), 0.0)
    val = np.zeros(nodes.n_local)
    np.maximum.at(val, nodes.cells.ravel(), np.repeat(eps, nodes.cells.shape[1]))
    return ghost_reduce(nodes.imap, val, "max")


def loading_damage(problem, initial: np.ndarray) -> np.ndarray:
    """Damage of every owned node from bonds damaged by the loading (not by the initial cracks)."""
    nodes, fam = problem.model.nodes, problem.model.family
    phi = np.zeros(nodes.n_owned)
    if fam is None or fam.n_bonds == 0:
        return phi
    beta = fam.beta
    total = np.bincount(fam.i, beta, minlength=nodes.n_owned)
    lost = np.bincount(fam.i, beta * problem.state.damage * ~initial, minlength=nodes.n_owned)
    ok = total > 0
    phi[ok] = lost[ok] / total[ok]
    return phi


def decide(problem, growth: Growth, initial: np.ndarray, s0: float) -> Decision:
    """Apply the growth criterion to the converged state of `problem` (collective).

    Args:
        problem: the damage problem (its model an :class:`~pdcouple.zone.AdaptiveModel`).
        growth: the criterion.
        initial: per local bond, cut by an initial crack.
        s0: critical stretch of the strain criterion.
    """
    from . import _dolfinx as dfx

    model, comm = problem.model, problem.comm
    nodes = model.nodes
    n_own = nodes.n_owned
    horizon = model.horizon
    reach = horizon if growth.reach is None else growth.reach
    margin = horizon if growth.margin is None else growth.margin
    (x_pd,) = _gather(comm, nodes.x[nodes.pd_owned])
    fem = np.flatnonzero(~nodes.is_pd[:n_own])
    dist, _ = cKDTree(x_pd).query(nodes.x[fem], distance_upper_bound=reach * (1 + 1e-9) + 1e-12 * horizon)
    near = fem[np.isfinite(dist)]
    by_strain = np.zeros(n_own, bool)
    ratio_max = 0.0
    if growth.strain_fraction is not None:
        U = dfx.function_array(problem.u).reshape(-1, 2)
        ratio = node_strains(model, U)[near] / s0
        by_strain[near] = ratio >= growth.strain_fraction
        ratio_max = comm.allreduce(float(ratio.max()) if len(ratio) else 0.0, op=_max())
    by_damage = np.zeros(n_own, bool)
    if growth.damage_distance is not None:
        damaged = nodes.pd_owned[loading_damage(problem, initial)[nodes.pd_owned] > growth.damage_threshold]
        (x_dmg,) = _gather(comm, nodes.x[damaged])
        if len(x_dmg):
            d, _ = cKDTree(x_dmg).query(
                nodes.x[fem], distance_upper_bound=growth.damage_distance * (1 + 1e-9)
            )
            by_damage[fem[np.isfinite(d)]] = True
    asks = by_strain | by_damage
    in_region = np.zeros(nodes.n_local)
    in_region[np.unique(nodes.cells[model.region])] = 1.0
    in_region = ghost_reduce(nodes.imap, in_region, "max")[:n_own] > 0.5
    out = asks & ~in_region
    why = np.stack([by_strain, by_damage], axis=1)
    x_ask, x_out, why_out = _gather(comm, nodes.x[:n_own][asks & in_region], nodes.x[:n_own][out], why[out])
    cells = _cells_near(model, x_ask, margin)
    n_cells = comm.allreduce(int(np.count_nonzero(cells < dfx.num_owned(model.domain.mesh, 2))))
    count = lambda mask: comm.allreduce(int(np.count_nonzero(mask)))  # noqa: E731
    return Decision(
        cells,
        n_cells,
        x_ask,
        x_out,
        count(by_strain),
        count(by_damage),
        ratio_max,
        why_out,
    )


def _cells_near(model, points: np.ndarray, margin: float) -> np.ndarray:
    """Local region cells with a FEM vertex and a vertex within `margin` of one of `points`."""
    nodes = model.nodes
    # A cell whose vertices are all PD changes nothing (it is a PD cell already).
    free = np.flatnonzero(model.region & ~model.pd_cell & ~nodes.is_pd[nodes.cells].all(axis=1))
    if len(points) == 0 or len(free) == 0:
        return np.zeros(0, dtype=np.int64)
    tol = 1e-9 * model.grid.dx
    d, _ = cKDTree(points).query(nodes.x, distance_upper_bound=margin + tol)
    close = np.isfinite(d)
    return free[close[nodes.cells[free]].any(axis=1)]


def _max():
    from mpi4py import MPI

    return MPI.MAX


def add_growth_arguments(parser) -> None:
    """The growth criterion's options on an argparse parser, in horizons (the adaptive demos' front)."""
    a = parser.add_argument
    a("--strain-fraction", type=float, default=0.7, help="grow where strain >= this * s0")
    a("--damage-distance", type=float, default=1.0, help="grow within this many horizons of damage (<0: off)")
    a("--damage-threshold", type=float, default=0.0, help="a node is damaged above this damage")
    a("--margin", type=float, default=0.5, help="cells within this many horizons turn PD")
    a("--reach", type=float, default=1.0, help="strain criterion: nodes within this many horizons of PD ask")
    a("--stop-outside", action="store_true", help="stop when the crack reaches the region edge")


def growth_from_arguments(args, horizon: float) -> Growth:
    """The :class:`Growth` of options added by :func:`add_growth_arguments` (distances in m)."""
    checks = [
        ("--margin", args.margin, "a number >= 0 (in horizons)", lambda v: v >= 0),
        ("--reach", args.reach, "a number >= 0 (in horizons)", lambda v: v >= 0),
        ("--strain-fraction", args.strain_fraction, "a number > 0", lambda v: v > 0),
        ("--damage-threshold", args.damage_threshold, "a number in [0, 1)", lambda v: 0 <= v < 1),
    ]
    if args.damage_distance is not None:  # 0 is not "off" (a zero distance would reach no node)
        what = "a number > 0 in horizons, or < 0: off"
        checks.append(("--damage-distance", args.damage_distance, what, lambda v: v != 0))
    for flag, value, what, ok in checks:  # named as given, in horizons (fresh user, review)
        if not (math.isfinite(value) and ok(value)):
            raise PdcoupleError(f"{flag} {value:g}: must be {what}")
    off = args.damage_distance is None or args.damage_distance < 0
    return Growth(
        strain_fraction=args.strain_fraction,
        damage_distance=None if off else args.damage_distance * horizon,
        damage_threshold=args.damage_threshold,
        margin=args.margin * horizon,
        reach=args.reach * horizon,
        stop_outside=args.stop_outside,
    )
