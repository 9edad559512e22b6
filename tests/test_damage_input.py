"""Bad input of the damage solver, and runs that stop because the solver does not converge (issue 7).

In-process checks run serially and under mpirun (:func:`expect_error` reduces
the outcome over the ranks). The tests marked ``serial_only`` start
``mpirun -n 2`` or the demo themselves, with a timeout that catches a hang.
"""

from __future__ import annotations

import json
import math
import re
import warnings
from pathlib import Path

import numpy as np
import pytest
from _support import ROOT, expect_error, load_demo, mpirun, rank_streams, read_xdmf, run, serial_only
from _support import read_curve as read_csv_columns
from mpi4py import MPI

import pdcouple as pdc
from pdcouple.assembly import _partners
from pdcouple.checkpoint import node_bond_keys
from pdcouple.errors import MaterialError, PdcoupleError, PdcoupleWarning
from pdcouple.laws import PMB, Bilinear, Elastic
from pdcouple.material import critical_stretch
from pdcouple.nonlinear import DamageProblem, SolveResult
from pdcouple.runner import run_steps
from pdcouple.stepping import LoadStepper, StepControl

pytestmark = pytest.mark.mpi  # every rank must raise: also run on 3 ranks

COMM = MPI.COMM_WORLD
HERE = Path(__file__).parent
CANTILEVER = ROOT / "demos" / "cantilever.py"
COARSE = ["--dx", "3e-5", "--no-pictures", "--quiet"]  # 24 x 16 nodes
STEEL = pdc.Material(E=2e11, nu=1 / 3)
PD_BOX = (0.007, 0.004, 0.013, 0.008)
INSIDE = [(0.007, 0.0065), (0.0095, 0.0065)]  # from the PD zone's left edge into the zone


def rectangle_model(cell: str = "quad", pd_zone="PD") -> pdc.CoupledModel:
    domain = pdc.mesh_from_script(
        ROOT / "meshes" / "rectangle.py", COMM, length=0.02, height=0.012, dx=1e-3, pd_box=PD_BOX, cell=cell
    )
    return pdc.CoupledModel(domain, STEEL, pd_zone=pd_zone)


@pytest.fixture(scope="module")
def model():
    return rectangle_model()


@pytest.fixture(scope="module")
def out_dir(tmp_path_factory):
    """One directory seen by every rank (rank 0's temporary directory)."""
    path = str(tmp_path_factory.mktemp("damage_input")) if COMM.rank == 0 else None
    return Path(COMM.bcast(path, root=0))


BCS = [pdc.Dirichlet("left", ux=0.0, uy=0.0), pdc.Dirichlet("right", ux=2e-5, uy=0.0)]


def damage_problem(model, law=None, cracks=(INSIDE,), **kw) -> DamageProblem:
    law = law or PMB(model.critical_stretch(100.0))
    return DamageProblem(model, law, BCS, cracks=list(cracks), **kw)


# --- bond law and load stepping parameters ---------------------------------------------------
@pytest.mark.parametrize("k_r", [1.0, 0.5, 0.0, -3.0, np.nan, np.inf])
def test_bilinear_k_r_out_of_range(k_r):
    expect_error(MaterialError, lambda: Bilinear(1e-3, k_r), f"parameter k_r = {k_r!r}", "> 1")


def test_bilinear_k_r_accepted():
    """The counterpart: k_r just above 1 is a valid (nearly brittle) law, sc = k_r s0."""
    law = Bilinear(1e-3, 1.01)
    assert law.sc == pytest.approx(1.01e-3, rel=1e-15)


@pytest.mark.parametrize("steps", [0, -5, 2.5, np.nan, None])
def test_load_steps_out_of_range(steps):
    expect_error(
        PdcoupleError, lambda: StepControl(steps=steps), f"parameter steps = {steps!r}", "integer > 0"
    )


@pytest.mark.parametrize(
    "options, needle",
    [
        (["--G0", "0"], "parameter G0 = 0.0 must be a finite number > 0"),
        (["--G0", "-5"], "parameter G0 = -5.0 must be a finite number > 0"),
        (["--G0", "nan"], "parameter G0 = nan"),
        (["--law", "bilinear", "--k-r", "1"], "parameter k_r = 1.0 must be a finite number > 1"),
        (["--law", "bilinear", "--k-r", "nan"], "parameter k_r = nan"),
    ],
    ids=["G0=0", "G0<0", "G0=nan", "k_r=1", "k_r=nan"],
)
def test_demo_refuses_parameters(out_dir, options, needle):
    """Through the demo's own path (argparse -> model -> law -> stepping), before any output."""
    demo = load_demo("cantilever")
    out = out_dir / "refused"
    expect_error(
        PdcoupleError, lambda: demo.main(["--model", "coupled", *COARSE, "--out", str(out), *options]), needle
    )
    assert not COMM.bcast(out.exists() if COMM.rank == 0 else None, root=0)


@pytest.mark.parametrize(
    "options, needle",
    [
        (["--steps", "0"], "argument --steps: '0' is not an integer > 0"),
        (["--steps", "-5"], "argument --steps: '-5' is not an integer > 0"),
        (["--fields-every", "0"], "argument --fields-every: '0' is not an integer > 0"),
        (["--dx", "0"], "argument --dx: '0' is not a finite number > 0"),  # was a ZeroDivisionError
        (["--dx", "nan"], "argument --dx: 'nan' is not a finite number > 0"),
    ],
    ids=["steps=0", "steps<0", "fields_every=0", "dx=0", "dx=nan"],
)
def test_demo_refuses_arguments_as_it_parses_them(out_dir, options, needle, capsys):
    """Before the model is built (steps < 0 was refused only after it), on every rank alike."""
    demo = load_demo("cantilever")
    out = out_dir / "refused"
    with pytest.raises(SystemExit) as exit_:
        demo.main(["--model", "coupled", *COARSE, "--out", str(out), *options])
    assert exit_.value.code == 2 and needle in capsys.readouterr().err
    assert not COMM.bcast(out.exists() if COMM.rank == 0 else None, root=0)


@pytest.mark.parametrize(
    "demo, options, needle",
    [
        ("cantilever", ["--k-r", "4"], "--k-r has an effect only with --law bilinear"),
        (
            "cantilever",
            ["--law", "bilinear", "--sequential"],
            "--sequential has an effect only with --law pmb",
        ),
        ("cantilever", ["--k-r", "3"], "--k-r has an effect only with --law bilinear"),  # the default
        ("adaptive", ["--k-r", "4"], "--k-r has an effect only with --law bilinear"),
        ("adaptive", ["--k-r", "3"], "--k-r has an effect only with --law bilinear"),
        ("lpanel", ["--model", "pd", "--coarse", "0.05"], "--coarse has an effect only with --model coupled"),
        ("lpanel", ["--model", "pd", "--pd-box", "0", "0.2", "0.3", "0.3"], "--pd-box has an effect only"),
        ("lpanel", ["--model", "pd", "--growth", "0.5"], "--growth has an effect only with --model coupled"),
        ("lpanel", ["--growth", "1.5"], "'1.5' is not a number in (0, 1]"),
        ("lpanel", ["--pd-box", "0.3", "0.2", "0.1", "0.35"], "give X0 Y0 X1 Y1 with X0 < X1 and Y0 < Y1"),
        ("lpanel_adaptive", ["--candidate", "0.28", "0.2", "0", "0.35"], "--candidate 0.28 0.2 0 0.35: give"),
    ],
    ids=[
        "k_r-pmb",
        "sequential-bilinear",
        "k_r-pmb-at-default",
        "adaptive-k_r-pmb",
        "adaptive-k_r-pmb-at-default",
        "lpanel-pd-coarse",
        "lpanel-pd-box",
        "lpanel-pd-growth",
        "lpanel-growth-range",
        "lpanel-inverted-box",
        "lpanel-adaptive-inverted-box",
    ],
)
def test_demo_refuses_options_it_would_ignore(out_dir, demo, options, needle, capsys):
    """An option that changes nothing in the chosen run was accepted silently (fresh user)."""
    out = out_dir / "ignored"
    with pytest.raises(SystemExit) as exit_:
        load_demo(demo).main(["--out", str(out), *options])
    assert exit_.value.code == 2 and needle in capsys.readouterr().err
    assert not COMM.bcast(out.exists() if COMM.rank == 0 else None, root=0)


