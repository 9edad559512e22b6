"""Invariants of partial volumes, bond forces and families, on seeded random cases (issue 7).

``hypothesis`` is not installed: random cases come from numpy generators with
fixed seeds, so every run (and every rank) sees the same cases. Under MPI the
arrays are gathered or reduced before any assertion.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from _support import small_plate
from mpi4py import MPI
from scipy import integrate

import pdcouple as pdc
from pdcouple import _dolfinx as dfx
from pdcouple.assembly import CoupledOperator
from pdcouple.family import RULES, Template, disc_square_area, elastic_moment_error, partial_volume
from pdcouple.geometry import Boundary

COMM = MPI.COMM_WORLD
RECTANGLE = Path(__file__).parent.parent / "meshes" / "rectangle.py"
E, NU = 2e11, 1.0 / 3.0
DX = 1e-3
M_VALUES = (1, 1.5, 2, 3, 3.5, 4, 5)


def gather(*arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    """Concatenate per-rank arrays on every rank (rank order)."""
    parts = COMM.allgather(arrays)
    return tuple(np.concatenate([p[k] for p in parts]) for k in range(len(arrays)))


def global_max(value: float) -> float:
    return COMM.allreduce(float(value), op=MPI.MAX)


# --- partial volumes (no mesh) ---------------------------------------------------------------
@pytest.mark.parametrize("rule", RULES)
@pytest.mark.parametrize("m", M_VALUES)
def test_partial_volume_symmetric_and_in_range(m, rule):
    t = Template.make(m, rule)
    assert np.all(t.beta > 0.0) and np.all(t.beta <= 1.0)
    index = {tuple(o): k for k, o in enumerate(t.offsets)}
    mirror = np.array([index[tuple(-o)] for o in t.offsets])  # every -o is in the template
    assert np.array_equal(t.beta[mirror], t.beta)  # bit for bit
    assert np.array_equal(t.length[mirror], t.length)
    assert np.array_equal(t.direction[mirror], -t.direction)
    # the grid's other symmetries (x <-> y, x -> -x) to round-off
    swapped = partial_volume(t.offsets[:, ::-1], m, rule)
    flipped = partial_volume(t.offsets * [-1, 1], m, rule)
    assert np.allclose(swapped, t.beta, rtol=0, atol=1e-14) and np.allclose(
        flipped, t.beta, rtol=0, atol=1e-14
    )


@pytest.mark.parametrize("m", M_VALUES)
def test_full_family_area_is_the_horizon_disc(m):
    """sum(beta dx^2) + own cell dx^2 = pi delta^2: exact rule to round-off, linear within a few %."""
    disc = math.pi * m**2  # units of dx^2
    exact = Template.make(m, "exact").beta.sum() + 1.0
    assert abs(exact / disc - 1.0) <= 1e-12
    linear = Template.make(m, "linear").beta.sum() + 1.0
    # linear rule: +6.4 % at m = 1, +4.3 % at m = 2, < 1 % from m = 3 (measured)
    assert abs(linear / disc - 1.0) <= (0.07 if m < 3 else 0.01)


def _area_by_quadrature(cx: float, cy: float, r: float) -> float:
    """Area of disc(0, r) and the unit square at (cx, cy) as a 1D integral of chord lengths."""
    a, b, c, d = cx - 0.5, cx + 0.5, cy - 0.5, cy + 0.5
    lo, hi = max(a, -r), min(b, r)
    if lo >= hi:
        return 0.0

    def chord(x):
        s = math.sqrt(max(r * r - x * x, 0.0))
        return max(0.0, min(d, s) - max(c, -s))

    kinks = [s * math.sqrt(r * r - y * y) for y in (c, d) if abs(y) < r for s in (-1, 1)]
    points = sorted(p for p in kinks if lo < p < hi)
    value, _ = integrate.quad(chord, lo, hi, points=points or None, epsabs=1e-14, epsrel=1e-13, limit=200)
    return value


def test_disc_square_area_against_quadrature():
    rng = np.random.default_rng(20240607)
    near_r = rng.uniform(0.5, 6.0, 120)
    angle, off = rng.uniform(0, 2 * np.pi, 120), near_r + rng.uniform(-0.7, 0.7, 120)
    centres = np.vstack(
        [
            off[:, None] * np.column_stack([np.cos(angle), np.sin(angle)]),  # squares cut by the circle
            rng.uniform(-6.0, 6.0, (50, 2)),  # anywhere
            rng.uniform(-0.5, 0.5, (20, 2)),  # square containing the disc centre
            [[0.0, 0.0], [3.0, 0.0], [2.0, 2.0], [0.5, 0.5]],  # grid-aligned cases
        ]
    )
    radii = np.concatenate(
        [near_r, rng.uniform(0.2, 6.0, 50), rng.uniform(0.05, 1.5, 20), [0.3, 3.0, 3.0, 1.0]]
    )
    ours = np.array([disc_square_area(c, r)[0] for c, r in zip(centres, radii, strict=True)])
    reference = np.array([_area_by_quadrature(*c, r) for c, r in zip(centres, radii, strict=True)])
    assert np.max(np.abs(ours - reference)) <= 1e-10
    assert np.isclose(ours[-4], math.pi * 0.3**2, rtol=1e-14)  # disc inside the square
    assert np.count_nonzero((reference > 0) & (reference < 1)) > 100  # many cut cells were tested


def test_point_in_body_beside_straight_edges():
    """Grid positions in line with an edge but outside the body are outside, whatever the
    round-off in the edge end points (as meshes on several ranks have it)."""
    rng = np.random.default_rng(99)
    n = 16  # the square [0, 16]^2 cut into unit boundary facets
    t = np.arange(n, dtype=float)
    corners = [
        np.column_stack([t, 0 * t]),
        np.column_stack([n + 0 * t, t]),
        np.column_stack([n - t, n + 0 * t]),
        np.column_stack([0 * t, n - t]),
    ]
    ring = np.concatenate(corners)
    for trial in range(20):
        # each facet has its own copy of its end points (from the rank owning it), so the
        # two facets at a vertex disagree on it by round-off
        segments = np.stack([ring, np.roll(ring, -1, axis=0)], axis=1)
        segments = segments + rng.choice([-1.0, 0.0, 1.0], segments.shape) * 1.1e-16 * rng.random()
        boundary = Boundary(segments[rng.permutation(len(segments))], tol=1e-6)
        k = np.arange(1, 4, dtype=float)
        outside = np.concatenate(
            [
                np.column_stack([-k, 0 * k]),  # left of the bottom edge's line
                np.column_stack([n + k, 0 * k]),
                np.column_stack([-k, n + 0 * k]),
                np.column_stack([n + k, n + 0 * k]),
                np.column_stack([0 * k, -k]),
                np.column_stack([n + 0 * k, n + k]),
            ]
        )
        inside = np.array([[1.0, 1.0], [8.0, 0.5], [15.0, 15.0], [0.5, 8.0]])
        on = np.array([[0.0, 0.0], [3.0, 0.0], [16.0, 7.0], [5.0, 16.0]])
        assert not np.any(boundary.contains(outside)), trial
        assert np.all(boundary.contains(inside)) and np.all(boundary.contains(on)), trial


# --- models ----------------------------------------------------------------------------------
def _domain(**params) -> pdc.Domain:
    return pdc.mesh_from_script(RECTANGLE, COMM, **params)


def _build(name: str) -> pdc.CoupledModel:
    mat = pdc.Material(E, NU)
    if name in ("pure_pd", "pure_pd_corrected"):
        domain = _domain(length=0.016, height=0.016, dx=DX, cell="quad")
        return pdc.CoupledModel(domain, mat, pd_zone="all", moment_correction=name == "pure_pd_corrected")
    coupled = dict(length=0.02, height=0.016, dx=DX, pd_box=(0.007, 0.005, 0.013, 0.011))
    if name == "coupled_quad":
        return pdc.CoupledModel(_domain(**coupled, cell="quad"), mat)
    if name == "coupled_tri":
        domain = _domain(**coupled, cell="tri", diagonal="random", band=3 * DX, coarse=2 * DX, seed=3)
        return pdc.CoupledModel(domain, mat, horizon_factor=2.5)
    if name == "pure_fem":
        return pdc.CoupledModel(_domain(**coupled, cell="quad"), mat, pd_zone=None)
    raise ValueError(name)


@pytest.fixture(scope="module")
def models():
    cache: dict[str, tuple[pdc.CoupledModel, CoupledOperator]] = {}

    def get(name: str):
        if name not in cache:
            model = _build(name)
            cache[name] = (model, CoupledOperator(model, np.zeros(0, dtype=np.int64)))
        return cache[name]

    yield get
    for _, op in cache.values():
        op.destroy()


def internal_force(model, op, field) -> np.ndarray:
    """Owned internal forces (n_owned, 2) of a nodal field: array (n_local, 2) or f(x) -> (n, 2)."""
    u = dfx.Function(model.V)
    values = field(model.nodes.x) if callable(field) else field
    dfx.function_array(u)[:] = np.asarray(values, dtype=float).ravel()
    f = dfx.function_vector(u).duplicate()
    op.internal_force(dfx.function_vector(u), f)
    out = f.getArray().reshape(-1, 2).copy()
    f.destroy()
    return out


def random_table(model, seed: int, amplitude: float = 1e-6) -> np.ndarray:
    """A random displacement of every global node, the same on every rank.

    Indexed by global node number (not by coordinates: a node's coordinates
    differ between ranks by round-off).
    """
    return amplitude * np.random.default_rng(seed).standard_normal((model.n_nodes, 2))


@pytest.mark.mpi
@pytest.mark.parametrize("name", ["pure_pd", "coupled_quad", "coupled_tri", "pure_fem"])
def test_internal_force_is_the_jacobian_times_u_for_intact_bonds(models, name):
    """Elastic, intact bonds: the internal force (continuum copy + bond sum) is A u, the matrix
    that SNES factorises. The continuum copy keeping its PD rows passed every matrix, patch and
    invariant test, caught only by the damage runs (mutation review)."""
    model, op = models(name)
    values = random_table(model, seed=9)[model.nodes.global_index]
    f = internal_force(model, op, values)
    A = op.jacobian()
    u = A.createVecRight()
    n = model.nodes.n_owned
    u.setArray(values[:n].ravel())
    Au = A.createVecLeft()
    A.mult(u, Au)
    Au_owned = Au.getArray().reshape(-1, 2)
    scale = global_max(np.abs(Au_owned).max(initial=0.0))
    assert scale > 0 and global_max(np.abs(f - Au_owned).max(initial=0.0)) <= 1e-12 * scale
    for v in (u, Au):
        v.destroy()


@pytest.mark.mpi
@pytest.mark.parametrize("name", ["pure_pd", "coupled_quad", "coupled_tri"])
def test_bonds_symmetric_and_forces_equal_and_opposite(models, name):
    model, _ = models(name)
    fam = model.family
    U = random_table(model, seed=11)[fam.global_index]  # extended local nodes
    s = np.einsum("ij,ij->i", U[fam.j] - U[fam.i], fam.direction) / fam.length
    force = (model.bond_stiffness() * fam.length * s)[:, None] * fam.direction  # on node i
    gi, gj, pdj, beta, length, F = gather(
        fam.global_index[fam.i], fam.global_index[fam.j], fam.is_pd[fam.j], fam.beta, fam.length, force
    )
    key = gi * model.n_nodes + gj
    order = np.argsort(key)
    pp = np.flatnonzero(pdj)  # PD-PD bonds: the reverse bond must exist
    rev = order[np.searchsorted(key[order], gj[pp] * model.n_nodes + gi[pp])]
    assert np.array_equal(key[rev], gj[pp] * model.n_nodes + gi[pp]), "a PD-PD bond without its reverse"
    assert np.array_equal(beta[rev], beta[pp]) and np.array_equal(length[rev], length[pp])
    assert np.array_equal(F[rev], -F[pp])  # equal and opposite, bit for bit
    assert len(pp) > 0 and (name == "pure_pd") == (len(pp) == len(gi))


@pytest.mark.mpi
def test_pure_pd_internal_forces_sum_to_zero(models):
    model, op = models("pure_pd")
    f = internal_force(model, op, random_table(model, seed=5)[model.nodes.global_index])
    total = COMM.allreduce(f.sum(axis=0))
    scale = COMM.allreduce(float(np.abs(f).sum()))
    assert np.all(np.abs(total) <= 1e-13 * scale)


def _scale(model, op) -> float:
    """Size of internal forces of a random field of amplitude 1e-6 (reference for round-off)."""
    field = random_table(model, seed=2)[model.nodes.global_index]
    return global_max(np.abs(internal_force(model, op, field)).max(initial=0.0))


@pytest.mark.mpi
@pytest.mark.parametrize("name", ["pure_fem", "coupled_quad", "coupled_tri", "pure_pd"])
def test_rigid_motions_give_no_internal_force(models, name):
    model, op = models(name)
    scale = _scale(model, op)
    shift = np.array([1e-6, -0.7e-6])
    f_shift = internal_force(model, op, lambda x: np.broadcast_to(shift, x.shape))
    assert global_max(np.abs(f_shift).max(initial=0.0)) <= 1e-10 * scale
    # infinitesimal rotation about the middle: W antisymmetric, e.(W e) = 0 for every bond
    theta, centre = 1e-4, np.array([0.01, 0.008])
    f_rot = internal_force(
        model, op, lambda x: theta * np.column_stack([-(x[:, 1] - centre[1]), x[:, 0] - centre[0]])
    )
    assert global_max(np.abs(f_rot).max(initial=0.0)) <= 1e-10 * scale


def _interior(model) -> np.ndarray:
    """Owned nodes farther than the longest bond from the boundary of the square [0, 0.016]^2."""
    x = model.nodes.x[: model.nodes.n_owned]
    dist = np.minimum(x, 0.016 - x).min(axis=1)
    return np.flatnonzero(dist > model.family.template.reach * model.grid.dx * (1 + 1e-9))


@pytest.mark.mpi
@pytest.mark.parametrize(
    "kind, strain, W_classical",
    [
        ("equibiaxial", (1.0, 1.0), E / (1.0 - NU)),  # W = E/(1 - nu) eps^2
        ("uniaxial strain", (1.0, 0.0), 0.5 * E / (1.0 - NU**2)),  # W = E/(2 (1 - nu^2)) eps^2
    ],
)
def test_uniform_stretch_gives_pd_bulk_response(models, kind, strain, W_classical):
    """Pure PD, plane stress, nu = 1/3, m = 3, exact partial volumes, u = eps (a x, b y).

    Interior nodes (complete, uncut families) carry no internal force: the bond sum
    of k L s e cancels between o and -o. Their strain energy density
    W = 1/2 sum_j 1/2 c s^2 L beta V_j matches the classical one up to the
    discretisation of the horizon integral: the bond sum evaluates int xi dA over
    the disc at cell centres with partial areas (sum beta L instead of 2 pi m^3/3,
    and the cos^4 moment for uniaxial strain). That is +1.4 % (equibiaxial) and
    +2.2 % (uniaxial strain) for m = 3; the test asserts the model reproduces
    exactly this template quadrature and that it stays within 3 %.
    """
    model, op = models("pure_pd")
    eps = 1e-4
    a, b = strain
    stretch = lambda x: eps * np.column_stack([a * x[:, 0], b * x[:, 1]])  # noqa: E731
    f = internal_force(model, op, stretch)
    inner = _interior(model)
    fam = model.family
    U = stretch(fam.x)
    s = np.einsum("ij,ij->i", U[fam.j] - U[fam.i], fam.direction) / fam.length
    k_L_s = np.abs(model.bond_stiffness() * fam.length * s)
    scale = global_max(np.bincount(fam.i, k_L_s, minlength=model.nodes.n_owned).max(initial=0.0))
    assert COMM.allreduce(len(inner)) == 81  # 9 x 9 nodes farther than 3.61 dx from the edges
    assert global_max(np.abs(f[inner]).max(initial=0.0)) <= 1e-12 * scale
    boundary = np.setdiff1d(np.arange(model.nodes.n_owned), inner)
    assert global_max(np.abs(f[boundary]).max(initial=0.0)) > 1e-3 * scale  # surface effect near free edges

    c, V = model.micromodulus, model.volume
    W = 0.25 * c * np.bincount(fam.i, s**2 * fam.length * fam.beta * V, minlength=model.nodes.n_owned)
    W_inner = np.concatenate(COMM.allgather(W[inner]))
    assert np.ptp(W_inner) <= 1e-12 * W_inner.max()  # the same at every interior node
    deviation = W_inner[0] / (W_classical * eps**2) - 1.0
    t = Template.make(model.horizon_factor, "exact")
    # s = eps (a cos^2 + b sin^2): int_disc (s/eps)^2 xi dA = pi/4 (3a^2 + 3b^2 + 2ab) m^3/3 (dx = 1)
    pattern = (a * t.direction[:, 0] ** 2 + b * t.direction[:, 1] ** 2) ** 2
    moment = np.pi / 4 * (3 * a * a + 3 * b * b + 2 * a * b) * model.horizon_factor**3 / 3
    quadrature = (t.beta * t.length * pattern).sum() / moment - 1.0
    assert abs(deviation - quadrature) <= 1e-10
    assert abs(deviation) <= 0.03, f"{kind}: PD energy density deviates {deviation:+.4%} from classical"
    # the errors a coarse family's warning gives: W = (C11 (a^2 + b^2) + 2 C12 a b) eps^2 / 2, C11 = 3 C12
    c11, c12 = elastic_moment_error(t, model.horizon_factor)
    expected = (3 * c11 * (a * a + b * b) + 2 * c12 * a * b) / (3 * (a * a + b * b) + 2 * a * b)
    assert abs(deviation - expected) <= 1e-10


@pytest.mark.mpi
@pytest.mark.parametrize(
    "strain, W_classical", [((1.0, 1.0), E / (1.0 - NU)), ((1.0, 0.0), 0.5 * E / (1.0 - NU**2))]
)
def test_moment_correction_gives_the_classical_energy_density(models, strain, W_classical):
    """moment_correction=True: interior nodes of a pure PD body under a uniform stretch store the
    classical energy density exactly (the +1.4 % / +2.2 % of the test above go), and their bond
    stiffness is the factor times the uncorrected one. Dropping the factor from
    bond_stiffness passed the suite (mutation review)."""
    model, op = models("pure_pd_corrected")
    eps, (a, b) = 1e-4, strain
    stretch = lambda x: eps * np.column_stack([a * x[:, 0], b * x[:, 1]])  # noqa: E731
    inner = _interior(model)
    fam = model.family
    U = stretch(fam.x)
    s = np.einsum("ij,ij->i", U[fam.j] - U[fam.i], fam.direction) / fam.length
    k = model.bond_stiffness()
    W = 0.25 * np.bincount(fam.i, k * (fam.length * s) ** 2, minlength=model.nodes.n_owned) / model.volume
    W_inner = np.concatenate(COMM.allgather(W[inner]))
    assert COMM.allreduce(len(inner)) == 81
    assert np.abs(W_inner / (W_classical * eps**2) - 1.0).max() <= 1e-10
    uncorrected = model.micromodulus * fam.beta * model.volume**2 / fam.length  # c beta V_i V_j / L
    np.testing.assert_allclose(k, fam.factor * uncorrected, rtol=1e-13, atol=0.0)
    assert np.ptp(fam.factor) > 1e-3  # the factors are not all one


# --- random meshes and PD zones ----------------------------------------------------------------
def _random_case(seed: int) -> dict:
    rng = np.random.default_rng(7000 + seed)
    m = float(rng.uniform(1.0, 4.0))
    cell = str(rng.choice(["quad", "tri"]))
    diagonal = str(rng.choice(["right", "left", "alternate", "random"]))
    band = None if rng.random() < 0.3 else int(math.ceil(m)) + int(rng.integers(0, 3))  # in dx, >= m
    w, h = int(rng.integers(1, 6)), int(rng.integers(1, 5))  # PD box in cells
    margin = max(int(math.ceil(m + 0.5)), band or 0)  # families never reach the free edges
    left, bottom = margin + int(rng.integers(0, 4)), margin + int(rng.integers(0, 4))
    right, top = margin + int(rng.integers(0, 4)), margin + int(rng.integers(0, 4))
    return dict(
        m=m,
        mesh=dict(
            length=(left + w + right) * DX,
            height=(bottom + h + top) * DX,
            dx=DX,
            pd_box=(left * DX, bottom * DX, (left + w) * DX, (bottom + h) * DX),
            cell=cell,
            diagonal=diagonal,
            band=None if band is None else band * DX,
            coarse=float(rng.uniform(1.5, 3.0)) * DX,
            seed=seed,
        ),
    )


@pytest.mark.mpi
@pytest.mark.parametrize("seed", range(14))
def test_random_meshes_families_and_patch_test(seed):
    case = _random_case(seed)
    p = case["mesh"]
    domain = pdc.mesh_from_script(RECTANGLE, COMM, **p)
    model = pdc.CoupledModel(domain, pdc.Material(E, NU), horizon_factor=case["m"])
    fam = model.family
    # every PD node lies a horizon away from the free edges: all families complete, none cut
    assert model.n_bonds == model.n_pd * len(fam.template.beta), case
    assert COMM.allreduce(fam.n_cut_invisible) == 0
    gi, gj, pdj = gather(fam.global_index[fam.i], fam.global_index[fam.j], fam.is_pd[fam.j])
    pairs = set(zip(gi[pdj].tolist(), gj[pdj].tolist(), strict=True))
    assert all((j, i) in pairs for i, j in pairs)

    eps, L = 1e-4, p["length"]
    bcs = [
        pdc.Dirichlet("left", ux=0.0),
        pdc.Dirichlet(lambda x: np.isclose(x[0], 0.0) & np.isclose(x[1], 0.0), uy=0.0),
        pdc.Dirichlet("right", ux=eps * L),
    ]
    problem = pdc.LinearProblem(model, bcs)
    u = dfx.function_array(problem.solve()).reshape(-1, 2)[: model.nodes.n_owned]
    x = model.nodes.x[: model.nodes.n_owned]
    exact = eps * np.column_stack([x[:, 0], -NU * x[:, 1]])  # uniaxial stress, nu = 1/3 everywhere
    error = global_max(np.abs(u - exact).max(initial=0.0))
    problem.destroy()
    assert error <= 1e-9 * eps * L, f"patch test error {error / (eps * L):.2e} for {case}"


@pytest.mark.mpi
@pytest.mark.parametrize("seed", range(8))
def test_random_pd_boxes_touching_edges_family_search(seed):
    """PD boxes anywhere, also on the free edges: the search completes, families are
    full away from the edges, cut exactly where grid positions fall outside the body."""
    rng = np.random.default_rng(9100 + seed)
    m = float(rng.uniform(1.0, 4.0))
    n_x, n_y = int(rng.integers(6, 14)), int(rng.integers(6, 14))
    x0, y0 = int(rng.integers(0, n_x - 2)), int(rng.integers(0, n_y - 2))
    x1, y1 = int(rng.integers(x0 + 1, n_x + 1)), int(rng.integers(y0 + 1, n_y + 1))
    cell = str(rng.choice(["quad", "tri"]))
    # gmsh 4.8 cannot always recombine the thin unstructured strips left beside a box on an
    # edge into quads: structured band + unstructured rest with triangles only here
    band = None if cell == "quad" or rng.random() < 0.3 else int(math.ceil(m)) + int(rng.integers(0, 2))
    domain = pdc.mesh_from_script(
        RECTANGLE,
        COMM,
        length=n_x * DX,
        height=n_y * DX,
        dx=DX,
        pd_box=(x0 * DX, y0 * DX, x1 * DX, y1 * DX),
        cell=cell,
        diagonal=str(rng.choice(["right", "left", "random"])),
        band=None if band is None else band * DX,
        coarse=2 * DX,
        seed=seed,
    )
    model = pdc.CoupledModel(domain, pdc.Material(E, NU), horizon_factor=m)
    fam, nodes = model.family, model.nodes
    pd = nodes.pd_owned
    count = np.bincount(fam.i, minlength=nodes.n_owned)[pd]
    # expected family size: the template offsets whose grid position lies in the rectangle
    pts = fam.grid.point(fam.grid.index(nodes.x[pd])[:, None, :] + fam.template.offsets[None])
    tol = 1e-9 * DX
    inside = (pts >= -tol).all(axis=2) & (pts <= np.array([n_x, n_y]) * DX + tol).all(axis=2)
    expected = np.count_nonzero(inside, axis=1)
    (mismatch,) = gather(count != expected)
    assert not np.any(mismatch), f"{int(mismatch.sum())} PD node(s) with a wrong family size (seed {seed})"
    gi, gj, pdj = gather(fam.global_index[fam.i], fam.global_index[fam.j], fam.is_pd[fam.j])
    pairs = set(zip(gi[pdj].tolist(), gj[pdj].tolist(), strict=True))
    assert all((j, i) in pairs for i, j in pairs)


# --- visibility at a re-entrant corner, by brute force -----------------------------------------
def _crosses_open_quadrant(p: np.ndarray, q: np.ndarray, corner=(0.25, 0.25), tol=1e-9) -> np.ndarray:
    """Whether segments p -> q pass through the open cut-out {x > X, y < Y} of the L-panel (an
    interval of the segment's parameter, not sampled points: a grazing bond is not missed; the
    cut-out shrunk by 1e-12 m for the round-off of node coordinates on its edges)."""
    lo, hi = np.zeros(len(p)), np.ones(len(p))
    for axis, sign in ((0, 1.0), (1, -1.0)):  # x > X, then -y > -Y
        a, d = sign * p[:, axis], sign * (q[:, axis] - p[:, axis])
        level = sign * corner[axis] + 1e-12
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (level - a) / d
        lo = np.where(d > 0, np.maximum(lo, t), lo)
        hi = np.where(d < 0, np.minimum(hi, t), hi)
        hi = np.where((d == 0) & (a <= level), -1.0, hi)  # parallel, on the body's side: never
    return hi - lo > tol


@pytest.mark.mpi
def test_no_bond_crosses_the_re_entrant_corner_of_the_l_panel():
    """Pure PD L-panel, dx = 10 mm, m = 3: every node's family is exactly the grid points of its
    horizon that lie in the (closed) L and that it sees without passing through the cut-out.
    Bonds through the corner changed the L-panel's peak by 2 % only (mutation review)."""
    domain = pdc.mesh_from_script(RECTANGLE.parent / "lpanel.py", COMM, dx=0.01, cell="quad")
    model = pdc.CoupledModel(domain, pdc.Material(E, NU), pd_zone="all", thickness=0.1)
    fam, n_own, dx = model.family, model.nodes.n_owned, model.grid.dx
    assert not np.any(_crosses_open_quadrant(fam.x[fam.i], fam.x[fam.j]))
    # brute force: every (owned node, template offset)
    t = fam.template
    pd_owned = np.flatnonzero(model.nodes.is_pd[:n_own])
    p = np.repeat(model.nodes.x[pd_owned], len(t.offsets), axis=0)
    q = p + np.tile(t.offsets * dx, (len(pd_owned), 1))
    tol = 1e-9 * dx
    in_l = np.all((q >= -tol) & (q <= 0.5 + tol), axis=1) & ~((q[:, 0] > 0.25 + tol) & (q[:, 1] < 0.25 - tol))
    seen = in_l & ~_crosses_open_quadrant(p, q)
    expected = seen.reshape(len(pd_owned), -1).sum(axis=1)
    have = np.bincount(fam.i, minlength=n_own)[pd_owned]
    assert np.array_equal(have, expected), np.flatnonzero(have != expected)[:5]
    hidden = COMM.allreduce(int(np.count_nonzero(in_l & ~seen)))
    assert hidden > 0 and COMM.allreduce(fam.n_cut_invisible) == hidden  # the corner hides some


