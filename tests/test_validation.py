"""Cheap checks of the validation models (the long runs live in demos/lpanel.py,
demos/three_point_bending.py and bench/payoff.py).

* L-panel mesh: groups, PD node count of the chosen zone, complete families;
* the copied Winkler data: peak 7219 N at 0.208 mm, initial slope about 40 kN/mm;
* the bilinear law's fracture energy: k_r G0(s0) = G_F;
* three-point bending: 122 x 31 nodes, 341 PD nodes, 3330 Q4 elements, and
  the notch cuts exactly the bonds that cross x = 0.3025 at y <= 0.075;
* elastic stiffness of each coupled model against a pure FEM model of the
  same geometry (same mesh, same Poisson ratios) within a few percent;
* Griffith's centre crack: the stress at which the crack runs against LEFM's
  closed form, closer to it as the horizon factor grows.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from _support import load_demo, serial_only
from mpi4py import MPI

import pdcouple as pdc
from pdcouple.laws import Bilinear, pmb_fracture_energy

lpanel = load_demo("lpanel")
tpb = load_demo("three_point_bending")
griffith = load_demo("griffith")
COMM = MPI.COMM_WORLD


def total(n) -> int:
    return COMM.allreduce(int(n))


# --- L-panel ---------------------------------------------------------------------------
def args_of(module, *argv: str):
    """The demo's arguments: its defaults with `argv` on top."""
    return module.parser().parse_args(list(argv))


@pytest.fixture(scope="module")
def lpanel_coupled():
    args = args_of(lpanel, "--model", "coupled", "--dx", "1e-2")
    model, problem, bcs, box = lpanel.build(args, COMM)
    yield args, model, problem, bcs, box
    problem.destroy()


def test_lpanel_mesh_groups_and_family(lpanel_coupled):
    args, model, _, _, box = lpanel_coupled
    d = model.domain
    assert set(d.cell_groups) == {"PD", "band", "outer"}
    assert {"support", "patch", "ledge", "left", "top", "right", "inner"} <= set(d.facet_groups)
    # PD box [0, 0.28] x [0.20, 0.35] at dx = 10 mm: 29 x 16 nodes minus the 3 x 5 below the ledge.
    assert box == pytest.approx((0.0, 0.2, 0.28, 0.35))
    assert model.n_pd == 29 * 16 - 3 * 5
    assert model.grid.dx == pytest.approx(1e-2)
    # families complete (checked when the model is built); the corner node has its full family
    fam = model.family
    x = fam.x[fam.i]
    at_corner = np.all(np.abs(x - lpanel.CORNER) < 1e-9, axis=1)
    assert total(np.count_nonzero(at_corner)) > 0
    # unstructured coarse triangles exist away from the band
    assert model.summary()["cell_type"] == "triangle"
    assert total(np.count_nonzero(d.cells_of("outer") < pdc._dolfinx.num_owned(d.mesh, 2))) > 0


def test_lpanel_patch_nodes(lpanel_coupled):
    """The 20 mm patch holds nodes at both of its ends and its centre."""
    _, model, problem, _, _ = lpanel_coupled
    x = model.nodes.x[: model.nodes.n_owned]
    on = (np.abs(x[:, 1] - 0.25) < 1e-9) & (np.abs(x[:, 0] - 0.47) <= 0.01 + 1e-9)
    xs = np.concatenate(COMM.allgather(x[on, 0]))
    assert np.isclose(xs.min(), 0.46) and np.isclose(xs.max(), 0.48)
    assert np.any(np.isclose(xs, 0.47))


def test_experimental_data():
    d, F = lpanel.read_experiment()
    k = int(np.argmax(F))
    assert F[k] == pytest.approx(7219.1)
    assert d[k] == pytest.approx(0.208e-3, abs=0.5e-6)
    assert lpanel.experiment_stiffness(d, F) * 1e-6 == pytest.approx(40.0, rel=0.05)
    text = lpanel.DATA.read_text()
    assert "Winkler" in text and "Fig. 7.12" in text  # the source lines travel with the numbers


