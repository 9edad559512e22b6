"""About a million dofs with a PD zone of 40,000 nodes: 1 rank time and memory, 1 -> 2 ranks.

Square grid plate of 707 x 707 = 499,849 nodes (999,698 dofs), dx = 0.1 mm,
Q4, a centred PD square of 200 x 200 = 40,000 nodes (1.76 M bonds), the
force-controlled plate loading (exact answer checked). Each run is a fresh
process: mesh read (``.msh`` written beforehand) to solution, with its stages,
and the process's peak resident memory (sum over ranks). 1- and 2-rank runs
alternate; best of N each. Two linear solvers: GMRES + GAMG (algebraic
multigrid on the rigid-body near-nullspace that LinearProblem attaches),
``LinearProblem``'s default at this size (``solver="auto"`` from
``pdcouple.linear.ITERATIVE_FROM`` dofs), and MUMPS LU (``solver="lu"``, the
default below that size).
"""

from __future__ import annotations

from harness import Figure, case, rectangle_msh
from pipeline import SOLVERS, STAGES, square_plate

from pdcouple.linear import ITERATIVE_FROM

NAME = "1M dofs"
SIDE, PD_SIDE = 707, 200


def _stages(t: dict) -> str:
    return ", ".join(f"{s} {t[s]:.1f}" for s in STAGES)


def _totals(runs: list[dict]) -> str:
    return ", ".join(f"{r['times']['total']:.1f}" for r in runs)


@case(NAME, quick=False)
def large(ctx) -> list[Figure]:
    """Plate of ~1 M dofs, PD zone 40,000 nodes: 1 rank time and memory, speed-up on 2 ranks."""
    msh = str(rectangle_msh("large", **square_plate(SIDE, PD_SIDE)))
    out = []
    for solver in SOLVERS:
        runs = {1: [], 2: []}
        for _ in range(ctx.repeat):
            for ranks in runs:
                runs[ranks].append(
                    ctx.worker("pipeline:pipeline_once", ranks=ranks, msh=msh, model="coupled", solver=solver)
                )
        out += _figures(solver, runs)
    return out


def _figures(solver: str, runs: dict) -> list[Figure]:
    best = {k: min(v, key=lambda r: r["times"]["total"]) for k, v in runs.items()}
    b1, b2 = best[1], best[2]
    t1, t2 = b1["times"], b2["times"]
    # which solver LinearProblem(solver="auto") takes for this plate
    default = SOLVERS[solver] == ("iterative" if 2 * b1["n_nodes"] >= ITERATIVE_FROM else "lu")
    label = f"{solver} (the default here)" if default else solver
    f = lambda figure, *a, **k: Figure(NAME, f"{label}: {figure}", *a, **k)  # noqa: E731
    its = f"; {b1['iterations']} iterations" if solver != "mumps" else ""
    out = [
        f(
            "mesh read to solution, 1 rank",
            t1["total"],
            "s",
            "<= 60",
            note=f"{b1['n_nodes']} nodes, {b1['n_pd_nodes']} PD, {b1['n_bonds']} bonds; "
            f"stages (s): {_stages(t1)}; max_rel_error {b1['max_rel_error']:.1e}{its}; "
            f"all runs {_totals(runs[1])} s",
        ),
    ]
    out += [f(f"  {s}, 1 rank", t1[s], "s") for s in STAGES]
    out += [
        f("peak memory, 1 rank", b1["rss_mb"] / 1024, "GB", "<= 8", note="ru_maxrss of the process"),
        f(
            "mesh read to solution, 2 ranks",
            t2["total"],
            "s",
            note=f"stages (s): {_stages(t2)}; max_rel_error {b2['max_rel_error']:.1e}; "
            f"all runs {_totals(runs[2])} s",
        ),
        f("peak memory, 2 ranks (sum)", b2["rss_mb"] / 1024, "GB"),
        f(
            "speed-up 1 -> 2 ranks",
            t1["total"] / t2["total"],
            "",
            ">= 1.5",
            note=f"solve stage alone {t1['solve'] / t2['solve']:.2f}; read {t1['read'] / t2['read']:.2f} "
            "(gmsh reads the file on rank 0)",
        ),
    ]
    return out
