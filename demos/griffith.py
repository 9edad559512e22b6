"""Griffith's crack: a centre crack in a plate under tension, against linear elastic fracture mechanics.

An independent check of crack growth: the stress at which a straight crack runs
in a brittle (PMB) body is known in closed form, with no fitted parameter.

Geometry and loading:

* the plate [0, W] x [0, H] (default 0.2 x 0.4 m), thickness 1 m, E = 72 GPa,
  G0 = 5 J/m^2, plane stress (or ``--plane strain``);
* a straight crack of length 2a at mid-height (default a = 20.5 mm), on the
  line between two node rows, its tips half-way between two node columns
  (``--a`` is rounded to that);
* the top edge moves up by U and the bottom edge down by U, both free to
  contract sideways (the two left corners are held in x, which the uniform
  field allows, so each half stays held once the crack has cut the plate):
  far from the crack the stress is the uniaxial sigma = F / (W h), F the
  reaction of the top edge.

LEFM: the crack grows when the energy release rate G = K_I^2 / E' reaches G0
(E' = E in plane stress, E / (1 - nu^2) in plane strain), with
K_I = sigma sqrt(pi a) sqrt(sec(pi a / W)) (Feddersen's width correction, within
0.3 % of the exact strip solution for 2a / W <= 0.7; a plate twice as large,
below, gives the same ratio to 0.1 %). So the critical stress is

    sigma_c = sqrt(E' G0 / (pi a)) / sqrt(sec(pi a / W)).

With a fixed grip the crack then runs unstably across the PD zone, within one
load step, to the PD-FEM interface (where the elements stay intact and the
load rises again): the computed critical stress is the largest reaction
before that step (the summary's ``critical_stress``; the pure PD model's crack
runs to the plate's edges). ``first_break_stress`` is where the first bond
broke: a few bonds at each tip break at a lower load and the crack grows
stably by a cell or two before it runs.

Models (``--model``):

* ``coupled``: PD zone = the crack and ``--margin`` (10) cells beyond each tip,
  ``--margin-y`` (6) node rows above and below the crack line, on a regular
  grid of spacing dx; a structured band (ceil(m) + 1) dx wide around it; then
  unstructured elements (``--cell``: recombined quads or triangles) growing to
  10 dx. The continuum has the PD Poisson ratio (1/3 in plane stress, 1/4 in
  plane strain) everywhere.
* ``pd``: the whole plate one regular grid of PD nodes (bonds within one
  horizon of the loaded edges never break).

Results (1 rank, plane stress, quads, 160 steps up to 1.6 sigma_c)
-------------------------------------------------------------------
Critical stress / LEFM, and in brackets the stress at which the first bond
broke / LEFM, coupled model:

=====================================  =============  =============  =============
case                                   m = 3          m = 3.5        m = 4 (default)
=====================================  =============  =============  =============
dx = 1 mm, a = 20.5 mm (default)       1.117 (1.040)  1.039 (0.954)  1.039 (0.888)
dx = 0.5 mm, a = 20.25 mm              1.159 (1.043)  1.072 (0.956)  1.071 (0.899)
dx = 1 mm, a = 40.5 mm                 1.151 (1.040)  1.064 (0.954)  1.063 (0.896)
dx = 1 mm, 0.4 x 0.8 m plate           1.119 (1.040)  1.040 (0.951)  1.040 (0.892)
dx = 1 mm, margin 20 / 10 cells        1.116 (1.040)                 1.039 (0.888)
dx = 1 mm, triangles                   1.117 (1.040)  1.039 (0.954)  1.020 (0.888)
dx = 1 mm, plane strain                1.117 (1.040)
=====================================  =============  =============  =============

At m = 5 and 6 (default case) the crack runs at 1.044 and 0.981 of LEFM and
its first bond breaks at 0.792 and 0.714. The load step moves these figures by
up to 2.5 %: at m = 4, 1.039 / 1.042 / 1.044 with 160 / 480 / 960 steps (quads)
and 1.020 / 1.045 with 160 / 480 (triangles: the 1.020 above is the step's,
not the element's); at m = 3, 1.117 / 1.120 with 160 / 480 (an independent
review). So:

* the crack runs within 7 % of Griffith's stress from m = 3.5 on, whatever
  the grid spacing (a / dx from 20 to 40), the plate's size (the width
  correction holds), the PD zone's size or the element type (and the plane:
  plane strain gives plane stress's ratio to 4 digits at m = 3);
* at m = 3 it runs 12-16 % above it, although its first bond breaks within
  4 % of it at every dx: the crack grows by a cell or two, stops, and runs
  only at a higher load, because it must advance a whole cell of the grid at
  a time (lattice trapping, which a larger family smooths out); the check's
  15 % is missed there for the longer cracks;
* with the family the first break comes earlier (a process zone forms ahead
  of the tip), while the run stays at LEFM's stress.

Coupled against pure PD, on a 0.1 x 0.2 m plate with a = 10.5 mm (10.5 cells
from the centre to each tip), m = 4: the coupled model's crack runs at 0.983
of LEFM, the pure PD model's at 0.993 (its own edges have the surface effect
of PD), in 4.4 s against 135 s on one rank (2,283 nodes against 20,301)::

    .venv/bin/python demos/griffith.py --model pd --width 0.1 --height 0.2 --a 0.0105

The comparison length is the cut one, a = (n + 1/2) dx: moving the tips by
-0.01 or +0.49 dx leaves the ratio at 1.039 (only the first break moves). The
discrete crack's elastic compliance is that of a sharp crack about 0.6 dx
longer at each tip (the review's linear solves against a P2 FEM model); at that
length the ratios would be about 1.6 % higher (1.056 at m = 4). The reference
itself holds: the review's FEM compliance gives G within 0.05 % of Tada's
formula, Feddersen's 0.2-0.45 % above it (sigma_c 0.1-0.23 % low), and the
fixed grips of a plate twice as high as wide within 0.07 % of uniform traction.

Part of the m = 3 excess is the discrete family itself: the energy that
breaks the bonds across a straight crack between node rows is 1.028 G0 at
m = 3 on this grid (1.015 at m = 4), which alone gives 1.014 (1.007; README).

Run::

    mpirun -n 2 .venv/bin/python demos/griffith.py --out results/griffith
    .venv/bin/python demos/griffith.py --m 3 --out results/griffith_m3

Writes ``summary.json`` (``critical_stress``, ``lefm_critical_stress``,
``ratio``, ``validation``), ``curve.csv``, ``fields.xdmf``, ``curve.png``
(the remote stress against U with the LEFM value), ``damage.png`` (the PD
zone), ``model.png`` and ``deformed.png``. ``--check`` exits with status 3 if
the critical stress is not within 15 % of LEFM, if the crack did not run
within ``--u-max``, or if it left the crack line.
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
from pdcouple.laws import PMB
from pdcouple.material import pd_poisson_ratio
from pdcouple.nonlinear import DamageProblem
from pdcouple.plot import plot_curves, plot_damage, plot_deformed, plot_model
from pdcouple.runner import (
    add_output_arguments,
    check_output,
    computed_arguments,
    interface_marks,
    interface_summary,
    output_options,
    positive,
    positive_int,
    run_steps,
    wall_note,
)
from pdcouple.stepping import StepControl

ROOT = Path(__file__).resolve().parents[1]
E, G0, THICKNESS = 72e9, 5.0, 1.0
TOLERANCE = 0.15  # --check: critical stress within 15 % of LEFM
CHECK_FAILED = 3


def geometry(args) -> dict:
    """Plate, crack and PD zone on the grid of spacing dx (every coordinate a grid line or half-way)."""
    dx = args.dx
    snap = lambda v: round(v / dx) * dx  # noqa: E731
    W, H = snap(args.width), snap(args.height)
    xc, crack_y = snap(W / 2), snap(H / 2) + 0.5 * dx
    a = (round(args.a / dx - 0.5) + 0.5) * dx  # tips half-way between node columns
    x0, x1 = xc - a, xc + a
    box = (snap(x0 - args.margin * dx), snap(crack_y - args.margin_y * dx))
    box += (snap(x1 + args.margin * dx), snap(crack_y + args.margin_y * dx))
    return {"width": W, "height": H, "a": a, "crack": [(x0, crack_y), (x1, crack_y)], "pd_box": box, "dx": dx}


def lefm_critical_stress(a: float, width: float, plane: str, nu: float) -> float:
    """sigma_c = sqrt(E' G0 / (pi a)) / sqrt(sec(pi a / W)), E' = E or E / (1 - nu^2)."""
    E_ = E if plane == "stress" else E / (1.0 - nu**2)
    return math.sqrt(E_ * G0 / (math.pi * a) * math.cos(math.pi * a / width))


def build(args, comm):
    g = geometry(args)
    dx, coupled = args.dx, args.model == "coupled"
    nu = pd_poisson_ratio(args.plane)
    mesh = {"length": g["width"], "height": g["height"], "dx": dx, "cell": args.cell}
    if coupled:
        band = (math.ceil(args.m) + 1) * dx  # the family search reaches m dx + dx / sqrt(2)
        mesh.update(pd_box=g["pd_box"], band=band, coarse=10 * dx)
    domain = pdc.mesh_from_script(ROOT / "meshes" / "rectangle.py", comm, **mesh)
    model = pdc.CoupledModel(
        domain,
        pdc.Material(E, nu),
        pd_zone="PD" if coupled else "all",
        thickness=THICKNESS,
        plane=args.plane,
        horizon_factor=args.m,
    )
    sigma_c = lefm_critical_stress(g["a"], g["width"], args.plane, nu)
    strain = sigma_c / E if args.plane == "stress" else sigma_c * (1.0 - nu**2) / E
    u_critical = strain * g["height"] / 2  # the grip displacement at LEFM's critical stress
    u_max = args.u_max * u_critical
    H, tol = g["height"], 1e-6 * dx
    corners = lambda x: (np.abs(x[0]) < tol) & ((np.abs(x[1]) < tol) | (np.abs(x[1] - H) < tol))  # noqa: E731
    bcs = [
        pdc.Dirichlet("top", uy=u_max, name="top"),
        pdc.Dirichlet("bottom", uy=-u_max, name="bottom"),
        pdc.Dirichlet(corners, ux=0.0, name="corners"),
    ]
    no_fail = None if coupled else (["top", "bottom"], model.horizon)
    problem = DamageProblem(model, PMB(model.critical_stretch(G0)), bcs, cracks=[g["crack"]], no_fail=no_fail)
    g.update(sigma_c=sigma_c, u_critical=u_critical, u_max=u_max, nu=nu)
    return g, model, problem


def crack_report(model, problem, g) -> dict:
    """Where the bonds that broke in the run (not cut by the initial crack) cross the crack line.

    The offset from the line is taken over the coupled model's PD zone in both models: in the
    pure PD model the crack runs on to the plate's edges, where it may turn."""
    fam, comm = model.family, model.comm
    new = problem.state.broken & ~problem.initial_cut
    mid = 0.5 * (fam.x[fam.i[new]] + fam.x[fam.j[new]])
    (x0, y), (x1, _) = g["crack"]
    lo = comm.allreduce(float(mid[:, 0].min(initial=np.inf)), op=MPI.MIN)
    hi = comm.allreduce(float(mid[:, 0].max(initial=-np.inf)), op=MPI.MAX)
    box = g["pd_box"]
    inside = (mid[:, 0] >= box[0]) & (mid[:, 0] <= box[2])
    off = comm.allreduce(float(np.abs(mid[inside, 1] - y).max(initial=0.0)), op=MPI.MAX)
    grown = lo < x0 and hi > x1  # from both tips
    return {
        "broken_in_run": problem.count(new),
        "x_range": [lo, hi] if grown else None,
        "largest_offset_from_crack_line": off,
        "on_crack_line": bool(grown and off <= model.horizon + 1e-9 * g["dx"]),
    }


def parser() -> argparse.ArgumentParser:
    """The command line (tests build their cases from its defaults)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", choices=["coupled", "pd"], default="coupled")
    p.add_argument("--dx", type=positive, default=1e-3, help="grid spacing (m)")
    p.add_argument("--m", type=positive, default=4.0, help="horizon factor: delta = m dx")
    p.add_argument("--a", type=positive, default=0.0205, help="half the crack length (m)")
    p.add_argument("--width", type=positive, default=0.2, help="plate width W (m)")
    p.add_argument("--height", type=positive, default=0.4, help="plate height H (m)")
    p.add_argument("--plane", choices=["stress", "strain"], default="stress")
    p.add_argument("--cell", choices=["quad", "tri"], default="quad")
    p.add_argument("--margin", type=positive_int, default=10, help="coupled: PD cells beyond each tip")
    p.add_argument("--margin-y", type=positive_int, default=6, help="coupled: PD rows above and below")
    p.add_argument("--u-max", type=positive, default=1.6, help="final U / LEFM critical U")
    p.add_argument("--steps", type=positive_int, default=160)
    p.add_argument("--check", action="store_true", help=f"exit with status {CHECK_FAILED} if the check fails")
    add_output_arguments(p, "results/griffith")
    return p


def check_geometry(p: argparse.ArgumentParser, args) -> None:
    """The crack and its PD zone inside the plate (the same on every rank: before any collective)."""
    if args.a < 2 * args.dx:
        p.error(f"--a {args.a:g}: the crack must be at least four cells long (dx = {args.dx:g})")
    if 2 * args.a >= 0.7 * args.width:
        p.error(
            f"--a {args.a:g}: the crack 2a must be shorter than 0.7 W (Feddersen's range; W = {args.width:g})"
        )
    if args.margin < math.ceil(args.m):
        p.error(
            f"--margin {args.margin}: at least one horizon ({math.ceil(args.m)} cells) beyond each tip, "
            "else the crack's stable growth reaches the PD-FEM interface before it runs "
            "(--margin 2 at m = 4 gave 0.962 of LEFM, and a wrong pass)"
        )
    room = args.a + (args.margin + math.ceil(args.m) + 2) * args.dx
    if room >= args.width / 2 or (args.margin_y + math.ceil(args.m) + 2) * args.dx >= args.height / 2:
        p.error(
            "the PD zone and its band do not fit in the plate: "
            "a smaller --margin / --margin-y, or a larger plate"
        )


def validation(summary: dict) -> dict:
    checks = {
        f"critical stress within {100 * TOLERANCE:.0f} % of LEFM": abs(summary["ratio"] - 1.0) <= TOLERANCE,
        "the crack ran across the PD zone within --u-max": summary["crack_ran"],
        "the crack grew along its line": summary["crack_path"]["on_crack_line"],
    }
    return {"pass": all(checks.values()), "checks": checks}


def main(argv=None) -> int:
    p = parser()
    args = p.parse_args(argv)
    check_geometry(p, args)
    comm = MPI.COMM_WORLD
    fingerprint = {"demo": "griffith", "args": computed_arguments(args, "check")}
    out = check_output(args.out, comm, restart=args.restart, fingerprint=fingerprint)
    g, model, problem = build(args, comm)
    run = run_steps(
        problem,
        StepControl(steps=args.steps),
        out,
        reaction="top",
        displacement=lambda lam: lam * g["u_max"],
        fingerprint=fingerprint,
        **output_options(args),
    )
    area = g["width"] * THICKNESS
    first = next((r for r in run.curve.records if r.new_broken > 0), None)
    peak = run.peak_before_interface or run.curve.peak()
    # it ran across the PD zone to the interface, or (pure PD) the plate came apart
    ran = run.peak_before_interface is not None or run.curve.records[-1].reaction < 0.5 * peak[0]
    info = model.summary()
    summary = {
        "demo": "griffith",
        "model": args.model,
        "plane": args.plane,
        "cell": args.cell,
        "dx": g["dx"],
        "horizon": model.horizon,
        "a": g["a"],
        "geometry": g,
        "lefm_critical_stress": g["sigma_c"],
        "critical_stress": peak[0] / area,
        "ratio": peak[0] / area / g["sigma_c"],
        "displacement_at_critical": peak[1],
        "first_break_stress": first.reaction / area if first else None,
        "crack_ran": bool(ran),
        "crack_path": crack_report(model, problem, g),
        **interface_summary(run),
        "n_nodes": info["n_nodes"],
        "n_pd_nodes": info["n_pd_nodes"],
        "n_bonds": info["n_bonds"],
        "bonds_broken": problem.broken,
        "load_steps": len(run.curve.records) - 1,
        "wall_time_s": run.wall_time,
        "ranks": comm.size,
        "completed": run.ok,
        "failure": run.failure,
        "resumed_from_step": run.resumed_from,
        "files": run.files,
    }
    summary["validation"] = validation(summary)
    if not args.no_pictures:
        summary["files"].update(pictures(out, model, problem, run, g, area))
    write_json(out / "summary.json", summary, comm)
    norm = problem.displacement_norm()
    if comm.rank == 0:
        verdict = "pass" if summary["validation"]["pass"] else "fail"
        print(
            f"critical stress {summary['critical_stress'] / 1e6:.6g} MPa = {summary['ratio']:.4f} x LEFM "
            f"({g['sigma_c'] / 1e6:.6g} MPa); validation: {verdict}; {wall_note(run, 2)}; |u| = {norm:.12e}"
        )
    problem.destroy()
    if not run.ok:
        return 1
    return CHECK_FAILED if args.check and not summary["validation"]["pass"] else 0


def pictures(out, model, problem, run, g, area) -> dict:
    cols = run.curve.columns()
    U = np.asarray(cols["displacement"])
    curves = [
        {
            "label": "pure PD" if model.n_pd == model.n_nodes else "coupled",
            "x": 1e6 * U,
            "y": np.asarray(cols["reaction"]) / area / 1e6,
        },
        {
            "label": "LEFM critical stress",
            "x": [0.0, 1e6 * U.max()],
            "y": [g["sigma_c"] / 1e6] * 2,
            "style": "dashed",
        },
    ]
    x0, y0, x1, y1 = g["pd_box"]
    files = {
        "curve_png": plot_curves(
            out / "curve.png",
            curves,
            "grip displacement U (micrometres)",
            "remote stress F / (W h) (MPa)",
            title=f"Griffith crack, a = {1e3 * g['a']:.4g} mm, m = {model.horizon / g['dx']:g}",
            marks=interface_marks(run, 1e6),
            comm=model.comm,
            csv=False,
        ),
        "damage_png": plot_damage(
            model,
            problem.node_damage(),
            out / "damage.png",
            cracks=[g["crack"]],
            window=(x0, y0, x1, y1) if model.n_pd < model.n_nodes else None,
            title=f"damage at U = {1e6 * run.curve.records[-1].displacement:.3g} micrometres",
        ),
        "model_png": plot_model(model, out / "model.png", node=g["crack"][1]),
        "deformed_png": plot_deformed(model, problem.u, out / "deformed.png", broken=problem.state.broken),
    }
    return {k: str(v) for k, v in files.items()}


if __name__ == "__main__":
    sys.exit(pdc.run_program(main, MPI.COMM_WORLD))
