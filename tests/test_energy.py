"""Energy bookkeeping of the load stepping: work of the external forces, stored and dissipated energy.

The curve's ``work`` sums trapezoids of the external forces (loads, and the
reactions at the constrained dofs) over the displacement between converged
solves; ``elastic_energy`` is u . f_int / 2, what unloading along the secant
gives back; ``dissipated`` is their difference. Checked against independent
numbers: an elastic run stores all the work it receives (and the work is that
of the final reactions on the final displacements), and a run that breaks
bonds dissipates at least the energy its broken bonds held at s0.
"""

from __future__ import annotations

import numpy as np
import pytest
from _support import cantilever_problem, cantilever_stepper, load_demo, serial_only
from mpi4py import MPI

from pdcouple.laws import PMB
from pdcouple.stepping import StepControl

comm = MPI.COMM_WORLD
cantilever = load_demo("cantilever")


def build(model: str, dx: float = 3e-5, m: float = 3.0, law: str = "pmb"):
    return cantilever_problem(comm, model, dx, m, law)


def run(problem, steps: int = 30) -> dict:
    curve = cantilever_stepper(problem, StepControl(steps=steps)).run()
    return {k: np.asarray(v) for k, v in curve.columns().items()}


@pytest.mark.mpi
@pytest.mark.parametrize("model", ["coupled", "pd"])
def test_an_elastic_run_stores_the_work_it_receives(model):
    """Bonds that never break (s0 = 1): the dissipated energy stays at round-off, and the work is
    that of the final reactions on the final displacements of the two loaded edges (both linear in
    the load: W = (R_top U_top + R_bottom U_bottom) / 2), also in the coupled model, which does not
    conserve momentum but loads proportionally."""
    g, model_, problem, _ = build(model)
    problem.law = PMB(1.0)
    curve = run(problem, steps=5)
    W, D = curve["work"], curve["dissipated"]
    assert np.all(np.abs(D) <= 1e-12 * W[-1])
    R = problem.reactions()
    U = cantilever.U_MAX
    expected = 0.5 * (R["top"][1] * U + R["bottom"][1] * -U)
    assert abs(W[-1] - expected) <= 1e-12 * expected
    assert np.allclose(curve["elastic_energy"], W, rtol=1e-12, atol=0)
    # quadratic in the load
    assert np.allclose(W, W[-1] * curve["load"] ** 2, rtol=1e-10, atol=0)
    problem.destroy()


def broken_bond_energy(model, problem, mask) -> float:
    """Energy the bonds of `mask` held at s0: k (L s0)^2 / 2 a physical bond, half of it a directed
    bond (the two of a PD-PD pair act as one spring of stiffness k), summed over the ranks."""
    fam, op = model.family, problem.op
    local = 0.25 * float(np.sum((op.k * fam.length**2)[mask])) * problem.law.s0**2
    return comm.allreduce(local)


@pytest.mark.mpi
def test_breaking_bonds_dissipates_at_least_their_energy():
    """Pure PD (a conservative model: the energy is a potential): breaking a bond at a fixed
    displacement releases at least what it held, and the body then relaxes further, so the
    dissipated energy is at least that of the bonds broken at s0, and never decreases."""
    _, model, problem, _ = build("pd")
    before = problem.state.broken.copy()
    curve = run(problem)
    D = curve["dissipated"]
    grown = broken_bond_energy(model, problem, problem.state.broken & ~before)
    assert grown > 0
    assert np.all(np.diff(D) >= -1e-12 * D[-1])
    print(f"dissipated {D[-1]:.4e}, bonds' energy at s0 {grown:.4e}: ratio {D[-1] / grown:.3f}")
    assert grown <= D[-1] <= 2.0 * grown
    problem.destroy()


