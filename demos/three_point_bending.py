"""Notched beam in three-point bending after the thesis (section 4.4): coupled model against pure PD.

The thesis's model, as far as it is given, and the assumptions that complete it:

* beam 0.605 x 0.15 m, thickness 0.1 m, as a regular grid of 122 x 31 nodes
  at dx = 5 mm (121 x 30 square cells); plane stress (assumed: the thesis's
  plates are plane stress and nu = 1/3 is the plane-stress PD value);
* PD strip at mid-span over the full depth, 11 node columns wide: mid-span
  x = 0.3025 m lies between node columns 60 and 61 (x = 0.300 and 0.305 m),
  so an 11-column strip cannot be symmetric about it; it takes columns 55 to
  65 (x = 0.275 to 0.325 m), 6 columns left of mid-span and 5 right of it
  (341 PD nodes, 300 PD cells); every other cell is a Q4 element
  (3330 elements, the cells touching the strip being hybrid elements);
* bilinear bonds: E = 35.77 GPa, nu = 1/3 (PD and continuum alike, so no
  Poisson band is needed), G0 = 9.8 J/m^2 gives the critical stretch
  s0 = sqrt(4 pi G0 / (9 E delta)), the final stretch is sc = k_r s0 with
  k_r = 8.56; horizon delta = m dx, m = 3;
* supports: the two bottom corner nodes, (0, 0) pinned (ux = uy = 0) and
  (0.605, 0) on a roller (uy = 0): point supports, as the thesis states
  "supports at the two bottom corners";
* load: a downward displacement U imposed on the two top nodes next to
  mid-span (x = 0.300 and 0.305 m, y = 0.15 m), both moving by the same U
  (a rigid loading point between them), horizontally free; the force is the
  sum of their vertical reactions (``--force load``, plotted positive
  downward), or the sum of the two support reactions (``--force supports``);
* notch: from the bottom at mid-span to a depth of 0.075 m, as an initial
  crack polyline on the line x = 0.3025 m from y = 0 to y = 0.075 m, between
  node columns 60 and 61. Every bond whose segment the polyline separates is
  broken from the start; a bond whose interior the crack tip touches counts
  as cut, so the horizontal bonds of node row 15 (y = 0.075) across mid-span
  are cut, those of row 16 are not;
* bonds within one horizon of the loaded nodes and (pure PD) of the support
  nodes never break, else they fail next to the imposed displacements.

Models (``--model``): ``coupled`` (PD strip + Q4 elsewhere) or ``pd`` (every
node PD). ``--strip`` changes the strip width (node columns), ``--m`` the
horizon factor, ``--partial-volume`` the partial-volume rule, for studies.

Which force: in pure PD the load and the support reactions balance to
round-off. The coupling does not conserve momentum once the field is not
linear (a PD-FEM bond pushes on its PD node only, an element on its FEM nodes
only; see ``demos/patch_tests.py``), so in the coupled beam the two support
reactions add up to about 1.03 times the load-point reaction (elastic, m = 3)
and the two "forces" of the coupled model differ by that much. Both are
written: the curve holds the chosen one, ``final_reactions`` all of them at
the last step.

Pass (issue 4): coupled and pure-PD peaks within 5 % of each other; the
softening branch reaches below 50 % of the peak without the solver stalling;
the crack stays in the strip and runs upward from the notch tip.

Results (1 rank, defaults: U to 0.4 mm in 80 steps)
---------------------------------------------------
==========================  ==================  ==================  ==============
                            pd                  coupled, load       coupled,
                                                force               supports force
==========================  ==================  ==================  ==============
nodes (PD) / bonds          3782 (3782) / 156k  3782 (341) / 14.2k
Q4 elements (incl. hybrid)  0                   3330
bonds cut by the notch      536                 536
peak                        4890 N at 0.105 mm  4594 N (-6.1 %)     4742 N (-3.0 %)
lowest after the peak       20 %                17 %                21 %
wall time                   8.2 s               3.2 s
==========================  ==================  ==================  ==============

No step needed a relaxation or a secant solve. In both models the crack
grows straight up from the notch tip in the two node columns next to
mid-span, to y = 0.125 m, where the unbreakable bonds around the loaded nodes
stop it (hence the force rising again after 0.25 mm). The coupled load-point
force is 6 % below pure PD, the coupled support force 3 %: the two differ by
3 % at the peak and by 31 % at 0.4 mm, when the pin also takes a horizontal
force of 221 N (zero in pure PD): the coupling's momentum imbalance grows
with the damage in the strip. Studies (peak of the load-point force):
a wider strip barely moves it (21 columns: 4607 N, 41: 4628 N; 101 columns,
PD almost to the supports: 4785 N); m = 4 gives 4321 N coupled against
4563 N pure PD (-5.3 %); at m = 3 the other partial-volume rules
(``--partial-volume``) widen the gap: linear 4545 N against 4923 N, none
4627 N against 5014 N (-7.7 % both). With ``--moment-correction`` (bond stiffness with the exact
fourth moment, which restores overall equilibrium in bending, see
``demos/equilibrium.py``) the coupled load-point peak is 4680 N against
4826 N pure PD (-3.0 %), the support-force peak 4778 N (-1.0 %); the two
coupled forces still differ by 2 % at the peak (the correction makes the
elastic bending field balance; the damaged strip is another matter).
Elastic stiffness, notched: 53.5 kN/mm coupled, 56.8 kN/mm pure PD; without
the notch 142.5 coupled, 149.4 pure PD, 147.6 kN/mm pure Q4 FEM.

Run::

    mpirun -n 2 .venv/bin/python demos/three_point_bending.py --model coupled --out results/3pb

Writes ``summary.json``, ``curve.csv``, ``fields.xdmf``, ``load_deflection.png``
(with ``--compare DIR``: the other model's curve from DIR/curve.csv as well),
``damage.png``, ``model.png`` and ``deformed.png``; ``--restart`` resumes a
killed run from its checkpoint.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
from mpi4py import MPI

import pdcouple as pdc
from pdcouple.io import gather_nodes, write_json
from pdcouple.laws import Bilinear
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
    run_steps,
    wall_note,
)
from pdcouple.stepping import StepControl

ROOT = Path(__file__).resolve().parents[1]
E, NU, G0, K_R, THICKNESS = 35.77e9, 1.0 / 3.0, 9.8, 8.56, 0.1
NX, NY, DX = 122, 31, 5e-3
STRIP = (55, 65)  # first and last PD node column
NOTCH_DEPTH = 0.075


def strip_width(text: str) -> int:
    """argparse type: a strip of at least 2 node columns (the notch lies between two of them)."""
    value = positive_int(text)
    if value < 2:
        raise argparse.ArgumentTypeError(
            f"{text!r}: the strip needs 2 node columns or more (the notch lies between two)"
        )
    return value


def geometry(dx: float = DX, strip: int = STRIP[1] - STRIP[0] + 1) -> dict:
    """Beam, strip, notch and load nodes on the grid of spacing dx (thesis: dx = 5 mm, 11 columns).

    The beam is 0.605 x 0.15 m and the notch 0.075 m deep at every dx; dx must divide the beam
    into an odd number of cells along it (so that mid-span lies between two node columns, as on
    the thesis' grid) and a whole number across it: 5 mm, 0.605 / 363 m, ... The strip is `strip`
    node columns, placed as the thesis' 11 (6 left of mid-span, 5 right of it).
    """
    length, height = (NX - 1) * DX, (NY - 1) * DX
    along, across = length / dx, height / dx
    if abs(along - round(along)) > 1e-6 or abs(across - round(across)) > 1e-6 or round(along) % 2 == 0:
        raise pdc.PdcoupleError(
            f"parameter dx = {dx!r} must divide the {length:g} x {height:g} m beam into an odd number "
            f"of cells along it and a whole number across it (it gives {along:.6g} x {across:.6g}): "
            f"5e-3 (the thesis), {length / 363!r}, {length / 605!r}, ..."
        )
    mid = 0.5 * length
    left = math.floor(mid / dx + 1e-9)  # the node column left of mid-span
    # ceil(strip / 2) columns up to mid-span, the rest beyond (thesis: 6 + 5); Python's round(4.5) = 4
    # put a 2-column strip beside the notch, not across it (fresh user)
    c0 = left - (strip + 1) // 2 + 1
    c1 = c0 + strip - 1
    return {
        "length": length,
        "height": height,
        "dx": dx,
        "mid_span": mid,
        "pd_box": (c0 * dx, 0.0, c1 * dx, height),
        "notch": [(mid, 0.0), (mid, NOTCH_DEPTH)],
        "load_x": (left * dx, (left + 1) * dx),
    }


def build(args, comm):
    g = geometry(args.dx, args.strip)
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
        moment_correction=args.moment_correction,
        partial_volume=args.partial_volume,
    )
    tol = 1e-6 * dx
    at = lambda x0, y0: lambda x: (np.abs(x[0] - x0) < tol) & (np.abs(x[1] - y0) < tol)  # noqa: E731
    xa, xb = g["load_x"]
    load = lambda x: (np.abs(x[1] - H) < tol) & ((np.abs(x[0] - xa) < tol) | (np.abs(x[0] - xb) < tol))  # noqa: E731
    supports = lambda x: (np.abs(x[1]) < tol) & ((np.abs(x[0]) < tol) | (np.abs(x[0] - L) < tol))  # noqa: E731
    bcs = [
        pdc.Dirichlet(supports, uy=0.0, name="supports"),
        pdc.Dirichlet(at(0.0, 0.0), ux=0.0, name="pin"),
        pdc.Dirichlet(load, uy=-args.u_max, name="load"),
    ]
    law = Bilinear(model.critical_stretch(G0), args.k_r)
    no_fail = ([load] if coupled else [load, supports], model.horizon)
    problem = DamageProblem(model, law, bcs, cracks=[g["notch"]], no_fail=no_fail)
    return g, model, problem


def crack_report(model, problem, g) -> dict:
    """Where the broken bonds are: inside the strip? how high above the notch tip?"""
    phi = problem.node_damage()
    x = gather_nodes(model, model.nodes.x)
    d = gather_nodes(model, phi)
    out = None
    if model.comm.rank == 0:
        damaged = x[d >= 0.3]
        above = damaged[damaged[:, 1] > NOTCH_DEPTH + 1e-9]
        x0, _, x1, _ = g["pd_box"]
        out = {
            "damaged_nodes": int(len(damaged)),
            "highest_damaged_y": float(above[:, 1].max()) if len(above) else None,
            "x_range_above_notch": [float(above[:, 0].min()), float(above[:, 0].max())]
            if len(above)
            else None,
            "in_strip": bool(
                len(damaged) == 0 or (damaged[:, 0].min() >= x0 - 1e-9 and damaged[:, 0].max() <= x1 + 1e-9)
            ),
        }
        out["runs_upward"] = bool(
            out["highest_damaged_y"] is not None and out["highest_damaged_y"] >= NOTCH_DEPTH + 3 * g["dx"]
        )
    return model.comm.bcast(out, root=0)


def parser() -> argparse.ArgumentParser:
    """The command line (tests build their cases from its defaults)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", choices=["coupled", "pd"], default="coupled")
    p.add_argument(
        "--dx",
        type=positive,
        default=DX,
        help="grid spacing (m): 5e-3 (the thesis), 0.605 / 363, 0.605 / 605, ...",
    )
    p.add_argument("--m", type=float, default=3.0, help="horizon factor: delta = m dx")
    p.add_argument("--k-r", type=float, default=K_R, help="bilinear: sc / s0")
    p.add_argument(
        "--moment-correction",
        action="store_true",
        help="bond stiffness with the exact fourth moment (DEVELOPERS.md)",
    )
    p.add_argument(
        "--partial-volume",
        choices=["exact", "linear", "none"],
        default="exact",
        help="partial-volume rule of the bonds (pdcouple.family)",
    )
    p.add_argument(
        "--strip",
        type=strip_width,
        default=STRIP[1] - STRIP[0] + 1,
        help="PD strip width in node columns (>= 2)",
    )
    p.add_argument("--u-max", type=positive, default=0.4e-3, help="final load-point displacement (m)")
    p.add_argument("--steps", type=positive_int, default=80)
    p.add_argument("--min-fraction", type=float, default=1.0 / 1024, help="smallest step / nominal step")
    p.add_argument("--max-broken", type=int, default=None, help="cut a step breaking more bonds")
    p.add_argument(
        "--force",
        choices=["load", "supports"],
        default="load",
        help="the curve's force: reaction of the loaded nodes or sum of the support reactions",
    )
    p.add_argument("--compare", help="directory of a run of the other model, for the curve picture")
    add_output_arguments(p, "results/three_point_bending")
    return p


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    comm = MPI.COMM_WORLD
    fingerprint = {"demo": "three_point_bending", "args": computed_arguments(args, "compare")}
    out = check_output(args.out, comm, restart=args.restart, fingerprint=fingerprint)

    compare = compared_run(args.compare) if args.compare else None  # before the run, not after it
    g, model, problem = build(args, comm)
    control = StepControl(steps=args.steps, min_fraction=args.min_fraction, max_broken=args.max_broken)
    run = run_steps(
        problem,
        control,
        out,
        reaction=args.force,
        displacement=lambda lam: lam * args.u_max,
        fingerprint=fingerprint,
        **output_options(args),
    )
    sign = -1.0 if args.force == "load" else 1.0  # the force positive (load downward, supports upward)
    R = sign * run.curve.column("reaction")
    k = int(np.argmax(R))
    peak, at = float(R[k]), float(run.curve.records[k].displacement)
    post = R[k:]
    lowest = float(post.min() / peak) if peak > 0 else None
    info = model.summary()
    summary = {
        "demo": "three_point_bending",
        "model": args.model,
        "law": problem.law.parameters(),
        "force": args.force,
        "peak_force": peak,
        "displacement_at_peak": at,
        "final_reactions": problem.reactions(),
        "lowest_post_peak_fraction": lowest,
        "softening_below_half": bool(lowest is not None and lowest < 0.5),
        "crack": crack_report(model, problem, g),
        "n_nodes": info["n_nodes"],
        "n_pd_nodes": info["n_pd_nodes"],
        "n_bonds": info["n_bonds"],
        "n_cells": info["n_cells"],
        "n_fem_elements": count_fem_elements(model),
        "bonds_cut_by_notch": problem.n_initially_cut,
        "bonds_broken": problem.broken,
        "load_steps": len(run.curve.records) - 1,
        "newton_iterations": run.stepper.newton_total,
        "solves": run.stepper.solves_total,
        "secant_solves": problem.secant_solves,
        "factorisations": problem.factorisations,
        "relaxations": problem.relaxations,
        **interface_summary(run),
        "wall_time_s": run.wall_time,
        "ranks": comm.size,
        "horizon": model.horizon,
        "partial_volume": model.partial_volume,
        "moment_correction": model.moment_correction,
        "geometry": g,
        "completed": run.ok,
        "failure": run.failure,
        "resumed_from_step": run.resumed_from,
        "wall_time_before_restart_s": run.wall_time_before,
        "files": run.files,
    }
    if not args.no_pictures:
        summary["files"].update(pictures(out, model, problem, run, g, args, sign, compare))
    write_json(out / "summary.json", summary, comm)
    norm = problem.displacement_norm()
    if comm.rank == 0:
        print(
            f"peak {peak:.6g} N at {at * 1e3:.4g} mm{interface_note(summary, 1e3, 'mm')}; "
            f"lowest post-peak {100 * (lowest or 0):.0f} % of the peak; "
            f"{summary['bonds_broken']} bonds broken; {wall_note(run)}; |u| = {norm:.12e}"
        )
    problem.destroy()
    return 0 if run.ok else 1


def count_fem_elements(model) -> int:
    """Cells assembled as continuum (FEM incl. hybrid), as the thesis counts Q4 elements."""
    from pdcouple import _dolfinx as dfx

    n_own = dfx.num_owned(model.domain.mesh, 2)
    return int(model.comm.allreduce(int(np.count_nonzero(model.fem_cells[:n_own]))))


def compared_run(directory: str) -> dict:
    """The curve of the run in `directory` (``--compare``), labelled from its summary.json if that
    is a three-point bending summary; refused on every rank, naming the problem."""
    path = Path(directory)
    try:
        U, F = read_curve(path / "curve.csv")
    except (OSError, ValueError, IndexError) as err:
        why = f"{type(err).__name__}: {err}"
        raise pdc.PdcoupleError(f"--compare {directory}: no curve.csv of a run ({why})") from None
    name = directory
    try:
        s = json.loads((path / "summary.json").read_text())
        if s.get("demo") == "three_point_bending":
            m = s["horizon"] / s["geometry"]["dx"]
            name = f"{s['model']}, m = {m:g} ({s.get('force', 'load')} force)"
    except (OSError, ValueError, KeyError, TypeError, ZeroDivisionError):
        pass  # no or another summary: the directory names the curve
    return {"label": name, "x": 1e3 * U, "y": 1e-3 * np.abs(F), "style": "dashed"}


def pictures(out, model, problem, run, g, args, sign: float, compare: dict | None) -> dict:
    cols = run.curve.columns()
    label = f"{args.model}, m = {args.m:g} ({args.force} force)"
    curves = [{"label": label, "x": 1e3 * cols["displacement"], "y": sign * 1e-3 * cols["reaction"]}]
    if compare:
        curves.append(compare)
    U = run.curve.records[-1].displacement
    files = {
        "curve_png": plot_curves(
            out / "load_deflection.png",
            curves,
            "load-point deflection (mm)",
            "load (kN)",
            title="notched beam, three-point bending",
            marks=interface_marks(run, 1e3),
            comm=model.comm,
        ),
        "damage_png": plot_damage(
            model,
            problem.node_damage(),
            out / "damage.png",
            cracks=[g["notch"]],
            title=f"damage at U = {U * 1e3:.3g} mm",
        ),
        "model_png": plot_model(model, out / "model.png", node=(g["load_x"][0], NOTCH_DEPTH)),
        "deformed_png": plot_deformed(model, problem.u, out / "deformed.png", broken=problem.state.broken),
    }
    return {k: str(v) for k, v in files.items()}


def read_curve(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(displacement, reaction) columns of a runner curve.csv."""
    import csv

    rows = [r for r in csv.reader(ln for ln in path.read_text().splitlines() if not ln.startswith("#"))]
    head = rows[0]
    data = np.array(rows[1:], dtype=float).reshape(len(rows) - 1, len(head))
    return data[:, head.index("displacement")], data[:, head.index("reaction")]


if __name__ == "__main__":
    sys.exit(pdc.run_program(main, MPI.COMM_WORLD))
