"""The pay-off of coupling (issue 4): L-panel, coupled model with graded FEM against pure PD at the same dx.

Pure PD and four coupled models (``VARIANTS``: the demo's PD zone, a tighter
one, the tighter one in a continuum that coarsens twice as fast, and the zone
that ``demos/lpanel_adaptive.py`` grows from the corner) run
over the same load history, each in its own process on one rank, so that its
wall time and peak resident memory are its own, in turn ``repeat`` times (the
fastest run of each counts); for each coupled variant:

* ``peak coupled / pd``: the peak forces, target within 5 %;
* ``wall time coupled / pd``: the demo's ``wall_time_s`` (load stepping only,
  mesh and model set-up excluded), target <= 0.25;
* ``process CPU time coupled / pd`` (set-up included; what other processes on
  a shared machine disturb least);
* ``peak memory coupled / pd``: the processes' maximum resident set sizes,
  whole and above the baseline of the imports (reported, no target);
* and the figures of each run (wall time, memory, node and bond counts).

``measure(quick, repeat)`` returns a list of ``{case, figure, value, unit, target,
pass, note}`` for ``bench/run.py`` (``--repeat``, 3 by default); run standalone it prints them::

    .venv/bin/python bench/payoff.py --repeat 3   # dx = 5 mm (the issue's grid): about 3 min a round
    .venv/bin/python bench/payoff.py --quick      # dx = 10 mm, up to 0.25 mm: about a minute

Nothing here asserts: the machine is shared, and a wall-time ratio measured
while other processes run is only indicative.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "demos" / "lpanel.py"
ADAPTIVE = ROOT / "demos" / "lpanel_adaptive.py"
CASE = "lpanel payoff"
# (dx, final displacement, steps). Full: the demo's defaults (dx = 5 mm, the whole curve to 0.8 mm),
# so the figures are those of the demo runs; quick: dx = 10 mm up to just past the peak (~0.16 mm).
SETTINGS = {True: (1e-2, 0.25e-3, 25), False: (5e-3, 0.8e-3, 80)}
PEAK_TOLERANCE, TIME_TARGET = 0.05, 0.25
# name: (demo, model, extra demo arguments). "coupled": the demo's PD zone [0, 0.28] x [0.20, 0.35];
# "coupled-tight": [0, 0.28] x [0.215, 0.315], 3 cm below and 5 cm above the corner (the computed
# crack lies within 0.245 .. 0.265; the test's meets the left edge a few cm above the corner);
# "coupled-adaptive": demos/lpanel_adaptive.py, the zone grown from the corner where strain and damage
# ask for it (issue 8), inside the same region as the demo's zone; "coupled-graded": the tight zone
# with the continuum coarsening twice as fast (--growth 0.5 instead of about 1/4: 2,240 nodes against
# 2,563; a pure FEM model on that mesh is 1.2 % stiffer, 66.1 against 65.3 kN/mm).
TIGHT = ("--pd-box", "0", "0.215", "0.28", "0.315")
VARIANTS = {
    "coupled": (DEMO, "coupled", ()),
    "coupled-tight": (DEMO, "coupled", TIGHT),
    "coupled-graded": (DEMO, "coupled", (*TIGHT, "--growth", "0.5")),
    "coupled-adaptive": (ADAPTIVE, None, ()),
    "pd": (DEMO, "pd", ()),
}


# The child runs the demo and records its own peak resident memory and CPU time on the way out.
# VmHWM, not ru_maxrss: a child's ru_maxrss also holds the resident size of its parent at the
# fork (Linux keeps the larger of the two address spaces at exec), which raised the import-only
# baseline from 153 to 189 MB when bench/run.py had grown past it in earlier cases.
_PEAK = """
def peak_kb():
    try:
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("VmHWM:"))
    except (OSError, StopIteration):
        import resource
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
"""

_CHILD = (
    _PEAK
    + """
import json, resource, runpy, sys
demo, usage_file = sys.argv[1], sys.argv[2]
sys.argv = [demo] + sys.argv[3:]
try:
    runpy.run_path(demo, run_name="__main__")