# --- initial cracks ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    "crack, leaves, element",
    [
        ([(0.008, 0.0065), (0.016, 0.0065)], "(0.013, 0.0065)", "(0.0135, 0.0065)"),  # out to the right
        ([(0.008, 0.006), (0.016, 0.006)], "(0.013, 0.006)", "(0.0135, 0.0055)"),  # along element edges
        ([(0.008, 0.005), (0.010, 0.005), (0.010, 0.0095)], "(0.01, 0.008)", "(0.0095, 0.0085)"),  # bends up
    ],
    ids=["through", "along-edges", "second-segment"],
)
def test_crack_leaving_pd_zone(model, crack, leaves, element):
    """Crack 1 leaves the PD zone: the message names the crack, where it leaves and the element."""
    expect_error(
        PdcoupleError,
        lambda: damage_problem(model, cracks=[INSIDE, crack]),
        f"initial crack 1 leaves the PD zone at {leaves}",
        f"FEM element centred at {element}",
        "enlarge the PD zone",
    )


def test_crack_starting_outside_pd_zone_says_so(model):
    """A crack drawn from a point in the FEM region was said to "leave the PD zone" at its own start
    point (fresh user)."""
    expect_error(
        PdcoupleError,
        lambda: damage_problem(model, cracks=[INSIDE, [(0.0135, 0.0065), (0.010, 0.0065)]]),
        "initial crack 1 starts outside the PD zone, at (0.0135, 0.0065)",
        "enlarge the PD zone",
    )


def test_crack_leaving_pd_zone_tri():
    model = rectangle_model("tri")
    expect_error(
        PdcoupleError,
        lambda: damage_problem(model, cracks=[[(0.008, 0.0065), (0.016, 0.0065)]]),
        "initial crack 0 leaves the PD zone at (0.013, 0.0065)",
        "FEM element centred at (0.0133333, 0.00666667)",
    )


@pytest.mark.filterwarnings("ignore::pdcouple.errors.PdcoupleWarning")  # through nodes: tested below
def test_crack_inside_pd_zone_is_accepted(model):
    """Counterparts: across the whole zone, along its border, diagonally corner to corner."""
    cracks = [
        [(0.007, 0.0065), (0.013, 0.0065)],
        [(0.008, 0.008), (0.012, 0.008)],
        [(0.007, 0.004), (0.013, 0.008)],
    ]
    for crack in cracks:
        problem = damage_problem(model, cracks=[crack])
        cut = problem.n_initially_cut
        problem.destroy()
        assert cut > 0


@pytest.mark.mpi
@pytest.mark.parametrize(
    "crack",
    [[(7.0, 6.5), (13.0, 6.5)], [(-0.01, -0.01), (-0.005, -0.01)], [(0.009, 0.0065), (0.009, 0.0065)]],
    ids=["millimetres", "outside", "one-point-twice"],
)
def test_crack_that_cuts_no_bond_is_refused(model, crack):
    """A crack in other units than the mesh, or drawn outside the body, was accepted and cut nothing."""
    expect_error(
        pdc.PdcoupleError,
        lambda: damage_problem(model, cracks=[INSIDE, crack]),
        "initial crack 1 (from ",
        "cuts no bond: it lies outside the body (nodes from (0, 0) to (0.02, 0.012); coordinates in the "
        "mesh's units?)",
    )


def test_crack_with_a_repeated_point_cuts_as_without_it(model):
    """A zero-length segment is no segment (it gave divide-by-zero warnings)."""
    a, b = INSIDE
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        assert cut_bonds(model, [a, a, b, b]) == cut_bonds(model, [a, b])


def cut_bonds(model, crack) -> set:
    """The bonds an initial crack cuts, as ((xi, yi), (xj, yj)) in mm, gathered from every rank."""
    from pdcouple.cracks import crack_cuts

    fam = model.family
    cut = crack_cuts(model, [crack])
    mine = {
        (tuple(np.round(a * 1e3, 6)), tuple(np.round(b * 1e3, 6)))
        for a, b in zip(fam.x[fam.i[cut]], fam.x[fam.j[cut]])
    }
    return set().union(*COMM.allgather(mine))


@pytest.mark.mpi
def test_crack_kink_touching_a_bond_cuts_it_only_where_the_crack_crosses(model):
    """A polyline vertex on a bond's interior: the bond is cut where the crack passes to its other
    side there, not at a kink whose arms both stay on one side (cut before, like a crack tip)."""
    kink = [(0.0075, 0.0065), (0.0095, 0.0065), (0.0095, 0.0075)]  # right, then up, at the cell centre
    straight = [(0.0075, 0.0065), (0.0095, 0.0065), (0.0115, 0.0065)]  # a vertex at the same point
    along = ((9.0, 6.0), (10.0, 7.0))  # the diagonal y = x - 3 mm through the vertex: both arms above it
    across = ((9.0, 7.0), (10.0, 6.0))  # the other diagonal: the arms on either side
    kinked, through = cut_bonds(model, kink), cut_bonds(model, straight)
    assert along not in kinked and along[::-1] not in kinked
    assert ((9.0, 6.0), (11.0, 8.0)) not in kinked  # a longer bond on the same line
    assert ((9.0, 6.0), (11.0, 8.0)) in through
    assert across in kinked and across[::-1] in kinked
    assert along in through and along[::-1] in through


@pytest.mark.parametrize(
    "crack, node, count",
    [
        ([(0.008, 0.008), (0.012, 0.008)], "(0.008, 0.008)", 5),
        ([(0.007, 0.004), (0.013, 0.008)], "(0.007, 0.004)", 3),
        # drawn the other way: the node named is the one nearest the crack's start (it was the first
        # in the rank's numbering, "not the first along the crack": fresh user)
        ([(0.0125, 0.008), (0.008, 0.008)], "(0.012, 0.008)", 5),
    ],
    ids=["grid-line", "diagonal", "reversed"],
)
def test_crack_through_nodes_warns(model, crack, node, count):
    """A crack through nodes cuts none of their bonds (bridged there): rank 0 warns, naming how
    many nodes (on every rank) and one; between node rows nothing is said."""
    for line, warned in ((crack, True), (INSIDE, False)):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            damage_problem(model, cracks=[line]).destroy()
        mine = [w for w in caught if issubclass(w.category, pdc.PdcoupleWarning)]
        expected = warned and COMM.rank == 0
        assert len(mine) == int(expected)
        if expected:
            assert f"initial crack 0 passes through {count} nodes (the first at" in str(mine[0].message)
    # the node nearest the crack's start, whichever rank owns it (rank 0 warns)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        damage_problem(model, cracks=[crack]).destroy()
    named = [str(w.message) for w in caught if issubclass(w.category, pdc.PdcoupleWarning)]
    assert all(f"the first at {node}" in m for m in named) and len(named) == int(COMM.rank == 0)
    # two cracks through nodes: one warning naming both (it named crack 0 alone: fresh user)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        damage_problem(model, cracks=[INSIDE, crack, [(0.009, 0.005), (0.011, 0.005)]]).destroy()
    named = [str(w.message) for w in caught if issubclass(w.category, pdc.PdcoupleWarning)]
    assert len(named) == int(COMM.rank == 0)
    assert all("initial crack 1 passes through" in m and "(and so do initial crack(s) 2)" in m for m in named)