@pytest.mark.mpi
@pytest.mark.parametrize("zone", [None, "PD"])
def test_self_balanced_tractions_are_in_balance_relative_to_one_side(zone):
    """Equal and opposite tractions have a zero resultant: the imbalance is measured against the
    force on one side (fresh user: a round-off reaction was the scale, 'relative' read 1.0)."""
    model = small_plate(COMM)
    if zone is None:
        model = pdc.CoupledModel(model.domain, pdc.Material(1.0, 1 / 3), pd_zone=None)
    corner = lambda x: np.isclose(x[0], 0.0) & np.isclose(x[1], 0.0)  # noqa: E731
    above = lambda x: np.isclose(x[0], 0.0) & np.isclose(x[1], 0.04)  # noqa: E731
    bcs = [pdc.Dirichlet(corner, ux=0.0, uy=0.0, name="pin"), pdc.Dirichlet(above, ux=0.0, name="roller")]
    t = 2.5e-3
    loads = [pdc.Traction("left", (-t, 0.0)), pdc.Traction("right", (t, 0.0))]
    with pdc.LinearProblem(model, bcs, loads=loads) as problem:
        problem.solve()
        balance = problem.out_of_balance()
    side = t * 0.04 * model.thickness
    assert balance["scale"] == pytest.approx(side, rel=1e-12)
    assert balance["relative"] < 1e-10  # a linear field: the coupling balances it too
    assert max(np.linalg.norm(r) for r in balance["reactions"].values()) < 1e-10 * side
