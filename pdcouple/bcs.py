"""Dirichlet conditions, tractions, body and nodal forces, reactions.

Dirichlet data select nodes of any kind (PD or FEM) by a physical curve group
or by a coordinate predicate, and fix one or both displacement components to a
constant or to a function of position. Conditions are imposed row-wise: the
constrained rows become identity rows, the reactions are the internal forces
minus the external ones at those dofs.
"""

from __future__ import annotations

import numbers
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import ufl
from mpi4py import MPI
from petsc4py import PETSc
from scipy.spatial import cKDTree

from . import _dolfinx as dfx
from .errors import BoundaryConditionError, raise_on_all, same_on_every_rank
from .nodes import _fmt

Where = str | int | Callable[[np.ndarray], np.ndarray]
Value = float | Callable[[np.ndarray], np.ndarray] | None


@dataclass
class Dirichlet:
    """Prescribed displacement on a curve group or on nodes picked by a predicate.

    Args:
        where: physical curve group name (or tag), or ``f(x) -> bool`` on
            node coordinates ``x`` of shape (2, n).
        ux, uy: value of each component (number or ``f(x)`` of shape (n,)),
            ``None`` to leave it free.
        value: ``f(x) -> (2, n)`` giving both components at once (instead of ux, uy).
        name: label for reactions (default: the group name; ``dirichlet_k`` for a tag or a
            predicate, k its position in the list).

    A node two conditions share (a corner) must get the same value of a component from both;
    its reaction is reported under the first of them in the list.
    """

    where: Where
    ux: Value = None
    uy: Value = None
    value: Callable[[np.ndarray], np.ndarray] | None = None
    name: str | None = None

    def label(self, k: int = 0) -> str:
        """The reactions' key: the name, else the group, else ``dirichlet_k`` (k: its position)."""
        if self.name:
            return self.name
        return self.where if isinstance(self.where, str) else f"dirichlet_{k}"


@dataclass
class Traction:
    """Surface traction (Pa) on a physical curve group, scaled by the load factor.

    Args:
        where: physical curve group name (or tag).
        value: ``(tx, ty)``, force per unit area of the face (the thickness times the curve).
    """

    where: str | int
    value: tuple[float, float]


@dataclass
class BodyForce:
    """Body force per unit volume over the whole body, scaled by the load factor.

    Args:
        value: ``(bx, by)`` in N/m^3 (gravity: density times g).
    """

    value: tuple[float, float]


@dataclass
class NodalForce:
    """A total force shared equally by the nodes picked by `where`, scaled by the load factor.

    Args:
        where: physical curve group name (or tag), or ``f(x) -> bool`` on node coordinates
            ``x`` of shape (2, n).
        value: ``(Fx, Fy)`` in N, the total over the picked nodes.
    """

    where: Where
    value: tuple[float, float]


def select_nodes(model, where: Where, what: str = "a node selector") -> np.ndarray:
    """Local nodes (owned and ghost) picked by a curve group or a predicate (collective).

    A group's nodes come from the tagged facets a rank holds, and a rank can
    own a vertex of such a facet without holding the facet (a triangle touching
    the boundary at one vertex): the pick is shared by a ghost update, so every
    rank sees every node of the group that it holds. A predicate that fails or
    gives the wrong shape on one rank is reported on every rank, naming `what`.
    """
    nodes = model.nodes
    if not callable(where) and (isinstance(where, bool) or not isinstance(where, (str, numbers.Integral))):
        raise BoundaryConditionError(  # the same input on every rank: raised on all
            f"{what}: where = {where!r} is neither a physical curve group (its name or tag) nor a "
            "predicate f(x) giving one bool per node (arguments swapped?)"
        )
    if callable(where):
        mask, message = None, None
        try:  # a user function failing on one rank only must not leave the others in a collective
            mask = np.asarray(where(nodes.x.T), dtype=bool)
            if mask.shape != (nodes.n_local,):
                message = (
                    f"{what}: its predicate returned shape {mask.shape} for {nodes.n_local} nodes; "
                    "it must return one bool per node (x is (2, n_nodes))"
                )
        except Exception as err:  # noqa: BLE001 - raised on every rank below
            message = f"{what}: its predicate failed: {type(err).__name__}: {err}"
        raise_on_all(model.comm, message, BoundaryConditionError)
        return np.flatnonzero(mask)
    from .model import vertex_to_node
    from .nodes import ghost_reduce

    mesh = model.domain.mesh
    facets = model.domain.facets_of(where)
    f2v = dfx.connectivity(mesh, 1, 0)
    flag = np.zeros(nodes.n_local)
    flag[vertex_to_node(mesh, nodes.cells)[f2v[facets]]] = 1.0
    return np.flatnonzero(ghost_reduce(nodes.imap, flag, "max") > 0.5)