@pytest.mark.parametrize(
    "crack, needle",
    [
        ([(0.008, 0.006)], "crack 1 must be a polyline of at least two (x, y) points"),
        ([], "crack 1 must be a polyline of at least two (x, y) points"),
        ([0.008, 0.006], "crack 1 must be a polyline of at least two (x, y) points"),
        ([(0.008, 0.006, 0.0), (0.01, 0.006, 0.0)], "crack 1 must be a polyline of at least two (x, y)"),
        ([(0.008, np.nan), (0.01, 0.006)], "crack 1 has non-finite coordinates"),
        ([(0.008, 0.006), (np.inf, 0.006)], "crack 1 has non-finite coordinates"),
    ],
    ids=["one-point", "empty", "flat", "3d", "nan", "inf"],
)
def test_crack_not_a_polyline(model, crack, needle):
    expect_error(PdcoupleError, lambda: damage_problem(model, cracks=[INSIDE, crack]), needle)


def test_crack_in_pure_fem_model():
    fem = rectangle_model(pd_zone=None)
    expect_error(
        PdcoupleError,
        lambda: damage_problem(fem, law=PMB(1e-3), cracks=[INSIDE]),
        "an initial crack needs a PD zone (the model is pure FEM)",
    )


# --- runs that stop: no convergence -----------------------------------------------------------
def read_curve(path: Path) -> dict[str, np.ndarray] | None:
    """curve.csv as columns, read on rank 0 and broadcast."""
    return COMM.bcast(read_csv_columns(path.parent) if COMM.rank == 0 else None, root=0)


def read_checkpoint(path: Path) -> dict:
    data = None
    if COMM.rank == 0:
        with np.load(path) as z:
            data = {k: z[k] for k in z.files}
        data["meta"] = json.loads(str(data["meta"]))
    return COMM.bcast(data, root=0)


def numbers_after(text: str, label: str) -> float:
    return float(re.search(re.escape(label) + r" (-?[\d.e+-]+)", text).group(1))


def test_snes_failure_stops_the_run(model, out_dir):
    """SNES with no iteration allowed (PMB: the first step needs a solve): step 1 fails at every cut.

    (With a softening law the damage relaxation at the smallest step may rescue
    the step: it sets its own iteration limit.)
    """
    problem = damage_problem(model, petsc_options={"snes_max_it": 0})
    out = out_dir / "snes_max_it_0"
    control = StepControl(steps=8)
    result = run_steps(
        problem,
        control,
        out,
        reaction="right",
        component=0,
        quiet=True,
        displacement=lambda lam: lam * 2e-5,
    )
    problem.destroy()
    assert not result.ok
    msg = result.failure
    assert msg.startswith("step 1: no convergence at load factor"), msg
    lam = numbers_after(msg, "load factor")  # of the last try: a cut step or the relaxation
    assert 0 < lam < 0.125
    assert numbers_after(msg, "(displacement") == pytest.approx(2e-5 * lam, rel=1e-5)
    halvings = round(math.log2(1 / control.min_fraction))  # down to the smallest step, and one more
    assert f"after {halvings + 1} cut(s) of this step, to an increment of " in msg
    # the last try's increment, above the smallest (Brazilian disc user: it read as a stop too early)
    assert numbers_after(msg, "halved again it would be below the smallest allowed,") == pytest.approx(
        control.min_fraction / control.steps, rel=1e-5
    )
    assert "relaxation" not in msg  # PMB: none tried
    assert numbers_after(msg, "last residual norm") > 0
    assert "force control" not in msg  # the right end is pulled by a displacement
    curve, saved = read_curve(out / "curve.csv"), read_checkpoint(out / "checkpoint.npz")
    assert list(curve["step"]) == [0] and len(saved["meta"]["curve"]) == 1
    # without a displacement function the message names the load factor alone (it gave the factor
    # again as "displacement": fresh user, force control)
    with damage_problem(model, petsc_options={"snes_max_it": 0}) as problem:
        kwargs = dict(reaction="right", component=0, quiet=True)
        failure = run_steps(problem, control, out_dir / "no_displacement", **kwargs).failure
    assert failure.startswith("step 1: no convergence at load factor") and "displacement" not in failure


class StopsConvergingAbove(DamageProblem):
    """Stands for a SNES that stops converging beyond a load factor (deterministic on every rank)."""

    fail_above = 0.375

    def solve(self, load, fallback=True, max_it=None):
        res = super().solve(load, fallback, max_it)
        return res if load <= self.fail_above else SolveResult(False, res.iterations, res.residual, -5)


def test_failure_keeps_every_completed_step(model, out_dir):
    """Steps 1-3 converge (load factors 1/8, 2/8, 3/8), step 4 not even at the smallest cut.

    curve.csv, the checkpoint and the in-memory state hold exactly the three
    completed steps, equal to those of the same run that does not fail.
    """
    s0 = model.critical_stretch(100.0)
    control = StepControl(steps=8)
    kw = dict(reaction="right", component=0, quiet=True, displacement=lambda lam: lam * 2e-5)
    reference = damage_problem(model, Bilinear(s0, 3.0))
    full = run_steps(reference, control, out_dir / "reference", **kw)
    failing = StopsConvergingAbove(model, Bilinear(s0, 3.0), BCS, cracks=[INSIDE])
    out = out_dir / "stops"
    result = run_steps(failing, control, out, **kw)
    assert full.ok and not result.ok
    msg = result.failure
    assert msg.startswith("step 4: no convergence at load factor"), msg
    lam = numbers_after(msg, "load factor")
    assert 0.375 < lam < 0.5
    assert numbers_after(msg, "(displacement") == pytest.approx(2e-5 * lam, rel=1e-5)
    assert "last residual norm" in msg
    expected = full.curve.columns()
    curve = read_curve(out / "curve.csv")
    assert list(curve["step"]) == [0, 1, 2, 3]
    for name in ("displacement", "broken", "load"):
        assert np.array_equal(curve[name], expected[name][:4]), name  # written with repr: exact
    # the same solves, yet on 3 ranks two runs were seen to differ in the last bits
    assert np.allclose(curve["reaction"], expected["reaction"][:4], rtol=1e-12, atol=0)
    saved = read_checkpoint(out / "checkpoint.npz")
    assert [r["step"] for r in saved["meta"]["curve"]] == [0, 1, 2, 3]
    assert saved["meta"]["problem"]["load"] == 0.375
    # The state is back at step 3: it matches the checkpoint (by mesh-file node index) and the counts.
    node_key, _ = node_bond_keys(failing)
    n = model.nodes.n_owned
    pos = np.searchsorted(saved["node_key"], node_key[:n])
    U = failing.u.x.array.reshape(-1, 2)[:n]
    assert COMM.allreduce(float(np.abs(saved["u"][pos] - U).max(initial=0.0)), op=MPI.MAX) == 0.0
    assert failing.load == 0.375 and failing.broken == int(curve["broken"][-1])
    assert int(saved["broken"].sum()) == COMM.allreduce(int(failing.state.broken.sum()))
    failing.destroy()
    reference.destroy()


