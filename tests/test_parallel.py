"""Distributed models equal serial ones: nodes, bonds, solutions, reactions.

Every rank also builds the same model on ``MPI.COMM_SELF`` and solves it
serially; nodes are matched by coordinates. Serially the comparison is
trivial, but the code path is the same.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest
from mpi4py import MPI
from scipy.spatial import cKDTree

import pdcouple as pdc

COMM = MPI.COMM_WORLD
RECTANGLE = Path(__file__).resolve().parents[1] / "meshes" / "rectangle.py"
pytestmark = pytest.mark.mpi


def _gather(*arrays):
    parts = COMM.allgather(arrays)
    return [np.concatenate([p[k] for p in parts]) for k in range(len(arrays))]


def small_grid(comm, m: float = 2.0) -> pdc.CoupledModel:
    """7 x 5 nodes, dx = 1 cm, a 3 x 3 node PD zone: bonds reach far beyond one cell."""
    domain = pdc.mesh_from_script(
        RECTANGLE, comm, length=0.06, height=0.04, dx=0.01, pd_box=(0.02, 0.01, 0.04, 0.03)
    )
    return pdc.CoupledModel(domain, pdc.Material(2e11, 1 / 3), horizon_factor=m)


def test_shared_nodes_have_one_coordinate():
    """Ghost copies of a node carry the owner's coordinates bitwise (the outline must be watertight)."""
    nodes = small_grid(COMM).nodes
    g, x = _gather(nodes.global_index, nodes.x)
    order = np.lexsort((x[:, 1], x[:, 0], g))
    g, x = g[order], x[order]
    same = g[1:] == g[:-1]
    assert not np.any(x[1:][same] != x[:-1][same])


@pytest.mark.parametrize("cell", ["quad", "tri"])
def test_node_coordinates_do_not_depend_on_the_partition(cell):
    """Coordinates, dx and the micromodulus bitwise as on one rank: from the mesh's geometry, not
    evaluated cell by cell (whose last bits followed the cells a rank held: dx and every PD row's
    entries differed by 1 ulp between 1 and 3 ranks, review)."""
    size = dict(length=0.06, height=0.04, dx=0.01 / 3, pd_box=(0.02, 0.01, 0.04, 0.03), cell=cell)
    models = [
        pdc.CoupledModel(pdc.mesh_from_script(RECTANGLE, comm, **size), pdc.Material(2e11, 1 / 3))
        for comm in (COMM, MPI.COMM_SELF)
    ]
    here, alone = models[0].nodes, models[1].nodes
    tag, x = _gather(here.gmsh_tag[: here.n_owned], here.x[: here.n_owned])
    tag1, x1 = alone.gmsh_tag[: alone.n_owned], alone.x[: alone.n_owned]
    assert np.array_equal(x[np.argsort(tag)], x1[np.argsort(tag1)])
    assert models[0].grid.dx == models[1].grid.dx and models[0].micromodulus == models[1].micromodulus


@pytest.mark.parametrize("m", [1.5, 2.0, 3.0])
def test_bonds_do_not_depend_on_the_partition(m):
    """No interior bond is lost to a visibility test on a partitioned outline."""
    model = small_grid(COMM, m)
    serial = small_grid(MPI.COMM_SELF, m)
    invisible = COMM.allreduce(model.family.n_cut_invisible)
    counts = COMM.allgather((model.n_bonds, serial.n_bonds))
    assert invisible == 0
    assert all(a == b for a, b in counts)


# --- solutions --------------------------------------------------------------------------
SQUARE = dict(length=0.06, height=0.06, dx=1e-3, pd_box=(0.01, 0.01, 0.05, 0.05))
MESHES = {
    "Q4": dict(cell="quad"),
    "TRI-random": dict(cell="tri", diagonal="random"),
    "gmsh-TRI": dict(cell="tri", band=5e-3, coarse=4e-3),
}
CASES = [("coupled", "Q4"), ("coupled", "TRI-random"), ("coupled", "gmsh-TRI"), ("pd", "Q4")]


