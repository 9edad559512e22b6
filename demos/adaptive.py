"""Pre-cracked cantilever with a PD zone that follows the crack.

The case of ``demos/cantilever.py`` (geometry, material, loading and bond
law are taken from it): a plate of 6.9e-4 x 4.5e-4 m at dx = 1e-5 m, an
initial crack from the left edge to x = 2.3e-4 m at mid-height, the left-edge
nodes of the top (bottom) two rows pulled up (down) by U up to 1.2e-6 m,
the right edge clamped, PMB bonds with G0 = 5 J/m^2.

Instead of the fixed PD zone of that demo (the rectangle
[0, 6.5e-4] x [1.5e-4, 3.0e-4] m, 1056 PD nodes), the run starts with a thin
PD strip along the crack faces (a crack may only run through PD cells) and a
box of a few horizons around the crack tip. The fixed zone's rectangle is the
candidate region: after every converged step FEM nodes there that are near
the PD zone and strained to ``--strain-fraction`` of s0, or lie within
``--damage-distance`` of nodes damaged by the loading, turn PD with a margin
of whole cells, and the step is solved again (:mod:`pdcouple.adaptive`).

Run::

    .venv/bin/python demos/adaptive.py --out results/adaptive
    .venv/bin/python demos/adaptive.py --reference results/cantilever/summary.json

``--reference`` compares with a fixed-zone run of ``demos/cantilever.py
--model coupled`` (its ``--out`` directory or its ``summary.json``; one of
another dx, horizon or bond law is refused before the run; the steps are
not checked, nor what the summary does not hold): peak, PD nodes, wall time.

Writes ``summary.json``, ``curve.csv`` (with the PD node count of every
step), ``fields.xdmf`` (displacement, damage, node label per step),
``zone.png`` (final PD zone) and ``damage.png``, ``curve.png``; ``--restart``
resumes a killed run from its checkpoint, with its grown zone.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
from mpi4py import MPI

import pdcouple as pdc
from pdcouple.adaptive import (
    AdaptiveProblem,
    check_reference,
    compare_with_fixed,
    fixed_run_summary,
    run_adaptive,
    run_summary,
)
from pdcouple.growth import add_growth_arguments, growth_from_arguments
from pdcouple.io import write_json
from pdcouple.laws import PMB, Bilinear
from pdcouple.runner import (
    add_output_arguments,
    check_initial_box,
    check_output,
    computed_arguments,
    interface_marks,
    interface_note,
    output_options,
    positive,
    positive_int,
    ranks_note,
    refuse_inapplicable,
    wall_note,
)
from pdcouple.stepping import StepControl
from pdcouple.zone import AdaptiveModel

ROOT = Path(__file__).resolve().parents[1]


def _cantilever():
    """demos/cantilever.py as a module (its case definition)."""
    spec = importlib.util.spec_from_file_location("demos_cantilever", ROOT / "demos" / "cantilever.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("demos_cantilever", module)
    spec.loader.exec_module(module)
    return module


cantilever = _cantilever()


def initial_zone(g: dict, horizon: float, tip_box: float, strip_rows: int) -> list[tuple]:
    """PD boxes: a strip of `strip_rows` node rows on each side of the crack, a box around its tip,
    both within the region where the zone may grow (the fixed zone, g["pd_box"]).

    On coarse grids the box reached beyond the region, next to the loaded nodes, whose bonds
    broke there (at dx = 3e-5 the load rose to 5669 N against 1560 N with the fixed zone).
    """
    dx, y, tip = g["dx"], g["crack_y"], cantilever.CRACK_TIP
    half = (strip_rows - 0.5) * dx  # the crack line lies half-way between two node rows
    strip = (0.0, y - half, _snap(tip, dx, False), y + half)
    r = tip_box * horizon
    box = (_snap(tip - r, dx, True), _snap(y - r, dx, True), _snap(tip + r, dx, False))
    box += (_snap(y + r, dx, False),)
    return [_within(strip, g["pd_box"]), _within(box, g["pd_box"])]


def _within(box: tuple, region: tuple) -> tuple:
    """The part of `box` inside `region` (both x0, y0, x1, y1)."""
    return (max(box[0], region[0]), max(box[1], region[1]), min(box[2], region[2]), min(box[3], region[3]))


def _snap(v: float, dx: float, down: bool) -> float:
    """The grid line at or below (above) v."""
    return (math.floor(v / dx + 1e-9) if down else math.ceil(v / dx - 1e-9)) * dx


def build(args, comm):
    g = cantilever.geometry(args.dx)
    dx, L, H = g["dx"], g["length"], g["height"]
    horizon = args.m * dx
    boxes = initial_zone(g, horizon, args.tip_box, args.strip_rows)
    check_initial_box("--tip-box", args.tip_box, boxes[1], dx, horizon)
    domain = pdc.mesh_from_script(
        ROOT / "meshes" / "adaptive_rectangle.py",
        comm,
        length=L,
        height=H,
        dx=dx,
        pd_boxes=boxes,
        candidate_boxes=[g["pd_box"]],
    )
    model = AdaptiveModel(
        domain,
        pdc.Material(cantilever.E, cantilever.NU),
        pd_zone="PD",
        candidate="candidate",
        thickness=cantilever.THICKNESS,
        horizon_factor=args.m,
    )
    # The loading of demos/cantilever.py (its build() makes them inline).
    tol = 1e-3 * dx
    top = lambda x: (np.abs(x[0]) < tol) & (x[1] >= H - dx - tol)  # noqa: E731
    bottom = lambda x: (np.abs(x[0]) < tol) & (x[1] <= dx + tol)  # noqa: E731
    U = cantilever.U_MAX
    bcs = [
        pdc.Dirichlet("right", ux=0.0, uy=0.0, name="clamp"),
        pdc.Dirichlet(top, uy=U, name="top"),
        pdc.Dirichlet(bottom, uy=-U, name="bottom"),
    ]
    s0 = model.critical_stretch(cantilever.G0)
    law = PMB(s0) if args.law == "pmb" else Bilinear(s0, args.k_r)
    growth = growth_from_arguments(args, horizon)
    crack = [(0.0, g["crack_y"]), (cantilever.CRACK_TIP, g["crack_y"])]
    problem = AdaptiveProblem(model, law, bcs, growth=growth, cracks=[crack])
    return g, boxes, model, problem, crack


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dx", type=positive, default=1e-5, help="grid spacing (m)")
    p.add_argument("--m", type=float, default=3.0, help="horizon factor: delta = m dx")
    p.add_argument("--law", choices=["pmb", "bilinear"], default="pmb")
    p.add_argument("--k-r", type=float, help=f"bilinear: sc / s0 (default {cantilever.K_R:g})")
    p.add_argument("--steps", type=positive_int, default=60)
    p.add_argument(
        "--tip-box",
        type=positive,
        default=2.0,
        help="initial box around the crack tip: half-size in horizons",
    )
    p.add_argument(
        "--strip-rows", type=positive_int, default=2, help="initial PD node rows on each side of the crack"
    )
    add_growth_arguments(p)
    p.add_argument(
        "--reference",
        help="a fixed-zone run of demos/cantilever.py to compare with (its --out or summary.json)",
    )
    add_output_arguments(p, "results/adaptive")
    args = p.parse_args(argv)
    refuse_inapplicable(p, args, [("k_r", args.law == "bilinear", "with --law bilinear")])
    args.k_r = cantilever.K_R if args.k_r is None else args.k_r  # None: given or not is known
    comm = MPI.COMM_WORLD
    fingerprint = {"demo": "adaptive", "args": computed_arguments(args, "reference")}
    out = check_output(args.out, comm, restart=args.restart, fingerprint=fingerprint)
    reference = fixed_run_summary(args.reference, comm) if args.reference else None

    g, boxes, model, problem, crack = build(args, comm)
    if reference:  # a fixed-zone run of this one's grid, horizon and law
        law = problem.law.parameters()
        # and the load history: another --steps compared peaks of other paths (fresh user)
        expect = {
            "demo": "cantilever",
            "dx": g["dx"],
            "horizon": model.horizon,
            "law": law,
            "steps": args.steps,
        }
        check_reference(reference, expect, comm)
    control = StepControl(steps=args.steps)
    U = cantilever.U_MAX
    run = run_adaptive(
        problem,
        control,
        out,
        reaction="top",
        displacement=lambda lam: lam * U,
        fingerprint=fingerprint,
        **output_options(args),
    )
    summary = {
        "demo": "adaptive",
        "case": "pre-cracked cantilever (demos/cantilever.py)",
        "law": problem.law.parameters(),
        **run_summary(problem, run),
        "initial_pd_boxes": boxes,
        "candidate_box": g["pd_box"],
        "dx": g["dx"],
    }
    peak, at = summary["peak_force"], summary["displacement_at_peak"]
    if reference:
        summary["reference"] = compare_with_fixed(reference, summary)
    if not args.no_pictures:
        summary["files"].update(pictures(out, problem, run, crack, g))
    write_json(out / "summary.json", summary, comm)
    norm = problem.displacement_norm()
    if comm.rank == 0:
        ref = summary.get("reference")
        extra = ""
        if ref:
            extra = (
                f"; fixed zone: peak {ref['peak_force']:.6g} N at {ref['displacement_at_peak']:.6g} m "
                f"({100 * ref['peak_difference']:+.2f} %), {ref['n_pd_nodes']} PD nodes, "
                f"wall {ref['wall_time_s']:.1f} s{ranks_note(ref.get('ranks'), comm.size)}"
            )
        print(
            f"peak {peak:.6g} N at {at:.6g} m{interface_note(summary)}; {summary['n_pd_nodes']} PD nodes "
            f"(from {summary['initial_pd_nodes']}, {summary['growths']} growths); "
            f"{summary['bonds_broken']} bonds broken; "
            f"{wall_note(run, 2)}{extra}; |u| = {norm:.12e}"
        )
    problem.destroy()
    return 0 if run.ok or summary["stopped_at_region_edge"] else 1


def pictures(out, problem, run, crack, g) -> dict:
    from pdcouple.plot import plot_curves, plot_damage, plot_model

    model = problem.model
    cols = run.curve.columns()
    U = run.curve.records[-1].displacement
    curves = [{"label": "adaptive PD zone", "x": cols["displacement"], "y": cols["reaction"]}]
    tip = (cantilever.CRACK_TIP, g["crack_y"] + 0.5 * g["dx"])
    files = {
        "curve_png": plot_curves(
            out / "curve.png",
            curves,
            "load-point displacement U (m)",
            "reaction at the top loaded nodes (N)",
            title="pre-cracked cantilever, adaptive PD zone",
            marks=interface_marks(run),
            comm=model.comm,
            csv=False,  # the run's curve.csv holds these data
        ),
        "zone_png": plot_model(
            model,
            out / "zone.png",
            broken=problem.state.broken,
            node=tip,
            title=f"final PD zone at U = {U:.3g} m: {model.n_pd} PD nodes "
            f"(candidate region {model.region_nodes})",
        ),
        "damage_png": plot_damage(
            model,
            problem.node_damage(),
            out / "damage.png",
            cracks=[crack],
            title=f"damage at U = {U:.3g} m, adaptive PD zone ({model.n_pd} PD nodes)",
        ),
    }
    return {k: str(v) for k, v in files.items()}


if __name__ == "__main__":
    sys.exit(pdc.run_program(main, MPI.COMM_WORLD))
