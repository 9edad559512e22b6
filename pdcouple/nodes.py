"""Mesh vertices as nodes: numbering across ranks, PD/FEM labels, the PD grid.

Every mesh vertex is one node, and for the P1/Q1 vector space one dof block:
node ``n`` carries dofs ``2n`` (x) and ``2n + 1`` (y) in the local numbering
of the space's index map (owned nodes first, then ghosts). A node is PD if it
is a vertex of a PD-zone cell on any rank.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from petsc4py import PETSc

from . import _dolfinx as dfx
from .errors import MeshError, raise_on_all


@dataclass
class Nodes:
    """Local nodes (owned first, then ghosts) of a vector P1/Q1 space.

    Attributes:
        x: (n_local, 2) coordinates.
        n_owned: number of owned nodes.
        global_index: (n_local,) global node numbers.
        owner: (n_local,) owning rank.
        is_pd: (n_local,) PD label (consistent between owner and ghosts).
        cells: (n_cells_local, k) nodes of every local cell.
        range_starts: first global node of every rank (length comm.size + 1).
        gmsh_tag: (n_local,) the node's tag in the gmsh mesh it was read from (what
            messages name: ``global_index`` is dolfinx's numbering, not the file's).
    """

    x: np.ndarray
    n_owned: int
    global_index: np.ndarray
    owner: np.ndarray
    is_pd: np.ndarray
    cells: np.ndarray
    range_starts: np.ndarray
    imap: object
    gmsh_tag: np.ndarray

    @property
    def n_local(self) -> int:
        return len(self.x)

    @property
    def pd_owned(self) -> np.ndarray:
        return np.flatnonzero(self.is_pd[: self.n_owned])

    def owner_of(self, global_index: np.ndarray) -> np.ndarray:
        return (np.searchsorted(self.range_starts, global_index, side="right") - 1).astype(np.int32)

    def to_local(self, global_index: np.ndarray) -> np.ndarray:
        """Local numbers of global nodes (-1 where not local)."""
        g = np.asarray(global_index, dtype=np.int64)
        out = np.full(len(g), -1, dtype=np.int64)
        start = self.global_index[0] if self.n_owned else self.range_starts[0]
        own = (g >= start) & (g < start + self.n_owned)
        out[own] = g[own] - start
        ghosts = self.global_index[self.n_owned :]
        if len(ghosts):
            order = np.argsort(ghosts)
            pos = np.searchsorted(ghosts[order], g[~own])
            pos = np.minimum(pos, len(ghosts) - 1)
            hit = ghosts[order][pos] == g[~own]
            out[np.flatnonzero(~own)[hit]] = self.n_owned + order[pos[hit]]
        return out


def ghost_reduce(imap, values: np.ndarray, mode: str = "add") -> np.ndarray:
    """Combine a per-node value over all ranks sharing the node ("max" or "add")."""
    v = dfx.ghosted_vector(imap, 1)
    try:
        with v.localForm() as loc:
            loc.array[:] = values
        addv = PETSc.InsertMode.ADD if mode == "add" else PETSc.InsertMode.MAX
        v.ghostUpdate(addv=addv, mode=PETSc.ScatterMode.REVERSE)
        v.ghostUpdate(addv=PETSc.InsertMode.INSERT, mode=PETSc.ScatterMode.FORWARD)
        with v.localForm() as loc:
            return loc.array.copy()
    finally:
        v.destroy()


def owner_values(imap, values: np.ndarray) -> np.ndarray:
    """Per-node values with every ghost overwritten by its owner's (bitwise the same on all ranks)."""
    values = np.asarray(values, dtype=float)
    v = dfx.ghosted_vector(imap, values.shape[1] if values.ndim == 2 else 1)
    try:
        with v.localForm() as loc:
            loc.array[:] = values.ravel()
        v.ghostUpdate(addv=PETSc.InsertMode.INSERT, mode=PETSc.ScatterMode.FORWARD)
        with v.localForm() as loc:
            return loc.array.reshape(values.shape).copy()
    finally:
        v.destroy()


