"""W at the bond ends only: a damage run with a small PD zone in a large mesh, both ways.

The low-rank solver (``pdcouple.solvers.LowRankLU``) keeps W = A0^{-1} U, up to
``max_rank`` (400) dense columns. On all nodes that is 400 x dofs values; its
products with the bond stretches read W only at the bond ends, so with
``rows="bond-ends"`` (what ``rows="auto"`` picks for a small zone in a large
mesh) W is stored there only and W z is applied as one more triangular solve.

The run: a square Q4 plate of 401 x 401 nodes (dx = 0.1 mm, 321,602 dofs), a
centred PD square of 133 x 133 nodes, a horizontal crack of 40 dx through its
middle, the bottom edge fixed, the top edge pulled up by U in 8 steps; PMB
bonds. Each way in a fresh process on one rank: wall time of the load
stepping, peak memory, the final displacement (the two must agree). One run
each (about 3 minutes each).
"""

from __future__ import annotations

import time

import numpy as np
from harness import Figure, case, rectangle_msh
from mpi4py import MPI
from pipeline import square_plate

import pdcouple as pdc
from pdcouple import solvers
from pdcouple.laws import PMB
from pdcouple.nonlinear import DamageProblem
from pdcouple.stepping import LoadStepper, StepControl

NAME = "lowrank rows"
SIDE, PD_SIDE, DX = 401, 133, 1e-4
E, S0, STRAIN = 72e9, 1e-3, 0.4e-3  # remote strain at the last step: 0.4 s0


def damage_run(comm, msh: str, rows: str, steps: int = 8) -> dict:
    """Worker task: the cracked plate with W on all nodes or at the bond ends."""
    solvers.ROWS_BUDGET = 0 if rows == "bond-ends" else float("inf")
    domain = pdc.read_mesh(msh, comm)
    model = pdc.CoupledModel(domain, pdc.Material(E, 1 / 3), pd_zone="PD")
    L = (SIDE - 1) * DX
    yc = (SIDE // 2 + 0.5) * DX
    crack = [(0.5 * L - 20 * DX, yc), (0.5 * L + 20 * DX, yc)]
    bcs = [pdc.Dirichlet("bottom", ux=0.0, uy=0.0), pdc.Dirichlet("top", uy=STRAIN * L, name="pull")]
    problem = DamageProblem(model, PMB(S0), bcs, cracks=[crack])
    stepper = LoadStepper(problem, StepControl(steps=steps), reaction="pull")
    comm.barrier()
    t0 = time.perf_counter()
    stepper.run()
    wall = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
    u = pdc._dolfinx.function_vector(problem.u)
    lr = problem._lowrank
    out = {
        "wall_s": wall,
        "norm": u.norm(),
        "u_sample": u.getArray()[::997].tolist() if comm.size == 1 else None,
        "broken": problem.broken,
        "newton": stepper.newton_total,
        "factorisations": lr.factorisations,
        "w_rows": comm.allreduce(lr._n_rows),
        "n_ext": comm.allreduce(model.family.n_ext),
        "n_pd": model.n_pd,
        "dofs": u.getSize(),
    }
    problem.destroy()
    return out


@case(NAME, quick=False)
def lowrank_rows(ctx) -> list[Figure]:
    """Damage run, small PD zone in a large mesh: W on all nodes against W at the bond ends."""
    msh = str(rectangle_msh(f"growth_{SIDE}_{PD_SIDE}", **square_plate(SIDE, PD_SIDE)))
    runs = {"all": [], "bond-ends": []}
    for _ in range(1):  # one run each: about 3 minutes a run, dominated by 17 factorisations
        for rows in runs:
            runs[rows].append(ctx.worker("lowrank_rows:damage_run", msh=msh, rows=rows))
    best = {k: min(v, key=lambda r: r["wall_s"]) for k, v in runs.items()}
    a, b = best["all"], best["bond-ends"]
    diff = float(np.abs(np.subtract(a["u_sample"], b["u_sample"])).max() / np.abs(a["u_sample"]).max())
    f = lambda *x, **k: Figure(NAME, *x, **k)  # noqa: E731
    note = (
        f"{a['dofs']} dofs, {a['n_pd']} PD nodes; {a['broken']} bonds broken, {a['newton']} Newton, "
        f"{a['factorisations']} LU"
    )
    out = []
    for rows, r in best.items():
        walls = ", ".join(f"{x['wall_s']:.1f}" for x in runs[rows])
        out += [
            f(f"{rows}: wall time (load stepping, 1 rank)", r["wall_s"], "s", note=f"all runs {walls} s"),
            f(f"{rows}: peak memory", r["rss_mb"], "MB", note=f"W rows {r['w_rows']} of {r['n_ext']} nodes"),
        ]
    out += [
        f("peak memory bond-ends / all", b["rss_mb"] / a["rss_mb"], "", note=note),
        f("wall time bond-ends / all", b["wall_s"] / a["wall_s"], ""),
        f(
            "solutions differ (max relative, sampled; inf if other bonds broke)",
            diff if a["broken"] == b["broken"] else float("inf"),
            "",
            "<= 1e-10",
            note=f"broken bonds {a['broken']} / {b['broken']}",
        ),
    ]
    return out
