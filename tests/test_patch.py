"""The patch tests of issue 2, with the case definitions of ``demos/patch_tests.py``.

``fem`` and ``coupled`` reproduce the linear fields to round-off and their
reactions balance the load; ``pd`` shows the surface effect. The square cases
(61 x 61 nodes) run on every mesh kind; the pure PD model on two of them (its
answer does not depend on the elements); the 37,901-node plate once, coupled Q4,
and once on the unstructured gmsh mesh.
"""

from __future__ import annotations

import functools
import json
import warnings

import numpy as np
import pytest
from _support import ROOT, load_demo, shared_dir
from mpi4py import MPI

import pdcouple as pdc

patch = load_demo("patch_tests")
COMM = MPI.COMM_WORLD
Case = patch.Case

PD_MESHES = ("grid-Q4", "grid-TRI-random")
SQUARE = [
    Case(load, model, mesh)
    for load in ("uniaxial", "rigid")
    for mesh in patch.MESHES
    for model in ("fem", "coupled") + (("pd",) if mesh in PD_MESHES else ())
]
VARIANTS = [Case("uniaxial", m, "grid-Q4", patch.NU_QUARTER) for m in ("fem", "coupled")] + [
    Case("uniaxial", m, "grid-Q4", patch.PLANE_STRAIN) for m in ("fem", "pd", "coupled")
]
PLATE = [Case("plate", "coupled", "grid-Q4"), Case("plate", "coupled", "gmsh-TRI")]
# Bonds across rank boundaries and unstructured partitions: also run on 3 ranks.
PARALLEL = {Case("uniaxial", "coupled", "grid-TRI-random"), Case("rigid", "coupled", "gmsh-Q4")} | set(PLATE)


@functools.cache
def row(case: Case) -> dict:
    return patch.run_case(case, COMM)


def _params(cases):
    return [pytest.param(c, id=c.name, marks=[pytest.mark.mpi] if c in PARALLEL else []) for c in cases]


def check(r: dict) -> None:
    if r["model"] == "pd":
        assert r["max_rel_error"] >= patch.SURFACE_EFFECT, r["name"]
        assert r["max_rel_error"] <= 0.1, r["name"]  # a surface effect, not a wrong answer
    else:
        assert r["max_rel_error"] <= patch.EXACT_TOL, r["name"]
        assert r["reaction_balance"] <= patch.EXACT_TOL, r["name"]


@pytest.mark.parametrize("case", _params(SQUARE + VARIANTS))
def test_square(case):
    r = row(case)
    check(r)
    assert r["n_nodes"] == 61 * 61 or patch.MESHES[case.mesh].unstructured
    assert r["n_pd_nodes"] == {"fem": 0, "coupled": 21 * 21, "pd": r["n_nodes"]}[case.model]
    assert (r["n_bonds"] > 0) == (case.model != "fem")


@pytest.mark.parametrize("case", _params(PLATE))
def test_plate(case):
    r = row(case)
    check(r)
    if case.mesh == "grid-Q4":
        assert r["n_nodes"] == 251 * 151 == 37_901
    assert r["n_pd_nodes"] == 51 * 51
    assert r["reactions"]["left"][0] == pytest.approx(-patch.SIGMA * patch.PLATE.height, rel=1e-9)


def test_pd_surface_effect_is_the_same_on_every_element():
    """Pure PD ignores the elements: Q4 and TRI meshes give the same answer."""
    a, b = (row(Case("uniaxial", "pd", mesh)) for mesh in PD_MESHES)
    assert a["max_rel_error"] == pytest.approx(b["max_rel_error"], rel=1e-8)
    assert a["n_bonds"] == b["n_bonds"]


def test_summary_files(tmp_path):
    rows = [row(Case("uniaxial", m, "grid-Q4")) for m in patch.MODELS]
    refusals = [{"name": "x", "load": "bending", "refused": True, "message": "no"}]
    results = patch.checks(rows, refusals)
    assert all(c["passed"] for c in results)
    out = shared_dir(COMM, tmp_path) / "patch"
    if COMM.rank == 0:
        patch.write_outputs(out, rows, refusals, results)
    COMM.barrier()
    summary = json.loads((out / "summary.json").read_text())
    keys = set(
        "name load element model mesh n_nodes n_pd_nodes n_bonds max_rel_error reaction_balance".split()
    )
    assert [c["name"] for c in summary["cases"]] == [r["name"] for r in rows]
    assert all(keys <= set(c) for c in summary["cases"])
    assert summary["refusals"] == refusals
    assert (out / "summary.csv").read_text().count("\n") == len(rows) + 1


def test_case_list_covers_the_issue():
    cases = patch.patch_cases()
    for load in patch.PATCH_LOADS:
        for mesh in patch.MESHES:
            models = {
                c.model for c in cases if c.load == load and c.mesh == mesh and c.variant == patch.DEFAULT
            }
            assert models == ({"fem", "coupled"} if patch.MESHES[mesh].unstructured else set(patch.MODELS))
        variants = {c.variant for c in cases if c.load == load}
        assert {patch.NU_QUARTER, patch.PLANE_STRAIN} <= variants
    assert {patch.MESHES[c.mesh].element for c in cases} == {"Q4", "TRI"}
    assert any(patch.MESHES[c.mesh].unstructured for c in cases)


@pytest.mark.mpi
@pytest.mark.parametrize("case", ["interior", "rollers", "point supports"])
def test_pd_zone_against_rollers_is_named(case):
    """A quarter model's symmetry planes are rollers; PD families stop there as at a free edge, so a
    PD zone against them misses the uniform field (fresh user, no word said): a warning names the
    rollers. The same zone inside the plate is exact and says nothing; in the corner of a plate on
    two point supports it sees free edges (the same error), and no roller is named."""
    box = (0.01, 0.006, 0.02, 0.014) if case == "interior" else (0.0, 0.0, 0.01, 0.008)
    domain = pdc.mesh_from_script(
        ROOT / "meshes" / "rectangle.py", COMM, length=0.03, height=0.02, dx=1e-3, pd_box=box, band=3e-3
    )
    model = pdc.CoupledModel(domain, pdc.Material(1.0, 1 / 3), pd_zone="PD")
    loads = [pdc.Traction("right", (1e-3, 0.0))]
    bcs = [pdc.Dirichlet("left", ux=0.0), pdc.Dirichlet("bottom", uy=0.0)]
    if case == "point supports":
        at = lambda x0: lambda x: np.isclose(x[0], x0) & np.isclose(x[1], 0.0)  # noqa: E731
        bcs = [pdc.Dirichlet(at(0.0), ux=0.0, uy=0.0, name="pin"), pdc.Dirichlet(at(0.03), uy=0.0)]
        loads.append(pdc.Traction("left", (-1e-3, 0.0)))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with pdc.LinearProblem(model, bcs, loads) as problem:
            u = problem.solve()
            n = model.nodes.n_owned
            x, U = model.nodes.x[:n], u.x.array.reshape(-1, 2)[:n]
    exact = np.column_stack([1e-3 * x[:, 0], -1e-3 / 3 * x[:, 1]])
    error = COMM.allreduce(float(np.abs(U - exact).max(initial=0.0)), op=MPI.MAX) / (1e-3 * 0.03)
    texts = [str(w.message) for w in caught if issubclass(w.category, pdc.PdcoupleWarning)]
    assert (error < 1e-12) if case == "interior" else (error > 1e-3), error
    assert len(texts) == (case == "rollers" and COMM.rank == 0), texts
    if texts:
        assert "of the rollers 'left' (ux = 0 along x = 0), 'bottom' (uy = 0 along y = 0)" in texts[0]
