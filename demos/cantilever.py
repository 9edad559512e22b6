"""Pre-cracked cantilever: crack growth with PD only along the crack path.

The test of the thesis' section 4.3 (after Zaccariotto et al. 2018). A plate
of 6.9e-4 x 4.5e-4 m (70 x 46 nodes at dx = 1e-5 m), thickness 1 m, plane
stress, E = 72 GPa, nu = 1/3, fracture energy G0 = 5 J/m^2, PMB bonds with
horizon delta = 3 dx. The right edge is clamped. An initial crack runs on the
line between two node rows at mid-height, from the left edge to x = 2.3e-4 m.
The left-edge nodes of the top two rows move up by U, those of the bottom two
rows down by U, U from 0 to 1.2e-6 m in 60 equal steps (cut automatically when
the solver needs it). The force is the sum of the vertical reactions at the
top loaded nodes.

Models:

* ``coupled``: PD zone = the rectangle [0, 6.5e-4] x [1.5e-4, 3.0e-4] m around
  the crack line (16 node rows, 1056 PD nodes at dx = 1e-5), Q4 elements
  elsewhere; the continuum has nu = 1/3, the PD value, so no band is needed.
* ``pd``: every node PD. Bonds within one horizon of the loaded and clamped
  nodes never break (else they fail next to the imposed displacements).

Other grid spacings keep the node counts of the thesis: at dx = 2e-5 the plate
is 6.8e-4 x 4.4e-4 m (35 x 23 nodes) with the crack line at y = 2.3e-4 m; at
dx = 3e-5 it is 6.9e-4 x 4.5e-4 m (24 x 16 nodes). The thesis reports a peak of
1650 N at 6.5e-7 m for the pure PD grid at all three spacings.

With PMB bonds each load level is held while over-stretched bonds break and
the model is solved again, until no bond exceeds s0; ``--law bilinear``
(with ``--k-r``) uses softening bonds instead, solved by Newton (line search cp:
4.8 s on one rank, where backtracking took 29 s for the same curve; DEVELOPERS.md).

Run::

    mpirun -n 2 .venv/bin/python demos/cantilever.py --model coupled --out results/cantilever

Energy: ``summary.json`` gives the crack's growth (``crack_growth``: how far the farthest broken
bond across the crack line moved, to one grid spacing), the energy dissipated
(``dissipated_energy``, the curve's last ``dissipated``), the law's fracture energy G
(``fracture_energy``: G0, or k_r G0 for the bilinear law) and the ratio to Griffith's,
``dissipated_over_fracture_energy`` = dissipated / (G t growth): see README, "Energy".

Writes ``summary.json``, ``curve.csv`` (displacement, reaction, broken bonds, energies),
``energy.png`` (work, elastic and dissipated energy against U),
``fields.xdmf`` (displacement, damage, node label per step), ``damage.png``,
``curve.png``, ``model.png`` and ``deformed.png``; ``--restart`` resumes a
killed run from its checkpoint.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
from mpi4py import MPI

import pdcouple as pdc
from pdcouple.io import write_json
from pdcouple.laws import PMB, Bilinear
from pdcouple.nonlinear import DamageProblem
from pdcouple.plot import plot_curves, plot_damage, plot_deformed, plot_model
from pdcouple.runner import (
    add_output_arguments,
    check_output,
    computed_arguments,
    interface_marks,
    interface_note,
    interface_summary,
    output_options,
    positive,
    positive_int,
    refuse_inapplicable,
    run_steps,
    wall_note,
)
from pdcouple.stepping import StepControl

ROOT = Path(__file__).resolve().parents[1]
E, NU, G0, THICKNESS = 72e9, 1.0 / 3.0, 5.0, 1.0
U_MAX = 1.2e-6
CRACK_TIP = 2.3e-4
THESIS_PEAK = (6.5e-7, 1650.0)
K_R = 3.0  # bilinear: sc / s0


def geometry(dx: float) -> dict:
    """Plate size, crack line and PD zone on the grid of spacing dx."""
    nx, ny = math.floor(6.9e-4 / dx + 1e-6), math.floor(4.5e-4 / dx + 1e-6)
    length, height = nx * dx, ny * dx
    crack_y = (math.floor(0.5 * ny) + 0.5) * dx
    snap = lambda v: round(v / dx) * dx  # noqa: E731
    pd_box = (0.0, snap(1.5e-4), snap(6.5e-4), snap(3.0e-4))
    return {"length": length, "height": height, "crack_y": crack_y, "pd_box": pd_box, "dx": dx}


def build(args, comm):
    g = geometry(args.dx)
    dx, L, H = g["dx"], g["length"], g["height"]
    coupled = args.model == "coupled"
    domain = pdc.mesh_from_script(
        ROOT / "meshes" / "rectangle.py",
        comm,
        length=L,
        height=H,
        dx=dx,
        pd_box=g["pd_box"] if coupled else None,
    )
    model = pdc.CoupledModel(
        domain,
        pdc.Material(E, NU),
        pd_zone="PD" if coupled else "all",
        thickness=THICKNESS,
        horizon_factor=args.m,
    )
    tol = 1e-3 * dx
    top = lambda x: (np.abs(x[0]) < tol) & (x[1] >= H - dx - tol)  # noqa: E731
    bottom = lambda x: (np.abs(x[0]) < tol) & (x[1] <= dx + tol)  # noqa: E731
    bcs = [
        pdc.Dirichlet("right", ux=0.0, uy=0.0, name="clamp"),
        pdc.Dirichlet(top, uy=U_MAX, name="top"),
        pdc.Dirichlet(bottom, uy=-U_MAX, name="bottom"),
    ]
    s0 = model.critical_stretch(getattr(args, "G0", G0))  # args built by hand (tests) may omit it
    law = PMB(s0) if args.law == "pmb" else Bilinear(s0, args.k_r)
    no_fail = None if coupled else ([top, bottom, "right"], model.horizon)
    crack = [(0.0, g["crack_y"]), (CRACK_TIP, g["crack_y"])]
    options = dict((*kv.split("=", 1), "")[:2] for kv in args.petsc_option)  # snes_monitor = snes_monitor=
    problem = DamageProblem(model, law, bcs, cracks=[crack], no_fail=no_fail, petsc_options=options)
    return g, model, problem, crack


def crack_front(model, problem, crack_y: float) -> float:
    """The farthest midpoint x of a broken bond across the crack line (collective; -inf if none).

    Its growth from the start is the crack's, to one grid spacing; at the start it lies beyond the
    cut's tip already (bonds across the line that the cut crosses), by 0.5 dx at m = 3 and 1 dx at
    m = 4, hence the difference (review)."""
    fam, broken = model.family, problem.state.broken
    xi, xj = fam.x[fam.i], fam.x[fam.j]
    across = broken & ((xi[:, 1] - crack_y) * (xj[:, 1] - crack_y) < 0)
    local = float(np.max(0.5 * (xi[across, 0] + xj[across, 0]), initial=-np.inf))
    return model.comm.allreduce(local, op=MPI.MAX)


def fracture_energy(args, law) -> float:
    """The bond law's energy per unit crack area (J/m^2): G0 for PMB, k_r G0 for the bilinear law."""
    return args.G0 * (law.sc / law.s0 if args.law == "bilinear" else 1.0)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", choices=["coupled", "pd"], default="coupled")
    p.add_argument("--dx", type=positive, default=1e-5, help="grid spacing (m)")
    p.add_argument("--m", type=float, default=3.0, help="horizon factor: delta = m dx")
    p.add_argument("--law", choices=["pmb", "bilinear"], default="pmb")
    p.add_argument("--k-r", type=float, help=f"bilinear: sc / s0 (default {K_R:g})")
    p.add_argument("--G0", type=float, default=G0, help="fracture energy giving s0 (J/m^2)")
    p.add_argument("--steps", type=positive_int, default=60)
    p.add_argument("--sequential", action="store_true", help="PMB: break one bond (pair) per solve")
    add_output_arguments(p, "results/cantilever")
    p.add_argument(
        "--petsc-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="SNES/KSP option under the pdcouple_ prefix, e.g. snes_monitor=",
    )
    args = p.parse_args(argv)
    bilinear = args.law == "bilinear"
    refuse_inapplicable(
        p, args, [("k_r", bilinear, "with --law bilinear"), ("sequential", not bilinear, "with --law pmb")]
    )
    args.k_r = K_R if args.k_r is None else args.k_r  # None: given or not is known (refused with PMB)
    comm = MPI.COMM_WORLD
    fingerprint = {"demo": "cantilever", "args": computed_arguments(args)}
    out = check_output(args.out, comm, restart=args.restart, fingerprint=fingerprint)

    g, model, problem, crack = build(args, comm)
    front = crack_front(model, problem, g["crack_y"])  # before the run (also a resumed one's)
    control = StepControl(steps=args.steps, sequential=args.sequential)
    run = run_steps(
        problem,
        control,
        out,
        reaction="top",
        displacement=lambda lam: lam * U_MAX,
        fingerprint=fingerprint,
        **output_options(args),
    )
    peak, at = run.curve.peak()
    info = model.summary()
    growth = max(crack_front(model, problem, g["crack_y"]) - front, 0.0)
    dissipated, G = run.curve.records[-1].dissipated, fracture_energy(args, problem.law)
    summary = {
        "demo": "cantilever",
        "model": args.model,
        "law": problem.law.parameters(),
        "peak_force": peak,
        "displacement_at_peak": at,
        "n_nodes": info["n_nodes"],
        "n_pd_nodes": info["n_pd_nodes"],
        "n_bonds": info["n_bonds"],
        "bonds_cut_by_initial_crack": problem.n_initially_cut,
        "bonds_broken": problem.broken,
        "crack_growth": growth,
        "dissipated_energy": dissipated,
        "fracture_energy": G,  # the law's: G0 (PMB) or k_r G0 (bilinear)
        # the energy spent per unit of new crack area against it: 1 for Griffith's crack
        "dissipated_over_fracture_energy": dissipated / (G * THICKNESS * growth) if growth > 0 else None,
        "steps": args.steps,  # the nominal load history (load_steps: those taken, cuts included)
        "load_steps": len(run.curve.records) - 1,
        "newton_iterations": run.stepper.newton_total,
        "solves": run.stepper.solves_total,
        "factorisations": problem.factorisations,
        "relaxations": problem.relaxations,
        **interface_summary(run),
        "wall_time_s": run.wall_time,
        "ranks": comm.size,
        "dx": g["dx"],
        "horizon": model.horizon,
        "geometry": g,
        "thesis_peak": {"displacement": THESIS_PEAK[0], "force": THESIS_PEAK[1]},
        "completed": run.ok,
        "failure": run.failure,
        "resumed_from_step": run.resumed_from,
        "wall_time_before_restart_s": run.wall_time_before,
        "files": run.files,
    }
    if not args.no_pictures:
        summary["files"].update(pictures(out, model, problem, run, crack, args))
    write_json(out / "summary.json", summary, comm)
    norm = problem.displacement_norm()
    if comm.rank == 0:
        print(
            f"peak {peak:.6g} N at {at:.6g} m{interface_note(summary)}; "
            f"{summary['bonds_broken']} bonds broken; "
            f"{wall_note(run, 2)}; |u| = {norm:.12e}"
        )
    problem.destroy()
    return 0 if run.ok else 1


