"""Rebuild the README's pictures in docs/img from demo results (``make pictures`` runs the demos first).

Reads the run directories under ``--results`` (default ``results/``) that ``make pictures``
fills, draws the comparisons the README shows and copies the demos' own pictures:

* ``cantilever_curve.png``: coupled and pure PD load-displacement curves, thesis peak;
* ``cantilever_damage.png``, ``cantilever_energy.png``: the coupled run's damage map and energies
  (its ``damage.png`` and ``energy.png``);
* ``equilibrium.png``: the equilibrium demo's out-of-balance plot;
* ``lpanel_curve.png``: L-panel curves against Winkler's experiment, ``lpanel_damage.png``,
  ``lpanel_adaptive_zone.png`` (the adaptive zone's final extent);
* ``3pb_curve.png``: three-point bending, coupled and pure PD, ``3pb_damage.png``;
* ``griffith_curve.png``: Griffith's crack at m = 4 and 3 against LEFM, ``griffith_damage.png``.

A run directory that is missing is skipped with a message.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import numpy as np

from pdcouple.io import read_csv
from pdcouple.plot import plot_curves

ROOT = Path(__file__).resolve().parents[1]
IMG = ROOT / "docs" / "img"
WINKLER = ROOT / "demos" / "data" / "winkler_lpanel_series_A.csv"


def curve(run: Path, scale_x: float = 1.0, scale_y: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Displacement and reaction columns of a run's curve.csv."""
    data = read_csv(run / "curve.csv")
    return scale_x * data["displacement"], scale_y * data["reaction"]


def line(label: str, run: Path, **scale) -> dict:
    x, y = curve(run, **scale)
    return {"label": label, "x": x, "y": y}


def cantilever(res: Path) -> None:
    curves = [line("coupled (PD strip, Q4 elsewhere)", res / "cantilever", scale_x=1e6)]
    if (res / "cantilever_pd").exists():
        curves.append(line("pure PD", res / "cantilever_pd", scale_x=1e6) | {"style": "dashed"})
    curves.append({"label": "thesis peak, pure PD", "x": [0.65], "y": [1650.0], "style": "markers"})
    plot_curves(
        IMG / "cantilever_curve.png",
        curves,
        "load-point displacement U (µm)",
        "reaction at the top loaded nodes (N)",
        title="pre-cracked cantilever, PMB, dx = 10 µm",
        csv=False,
    )
    shutil.copy(res / "cantilever" / "damage.png", IMG / "cantilever_damage.png")
    shutil.copy(res / "cantilever" / "energy.png", IMG / "cantilever_energy.png")


def lpanel(res: Path) -> None:
    runs = [
        ("lpanel", "coupled, dx = 5 mm, m = 3, 20 mm patch"),
        ("lpanel_m7", "coupled, dx = 10 mm, m = 7, 5 mm patch"),
    ]
    curves = [line(label, res / name, scale_x=1e3) for name, label in runs if (res / name).exists()]
    test = read_csv(WINKLER)
    curves.append(
        {
            "label": "experiment (Winkler 2001, series A)",
            "x": test["displacement_mm"],
            "y": test["load_N"],
            "style": "markers",
        }
    )
    plot_curves(
        IMG / "lpanel_curve.png",
        curves,
        "load-point displacement (mm)",
        "load (N)",
        title="L-shaped panel",
        csv=False,
    )
    shutil.copy(res / "lpanel" / "damage.png", IMG / "lpanel_damage.png")
    if (res / "lpanel_adaptive").exists():
        shutil.copy(res / "lpanel_adaptive" / "zone.png", IMG / "lpanel_adaptive_zone.png")


def three_point_bending(res: Path) -> None:
    # curve.csv holds the vertical reaction at the loaded nodes: negative for a downward load
    curves = [line("coupled (PD strip)", res / "3pb", scale_x=1e3, scale_y=-1.0)]
    if (res / "3pb_pd").exists():
        curves.append(line("pure PD", res / "3pb_pd", scale_x=1e3, scale_y=-1.0) | {"style": "dashed"})
    plot_curves(
        IMG / "3pb_curve.png",
        curves,
        "load-point deflection (mm)",
        "load, downward (N)",
        title="notched beam in three-point bending, bilinear bonds",
        csv=False,
    )
    shutil.copy(res / "3pb" / "damage.png", IMG / "3pb_damage.png")


def griffith(res: Path) -> None:
    """Remote stress over LEFM's critical stress against the grip displacement over LEFM's."""
    import json

    curves = []
    for name, label in [("griffith", "coupled, m = 4"), ("griffith_m3", "coupled, m = 3")]:
        if not (res / name).exists():
            continue
        s = json.loads((res / name / "summary.json").read_text())
        g = s["geometry"]
        x, y = curve(res / name, scale_x=1.0 / g["u_critical"], scale_y=1.0 / (g["width"] * g["sigma_c"]))
        end = s["interface_damage_at_displacement"]  # beyond it the intact elements carry the load
        keep = x <= (np.inf if end is None else end / g["u_critical"] * (1 + 1e-9))
        curves.append({"label": label, "x": x[keep], "y": y[keep]})
    curves.append(
        {
            "label": "LEFM (Griffith, Feddersen)",
            "x": [0.0, max(c["x"].max() for c in curves)],
            "y": [1.0, 1.0],
            "style": "dashed",
        }
    )
    plot_curves(
        IMG / "griffith_curve.png",
        curves,
        "grip displacement / LEFM's at the critical stress",
        "remote stress / LEFM's critical stress",
        title="centre crack in a plate, PMB bonds (to where the crack reaches the PD-FEM interface)",
        csv=False,
    )
    shutil.copy(res / "griffith" / "damage.png", IMG / "griffith_damage.png")


def equilibrium(res: Path) -> None:
    pngs = sorted((res / "equilibrium").glob("*.png"))
    shutil.copy(pngs[0], IMG / "equilibrium.png")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--results", type=Path, default=ROOT / "results")
    args = p.parse_args(argv)
    IMG.mkdir(parents=True, exist_ok=True)
    for make, needs in [
        (cantilever, "cantilever"),
        (lpanel, "lpanel"),
        (three_point_bending, "3pb"),
        (griffith, "griffith"),
        (equilibrium, "equilibrium"),
    ]:
        if not (args.results / needs).exists():
            print(f"skipped {make.__name__}: {args.results / needs} missing", file=sys.stderr)
            continue
        make(args.results)
        print(f"{make.__name__}: done")
    return 0


if __name__ == "__main__":
    sys.exit(main())
