"""L-shaped concrete panel with a PD zone that follows the crack from the re-entrant corner.

The case of ``demos/lpanel.py`` (geometry, concrete, bilinear bonds from f_t and
G_F, loading patch, support), with an adaptive PD zone instead of the fixed
rectangle: the run starts with PD only in a box of ``--start-box`` horizons
around the re-entrant corner (0.25, 0.25), where the crack starts; the fixed
zone of ``demos/lpanel.py`` (``--candidate``, default [0, 0.28] x [0.20, 0.35])
is the candidate region, structured with its band so that any part of it can
turn PD. After every converged load step, FEM nodes of the region near the
PD zone whose principal strain reaches ``--strain-fraction`` of s0, or that
lie within ``--damage-distance`` horizons of damaged PD nodes, turn PD with a
margin (:mod:`pdcouple.adaptive`), and the step is solved again. The
continuum within one horizon of the current PD zone gets the PD Poisson ratio
1/3 (``band_poisson``), 0.18 elsewhere, at every growth.

``--reference DIR`` compares with a fixed-zone run of ``demos/lpanel.py``
(its ``--out`` directory or its ``summary.json``; one of another dx, horizon
or bond law is refused before the run, as far as it holds them): peak, PD nodes and wall time.

Run::

    mpirun -n 2 .venv/bin/python demos/lpanel.py --model coupled --out results/lpanel
    mpirun -n 2 .venv/bin/python demos/lpanel_adaptive.py --reference results/lpanel \\
        --out results/lpanel_adaptive

Writes ``summary.json`` (with ``reference`` when given), ``curve.csv`` (with the
PD node count of every step), ``fields.xdmf`` (node labels per step: the zone
growing), ``curve.png``, ``zone.png`` (the final PD zone) and ``damage.png``;
``--restart`` resumes a killed run from its checkpoint, with its grown zone.

Result (1 rank, dx = 5 mm, m = 3, 20 mm patch, to 0.8 mm): see the README of
the repository and the closing note of issue 8.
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
from pdcouple.io import read_csv, write_json
from pdcouple.laws import Bilinear
from pdcouple.runner import (
    add_output_arguments,
    check_initial_box,
    check_output,
    computed_arguments,
    growth_rate,
    interface_marks,
    interface_note,
    output_options,
    positive,
    positive_int,
    ranks_note,
    refuse_inverted_boxes,
    wall_note,
)
from pdcouple.stepping import StepControl
from pdcouple.zone import AdaptiveModel

ROOT = Path(__file__).resolve().parents[1]


def _load_lpanel():
    spec = importlib.util.spec_from_file_location("demos_lpanel", ROOT / "demos" / "lpanel.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["demos_lpanel"] = module
    spec.loader.exec_module(module)
    return module


lpanel = sys.modules.get("demos_lpanel") or _load_lpanel()


def start_box(dx: float, horizon: float, size: float, candidate) -> tuple[float, ...]:
    """A box of `size` horizons on each side of the re-entrant corner, on the grid, inside `candidate`."""
    x, y = lpanel.CORNER
    r = size * horizon
    box = (x - r, y - r, x + r, y + r)
    box = lpanel.snap_box(box, dx)
    return (
        max(box[0], candidate[0]),
        max(box[1], candidate[1]),
        min(box[2], candidate[2]),
        min(box[3], candidate[3]),
    )


def build(args, comm):
    lpanel.check_dx(args.dx)
    dx = args.dx
    horizon = args.m * dx
    region = lpanel.snap_box(args.candidate, dx)
    box = start_box(dx, horizon, args.start_box, region)
    check_initial_box("--start-box", args.start_box, box, dx, horizon)
    domain = pdc.mesh_from_script(
        ROOT / "meshes" / "lpanel.py",
        comm,
        dx=dx,
        pd_box=box,
        band=(math.ceil(args.m) + 1) * dx,  # family search reach: up to m dx + dx / sqrt(2)
        cell="tri",
        coarse=args.coarse,
        growth=args.growth,
        patch=(lpanel.LOAD_X, args.patch),
        candidate_box=region,
    )
    model = AdaptiveModel(
        domain,
        pdc.Material(lpanel.E, lpanel.NU),
        pd_zone="PD",
        candidate="candidate",
        thickness=lpanel.THICKNESS,
        horizon_factor=args.m,
        band_poisson=True,
    )
    tol = 1e-6 * dx
    on_patch = lambda x: (
        (np.abs(x[1] - lpanel.CORNER[1]) < tol)
        & (  # noqa: E731
            np.abs(x[0] - lpanel.LOAD_X) <= 0.5 * args.patch + tol
        )
    )
    bcs = [
        pdc.Dirichlet("support", ux=0.0, uy=0.0, name="support"),
        pdc.Dirichlet(on_patch, uy=args.u_max, name="load"),
    ]
    law = Bilinear.from_fracture_energy(lpanel.FT / lpanel.E, lpanel.GF, lpanel.E, model.horizon, model.plane)
    growth = growth_from_arguments(args, horizon)
    problem = AdaptiveProblem(model, law, bcs, growth=growth)
    return box, region, model, problem


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dx", type=positive, default=5e-3, help="grid spacing (m)")
    p.add_argument("--m", type=float, default=3.0, help="horizon factor: delta = m dx")
    p.add_argument("--patch", type=positive, default=0.02, help="loading patch width (m)")
    p.add_argument(
        "--candidate", type=float, nargs=4, default=lpanel.PD_BOX, metavar=("X0", "Y0", "X1", "Y1")
    )
    p.add_argument("--start-box", type=positive, default=2.0, help="initial zone: half-size in horizons")
    p.add_argument("--coarse", type=positive, default=0.025, help="largest element size (m)")
    p.add_argument("--growth", type=growth_rate, help="element size increase per unit distance from the band")
    p.add_argument("--u-max", type=positive, default=0.8e-3, help="final load-point displacement (m)")
    p.add_argument("--steps", type=positive_int, default=80)
    p.add_argument("--min-fraction", type=float, default=1.0 / 64, help="smallest step / nominal step")
    add_growth_arguments(p)
    p.add_argument(
        "--reference", help="a fixed-zone run of demos/lpanel.py to compare with (its --out or summary.json)"
    )
    add_output_arguments(p, "results/lpanel_adaptive")
    return p


def main(argv=None) -> int:
    p = parser()
    args = p.parse_args(argv)
    refuse_inverted_boxes(p, args, ["candidate"])
    comm = MPI.COMM_WORLD
    fingerprint = {"demo": "lpanel_adaptive", "args": computed_arguments(args, "reference")}
    out = check_output(args.out, comm, restart=args.restart, fingerprint=fingerprint)
    reference = fixed_run_summary(args.reference, comm) if args.reference else None
    args.reference = reference and str(reference)  # the summary.json (not in the fingerprint)
    box, region, model, problem = build(args, comm)
    if reference:  # a fixed-zone run of this one's grid, horizon and law
        law = problem.law.parameters()
        expect = {"demo": "lpanel", "dx": args.dx, "horizon": model.horizon, "law": law}
        check_reference(reference, expect, comm)
    control = StepControl(steps=args.steps, min_fraction=args.min_fraction)
    run = run_adaptive(
        problem,
        control,
        out,
        reaction="load",
        displacement=lambda lam: lam * args.u_max,
        fingerprint=fingerprint,
        **output_options(args),
    )
    phi = problem.node_damage()
    path = lpanel.crack_path(problem.model, phi)
    summary = {
        "demo": "lpanel_adaptive",
        "case": "L-shaped panel (demos/lpanel.py) with an adaptive PD zone",
        "law": problem.law.parameters(),
        **run_summary(problem, run),
        "initial_pd_box": box,
        "candidate_box": region,
        "crack_path": path,
        "crack": lpanel.judge_crack(path, problem.model.horizon),
        "dx": args.dx,
        "patch": args.patch,
    }
    peak, at = summary["peak_force"], summary["displacement_at_peak"]
    summary["peak_error_vs_experiment"] = peak / lpanel.EXPERIMENT_PEAK[1] - 1.0
    if reference:
        summary["reference"] = compare_with_fixed(reference, summary)
    if not args.no_pictures:
        summary["files"].update(pictures(out, problem, run, phi, args))
    write_json(out / "summary.json", summary, comm)
    norm = problem.displacement_norm()
    if comm.rank == 0:
        ref = summary.get("reference")
        extra = ""
        if ref:
            extra = (
                f"; fixed zone: peak {ref['peak_force']:.6g} N ({100 * ref['peak_difference']:+.2f} %), "
                f"{ref['n_pd_nodes']} PD nodes, wall {ref['wall_time_s']:.1f} s"
                + ranks_note(ref.get("ranks"), comm.size)
            )
        print(
            f"peak {peak:.6g} N at {at * 1e3:.4g} mm{interface_note(summary, 1e3, 'mm')}; "
            f"{summary['n_pd_nodes']} PD nodes "
            f"(from {summary['initial_pd_nodes']}, {summary['growths']} growths, "
            f"region {summary['region_nodes']}); "
            f"crack {'ok' if summary['crack']['pass'] else 'NOT ok'}; "
            f"{wall_note(run)}{extra}; |u| = {norm:.12e}"
        )
    problem.destroy()
    return 0 if run.ok or summary["stopped_at_region_edge"] else 1


def pictures(out, problem, run, phi, args) -> dict:
    from pdcouple.plot import plot_curves, plot_damage, plot_model

    model = problem.model
    cols = run.curve.columns()
    U = run.curve.records[-1].displacement
    d, F = lpanel.read_experiment()
    curves = [
        {"label": "adaptive PD zone", "x": 1e3 * np.asarray(cols["displacement"]), "y": cols["reaction"]},
        {"label": "experiment (Winkler 2001)", "x": 1e3 * d, "y": F, "style": "markers"},
    ]
    if args.reference:
        ref = read_csv(Path(args.reference).parent / "curve.csv")  # beside its summary.json
        curves.insert(
            1,
            {
                "label": "fixed PD zone",
                "x": 1e3 * ref["displacement"],
                "y": ref["reaction"],
                "style": "dashed",
            },
        )
    files = {
        "curve_png": plot_curves(
            out / "curve.png",
            curves,
            "load-point displacement (mm)",
            "load (N)",
            title="L-panel, adaptive PD zone",
            marks=interface_marks(run, 1e3),
            comm=model.comm,
            csv=False,  # the run's curve.csv holds these data
        ),
        "zone_png": plot_model(
            model,
            out / "zone.png",
            broken=problem.state.broken,
            node=lpanel.CORNER,
            title=f"final PD zone at U = {1e3 * U:.3g} mm: {model.n_pd} PD nodes "
            f"(candidate region {model.region_nodes})",
        ),
        "damage_png": plot_damage(
            model,
            phi,
            out / "damage.png",
            title=f"damage at U = {1e3 * U:.3g} mm, adaptive PD zone ({model.n_pd} PD nodes)",
        ),
    }
    return {k: str(v) for k, v in files.items()}


if __name__ == "__main__":
    sys.exit(pdc.run_program(main, MPI.COMM_WORLD))
