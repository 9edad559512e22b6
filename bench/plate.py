"""Force-controlled plate of issue 2 (patch test case 3), coupled Q4, 1 rank.

0.05 x 0.03 m, dx = 0.2 mm (251 x 151 = 37,901 nodes), central PD square
0.01 m (2,601 PD nodes), 100 MPa on the right edge: the definitions of
``demos/patch_tests.py``. The mesh is written to a ``.msh`` file beforehand;
the figure is mesh read to solution in one process after a warm-up run
(form-compilation cache warm, imports done), best of N, with its stages, and
two rates:

* bond injection: ``CoupledOperator.jacobian(tangent)`` (the Jacobian refresh:
  tangents into PETSc's CSR values, diagonal blocks, singularity guard) with
  every bond's tangent changed, so the whole matrix is written, bonds per
  second per core; and the refresh when 0.1 % of the bonds changed (a Newton
  iteration of a softening run writes only those);
* family search + partial volumes: ``build_family`` (template and partial
  volumes, candidate search, completeness check, visibility through the body,
  extended index map), family members (directed bonds) per second.
"""

from __future__ import annotations

import itertools

import numpy as np
from harness import Figure, best_of, case, rectangle_msh
from pipeline import PT, solve

from pdcouple import family as family_module

NAME = "plate"


def plate_msh():
    g = PT.PLATE
    return rectangle_msh(
        "plate", length=g.length, height=g.height, dx=g.dx, pd_box=list(g.pd_box), cell="quad"
    )


def rates(comm, msh: str, repeat: int) -> dict:
    """Worker task: bond injection and family search rates on the plate."""
    r, problem = solve(comm, msh, "coupled")
    model, op = problem.operator.model, problem.operator
    rng = np.random.default_rng(0)
    # two tangents that differ on every bond: each refresh writes the whole matrix
    tangents = itertools.cycle([rng.uniform(0.5, 1.0, op.n_bonds), rng.uniform(0.5, 1.0, op.n_bonds)])
    op.jacobian(next(tangents))
    t_inject, all_inject = best_of(max(10, 3 * repeat), lambda: op.jacobian(next(tangents)))
    # a Newton iteration of a softening run: a few bonds change (0.1 %), only they are written
    tangent = rng.uniform(0.5, 1.0, op.n_bonds)
    op.jacobian(tangent)
    few = max(op.n_bonds // 1000, 1)

    def some():
        tangent[rng.choice(op.n_bonds, few, replace=False)] = rng.uniform(0.5, 1.0, few)
        op.jacobian(tangent)

    t_some, _ = best_of(max(10, 3 * repeat), some)

    def search():
        return family_module.build_family(
            model.nodes, model.grid, model.horizon_factor, model.boundary, model.partial_volume, comm
        )

    search()
    t_family, all_family = best_of(max(5, repeat), search)
    problem.destroy()
    return {
        "n_bonds": r["n_bonds"],
        "inject_s": t_inject,
        "inject_all": all_inject,
        "inject_few": few,
        "inject_some_s": t_some,
        "family_s": t_family,
        "family_all": all_family,
    }


@case(NAME)
def plate(ctx) -> list[Figure]:
    """Force-controlled plate (37,901 nodes, coupled Q4): mesh read to solution, stages, rates."""
    msh = str(plate_msh())
    r = ctx.worker("pipeline:stage_times", msh=msh, model="coupled", repeat=ctx.repeat)
    q = ctx.worker("plate:rates", msh=msh, repeat=ctx.repeat)
    t = r["times"]
    nb = q["n_bonds"]
    f = lambda *a, **k: Figure(NAME, *a, **k)  # noqa: E731
    counts = f"{r['n_nodes']} nodes, {r['n_pd_nodes']} PD, {nb} bonds; max_rel_error {r['max_rel_error']:.1e}"
    return [
        f(
            "mesh read to solution, 1 rank",
            t["total"],
            "s",
            "<= 2",
            note=f"best of {ctx.repeat} after a warm-up; {counts}; first run in the process "
            f"{r['first_run']['total']:.2f} s; imports not included",
        ),
        f("  read .msh (gmsh + distribute)", t["read"], "s"),
        f("  model (labels, grid, family, form)", t["model"], "s"),
        f("    family search + partial volumes", t["family search"], "s"),
        f(
            "  pattern + matrix build (CoupledOperator)",
            t["operator"],
            "s",
            note="sparsity pattern, matrix, continuum assembly, bond slots",
        ),
        f("  solve (Jacobian + MUMPS LU + solve)", t["solve"], "s"),
        f(
            "bond injection (Jacobian refresh)",
            q["inject_s"] * 1e3,
            "ms",
            note=f"CoupledOperator.jacobian(tangent), {nb} bonds, best of {len(q['inject_all'])}",
        ),
        f("bond injection rate per core", nb / q["inject_s"] / 1e6, "M bonds/s", ">= 20"),
        f(
            "Jacobian refresh, 0.1 % of the bonds changed",
            q["inject_some_s"] * 1e3,
            "ms",
            note=f"{q['inject_few']} bonds changed: only they and their nodes' diagonal blocks are written",
        ),
        f(
            "family search + partial volumes rate",
            nb / q["family_s"] / 1e6,
            "M members/s",
            ">= 2",
            note=f"build_family: {q['family_s'] * 1e3:.1f} ms for {nb} members, "
            f"best of {len(q['family_all'])}",
        ),
    ]