def pictures(out, model, problem, run, crack, args) -> dict:
    cols = run.curve.columns()
    curves = [
        {"label": f"{args.model} ({args.law})", "x": cols["displacement"], "y": cols["reaction"]},
        {"label": "thesis peak, pure PD", "x": [THESIS_PEAK[0]], "y": [THESIS_PEAK[1]], "style": "markers"},
    ]
    files = {
        "curve_png": plot_curves(
            out / "curve.png",
            curves,
            "load-point displacement U (m)",
            "reaction at the top loaded nodes (N)",
            title="pre-cracked cantilever",
            marks=interface_marks(run),
            comm=model.comm,
            csv=False,
        ),  # curve.csv is the run's own history
        "damage_png": plot_damage(
            model,
            problem.node_damage(),
            out / "damage.png",
            cracks=[crack],
            title=f"damage at U = {run.curve.records[-1].displacement:.3g} m",
        ),
        "model_png": plot_model(
            model, out / "model.png", node=(crack[1][0], crack[1][1] + 0.5 * model.grid.dx)
        ),
        "deformed_png": plot_deformed(model, problem.u, out / "deformed.png", broken=problem.state.broken),
    }
    if np.all(np.isfinite(cols["work"])):  # not resumed from a checkpoint older than the energies
        files["energy_png"] = energy_picture(out, model, run, cols)
    return {k: str(v) for k, v in files.items()}


def energy_picture(out, model, run, cols):
    curves = [
        {"label": label, "x": cols["displacement"], "y": cols[key], "style": style}
        for label, key, style in (
            ("work of the loaded edges", "work", "line"),
            ("elastic energy", "elastic_energy", "line"),
            ("dissipated", "dissipated", "dashed"),
        )
    ]
    return plot_curves(
        out / "energy.png",
        curves,
        "load-point displacement U (m)",
        "energy (J)",
        title="pre-cracked cantilever: energies",
        marks=interface_marks(run),
        comm=model.comm,
        csv=False,
    )


if __name__ == "__main__":
    sys.exit(pdc.run_program(main, MPI.COMM_WORLD))
