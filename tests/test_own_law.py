"""A bond law of one's own: what DamageProblem asks of it (pdcouple.laws.BondLaw), and no more.

The library must treat a law by its members (``brittle``, ``smooth``, ...), never by its type or
name: a law that computes what PMB or Bilinear computes gives their curve (to the last bit on one
rank).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from _support import expect_error
from mpi4py import MPI

import pdcouple as pdc
from pdcouple.laws import PMB, Bilinear, BondLaw
from pdcouple.stepping import LoadStepper, StepControl

COMM = MPI.COMM_WORLD
L, H, DX, U = 2.4e-4, 1.6e-4, 1e-5, 0.4e-6


def _build():
    """A coupled plate with an edge crack at mid-height, its top pulled up and its bottom down."""
    domain = pdc.mesh_from_script(
        "meshes/rectangle.py", COMM, length=L, height=H, dx=DX, pd_box=(0.0, 4e-5, 2.1e-4, 1.2e-4)
    )
    model = pdc.CoupledModel(domain, pdc.Material(E=72e9, nu=1 / 3), pd_zone="PD", thickness=1.0)
    bcs = [pdc.Dirichlet("top", uy=U, name="top"), pdc.Dirichlet("bottom", ux=0.0, uy=0.0, name="bottom")]
    crack = [(0.0, 0.5 * H + 0.5 * DX), (0.3 * L, 0.5 * H + 0.5 * DX)]
    return model, bcs, crack


def _curve(law_of, steps=16):
    """(reactions, broken bonds) per step of the plate under the law `law_of(model)` gives."""
    model, bcs, crack = _build()
    with pdc.DamageProblem(model, law_of(model), bcs, cracks=[crack]) as problem, warnings.catch_warnings():
        # the crack runs into the continuum near the right edge (warned): the curves compare all the same
        warnings.simplefilter("ignore", pdc.PdcoupleWarning)
        curve = LoadStepper(problem, StepControl(steps=steps), reaction="top").run()
        return np.array([r.reaction for r in curve.records]), np.array([r.broken for r in curve.records])


class Delegate:
    """A law of another type and name with exactly the members of pdcouple.laws.BondLaw."""

    def __init__(self, inner, name="mine"):
        self.inner, self.name = inner, name
        self.smooth, self.brittle = inner.smooth, inner.brittle
        if inner.brittle:
            self.excess = inner.excess
        if not inner.smooth:
            self.advance = inner.advance

    def evaluate(self, s, state, rate=1.0):
        return self.inner.evaluate(s, state, rate=rate)

    def commit(self, s, state, min_ratio=1.0):
        return self.inner.commit(s, state, min_ratio)

    def parameters(self):
        return {**self.inner.parameters(), "law": self.name}


def _s0(model):
    return model.critical_stretch(5.0)


def test_a_brittle_law_is_known_by_its_members_not_its_name():
    # PMB(name=...) skipped the break-and-solve rounds of a step (they asked for name "pmb"):
    # +18 % on a fresh user's cantilever, silently
    ref, broken = _curve(lambda m: PMB(_s0(m)))
    assert broken[-1] > 20  # the crack grew
    for law_of in (lambda m: PMB(_s0(m), name="my_pmb"), lambda m: Delegate(PMB(_s0(m)))):
        got, got_broken = _curve(law_of)
        # bit for bit on one rank; MUMPS on several sums in an order that may differ between solves
        assert np.allclose(got, ref, rtol=1e-9, atol=0) and np.array_equal(got_broken, broken)


def test_a_softening_law_of_its_own_type_gives_the_same_curve():
    ref, broken = _curve(lambda m: Bilinear(_s0(m), 3.0), steps=12)
    got, got_broken = _curve(lambda m: Delegate(Bilinear(_s0(m), 3.0)), steps=12)
    assert broken[-1] > 0 and np.array_equal(got_broken, broken)
    assert np.allclose(got, ref, rtol=1e-9, atol=0)


def test_the_protocol_is_what_the_built_in_laws_offer():
    s0 = 1e-3
    for law in (pdc.Elastic(), PMB(s0), Bilinear(s0, 3.0), Delegate(PMB(s0))):
        assert isinstance(law, BondLaw)


class Minimal:
    def evaluate(self, s, state, rate=1.0):
        return s, np.ones_like(s)

    def commit(self, s, state, min_ratio=1.0):
        return np.zeros(len(s), bool)


class SofteningWithoutAdvance(Minimal):
    name, smooth, brittle = "soft", False, False

    def parameters(self):
        return {"law": self.name}


class BrittleWithoutExcess(SofteningWithoutAdvance):
    smooth, brittle = True, True


@pytest.mark.mpi
@pytest.mark.parametrize(
    "law, needles",
    [
        (Minimal(), ("Minimal lacks name, smooth, brittle, parameters", "pdcouple.laws.BondLaw")),
        (SofteningWithoutAdvance(), ("SofteningWithoutAdvance lacks advance",)),
        (BrittleWithoutExcess(), ("BrittleWithoutExcess lacks excess",)),
    ],
)
def test_a_law_that_lacks_a_member_is_refused_by_name_on_every_rank(law, needles):
    model, bcs, _ = _build()
    expect_error(pdc.MaterialError, lambda: pdc.DamageProblem(model, law, bcs), *needles)


class PhiOnly(SofteningWithoutAdvance):
    smooth = True

    def evaluate(self, s, state, rate=1.0):
        return s


class NoRate(PhiOnly):
    def evaluate(self, s, state):
        return s, np.ones_like(s)


class FailsOnTheLastRank(PhiOnly):
    """Raises on one rank alone (a law sized to the wrong bond count there): mpirun hung (review)."""

    def evaluate(self, s, state, rate=1.0):
        if MPI.COMM_WORLD.rank == MPI.COMM_WORLD.size - 1:
            raise ValueError("the last rank's bonds")
        return s, np.ones_like(s)


class CommitsNothing(PhiOnly):
    def evaluate(self, s, state, rate=1.0):
        return s, np.ones_like(s)

    def commit(self, s, state, min_ratio=1.0):
        state.smax[:] = np.maximum(state.smax, s)  # returns None


@pytest.mark.mpi
@pytest.mark.parametrize(
    "law, kind, needles",
    [
        (PhiOnly(), pdc.MaterialError, ("PhiOnly: evaluate(s, state, rate=1.0) must return (phi, dphi)",)),
        (
            NoRate(),
            pdc.MaterialError,
            ("NoRate: evaluate(s, state, rate=1.0) failed", "keyword argument 'rate'"),
        ),
        (FailsOnTheLastRank(), pdc.MaterialError, ("failed: ValueError", "the last rank's bonds")),
    ],
)
def test_a_law_whose_evaluate_returns_another_thing_is_refused_at_its_first_evaluation(law, kind, needles):
    """A law returning phi alone failed inside the solve as 'too many values to unpack' (fresh user);
    checked on the real bonds (a test call on made-up ones refused laws with per-bond parameters)."""
    model, bcs, _ = _build()
    with pdc.DamageProblem(model, law, bcs) as problem:
        expect_error(kind, lambda: problem.solve(0.5), *needles)


class PerBond(CommitsNothing):
    """A law with a parameter per bond (a heterogeneous material), sized to the problem's bonds."""

    def __init__(self, n):
        self.scale = np.linspace(0.5, 1.5, n)

    def evaluate(self, s, state, rate=1.0):
        return self.scale * s, self.scale.copy()

    def commit(self, s, state, min_ratio=1.0):
        return np.zeros(len(s), bool)


@pytest.mark.mpi
def test_a_law_with_a_parameter_per_bond_runs():
    """The review: a first version tried evaluate on three made-up bonds and refused this law."""
    model, bcs, _ = _build()
    n = model.family.n_bonds if model.family is not None else 0
    with pdc.DamageProblem(model, PerBond(n), bcs) as problem:
        assert problem.solve(0.5).converged


@pytest.mark.mpi
def test_a_commit_that_returns_no_breaks_is_refused_by_name():
    """A commit returning None was taken as 'every bond broke' in curve.csv's new_broken (fresh user)."""
    model, bcs, _ = _build()
    with pdc.DamageProblem(model, CommitsNothing(), bcs) as problem:
        assert problem.solve(0.5).converged
        needles = ("CommitsNothing: commit must return", "it returned None")
        expect_error(pdc.MaterialError, problem.commit, *needles)