def _components(bc: Dirichlet, x: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """(component, values at the nodes x) of the components `bc` constrains."""
    if bc.value is not None:
        both = np.asarray(bc.value(x.T), dtype=float)
        column = both[:, None] if both.shape == (2,) else both  # the same pair at every node
        if column.ndim != 2 or column.shape[0] != 2 or column.shape[1] not in (1, len(x)):
            raise ValueError(f"value(x) gave shape {both.shape} for {len(x)} nodes, expected (2, {len(x)})")
        both = np.broadcast_to(column, (2, len(x)))
        return [(0, both[0].copy()), (1, both[1].copy())]
    specs = [(c, spec) for c, spec in ((0, bc.ux), (1, bc.uy)) if spec is not None]
    return [(c, _values(spec, x)) for c, spec in specs]


def _bad_spec(bc: Dirichlet, label: str) -> str | None:
    """The message if ux or uy is neither None, a number nor a function (an array gave a raw
    IndexError on the ranks holding nodes of the condition, and a hang under MPI)."""
    for c, spec in (("ux", bc.ux), ("uy", bc.uy)):
        number = isinstance(spec, numbers.Real) and not isinstance(spec, bool)  # NaN: named at its node
        if not (spec is None or callable(spec) or number):
            return (
                f"Dirichlet condition {label!r}: {c} = {spec!r} is not a number or a function "
                "f(x) of the node coordinates x (2, n) giving n values"
            )
    if bc.value is not None and not callable(bc.value):
        return f"Dirichlet condition {label!r}: value = {bc.value!r} must be a function f(x) giving (2, n)"
    return None


def _signature(item) -> tuple:
    """What must be the same on every rank of a condition or load: its kind, where (a predicate by
    kind only), and its values when they are numbers."""

    def plain(v):
        if callable(v):
            return "a function"
        try:
            a = np.asarray(v, dtype=object)
        except Exception:  # noqa: BLE001 - any value has a repr
            return repr(v)[:200]
        # a long array by its shape (refused later as no number): its repr filled 72,000 characters
        return f"an array of shape {a.shape}" if a.size > 8 else repr(a.tolist())

    where = getattr(item, "where", None)
    fields = [plain(getattr(item, f)) for f in ("ux", "uy", "value", "name") if hasattr(item, f)]
    return (type(item).__name__, "a predicate" if callable(where) else repr(where), *fields)


def as_list(items, what: str, kinds) -> list:
    """`items` as a list; a single condition or load given bare is refused with its fix (it was a
    raw "object is not iterable"). The same input on every rank: raised on all."""
    if isinstance(items, kinds) or isinstance(items, (str, bytes)):
        raise BoundaryConditionError(f"{what} = {items!r} must be a list (or tuple): put it in [...]")
    try:
        return list(items)
    except TypeError:
        raise BoundaryConditionError(f"{what} = {items!r} must be a list (or tuple)") from None


def _values(spec: Value, x: np.ndarray) -> np.ndarray:
    if callable(spec):
        return np.broadcast_to(np.asarray(spec(x.T), dtype=float), (len(x),)).copy()
    return np.full(len(x), float(spec))


Load = Traction | BodyForce | NodalForce  # the loads a problem takes


@dataclass
class Constraints:
    """Owned constrained dofs, their values at unit load, and the condition of each."""

    dofs: np.ndarray
    values: np.ndarray
    owner: np.ndarray
    labels: list[str]


def resolve_dirichlet(model, bcs: Sequence[Dirichlet]) -> Constraints:
    """Dofs and values of the Dirichlet conditions; checks they fix the model.

    Raises on every rank if a condition selects no node, if none is given, or
    if together they leave a rigid-body motion free.
    """
    comm, nodes = model.comm, model.nodes
    bcs = as_list(bcs, "bcs", Dirichlet)
    same_on_every_rank(
        comm, "the Dirichlet conditions", [_signature(bc) for bc in bcs], BoundaryConditionError
    )
    dofs, vals, owner, labels, message = [], [], [], [], None
    if not bcs:
        message = "no Dirichlet condition: the stiffness is singular (rigid-body motions are free)"
    for k, bc in enumerate(bcs):
        label = bc.label(k)
        message = message or _bad_spec(bc, label)
        if bc.value is not None and (bc.ux is not None or bc.uy is not None):
            message = message or f"Dirichlet condition {label!r} gives value and ux/uy: give one of them"
        elif bc.value is None and bc.ux is None and bc.uy is None:
            message = message or f"Dirichlet condition {label!r} fixes no component: give ux, uy or value"
        sel = select_nodes(model, bc.where, f"Dirichlet condition {label!r}")
        sel = sel[sel < nodes.n_owned]
        labels.append(label)
        if comm.allreduce(len(sel)) == 0 and message is None:
            message = f"Dirichlet condition {label!r} selects no node"
        try:  # a user function that fails (or gives the wrong shape) on this rank only must not hang
            comps = _components(bc, nodes.x[sel])
        except Exception as err:  # noqa: BLE001 - raised on every rank below
            message = message or f"Dirichlet condition {label!r}: its values: {type(err).__name__}: {err}"
            continue
        for c, v in comps:
            message = message or _non_finite(v, sel, f"Dirichlet condition {label!r} u{'xy'[c]}", nodes)
            dofs.append(2 * sel + c)
            vals.append(v)
            owner.append(np.full(len(sel), k))
    d = np.concatenate(dofs) if dofs else np.zeros(0, np.int64)
    v = np.concatenate(vals) if vals else np.zeros(0)
    o = np.concatenate(owner) if owner else np.zeros(0, int)
    raise_on_all(comm, message or _conflict(d, v, o, labels, nodes), BoundaryConditionError)
    d, first = np.unique(d, return_index=True)  # a dof two conditions fix alike: the first's label
    cons = Constraints(d.astype(np.int64), v[first], o[first], labels)
    _check_rigid(model, cons)
    return cons


def pd_against_rollers(model, cons: Constraints) -> str | None:
    """The warning (the same on every rank) if PD nodes lie within one horizon of a roller, else
    None (collective).

    A roller here is a condition that fixes one component to zero on nodes along a line normal
    to it: the symmetry plane of a half or quarter model. PD families stop there as at a free
    edge, so the PD nodes next to it show PD's surface effect (a uniform field is not
    reproduced: 2.3e-2 of the displacement with the PD zone in the corner of a quarter plate,
    fresh user) where a symmetry plane is meant. A PD node counts when it lies within one horizon
    of the line and at least three of the roller's nodes lie within two horizons of it, so point
    supports (the three-point bending beam's two corners on y = 0) are not rollers; nor are
    imposed displacements.
    """
    if model.family is None:
        return None
    comm, nodes, delta = model.comm, model.nodes, model.horizon
    tol = 1e-6 * model.grid.dx
    pd_x = nodes.x[nodes.pd_owned]
    rollers, near = [], np.zeros(len(pd_x), bool)
    for k, label in enumerate(cons.labels):
        line = _roller_line(comm, cons, nodes.x, k, tol)
        if line is None:
            continue
        c, at, points = line
        close = np.flatnonzero(np.abs(pd_x[:, c] - at) < delta)
        counts = cKDTree(points).query_ball_point(pd_x[close], 2 * delta, return_length=True)
        here = close[np.asarray(counts, dtype=int) >= 3] if len(close) else close
        if comm.allreduce(len(here)):
            rollers.append(f"{label!r} (u{'xy'[c]} = 0 along {'xy'[c]} = {at:.6g})")
        near[here] = True
    count = comm.allreduce(int(np.count_nonzero(near)))
    if count == 0:
        return None
    mine = tuple(pd_x[np.flatnonzero(near)[0]]) if near.any() else None
    first = next(f for f in comm.allgather(mine) if f is not None)
    return (
        f"{count} PD nodes lie within one horizon of the roller{'s' * (len(rollers) > 1)} "
        f"{', '.join(rollers)} (the first at {_fmt(first)}): PD families stop "
        "there as at a free edge, so these nodes show PD's surface effect (not even a uniform field "
        "is reproduced). If it is a symmetry plane, PD does not model one: model the body across it, "
        "or keep the PD zone a horizon away from it; a support on the body's own edge (a platen, say) "
        "is a free edge to PD too, and its bonds may fail first there"
    )


def _roller_line(comm, cons: Constraints, x: np.ndarray, k: int, tol: float):
    """(fixed component, line coordinate, the nodes (every rank's)) of condition k if it fixes one
    component to zero on nodes along a line normal to it, else None (collective)."""
    mine = cons.owner == k
    local = (np.bincount(cons.dofs[mine] % 2, minlength=2), bool(np.all(cons.values[mine] == 0.0)))
    parts = comm.allgather(local)
    comps = sum(q[0] for q in parts)
    if np.count_nonzero(comps) != 1 or not all(q[1] for q in parts):
        return None
    c = int(np.argmax(comps))
    points = np.concatenate(comm.allgather(x[cons.dofs[mine] // 2]))
    if len(points) < 3 or np.ptp(points[:, c]) > tol:
        return None
    return c, round(float(points[0, c]) / tol) * tol + 0.0, points  # 0, not 1e-20


def _conflict(dofs: np.ndarray, values: np.ndarray, owner: np.ndarray, labels: list, nodes) -> str | None:
    """Two conditions that fix one dof to different values (the first one was kept, silently)."""
    order = np.lexsort((np.arange(len(dofs)), dofs))
    d, v = dofs[order], values[order]
    same = np.flatnonzero(d[1:] == d[:-1])
    tol = 1e-12 * np.maximum(np.abs(v[same]), np.abs(v[same + 1]))
    bad = same[np.abs(v[same] - v[same + 1]) > tol]
    if len(bad) == 0:
        return None
    a, b = order[bad[0]], order[bad[0] + 1]
    return (
        f"Dirichlet conditions {labels[owner[a]]!r} and {labels[owner[b]]!r} both fix u{'xy'[dofs[a] % 2]} "
        f"of the node at {_fmt(nodes.x[dofs[a] // 2])}, to {values[a]:.6g} and {values[b]:.6g}: "
        "give that node one value (leave the component free in one of them, or use a predicate)"
    )


def _non_finite(values: np.ndarray, sel: np.ndarray, what: str, nodes) -> str | None:
    bad = np.flatnonzero(~np.isfinite(values))
    if len(bad) == 0:
        return None
    n = sel[bad[0]]
    at = ", ".join(f"{v:.6g}" for v in nodes.x[n])
    return f"{what} = {values[bad[0]]} at node {nodes.gmsh_tag[n]} ({at}) is not a finite number"


def _check_rigid(model, cons: Constraints) -> None:
    """Refuse constraints that leave a rigid-body mode free (singular stiffness)."""
    x = model.nodes.x[cons.dofs // 2]
    comp = cons.dofs % 2
    centre = model.comm.allreduce(x.sum(axis=0) if len(x) else np.zeros(2))
    count = model.comm.allreduce(len(x))
    centre = centre / max(count, 1)
    xc = x - centre
    modes = np.column_stack([comp == 0, comp == 1, np.where(comp == 0, -xc[:, 1], xc[:, 0])]).astype(float)
    gram = model.comm.allreduce(modes.T @ modes)
    scale = max(np.max(np.abs(xc)) if len(xc) else 0.0, 1e-300)
    scale = model.comm.allreduce(scale, op=MPI.MAX)
    d = np.diag([1.0, 1.0, 1.0 / scale])
    eig, vec = np.linalg.eigh(d @ gram @ d)
    if eig[0] <= 1e-10 * max(eig[-1], 1e-300):
        free = ["x translation", "y translation", "rotation"][int(np.argmax(np.abs(vec[:, 0])))]
        raise BoundaryConditionError(
            f"the Dirichlet conditions leave a rigid-body motion free ({free}): the stiffness is "
            "singular; constrain more dofs"
        )


def external_force(model, loads: Sequence) -> PETSc.Vec:
    """Assembled external force vector of tractions, body and nodal forces."""
    V, h = model.V, model.thickness
    v = ufl.TestFunction(V)
    mesh = model.domain.mesh
    loads = as_list(loads, "loads", (Traction, BodyForce, NodalForce))
    same_on_every_rank(model.comm, "the loads", [_signature(load) for load in loads], BoundaryConditionError)
    raise_on_all(model.comm, _bad_loads(model, loads), BoundaryConditionError)
    terms = []
    for load in loads:
        if isinstance(load, Traction):
            ds = dfx.measure("ds", mesh, model.domain.facet_tags)(model.domain.facet_tag(load.where))
            terms.append(h * ufl.inner(dfx.Constant(mesh, np.asarray(load.value, float)), v) * ds)
        elif isinstance(load, BodyForce):
            dx = dfx.measure("dx", mesh)
            terms.append(h * ufl.inner(dfx.Constant(mesh, np.asarray(load.value, float)), v) * dx)
    f = dfx.ghosted_vector(dfx.index_map(V), 2)
    try:
        _assemble_loads(model, loads, terms, f)
    except BaseException:  # a nodal force that selects nothing, say: the vector goes too
        f.destroy()
        raise
    return f


def _bad_loads(model, loads: list) -> str | None:
    """The first problem of `loads` (collective: a traction's facets are counted on every rank)."""
    for k, load in enumerate(loads):
        if not isinstance(load, (Traction, BodyForce, NodalForce)):
            return f"load {k} = {load!r} is not a Traction, BodyForce or NodalForce"
        try:
            value = np.asarray(load.value, dtype=float)
            ok = value.shape == (2,) and bool(np.all(np.isfinite(value)))
        except (TypeError, ValueError):
            ok = False
        if not ok:
            name = f"{type(load).__name__} {_load_name(load, k)}"
            return f"{name}: value {load.value!r} must be two finite numbers"
    tractions = [(k, load) for k, load in enumerate(loads) if isinstance(load, Traction)]
    mesh = model.domain.mesh
    boundary = dfx.boundary_facets(mesh) if tractions else None  # the same on every rank
    for k, load in tractions:
        facets = model.domain.facets_of(load.where)  # an unknown group: MeshError on every rank
        owned = facets[facets < dfx.num_owned(mesh, 1)]
        inside = model.comm.allreduce(int(np.count_nonzero(~np.isin(owned, boundary))))
        if inside:
            return (
                f"Traction {_load_name(load, k)}: {inside} of its facets lie inside the body (between "
                "two cells), where a traction applies no force; a traction acts on the boundary (use a "
                "NodalForce for a force along a line inside the body)"
            )
    return None


def _load_name(load, k: int) -> str:
    """A load in messages: its group, else its position in the list."""
    where = getattr(load, "where", None)
    return f"on {where!r}" if isinstance(where, (str, numbers.Integral)) else f"{k} (a predicate)"


def _assemble_loads(model, loads, terms: list, f: PETSc.Vec) -> None:
    """`f` = the assembled `terms` (tractions, body forces) + the nodal forces of `loads`."""
    f.zeroEntries()
    if terms:
        L = dfx.form(sum(terms[1:], terms[0]))
        b = dfx.vector_for_form(L)
        b.zeroEntries()
        dfx.assemble_vector(b, L)
        b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
        f.getArray()[:] = b.getArray(readonly=True)
        b.destroy()
    F = f.getArray().reshape(-1, 2)
    for k, load in enumerate(loads):
        if isinstance(load, NodalForce):
            name = f"NodalForce {_load_name(load, k)}"
            sel = select_nodes(model, load.where, name)
            sel = sel[sel < model.nodes.n_owned]
            n = model.comm.allreduce(len(sel))
            raise_on_all(model.comm, None if n else f"{name} selects no node", BoundaryConditionError)
            F[sel] += np.asarray(load.value, float) / n


def reactions(cons: Constraints, residual: np.ndarray, comm) -> dict[str, list[float]]:
    """Sum of the reactions (internal minus external force) per Dirichlet condition."""
    out = {}
    for k, label in enumerate(cons.labels):
        sel = cons.owner == k
        r = np.zeros(2)
        np.add.at(r, cons.dofs[sel] % 2, residual[cons.dofs[sel]])
        total = [float(v) for v in comm.allreduce(r)]  # conditions sharing a label add up
        out[label] = [a + b for a, b in zip(out.get(label, (0.0, 0.0)), total)]
    return out


def out_of_balance(cons: Constraints, residual: np.ndarray, f_applied: np.ndarray, comm) -> dict:
    """Overall equilibrium: the sum of all internal forces, which should vanish.

    With r = f_int - f_ext (zero at free dofs after convergence, the reactions
    at constrained ones), sum(f_int) = sum(r) + sum(f_ext) = reactions +
    applied loads. A conservative discretisation gives zero; the FEM-PD
    coupling does not once the field is not linear (Ongaro et al., CMAME
    381, 2021). Reported relative to the largest of: the resultant of the
    applied loads, half the sum of their nodal magnitudes (the force on each
    side of loads that balance each other, such as equal and opposite
    tractions, whose resultant is zero), and the largest reaction of one
    condition (loading by imposed displacements).

    Args:
        residual: f_int - f_ext at the owned dofs.
        f_applied: the external force actually applied (owned dofs).
    """
    total = comm.allreduce(residual.reshape(-1, 2).sum(axis=0) + f_applied.reshape(-1, 2).sum(axis=0))
    applied = comm.allreduce(f_applied.reshape(-1, 2).sum(axis=0))
    spread = 0.5 * comm.allreduce(float(np.linalg.norm(f_applied.reshape(-1, 2), axis=1).sum()))
    per_bc = reactions(cons, residual, comm)
    largest = max([float(np.linalg.norm(v)) for v in per_bc.values()] + [0.0])
    scale = max(float(np.linalg.norm(applied)), spread, largest, 1e-300)
    return {
        "force": [float(v) for v in total],
        "relative": float(np.linalg.norm(total) / scale),
        "scale": scale,
        "reactions": per_bc,
    }