@pytest.mark.parametrize(
    "kw, needle",
    [
        ({"min_fraction": 2.0}, "parameter min_fraction = 2.0 must be <= 1"),
        ({"max_rounds": 0}, "parameter max_rounds = 0 must be an integer >= 1"),
        ({"max_broken": -1}, "parameter max_broken = -1 must be an integer >= 0"),
        ({"easy_iterations": 2.5}, "parameter easy_iterations = 2.5 must be an integer >= 0"),
        ({"max_load": -1.0}, "parameter max_load = -1.0 must be a finite number > 0"),
        ({"min_fraction": 0.0}, "parameter min_fraction = 0.0 must be a finite number > 0"),
    ],
)
def test_step_control_names_a_bad_parameter(kw, needle):
    """A load-stepping setting is no material parameter (max_load < 0 raised a MaterialError)."""
    expect_error(PdcoupleError, lambda: StepControl(**kw), needle)
    with pytest.raises(PdcoupleError) as info:
        StepControl(**kw)
    assert not isinstance(info.value, pdc.MaterialError)


def test_stepper_refuses_a_bad_reaction_component(model):
    problem = damage_problem(model)
    expect_error(PdcoupleError, lambda: LoadStepper(problem, reaction="right", component=2), "component = 2")
    problem.destroy()


def test_last_step_lands_on_the_final_load(model):
    """2.5 in 100 steps of 0.025: the sum of the increments falls 5e-15 short of 2.5, and the run
    used to end there."""
    problem = DamageProblem(model, Elastic(), BCS)
    stepper = LoadStepper(problem, StepControl(steps=100, max_load=2.5), reaction="right", component=0)
    stepper.run()
    assert problem.load == 2.5 and stepper.curve.records[-1].step == 100
    problem.destroy()


@pytest.mark.parametrize("law", ["pmb", "bilinear"])
def test_max_broken_cuts_steps_for_every_law(model, law):
    """max_broken = 0: every step that breaks a bond is cut, down to the smallest increment, where
    it is accepted (it ended the run as "no convergence" once the increment had grown and halved
    past the minimum, and the bilinear law ignored the limit)."""
    s0 = model.critical_stretch(100.0)
    bond_law = PMB(s0) if law == "pmb" else Bilinear(s0, 4.0)
    runs = {}
    for limit in (None, 0):
        problem = damage_problem(model, law=bond_law)
        control = StepControl(steps=10, max_broken=limit, min_fraction=1 / 8)
        stepper = LoadStepper(problem, control, reaction="right", component=0)
        stepper.run()
        records = stepper.curve.records
        runs[limit] = (len(records), max(r.new_broken for r in records), problem.load, records)
        problem.destroy()
    (n_free, most_free, load_free, free), (n_cut, _, load_cut, cut) = runs[None], runs[0]
    assert load_free == load_cut == 1.0 and most_free > 0
    assert n_cut > n_free  # cut steps: more, smaller ones
    # until the free run's first break, the limit cuts nothing (">=" for ">" cut every step of the
    # softening law, mutation review): the same steps, and only the cuts convergence asked for
    intact = next(k for k, r in enumerate(free) if r.new_broken > 0)
    assert intact > 1
    assert [(r.load, r.cuts) for r in cut[:intact]] == [(r.load, r.cuts) for r in free[:intact]]


@pytest.mark.parametrize("distance", [None, "1e-3", -1.0, np.nan])
def test_no_fail_distance_is_checked_on_every_rank(model, distance):
    """Ranks without bonds skipped the distance, the others failed on it: a hang."""
    expect_error(
        MaterialError, lambda: damage_problem(model, no_fail=(["left"], distance)), "no_fail distance"
    )


def test_no_fail_takes_one_group_name(model):
    """("right", d): the group, not its letters."""
    one, listed = (
        damage_problem(model, no_fail=("right", 8e-3)),
        damage_problem(model, no_fail=(["right"], 8e-3)),
    )
    count = lambda p: COMM.allreduce(int(p.state.no_fail.sum()))  # noqa: E731
    assert count(one) == count(listed) > 0
    one.destroy()
    listed.destroy()


def test_no_fail_distance_zero_keeps_the_bonds_of_the_selected_nodes(model):
    """Distance 0 is accepted and meant the bonds that start or end at the nodes; the search bound
    is exclusive, so it kept none (third fresh user)."""
    centre = np.array([0.010, 0.006])
    here = lambda x: np.isclose(x[0], centre[0]) & np.isclose(x[1], centre[1])  # noqa: E731
    problem = damage_problem(model, no_fail=([here], 0.0))
    fam = model.family
    at = lambda ends: np.all(np.isclose(fam.x[ends], centre, rtol=0, atol=1e-9), axis=1)  # noqa: E731
    expected = COMM.allreduce(int(np.count_nonzero(at(fam.i) | at(fam.j))))
    assert expected > 0 and COMM.allreduce(int(problem.state.no_fail.sum())) == expected
    problem.destroy()


def test_break_and_solve_rounds_exhausted(model, out_dir):
    """PMB with one break-and-solve round per load level: the first level with new breaks stops the run."""
    problem = damage_problem(model)
    out = out_dir / "rounds"
    result = run_steps(
        problem, StepControl(steps=10, max_rounds=1), out, reaction="right", component=0, quiet=True
    )
    assert not result.ok
    msg = result.failure
    step = int(re.match(r"step (\d+): more than 1 break-and-solve rounds at load factor", msg).group(1))
    # no displacement function given: the load factor alone (not the factor again as "displacement")
    assert step > 1 and "displacement" not in msg and "last residual norm" in msg
    curve = read_curve(out / "curve.csv")
    assert list(curve["step"]) == list(range(step))
    assert numbers_after(msg, "load factor") == pytest.approx(step / 10, rel=1e-12)
    # back at the last accepted step (before the cascade of new breaks)
    assert problem.broken == int(curve["broken"][-1]) == problem.n_initially_cut
    assert problem.load == pytest.approx((step - 1) / 10, rel=1e-12)
    problem.destroy()


# --- the demo: exit status and outputs (starts processes) -------------------------------------
@serial_only
@pytest.mark.slow
@pytest.mark.parametrize("ranks", [1, 2])
def test_demo_exits_nonzero_when_snes_fails(tmp_path, ranks):
    out = tmp_path / "failed"
    args = [CANTILEVER, "--model", "pd", *COARSE, "--petsc-option", "snes_max_it=0", "--out", out]
    proc = run(mpirun(ranks, *args), timeout=120)
    assert proc.returncode != 0, proc.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["completed"] is False
    assert summary["failure"].startswith("step 1: no convergence at load factor"), summary["failure"]
    assert "displacement" in summary["failure"] and "last residual norm" in summary["failure"]
    curve = read_csv_columns(out)
    assert list(curve["step"]) == [0]


@serial_only
@pytest.mark.slow
def test_demo_bad_parameter_under_mpirun(tmp_path):
    """Two ranks, G0 < 0: the job exits non-zero with the error as one line from rank 0 (no
    traceback per rank), well before the timeout.

    (k_r and steps take the same path: raised on every rank before any collective
    call; test_demo_refuses_parameters checks them in-process on 1, 2 and 3 ranks.)
    """
    args = [CANTILEVER, "--model", "coupled", *COARSE, "--out", tmp_path / "x", "--G0", "-1"]
    proc = run(mpirun(2, *args, tag=True), timeout=120)
    assert proc.returncode != 0
    streams = rank_streams(proc.stderr)
    needle = "cantilever.py: MaterialError: parameter G0 = -1.0 must be a finite number > 0"
    assert needle in streams.get(0, ""), f"error missing:\n{proc.stderr[-3000:]}"
    assert "Traceback" not in proc.stderr and needle not in streams.get(1, "")


@serial_only
@pytest.mark.slow
def test_crack_error_under_mpirun():
    proc = run(mpirun(2, HERE / "bad_input_cases.py", "crack_leaves_pd_zone", tag=True), timeout=120)
    assert proc.returncode != 0 and "raised no error" not in proc.stdout
    streams = rank_streams(proc.stderr)
    assert "PdcoupleError: initial crack 0 leaves the PD zone at (0.013, 0.0065)" in streams.get(0, "")
    assert "Traceback" not in proc.stderr