def solve(comm, model_kind: str, mesh: str):
    """A plate clamped on the left, sheared on the right: a non-uniform field through a large PD zone."""
    domain = pdc.mesh_from_script(RECTANGLE, comm, **SQUARE, **MESHES[mesh])
    zone = "PD" if model_kind == "coupled" else pdc.ALL
    model = pdc.CoupledModel(domain, pdc.Material(2e11, 1 / 3), pd_zone=zone)
    bcs = [pdc.Dirichlet("left", ux=0.0, uy=0.0), pdc.Dirichlet("bottom", uy=0.0)]
    loads = [pdc.Traction("right", (3e7, 2e7)), pdc.BodyForce((0.0, -1e9))]
    problem = pdc.LinearProblem(model, bcs, loads)
    u = problem.solve()
    n = model.nodes.n_owned
    x, U = model.nodes.x[:n].copy(), u.x.array.reshape(-1, 2)[:n].copy()
    reactions = problem.reactions()
    problem.destroy()
    return model, x, U, reactions


@functools.cache
def distributed(model_kind: str, mesh: str):
    return solve(COMM, model_kind, mesh)


@pytest.mark.parametrize("model_kind, mesh", CASES, ids=[f"{a}-{b}" for a, b in CASES])
def test_distributed_equals_serial(model_kind, mesh):
    model, x, U, reactions = distributed(model_kind, mesh)
    _, xs, Us, rs = solve(MPI.COMM_SELF, model_kind, mesh)
    x, U = _gather(x, U)
    dist, match = cKDTree(x).query(xs)
    assert len(x) == len(xs) == model.n_nodes
    assert COMM.allreduce(float(dist.max()), op=MPI.MAX) <= 1e-12
    assert len(np.unique(match)) == len(xs)
    diff = np.abs(U[match] - Us).max() / np.abs(Us).max()
    assert COMM.allreduce(diff, op=MPI.MAX) <= 1e-10
    scale = max(np.abs(r).max() for r in rs.values())
    worst = max(np.abs(np.subtract(reactions[k], rs[k])).max() for k in rs) / scale
    assert COMM.allreduce(worst, op=MPI.MAX) <= 1e-10


def test_bonds_cross_ranks_beyond_the_ghost_layer():
    """The coupled Q4 case above needs extra ghosts: bond ends that no local cell touches."""
    model, *_ = distributed("coupled", "Q4")
    extra = COMM.allreduce(model.family.n_ext - model.nodes.n_local, op=MPI.MAX)
    n_bonds = COMM.allreduce(model.family.n_bonds)
    assert n_bonds == model.n_bonds > 0
    if COMM.size > 1:
        assert extra > 0
    else:
        assert extra == 0


def test_both_directions_of_a_bond_have_one_stretch():
    """i -> j and j -> i of a PD-PD pair: equal stretches to the last bit on every partition.
    Summed in the order of each rank's local dofs, a pair split between ranks came out 1 ulp
    apart (128 of 354 such pairs on 2 ranks), and sequential PMB broke one direction only (review)."""
    model = pdc.CoupledModel(
        pdc.mesh_from_script(RECTANGLE, COMM, **SQUARE), pdc.Material(2e11, 1 / 3), thickness=1.0
    )
    from pdcouple.assembly import CoupledOperator

    op = CoupledOperator(model, np.zeros(0, dtype=np.int64))
    fam = model.family
    x = fam.x
    U = np.column_stack([np.sin(37.0 * x[:, 0] + 11.0 * x[:, 1]), np.cos(23.0 * x[:, 1] - 7.0 * x[:, 0])])
    s = op.stretch(1e-3 * U)
    pd = fam.is_pd[fam.j]
    gi, gj, s = _gather(fam.global_index[fam.i][pd], fam.global_index[fam.j][pd], s[pd])
    forward = dict(zip(zip(gi.tolist(), gj.tolist()), s.tolist()))
    mates = [forward[(j, i)] for i, j in zip(gi.tolist(), gj.tolist())]
    assert len(forward) == len(gi) > 0
    assert np.array_equal(np.array(mates), s)
    op.destroy()


