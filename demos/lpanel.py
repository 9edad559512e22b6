"""L-shaped concrete panel (Winkler 2001): a crack from the re-entrant corner, against the experiment.

Geometry and loading (Winkler's test series A):

* the panel is the square [0, 0.5] x [0, 0.5] m minus the quadrant
  [0.25, 0.5] x [0, 0.25] m, thickness 0.1 m, in plane stress;
* the bottom edge of the vertical leg (y = 0, 0 <= x <= 0.25) is fixed in x and y;
* the load: an upward displacement U imposed at x = 0.47 m on the lower face
  y = 0.25 of the horizontal leg, over a patch of width ``--patch`` (default
  20 mm) centred there. The patch is modelled as a rigid, frictionless loading
  plate: every node on the segment 0.47 -/+ patch/2 of the lower face gets the
  same vertical displacement U, the horizontal one is free. The force is the
  vertical reaction summed over those nodes; the curve plots it against U,
  like the experiment's load against load-point displacement.

Concrete: E = 25.85 GPa, nu = 0.18, tensile strength f_t = 2.7 MPa, fracture
energy G_F = 65 J/m^2. Bond law: bilinear softening with critical stretch
s0 = f_t / E (a bond along a uniaxial stress reaches s0 when the stress
reaches f_t) and final stretch sc = k_r s0 chosen so that the total energy of
the bilinear law is G_F: the area under the bilinear law is k_r times that of
a brittle (PMB) bond with the same s0, whose energy is
G0(s0) = 9 E delta s0^2 / (4 pi) in plane stress, so k_r = G_F / G0(s0)
(:meth:`pdcouple.laws.Bilinear.from_fracture_energy`). At dx = 5 mm, m = 3
(delta = 15 mm): G0 = 3.03 J/m^2, k_r = 21.5, sc = 2.24e-3.

Models (``--model``):

* ``coupled``: PD zone = the rectangle ``--pd-box`` (default
  [0, 0.28] x [0.20, 0.35] m, clipped to the panel) on a regular grid of
  spacing dx, triangles (right diagonals) on the grid; a structured band
  (ceil(m) + 1) dx wide around it (one horizon, plus one cell because the
  family search reaches m dx + dx / sqrt(2)), then unstructured triangles
  growing to ``--coarse`` (default 25 mm; ``--growth``: the size's increase per
  unit distance, by default such that it reaches 25 mm 10 cm from the band), refined to min(dx, patch / 4) at
  the loading patch. Why this zone:
  the crack starts at the re-entrant corner (0.25, 0.25), the only stress
  concentration, and runs left across the vertical leg; in the test it meets
  the left edge a few centimetres above the corner, curving slightly upward.
  The zone spans the whole width of the leg (x = 0 to 0.25), reaches 5 cm below
  the corner and 10 cm above it (the observed crack band lies within it with
  room to spare), and 3 cm (two horizons) into the horizontal leg beyond the
  corner so the corner's families are all PD. Everything else stays linear
  elastic. The continuum has nu = 0.18, except within one horizon of the PD
  zone, where it has the PD value 1/3 (``band_poisson``; required by the
  coupling, see DEVELOPERS.md).
* ``pd``: the whole panel is one regular grid of PD nodes (Q4 cells, used only
  to number the nodes); bond-based PD fixes nu = 1/3 everywhere.

In both models the bonds within one horizon of the loaded nodes and of the
support never break (else they fail next to the imposed displacements). The
demo's zone stays clear of both, so there this keeps nothing in the coupled
model; a zone reaching the support needs it (the study below).

The horizon is delta = m dx (``--m``, default 3). Initial stiffness: a linear
elastic solve of the same model (intact bonds) gives F/U; ``fem_stiffness``
is the same for a pure FEM model on the same mesh with nu = 0.18 everywhere.
The experiment's initial stiffness (about 40 kN/mm) is the slope of the
measured curve up to 40 % of the peak. Plane-stress models of this test are
stiffer (a pure FEM model gives about 64 kN/mm with a 20 mm patch): the
measured displacement includes the compliance of the support and loading
fixtures and any early microcracking, none of which a 2D elastic continuum
with the nominal E has.

Load stepping: U from 0 to ``--u-max`` (0.8 mm) in ``--steps`` (80) equal
increments, cut automatically; the smallest increment is ``--min-fraction``
(1/64) of the nominal one. With 1/1024 (StepControl's default when this was
measured; now 1/64) the steps near the peak are cut ten times before the
damage relaxation is tried, and in the pure PD model that relaxation then
stalls (see the report of issue 4); 1/64 gives the same curve (coupled: the
same peak to 5 digits) in well under half the time (181 s against 461 s for
the coupled model on a busy machine, measured before the low-rank solver's
spurious refactorisations were removed; the coupled run now takes 11 to 18 s).

Experimental data: ``demos/data/winkler_lpanel_series_A.csv`` (Winkler 2001,
Fig. 7.12, test series A; peak 7219 N at 0.208 mm).

Results (1 rank, dx = 5 mm, m = 3, 20 mm patch, defaults otherwise)
-------------------------------------------------------------------
============================  =================  =================  ============
                              coupled            pd                 experiment
============================  =================  =================  ============
nodes (PD) / bonds            3128 (1707) / 73k  7701 (all) / 324k
peak force                    9345 N (+29.5 %)   9193 N (+27.3 %)   7219 N
displacement at the peak      0.159 mm           0.165 mm           0.208 mm
initial stiffness             68.0 kN/mm         64.7 kN/mm         40.4 kN/mm
crack (damage ridge)          corner -> x = 3 cm, y = 0.245 .. 0.265 m
============================  =================  =================  ============

The crack starts at the corner and runs left, rising by 1.5 cm, as in the
test, but stops 3 cm short of the leg's left edge by U = 0.8 mm (pure PD 3.5
cm; the check asks for three quarters of the width), and the load rises again
over the last steps (1057 to 1132 N from 0.63 to 0.80 mm; the test's keeps
falling; not studied). The peak is 30 % high. Why: with s0 = f_t / E the bond-based
bilinear material is stronger than f_t. Only the bonds along the principal
stress reach s0 first; the others keep loading while those soften slowly
(sc = 21.5 s0), so homogeneous uniaxial tension peaks at 1.25 f_t for
k_r = 21.5 (1.19 at k_r = 10.7, 1.12 at k_r = 5.4; integral over bond
directions with the lateral stress kept zero). The peak error follows this
factor: it falls as the horizon grows (k_r = G_F / G0(s0) falls with delta)
and barely depends on anything else. Study (coupled; every peak lies before 0.2 mm):

=====  ===  ======  =====  =========  ======  =======  ==========================
dx mm   m   delta   k_r    patch mm   peak N  vs test  PD-FEM interface reached
=====  ===  ======  =====  =========  ======  =======  ==========================
 10     2    20     16.1     20        9439   +30.7 %  no
 10     3    30     10.7     20        9119   +26.3 %  no
 10     4    40      8.05    20        8930   +23.7 %  no
 10     3    30     10.7     40        9903   +37.2 %  no
 10     3    30     10.7     10        8806   +22.0 %  no
 10     3    30     10.7      5        8791   +21.8 %  no
 10     3    30     10.7      0        8693   +20.4 %  no
 10     4    40      8.05     0        8550   +18.4 %  no
 10     5    50      6.44     0        8426   +16.7 %  0.13 mm (7161 N before it)
 10     6    60      5.36     0        8316   +15.2 %  0.09 mm (4811 N before it)
 10     7    70      4.60     0        8265   +14.5 %  0.09 mm (4729 N before it)
 10     7    70      4.60     5        8292   +14.9 %  0.09 mm (4742 N before it)
  5     3    15     21.5      0        8941   +23.8 %  no
  5     4    20     16.1      0        8869   +22.9 %  no
  5    14    70      4.60     5        8226   +13.9 %  0.08 mm
=====  ===  ======  =====  =========  ======  =======  ==========================

(patch 0 = a point load on one node; every row re-run at stop 14 with the cp
line search, to 0.3 mm in the demo's 0.01 mm steps.) Pure PD at
dx = 10 mm, m = 7, 5 mm patch: 8014 N (+11.0 %) at 0.22 mm, 3.4 % below the
coupled model, elastic stiffness 39.2 kN/mm (pure PD is softer near every free
surface, and with a 70 mm horizon most of the panel is near one). The rigid
patch adds up to 14 % more (it also keeps the loaded face from rotating, a
clamping moment that a hinged load does not apply); a point load or a 5 mm
patch is the lower limit. The peak follows the horizon, not the grid: delta =
70 mm gives +13.9 % at dx = 5 mm (m = 14) and +14.9 % at dx = 10 mm (m = 7).
But those peaks are not the model's: from delta = 50 mm on, bonds from the
corner's PD nodes to FEM nodes below the demo's zone (sized for 15 mm) soften
before the peak (the last column, stop 25, a fresh user's finding), and past
that the elements, which never break, overestimate the load. A zone reaching
two horizons below and above the corner and one into the horizontal leg
([0, 0.32] x [0.11, 0.39]) only delays it (0.14 mm at dx = 10 mm, m = 7: 8238 N
after it, 7358 N before; [0, 0.16, 0.32, 0.39]: 0.14 mm, 7375 N before; a PD-FEM bond
counts from a damage of 0.01, stop 27: 0.13 mm and 6876 N before, when any damage did).
The first damaged PD-FEM bonds run down to FEM nodes near the end of the
fixed edge, where the bending of the leg concentrates the stress. The zone
has to reach to within a horizon of the support, whose bonds within one
horizon are kept from breaking in both models (the coupled model did not keep
them before stop 26: a zone reaching the support failed there first, 3060 N,
the crack elsewhere, and so does pure PD without them, 3011 N). Then the
interface is never reached, to U = 0.8 mm: [0, 0.08, 0.32, 0.39] gives 8237 N
and [0, 0.04, 0.32, 0.39] 8211 N (a fresh user's runs), and the zones down to
the support:

=====  ===  ======  =====  ==================  ======  =======  ===========  ======
dx mm   m   delta   k_r    PD zone (m)         peak N  vs test  k0 kN/mm     wall s
=====  ===  ======  =====  ==================  ======  =======  ===========  ======
 10     7    70     4.60   [0, 0, 0.32, 0.39]   8209   +13.7 %  48.7         11.5
 10     7    70     4.60   [0, 0, 0.30, 0.36]   8236   +14.1 %  49.0         11.7
=====  ===  ======  =====  ==================  ======  =======  ===========  ======

(5 mm patch; 1,145 and 1,022 of 1,939 and 1,822 nodes are PD; the crack runs
left at y = 0.24-0.25 m to 2-4 cm from the left edge; the same figures on 2
ranks. Pure PD on the same grid: 8014 N, +11.0 %, 18.5 s. The initial
stiffness lies between pure PD's 39.2 and the smaller zones' 57-59 kN/mm: the
zone holds the leg's free edges over its whole height, where PD is softer.)
The interface check counts the bonds that can break: bonds within a horizon of
the support are held in both models alike (at the peak 1,154 of them are past
s0, the worst 11.7 s0 at the end of the fixed edge; with the zone ending 8 cm
above the support, 94 PD-FEM bonds among them, up to 1.11 s0), and the peak
does not depend on that radius (35, 70 and 140 mm: 8214, 8209 and 8202 N
coupled, 8013, 8014 and 8013 N pure PD). Past the peak these runs soften faster
than the test: 0.9 kN at 0.4 mm (pure PD 0.85 kN) against the test's 3.5 kN,
and the demo's m = 3 run's 1.4 kN (k_r 4.6 here against 21.5 there: the
larger horizon makes the bond law steeper). These are the coupled runs within
the 15 % of the issue::

    mpirun -n 2 .venv/bin/python demos/lpanel.py --model coupled --dx 10e-3 --m 7 \
        --patch 5e-3 --pd-box 0 0 0.32 0.39 --check --out results/lpanel_m7

At the issue's dx = 5 mm and m = 3 the coupled answer is 24 % (point load) to
30 % (20 mm patch) high. The other way to the test would be a
critical stretch calibrated to the PD material's strength (s0 about
f_t / (1.25 E)): a change of the material data, not made here.

Initial stiffness: 68.0 kN/mm coupled, 65.3 kN/mm pure FEM (nu = 0.18) on the
same mesh, 64.7 kN/mm pure PD, 40.4 kN/mm measured. The coupled 68.0 kN/mm is
the load patch's reaction; the same elastic solve's support reaction gives
65.6 kN/mm, 0.5 % above pure FEM, and a horizontal support force of 4.9 % of
the load that nothing applies: the 3 % between the two is the coupling's
momentum imbalance (out-of-balance 6.0e-2 of the load; README "Overall
equilibrium", and three-point bending), not a stiffer corner (a fresh user's
reading, stop 25). The curve is the load patch's force. The rigid 20 mm
patch adds 8 % over a point load (64.9 kN/mm at dx = 10 mm, patch 0).

Grading (``--growth``, the element size's increase per unit distance from the
band; by default it reaches 25 mm 10 cm out, a growth just under 1/4): with
the tight zone [0, 0.28] x [0.215, 0.315] and ``--growth 0.5`` the coupled
model has 2,240 nodes (2,563 at the default grading, 3,128 with the demo's
zone), a pure FEM model on that mesh is 1.2 % stiffer (66.1 against 65.3 kN/mm), and the
peak is 9390 N, 2.1 % above pure PD (``bench/payoff.py``, variant
``coupled-graded``: 0.31 of the pure PD time at stop 24). Steeper gradings
stiffen the far field more (growth 1 and 5 cm elements: 68.4 kN/mm, +4.8 %).

Run::

    mpirun -n 2 .venv/bin/python demos/lpanel.py --model coupled --dx 5e-3 --out results/lpanel

``summary.json`` ``validation`` records the pass of issue 4 (the peak within
15 % of the test's, reached before the crack reached the PD-FEM interface, and
the crack path); ``--check`` makes a completed run that misses it exit with
status 3.

Writes ``summary.json``, ``curve.csv`` (displacement in m, reaction in N,
broken bonds), ``fields.xdmf`` (displacement, damage, node label per step),
``curve_vs_experiment.png`` (computed curve over the experimental points,
its data in ``curve_vs_experiment_data.csv``), ``damage.png``
(the crack path: node damage, the ridge of the damage marked in the summary
as ``crack_path``), ``model.png`` and ``deformed.png``; ``--restart`` resumes
a killed run from its checkpoint.
"""

