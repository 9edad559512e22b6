"""The assembled coupled matrix, entry by entry, against an independent numpy assembly.

A 7 x 5 node grid (dx = 1 cm, thickness 0.5 m) with a 3 x 3 node PD zone
[0.02, 0.04] x [0.01, 0.03]. The expected matrix is built here from scratch:

* FEM-node rows: the plane-stress element stiffness (Q4 with 2 x 2 Gauss
  points, TRI constant strain) of every cell that is not all-PD, written into
  the rows of its FEM vertices only (all columns, PD ones included);
* PD-node rows: bonds only. Bond i -> j has k = c beta V^2 / L with
  c = 9 E / (pi h delta^3), V = h dx^2, and beta the area of the disc of radius
  delta around i inside j's grid cell, here by adaptive quadrature of the
  chord length (not the polygon/sector formula of the code). Block (i, j) is
  -k e e^T, block (i, i) the sum of k e e^T.

The matrix of ``CoupledOperator(model, constrained=[]).jacobian()`` is gathered
to every rank (so the test also runs under MPI) and compared with it. Named
entries: a PD row (all bonds PD-PD), a FEM row (corner), a hybrid element and
two hybrid bonds.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np
import pytest
from mpi4py import MPI
from scipy.integrate import quad

import pdcouple as pdc
from pdcouple import _dolfinx as dfx
from pdcouple.assembly import CoupledOperator

COMM = MPI.COMM_WORLD
DX, NX, NY = 0.01, 7, 5
PD_BOX = (2, 1, 4, 3)  # grid indices of the PD zone corners
E, NU, H = 2.0e11, 1.0 / 3.0, 0.5
RECTANGLE = Path(__file__).resolve().parents[1] / "meshes" / "rectangle.py"
pytestmark = pytest.mark.mpi  # cheap, and partition-sensitive: bonds and outlines cross ranks
CASES = [("quad", "right", 1.5), ("tri", "right", 1.5), ("tri", "left", 1.0), ("quad", "right", 2.0)]


# --- independent expected matrix ---------------------------------------------------------
def node(ix: int, iy: int) -> int:
    return iy * NX + ix


def grid_index(x: np.ndarray) -> np.ndarray:
    return np.rint(np.asarray(x) / DX).astype(int)


def is_pd(ix, iy) -> bool:
    return PD_BOX[0] <= ix <= PD_BOX[2] and PD_BOX[1] <= iy <= PD_BOX[3]


def beta(offset, m: float) -> float:
    """Area of disc(0, m) inside the unit cell centred at `offset`, by quadrature over x."""
    cx, cy = offset

    def chord(x):
        r2 = m * m - x * x
        if r2 <= 0.0:
            return 0.0
        h = math.sqrt(r2)
        return max(0.0, min(cy + 0.5, h) - max(cy - 0.5, -h))

    a, b = max(cx - 0.5, -m), min(cx + 0.5, m)
    if a >= b:
        return 0.0
    kinks = [s * math.sqrt(m * m - y * y) for y in (cy - 0.5, cy + 0.5) if abs(y) < m for s in (-1, 1)]
    points = [p for p in kinks if a < p < b] or None
    return quad(chord, a, b, points=points, epsabs=1e-14, epsrel=1e-13, limit=200)[0]


def elasticity() -> np.ndarray:
    return E / (1 - NU**2) * np.array([[1, NU, 0], [NU, 1, 0], [0, 0, (1 - NU) / 2]])


def strain_matrix(dNdx: np.ndarray, dNdy: np.ndarray) -> np.ndarray:
    B = np.zeros((3, 2 * len(dNdx)))
    B[0, 0::2], B[1, 1::2] = dNdx, dNdy
    B[2, 0::2], B[2, 1::2] = dNdy, dNdx
    return B


def q4_stiffness(X: np.ndarray) -> np.ndarray:
    """Bilinear rectangle (vertices in any order), 2 x 2 Gauss points."""
    lo, hi = X.min(axis=0), X.max(axis=0)
    a, b = (hi - lo) / 2
    xa, ya = np.sign(X[:, 0] - (lo[0] + hi[0]) / 2), np.sign(X[:, 1] - (lo[1] + hi[1]) / 2)
    K = np.zeros((8, 8))
    g = 1 / math.sqrt(3)
    for xi in (-g, g):
        for eta in (-g, g):
            B = strain_matrix(xa * (1 + eta * ya) / (4 * a), ya * (1 + xi * xa) / (4 * b))
            K += H * a * b * B.T @ elasticity() @ B
    return K


def tri_stiffness(X: np.ndarray) -> np.ndarray:
    (x1, y1), (x2, y2), (x3, y3) = X
    twice_area = (x2 - x1) * (y3 - y1) - (x3 - x1) * (y2 - y1)
    dNdx = np.array([y2 - y3, y3 - y1, y1 - y2]) / twice_area
    dNdy = np.array([x3 - x2, x1 - x3, x2 - x1]) / twice_area
    B = strain_matrix(dNdx, dNdy)
    return H * abs(twice_area) / 2 * B.T @ elasticity() @ B


def bond_block(offset, m: float) -> np.ndarray:
    """k e e^T of the bond with grid offset `offset` (units of dx)."""
    xi = np.asarray(offset, dtype=float)
    L = np.linalg.norm(xi) * DX
    e = xi / np.linalg.norm(xi)
    c = 9 * E / (math.pi * H * (m * DX) ** 3)
    k = c * beta(offset, m) * (H * DX**2) ** 2 / L
    return k * np.outer(e, e)


def expected_matrix(cells: list[np.ndarray], m: float) -> np.ndarray:
    """Coupled stiffness in the numbering node(ix, iy), dofs 2 n + component."""
    n = NX * NY
    K = np.zeros((2 * n, 2 * n))
    xy = np.array([(ix, iy) for iy in range(NY) for ix in range(NX)])
    pd = np.array([is_pd(*p) for p in xy])
    for cell in cells:
        if pd[cell].all():
            continue
        X = xy[cell] * DX
        Ke = q4_stiffness(X) if len(cell) == 4 else tri_stiffness(X)
        dofs = (2 * cell[:, None] + np.arange(2)).ravel()
        for a, v in enumerate(cell):
            if not pd[v]:
                K[2 * v : 2 * v + 2, dofs] += Ke[2 * a : 2 * a + 2]
    for i in np.flatnonzero(pd):
        for j in range(n):
            offset = tuple(xy[j] - xy[i])
            if j == i or beta(offset, m) <= 1e-12:
                continue
            kee = bond_block(offset, m)
            K[2 * i : 2 * i + 2, 2 * j : 2 * j + 2] -= kee
            K[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] += kee
    return K


# --- the code's matrix -------------------------------------------------------------------
def _gather(*arrays):
    parts = COMM.allgather(arrays)
    return [np.concatenate([p[k] for p in parts]) for k in range(len(arrays))]


@functools.cache
def assembled(cell: str, diagonal: str, m: float):
    """(dense matrix in the node(ix, iy) numbering, cells as node(ix, iy) lists, model counts)."""
    size = dict(length=(NX - 1) * DX, height=(NY - 1) * DX, dx=DX, pd_box=tuple(v * DX for v in PD_BOX))
    domain = pdc.mesh_from_script(RECTANGLE, COMM, cell=cell, diagonal=diagonal, **size)
    model = pdc.CoupledModel(domain, pdc.Material(E, NU), thickness=H, horizon_factor=m)
    op = CoupledOperator(model, constrained=np.zeros(0, dtype=np.int64))
    M, cells = dense(op.jacobian(), model)
    counts = (model.n_pd, model.n_bonds)
    op.destroy()
    return M, cells, counts


def dense(A, model) -> tuple[np.ndarray, list]:
    """A gathered to every rank as a dense matrix in the node(ix, iy) numbering, and the cells."""
    r0, r1 = A.getOwnershipRange()
    rows, cols, vals = [], [], []
    for r in range(r0, r1):
        c, v = A.getRow(r)
        rows.append(np.full(len(c), r))
        cols.append(c)
        vals.append(v)
    rows, cols, vals = _gather(np.concatenate(rows), np.concatenate(cols), np.concatenate(vals))
    nodes = model.nodes
    g, x = _gather(nodes.global_index[: nodes.n_owned], nodes.x[: nodes.n_owned])
    ij = grid_index(x)
    mine = np.empty(len(g), dtype=int)
    mine[g] = ij[:, 1] * NX + ij[:, 0]
    to_mine = lambda d: 2 * mine[d // 2] + d % 2  # noqa: E731
    M = np.zeros((2 * len(g), 2 * len(g)))
    np.add.at(M, (to_mine(rows), to_mine(cols)), vals)
    owned = nodes.cells[: dfx.num_owned(model.domain.mesh, 2)]
    (cell_xy,) = _gather(nodes.x[owned])
    return M, [c[:, 1] * NX + c[:, 0] for c in grid_index(cell_xy)]


def block(M: np.ndarray, i: int, j: int) -> np.ndarray:
    return M[2 * i : 2 * i + 2, 2 * j : 2 * j + 2]


@pytest.fixture(params=CASES, ids=[f"{c}-{d}-m{m:g}" for c, d, m in CASES])
def case(request):
    return request.param


# --- tests -------------------------------------------------------------------------------
def test_partial_volumes_by_quadrature_match_known_values():
    """The quadrature itself: full cells, a quarter disc, zero outside."""
    assert beta((0, 0), 0.5) == pytest.approx(math.pi / 4, rel=1e-12)
    assert beta((1, 0), 3.0) == pytest.approx(1.0, rel=1e-12)
    assert beta((2, 0), 1.5) == 0.0
    quarter = sum(beta((i, j), 3.0) for i in range(-4, 5) for j in range(-4, 5))
    assert quarter == pytest.approx(math.pi * 9, rel=1e-10)


def test_whole_matrix(case):
    M, cells, (n_pd, n_bonds) = assembled(*case)
    K = expected_matrix(cells, case[2])
    assert n_pd == 9
    pd_rows = [i for i in range(NX * NY) if is_pd(i % NX, i // NX)]
    assert n_bonds == sum(np.any(block(K, i, j)) for i in pd_rows for j in range(NX * NY) if j != i)
    assert np.max(np.abs(M - K)) <= 1e-10 * np.max(np.abs(K))
    assert not np.allclose(M, M.T, rtol=0, atol=1e-6 * np.max(np.abs(K)))  # the coupling is not symmetric


def test_pd_row_holds_bonds_only(case):
    """Centre PD node (0.03, 0.02): bonds to its family, no element contribution."""
    M, _, _ = assembled(*case)
    m, i = case[2], node(3, 2)
    offsets = [(a, b) for a in range(-3, 4) for b in range(-3, 4) if (a, b) != (0, 0)]
    family = {node(3 + a, 2 + b): (a, b) for a, b in offsets if beta((a, b), m) > 1e-12}
    scale = np.max(np.abs(M))
    for j in range(NX * NY):
        expected = -bond_block(family[j], m) if j in family else np.zeros((2, 2))
        if j == i:
            expected = sum(bond_block(off, m) for off in family.values())
        assert np.max(np.abs(block(M, i, j) - expected)) <= 1e-10 * scale, j
    assert len(family) == (8 if m <= 1.5 else 20)


def test_hybrid_bonds(case):
    """PD node (0.02, 0.01) at the zone's corner, bonded to FEM nodes (0.01, 0) and (0.02, 0)."""
    M, _, _ = assembled(*case)
    m, i = case[2], node(2, 1)
    scale = np.max(np.abs(M))
    diagonal = block(M, i, node(1, 0))
    c = 9 * E / (math.pi * H * (m * DX) ** 3)
    k = c * beta((1, 1), m) * (H * DX**2) ** 2 / (math.sqrt(2) * DX)
    assert np.max(np.abs(diagonal - (-k / 2) * np.ones((2, 2)))) <= 1e-10 * scale
    k = c * beta((0, 1), m) * (H * DX**2) ** 2 / DX
    below = block(M, i, node(2, 0))
    assert np.max(np.abs(below - np.array([[0.0, 0.0], [0.0, -k]]))) <= 1e-10 * scale


