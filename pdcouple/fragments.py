"""Parts of the body that a crack has cut free along a motion that no condition holds.

A part whose nodes are joined to the rest by broken bonds only moves as a rigid
body without any force. If the Dirichlet conditions on the part do not hold
all three rigid motions (a double-edge-notched plate held by a roller and a
pin, its upper half pulled up: it is free to slide), the Jacobian is singular:
MUMPS still solves it, the forces are right, but the part's displacement along
that motion is arbitrary and differs between rank counts.

The parts are the connected components of the graph whose edges are the intact
bonds and the elements (every cell that is not a PD cell: elements never
break). The element graph does not change: its components are found once and
each becomes one vertex, and the bonds become edges between those vertices,
once. The graph lives on rank 0; a check gathers one bit per bond (broken or
not) and finds the components of the intact edges.
"""

from __future__ import annotations

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components

from .io import PD_CELL, gather_arrays, gather_mesh
from .nodes import _fmt, extent

MOTIONS = ("x translation", "y translation", "rotation")
MIN_NODES = 2  # a single node: detached, held by the Jacobian's guard (a pair is not: it slides)


class FreeParts:
    """Finds the parts that the broken bonds cut free of every condition that holds them.

    The graph is gathered to rank 0 once; a check sends one bit per bond.

    Args:
        model: the :class:`~pdcouple.model.CoupledModel`.
        constraints: its resolved Dirichlet conditions (owned dofs).
    """

    def __init__(self, model, constraints):
        self.comm = comm = model.comm
        nodes, fam = model.nodes, model.family
        g, dofs = nodes.global_index, constraints.dofs
        mesh = gather_mesh(model)
        cons = gather_arrays(comm, g[dofs // 2], dofs % 2, nodes.x[dofs // 2])
        none = np.zeros(0, dtype=np.int64)
        ends = gather_arrays(
            comm, *((fam.global_index[fam.i], fam.global_index[fam.j]) if fam else (none, none))
        )
        self._n_bonds = comm.gather(fam.n_bonds if fam else 0, root=0)
        if comm.rank != 0:
            return
        n = int(model.n_nodes)
        cells = mesh.cells[mesh.kind != PD_CELL]
        star = np.stack([cells[:, :1].repeat(cells.shape[1] - 1, axis=1), cells[:, 1:]], axis=-1)
        self.x = mesh.x
        self._label = _components(n, star.reshape(-1, 2))  # node -> part of the element graph (never breaks)
        self._cons = cons[0], _rigid_rows(mesh.x, cons[1], cons[2])
        # bonds between two element-graph parts, as undirected edges between those parts; the
        # directed bonds i -> j and j -> i of a PD pair are one edge, intact while either is
        a, b = self._label[ends[0]], self._label[ends[1]]
        key = np.minimum(a, b) * (n + 1) + np.maximum(a, b)
        edges, self._edge_of = np.unique(key, return_inverse=True)  # sorted by first vertex
        self._first, self._second = edges // (n + 1), edges % (n + 1)
        self._n_vertices = int(self._label.max()) + 1 if n else 0
        self._between = a != b  # bonds inside one part join nothing new

    def check(self, broken: np.ndarray) -> str | None:
        """The warning if the intact bonds leave a part of `MIN_NODES` nodes or more free, else None.

        Collective; the same answer on every rank.
        """
        bits = gather_arrays(self.comm, np.packbits(broken))
        message = None
        if self.comm.rank == 0:
            bits = bits[0]
            chunks = np.split(bits, np.cumsum([-(-k // 8) for k in self._n_bonds])[:-1])
            gone = np.concatenate(
                [np.unpackbits(c, count=k).astype(bool) for c, k in zip(chunks, self._n_bonds)]
            )
            keep = self._between & ~gone
            intact = np.bincount(self._edge_of[keep], minlength=len(self._first)) > 0
            message = self._free(self._first[intact], self._second[intact])
        return self.comm.bcast(message, root=0)

    def _free(self, first: np.ndarray, second: np.ndarray) -> str | None:
        """The message for the parts that edges (first, second) between vertices leave free."""
        label, n = self._label, self._n_vertices
        indptr = np.zeros(n + 1, dtype=np.int64)
        # CSR by hand (`first` is sorted): 2.5 times faster per check than through COO
        np.cumsum(np.bincount(first, minlength=n), out=indptr[1:])
        graph = csr_matrix((np.ones(len(second), dtype=np.int8), second, indptr), shape=(n, n))
        part = connected_components(graph, directed=False)[1][label]
        n_parts = int(part.max()) + 1
        size = np.bincount(part, minlength=n_parts)
        node, outer = self._cons
        gram = np.zeros((n_parts, 3 * 3))
        for k in range(3 * 3):  # np.add.at on (n, 3, 3) took 4 times as long
            gram[:, k] = np.bincount(part[node], outer[:, k], minlength=n_parts)
        gram = gram.reshape(n_parts, 3, 3)
        eig, vec = np.linalg.eigh(gram)
        free = (eig[:, 0] <= 1e-10 * np.maximum(eig[:, -1], 1.0)) & (size >= MIN_NODES)
        if not np.any(free):
            return None
        worst = np.flatnonzero(free)[np.argmax(size[free])]
        centre = self.x[part == worst].mean(axis=0)
        loose = eig[worst] <= 1e-10 * max(eig[worst, -1], 1.0)
        if loose.all():
            motion = "every rigid motion (no condition on it)"
        else:
            named = {int(np.argmax(np.abs(vec[worst, :, k]))) for k in np.flatnonzero(loose)}
            motion = " and ".join(MOTIONS[k] for k in sorted(named))
        many = int(free.sum())
        return (
            f"{many} part{'s' if many > 1 else ''} of the body cut free by broken bonds and not held "
            f"by the Dirichlet conditions (the largest: {int(size[worst])} nodes around "
            f"{_fmt(centre)}, free in {motion}): the Jacobian is "
            "singular there. Forces and damage do not depend on it, but the part's displacement along "
            "that motion is arbitrary and differs between rank counts; hold the part with a Dirichlet "
            "condition to compare displacements"
        )


def _rigid_rows(x: np.ndarray, comp: np.ndarray, xc: np.ndarray) -> np.ndarray:
    """Outer products r r^T (flattened) of the constraints' rows on the rigid motions.

    A constraint on component `comp` at `xc` holds the translation along it and the
    rotation with its lever arm (positions scaled to the body's size, so that the
    three motions weigh alike).
    """
    scale = max(float(np.ptp(x, axis=0).max()), 1e-300) if len(x) else 1.0
    xc = (xc - x.min(axis=0)) / scale if len(x) else xc
    rows = np.zeros((len(comp), 3))
    rows[comp == 0, 0], rows[comp == 1, 1] = 1.0, 1.0
    rows[:, 2] = np.where(comp == 0, -xc[:, 1], xc[:, 0])
    return (rows[:, :, None] * rows[:, None, :]).reshape(-1, 3 * 3)


def _components(n: int, edges: np.ndarray) -> np.ndarray:
    """Connected component of each of n vertices joined by `edges` (m, 2)."""
    graph = coo_matrix((np.ones(len(edges), dtype=np.int8), (edges[:, 0], edges[:, 1])), shape=(n, n))
    return connected_components(graph, directed=False)[1]


def mechanism(model, A: PETSc.Mat, constrained: np.ndarray) -> tuple[int, np.ndarray]:
    """Where a singular Jacobian `A` lets the body move without resistance (collective).

    Three steps of inverse iteration on A + 1e-6 |diag A| (a factorisation of its own, made
    once: when a run first warns of null pivots) from a smooth start: the null motion grows
    by about 1e6 a step over every other. The nodes that then move at least half as much as the
    one moving most are the moving part (of a hinge: the part away from its pin).

    Returns:
        (number of moving nodes, their centre), the same on every rank.
    """
    comm, n = model.comm, model.nodes.n_owned
    diag = A.getDiagonal()
    scale = np.abs(diag.getArray())
    M = A.duplicate(copy=True)
    shifted = diag.duplicate()
    shifted.getArray()[:] = diag.getArray() + 1e-6 * scale
    M.setDiagonal(shifted)
    ksp = PETSc.KSP().create(comm)
    x, b = M.createVecs()
    try:
        ksp.setOptionsPrefix("pdcouple_mechanism_")
        ksp.setOperators(M)
        ksp.setType("preonly")
        ksp.getPC().setType("lu")
        ksp.getPC().setFactorSolverType("mumps")
        X = model.nodes.x[:n]
        size = extent(comm, X)
        start = 1.0 + 0.5 * np.sin((37.0 * X[:, 0] + 53.0 * X[:, 1]) / size)
        b.getArray()[:] = np.repeat(start, 2)
        for _ in range(3):
            b.getArray()[constrained] = 0.0
            ksp.solve(b, x)
            x.normalize()
            b.getArray()[:] = x.getArray() * scale
        motion = np.linalg.norm(x.getArray().reshape(-1, 2), axis=1)
        top = comm.allreduce(float(motion.max(initial=0.0)), op=MPI.MAX)
        moving = motion >= 0.5 * top
        count = comm.allreduce(int(moving.sum()))
        centre = np.array(comm.allreduce(X[moving].sum(axis=0) if moving.any() else np.zeros(2)))
        return count, centre / max(count, 1)
    finally:
        for obj in (ksp, M, x, b, diag, shifted):
            obj.destroy()