from __future__ import annotations

import argparse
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
    growth_rate,
    interface_marks,
    interface_note,
    interface_summary,
    non_negative,
    output_options,
    peak_stands,
    positive,
    positive_int,
    refuse_inapplicable,
    refuse_inverted_boxes,
    run_steps,
    wall_note,
)
from pdcouple.stepping import StepControl

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parent / "data" / "winkler_lpanel_series_A.csv"
E, NU, FT, GF, THICKNESS = 25.85e9, 0.18, 2.7e6, 65.0, 0.1
CORNER = (0.25, 0.25)
LOAD_X = 0.47
PD_BOX = (0.0, 0.20, 0.28, 0.35)
EXPERIMENT_PEAK = (0.208e-3, 7219.0)  # m, N
PEAK_TOLERANCE = 0.15
CHECK_FAILED = 3  # --check: the exit status of a completed run that misses the validation
ACROSS, LEVEL = 0.75, 0.05  # crack check: across 3/4 of the leg width, within 5 cm of the corner's level


def read_experiment(path: Path = DATA) -> tuple[np.ndarray, np.ndarray]:
    """Measured (displacement in m, load in N) of test series A."""
    lines = [ln for ln in path.read_text().splitlines() if ln and not ln.startswith("#")]
    values = np.loadtxt(lines[1:], delimiter=",")  # lines[0]: column names
    return values[:, 0] * 1e-3, values[:, 1]