def test_bilinear_energy_is_the_fracture_energy(lpanel_coupled):
    _, model, problem, _, _ = lpanel_coupled
    law = problem.law
    assert law.s0 == pytest.approx(lpanel.FT / lpanel.E)
    G0 = pmb_fracture_energy(law.s0, lpanel.E, model.horizon, "stress")
    assert law.k_r * G0 == pytest.approx(lpanel.GF)
    ref = Bilinear.from_fracture_energy(law.s0, 65.0, 25.85e9, 0.015, "stress")
    assert ref.k_r == pytest.approx(21.45, abs=0.01)  # the header's number at dx = 5 mm, m = 3


def stiffness(model, bcs) -> float:
    return lpanel.stiffness(model, bcs)


def test_lpanel_elastic_stiffness_against_fem(lpanel_coupled):
    """Coupled vs pure FEM on the same mesh with the same Poisson ratios (1/3 in PD zone + band)."""
    _, model, _, bcs, _ = lpanel_coupled
    k = stiffness(model, bcs)
    nu = {
        "PD": pdc.Material(lpanel.E, 1 / 3),
        "band": pdc.Material(lpanel.E, 1 / 3),
        "outer": pdc.Material(lpanel.E, lpanel.NU),
    }
    fem = pdc.CoupledModel(model.domain, nu, pd_zone=None, thickness=lpanel.THICKNESS)
    k_fem = stiffness(fem, bcs)
    assert 60e6 < k_fem < 70e6  # about 64 kN/mm with a 20 mm patch (issue 4)
    assert k == pytest.approx(k_fem, rel=0.06)


def support_bonds(model) -> np.ndarray:
    """Bonds with an end within one horizon of the support (y = 0, x <= 0.25)."""
    fam, near = model.family, np.zeros(model.family.n_bonds, bool)
    for end in (fam.x[fam.i], fam.x[fam.j]):
        near |= (end[:, 1] <= model.horizon + 1e-9) & (end[:, 0] <= 0.25 + 1e-9)
    return near


def test_lpanel_coupled_zone_at_the_support_keeps_its_bonds(lpanel_coupled):
    """A PD zone reaching the support keeps the bonds there from breaking, as pure PD does (they
    broke first: 3060 N, the crack elsewhere); the demo's zone, clear of it, keeps none."""
    assert total(np.count_nonzero(lpanel_coupled[2].state.no_fail)) == 0
    args = args_of(lpanel, "--model", "coupled", "--dx", "2.5e-2", "--pd-box", "0", "0", "0.3", "0.35")
    model, problem, _, _ = lpanel.build(args, COMM)
    try:
        sup = support_bonds(model)
        assert total(np.count_nonzero(sup)) > 100
        assert total(np.count_nonzero(sup & ~problem.state.no_fail)) == 0
        far = np.zeros(model.family.n_bonds, bool)
        for end in (model.family.x[model.family.i], model.family.x[model.family.j]):
            far |= end[:, 1] > 2 * model.horizon + 1e-6  # the patch (y = 0.25, x = 0.47) is FEM here
        assert total(np.count_nonzero(far & problem.state.no_fail)) == 0
    finally:
        problem.destroy()