@serial_only  # the energies on 1-3 ranks: the tests above, and test_rank_count's curves
@pytest.mark.slow
def test_crack_growth_dissipates_about_g0_a_unit_area_and_closer_with_a_larger_horizon():
    """The demo's cantilever (dx = 1e-5, coupled, PMB): the energy spent per unit of new crack area
    against G0. It cannot be less than 1 (Griffith), and is more where the crack advances by jumps
    of a grid cell (lattice trapping, as the critical stress of demos/griffith.py at m = 3):
    measured 1.35 at m = 3, 1.26 at m = 4. The bonds broken hold 1.02 and 1.04 G0 a unit area at
    s0 (1.028 and 1.015 for a straight crack's): no damage beside it. The growth is that of the
    farthest broken bond across the line, which lies beyond the cut's tip from the start."""
    ratios = {}
    for m in (3.0, 4.0):
        g, model, problem, _ = build("coupled", dx=1e-5, m=m)
        before = problem.state.broken.copy()
        front = cantilever.crack_front(model, problem, g["crack_y"])
        curve = run(problem, steps=60)
        growth = cantilever.crack_front(model, problem, g["crack_y"]) - front
        area = growth * cantilever.THICKNESS
        assert growth >= 15 * g["dx"]
        ratios[m] = curve["dissipated"][-1] / (cantilever.G0 * area)
        held = broken_bond_energy(model, problem, problem.state.broken & ~before) / (cantilever.G0 * area)
        print(f"m = {m}: crack growth {growth:.3e} m, dissipated / G0 area {ratios[m]:.3f}, held {held:.3f}")
        assert 0.9 <= held <= 1.1
        problem.destroy()
    assert 1.0 <= ratios[4.0] < ratios[3.0] <= 1.5


def bilinear_bond_dissipation(model, problem, counted) -> float:
    """What the bilinear law has dissipated in the `counted` bonds, from their histories alone: the
    work to stretch a bond to smax, k L^2 (integral of phi from 0 to smax), less what its secant
    gives back, k L^2 phi(smax) smax / 2; half of it a directed bond; summed over the ranks."""
    law, fam = problem.law, model.family
    s0, sc = law.s0, law.sc
    s = np.where(counted, problem.state.smax, 0.0)
    phi = np.where(s <= s0, s, np.where(s >= sc, 0.0, s0 * (sc - s) / (sc - s0)))
    soft = 0.5 * s0**2 + s0 * ((sc - s0) ** 2 - (sc - s) ** 2) / (2 * (sc - s0))
    work = np.where(s <= s0, 0.5 * s**2, np.where(s >= sc, 0.5 * s0 * sc, soft))
    return comm.allreduce(float(np.sum(0.5 * problem.op.k * fam.length**2 * (work - 0.5 * phi * s))))


@pytest.mark.mpi
def test_softening_dissipates_what_its_bonds_lost():
    """Pure PD, bilinear law: the dissipated energy of the curve (the external work less the
    secant energy, a global sum) equals the energy the bonds' histories say they lost (a sum over
    bonds, no solve involved), to the trapezoids' second-order error in the load step: 0.17 % at
    30 steps, 0.014 % at 120. (Not so the coupled model: its dissipated energy also holds the work
    of its non-symmetric operator's antisymmetric part, 5.5 % of it at 30 and 120 steps, review.)
    The initial crack's bonds and the no-fail ones dissipate nothing."""
    errors = []
    for steps in (30, 120):
        _, model, problem, _ = build("pd", law="bilinear")
        counted = ~problem.state.broken & ~problem.state.no_fail
        curve = run(problem, steps=steps)
        lost = bilinear_bond_dissipation(model, problem, counted)
        assert lost > 0
        errors.append(abs(curve["dissipated"][-1] / lost - 1.0))
        problem.destroy()
    print(f"relative difference at 30 and 120 steps: {errors}")
    assert errors[0] <= 5e-3 and errors[1] <= errors[0] / 8


@pytest.mark.mpi
def test_a_run_started_on_a_loaded_problem_has_dissipated_nothing_yet():
    """Solved at 0.3 of the load before the stepper starts: what the body holds then counts as work
    done before, none of it dissipated (the first record showed -4.2e-4 J dissipated, review)."""
    _, model, problem, _ = build("pd")
    problem.solve(0.3)
    problem.commit()
    c = run(problem, steps=10)
    assert c["load"][0] == pytest.approx(0.3) and c["elastic_energy"][0] > 0
    assert c["work"][0] == c["elastic_energy"][0] and c["dissipated"][0] == 0.0
    elastic = c["broken"] == c["broken"][0]  # the steps before the first bond breaks
    assert elastic.sum() >= 2 and np.all(np.abs(c["dissipated"][elastic]) <= 1e-12 * c["work"][-1])
    assert np.all(np.diff(c["dissipated"]) >= -1e-12 * c["work"][-1])
    problem.destroy()