def experiment_stiffness(d: np.ndarray, F: np.ndarray, fraction: float = 0.4) -> float:
    """Least-squares slope through the origin of the measured curve up to `fraction` of the peak (N/m)."""
    k = int(np.argmax(F))
    d, F = d[: k + 1], F[: k + 1]
    pre = (F <= fraction * F[-1]) & (d > 0)
    return float(d[pre] @ F[pre] / (d[pre] @ d[pre]))


def snap_box(box, dx: float) -> tuple[float, ...]:
    return tuple(round(v / dx) * dx for v in box)


def check_dx(dx: float) -> None:
    if abs(CORNER[0] / dx - round(CORNER[0] / dx)) > 1e-6:
        raise SystemExit(
            f"--dx {dx}: the re-entrant corner at 0.25 m must be a grid point (0.25 / dx integer)"
        )


def build(args, comm):
    check_dx(args.dx)
    dx, coupled = args.dx, args.model == "coupled"
    patch = (LOAD_X, args.patch)
    if coupled:
        box = snap_box(args.pd_box, dx)
        domain = pdc.mesh_from_script(
            ROOT / "meshes" / "lpanel.py",
            comm,
            dx=dx,
            pd_box=box,
            band=(math.ceil(args.m) + 1) * dx,  # family search reach: up to m dx + dx / sqrt(2)
            cell="tri",
            coarse=args.coarse,
            growth=args.growth,
            patch=patch,
        )
        material, zone = pdc.Material(E, NU), "PD"
    else:
        box = None
        domain = pdc.mesh_from_script(ROOT / "meshes" / "lpanel.py", comm, dx=dx, cell="quad")
        material, zone = pdc.Material(E, 1.0 / 3.0), "all"
    model = pdc.CoupledModel(
        domain,
        material,
        pd_zone=zone,
        thickness=THICKNESS,
        horizon_factor=args.m,
        band_poisson=coupled,
    )
    tol = 1e-6 * dx
    on_patch = lambda x: (np.abs(x[1] - CORNER[1]) < tol) & (np.abs(x[0] - LOAD_X) <= 0.5 * args.patch + tol)  # noqa: E731
    bcs = [
        pdc.Dirichlet("support", ux=0.0, uy=0.0, name="support"),
        pdc.Dirichlet(on_patch, uy=args.u_max, name="load"),
    ]
    law = Bilinear.from_fracture_energy(FT / E, GF, E, model.horizon, model.plane)
    no_fail = ([on_patch, "support"], model.horizon)  # both models alike (see the docstring)
    problem = DamageProblem(model, law, bcs, no_fail=no_fail)
    return model, problem, bcs, box