def test_a_destroyed_problem_refuses_to_solve(model):
    """After destroy() the PETSc objects are gone: solving or asking for reactions raises (it
    crashed the process), a second destroy() does nothing and the damage stays readable."""
    problem = DamageProblem(model, Elastic(), BCS)
    problem.solve(0.5)
    problem.destroy()
    problem.destroy()
    for call, name in ((lambda: problem.solve(1.0), "solve"), (problem.reactions, "residual_force")):
        with pytest.raises(pdc.PdcoupleError, match=f"DamageProblem.{name}: the problem was destroyed"):
            call()
    with pytest.raises(pdc.PdcoupleError, match="out_of_balance"):
        problem.out_of_balance()
    assert np.all(problem.node_damage() == 0.0)


def _pulled_pd_plate():
    domain = pdc.mesh_from_script(ROOT / "meshes" / "rectangle.py", COMM, length=0.02, height=0.012, dx=1e-3)
    return pdc.CoupledModel(domain, pdc.Material(2e11, 1 / 3), pd_zone="all")


@pytest.mark.parametrize(
    "law, no_fail, warned",
    [(PMB(1e-3), None, True), (PMB(1e-3), (["right"], 3e-3), False), (Elastic(), None, False)],
)
def test_breakable_bonds_next_to_an_imposed_displacement_are_named(law, no_fail, warned):
    """Bonds next to imposed displacements fail there first (an adaptive zone started next to the
    coarse cantilever's loaded nodes raised its load 3.6 times): a warning on rank 0, unless a
    no-fail zone keeps them or the bonds cannot break. The clamp (zero) does not count."""
    model = _pulled_pd_plate()
    bcs = [pdc.Dirichlet("left", ux=0.0, uy=0.0), pdc.Dirichlet("right", ux=1e-5, uy=0.0, name="pull")]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        problem = DamageProblem(model, law, bcs, no_fail=no_fail)
    problem.destroy()
    texts = [str(w.message) for w in caught if issubclass(w.category, pdc.PdcoupleWarning)]
    near = "start within one horizon of nodes whose displacement is imposed non-zero"
    named = [t for t in texts if near in t]
    assert bool(named) == (warned and COMM.rank == 0), texts
    if named:
        assert "('pull'; the first from the node at" in named[0] and "'left'" not in named[0]


def _node_values(model, u, at):
    """u (n_local, 2 values) at the node at `at`, from its owner, on every rank."""
    nodes = model.nodes
    k = np.flatnonzero(np.all(np.abs(nodes.x[: nodes.n_owned] - at) < 1e-9, axis=1))
    found = u.x.array.reshape(-1, 2)[k[0]].copy() if len(k) else None
    return next(v for v in COMM.allgather(found) if v is not None)


def test_a_detached_pd_node_stays_where_it_was(model):
    """The predictor scaled a node whose bonds had all broken, so it drifted at every step
    (Newton never moves it: it feels no force); the rest of the field is unaffected."""
    at = np.array([0.010, 0.006])  # inside the PD zone
    fam = model.family
    touching = np.all(np.abs(fam.x[fam.i] - at) < 1e-9, axis=1) | np.all(
        np.abs(fam.x[fam.j] - at) < 1e-9, axis=1
    )
    assert COMM.allreduce(int(touching.sum())) > 40  # both directions of its bonds
    problem, fresh = (damage_problem(model, law=Elastic(), cracks=()) for _ in range(2))
    assert problem.solve(1.0).converged
    before = _node_values(model, problem.u, at)
    assert np.abs(before).max() > 1e-6  # it moved with the plate (ux ~ 1e-5 at the right edge)
    problem.state.broken |= touching
    fresh.state.broken |= touching
    assert problem.solve(2.0).converged and fresh.solve(2.0).converged
    assert np.array_equal(_node_values(model, problem.u, at), before)
    others = ~np.all(np.abs(model.nodes.x - at) < 1e-9, axis=1)
    diff = np.abs(problem.u.x.array.reshape(-1, 2)[others] - fresh.u.x.array.reshape(-1, 2)[others]).max()
    assert COMM.allreduce(float(diff), op=MPI.MAX) < 1e-10 * 2e-5
    for p in (problem, fresh):
        p.destroy()


def test_an_initial_crack_cuts_elastic_bonds_too(model):
    """The Elastic law carried force in the bonds an initial crack cut (the crack was ignored)."""
    fields = []
    for law, cracks in ((Elastic(), [INSIDE]), (PMB(1.0), [INSIDE]), (Elastic(), [])):
        problem = DamageProblem(model, law, BCS, cracks=cracks)
        assert problem.solve(1.0).converged
        fields.append(problem.u.x.array.copy())
        problem.destroy()
    scale = COMM.allreduce(float(np.abs(fields[1]).max()), op=MPI.MAX)
    gap = lambda a, b: COMM.allreduce(float(np.abs(a - b).max()), op=MPI.MAX) / scale  # noqa: E731
    assert gap(fields[0], fields[1]) < 1e-12  # PMB with a stretch it never reaches: the same bonds
    assert gap(fields[0], fields[2]) > 1e-3  # the crack opens


def test_damage_at_the_pd_fem_interface_is_named(model):
    """Bonds from PD to FEM nodes that fail leave the elements there intact: the reactions stop
    balancing and the load rises (a reviewer's plate: secant 1.55 times the elastic stiffness),
    without a word. A warning names the first such bond, once."""
    problem = damage_problem(model, law=PMB(1.0), cracks=())
    fam = model.family
    to_fem = np.flatnonzero(~fam.is_pd[fam.j])
    assert COMM.allreduce(len(to_fem)) > 0
    to_pd = np.flatnonzero(fam.is_pd[fam.j])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert problem.solve(1.0).converged
        problem.commit()  # nothing damaged yet
        problem.state.broken[to_pd[:1]] = True  # a PD-PD bond: no interface
        problem.commit()
        assert not [w for w in caught if "PD-FEM interface" in str(w.message)]
        assert problem.interface_load is None
        problem.state.broken[to_fem[:1]] = True  # one bond on each rank that has some
        problem.commit()
        # kept for the summary: a fresh user's summary gave as the peak the load of the last step,
        # 2.1 times the failure load, with only a warning on stderr to say why
        assert problem.interface_load == 1.0
        assert problem.solve(1.5).converged
        problem.commit()
        assert problem.interface_load == 1.0 and problem.state_dict()["interface_load"] == 1.0
    saved = problem.state_dict()
    problem.destroy()
    texts = [str(w.message) for w in caught if "PD-FEM interface" in str(w.message)]
    assert len(texts) == (COMM.rank == 0)
    # outside a stepper: a try's commit warned, the try was restored, and the accepted state that
    # reached the interface later was never warned of (review); now it is, again
    manual = damage_problem(model, law=PMB(1.0), cracks=())
    assert manual.solve(1.0).converged
    with warnings.catch_warnings(record=True) as twice:
        warnings.simplefilter("always")
        snap = manual.snapshot()
        manual.state.broken[to_fem[:1]] = True
        manual.commit()
        manual.restore(snap)
        manual.state.broken[to_fem[:1]] = True
        manual.commit()
    assert len([w for w in twice if "PD-FEM interface" in str(w.message)]) == 2 * (COMM.rank == 0)
    manual.destroy()
    # a run resumed from that state does not warn again (a review's restart warned twice)
    resumed = damage_problem(model, law=PMB(1.0), cracks=())
    resumed.load_state_dict(saved)
    with warnings.catch_warnings(record=True) as again:
        warnings.simplefilter("always")
        resumed.state.broken[to_fem[:1]] = True
        resumed.commit()
    assert resumed.interface_load == 1.0
    assert not [w for w in again if "PD-FEM interface" in str(w.message)]
    resumed.destroy()
    n = sum(COMM.allgather(min(len(to_fem), 1)))
    what = "bonds from PD nodes to FEM nodes are" if n > 1 else "bond from a PD node to a FEM node is"
    if texts:
        assert texts[0].startswith(f"{n} {what} damaged (the first")  # "1 bonds" before (fresh user)
        assert "softening only" not in texts[0]  # broken bonds