def test_fem_rows_and_hybrid_element():
    """Q4, m = 1.5: FEM rows are element rows, PD columns included; PD vertices get no element rows."""
    M, _, _ = assembled("quad", "right", 1.5)
    scale = np.max(np.abs(M))
    corner = q4_stiffness(np.array([(0, 0), (1, 0), (0, 1), (1, 1)]) * DX)  # cell [0, dx]^2
    for a, j in enumerate((node(0, 0), node(1, 0), node(0, 1), node(1, 1))):
        assert np.max(np.abs(block(M, node(0, 0), j) - corner[0:2, 2 * a : 2 * a + 2])) <= 1e-10 * scale
    assert np.count_nonzero(M[0:2]) == 2 * 8  # the corner row couples to its 4 cell nodes only
    # Hybrid element [0.01, 0.02] x [0, 0.01]: vertices (1,0), (2,0), (1,1) FEM, (2,1) PD. FEM node
    # (1,0) and PD node (2,1) share only this cell: the FEM row holds its element entry ...
    hybrid = q4_stiffness(np.array([(1, 0), (2, 0), (1, 1), (2, 1)]) * DX)
    fem_row = block(M, node(1, 0), node(2, 1))
    assert np.max(np.abs(fem_row - hybrid[0:2, 6:8])) <= 1e-10 * scale
    assert np.max(np.abs(fem_row)) > 0.01 * scale
    # ... while the PD row of (2,1) holds the bond to (1,0) and nothing of the element.
    pd_row = block(M, node(2, 1), node(1, 0))
    assert np.max(np.abs(pd_row + bond_block((-1, -1), 1.5))) <= 1e-10 * scale
    assert np.max(np.abs(pd_row - fem_row.T)) > 0.01 * scale
    # The PD vertex gets nothing from the hybrid element's FEM vertex (2,0) except its bond.
    assert np.max(np.abs(block(M, node(2, 1), node(2, 0)) + bond_block((0, -1), 1.5))) <= 1e-10 * scale