# --- every rank count of this run -----------------------------------------------------------
def solve_on_first(k: int, model_kind: str, mesh: str):
    """Solve on the first k ranks of this run; (x, U, reactions, owned nodes per rank) on every rank."""
    sub = COMM.Split(0 if COMM.rank < k else MPI.UNDEFINED, COMM.rank)
    part = None
    if sub != MPI.COMM_NULL:
        model, x, U, reactions = solve(sub, model_kind, mesh)
        part = (x, U, reactions, model.nodes.n_owned)
        sub.Free()
    parts = [p for p in COMM.allgather(part) if p is not None]
    x = np.concatenate([p[0] for p in parts])
    U = np.concatenate([p[1] for p in parts])
    return x, U, parts[0][2], [p[3] for p in parts]


@pytest.mark.parametrize("model_kind, mesh", [("coupled", "Q4"), ("coupled", "gmsh-TRI")])
def test_every_rank_count_agrees(model_kind, mesh):
    """1, 2, ..., n ranks (the first k of an n-rank run), each partitioned its own way: one solution.

    Under ``mpirun -n 3`` this compares 1, 2 and 3 ranks directly (to 1e-10 relative),
    where test_distributed_equals_serial compares each rank count with a serial solve.
    """
    x1, U1, r1, _ = solve_on_first(1, model_kind, mesh)
    scale = max(np.abs(r).max() for r in r1.values())
    for k in range(2, COMM.size + 1):
        x, U, r, owned = solve_on_first(k, model_kind, mesh)
        assert len(owned) == k and min(owned) > 0  # k parts, none empty
        dist, match = cKDTree(x).query(x1)
        assert dist.max() <= 1e-12 and len(np.unique(match)) == len(x1) == len(x)
        assert np.abs(U[match] - U1).max() / np.abs(U1).max() <= 1e-10
        assert max(np.abs(np.subtract(r[key], r1[key])).max() for key in r1) / scale <= 1e-10


def test_group_nodes_do_not_depend_on_the_partition():
    """Every node of a curve group is selected on any partition: a rank can own a vertex of a
    tagged facet that it does not hold (a triangle touching the edge at one vertex); the L-panel's
    triangles on 3 ranks lost one node of 'ledge', on 4 ranks one of 'inner', before the pick was
    shared between the ranks holding a node."""
    lpanel = RECTANGLE.parent / "lpanel.py"
    kw = dict(
        dx=10e-3, pd_box=(0.0, 0.2, 0.28, 0.35), band=5 * 10e-3, cell="tri", coarse=25e-3, patch=(0.47, 0.02)
    )
    models = {}
    for name, comm in (("distributed", COMM), ("serial", MPI.COMM_SELF)):
        domain = pdc.mesh_from_script(lpanel, comm, **kw)
        models[name] = pdc.CoupledModel(domain, pdc.Material(25e9, 0.18), band_poisson=True)
    groups = sorted(models["serial"].domain.facet_groups)
    assert len(groups) >= 5
    for group in groups:
        picked = {}
        for name, model in models.items():
            nodes = model.nodes
            sel = pdc.bcs.select_nodes(model, group)
            (x,) = _gather(nodes.x[sel[sel < nodes.n_owned]]) if name == "distributed" else (nodes.x[sel],)
            r = np.round(x, 9)  # coordinates equal to round-off sort alike
            picked[name] = x[np.lexsort((r[:, 1], r[:, 0]))]
        assert picked["distributed"].shape == picked["serial"].shape, group
        assert np.allclose(picked["distributed"], picked["serial"], rtol=0, atol=1e-12), group


def test_one_rank_may_ask_for_the_model_summary():
    """summary() is not collective (fresh user: `if rank == 0: print(model.summary())` hung)."""
    model = small_grid(COMM)
    mine = model.summary() if COMM.rank == 0 else None
    everyone = model.summary()
    assert COMM.bcast(mine, root=0) == everyone
    assert everyone["n_cells"] == COMM.allreduce(model.domain.mesh.topology.index_map(2).size_local)