finally:
    r = resource.getrusage(resource.RUSAGE_SELF)
    with open(usage_file, "w") as f:
        json.dump({"max_rss_kb": peak_kb(), "cpu_s": r.ru_utime + r.ru_stime}, f)
"""
)


# What every run holds before it builds anything: Python, dolfinx, PETSc, MPI, pdcouple and the demo.
_BASELINE = (
    _PEAK
    + """
import runpy, sys
runpy.run_path(sys.argv[1])  # imports only: the demo's main() runs under __main__ alone
print(peak_kb())
"""
)


def baseline_rss() -> float | None:
    """Max RSS (MB) of a process that imports the demo and everything it uses, and stops."""
    done = subprocess.run(
        [sys.executable, "-c", _BASELINE, str(DEMO)], capture_output=True, text=True, cwd=ROOT
    )
    try:
        return int(done.stdout.strip().splitlines()[-1]) / 1024.0
    except (ValueError, IndexError):
        return None


def run(
    model: str | None, quick: bool, out: Path, timeout: float = 3600.0, extra: tuple = (), demo: Path = DEMO
) -> dict:
    """One run of `demo` (``--model model`` unless None) in a child process: summary, times, max RSS (MB)."""
    dx, u_max, steps = SETTINGS[quick]
    out.mkdir(parents=True, exist_ok=True)
    usage_file = out / "usage.json"
    argv = [
        sys.executable,
        "-c",
        _CHILD,
        str(demo),
        str(usage_file),
        *(("--model", model) if model else ()),
        "--dx",
        str(dx),
        "--u-max",
        str(u_max),
        "--steps",
        str(steps),
        "--quiet",
        "--no-pictures",
        "--out",
        str(out),
        *extra,
    ]
    t0 = time.perf_counter()
    try:
        done = subprocess.run(argv, capture_output=True, text=True, cwd=ROOT, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:.0f} s"}
    elapsed = time.perf_counter() - t0
    if done.returncode != 0 or not (out / "summary.json").exists():
        tail = " | ".join((done.stderr or done.stdout).strip().splitlines()[-3:])
        return {"error": f"exit status {done.returncode}: {tail}"}
    summary = json.loads((out / "summary.json").read_text())
    summary["process_s"] = elapsed
    usage = json.loads(usage_file.read_text()) if usage_file.exists() else {}
    summary["rss_mb"] = usage["max_rss_kb"] / 1024.0 if usage else None
    summary["cpu_s"] = usage.get("cpu_s")
    return summary


def measure(quick: bool, repeat: int = 1) -> list[dict]:
    """Run pure PD and every coupled variant `repeat` times, in turn; figures of the fastest runs.

    The variants alternate, so that a change of machine speed (it drifts by tens of percent here)
    hits all of them alike; each figure is that variant's fastest run, its peak memory the least.
    """
    dx = SETTINGS[quick][0]
    runs = {name: [] for name in VARIANTS}
    with tempfile.TemporaryDirectory(prefix="pdcouple_payoff_") as tmp:
        for _ in range(max(int(repeat), 1)):
            for name, (demo, model, extra) in VARIANTS.items():
                runs[name].append(run(model, quick, Path(tmp) / name, extra=extra, demo=demo))
    results = {name: _fastest(r) for name, r in runs.items()}
    case = f"{CASE} dx = {dx * 1e3:g} mm"
    out = []
    for name, r in results.items():
        problem = r.get("error") or r.get("failure")  # the process failed, or the run stopped early
        if problem:
            out.append(_figure(case, f"{name}: run", None, "", None, note=problem))
            continue
        note = (
            f"{r['n_nodes']} nodes, {r['n_pd_nodes']} PD, {r['n_bonds']} bonds; {r['load_steps']} steps, "
            f"{r['newton_iterations']} Newton, {r['factorisations']} LU; peak {r['peak_force']:.0f} N "
            f"at {r['displacement_at_peak'] * 1e3:.3f} mm; {_fem(r)}all runs "
            + ", ".join(f"{w:.1f}" for w in r["walls"])
            + " s"
        )
        out.append(
            _figure(case, f"{name}: wall time (load stepping, 1 rank)", r["wall_time_s"], "s", None, note)
        )
        out.append(_figure(case, f"{name}: process CPU time", r["cpu_s"], "s", None, "set-up included"))
        out.append(_figure(case, f"{name}: peak memory", r["rss_mb"], "MB", None))
        out.append(_figure(case, f"{name}: peak force", r["peak_force"], "N", None))
    p = results["pd"]
    if p.get("error") or p.get("failure"):
        return out
    base = baseline_rss()
    if base:
        out.append(_figure(case, "baseline memory (imports only)", base, "MB", None))
    for name in VARIANTS:
        c = results[name]
        if name == "pd" or c.get("error") or c.get("failure"):
            continue
        out += _ratios(case, name, c, p, base)
    return out


def _fem(r: dict) -> str:
    """The stiffness of a pure FEM model on the run's mesh (the continuum's accuracy), if written."""
    k = r.get("fem_stiffness_kN_per_mm")
    return f"pure FEM on this mesh {k:.1f} kN/mm; " if k and r.get("n_pd_nodes") != r.get("n_nodes") else ""


def _fastest(runs: list[dict]) -> dict:
    """The run with the least wall time (peak memory: the least of all), or the first failure."""
    ok = [r for r in runs if not (r.get("error") or r.get("failure"))]
    if not ok:
        return runs[0]
    best = dict(min(ok, key=lambda r: r["wall_time_s"]))
    rss = [r["rss_mb"] for r in ok if r["rss_mb"]]
    best["rss_mb"] = min(rss) if rss else None
    best["walls"] = [r["wall_time_s"] for r in ok]
    return best


def _ratios(case: str, name: str, c: dict, p: dict, base: float | None) -> list[dict]:
    ratio = c["peak_force"] / p["peak_force"]
    t = c["wall_time_s"] / p["wall_time_s"]
    out = [
        _figure(
            case,
            f"peak {name} / pd",
            ratio,
            "",
            f"within {PEAK_TOLERANCE:.0%}",
            passed=abs(ratio - 1.0) <= PEAK_TOLERANCE,
        ),
        _figure(case, f"wall time {name} / pd", t, "", f"<= {TIME_TARGET}", passed=t <= TIME_TARGET),
    ]
    if c["cpu_s"] and p["cpu_s"]:
        out.append(
            _figure(
                case,
                f"process CPU time {name} / pd",
                c["cpu_s"] / p["cpu_s"],
                "",
                None,
                note="less sensitive to other processes on a shared machine than wall time",
            )
        )
    if c["rss_mb"] and p["rss_mb"]:
        if base:
            out.append(
                _figure(
                    case,
                    f"peak memory above baseline {name} / pd",
                    (c["rss_mb"] - base) / (p["rss_mb"] - base),
                    "",
                    None,
                    note="what the model and the run add to the imports",
                )
            )
        out.append(
            _figure(
                case,
                f"peak memory {name} / pd",
                c["rss_mb"] / p["rss_mb"],
                "",
                None,
                note="whole processes, imports included",
            )
        )
    return out


def _figure(case, figure, value, unit, target, note="", passed=None) -> dict:
    return {
        "case": case,
        "figure": figure,
        "value": value,
        "unit": unit,
        "target": target,
        "pass": passed,
        "note": note,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="dx = 10 mm instead of 5 mm")
    p.add_argument("--repeat", type=int, default=1, help="runs of every variant, in turn; the fastest counts")
    p.add_argument("--json", type=Path, help="also write the figures to this file")
    args = p.parse_args(argv)
    figures = measure(args.quick, args.repeat)
    for f in figures:
        v = "n/a" if f["value"] is None else f"{f['value']:.4g}"
        ok = {True: "PASS", False: "FAIL", None: ""}[f["pass"]]
        print(f"{f['figure']:<48s} {v:>10s} {f['unit']:<3s} {f['target'] or '':<12s} {ok:<5s} {f['note']}")
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