def test_a_linear_problem_gives_its_assembled_system_before_any_solve():
    """LinearProblem.system(): the PD rows were zero in problem.operator.A until a solve wrote
    the bonds (fresh user porting a MATLAB code); system() gives A and b assembled, A the
    matrix checked above, identity rows at the Dirichlet dofs, b their values."""
    size = dict(length=(NX - 1) * DX, height=(NY - 1) * DX, dx=DX, pd_box=tuple(v * DX for v in PD_BOX))
    model = pdc.CoupledModel(pdc.mesh_from_script(RECTANGLE, COMM, **size), pdc.Material(E, NU), thickness=H)
    op = CoupledOperator(model, constrained=np.zeros(0, dtype=np.int64))
    _, cells = dense(op.jacobian(), model)
    op.destroy()
    K = expected_matrix(cells, 3.0)
    left = lambda x: np.isclose(x[0], 0.0)  # noqa: E731
    with pdc.LinearProblem(model, [pdc.Dirichlet(left, ux=1e-6, uy=0.0)]) as problem:
        A, b = problem.system()
        M, _ = dense(A, model)
        held = np.flatnonzero(np.repeat(np.arange(NX * NY) % NX == 0, 2))  # node(0, iy), both dofs
        free = np.setdiff1d(np.arange(2 * NX * NY), held)
        assert np.max(np.abs(M[free] - K[free])) <= 1e-10 * np.max(np.abs(K))
        assert np.array_equal(M[held], np.eye(2 * NX * NY)[held])
        assert COMM.allreduce(float(np.abs(b.getArray()).sum())) == pytest.approx(NY * 1e-6, rel=1e-12)
        b.destroy()