@serial_only
def test_lpanel_coupled_m7_zone_down_to_the_support_peaks_within_15_percent(tmp_path):
    """Issue 4's pass by a coupled model (README's command, to just past the peak): within 15 % of
    the test's 7219 N (8209 N measured) and before any damage at the PD-FEM interface (the crack
    has not crossed the leg yet at 0.25 mm). A short run that misses the pass exits with
    CHECK_FAILED under --check, 0 without."""
    argv = ["--dx", "10e-3", "--m", "7", "--patch", "5e-3", "--pd-box", "0", "0", "0.32", "0.39"]
    out = tmp_path / "m7"
    common = ["--quiet", "--no-pictures"]
    assert lpanel.main([*argv, "--u-max", "0.25e-3", "--steps", "25", *common, "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["peak_force"] == pytest.approx(8208.84, rel=1e-3)
    assert summary["interface_damage_at_displacement"] is None
    checks = summary["validation"]["checks"]
    assert all(ok for name, ok in checks.items() if not name.startswith("crack"))
    short = ["--dx", "10e-3", "--u-max", "0.02e-3", "--steps", "2", "--quiet", "--no-pictures"]
    assert lpanel.main([*short, "--check", "--out", str(tmp_path / "a")]) == lpanel.CHECK_FAILED
    assert lpanel.main([*short, "--out", str(tmp_path / "b")]) == 0


def test_lpanel_validation_refuses_a_peak_past_the_interface():
    base = {"peak_force": 8292.0, "peak_pass": True, "crack": {"pass": True}}
    ok = {**base, "interface_damage_at_displacement": None, "peak_before_interface": None}
    assert lpanel.validation(ok)["pass"]
    past = {**base, "interface_damage_at_displacement": 9e-5, "peak_before_interface": [4742.0, 8e-5]}
    check = lpanel.validation(past)
    assert not check["pass"] and not check["checks"][LIMITS_CHECK]
    after = {**base, "interface_damage_at_displacement": 3e-4, "peak_before_interface": [8292.0, 2e-4]}
    assert lpanel.validation(after)["pass"]  # the crack reached it after the peak: the peak stands
    # the continuum strained as far as bonds fail (pdcouple.limits) counts alike, the first of the two
    strained = {**past, "interface_damage_at_displacement": None}
    strained["continuum_past_critical_at_displacement"] = 9e-5
    assert not lpanel.validation(strained)["checks"][LIMITS_CHECK]
    both = {**after, "continuum_past_critical_at_displacement": 1e-4, "peak_before_interface": [7000.0, 9e-5]}
    assert not lpanel.validation(both)["pass"]


LIMITS_CHECK = "peak before the PD zone's limits (interface damage, continuum past s0)"


def test_lpanel_pure_pd_no_fail_zones():
    args = args_of(lpanel, "--model", "pd", "--dx", "2.5e-2")
    model, problem, bcs, _ = lpanel.build(args, COMM)
    try:
        assert model.n_pd == model.n_nodes == 21 * 21 - 10 * 10
        fam = model.family
        near = np.zeros(fam.n_bonds, bool)
        for end in (fam.x[fam.i], fam.x[fam.j]):
            near |= (end[:, 1] <= model.horizon + 1e-9) & (end[:, 0] <= 0.25 + 1e-9)  # support
            near |= np.hypot(end[:, 0] - 0.47, end[:, 1] - 0.25) <= model.horizon + 0.01 + 1e-9
        # every bond within a horizon of the support is protected; none far from both zones
        sup = np.zeros(fam.n_bonds, bool)
        for end in (fam.x[fam.i], fam.x[fam.j]):
            sup |= (end[:, 1] <= model.horizon + 1e-9) & (end[:, 0] <= 0.25 + 1e-9)
        assert total(np.count_nonzero(sup & ~problem.state.no_fail)) == 0
        assert total(np.count_nonzero(problem.state.no_fail & ~near)) == 0
    finally:
        problem.destroy()


# --- three-point bending -----------------------------------------------------------------
@pytest.fixture(scope="module")
def beam():
    args = args_of(tpb, "--model", "coupled")
    g, model, problem = tpb.build(args, COMM)
    yield g, model, problem
    problem.destroy()


def test_beam_counts(beam):
    g, model, problem = beam
    info = model.summary()
    assert info["n_nodes"] == 122 * 31
    assert info["n_pd_nodes"] == 341
    assert info["n_cells"] == 121 * 30
    assert tpb.count_fem_elements(model) == 3330  # all cells minus the 300 PD cells, hybrid included
    assert g["length"] == pytest.approx(0.605) and g["height"] == pytest.approx(0.15)
    assert g["load_x"] == pytest.approx((0.300, 0.305))
    x = model.nodes.x[: model.nodes.n_owned][model.nodes.is_pd[: model.nodes.n_owned]]
    lo = COMM.allreduce(float(x[:, 0].min()) if len(x) else np.inf, op=MPI.MIN)
    hi = COMM.allreduce(float(x[:, 0].max()) if len(x) else -np.inf, op=MPI.MAX)
    assert (lo, hi) == pytest.approx((0.275, 0.325))  # columns 55..65; mid-span 0.3025 inside


@pytest.mark.parametrize("k", [1, 3])
def test_beam_geometry_is_the_thesis_beam_at_every_dx(k):
    """--dx = 5 mm / k keeps the 0.605 x 0.15 m beam, its 0.075 m notch, the strip's place and
    the loaded nodes beside mid-span (until stop 22 the beam grew with dx and the strip moved);
    a dx that does not divide the beam is refused, naming it."""
    dx = 5e-3 / k
    g = tpb.geometry(dx, 11 * k)
    assert (g["length"], g["height"]) == pytest.approx((0.605, 0.15))
    assert g["notch"] == [(pytest.approx(0.3025), 0.0), (pytest.approx(0.3025), 0.075)]
    assert g["load_x"] == pytest.approx((0.3025 - dx / 2, 0.3025 + dx / 2))
    x0, _, x1, _ = g["pd_box"]
    n = 11 * k  # (n + 1) / 2 columns left of mid-span, (n - 1) / 2 right of it, as the thesis' 11
    assert (x0, x1) == pytest.approx((0.3025 - dx / 2 - (n - 1) / 2 * dx, 0.3025 + dx / 2 + (n - 3) / 2 * dx))
    for bad in (10e-3, 2.5e-3):
        with pytest.raises(pdc.PdcoupleError, match=f"parameter dx = {bad!r} must divide the 0.605 x 0.15 m"):
            tpb.geometry(bad)


def test_notch_cuts_the_right_bonds(beam):
    """Cut iff the bond crosses x = 0.3025 at a height y <= 0.075 (the tip touching counts)."""
    g, model, problem = beam
    fam = model.family
    a, b = fam.x[fam.i], fam.x[fam.j]
    mid = g["mid_span"]
    crosses = (a[:, 0] - mid) * (b[:, 0] - mid) < 0
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (mid - a[:, 0]) / (b[:, 0] - a[:, 0])
    y = a[:, 1] + t * (b[:, 1] - a[:, 1])
    expected = crosses & (y <= tpb.NOTCH_DEPTH + 1e-9)
    cut = problem.state.broken
    assert total(np.count_nonzero(cut != expected)) == 0
    assert total(np.count_nonzero(cut)) > 0
    # row 15 (y = 0.075) is cut across mid-span, row 16 is not
    horizontal = np.abs(a[:, 1] - b[:, 1]) < 1e-9
    row15 = crosses & horizontal & np.isclose(a[:, 1], 0.075)
    row16 = crosses & horizontal & np.isclose(a[:, 1], 0.080)
    assert total(np.count_nonzero(row15 & ~cut)) == 0 and total(np.count_nonzero(row15)) > 0
    assert total(np.count_nonzero(row16 & cut)) == 0 and total(np.count_nonzero(row16)) > 0


def test_beam_elastic_stiffness_against_fem(beam):
    """Unnotched beam: coupled model vs pure Q4 FEM on the same grid (nu = 1/3 both)."""
    g, model, _ = beam
    tol = 1e-6 * g["dx"]
    L, H = g["length"], g["height"]
    xa, xb = g["load_x"]
    load = lambda x: (np.abs(x[1] - H) < tol) & ((np.abs(x[0] - xa) < tol) | (np.abs(x[0] - xb) < tol))  # noqa: E731
    bcs = [
        pdc.Dirichlet(lambda x: (np.abs(x[0]) < tol) & (np.abs(x[1]) < tol), ux=0.0, uy=0.0),
        pdc.Dirichlet(lambda x: (np.abs(x[0] - L) < tol) & (np.abs(x[1]) < tol), uy=0.0),
        pdc.Dirichlet(load, uy=-1e-5, name="load"),
    ]

    def k(m):
        p = pdc.LinearProblem(m, bcs)
        p.solve()
        return -p.reactions()["load"][1] / 1e-5

    fem = pdc.CoupledModel(model.domain, pdc.Material(tpb.E, tpb.NU), pd_zone=None, thickness=tpb.THICKNESS)
    k_c, k_f = k(model), k(fem)
    # Timoshenko estimate of a simply supported beam under a central load (no notch): order of magnitude
    I = tpb.THICKNESS * H**3 / 12
    assert 0.2 < k_f / (48 * tpb.E * I / L**3) < 1.0
    assert k_c == pytest.approx(k_f, rel=0.05)  # measured: 3.4 % softer (PD strip over the full depth)


def test_lpanel_crack_judgement():
    """The crack check passes a level crack from the corner and fails a short or a plunging one."""
    xs = np.arange(0.0, 0.2501, 0.005)
    level = [(x, 0.25 + 0.06 * (0.25 - x)) for x in xs]  # rises 1.5 cm across the leg
    assert lpanel.judge_crack(level, 0.015)["pass"]
    short = [p for p in level if p[0] > 0.1]
    assert not lpanel.judge_crack(short, 0.015)["pass"]
    plunging = [(x, 0.25 - 0.4 * (0.25 - x)) for x in xs]  # down into the vertical leg
    assert not lpanel.judge_crack(plunging, 0.015)["pass"]
    away = [p for p in level if p[0] < 0.18]  # starts 7 cm from the corner
    assert not lpanel.judge_crack(away, 0.015)["pass"]
    assert not lpanel.judge_crack([], 0.015)["pass"]


def test_compare_directory_is_read_before_the_run(shared_tmp):
    """--compare was read only to draw the pictures, after the whole run: a wrong path raised
    there, with no summary.json written (third fresh user). compared_run, called first, names it."""
    with pytest.raises(pdc.PdcoupleError, match="--compare .*missing: no curve.csv of a run"):
        tpb.compared_run(str(shared_tmp / "missing"))
    run = shared_tmp / "other"
    if COMM.rank == 0:
        run.mkdir(exist_ok=True)
        (run / "curve.csv").write_text("# a curve\nstep,displacement,reaction\n0,0,0\n1,1e-4,-2000\n")
        (run / "summary.json").write_text('{"demo": "cantilever"}')
    COMM.barrier()
    curve = tpb.compared_run(str(run))
    assert curve["label"] == str(run) and curve["y"].tolist() == [0.0, 2.0]


@pytest.mark.parametrize(
    "strip, box",
    [(11, (0.275, 0.325)), (2, (0.300, 0.305)), (6, (0.290, 0.315)), (21, (0.250, 0.350)), (1, (0.3, 0.3))],
)
def test_three_point_bending_strip_takes_ceil_half_of_its_columns_up_to_mid_span(strip, box):
    """ceil(strip / 2) node columns up to x = 0.300 m (mid-span is 0.3025), the rest beyond, as the
    thesis' 6 + 5: a 2-column strip lay at 0.295-0.300 m beside the notch (round(4.5) = 4), and its
    run stopped on a crack leaving the PD zone (fresh user)."""
    x0, _, x1, _ = tpb.geometry(strip=strip)["pd_box"]
    assert (x0, x1) == pytest.approx(box, abs=1e-12)


# --- Griffith's crack -------------------------------------------------------------------
def test_lefm_critical_stress_is_griffith_with_the_width_correction():
    E, G0 = griffith.E, griffith.G0
    wide = griffith.lefm_critical_stress(0.01, 1e6, "stress", 1 / 3)
    assert wide == pytest.approx(np.sqrt(E * G0 / (np.pi * 0.01)), rel=1e-9)  # Griffith (1921)
    # Feddersen: K = sigma sqrt(pi a sec(pi a / W)); at 2a / W = 0.5, sec(pi / 4) = sqrt(2)
    assert griffith.lefm_critical_stress(0.01, 0.04, "stress", 1 / 3) == pytest.approx(wide / 2**0.25)
    strain = griffith.lefm_critical_stress(0.01, 1e6, "strain", 0.25)
    assert strain == pytest.approx(wide / np.sqrt(1 - 0.25**2))  # E' = E / (1 - nu^2)


def test_griffith_crack_runs_at_the_lefm_stress(shared_tmp):
    """The coupled model's centre crack (PD around it, graded elements elsewhere) runs at 1.117 times
    LEFM's stress at m = 3 and 1.039 at m = 4 (the demo's study: the ratio is set by m, not by dx,
    the plate or the zone), straight from both tips; at m = 3 its first bond breaks at 1.040."""
    ratio, first = {}, {}
    for m in ("3", "4"):
        out = shared_tmp / f"griffith_m{m}"
        assert griffith.main(["--m", m, "--quiet", "--no-pictures", "--check", "--out", str(out)]) == 0
        summary = json.loads((out / "summary.json").read_text())
        ratio[m] = summary["ratio"]
        first[m] = summary["first_break_stress"] / summary["lefm_critical_stress"]
        assert summary["validation"]["pass"], summary["validation"]
        (x0, _), (x1, _) = summary["geometry"]["crack"]
        lo, hi = summary["crack_path"]["x_range"]
        assert lo < x0 - 5e-3 and hi > x1 + 5e-3  # ran at least 5 cells from each tip
    assert 1.0 < ratio["3"] < 1.15 and 1.0 < ratio["4"] < ratio["3"] - 0.05, ratio
    assert abs(first["3"] - 1.0) < 0.06 and first["4"] < first["3"], first  # the first bond
