"""The continuum strained as far as bonds fail (pdcouple.limits): a fixed PD zone's other limit.

A fresh user's crack left the PD zone through a hole at its edge: no PD-FEM bond was damaged, so
no warning came, and the elements beyond the hole carried the load up to 368.6 N after it had
fallen to 190.6 N (the peak before: 323.9 N). Uniform fields, which the coupling reproduces
exactly, give the strain of every element in closed form (1-3 ranks).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from _support import shared_dir, small_plate
from mpi4py import MPI

import pdcouple as pdc
from pdcouple import _dolfinx as dfx
from pdcouple.bcs import resolve_dirichlet
from pdcouple.errors import PdcoupleWarning
from pdcouple.laws import PMB, Bilinear
from pdcouple.limits import CONTINUUM_DAMAGE, ContinuumWatch
from pdcouple.nonlinear import DamageProblem
from pdcouple.runner import interface_summary, run_steps
from pdcouple.stepping import StepControl

pytestmark = pytest.mark.mpi
COMM = MPI.COMM_WORLD
S0 = 1e-3
LENGTH = 0.06


def _pin(x):
    return (np.abs(x[0]) < 1e-9) & (np.abs(x[1]) < 1e-9)


def _bcs(strain: float = S0):
    """Uniaxial tension to `strain` at load factor 1: rollers on the left, one pin, the right edge pulled."""
    return [
        pdc.Dirichlet("left", ux=0.0, name="left"),
        pdc.Dirichlet(_pin, uy=0.0, name="pin"),
        pdc.Dirichlet("right", ux=strain * LENGTH, name="right"),
    ]


def _watch(model, law, loads=(), bcs=None):
    return ContinuumWatch(model, resolve_dirichlet(model, _bcs() if bcs is None else bcs), loads, law)


def _at(*points):
    """A node selector of the given points."""
    return lambda x: np.any(
        [(np.abs(x[0] - a) < 1e-9) & (np.abs(x[1] - b) < 1e-9) for a, b in points], axis=0
    )


def _uniaxial(model, strain: float) -> np.ndarray:
    return np.column_stack([strain * model.nodes.x[:, 0], -strain / 3 * model.nodes.x[:, 1]])


def test_elements_next_to_supports_and_loads_are_not_examined_and_the_rest_are():
    """Elements with a vertex within two horizons of a support or a load are left out (the idealised
    supports of a beam and the L-panel's loading patch concentrate strain without a crack): here
    the pin and the pulled edge, not the roller line along x = 0 (a symmetry line, along which a
    crack may run); a nodal force's nodes count, a body force's do not (any body force had left
    no element examined: review). Every other element with no PD vertex is examined."""
    model = small_plate(COMM, "quad")
    nodes, reach = model.nodes, 2 * model.horizon * (1 + 1e-9)
    x = nodes.x[nodes.cells]  # (cells, 4, 2)
    owned = np.arange(len(x)) < dfx.num_owned(model.domain.mesh, 2)  # each cell once (review)
    no_pd = owned & ~nodes.is_pd[nodes.cells].any(axis=1)

    def away(held: np.ndarray) -> np.ndarray:  # every vertex farther than `reach` from those nodes
        held = np.concatenate(COMM.allgather(held))
        return (np.linalg.norm(x[:, :, None, :] - held[None, None], axis=3) > reach).all(axis=(1, 2))

    edge = nodes.x[: nodes.n_owned][np.abs(nodes.x[: nodes.n_owned, 0] - LENGTH) < 1e-9]
    pin = nodes.x[: nodes.n_owned][np.hypot(*nodes.x[: nodes.n_owned].T) < 1e-9]
    far = away(np.concatenate([edge, pin]))
    for loads in ([], [pdc.BodyForce((0.0, -1e-9))]):
        watch = _watch(model, PMB(S0), loads)
        assert np.array_equal(watch.cells, np.flatnonzero(no_pd & far))
        assert watch.examined == COMM.allreduce(len(watch.cells)) > 0
    top_left = (0.0, 0.04)
    corner = lambda y: (np.abs(y[0] - top_left[0]) < 1e-9) & (np.abs(y[1] - top_left[1]) < 1e-9)  # noqa: E731
    force = pdc.NodalForce(corner, (0.0, 1.0))
    near_force = ~away(np.array([top_left]) if COMM.rank == 0 else np.zeros((0, 2)))
    watch = _watch(model, PMB(S0), [force])
    assert np.array_equal(watch.cells, np.flatnonzero(no_pd & far & ~near_force))
    # per node, not per condition (review): a clamp written as ux = 0 and uy = 0 is a clamp, not two
    # rollers; three point supports on a line are not a roller line
    mine = nodes.x[: nodes.n_owned]
    left = mine[np.abs(mine[:, 0]) < 1e-9]
    pulled = [pdc.Dirichlet("right", ux=S0 * LENGTH)]
    clamp = [pdc.Dirichlet("left", ux=0.0), pdc.Dirichlet("left", uy=0.0), *pulled]
    assert np.array_equal(
        _watch(model, PMB(S0), bcs=clamp).cells, np.flatnonzero(no_pd & away(np.concatenate([edge, left])))
    )
    points = [(0.0, 0.0), (0.03, 0.0), (0.06, 0.0)]
    three = [pdc.Dirichlet(_at(*points), uy=0.0), pdc.Dirichlet(_at(points[0]), ux=0.0), *pulled]
    held = mine[_at(*points)(mine.T)]
    assert np.array_equal(
        _watch(model, PMB(S0), bcs=three).cells, np.flatnonzero(no_pd & away(np.concatenate([edge, held])))
    )


@pytest.mark.parametrize("strain, warns", [(0.99 * S0, False), (1.02 * S0, True)])
def test_a_brittle_law_warns_once_an_element_is_strained_past_s0(strain, warns):
    model = small_plate(COMM, "quad")
    note = _watch(model, PMB(S0)).note(_uniaxial(model, strain))
    assert (note is not None) == warns
    if warns:
        assert "the largest principal strain is 1.02 s0 in the element at (" in note
        assert "past the stretch at which bonds break" in note
        assert note == COMM.bcast(note)


@pytest.mark.parametrize("ratio", [1.4, 1.6])
def test_a_softening_law_warns_once_bonds_would_have_lost_half_their_strength(ratio):
    """Bilinear with k_r = 3: damage (r - 1) / r * 3 / 2, 0.43 at r = 1.4 and 0.56 at 1.6."""
    model = small_plate(COMM, "quad")
    law = Bilinear(S0, 3.0)
    damage = float(law.damage(np.array([ratio * S0]))[0])
    note = _watch(model, law).note(_uniaxial(model, ratio * S0))
    assert (note is not None) == (damage >= CONTINUUM_DAMAGE)
    if note:
        assert f"{ratio:.3g} s0" in note and f"would have lost {100 * damage:.0f} % of their strength" in note


def test_a_law_without_a_critical_stretch_is_not_watched():
    class Own:  # a softening law of one's own without s0 or damage(): nothing to compare with
        name, smooth, brittle = "own", False, False

    model = small_plate(COMM, "quad")
    assert _watch(model, PMB(S0)).examined > 0
    assert _watch(model, Own()).examined == 0


def test_a_run_records_where_the_continuum_passed_s0_and_the_peak_before_it(tmp_path):
    """Through DamageProblem.commit and run_steps: the warning once, the load factor of the first
    step past s0 (a rejected try's does not stay), the summary's displacement, and the peak of
    the steps before it; the checkpoint keeps it."""
    model = small_plate(COMM, "quad")
    problem = DamageProblem(model, PMB(S0), _bcs(S0 / 1.05))  # 0.95 s0 at load factor 1, 1.05 at 1.1
    out = shared_dir(COMM, tmp_path)
    control = StepControl(steps=11, max_load=1.1, growth=1.0)  # past s0 at the last step
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run = run_steps(problem, control, out, reaction="right", component=0, quiet=True, fields_every=12)
    texts = [str(w.message) for w in caught if issubclass(w.category, PdcoupleWarning)]
    strained = [t for t in texts if t.startswith("the continuum is strained past the critical stretch")]
    assert len(strained) == int(COMM.rank == 0), texts
    assert problem.continuum_load == pytest.approx(1.1)
    summary = interface_summary(run)
    assert summary["continuum_past_critical_at_displacement"] == pytest.approx(1.1)
    force, at = summary["peak_before_interface"]
    assert at == pytest.approx(1.0) and force == pytest.approx(run.curve.records[10].reaction)
    assert problem.state_dict()["continuum_load"] == pytest.approx(1.1)
    snap = problem.snapshot()
    problem.continuum_load = None
    problem.restore(snap)
    assert problem.continuum_load == pytest.approx(1.1)
    problem.destroy()