def stiffness(model, bcs, u: float = 1e-5) -> float:
    """F/U (N/m) of a linear elastic solve with intact bonds."""
    from dataclasses import replace

    bcs = [bcs[0], replace(bcs[1], uy=u)]
    lin = pdc.LinearProblem(model, bcs)
    try:
        lin.solve()
        return lin.reactions()["load"][1] / u
    finally:
        lin.destroy()


def fem_stiffness(model, bcs) -> float:
    """Initial stiffness of a pure FEM model (nu = 0.18 everywhere) on the same mesh."""
    fem = pdc.CoupledModel(model.domain, pdc.Material(E, NU), pd_zone=None, thickness=THICKNESS)
    return stiffness(fem, bcs)


def crack_path(model, phi, threshold: float = 0.3) -> list[tuple[float, float]]:
    """Ridge of the node damage: per grid column, the y of the most damaged PD node (if >= threshold)."""
    x = gather_nodes(model, model.nodes.x)
    is_pd = gather_nodes(model, model.nodes.is_pd)
    d = gather_nodes(model, phi)
    path = None
    if model.comm.rank == 0:
        x, d = x[is_pd], d[is_pd]
        dx = model.grid.dx
        col = np.round(x[:, 0] / dx).astype(int)
        path = []
        for c in np.unique(col):
            k = np.flatnonzero(col == c)
            best = k[np.argmax(d[k])]
            if d[best] >= threshold:
                path.append((float(x[best, 0]), float(x[best, 1])))
    return model.comm.bcast(path, root=0)