def test_the_interface_warning_says_when_it_is_softening_alone(model):
    """A bond softened by 2 % where the zone's edge met a hole's equator: the warning said "the
    crack has reached the interface" with no crack near (fresh users' plates)."""
    from pdcouple.cracks import interface_damage

    fam = model.family
    to_fem = np.flatnonzero(~fam.is_pd[fam.j])[:1]
    soft = interface_damage(model, to_fem, np.full(len(to_fem), 0.0235))
    broken = interface_damage(model, to_fem, np.ones(len(to_fem)))
    assert "largest damage 0.0235): damage has reached the PD-FEM interface (softening only" in soft
    assert "such as a free edge at a hole; let the zone wrap it" in soft
    assert "softening only" not in broken and "largest damage 1): damage has reached" in broken
    # 0.99995 read "the largest damage 1" beside "no bond there broken"; an adaptive zone was told
    # to let the zone grow (fresh user)
    nearly = interface_damage(model, to_fem, np.full(len(to_fem), 0.99995), adaptive=True)
    assert "largest damage just under 1)" in nearly and "softening only" in nearly
    assert "take smaller load steps" in nearly and "AdaptiveProblem" not in nearly


def test_a_bilinear_law_fitted_for_another_plane_or_horizon_is_refused(model):
    """Bilinear.from_fracture_energy(..., "stress") on a plane-strain model was accepted silently,
    with k_r 6 % off (fresh user)."""
    from pdcouple.laws import pmb_fracture_energy

    E, s0 = 72e9, 1e-4
    G_F = 5.0 * pmb_fracture_energy(s0, E, model.horizon, model.plane)
    other = "strain" if model.plane == "stress" else "stress"
    for horizon, plane, needle in [
        (model.horizon, other, f"plane {other!r}, but the model has horizon"),
        (0.5 * model.horizon, model.plane, f"horizon {0.5 * model.horizon:g} m"),
    ]:
        law = Bilinear.from_fracture_energy(s0, G_F, E, horizon, plane)
        expect_error(pdc.MaterialError, lambda law=law: damage_problem(model, law=law), needle)
    fitted = Bilinear.from_fracture_energy(s0, G_F, E, model.horizon, model.plane)
    assert fitted == Bilinear(s0, fitted.k_r)  # the same law, its origin aside
    damage_problem(model, law=fitted).destroy()


def test_round_off_damage_at_the_interface_is_not_the_crack(model):
    """A softening PD -> FEM bond 1.4e-6 past s0 (damage 1.7e-6, at a free edge four horizons from
    the crack) set off the interface warning and the summary's interface displacement (fresh
    user): damage from INTERFACE_DAMAGE on counts, and the warning names the largest."""
    from pdcouple.nonlinear import INTERFACE_DAMAGE

    problem = damage_problem(model, law=Bilinear(1e-4, 7.0), cracks=())
    fam = model.family
    to_fem = np.flatnonzero(~fam.is_pd[fam.j])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        problem.state.damage[to_fem[:1]] = 1.7e-6
        problem.check_interface()
        assert problem.interface_load is None
        problem.state.damage[to_fem[:1]] = 0.02
        problem.check_interface()
    texts = [str(w.message) for w in caught if "PD-FEM interface" in str(w.message)]
    has = COMM.allreduce(len(to_fem) > 0, op=MPI.LOR)
    assert has and problem.interface_load == 0.0 and len(texts) == (COMM.rank == 0)
    assert not texts or "the largest damage 0.02)" in texts[0]
    assert 0 < INTERFACE_DAMAGE <= 0.02
    problem.destroy()


def test_fresh_user_messages(out_dir):
    """Four messages a fresh user found obscure."""
    from pdcouple.checkpoint import _first_difference
    from pdcouple.cracks import crack_polylines
    from pdcouple.linear import ksp_reason

    # one polyline not wrapped in a list: "crack 0 must be a polyline" named the wrong thing
    expect_error(PdcoupleError, lambda: crack_polylines([(0.0, 0.0), (1.0, 1.0)]), "it was given points")
    assert len(crack_polylines([[(0, 0), (1, 1)], [(0, 1), (1, 2), (2, 3)]])) == 2
    # PMB -> bilinear on restart named "law.k_r is '(missing)' there" first
    pmb, bilinear = {"law": {"law": "pmb", "s0": 1e-3}}, {"law": {"law": "bilinear", "s0": 1e-3, "k_r": 3.0}}
    assert _first_difference(pmb, bilinear) == ("law.law", "pmb", "bilinear")
    # another horizon named "law.s0" (s0 follows from it) before the horizon itself
    m3 = {"law": {"law": "pmb", "s0": 1e-3}, "model": {"horizon": 3e-3}}
    m4 = {"law": {"law": "pmb", "s0": 8.7e-4}, "model": {"horizon": 4e-3}}
    assert _first_difference(m3, m4) == ("model.horizon", 3e-3, 4e-3)
    assert ksp_reason(-5) == "DIVERGED_BREAKDOWN" and ksp_reason(-999) == "unknown"
    # a script without parameters: "not found in plate.py {}"
    script = out_dir / "plate.py"
    if COMM.rank == 0:
        rectangle = ROOT / "meshes" / "rectangle.py"
        script.write_text(
            f"import runpy\n\n\ndef build(gmsh):\n"
            f"    runpy.run_path({str(rectangle)!r})['build'](gmsh, length=0.02, height=0.01, dx=1e-3)\n"
        )
    COMM.barrier()
    domain = pdc.mesh_from_script(script, COMM)
    expect_error(pdc.PdcoupleError, lambda: domain.cell_tag("Pd"), "not found in plate.py; surface groups")


def _strip_model():
    """A PD strip across the whole width of a coupled plate: a crack along it cuts the plate in two."""
    domain = pdc.mesh_from_script(
        ROOT / "meshes" / "rectangle.py",
        COMM,
        length=0.02,
        height=0.012,
        dx=1e-3,
        pd_box=(0, 0.004, 0.02, 0.008),
    )
    return pdc.CoupledModel(domain, STEEL)


ACROSS = [(-0.001, 0.0065), (0.021, 0.0065)]
PIN = (lambda x: (np.abs(x[0]) < 1e-9) & (np.abs(x[1]) < 1e-9), "pin")


