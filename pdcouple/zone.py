"""A PD zone that grows by whole cells inside a candidate region.

:class:`AdaptiveModel` is a :class:`~pdcouple.model.CoupledModel` that
remembers how it was made, so that :meth:`AdaptiveModel.grow` can return the
same model with more PD cells. The candidate region (gmsh physical surface
groups, regular grid of spacing dx with a structured band of one horizon
around it, see :func:`pdcouple.gmshtools.grid_body` ``candidate_boxes``) and
the initial PD zone together bound the growth: cells outside them never
become PD.

Growing is incremental where the method allows it: the families of nodes
that were PD already do not change (a family holds every node within the
horizon, PD or FEM), so only the new PD nodes get new families
(:func:`grow_family`); the bond arrays are merged into exactly the arrays a
model built from scratch with the grown zone would have. The continuum form,
the matrix pattern and the matrices are rebuilt by the caller (their rows
widen).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from . import _dolfinx as dfx
from .errors import MeshError, raise_on_all
from .family import Family, build_family, extended_numbering
from .model import CoupledModel, pd_modulus
from .nodes import Nodes, _fmt, find_grid, owner_values

_GIVEN = "<cells given>"


class _Sources(Nodes):
    """Nodes with their full PD labels, of which only `sources` get families."""

    def __init__(self, nodes: Nodes, sources: np.ndarray):
        super().__init__(**{k: getattr(nodes, k) for k in Nodes.__dataclass_fields__})
        self._sources = np.asarray(sources, dtype=np.int64)

    @property
    def pd_owned(self) -> np.ndarray:
        return self._sources


def grow_family(
    old: Family,
    nodes: Nodes,
    was_pd: np.ndarray,
    comm,
    *,
    horizon_factor: float,
    boundary,
    rule: str,
    correct: bool,
) -> Family:
    """Families of a grown PD zone: the old bonds kept, new PD nodes' families added.

    Args:
        old: the family of the previous zone (same mesh, same partition).
        nodes: the nodes with the grown labels.
        was_pd: previous PD label of every local node.
        horizon_factor, boundary, rule, correct: as for :func:`pdcouple.family.build_family`.

    Returns:
        the family a model built from scratch with the grown zone has (same
        bonds in the same order, same extended numbering).
    """
    new_own = np.flatnonzero(nodes.is_pd[: nodes.n_owned] & ~was_pd[: nodes.n_owned])
    fresh = build_family(_Sources(nodes, new_own), old.grid, horizon_factor, boundary, rule, comm, correct)
    i = np.concatenate([old.i, fresh.i]).astype(np.int64)
    gj = np.concatenate([old.global_index[old.j], fresh.global_index[fresh.j]])
    kind = np.concatenate([old.kind, fresh.kind]).astype(np.int64)
    order = np.lexsort((kind, i))  # as built from scratch: by node, then template offset
    i, gj, kind = i[order], gj[order], kind[order]
    j, extra, imap = extended_numbering(nodes, gj, comm)
    n_local = nodes.n_local
    n_ext = n_local + len(extra)
    x = np.zeros((n_ext, 2))
    x[:n_local] = nodes.x
    is_pd = np.zeros(n_ext)
    is_pd[:n_local] = nodes.is_pd
    if comm.size > 1:  # the extra ghosts take their owners' coordinates and labels
        x = owner_values(imap, x)
        is_pd = owner_values(imap, is_pd)
    return Family(
        i.astype(np.int32),
        j.astype(np.int32),
        kind.astype(np.int32),
        old.template,
        old.grid,
        old.horizon,
        imap,
        x,
        is_pd > 0.5,
        np.concatenate([nodes.global_index, extra]),
        old.n_cut_invisible + fresh.n_cut_invisible,
    )


class AdaptiveModel(CoupledModel):
    """A coupled model whose PD zone can grow by whole cells inside a candidate region.

    Args:
        domain: the mesh and its physical groups.
        material: as for :class:`~pdcouple.model.CoupledModel`.
        pd_zone: physical surface group(s) of the initial PD zone (not empty).
        candidate: physical surface group(s) where the zone may grow.
        check_region: build the model with the whole region PD once, so that a
            region that is not a regular grid with a band of one horizon (or
            whose band has the wrong Poisson ratio) is refused now rather than
            in the middle of a run.
        **options: the other options of :class:`~pdcouple.model.CoupledModel`.

    Attributes:
        region: mask of the local cells where PD is allowed (candidate + initial zone).
        pd_cell: mask of the local cells of the PD zone.
        generation: 0 for the initial zone, +1 per growth.
        region_nodes: nodes of the whole region (the PD nodes if it all turned
            PD; ``None`` without `check_region`).
    """

    def __init__(
        self,
        domain,
        material,
        *,
        pd_zone: str | Sequence[str] = "PD",
        candidate: str | Sequence[str] = "candidate",
        check_region: bool = True,
        **options,
    ):
        if pd_zone is None or pd_zone == "all":
            raise MeshError(f"an adaptive PD zone needs an initial PD zone group, not pd_zone={pd_zone!r}")
        self._given, self._previous = None, None
        self._material, self._options = material, dict(options)
        self.candidate = [candidate] if isinstance(candidate, str) else list(candidate)
        zone = [pd_zone] if isinstance(pd_zone, str) else list(pd_zone)
        super().__init__(domain, material, pd_zone=zone, _warn=False, **options)
        n = dfx.num_local(domain.mesh, 2)
        self.pd_cell = np.zeros(n, bool)
        self.pd_cell[domain.cells_of(zone)] = True
        self.region = self.pd_cell.copy()
        self.region[domain.cells_of(self.candidate)] = True
        self.generation = 0
        self.region_nodes = None
        if check_region:
            full = CoupledModel(domain, material, pd_zone=zone + self.candidate, _warn=False, **options)
            self.region_nodes = full.n_pd
        self._warn_of_coarse_families()  # once, after the last collective call

    @classmethod
    def _grown(cls, previous: AdaptiveModel, pd_cell: np.ndarray) -> AdaptiveModel:
        self = cls.__new__(cls)
        self._given, self._previous = np.flatnonzero(pd_cell), previous
        self._material, self._options = previous._material, previous._options
        self.candidate = previous.candidate
        try:
            CoupledModel.__init__(
                self, previous.domain, previous._material, pd_zone=_GIVEN, _warn=False, **previous._options
            )
        finally:
            self._previous = None  # the old model may go
        self.pd_cell, self.region = pd_cell, previous.region
        self.generation, self.region_nodes = previous.generation + 1, previous.region_nodes
        return self

    def grow(self, cells: np.ndarray) -> AdaptiveModel:
        """The same model with the local `cells` added to the PD zone (collective).

        Every rank passes its local cells (owned and ghost) that turn PD; a
        cell passed on one rank only turns its vertices PD everywhere.
        """
        cells = np.asarray(cells, dtype=np.int64)
        bad = cells[~self.region[cells]]
        message = None
        if len(bad):
            centre = self.nodes.x[self.nodes.cells[bad[0]]].mean(axis=0)
            message = (
                f"cell centred at {_fmt(centre)} is outside the candidate region "
                f"{self.candidate} of the adaptive PD zone: it cannot turn PD"
            )
        raise_on_all(self.comm, message, MeshError)
        pd_cell = self.pd_cell.copy()
        pd_cell[cells] = True
        return AdaptiveModel._grown(self, pd_cell)

    @property
    def pd_nodes_global(self) -> np.ndarray:
        """Global numbers of all PD nodes, sorted (every rank)."""
        own = self.nodes.global_index[self.nodes.pd_owned]
        return np.sort(np.concatenate(self.comm.allgather(own)))

    # --- CoupledModel hooks -----------------------------------------------------------
    def _pd_cells(self, pd_zone) -> np.ndarray | None:
        if self._given is None:
            return super()._pd_cells(pd_zone)
        return self._given

    def _build_pd(self, pd_cells, E, domain) -> None:
        prev = self._previous
        if prev is None:
            return super()._build_pd(pd_cells, E, domain)
        comm = self.comm
        grid = find_grid(self.nodes, pd_cells, domain.cell_type, comm)  # the grown zone is a regular grid
        self.grid, self.boundary = prev.grid, prev.boundary
        own = self.nodes.pd_owned
        off = own[prev.grid.off_grid(self.nodes.x[own])]
        message = None
        if abs(grid.dx - prev.grid.dx) > 1e-6 * prev.grid.dx or len(off):
            message = (
                f"the grown PD zone is not on the grid of the initial one (dx = {prev.grid.dx:.6g} from "
                f"{_fmt(prev.grid.origin)})"
                + (
                    f": node {self.nodes.gmsh_tag[off[0]]} at {_fmt(self.nodes.x[off[0]])}"
                    if len(off)
                    else ""
                )
            )
        raise_on_all(comm, message, MeshError)
        self.family = grow_family(
            prev.family,
            self.nodes,
            prev.nodes.is_pd,
            comm,
            horizon_factor=self.horizon_factor,
            boundary=self.boundary,
            rule=self.partial_volume,
            correct=self.moment_correction,
        )
        self.E_pd = pd_modulus(E, pd_cells, comm)