def chord_length(path) -> float:
    """Distance between the ends of the polyline `path` (m): the crack's length, robust where the
    path steps between the two node rows either side of the crack (its length along the path then
    followed round-off from run to run: 0.243 or 0.235 m, review)."""
    p = np.asarray(path, dtype=float).reshape(-1, 2)
    return float(np.linalg.norm(p[-1] - p[0])) if len(p) > 1 else 0.0


def judge_crack(path, horizon: float) -> dict:
    """The crack must start at the corner and run left across the leg, roughly level with the corner.

    Passes if the damage ridge starts within two horizons of the corner, crosses
    at least 3/4 of the leg's width and stays within 5 cm of the corner's level.
    """
    if not path:
        return {"pass": False, "reason": "no node with damage >= 0.3"}
    p = np.array(path)
    right, left = p[np.argmax(p[:, 0])], p[np.argmin(p[:, 0])]
    starts_at_corner = np.hypot(*(right - CORNER)) <= 2 * horizon + 1e-9
    reaches_left = left[0] <= (1.0 - ACROSS) * CORNER[0] + 1e-9
    level = bool(np.all(np.abs(p[:, 1] - CORNER[1]) <= LEVEL))
    return {
        "pass": bool(starts_at_corner and reaches_left and level),
        "right_end": right.tolist(),
        "left_end": left.tolist(),
        "y_at_left_end": float(left[1]),
        "y_range": [float(p[:, 1].min()), float(p[:, 1].max())],
        "starts_at_corner": bool(starts_at_corner),
        "across_three_quarters_of_the_leg": bool(reaches_left),
        "within_5cm_of_corner_level": level,
    }


