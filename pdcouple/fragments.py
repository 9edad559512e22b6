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
each becomes one vertex, so a check handles the PD nodes and the intact bonds
only. The graphs live on rank 0.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .io import PD_CELL, element_kinds
from .nodes import _fmt

MOTIONS = ("x translation", "y translation", "rotation")
MIN_NODES = 3  # smaller parts: a detached node or a pair, held by the Jacobian's guard


def _gather(comm, *arrays):
    if comm.size == 1:
        return arrays
    parts = comm.gather(arrays, root=0)
    return (
        tuple(np.concatenate([p[k] for p in parts]) for k in range(len(arrays))) if comm.rank == 0 else arrays
    )


class FreeParts:
    """Finds the parts that the broken bonds cut free of every condition that holds them.

    Args:
        model: the :class:`~pdcouple.model.CoupledModel`.
        constraints: its resolved Dirichlet conditions (owned dofs).
    """

    def __init__(self, model, constraints):
        self.model, self.comm = model, model.comm
        nodes, fam = model.nodes, model.family
        cells = nodes.cells[element_kinds(model) != PD_CELL]
        g = nodes.global_index
        edges = np.stack([cells[:, :1].repeat(cells.shape[1] - 1, axis=1), cells[:, 1:]], axis=-1).reshape(
            -1, 2
        )
        (edges,) = _gather(self.comm, g[edges])
        dofs = constraints.dofs
        cons = _gather(self.comm, g[dofs // 2], dofs % 2, nodes.x[dofs // 2])
        self._bond_ends = (fam.global_index[fam.i], fam.global_index[fam.j]) if fam is not None else None
        self.x = None
        if self.comm.rank == 0:
            n = int(self.model.n_nodes)
            self._label = _components(n, edges)  # node -> element-graph part
            self._cons = cons
        (x,) = _gather(self.comm, nodes.x[: nodes.n_owned])
        (gi,) = _gather(self.comm, g[: nodes.n_owned])
        if self.comm.rank == 0:
            self.x = np.empty((int(self.model.n_nodes), 2))
            self.x[gi] = x

    def check(self, broken: np.ndarray) -> str | None:
        """The warning if intact bonds leave a part of `MIN_NODES` nodes or more free, else None.

        Collective; the same answer on every rank.
        """
        if self._bond_ends is None:
            return None
        i, j = (e[~broken] for e in self._bond_ends)
        i, j = _gather(self.comm, i, j)
        message = self._free(i, j) if self.comm.rank == 0 else None
        return self.comm.bcast(message, root=0)

    def _free(self, i: np.ndarray, j: np.ndarray) -> str | None:
        label = self._label
        part = _components(int(label.max()) + 1, np.stack([label[i], label[j]], axis=1))[label]
        n_parts = int(part.max()) + 1
        size = np.bincount(part, minlength=n_parts)
        node, comp, xc = self._cons
        scale = max(float(np.ptp(self.x, axis=0).max()), 1e-300)
        xc = (xc - self.x.min(axis=0)) / scale
        rows = np.zeros((len(node), 3))
        rows[comp == 0, 0], rows[comp == 1, 1] = 1.0, 1.0
        rows[:, 2] = np.where(comp == 0, -xc[:, 1], xc[:, 0])
        gram = np.zeros((n_parts, 3, 3))
        np.add.at(gram, part[node], rows[:, :, None] * rows[:, None, :])
        eig, vec = np.linalg.eigh(gram)
        free = (eig[:, 0] <= 1e-10 * np.maximum(eig[:, -1], 1.0)) & (size >= MIN_NODES)
        if not np.any(free):
            return None
        worst = np.flatnonzero(free)[np.argmax(size[free])]
        centre = self.x[part == worst].mean(axis=0)
        motion = MOTIONS[int(np.argmax(np.abs(vec[worst, :, 0])))]
        many = int(free.sum())
        return (
            f"{many} part{'s' if many > 1 else ''} of the body cut free by broken bonds and not held "
            f"by the Dirichlet conditions (the largest: {int(size[worst])} nodes around "
            f"{_fmt(centre)}, free in {motion}): the Jacobian is "
            "singular there. Forces and damage do not depend on it, but the part's displacement along "
            "that motion is arbitrary and differs between rank counts; hold the part with a Dirichlet "
            "condition to compare displacements"
        )


def _components(n: int, edges: np.ndarray) -> np.ndarray:
    """Connected component of each of n vertices joined by `edges` (m, 2)."""
    graph = coo_matrix((np.ones(len(edges), dtype=np.int8), (edges[:, 0], edges[:, 1])), shape=(n, n))
    return connected_components(graph, directed=False)[1]
