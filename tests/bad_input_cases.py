"""Bad-input cases run as a script under mpirun (by test_bad_input.py).

``mpirun -n 2 python tests/bad_input_cases.py CASE`` must exit non-zero with
the error on stderr, on every rank, instead of hanging in a collective call.
"""

from __future__ import annotations

import sys
from pathlib import Path

from mpi4py import MPI

import pdcouple as pdc

HERE = Path(__file__).parent
COMM = MPI.COMM_WORLD


def _rectangle() -> pdc.Domain:
    return pdc.mesh_from_script(
        HERE.parent / "meshes" / "rectangle.py",
        COMM,
        length=0.02,
        height=0.012,
        dx=1e-3,
        pd_box=(0.007, 0.004, 0.013, 0.008),
    )


def missing_pd_group():
    pdc.CoupledModel(_rectangle(), pdc.Material(2e11, 1 / 3), pd_zone="crack")


def incomplete_family():
    domain = pdc.mesh_from_script(HERE / "bad_meshes.py", COMM, kind="coarse_band")
    pdc.CoupledModel(domain, pdc.Material(2e11, 1 / 3), check_poisson=False)


def young_modulus():
    domain = _rectangle()
    pdc.CoupledModel(domain, pdc.Material(E=0.0, nu=1 / 3))


def no_groups():
    pdc.mesh_from_script(HERE / "bad_meshes.py", COMM, kind="no_groups")


def rigid_free():
    model = pdc.CoupledModel(_rectangle(), pdc.Material(2e11, 1 / 3))
    pdc.LinearProblem(model, [pdc.Dirichlet("left", ux=0.0)]).solve()


def crack_leaves_pd_zone():
    from pdcouple.laws import PMB
    from pdcouple.nonlinear import DamageProblem

    model = pdc.CoupledModel(_rectangle(), pdc.Material(2e11, 1 / 3))
    bcs = [pdc.Dirichlet("left", ux=0.0, uy=0.0), pdc.Dirichlet("right", ux=1e-5)]
    DamageProblem(model, PMB(1e-3), bcs, cracks=[[(0.008, 0.0065), (0.016, 0.0065)]])


def error_on_one_rank():
    """Not a pdcouple check: an unexpected error on the last rank while the others wait."""
    if COMM.rank == COMM.size - 1:
        raise RuntimeError(f"unexpected failure on rank {COMM.rank} alone")
    COMM.barrier()


def error_in_a_with_block_on_one_rank():
    """As error_on_one_rank, inside ``with LinearProblem(...)``: its exit destroyed the problem's
    PETSc objects (collective) on the failing rank alone, and the job hung instead of aborting."""
    model = pdc.CoupledModel(_rectangle(), pdc.Material(2e11, 1 / 3))
    with pdc.LinearProblem(model, [pdc.Dirichlet("left", ux=0.0, uy=0.0)]) as problem:
        problem.solve()
        error_on_one_rank()


def input_error_on_one_rank():
    """A pdcouple error on rank 0 alone while the others enter their first mpi4py collective
    (which duplicates the communicator with a non-blocking allreduce): run_program's barrier on
    the program's communicator matched it, and the job hung for good."""
    if COMM.rank == 0:
        raise pdc.PdcoupleError("bad input on rank 0 alone")
    COMM.allreduce(1)


def interrupt_on_one_rank():
    """Ctrl-C (a KeyboardInterrupt) on the last rank alone, at the fourth load step of a run: its
    clean-up closed the fields file (collective) while the others solved, and the job hung."""
    import tempfile

    from pdcouple.laws import PMB
    from pdcouple.nonlinear import DamageProblem
    from pdcouple.runner import run_steps
    from pdcouple.stepping import StepControl

    model = pdc.CoupledModel(_rectangle(), pdc.Material(2e11, 1 / 3))
    bcs = [pdc.Dirichlet("left", ux=0.0, uy=0.0), pdc.Dirichlet("right", ux=1e-5, uy=0.0)]
    problem = DamageProblem(model, PMB(1.0), bcs)
    solve = problem.solve

    def interrupted(load, *args, **kwargs):
        if COMM.rank == COMM.size - 1 and load > 3.5 / 6:
            raise KeyboardInterrupt
        return solve(load, *args, **kwargs)

    problem.solve = interrupted
    out = COMM.bcast(tempfile.mkdtemp(prefix="pdcouple_interrupt_") if COMM.rank == 0 else None)
    run_steps(problem, StepControl(steps=6), out, reaction="right", component=0, quiet=True)


CASES = {
    f.__name__: f
    for f in (
        missing_pd_group,
        incomplete_family,
        young_modulus,
        no_groups,
        rigid_free,
        crack_leaves_pd_zone,
        error_on_one_rank,
        error_in_a_with_block_on_one_rank,
        input_error_on_one_rank,
        interrupt_on_one_rank,
    )
}


def main() -> None:
    CASES[sys.argv[1]]()
    print(f"rank {COMM.rank}: {sys.argv[1]} raised no error", flush=True)


if __name__ == "__main__":
    pdc.run_program(main, COMM)  # as the demos run: an error on some ranks ends the job