@pytest.mark.parametrize(
    "top, cracks, free",
    [
        ({"uy": 1e-5}, [ACROSS], "x translation"),
        ({"ux": 0.0, "uy": 1e-5}, [ACROSS], None),
        ({"uy": 1e-5}, [INSIDE], None),
    ],
    ids=["slides", "held", "not-cut-through"],
)
def test_a_part_cut_free_is_named(top, cracks, free):
    """A crack across a plate held by a roller and a pin left its upper half free to slide: the
    Jacobian singular, its ux arbitrary and different on every rank count, without a word (fresh
    user's double-edge-notched plate). Held in x as well, or not cut through: no warning."""
    model = _strip_model()
    bcs = [
        pdc.Dirichlet("bottom", uy=0.0),
        pdc.Dirichlet(PIN[0], ux=0.0, name=PIN[1]),
        pdc.Dirichlet("top", **top),
    ]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        problem = DamageProblem(model, PMB(1.0), bcs, cracks=cracks)
        assert problem.solve(1.0).converged
    problem.destroy()
    texts = [str(w.message) for w in caught if "cut free by broken bonds" in str(w.message)]
    assert len(texts) == int(free is not None and COMM.rank == 0), texts
    # the factorisation sees the same: one null pivot (the slide), and says so
    assert problem.null_pivots == int(free is not None)
    singular = [str(w.message) for w in caught if "null pivot" in str(w.message)]
    assert len(singular) == int(free is not None and COMM.rank == 0), singular
    assert not singular or singular[0].startswith("the Jacobian is singular: its factorisation found 1 null")
    # and where: the nodes the null motion moves are the upper half's (the free part's 126)
    assert not singular or "a motion of 126 nodes around (0.01, 0.0095)" in singular[0], singular
    if texts:
        assert texts[0].startswith("1 part of the body cut free") and f"free in {free})" in texts[0]
        n_upper = 21 * 6  # the nodes above the crack (y >= 7 mm) on the 21 x 13 grid
        assert f"the largest: {n_upper} nodes around (0.01, 0.0095)" in texts[0]


def test_null_pivot_detection_is_an_option_a_user_can_turn_off():
    """MUMPS's null pivot detection (ICNTL(24) = 1, CNTL(3) = 1e-9 relative) is the damage solver's
    default: without it an exactly zero pivot stopped the factorisation and the step failed with a
    NaN residual (a pure PD Griffith plate held in x at one corner, cut in two). Turned off by the
    user, the singular case is still solved (a round-off pivot) but no longer counted."""
    model = _strip_model()
    bcs = [pdc.Dirichlet("bottom", uy=0.0), pdc.Dirichlet(PIN[0], ux=0.0, name=PIN[1])]
    bcs.append(pdc.Dirichlet("top", uy=1e-5))
    counted = []
    for options in ({}, {"mat_mumps_icntl_24": "0"}):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", PdcoupleWarning)
            with DamageProblem(model, PMB(1.0), bcs, cracks=[ACROSS], petsc_options=options) as problem:
                assert problem.solve(1.0).converged
                F = problem._lowrank.lu.getPC().getFactorMatrix()
                counted.append((F.getMumpsIcntl(24), F.getMumpsCntl(3), problem.null_pivots))
    assert counted == [(1, 1e-9, 1), (0, 1e-9, 0)]


def test_no_null_pivot_detection_without_mumps_scaling():
    """Unscaled (a user's ICNTL(8) = 1), a Dirichlet row's unit diagonal is 1e-12 of the stiffness:
    detection counted 7 null pivots in a plate held well and gave a wrong reaction (review). It
    is left off then; the reactions are those of the default."""
    model = _strip_model()
    bcs = [pdc.Dirichlet("bottom", uy=0.0), pdc.Dirichlet(PIN[0], ux=0.0, name=PIN[1])]
    bcs.append(pdc.Dirichlet("top", ux=0.0, uy=1e-5, name="top"))
    seen = []
    for options in ({}, {"mat_mumps_icntl_8": "1"}):
        with DamageProblem(model, PMB(1.0), bcs, cracks=[INSIDE], petsc_options=options) as problem:
            assert problem.solve(1.0).converged
            F = problem._lowrank.lu.getPC().getFactorMatrix()
            seen.append((F.getMumpsIcntl(24), problem.null_pivots, problem.reactions()["top"]))
    assert seen[0][:2] == (1, 0) and seen[1][:2] == (0, 0), seen
    assert abs(seen[0][2][1]) > 1e3 and np.allclose(seen[1][2], seen[0][2], rtol=1e-8), seen


def test_a_part_cut_free_by_breaking_bonds_is_named():
    """Found when bonds break after the start, also where the law's commit breaks none itself
    (the relaxation's rounds break bonds: the check followed the commit's count, a reviewer)."""
    model = _strip_model()
    bcs = [
        pdc.Dirichlet("bottom", uy=0.0),
        pdc.Dirichlet(PIN[0], ux=0.0, name=PIN[1]),
        pdc.Dirichlet("top", uy=1e-5),
    ]
    problem = DamageProblem(model, PMB(1.0), bcs)
    assert problem.solve(1.0).converged
    fam = model.family
    yi, yj = fam.x[fam.i, 1], fam.x[fam.j, 1]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert problem.commit() == 0  # nothing broke: no check
        problem.state.broken |= (yi - 0.0065) * (yj - 0.0065) < 0
        assert problem.commit() == 0  # nor by the law now, but the broken bonds changed
    problem.destroy()
    texts = [str(w.message) for w in caught if "cut free by broken bonds" in str(w.message)]
    assert len(texts) == int(COMM.rank == 0)
    assert not texts or "the largest: 126 nodes around (0.01, 0.0095), free in x translation)" in texts[0]


def test_pmb_checks_for_free_parts_at_the_commit_that_breaks_none():
    """PMB bonds break in rounds, each commit followed by a solve: the check waits for the round
    that breaks nothing (the step's state; 152 checks became 25 in the cantilever), and then names
    the part that an earlier round cut free."""
    model = _strip_model()
    bcs = [
        pdc.Dirichlet("bottom", uy=0.0),
        pdc.Dirichlet(PIN[0], ux=0.0, name=PIN[1]),
        pdc.Dirichlet("top", uy=1e-5),
    ]
    fam = model.family
    across = (fam.x[fam.i, 1] - 0.0065) * (fam.x[fam.j, 1] - 0.0065) < 0

    class Cutting(PMB):  # its commit breaks the bonds across y = 6.5 mm, as a crack would
        def commit(self, s, state, min_ratio=1.0):
            new = across & ~state.broken
            state.broken |= new
            return new

    problem = DamageProblem(model, Cutting(1.0), bcs)
    assert problem.solve(1.0).converged
    counts = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(2):
            n = problem.commit()  # no solve between: the second breaks nothing
            counts.append((n, sum("cut free by broken bonds" in str(w.message) for w in caught)))
    problem.destroy()
    assert counts[0][0] > 0 and counts[1][0] == 0
    assert [c for _, c in counts] == [0, int(COMM.rank == 0)]


def test_a_pair_cut_free_is_named(model):
    """Two PD nodes joined only to each other slide along their bond: the guard of each node's
    block does not hold that motion (a reviewer); a single detached node is left alone."""
    a, b = np.array([0.010, 0.006]), np.array([0.011, 0.006])  # inside the PD zone
    fam = model.family
    at = lambda x, p: np.all(np.abs(x - p) < 1e-9, axis=1)  # noqa: E731
    ends_a = at(fam.x[fam.i], a) | at(fam.x[fam.j], a)
    ends_b = at(fam.x[fam.i], b) | at(fam.x[fam.j], b)
    between = (at(fam.x[fam.i], a) & at(fam.x[fam.j], b)) | (at(fam.x[fam.i], b) & at(fam.x[fam.j], a))
    texts = []
    for cut in (ends_a, (ends_a | ends_b) & ~between):
        problem = damage_problem(model, law=PMB(1.0), cracks=())
        assert problem.solve(1.0).converged
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            problem.state.broken |= cut
            problem.commit()
        problem.destroy()
        texts.append([str(w.message) for w in caught if "cut free by broken bonds" in str(w.message)])
    assert texts[0] == []  # one node: detached, no part
    assert len(texts[1]) == int(COMM.rank == 0)
    if texts[1]:
        assert "the largest: 2 nodes around (0.0105, 0.006), free in every rigid motion" in texts[1][0]


