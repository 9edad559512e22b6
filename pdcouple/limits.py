"""Where a fixed PD zone stops being enough: the continuum strained past the critical stretch.

Elements never break. A crack that leaves the PD zone through a free edge (it runs into a hole
or a notch whose far side is FEM) reaches the continuum without damaging any PD-FEM bond, so
the interface check never fires, and the elements beyond carry load that the crack would have
cut (a fresh user's plate: the load fell from 323.9 to 190.6 N as the crack reached a hole at
the zone's edge, then rose to 368.6 N on the elements beyond it, whose largest principal
strain was 1.85 s0, with no warning). A bond's stretch is the strain along it, so an element
strained past s0 in its largest principal direction is where bonds would be failing: a brittle
law's would break; a softening law's would have lost strength, and the warning comes once they
would have lost half of it (:data:`CONTINUUM_DAMAGE`: the demo's L-panel strains an element
below its PD zone to 1.12 s0 before the peak, where bonds would be at damage 0.11, and its
coupled peak is within 1.7 % of pure PD's).

Elements within two horizons of a support or a load are not examined: the idealised supports
and loads concentrate strain without a crack (the corner supports of a beam in three-point
bending; the L-panel's rigid 20 mm loading patch strained an element 18.7 mm above it, a
horizon and a quarter, to 1.92 s0 late in the run, review). Supports are the nodes of every
Dirichlet condition but those of a roller line (one component held at zero along a line normal to
it: a symmetry line, along which a crack may run; see :func:`_concentrated`), loads the nodes of
tractions and nodal forces (a body force loads every node, and concentrates nothing).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial import cKDTree

from . import _dolfinx as dfx
from .bcs import BodyForce, _roller_line, external_force
from .nodes import _fmt
from .stress import _nodal, gradient_operator, largest_principal, strain_of

# softening laws: the damage (1 - force / elastic force) that bonds stretched as far as an element
# would have, from which the element is taken to miss a crack (brittle laws: breaking, s >= s0)
CONTINUUM_DAMAGE = 0.5
# elements within this many horizons of a support or a load are not examined
REACH = 2.0


class ContinuumWatch:
    """The elements away from PD nodes, supports and loads, and the warning when one is strained
    as far as bonds fail.

    Examines nothing for a law without a critical stretch ``s0``, or a softening one without
    ``damage(smax)`` (laws of one's own, say).

    Args:
        model: the :class:`~pdcouple.model.CoupledModel`.
        constraints: the problem's Dirichlet :class:`~pdcouple.bcs.Constraints`.
        loads: the problem's loads (tractions, body and nodal forces).
        law: the bond law (its ``s0``, ``brittle`` and, softening, ``damage``).
    """

    def __init__(self, model, constraints, loads: Sequence, law):
        self.model, self.law = model, law
        s0 = getattr(law, "s0", None)
        gauged = law.brittle or callable(getattr(law, "damage", None))
        usable = isinstance(s0, float | int) and s0 > 0 and gauged
        self.s0 = float(s0) if usable else 1.0
        nodes, comm = model.nodes, model.comm
        # owned cells with no PD vertex: the elements whose nodes no bond pulls on (each cell once)
        owned = np.arange(len(nodes.cells)) < dfx.num_owned(model.domain.mesh, 2)
        cells = np.flatnonzero(owned & ~nodes.is_pd[nodes.cells].any(axis=1))
        points = np.concatenate(comm.allgather(nodes.x[_concentrated(model, constraints, loads)]))
        if len(points) and len(cells):
            d, _ = cKDTree(points).query(nodes.x[nodes.cells[cells]].reshape(-1, 2))
            cells = cells[(d.reshape(len(cells), -1) > REACH * model.horizon * (1 + 1e-9)).all(axis=1)]
        self.cells = cells
        self._operator = gradient_operator(model, cells)  # once: a commit evaluates these cells only
        pd = np.concatenate(comm.allgather(nodes.x[nodes.pd_owned]))
        centres = nodes.x[nodes.cells[cells]].mean(axis=1)
        self.distance = cKDTree(pd).query(centres)[0] if len(pd) and len(cells) else np.zeros(len(cells))
        self.examined = comm.allreduce(len(cells)) if usable else 0  # the same on every rank

    def note(self, u: dfx.Function) -> str | None:
        """The warning (the same on every rank) if an examined element is strained as far as bonds
        fail for displacement `u` (collective), else None."""
        if not self.examined:
            return None
        comm = self.model.comm
        ratio = largest_principal(strain_of(*self._operator, _nodal(self.model, u))) / self.s0
        worst, root = max(comm.allgather((float(ratio.max(initial=-np.inf)), comm.rank)))
        if worst <= 1.0:
            return None
        if self.law.brittle:
            lost = "past the stretch at which bonds break"
        else:
            d = float(np.asarray(self.law.damage(np.array([worst * self.s0])))[0])
            if d < CONTINUUM_DAMAGE:
                return None
            lost = f"where bonds would have lost {100 * d:.0f} % of their strength"
        where = None
        if comm.rank == root:
            k, nodes = int(np.argmax(ratio)), self.model.nodes
            where = (tuple(nodes.x[nodes.cells[self.cells[k]]].mean(axis=0)), float(self.distance[k]))
        centre, distance = comm.bcast(where, root=root)
        return (
            f"the continuum is strained past the critical stretch: the largest principal strain is "
            f"{worst:.3g} s0 in the element at {_fmt(centre)}, {distance:.3g} from the nearest PD "
            f"node, {lost}. Elements never break, so a crack cannot grow there (one that left the PD zone "
            "through a free edge, a hole or a notch, goes on in FEM uncracked) and the load from "
            "here on is too high (run.peak_before_interface is the peak before it): enlarge the PD "
            "zone to cover that element, or let it grow with the crack (pdcouple.adaptive)"
        )


def _concentrated(model, constraints, loads: Sequence) -> np.ndarray:
    """Owned nodes of the supports and loads that concentrate strain (see the module's docstring;
    collective).

    Decided per node, whatever the conditions that hold it (a clamp written as ux = 0 and uy = 0
    was taken for two rollers, review): a node is a support if an imposed value moves it, if both
    its components are held, or if its one held component is not that of a roller line (collinear
    nodes normal to the component, :func:`pdcouple.bcs.pd_against_rollers`' rule) with at least
    three of the line's nodes within two horizons (three point supports on a line are not one).
    """
    comm, nodes, reach = model.comm, model.nodes, REACH * model.horizon
    node, component = constraints.dofs // 2, constraints.dofs % 2
    held = np.zeros((nodes.n_local, 2), bool)
    held[node, component] = True
    moved = np.zeros(nodes.n_local, bool)
    moved[node[constraints.values != 0.0]] = True
    on_roller = np.zeros(nodes.n_local, bool)
    for k in range(len(constraints.labels)):
        line = _roller_line(comm, constraints, nodes.x, k, 1e-6 * model.horizon)
        if line is None:
            continue
        mine = node[constraints.owner == k]
        counts = cKDTree(line[2]).query_ball_point(nodes.x[mine], reach, return_length=True)
        on_roller[mine[np.asarray(counts, dtype=int) >= 3]] = True
    support = held.any(axis=1) & (moved | held.all(axis=1) | ~on_roller)
    concentrated = [load for load in loads if not isinstance(load, BodyForce)]
    if comm.allreduce(len(concentrated)):  # the same list on every rank
        f = external_force(model, concentrated)
        try:
            support[: nodes.n_owned] |= np.abs(f.getArray(readonly=True).reshape(-1, 2)).max(axis=1) > 0
        finally:
            f.destroy()
    return np.flatnonzero(support[: nodes.n_owned])
