"""Overall equilibrium of the FEM-PD coupling in a non-uniform field.

Ongaro, Seleson, Galvanetto, Ni and Zaccariotto (CMAME 381, 2021) showed that
the coupling used here passes every patch test and yet loses overall
equilibrium under non-linear displacement fields: the internal forces of the
whole model no longer sum to zero, so the reactions do not balance the loads.
This demo measures that out-of-balance force.

Model: the cantilever of the patch tests' bending case, 0.4 x 0.1 m, thickness
1 m, plane stress, E = 200 GPa, nu = 1/3, left edge clamped, the tip edge
moved by v = 0.1 mm; PD zone [0.15, 0.25] x [0.025, 0.075] m, where the
bending stress varies linearly through the depth and the shear is uniform. For
every grid spacing dx and horizon factor m it solves the linear coupled model
and reports

* the tip force against the pure FEM one on the same mesh;
* the out-of-balance force |sum of internal forces| = |clamp + tip reactions|,
  relative to the tip reaction (a conservative model gives round-off).

The discrete PD stiffness (a sum over a few grid points of the horizon)
differs from the continuum one by a few percent at m = 3, and it is that
mismatch, seen through the non-uniform stress at the interface, that leaves
the model out of balance: it does not shrink with dx at fixed m, and shrinks
as m grows. A pure PD and a pure FEM model balance to round-off. With
``moment_correction=True`` (bond factors that give a full family exactly the
continuum fourth moment, see :func:`pdcouple.family.moment_correction`) the
ghost force of a quadratic field vanishes and the balance is restored to a
small fraction of a percent.

Run::

    mpirun -n 2 .venv/bin/python demos/equilibrium.py --out results/equilibrium

Writes ``summary.json``, ``equilibrium.csv`` and ``equilibrium.png``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from mpi4py import MPI

import pdcouple as pdc
from pdcouple.io import write_csv, write_json
from pdcouple.plot import plot_curves
from pdcouple.runner import positive

ROOT = Path(__file__).resolve().parents[1]
LENGTH, HEIGHT, E, NU, V_TIP = 0.4, 0.1, 200e9, 1.0 / 3.0, 1e-4
PD_BOX = (0.15, 0.025, 0.25, 0.075)


def solve(dx: float, m: float, model: str, comm, correct: bool = False) -> dict:
    domain = pdc.mesh_from_script(
        ROOT / "meshes" / "rectangle.py", comm, length=LENGTH, height=HEIGHT, dx=dx, pd_box=PD_BOX
    )
    zone = {"fem": None, "coupled": "PD", "pd": "all"}[model]
    cm = pdc.CoupledModel(
        domain, pdc.Material(E, NU), pd_zone=zone, horizon_factor=m, moment_correction=correct
    )
    bcs = [pdc.Dirichlet("left", ux=0.0, uy=0.0, name="clamp"), pdc.Dirichlet("right", uy=V_TIP, name="tip")]
    problem = pdc.LinearProblem(cm, bcs)
    problem.solve()
    balance = problem.out_of_balance()
    tip = balance["reactions"]["tip"][1]
    clamp = balance["reactions"]["clamp"][1]
    info = cm.summary()
    problem.destroy()
    return {
        "dx": dx,
        "m": m,
        "model": model + ("+corrected" if correct else ""),
        "tip_force": tip,
        "clamp_force": clamp,
        "out_of_balance": float(np.linalg.norm(balance["force"])),
        "relative": abs(tip + clamp) / abs(tip),
        "n_nodes": info["n_nodes"],
        "n_pd_nodes": info["n_pd_nodes"],
        "n_bonds": info["n_bonds"],
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dx", type=positive, nargs="+", default=[5e-3, 2.5e-3, 1.25e-3])
    p.add_argument("--m", type=float, nargs="+", default=[2.0, 3.0, 4.0, 5.0])
    p.add_argument("--out", default="results/equilibrium")
    args = p.parse_args(argv)
    if len(set(args.m)) < len(args.m):  # a repeated m was run twice and counted twice in the norm
        p.error(f"--m {' '.join(f'{m:g}' for m in args.m)}: give each horizon factor once")
    comm = MPI.COMM_WORLD
    out = Path(args.out)
    rows = []
    for dx in args.dx:
        fem = solve(dx, 3.0, "fem", comm)
        rows.append(fem)
        for m in args.m:
            for correct in (False, True):
                r = solve(dx, m, "coupled", comm, correct)
                r["tip_ratio_to_fem"] = r["tip_force"] / fem["tip_force"]
                rows.append(r)
                if comm.rank == 0:
                    print(
                        f"dx {dx:.4g} m {m:g} {r['model']:18s}: tip {r['tip_force']:.6g} N "
                        f"({r['tip_ratio_to_fem']:.4f} of FEM), out of balance {r['relative']:.3e} "
                        "of the tip force",
                        flush=True,
                    )
    rows.append(solve(args.dx[0], 3.0, "pd", comm))
    curves = []
    for name in ("coupled", "coupled+corrected"):
        for dx in args.dx:
            sel = [r for r in rows if r["model"] == name and r["dx"] == dx]
            curves.append(
                {
                    "label": f"{name}, dx = {dx * 1e3:g} mm",
                    "x": [r["m"] for r in sel],
                    "y": [max(r["relative"], 1e-16) for r in sel],
                    "style": "line+markers",
                }
            )
    plot_curves(
        out / "equilibrium.png",
        curves,
        "horizon factor m",
        "|sum of internal forces| / tip force",
        title="overall equilibrium of the coupled cantilever",
        comm=comm,
        csv=False,
        yscale="log",  # the corrected models' 1e-8 lay on zero next to the others' 1e-2
    )
    keys = [
        "model",
        "dx",
        "m",
        "tip_force",
        "tip_ratio_to_fem",
        "clamp_force",
        "relative",
        "n_nodes",
        "n_pd_nodes",
        "n_bonds",
    ]
    write_csv(out / "equilibrium.csv", {k: [r.get(k) for r in rows] for k in keys}, comm)
    write_json(out / "summary.json", {"demo": "equilibrium", "cases": rows, "ranks": comm.size}, comm)
    norm = sum(abs(r["tip_force"]) for r in rows)
    if comm.rank == 0:
        print(
            f"fem and pd balance to {max(r['relative'] for r in rows if r['model'] in ('fem', 'pd')):.1e}; "
            f"sum of |tip forces| = {norm:.12e}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(pdc.run_program(main, MPI.COMM_WORLD))