def test_a_softening_run_writes_its_process_zone(model, out_dir):
    """Node damage counts broken bonds only: a bilinear plate at its peak had 11 broken and showed
    nothing of its softening zone (fresh user). ``softening`` counts each bond by what is left of it."""
    s0 = critical_stretch(100.0, 2e11, model.horizon, model.plane)
    problem = damage_problem(model, law=Bilinear(s0, 4.0))
    problem.state.damage[problem.state.damage == 0] = 0.25  # every bond the crack left: a quarter gone
    phi, soft = problem.node_damage(), problem.node_damage(softening=True)
    pd = model.nodes.is_pd[: model.nodes.n_owned]
    cut = phi[: len(pd)] > 0
    assert np.all(soft[: len(pd)][pd] >= 0.25 - 1e-12) and np.all(soft[: len(pd)][~pd] == 0.0)
    assert np.allclose(soft[: len(pd)][pd & ~cut], 0.25, rtol=0, atol=1e-12)
    assert np.allclose(soft[: len(pd)][cut], 0.25 + 0.75 * phi[: len(pd)][cut], rtol=0, atol=1e-12)
    problem.destroy()
    for law, name in ((Bilinear(s0, 4.0), "bilinear"), (PMB(s0), "pmb")):
        problem = damage_problem(model, law=law)
        out = out_dir / f"process_zone_{name}"
        result = run_steps(problem, StepControl(steps=3), out, reaction="right", component=0, quiet=True)
        problem.destroy()
        assert result.ok
        if COMM.rank == 0:
            last = read_xdmf(out / "fields.xdmf")[1][-1]["point"]
            assert ("softening" in last) == (name == "bilinear")
            if name == "bilinear":
                assert np.all(last["softening"] >= last["damage"] - 1e-12)
                assert last["softening"].max() > last["damage"].max()  # bonds soften before they break


def test_a_users_snes_atol_is_the_tolerance(model):
    """snes_atol was read by SNES (so no "unused option" warning) and then replaced by 1e-10 of the
    problem's scale at every solve (review): 1e-30 still converged on the absolute tolerance."""
    results = {}
    for atol in (None, 1e30, 1e-30):
        options = {} if atol is None else {"snes_atol": atol, "snes_rtol": 1e-30, "snes_max_it": 3}
        problem = DamageProblem(model, PMB(1.0), BCS, cracks=[], petsc_options=options)
        results[atol] = problem.solve(1.0)
        problem.destroy()
    assert results[None].converged and results[None].iterations >= 1
    assert results[1e30].converged and results[1e30].iterations == 0
    assert not results[1e-30].converged and results[1e-30].iterations == 3


def test_a_rejected_try_leaves_the_tolerance_alone(model):
    """The residual scale (Newton's absolute tolerance) was not in the snapshot: a rejected try at
    a large load raised the tolerance of every later solve (review: 3.06e6 -> 4.55e6)."""
    fields, s0 = [], critical_stretch(100.0, 2e11, model.horizon, model.plane)
    for rejected in (False, True):
        problem = damage_problem(model, law=Bilinear(s0, 4.0))
        assert problem.solve(0.2).converged
        problem.commit()
        snap, scale = problem.snapshot(), problem._scale
        if rejected:
            problem.solve(60.0)  # far into softening: a large residual
            assert problem._scale > 1.2 * scale
            problem.restore(snap)
            assert problem._scale == scale
        assert problem.solve(0.4).converged
        fields.append(problem.u.x.array.copy())
        problem.destroy()
    # the same up to round-off (the rejected try left other low-rank columns behind)
    gap = COMM.allreduce(float(np.abs(fields[0] - fields[1]).max()), op=MPI.MAX)
    assert gap <= 1e-12 * COMM.allreduce(float(np.abs(fields[0]).max()), op=MPI.MAX)


def test_a_half_broken_pair_breaks_something(model):
    """A commit that broke one direction of a PD-PD pair only counted it as 0.5 bonds, rounded to
    none: sequential PMB took the round for "nothing broke" and accepted the step with the other
    direction past s0 (a review's 2-rank run, where the two directions' stretches differed by 1 ulp)."""
    fam = model.family
    pairs = np.flatnonzero(fam.is_pd[fam.j] & (_partners(fam) >= 0))
    mine = COMM.rank == next(r for r, k in enumerate(COMM.allgather(len(pairs))) if k)

    class Half(PMB):  # breaks one direction of one pair, on one rank, once
        def commit(self, s, state, min_ratio=1.0):
            new = np.zeros(len(state.broken), bool)
            if mine and not state.broken[pairs[0]]:
                new[pairs[0]] = True
                state.broken |= new
                state.damage[new] = 1.0
            return new

    problem = DamageProblem(model, Half(1.0), BCS, cracks=[])
    assert problem.solve(1.0).converged
    assert problem.commit() == 1  # half a bond: something broke, solve again
    assert problem.count(problem.state.broken) == 0  # the tally of whole bonds
    assert problem.commit() == 0
    problem.destroy()


def test_the_interface_load_of_a_rejected_try_does_not_count():
    """A PMB round damaged a PD -> FEM bond, its re-solve failed and the step was cut: the
    problem went back to the snapshot, but interface_load kept the rejected load (review), so
    the summary's interface_damage_at_displacement named a state that never was accepted; and
    the interface warning was given for that rejected try (a step's warnings now wait for its
    acceptance)."""
    model = rectangle_model()
    fam = model.family
    to_fem = np.flatnonzero(~fam.is_pd[fam.j])

    class Law(PMB):  # from load 0.9 on, its commit damages a PD -> FEM bond
        def commit(self, s, state, min_ratio=1.0):
            new = np.zeros(len(state.broken), bool)
            if problem.load >= 0.9:
                new[to_fem[:1]] = ~state.broken[to_fem[:1]]
                state.broken |= new
                state.damage[new] = 1.0
            return new

    problem = DamageProblem(model, Law(1.0), BCS, cracks=[])
    solve = problem.solve

    def failing(load, *a, **kw):  # once that bond broke, the re-solve never converges
        res = solve(load, *a, **kw)
        cut = problem.state.broken[to_fem[:1]].any()
        return SolveResult(False, res.iterations, res.residual, -5) if load >= 0.9 and cut else res

    problem.solve = failing
    stepper = LoadStepper(problem, StepControl(steps=2, min_fraction=0.2), reaction="right", component=0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with pytest.raises(pdc.ConvergenceError):
            stepper.run()
    assert not [w for w in caught if "PD-FEM interface" in str(w.message)]
    assert [r.load for r in stepper.curve.records] == [0.0, 0.5, 0.75, 0.875]
    assert COMM.allreduce(int((problem.state.damage[to_fem] > 0).sum())) == 0
    assert problem.interface_load is None
    problem.destroy()


def test_a_run_under_forces_alone_that_stops_at_its_peak_says_why(out_dir):
    """A plate pulled by a traction beyond its strength stopped at the limit load with "no
    convergence" alone (fresh user): the message now says that force control cannot pass a peak;
    a displacement-controlled failure does not say so (the test above)."""
    plate = rectangle_model(pd_zone="all")
    loads = [pdc.Traction("right", (3e9, 0.0))]
    bcs = [pdc.Dirichlet("left", ux=0.0, uy=0.0)]
    with DamageProblem(plate, PMB(plate.critical_stretch(100.0)), bcs, loads, cracks=[INSIDE]) as problem:
        run = run_steps(
            problem, StepControl(steps=8), out_dir / "force", reaction="left", component=0, quiet=True
        )
    assert not run.ok
    assert "no convergence" in run.failure and "there is no equilibrium under force control" in run.failure
    assert "impose a displacement" in run.failure