def make_nodes(V, pd_cells: np.ndarray | None) -> Nodes:
    """Number the nodes of `V` and label the vertices of `pd_cells` PD.

    Args:
        V: vector P1/Q1 function space.
        pd_cells: local cells of the PD zone; ``None`` for none.
    """
    imap = dfx.index_map(V)
    comm = V.mesh.comm
    n_owned, n_local = imap.size_local, imap.size_local + imap.num_ghosts
    cells = dfx.cell_dofs(V)
    flag = np.zeros(n_local)
    if pd_cells is not None and len(pd_cells):
        flag[np.unique(cells[pd_cells])] = 1.0
    is_pd = ghost_reduce(imap, flag) > 0.5
    starts = np.array(comm.allgather(imap.local_range[0]) + [imap.size_global], dtype=np.int64)
    global_index = imap.local_to_global(np.arange(n_local, dtype=np.int32)).astype(np.int64)
    owner = np.concatenate([np.full(n_owned, comm.rank, dtype=np.int32), imap.owners.astype(np.int32)])
    # dolfinx evaluates vertex coordinates cell by cell, so the copies of a shared node can differ
    # in the last bits between ranks; the outline and the bond visibility tests need one value.
    x = owner_values(imap, dfx.dof_coordinates(V))
    # dolfinx's gmsh reader numbers the file's nodes by tag - 1 (it checks the tags are 1..N)
    gmsh_tag = dfx.input_node_index(V.mesh, cells) + 1
    return Nodes(x, n_owned, global_index, owner, is_pd, cells, starts, imap, gmsh_tag)


@dataclass(frozen=True)
class Grid:
    """The regular grid of the PD zone: node (ix, iy) sits at origin + (ix, iy) * dx."""

    dx: float
    origin: tuple[float, float]

    def index(self, x: np.ndarray) -> np.ndarray:
        return np.rint((np.asarray(x) - np.asarray(self.origin)) / self.dx).astype(np.int64)

    def off_grid(self, x: np.ndarray, tol: float = 1e-6) -> np.ndarray:
        """True for points farther than tol*dx from a grid point."""
        q = (np.asarray(x) - np.asarray(self.origin)) / self.dx
        return np.any(np.abs(q - np.rint(q)) > tol, axis=-1)

    def point(self, index: np.ndarray) -> np.ndarray:
        return np.asarray(self.origin) + np.asarray(index, dtype=float) * self.dx


def _cell_edges(cells: np.ndarray, cell_type: str) -> np.ndarray:
    if cell_type == "quadrilateral":  # dolfinx vertex order: tensor product
        pairs = [(0, 1), (0, 2), (1, 3), (2, 3)]
    else:
        pairs = [(0, 1), (1, 2), (0, 2)]
    return np.concatenate([cells[:, list(p)] for p in pairs])