def test_records_of_a_checkpoint_older_than_the_energies_read_as_nan():
    """A checkpoint written before the energies holds records without them: they read as NaN, and
    the run resumed from it goes on summing from NaN (unknown, never a wrong number)."""
    _, model, problem, _ = build("pd")
    stepper = cantilever_stepper(problem, StepControl(steps=5))
    old = {"step": 0, "load": 0.0, "displacement": 0.0, "reaction": 0.0, "broken": 0, "new_broken": 0}
    old |= {"newton": 0, "solves": 0, "residual": 0.0, "cuts": 0, "elapsed": 0.0, "imbalance": 0.0}
    state = {"increment": 0.2, "newton_total": 0, "solves_total": 0, "elapsed": 0.0}
    stepper.load_state_dict(state, [old])
    assert np.isnan(stepper.curve.records[0].work) and np.isnan(stepper.curve.records[0].dissipated)
    stepper._begin_try()
    assert np.isnan(stepper.work)
    problem.destroy()


@pytest.mark.mpi
@pytest.mark.parametrize("at", [3, 30])
def test_a_negative_stored_energy_is_warned_of_once(monkeypatch, at):
    """A fresh user's plate under force control, past the step its crack reached the PD-FEM
    interface, stored -0.30 J and was accepted for 50 more steps without a word: the stepper warns,
    once, of the first accepted step whose stored energy is negative beyond round-off of the run's
    largest, at once (held with the next step's notes, the last step's was lost: review); the
    cantilever's stored energy never is negative."""
    import warnings

    from pdcouple import stepping
    from pdcouple.errors import PdcoupleWarning

    real = stepping.negative_energy_note
    assert real(3, -1e-9, 1.0) is None and real(3, 0.5, 1.0) is None  # round-off; positive
    note = real(106, -0.3024, 0.5)
    assert note.startswith("the stored (elastic) energy is negative at step 106 (-0.3024, half of u . f_int)")
    seen = []

    def negative_from(step, elastic, largest):  # as if the energy were negative from step `at` on
        seen.append(elastic)
        return real(step, -abs(elastic) if step >= at else elastic, largest)

    monkeypatch.setattr(stepping, "negative_energy_note", negative_from)
    _, _, problem, _ = build("coupled")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run(problem, steps=30)
    problem.destroy()
    assert min(seen) >= 0.0 and len(seen) == 31
    texts = [str(w.message) for w in caught if issubclass(w.category, PdcoupleWarning)]
    negative = [t for t in texts if t.startswith("the stored (elastic) energy is negative")]
    assert len(negative) == int(comm.rank == 0), texts
    if negative:
        assert negative[0].startswith(f"the stored (elastic) energy is negative at step {at} (")


@pytest.mark.mpi
def test_a_curve_displacement_that_is_not_the_imposed_one_is_warned_of():
    """``displacement=lambda lam: lam * 4e-5`` with uy = 1e-5 imposed on the reaction's grip gave a
    curve four times too soft, silently (Brazilian disc user). The imposed value, its negative and
    the grips' opening (top +U, bottom -U: 2 U) are what a curve may show."""
    import warnings

    from pdcouple.errors import PdcoupleWarning
    from pdcouple.stepping import LoadStepper

    _, _, problem, _ = build("coupled")
    U = cantilever.U_MAX
    seen = {}
    for factor in (4.0, 1.0, -1.0, 2.0):
        problem._warned.discard("displacement")
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            LoadStepper(
                problem, StepControl(steps=5), reaction="top", displacement=lambda lam, f=factor: lam * f * U
            )
        seen[factor] = [str(w.message) for w in caught if issubclass(w.category, PdcoupleWarning)]
    problem.destroy()
    if comm.rank != 0:
        assert not any(seen.values())
        return
    assert len(seen[4.0]) == 1, seen
    assert "the curve's displacement at load factor 1 is 4.8e-06, but condition 'top'" in seen[4.0][0]
    assert "imposes uy = 1.2e-06 there" in seen[4.0][0] and "4 times the imposed one" in seen[4.0][0]
    assert not seen[1.0] and not seen[-1.0] and not seen[2.0]