def validation(summary: dict) -> dict:
    """Issue 4's pass: the peak within 15 % of the test's, the model's own (reached before the
    crack reached the PD-FEM interface, whose elements never break), and the crack path."""
    checks = {
        f"peak within {100 * PEAK_TOLERANCE:.0f} % of {EXPERIMENT_PEAK[1]:.0f} N": summary["peak_pass"],
        "peak before the PD zone's limits (interface damage, continuum past s0)": peak_stands(summary),
        "crack from the corner across the leg": summary["crack"]["pass"],
    }
    return {"pass": all(checks.values()), "checks": checks}


def parser() -> argparse.ArgumentParser:
    """The command line (tests build their cases from its defaults)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", choices=["coupled", "pd"], default="coupled")
    p.add_argument("--dx", type=positive, default=5e-3, help="grid spacing (m)")
    p.add_argument("--m", type=float, default=3.0, help="horizon factor: delta = m dx")
    p.add_argument("--patch", type=non_negative, default=0.02, help="loading patch width (m); 0: one node")
    p.add_argument("--pd-box", type=float, nargs=4, default=PD_BOX, metavar=("X0", "Y0", "X1", "Y1"))
    p.add_argument("--coarse", type=positive, default=0.025, help="coupled: largest element size (m)")
    p.add_argument(
        "--growth", type=growth_rate, help="coupled: element size increase per unit distance from the band"
    )
    p.add_argument("--u-max", type=positive, default=0.8e-3, help="final load-point displacement (m)")
    p.add_argument("--steps", type=positive_int, default=80)
    p.add_argument("--min-fraction", type=float, default=1.0 / 64, help="smallest step / nominal step")
    p.add_argument("--max-broken", type=int, default=None, help="cut a step breaking more bonds")
    add_output_arguments(p, "results/lpanel")
    p.add_argument(
        "--check",
        action="store_true",
        help=f"exit with status {CHECK_FAILED} if the run misses issue 4's pass (summary.json 'validation')",
    )
    return p


def main(argv=None) -> int:
    p = parser()
    args = p.parse_args(argv)
    refuse_inverted_boxes(p, args, ["pd_box"])
    coupled = args.model == "coupled"
    refuse_inapplicable(
        p, args, [(d, coupled, "with --model coupled") for d in ("pd_box", "coarse", "growth")]
    )
    comm = MPI.COMM_WORLD
    fingerprint = {"demo": "lpanel", "args": computed_arguments(args, "check")}
    out = check_output(args.out, comm, restart=args.restart, fingerprint=fingerprint)

    model, problem, bcs, box = build(args, comm)
    d_exp, F_exp = read_experiment()
    control = StepControl(steps=args.steps, min_fraction=args.min_fraction, max_broken=args.max_broken)
    run = run_steps(
        problem,
        control,
        out,
        reaction="load",
        displacement=lambda lam: lam * args.u_max,
        fingerprint=fingerprint,
        **output_options(args),
    )
    peak, at = run.curve.peak()
    phi = problem.node_damage()
    path = crack_path(model, phi)
    crack = judge_crack(path, model.horizon)
    length, dissipated = chord_length(path), run.curve.records[-1].dissipated
    info = model.summary()
    error = peak / EXPERIMENT_PEAK[1] - 1.0
    summary = {
        "demo": "lpanel",
        "model": args.model,
        "law": problem.law.parameters(),
        "material": {"E": E, "nu": NU, "f_t": FT, "G_F": GF, "thickness": THICKNESS, "plane": model.plane},
        "peak_force": peak,
        "displacement_at_peak": at,
        "experiment": {
            "peak_force": float(F_exp.max()),
            "displacement_at_peak": float(d_exp[np.argmax(F_exp)]),
            "initial_stiffness_kN_per_mm": experiment_stiffness(d_exp, F_exp) * 1e-6,
        },
        "peak_error": error,
        "peak_pass": bool(abs(error) <= PEAK_TOLERANCE),
        "initial_stiffness_kN_per_mm": None,  # below, once the damage run is released
        "fem_stiffness_kN_per_mm": None,
        "crack_path": path,
        "crack": crack,
        # the energy the run spent (the curve's last "dissipated") per unit area of the crack (damage
        # >= 0.3, end to end) against G_F: 1 for a straight crack fully open, no damage beside it
        "dissipated_energy": dissipated,
        "crack_length": length,
        "dissipated_over_GF": dissipated / (GF * THICKNESS * length) if length > 0 else None,
        "n_nodes": info["n_nodes"],
        "n_pd_nodes": info["n_pd_nodes"],
        "n_bonds": info["n_bonds"],
        "n_cells": info["n_cells"],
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
        "dx": args.dx,
        "horizon": model.horizon,
        "patch": args.patch,
        "pd_box": box,
        "u_max": args.u_max,
        "completed": run.ok,
        "failure": run.failure,
        "resumed_from_step": run.resumed_from,
        "wall_time_before_restart_s": run.wall_time_before,
        "files": run.files,
    }
    if not args.no_pictures:
        summary["files"].update(pictures(out, model, problem, run, (d_exp, F_exp), args))
    norm = problem.displacement_norm()
    problem.destroy()
    # The elastic checks solve with their own operator and LU: after the damage run has released
    # its own, so that they do not add to the run's peak memory (memory freed by PETSc and MUMPS
    # mostly stays with the process for reuse, it is not returned to the system).
    k0, k_fem = stiffness(model, bcs), fem_stiffness(model, bcs)
    summary["initial_stiffness_kN_per_mm"] = k0 * 1e-6
    summary["fem_stiffness_kN_per_mm"] = k_fem * 1e-6
    summary["validation"] = check = validation(summary)
    write_json(out / "summary.json", summary, comm)
    if comm.rank == 0:
        missed = [name for name, ok in check["checks"].items() if not ok]
        print(f"validation (issue 4): {'pass' if check['pass'] else 'missed: ' + '; '.join(missed)}")
        print(
            f"peak {peak:.6g} N at {at * 1e3:.4g} mm ({100 * error:+.1f} % vs 7219 N)"
            f"{interface_note(summary, 1e3, 'mm')}; "
            f"k0 {k0 * 1e-6:.1f} kN/mm; crack {'ok' if crack['pass'] else 'NOT ok'}; "
            f"{wall_note(run)}; |u| = {norm:.12e}"
        )
    if not run.ok:
        return 1
    return CHECK_FAILED if args.check and not check["pass"] else 0


def pictures(out, model, problem, run, experiment, args) -> dict:
    cols = run.curve.columns()
    curves = [
        {
            "label": f"{args.model}, dx = {args.dx * 1e3:g} mm, m = {args.m:g}",
            "x": 1e3 * cols["displacement"],
            "y": 1e-3 * cols["reaction"],
        },
        {
            "label": "experiment (Winkler 2001, series A)",
            "x": 1e3 * experiment[0],
            "y": 1e-3 * experiment[1],
            "style": "markers",
        },
    ]
    U = run.curve.records[-1].displacement
    files = {
        "curve_png": plot_curves(
            out / "curve_vs_experiment.png",
            curves,
            "load-point displacement (mm)",
            "load (kN)",
            title="L-shaped panel",
            marks=interface_marks(run, 1e3),
            comm=model.comm,
        ),
        "damage_png": plot_damage(
            model, problem.node_damage(), out / "damage.png", title=f"damage at U = {U * 1e3:.3g} mm"
        ),
        "model_png": plot_model(model, out / "model.png", node=(CORNER[0] - model.grid.dx, CORNER[1])),
        "deformed_png": plot_deformed(model, problem.u, out / "deformed.png", broken=problem.state.broken),
    }
    return {k: str(v) for k, v in files.items()}


if __name__ == "__main__":
    sys.exit(pdc.run_program(main, MPI.COMM_WORLD))
