"""A problem owns its PETSc objects: ``with`` or ``destroy()`` frees every one of them, a refused
constructor leaves none behind, and a destroyed problem raises instead of crashing the process."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from _support import expect_error, run
from bad_input_cases import _rectangle
from mpi4py import MPI

import pdcouple as pdc
from pdcouple.laws import PMB
from pdcouple.nonlinear import DamageProblem

pytestmark = pytest.mark.mpi

COMM = MPI.COMM_WORLD
HERE = Path(__file__).parent
BCS = [
    pdc.Dirichlet("left", ux=0.0, uy=0.0, name="clamp"),
    pdc.Dirichlet("right", ux=1e-6, name="pull"),
]


@pytest.fixture(scope="module")
def model():
    return pdc.CoupledModel(_rectangle(), pdc.Material(E=2e11, nu=1 / 3))  # the bad-input cases' plate


def test_linear_problem_in_a_with_block(model):
    with pdc.LinearProblem(model, BCS) as problem:
        u = problem.solve()
        norm = u.vector.norm()
    assert norm > 0
    assert np.all(np.isfinite(u.x.array))  # the values stay readable
    problem.destroy()  # again: nothing
    for call in (problem.solve, problem.reactions, problem.applied_load, problem.out_of_balance):
        expect_error(pdc.PdcoupleError, call, "LinearProblem", "destroyed")


def test_damage_problem_in_a_with_block(model):
    with DamageProblem(model, PMB(model.critical_stretch(G0=1.0)), BCS) as problem:
        problem.solve(1.0)
    problem.destroy()
    expect_error(pdc.PdcoupleError, lambda: problem.solve(2.0), "DamageProblem.solve", "destroyed")


@pytest.mark.parametrize("make", [pdc.LinearProblem, DamageProblem])
@pytest.mark.parametrize("prefix", ["", "-pdc_", "my prefix_", None])
def test_an_options_prefix_petsc_cannot_take_is_refused(model, make, prefix):
    expect_error(pdc.PdcoupleError, lambda: make(model, bcs=BCS, prefix=prefix), "prefix", repr(prefix))


@pytest.mark.skipif(COMM.size > 1, reason="starts a process of its own")
def test_no_petsc_object_is_left_behind():
    """PETSc's log counts the objects made and destroyed: a solved problem in a `with` block, and
    constructors that refuse their input (after they made their matrix), leave none alive."""
    proc = run([sys.executable, str(HERE / "petsc_objects.py")], timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    cases = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    assert len(cases) == 9
    for case in cases:
        assert case["after"] == case["before"], case


def test_a_dropped_problem_is_named_and_what_was_taken_from_it_stays_usable(model):
    """A loop's problems dropped without destroy() kept every PETSc object, silently (16 cases:
    212 -> 911 MB, fresh user): rank 0 names the leak. Destroyed when collected, they took the
    objects a caller had taken with them (review: ``A, b = LinearProblem(...).system()``, then A's
    next use crashed the process): they are not."""
    import gc
    import warnings

    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        A, b = pdc.LinearProblem(model, BCS).system()
        gc.collect()
        assert A.getSize()[0] == b.getSize() and A.norm() > 0  # not destroyed under the caller
        problem = DamageProblem(model, None, BCS)
        problem.solve(1.0)
        del problem
        gc.collect()
    said = [str(w.message) for w in seen if issubclass(w.category, pdc.PdcoupleWarning)]
    assert len(said) == 2 * int(COMM.rank == 0), said
    assert all("was dropped without destroy(): its PETSc objects" in m for m in said)
    b.destroy()


def test_run_steps_on_a_destroyed_problem_raises(model, tmp_path):
    """It crashed the process (a segfault in the checkpoint's digests, no message: fresh user)."""
    from pdcouple.runner import run_steps
    from pdcouple.stepping import StepControl

    with DamageProblem(model, PMB(model.critical_stretch(G0=1.0)), BCS) as problem:
        pass
    out = Path(COMM.bcast(str(tmp_path), root=0))
    expect_error(
        pdc.PdcoupleError,
        lambda: run_steps(problem, StepControl(steps=2), out, reaction="pull", component=0, quiet=True),
        "run_steps: the problem was destroyed",
    )


def test_run_steps_on_a_finished_problem_says_there_is_nothing_to_run(model, tmp_path):
    """Run again on a problem at its max_load (a notebook cell run twice), it gave one record and
    the state's reaction as the curve's peak (402.86 N for a run's 641.97 N), without a word."""
    from pdcouple.runner import run_steps
    from pdcouple.stepping import StepControl

    out = Path(COMM.bcast(str(tmp_path), root=0))
    with DamageProblem(model, PMB(1.0), BCS) as problem:
        problem.solve(1.0)
        expect_error(
            pdc.PdcoupleError,
            lambda: run_steps(problem, StepControl(steps=2), out, reaction="pull", component=0, quiet=True),
            "the problem is at load factor 1 already, the control's max_load 1: nothing to run",
        )
        run = run_steps(
            problem, StepControl(steps=2, max_load=2.0), out, reaction="pull", component=0, quiet=True
        )
        assert run.ok and run.curve.records[-1].load == 2.0
