"""How cost grows: against the number of PD nodes at fixed size, and against size at fixed PD fraction.

Square Q4 grid plates (dx = 0.1 mm) with a centred PD square, the
force-controlled plate loading, 1 rank, mesh read to solution (best of N in a
fresh process after a warm-up) and the process's peak memory:

* fixed size: 201 x 201 = 40,401 nodes, PD square of 0 (pure FEM), 21^2,
  41^2, 81^2, 121^2, 161^2 nodes and every node PD (pure PD, no FEM rows);
* fixed PD fraction (PD side = a third of the plate side, ~11% of the nodes):
  101^2, 201^2, 301^2, 401^2 nodes.

Writes ``bench/growth.csv`` and ``bench/growth.png``; the results table gets
the fitted growth exponents and the marginal cost of a PD node.
"""

from __future__ import annotations

import csv

import numpy as np
from harness import BENCH, Figure, case, rectangle_msh
from pipeline import square_plate

NAME = "growth"
FIXED_SIDE = 201
PD_SIDES = (0, 21, 41, 81, 121, 161, FIXED_SIDE)
SIDES = (101, 201, 301, 401)
COLUMNS = (
    "series",
    "nodes",
    "pd_nodes",
    "bonds",
    "total_s",
    "read_s",
    "model_s",
    "operator_s",
    "solve_s",
    "peak_mb",
)


def _point(ctx, series: str, side: int, pd_side: int) -> dict:
    model = "fem" if pd_side == 0 else "pd" if pd_side == side else "coupled"
    params = square_plate(side, pd_side if model == "coupled" else 0)
    msh = rectangle_msh(f"growth_{side}_{pd_side if model == 'coupled' else 0}", **params)
    r = ctx.worker("pipeline:stage_times", msh=str(msh), model=model, repeat=ctx.repeat)
    t = r["times"]
    return {
        "series": series,
        "nodes": r["n_nodes"],
        "pd_nodes": r["n_pd_nodes"],
        "bonds": r["n_bonds"],
        "total_s": t["total"],
        "read_s": t["read"],
        "model_s": t["model"],
        "operator_s": t["operator"],
        "solve_s": t["solve"],
        "peak_mb": r["rss_mb"],
    }


def _plot(rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    a = [r for r in rows if r["series"] == "fixed size"]
    b = [r for r in rows if r["series"] == "fixed fraction"]
    ax = axes[0]
    x = [r["pd_nodes"] for r in a]
    for key, label in (
        ("total_s", "mesh read to solution"),
        ("solve_s", "solve (LU)"),
        ("operator_s", "pattern + matrix"),
    ):
        ax.plot(x, [r[key] for r in a], "o-", label=label)
    ax.set_xlabel(f"PD nodes (of {a[0]['nodes']} nodes)")
    ax.set_ylabel("time (s)")
    twin = ax.twinx()
    twin.plot(x, [r["peak_mb"] for r in a], "s--", color="grey", label="peak memory")
    twin.set_ylabel("peak memory (MB)")
    ax.legend(loc="upper left", fontsize=9)
    ax.set_title("fixed size: cost against PD nodes")
    ax = axes[1]
    x = [r["nodes"] for r in b]
    for key, label in (("total_s", "mesh read to solution"), ("solve_s", "solve (LU)")):
        ax.loglog(x, [r[key] for r in b], "o-", label=label)
    ax.loglog(x, [r["peak_mb"] / 1000 for r in b], "s--", color="grey", label="peak memory (GB)")
    ax.set_xlabel("nodes (PD fraction ~11%)")
    ax.set_ylabel("time (s) / memory (GB)")
    ax.legend(fontsize=9)
    ax.set_title("fixed PD fraction: cost against size")
    fig.tight_layout()
    fig.savefig(BENCH / "growth.png", dpi=110)
    plt.close(fig)


@case(NAME, quick=False)
def growth(ctx) -> list[Figure]:
    """Cost growth: time and memory against PD nodes (fixed size) and against size (fixed fraction)."""
    rows = [_point(ctx, "fixed size", FIXED_SIDE, p) for p in PD_SIDES]
    rows += [_point(ctx, "fixed fraction", s, s // 3) for s in SIDES]
    with open(BENCH / "growth.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows({k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in r.items()} for r in rows)
    _plot(rows)
    a = [r for r in rows if r["series"] == "fixed size"]
    b = [r for r in rows if r["series"] == "fixed fraction"]
    coupled = [r for r in a if 0 < r["pd_nodes"] < r["nodes"]]
    slope_t = np.polyfit([r["pd_nodes"] for r in coupled], [r["total_s"] for r in coupled], 1)[0]
    slope_m = np.polyfit([r["pd_nodes"] for r in coupled], [r["peak_mb"] for r in coupled], 1)[0]
    n, t, m = (np.log([r[k] for r in b]) for k in ("nodes", "total_s", "peak_mb"))
    fem, pd = a[0], a[-1]
    f = lambda *x, **k: Figure(NAME, *x, **k)  # noqa: E731
    return [
        f(
            "time per extra PD node, fixed size",
            slope_t * 1e6,
            "us",
            note=f"{fem['nodes']} nodes; pure FEM {fem['total_s']:.2f} s, pure PD {pd['total_s']:.2f} s; "
            "bench/growth.csv, bench/growth.png",
        ),
        f(
            "memory per extra PD node, fixed size",
            slope_m * 1024,
            "kB",
            note=f"pure FEM {fem['peak_mb']:.0f} MB, pure PD {pd['peak_mb']:.0f} MB",
        ),
        f(
            "time exponent against size, fixed PD fraction",
            float(np.polyfit(n, t, 1)[0]),
            "",
            note=f"time ~ nodes^a over {int(np.exp(n[0]))}..{int(np.exp(n[-1]))} nodes",
        ),
        f(
            "memory exponent against size, fixed PD fraction",
            float(np.polyfit(n, m, 1)[0]),
            "",
            note="peak RSS incl. ~the interpreter and libraries",
        ),
    ]