def find_grid(nodes: Nodes, pd_cells: np.ndarray, cell_type: str, comm, whole: bool = False) -> Grid:
    """Detect dx and the origin of the PD grid, checking the PD zone is regular (`whole`: the zone
    is every cell, ``pd_zone="all"``, and an irregular one is named so)."""
    edges = _cell_edges(nodes.cells[pd_cells], cell_type)
    d = np.abs(nodes.x[edges[:, 1]] - nodes.x[edges[:, 0]])
    lengths = np.linalg.norm(d, axis=1)
    axis = np.min(d, axis=1) <= 1e-6 * lengths  # the coordinates' last bits: 1e-8 dx at 1 km, dx = 1e-5
    dx = _common_length(lengths[axis], comm)
    if not np.isfinite(dx) and comm.allreduce(len(lengths)):
        raise MeshError(
            "the PD zone's cells have no edge along x or y: the PD grid must be aligned with the x "
            "and y axes (a rotated grid?)"
        )
    if not np.isfinite(dx):
        raise MeshError("the PD zone holds no cells: check the PD physical group")
    message = None
    ok_len = np.where(axis, np.abs(lengths - dx), np.abs(lengths - np.sqrt(2.0) * dx)) <= 1e-6 * dx
    diagonal_ok = axis | ((cell_type == "triangle") & (np.abs(d[:, 0] - d[:, 1]) <= 1e-6 * dx))
    bad = np.flatnonzero(~(ok_len & diagonal_ok))
    if len(bad):
        k = bad[0]
        what = f"has length {lengths[k]:.6g}"
        if not axis[k]:
            what = f"is not along a grid line ({what}; a cell diagonal is at 45 degrees)"
        message = (
            f"the PD zone is not a regular grid: edge from {_fmt(nodes.x[edges[k, 0]])} to "
            f"{_fmt(nodes.x[edges[k, 1]])} {what}, the grid spacing of most of the zone is "
            f"dx = {dx:.6g} (a node off the grid, or grid spacing differs inside the zone). The PD zone "
            "must be a structured grid of square cells (or their halves): pdcouple.gmshtools.grid_body "
            "builds one with its band, curved holes in it as staircases of cells "
            "(gmshtools.staircase_circle)"
        )
        if whole:  # a coupled model's mesh, graded beyond its band, read for pure PD (fresh user)
            message += (
                '. With pd_zone="all" every cell is PD: the whole mesh must be that grid, built '
                "without coarsening (grid_body(..., band=None), meshes/rectangle.py without --pd)"
            )
    raise_on_all(comm, message, MeshError)
    pd = nodes.is_pd
    lo = nodes.x[pd].min(axis=0) if np.any(pd) else np.full(2, np.inf)
    origin = (comm.allreduce(lo[0], op=_min_op()), comm.allreduce(lo[1], op=_min_op()))
    grid = Grid(float(dx), (float(origin[0]), float(origin[1])))
    off = np.flatnonzero(pd[: nodes.n_owned] & grid.off_grid(nodes.x[: nodes.n_owned]))
    message = None
    if len(off):
        message = (
            f"PD node {nodes.gmsh_tag[off[0]]} at {_fmt(nodes.x[off[0]])} is not on the regular grid "
            f"of spacing dx = {dx:.6g} from {_fmt(origin)}"
        )
    raise_on_all(comm, message, MeshError)
    return grid


def _common_length(lengths: np.ndarray, comm) -> float:
    """The most frequent of `lengths` on all ranks (to 1e-6 relative; inf if none).

    The grid spacing is the length of most axis-aligned PD edges: a minimum
    would take the spacing from a single misplaced node and blame the others.
    """
    from mpi4py import MPI

    top = comm.allreduce(float(lengths.max()) if len(lengths) else 0.0, op=MPI.MAX)
    if top == 0.0:
        return np.inf
    bins = np.rint(lengths / top * 1e6).astype(np.int64)
    parts = comm.allgather(np.unique(bins, return_counts=True))
    keys, where = np.unique(np.concatenate([p[0] for p in parts]), return_inverse=True)
    best = keys[np.argmax(np.bincount(where, np.concatenate([p[1] for p in parts])))]
    local = lengths[bins == best].min() if np.any(bins == best) else np.inf
    return comm.allreduce(float(local), op=MPI.MIN)


def _min_op():
    from mpi4py import MPI

    return MPI.MIN


def extent(comm, x: np.ndarray) -> float:
    """The largest extent (x or y) of the points `x` of all ranks (collective; 1e-300 at least)."""
    from mpi4py import MPI

    lo = [comm.allreduce(float(x[:, k].min(initial=np.inf)), op=MPI.MIN) for k in range(2)]
    hi = [comm.allreduce(float(x[:, k].max(initial=-np.inf)), op=MPI.MAX) for k in range(2)]
    return max(max(h - low for h, low in zip(hi, lo)), 1e-300)


def _fmt(x) -> str:
    """A point as "(x, y)"; a coordinate that is round-off of zero (5.55e-22 beside 0.00027) as 0."""
    x = np.asarray(x, dtype=float)
    x = np.where(np.abs(x) <= max(1e-12 * float(np.abs(x).max(initial=0.0)), 1e-15), 0.0, x)
    return "(" + ", ".join(f"{float(v):.6g}" for v in x) + ")"
