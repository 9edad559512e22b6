"""Patch tests of the coupled FEM-PD method, and the bending case patch tests cannot see.

Acceptance cases of issue 2 (thesis section 3.3; Zaccariotto et al. 2018)::

    .venv/bin/python demos/patch_tests.py --out results/patch_tests [--quick]
    mpirun -n 2 .venv/bin/python demos/patch_tests.py --out results/patch_tests

Every case prints one table row; the last line (``norm: ...``) is a checksum of
all solutions, so that runs on different rank counts can be compared. The
script writes ``OUT/summary.json`` (``{"cases": [...], "refusals": [...],
"checks": [...]}``), ``OUT/summary.csv`` (the table) and ``OUT/bending.csv``
(tip forces), and exits with status 1 if a pass criterion fails.

Choices
-------
E = 200 GPa, thickness h = 1 m (forces are per metre), nu = 1/3 and plane
stress unless a case says otherwise, horizon delta = 3 dx, exact partial
volumes, MUMPS LU. Three models on every mesh: ``fem`` (no PD zone), ``pd``
(every node PD) and ``coupled`` (the PD square of the case, FEM elsewhere).
Meshes (``meshes/rectangle.py``): a regular grid of Q4 cells, of TRI cells with
the diagonals all ``right``, all ``left`` or ``random``, and gmsh meshes that
are structured only over the PD box and a band around it (5 dx wide) and
unstructured beyond, coarsening to 4 dx: triangles (``gmsh-TRI``) and
recombined quads (``gmsh-Q4``). Pure PD needs a grid everywhere, so ``pd`` runs
on the grid meshes only.

The cases
---------
1. ``uniaxial``: square 0.06 m, dx = 1 mm (61 x 61 nodes), PD square
   [0.03, 0.05] x [0.01, 0.03] (441 PD nodes); left edge u = 0, bottom edge
   v = 0, right edge u = 0.01 m. Exact: u = eps x, v = -nu' eps y with
   eps = 0.01 / 0.06.
2. ``rigid``: same meshes; the linearised roto-translation
   u = (R(theta) - I) x + t, du = -0.01 m, dv = 0.02 m, theta = pi/4, imposed
   on all four edges (one condition per edge). Exact: that field everywhere.
   Note that linearising a rotation this large is not rigid: (R - I) has the
   symmetric part (cos theta - 1) I, an isotropic strain of -0.29, which is
   what the bonds see (the skew part stretches no bond).
3. ``plate``: 0.05 x 0.03 m, dx = 0.2 mm (251 x 151 = 37,901 nodes), central
   PD square [0.02, 0.03] x [0.01, 0.02] (2,601 PD nodes); traction
   sigma = 100 MPa on the right edge, left edge u = 0, the node (0, 0) v = 0.
   Exact: u = sigma x / E', v = -nu' sigma y / E'.
4. ``bending``: cantilever 0.4 x 0.1 m, dx = 2.5 mm (161 x 41 nodes, Q4
   grid), left edge clamped, tip (right) edge v = 0.1 mm, u free, interior PD
   zone [0.15, 0.25] x [0.025, 0.075]. The tip force is the reaction Fy of the
   tip edge. There is no exact solution: ``max_rel_error`` is taken against
   the pure FEM solution on the same mesh with the same nu, and
   ``tip_force_ratio`` = tip force / FEM tip force.

E' and nu' are the in-plane constants: E' = E, nu' = nu in plane stress;
E' = E / (1 - nu^2), nu' = nu / (1 - nu) in plane strain.

Cases 1-3 run on every mesh for every model with nu = 1/3 in plane stress, and
on three meshes (``grid-Q4``, ``grid-TRI-random``, ``gmsh-Q4``) also with
nu = 0.25 in plane stress (Poisson check overridden, ``fem`` and ``coupled``:
bond-based PD has nu = 1/3 built in, so comparing ``pd`` with a nu = 0.25
continuum would measure the nu mismatch, not the surface effect) and with
nu = 1/4 in plane strain (all models). ``--quick`` keeps the cheap square cases
and a few plate cases. Case 4 runs ``fem``, ``coupled`` and ``pd`` with
nu = 1/3, ``coupled`` with nu = 0.18 and ``band_poisson=True`` (nu = 1/3 in
the elements within one horizon of the zone, 0.18 elsewhere) against ``fem``
with nu = 0.18, and records that ``coupled`` with nu = 0.18 everywhere is
refused by default (top-level key ``refusals``).

Measures: ``max_rel_error`` = max over nodes of |u - u_exact| / max |u_exact|;
``reaction_balance`` = |sum of reactions + applied load| / |applied load| for
the force-controlled plate, |sum of reactions| / largest |reaction of one
condition| for the displacement-driven cases. Pass (cases 1-3): ``fem`` and
``coupled`` max_rel_error <= 1e-9 and reaction_balance <= 1e-9; ``pd``
max_rel_error >= 1e-3. Case 4: ``coupled`` within 6% of ``fem`` with nu = 1/3,
and with nu = 0.18 plus the band; nu = 0.18 everywhere refused.

Why fem and coupled are exact for linear fields
-----------------------------------------------
Q1 and P1 contain the linear polynomials, so the exact field is in the
discrete space. It is uniform strain, hence (homogeneous material) uniform
stress sigma; the element force on node a summed over its elements is
the integral of sigma grad N_a over the support of N_a, which is zero for an
interior node (N_a vanishes on the support's boundary) and equals the
consistent traction load on a boundary node. So the linear field solves every
FEM row exactly. In the coupled model the FEM rows are the same: every element
around a FEM node is assembled (a FEM node is never a vertex of an all-PD
cell). A PD row holds bonds only; for u = H x + c the stretch of a bond of
direction e is s = e . H e, so the force on node i is sum_j k L (e . H e) e.
A PD family inside the body is complete and symmetric (offset xi and -xi with
the same k), so the terms cancel in pairs: the PD row is satisfied too. The
solution is the exact field to round-off, whatever the continuum nu and the
micromodulus: that is also why the patch test holds with nu = 0.25 in the
continuum and cannot reveal a Poisson mismatch. The reactions then balance the
load to round-off as well: the element forces dropped from PD rows and the
bond forces missing from FEM rows both vanish for a linear field.

Why pd shows a surface effect
-----------------------------
In a pure PD model the nodes within one horizon of a free surface, or of an
edge whose nodes are imposed, have truncated families: the sum above no longer
cancels and those nodes are softer than the bulk (bonds are missing). The
linear field is then not a solution; the PD answer deviates from it by 0.7%
(rigid, boundary imposed) to 3% (plate): the PD surface effect, well above the
1e-3 the pass criterion asks. Pure PD still balances its reactions to
round-off: every PD-PD pair is bonded both ways with opposite forces.

Why bending is needed to see the Poisson mismatch
-------------------------------------------------
In a linear field neither side of the interface depends on the other's
constitutive constants (see above), so any continuum nu passes. In bending
the strain varies and the rows near the interface are equilibrium equations of
two different materials meeting without a traction condition: PD rows see the
bond-based material (nu = 1/3 in plane stress), FEM rows the continuum. With
nu = 0.18 in the band the non-reciprocal coupling injects spurious forces and
the beam comes out about 2.6 times too stiff; with the PD nu in the elements
within one horizon of the zone it is within a few percent of FEM (measured:
tip force 0.953 of FEM with nu = 1/3, 0.951 with nu = 0.18 and the band;
pure PD 1.031). The coupled clamp reaction, however, does not balance the tip
force (``reaction_balance`` 0.14 for ``coupled`` in bending; clamp 1.11 of the
FEM tip force): a PD-FEM bond pushes on its PD node only and an element on its
FEM nodes only, so the coupling does not conserve momentum once the field is
not linear. Both deviations come from the discrete PD stiffness at
delta = 3 dx, which differs from the continuum one by about 2% (sum of
beta L e^4 over the family against its integral); they do not shrink with dx
but do with the horizon factor (tip / clamp: 0.87 / 1.30 at 2 dx, 0.95 / 1.11
at 3 dx, 0.98 / 1.05 at 4 dx).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mpi4py import MPI

import pdcouple as pdc
from pdcouple import PdcoupleWarning

ROOT = Path(__file__).resolve().parent.parent
RECTANGLE = ROOT / "meshes" / "rectangle.py"

E = 2.0e11
MODELS = ("fem", "pd", "coupled")
ZONES = {"fem": None, "pd": pdc.ALL, "coupled": "PD"}
PATCH_LOADS = ("uniaxial", "rigid", "plate")
LOADS = PATCH_LOADS + ("bending",)

EXACT_TOL = 1e-9  # fem / coupled: max_rel_error and reaction_balance
SURFACE_EFFECT = 1e-3  # pd: max_rel_error at least this
BENDING_TOL = 0.06  # coupled tip force within 6% of fem


# --- geometry and meshes --------------------------------------------------------------
@dataclass(frozen=True)
class Geometry:
    """A rectangle [0, length] x [0, height] with a PD box, on a grid of spacing dx.

    ``band`` and ``coarse`` are used by the gmsh meshes that are unstructured
    outside the PD box grown by ``band``.
    """

    length: float
    height: float
    dx: float
    pd_box: tuple[float, float, float, float]
    band: float
    coarse: float


SQUARE = Geometry(0.06, 0.06, 1e-3, (0.03, 0.01, 0.05, 0.03), band=5e-3, coarse=4e-3)
PLATE = Geometry(0.05, 0.03, 2e-4, (0.02, 0.01, 0.03, 0.02), band=1e-3, coarse=8e-4)
BEAM = Geometry(0.4, 0.1, 2.5e-3, (0.15, 0.025, 0.25, 0.075), band=12.5e-3, coarse=1e-2)
GEOMETRY = {"uniaxial": SQUARE, "rigid": SQUARE, "plate": PLATE, "bending": BEAM}


@dataclass(frozen=True)
class MeshKind:
    """How a geometry is meshed: element, diagonal orientation, structured or not."""

    name: str
    element: str  # "Q4" | "TRI"
    cell: str  # "quad" | "tri"
    diagonal: str = "right"
    unstructured: bool = False


MESHES = {
    m.name: m
    for m in (
        MeshKind("grid-Q4", "Q4", "quad"),
        MeshKind("grid-TRI-right", "TRI", "tri", "right"),
        MeshKind("grid-TRI-left", "TRI", "tri", "left"),
        MeshKind("grid-TRI-random", "TRI", "tri", "random"),
        MeshKind("gmsh-TRI", "TRI", "tri", unstructured=True),
        MeshKind("gmsh-Q4", "Q4", "quad", unstructured=True),
    )
}


def make_domain(load: str, mesh: str, comm) -> pdc.Domain:
    """The mesh of a load case (collective)."""
    g, kind = GEOMETRY[load], MESHES[mesh]
    params = dict(
        length=g.length, height=g.height, dx=g.dx, pd_box=g.pd_box, cell=kind.cell, diagonal=kind.diagonal
    )
    if kind.unstructured:
        params.update(band=g.band, coarse=g.coarse)
    return pdc.mesh_from_script(RECTANGLE, comm, **params)


# --- materials and cases --------------------------------------------------------------
@dataclass(frozen=True)
class Variant:
    """Continuum Poisson ratio, plane and the Poisson-band options of a case."""

    name: str
    nu: float
    plane: str = "stress"
    check_poisson: bool = True
    band_poisson: bool = False

    def in_plane(self) -> tuple[float, float]:
        """(E', nu') of the 2D law: plane strain stiffens E and raises nu."""
        if self.plane == "stress":
            return E, self.nu
        return E / (1.0 - self.nu**2), self.nu / (1.0 - self.nu)


DEFAULT = Variant("nu=1/3", 1.0 / 3.0)
NU_QUARTER = Variant("nu=0.25 stress, check off", 0.25, check_poisson=False)
PLANE_STRAIN = Variant("nu=1/4 strain", 0.25, plane="strain")
LOW_NU = Variant("nu=0.18", 0.18)
LOW_NU_BAND = Variant("nu=0.18, band 1/3", 0.18, band_poisson=True)


@dataclass(frozen=True)
class Case:
    load: str  # uniaxial | rigid | plate | bending
    model: str  # fem | pd | coupled
    mesh: str  # a key of MESHES
    variant: Variant = DEFAULT

    @property
    def name(self) -> str:
        return f"{self.load}/{self.model}/{self.mesh}/{self.variant.name}"


def make_model(domain: pdc.Domain, case: Case) -> pdc.CoupledModel:
    v = case.variant
    return pdc.CoupledModel(
        domain,
        pdc.Material(E=E, nu=v.nu),
        pd_zone=ZONES[case.model],
        plane=v.plane,
        band_poisson=v.band_poisson,
        check_poisson=v.check_poisson,
    )


# --- loadings -------------------------------------------------------------------------
@dataclass
class Loading:
    """Boundary conditions, loads and the exact field (None: compare with FEM)."""

    bcs: list
    loads: list
    exact: Callable[[np.ndarray], np.ndarray] | None
    force_controlled: bool


STRETCH = 0.01  # case 1: right edge displacement (m)
ROTATION = (-0.01, 0.02, math.pi / 4)  # case 2: du, dv, theta
SIGMA = 1e8  # case 3: traction (Pa)
TIP = 1e-4  # case 4: tip deflection (m)
SIDES = ("left", "right", "bottom", "top")


def rigid_field(x: np.ndarray) -> np.ndarray:
    """(R - I) x + t for points x of shape (2, n): the linearised roto-translation."""
    du, dv, theta = ROTATION
    c, s = math.cos(theta) - 1.0, math.sin(theta)
    return np.vstack([c * x[0] - s * x[1] + du, s * x[0] + c * x[1] + dv])


def make_loading(case: Case) -> Loading:
    Ep, nup = case.variant.in_plane()
    if case.load == "uniaxial":
        eps = STRETCH / SQUARE.length
        bcs = [
            pdc.Dirichlet("left", ux=0.0),
            pdc.Dirichlet("bottom", uy=0.0),
            pdc.Dirichlet("right", ux=STRETCH),
        ]
        return Loading(bcs, [], lambda x: np.vstack([eps * x[0], -nup * eps * x[1]]), False)
    if case.load == "rigid":
        bcs = [pdc.Dirichlet(side, value=rigid_field) for side in SIDES]
        return Loading(bcs, [], rigid_field, False)
    if case.load == "plate":
        tol = 1e-6 * PLATE.dx
        pin = pdc.Dirichlet(lambda x: (np.abs(x[0]) < tol) & (np.abs(x[1]) < tol), uy=0.0, name="pin")
        bcs = [pdc.Dirichlet("left", ux=0.0), pin]
        loads = [pdc.Traction("right", (SIGMA, 0.0))]
        return Loading(bcs, loads, lambda x: np.vstack([SIGMA * x[0] / Ep, -nup * SIGMA * x[1] / Ep]), True)
    if case.load == "bending":
        bcs = [
            pdc.Dirichlet("left", ux=0.0, uy=0.0, name="clamp"),
            pdc.Dirichlet("right", uy=TIP, name="tip"),
        ]
        return Loading(bcs, [], None, False)
    raise ValueError(f"unknown load {case.load!r}; choose from {LOADS}")


# --- running a case -------------------------------------------------------------------
def _owned(model: pdc.CoupledModel, u) -> tuple[np.ndarray, np.ndarray]:
    n = model.nodes.n_owned
    return model.nodes.x[:n], u.x.array.reshape(-1, 2)[:n].copy()


def _solve(model: pdc.CoupledModel, loading: Loading):
    with warnings.catch_warnings():
        if model.n_pd == model.n_nodes:  # pure PD shows the surface effect at the rollers on purpose
            warnings.filterwarnings(
                "ignore", r".* PD nodes lie within one horizon of the roller", PdcoupleWarning
            )
        problem = pdc.LinearProblem(model, loading.bcs, loading.loads)
    try:
        u = problem.solve()
        x, U = _owned(model, u)
        return x, U, problem.reactions(), problem.applied_load()
    finally:
        problem.destroy()


def max_rel_error(U: np.ndarray, reference: np.ndarray, comm) -> float:
    """max over nodes of |U - reference| / max |reference| (all ranks)."""
    num = comm.allreduce(float(np.linalg.norm(U - reference, axis=1).max(initial=0.0)), op=MPI.MAX)
    den = comm.allreduce(float(np.linalg.norm(reference, axis=1).max(initial=0.0)), op=MPI.MAX)
    return num / den


def reaction_balance(reactions: dict, applied: np.ndarray, force_controlled: bool) -> float:
    """|sum R + F| / |F| (force control) or |sum R| / max |R_condition| (displacement)."""
    R = np.sum([np.asarray(r) for r in reactions.values()], axis=0)
    if force_controlled:
        return float(np.linalg.norm(R + applied) / np.linalg.norm(applied))
    scale = max(np.linalg.norm(r) for r in reactions.values())
    return float(np.linalg.norm(R + applied) / scale)


def run_case(case: Case, comm, domain: pdc.Domain | None = None) -> dict:
    """Solve one case and measure it (collective; the same dict on every rank).

    Args:
        domain: the case's mesh if already built (see :func:`make_domain`).
    """
    start = time.perf_counter()
    domain = domain if domain is not None else make_domain(case.load, case.mesh, comm)
    model = make_model(domain, case)
    loading = make_loading(case)
    x, U, reactions, applied = _solve(model, loading)
    extra = {}
    if loading.exact is not None:
        reference = loading.exact(x.T).T
    else:  # bending: the pure FEM solution on the same mesh (same node layout)
        fem = Case(case.load, "fem", case.mesh, case.variant)
        x_ref, reference, r_ref, _ = _solve(make_model(domain, fem), loading)
        same = comm.allreduce(bool(np.array_equal(x_ref, x)), op=MPI.LAND)
        if not same:
            raise RuntimeError("the FEM reference has another node layout")
        tip = reactions["tip"][1]
        extra = {
            "tip_force": tip,
            "fem_tip_force": r_ref["tip"][1],
            "tip_force_ratio": tip / r_ref["tip"][1],
            "clamp_force": -reactions["clamp"][1],
        }
    summary = model.summary()
    kind = MESHES[case.mesh]
    return {
        "name": case.name,
        "load": case.load,
        "element": kind.element,
        "model": case.model,
        "mesh": case.mesh,
        "n_nodes": summary["n_nodes"],
        "n_pd_nodes": summary["n_pd_nodes"],
        "n_bonds": summary["n_bonds"],
        "max_rel_error": max_rel_error(U, reference, comm),
        "reaction_balance": reaction_balance(reactions, applied, loading.force_controlled),
        **extra,
        "variant": case.variant.name,
        "nu": case.variant.nu,
        "plane": case.variant.plane,
        "band_poisson": case.variant.band_poisson,
        "check_poisson": case.variant.check_poisson,
        "u_norm": math.sqrt(comm.allreduce(float(np.sum(U * U)))),
        "reactions": reactions,
        "ranks": comm.size,
        "seconds": comm.allreduce(time.perf_counter() - start, op=MPI.MAX),
    }


def refusal(case: Case, comm, domain: pdc.Domain | None = None) -> dict:
    """Try to build a model that must be refused; record the error message."""
    domain = domain if domain is not None else make_domain(case.load, case.mesh, comm)
    message = None
    try:
        make_model(domain, case)
    except pdc.MaterialError as err:
        message = str(err)
    return {
        "name": case.name,
        "load": case.load,
        "model": case.model,
        "mesh": case.mesh,
        "nu": case.variant.nu,
        "refused": message is not None,
        "message": message,
    }


# --- the case lists -------------------------------------------------------------------
def _models(mesh: str) -> tuple[str, ...]:
    return ("fem", "coupled") if MESHES[mesh].unstructured else MODELS


VARIANT_MESHES = ("grid-Q4", "grid-TRI-random", "gmsh-Q4")
QUICK_PLATE = (("grid-Q4", "fem"), ("grid-Q4", "coupled"), ("gmsh-TRI", "coupled"))


def patch_cases(quick: bool = False) -> list[Case]:
    """Cases 1-3: every mesh and model, plus the nu = 0.25 variants on a few meshes."""
    cases = []
    for load in PATCH_LOADS:
        cases += [Case(load, model, mesh) for mesh in MESHES for model in _models(mesh)]
        for mesh in VARIANT_MESHES:
            cases += [Case(load, model, mesh, NU_QUARTER) for model in ("fem", "coupled")]
            cases += [Case(load, model, mesh, PLANE_STRAIN) for model in _models(mesh)]
    if quick:
        cases = [c for c in cases if c.load != "plate" or (c.mesh, c.model) in QUICK_PLATE]
        cases = [c for c in cases if c.load != "plate" or c.variant == DEFAULT or c.model == "coupled"]
    return cases


def bending_cases() -> list[Case]:
    return [Case("bending", m, "grid-Q4") for m in ("fem", "coupled", "pd")] + [
        Case("bending", "fem", "grid-Q4", LOW_NU),
        Case("bending", "coupled", "grid-Q4", LOW_NU_BAND),
    ]


BENDING_REFUSED = Case("bending", "coupled", "grid-Q4", LOW_NU)


# --- pass criteria --------------------------------------------------------------------
def checks(rows: list[dict], refusals: list[dict]) -> list[dict]:
    """The pass criteria of the issue, each with its worst measured value."""
    out = []

    def add(name, values, limit, at_most=True):
        if values:
            worst = max(values) if at_most else min(values)
            passed = worst <= limit if at_most else worst >= limit
            out.append(
                {
                    "check": name,
                    "value": worst,
                    "limit": limit,
                    "at_most": at_most,
                    "passed": bool(passed),
                    "n_cases": len(values),
                }
            )

    patch = [r for r in rows if r["load"] in PATCH_LOADS]
    exact = [r for r in patch if r["model"] in ("fem", "coupled")]
    add("fem/coupled max_rel_error", [r["max_rel_error"] for r in exact], EXACT_TOL)
    add("fem/coupled reaction_balance", [r["reaction_balance"] for r in exact], EXACT_TOL)
    add(
        "pd max_rel_error (surface effect)",
        [r["max_rel_error"] for r in patch if r["model"] == "pd"],
        SURFACE_EFFECT,
        at_most=False,
    )
    for variant in (DEFAULT, LOW_NU_BAND):
        sel = [
            r
            for r in rows
            if r["load"] == "bending" and r["model"] == "coupled" and r["variant"] == variant.name
        ]
        add(
            f"bending coupled {variant.name}: |tip force / fem - 1|",
            [abs(r["tip_force_ratio"] - 1.0) for r in sel],
            BENDING_TOL,
        )
    for r in refusals:
        add(f"refused: {r['name']}", [float(r["refused"])], 1.0, at_most=False)
    return out


# --- output ---------------------------------------------------------------------------
COLUMNS = tuple(
    "name load element model mesh n_nodes n_pd_nodes n_bonds max_rel_error reaction_balance "
    "variant nu plane u_norm ranks seconds".split()
)
BENDING_COLUMNS = tuple(
    "name model mesh variant nu band_poisson tip_force fem_tip_force tip_force_ratio clamp_force "
    "reaction_balance max_rel_error".split()
)


def write_outputs(out: Path, rows: list[dict], refusals: list[dict], results: list[dict]) -> None:
    """summary.json, summary.csv and bending.csv (call on one rank only)."""
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "summary.json", "w") as f:
        json.dump({"cases": rows, "refusals": refusals, "checks": results}, f, indent=1)
    _csv(out / "summary.csv", rows, COLUMNS)
    _csv(out / "bending.csv", [r for r in rows if r["load"] == "bending"], BENDING_COLUMNS)


def _csv(path: Path, rows: list[dict], columns) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(columns), extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)


def _row_line(r: dict) -> str:
    tip = f"  tip {r['tip_force']:.6g} N ({r['tip_force_ratio']:.4f} fem)" if "tip_force" in r else ""
    return (
        f"{r['name']:<58s} {r['n_nodes']:>6d} {r['n_pd_nodes']:>6d} {r['n_bonds']:>8d} "
        f"{r['max_rel_error']:>10.3e} {r['reaction_balance']:>10.3e} {r['u_norm']:>16.10e} "
        f"{r['seconds']:>6.2f}{tip}"
    )


HEADER = (
    f"{'case':<58s} {'nodes':>6s} {'pd':>6s} {'bonds':>8s} {'max_err':>10s} {'balance':>10s} "
    f"{'|u|':>16s} {'s':>6s}"
)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--quick", action="store_true", help="square cases and a few plate cases only")
    parser.add_argument("--loads", nargs="+", choices=LOADS, default=list(LOADS), help="load cases to run")
    args = parser.parse_args(argv)
    comm = MPI.COMM_WORLD
    say = print if comm.rank == 0 else (lambda *a, **k: None)
    cases = [c for c in patch_cases(args.quick) + bending_cases() if c.load in args.loads]
    say(f"{len(cases)} cases on {comm.size} rank(s)\n{HEADER}")
    rows, refusals, domains = [], [], {}
    for case in cases:
        if case.load not in domains:  # build each mesh once, keep those of one load at a time
            domains = {case.load: {}}
        meshes = domains[case.load]
        if case.mesh not in meshes:
            meshes[case.mesh] = make_domain(case.load, case.mesh, comm)
        rows.append(run_case(case, comm, meshes[case.mesh]))
        say(_row_line(rows[-1]), flush=True)
    if "bending" in args.loads:
        refusals.append(refusal(BENDING_REFUSED, comm, domains.get("bending", {}).get(BENDING_REFUSED.mesh)))
        say(f"refused {BENDING_REFUSED.name}: {refusals[-1]['message']}")
    results = checks(rows, refusals)
    for c in results:
        say(
            f"{'PASS' if c['passed'] else 'FAIL'}  {c['check']}: {c['value']:.4g} "
            f"({'at most' if c['at_most'] else 'at least'} {c['limit']:g}, "
            f"{c['n_cases']} cases)"
        )
    if comm.rank == 0:
        write_outputs(args.out, rows, refusals, results)
    comm.barrier()
    say(f"wrote {args.out / 'summary.json'}")
    say(f"norm: {sum(r['u_norm'] for r in rows):.10e} over {len(rows)} cases")
    return 0 if all(c["passed"] for c in results) else 1


if __name__ == "__main__":
    sys.exit(pdc.run_program(main, MPI.COMM_WORLD))
