"""pdcouple performance suite (issue 6): run the cases, print a table, write bench/results.json.

    .venv/bin/python bench/run.py                 # every case, best of 3
    .venv/bin/python bench/run.py --cases plate cantilever --repeat 5
    .venv/bin/python bench/run.py --quick         # smoke run: cheap cases, best of 1
    .venv/bin/python bench/run.py --list

``results.json`` is a list of ``{case, figure, value, unit, target, pass, note,
load, source}``; ``load`` is the number of cores other processes kept busy just before
the case ran (the machine is shared: a load near 1 on 2 cores halves what a
2-rank run can gain), ``source`` the case of ``--cases`` that measured it. Cases
not in ``--cases`` keep their previous entries, so one case can be re-measured
alone. Nothing here is a test: no assertion, no exit status from the targets.

Adding a case is one function ``f(ctx) -> list[Figure]`` decorated with
``@case("name")`` in a module imported below (see :mod:`harness`).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import cantilever_runs  # noqa: E402, F401 - registers cases
import growth  # noqa: E402, F401
import large  # noqa: E402, F401
import lowrank_rows  # noqa: E402, F401
import newton  # noqa: E402, F401
import payoff  # noqa: E402
import plate  # noqa: E402, F401
from harness import BENCH, CASES, Context, Figure, blas_library, case, machine_load  # noqa: E402

_FIELDS = ("case", "figure", "value", "unit", "target", "note")


@case("lpanel", quick=False)
def lpanel(ctx) -> list[Figure]:
    """L-panel coupled (graded FEM) / pure PD: peak, wall time and memory ratios (issue 4)."""
    return [Figure(**{k: f[k] for k in _FIELDS}) for f in payoff.measure(ctx.quick, ctx.repeat)]


def table(figures: list[dict]) -> str:
    rows = [("case", "figure", "value", "unit", "target", "pass", "load")]
    for f in figures:
        v = "n/a" if f["value"] is None else f"{f['value']:.4g}"
        ok = {True: "PASS", False: "FAIL", None: ""}[f["pass"]]
        load = "" if f.get("load") is None else f"{f['load']:.2f}"
        rows.append((f["case"], f["figure"], v, f["unit"], f["target"] or "", ok, load))
    w = [max(len(r[k]) for r in rows) for k in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w[k]) if k < 2 else c.rjust(w[k]) for k, c in enumerate(r)) for r in rows]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", nargs="+", choices=sorted(CASES), help="cases to run (default: all)")
    p.add_argument("--quick", action="store_true", help="cheap cases only, best of 1")
    p.add_argument("--repeat", type=int, help="best of N (default 3, --quick 1)")
    p.add_argument("--out", type=Path, default=BENCH / "results.json")
    p.add_argument("--list", action="store_true", help="list the cases and exit")
    args = p.parse_args(argv)
    if args.list:
        for c in CASES.values():
            print(f"{c.name:<12s} {'' if c.quick else '(not --quick) '}{c.doc}")
        return 0
    names = args.cases or [n for n, c in CASES.items() if c.quick or not args.quick]
    ctx = Context(repeat=args.repeat or (1 if args.quick else 3), quick=args.quick)
    print(f"BLAS: {blas_library()}; best of {ctx.repeat}")
    kept = []
    if args.out.exists():
        # `source`: the registry case that produced a figure (its `case` label may say more).
        kept = [f for f in json.loads(args.out.read_text()) if f.get("source", f["case"]) not in names]
    figures = []
    for name in names:
        load = machine_load()
        print(f"== {name}: {CASES[name].doc} (other processes busy on {load:.2f} cores)", flush=True)
        start = time.perf_counter()
        try:
            got = CASES[name].run(ctx)
        except Exception as err:  # noqa: BLE001 - one failing case must not lose the others
            got = [Figure(name, "case failed", None, "", note=str(err).splitlines()[0][:300])]
            print(err, file=sys.stderr)
        for f in got:
            f.load = round(load, 2) if f.load is None else f.load
        figures += [{**f.as_dict(), "source": name} for f in got]
        print(table([f.as_dict() for f in got]))
        print(f"   ({time.perf_counter() - start:.0f} s)\n", flush=True)
    order = {n: k for k, n in enumerate(CASES)}
    everything = sorted(kept + figures, key=lambda f: order.get(f.get("source", f["case"]), len(order)))
    args.out.write_text(json.dumps(everything, indent=1) + "\n")
    print(table(everything))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
