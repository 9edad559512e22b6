"""Mesh file to solution: the linear coupled solve that the size and speed cases time.

The loading is the force-controlled plate of the patch tests (issue 2, case 3;
taken from ``demos/patch_tests.py``): traction 100 MPa on the right edge, left
edge u = 0, node (0, 0) v = 0, on any rectangle from ``meshes/rectangle.py``
with a corner at the origin. Its exact solution is linear, so every run also
checks the answer (``max_rel_error``, 1e-9 for fem/coupled).
"""

from __future__ import annotations

import time

import numpy as np
from harness import Probe, load_demo
from mpi4py import MPI

import pdcouple as pdc
from pdcouple import assembly, linear
from pdcouple import model as model_module

PT = load_demo("patch_tests")

STAGES = ("read", "model", "operator", "problem", "solve")
# Solvers: MUMPS LU and GMRES + algebraic multigrid (pdcouple.linear.SOLVERS; GAMG uses the
# rigid-body near-nullspace that LinearProblem attaches). LinearProblem's default, "auto", takes
# MUMPS below pdcouple.linear.ITERATIVE_FROM dofs and GAMG from there (the million-dof plate).
SOLVERS = {"mumps": "lu", "gamg": "iterative"}


def probes() -> tuple:
    """The functions whose time is reported inside the stages."""
    return (
        (model_module, "build_family", "family search"),
        (assembly.CoupledOperator, "_pattern", "pattern"),
        (assembly.CoupledOperator, "_assemble_continuum", "continuum assembly"),
        (assembly.CoupledOperator, "_setup_bonds", "bond set-up"),
        (linear.LinearProblem, "__init__", "problem"),
    )


def solve(comm, msh: str, model: str = "coupled", solver: str = "mumps") -> tuple[dict, pdc.LinearProblem]:
    """Read `msh`, build the `model` ("fem" | "coupled" | "pd"), solve the plate loading with `solver`.

    Returns the stage times (max over ranks), counts and the check, and the
    problem (the caller destroys it).
    """
    case = PT.Case("plate", model, "grid-Q4")
    loading = PT.make_loading(case)
    probe = Probe()
    t = {}
    with probe.watch(*probes()):
        comm.barrier()
        t0 = time.perf_counter()
        domain = pdc.read_mesh(msh, comm)
        t1 = time.perf_counter()
        m = PT.make_model(domain, case)
        t2 = time.perf_counter()
        problem = pdc.LinearProblem(m, loading.bcs, loading.loads, solver=SOLVERS[solver])
        t3 = time.perf_counter()
        u = problem.solve()
        t4 = time.perf_counter()
    t = {"read": t1 - t0, "model": t2 - t1, "problem": t3 - t2, "solve": t4 - t3, "total": t4 - t0}
    t.update(probe.times)
    t["operator"] = t.pop("pattern", 0) + t.pop("continuum assembly", 0) + t.pop("bond set-up", 0)
    t = {k: comm.allreduce(v, op=MPI.MAX) for k, v in t.items()}
    n = m.nodes.n_owned
    x, U = m.nodes.x[:n], u.x.array.reshape(-1, 2)[:n]
    out = {
        "times": t,
        "iterations": problem.ksp.getIterationNumber(),
        **m.summary(),
        "max_rel_error": PT.max_rel_error(U, loading.exact(x.T).T, comm),
    }
    return out, problem


def stage_times(comm, msh: str, model: str, repeat: int) -> dict:
    """Best of `repeat` runs of :func:`solve` after a warm-up (worker task)."""
    first, p = solve(comm, msh, model)
    p.destroy()
    runs = []
    for _ in range(repeat):
        r, p = solve(comm, msh, model)
        p.destroy()
        runs.append(r)
    best = min(runs, key=lambda r: r["times"]["total"])
    best["all_totals"] = [r["times"]["total"] for r in runs]
    best["first_run"] = first["times"]
    return best


def pipeline_once(comm, msh: str, model: str = "coupled", solver: str = "mumps") -> dict:
    """One fresh-process run (worker task): its stage times and the process's peak memory."""
    r, p = solve(comm, msh, model, solver)
    p.destroy()
    return r


def square_plate(nodes_per_side: int, pd_side: int, dx: float = 1e-4) -> dict:
    """Parameters of a square grid plate with a centred PD square of pd_side x pd_side nodes."""
    L = (nodes_per_side - 1) * dx
    params = {"length": L, "height": L, "dx": dx, "cell": "quad"}
    if pd_side:
        lo = (nodes_per_side - pd_side) // 2
        params["pd_box"] = (lo * dx, lo * dx, (lo + pd_side - 1) * dx, (lo + pd_side - 1) * dx)
    return params


def best(values) -> float:
    return float(np.min(values))
