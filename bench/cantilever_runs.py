"""Demo runs, coupled against pure PD: the pre-cracked cantilever of issue 3 (and issue 4's L-panel).

Each model runs as ``demos/<demo>.py --model coupled|pd --quiet --no-pictures``
in a fresh process (through the worker, which also reports peak memory):
once to warm the form-compilation cache, then N times alternating
coupled / pd so that a change of machine load hits both alike. Figures: the
demo's own ``wall_time_s`` (the load-stepping run: solves, bond breaking,
XDMF fields, checkpoints, curve; not the model build or the imports), the
whole process time, their coupled / pd ratios and peak memory.
"""

from __future__ import annotations

import json
from pathlib import Path

from harness import CACHE, ROOT, Figure, case, load_demo


def run_demo(comm, demo: str, argv: list[str]) -> dict:
    """Worker task: ``main(argv)`` of ``demos/<demo>.py``; its summary.json."""
    status = load_demo(demo).main(argv)
    out = Path(argv[argv.index("--out") + 1])
    summary = json.loads((out / "summary.json").read_text())
    keep = (
        "wall_time_s",
        "peak_force",
        "displacement_at_peak",
        "n_nodes",
        "n_pd_nodes",
        "n_bonds",
        "load_steps",
        "newton_iterations",
        "solves",
        "factorisations",
        "bonds_broken",
    )
    return {"status": status, **{k: summary.get(k) for k in keep}}


def demo_pair(ctx, name: str, demo: Path, time_target=None, memory_target=None, targets=None) -> list[Figure]:
    """Measure coupled and pd runs of a demo; figures of `name`."""
    runs = {"coupled": [], "pd": []}
    argv = lambda m: ["--model", m, "--quiet", "--no-pictures", "--out", str(CACHE / f"{name}_{m}")]  # noqa: E731
    for m in runs:
        ctx.worker("cantilever_runs:run_demo", demo=demo.stem, argv=argv(m))  # warm-up
    for _ in range(ctx.repeat):
        for m in runs:
            runs[m].append(ctx.worker("cantilever_runs:run_demo", demo=demo.stem, argv=argv(m)))
    best = {m: min(r, key=lambda x: x["wall_time_s"]) for m, r in runs.items()}
    proc = {m: min(x["process_s"] for x in r) for m, r in runs.items()}
    rss = {m: min(x["rss_mb"] for x in r) for m, r in runs.items()}
    targets = targets or {}
    f = lambda *a, **k: Figure(name, *a, **k)  # noqa: E731
    out = []
    for m in runs:
        b = best[m]
        walls = ", ".join(f"{x['wall_time_s']:.2f}" for x in runs[m])
        note = (
            f"{b['n_nodes']} nodes, {b['n_pd_nodes']} PD, {b['n_bonds']} bonds; {b['load_steps']} steps, "
            f"{b['newton_iterations']} Newton, {b['solves']} solves, {b['factorisations']} LU; "
            f"peak {b['peak_force']:.0f} N; all runs: {walls} s"
        )
        out.append(f(f"{m}: demo wall_time_s, 1 rank", b["wall_time_s"], "s", targets.get(m), note=note))
        out.append(
            f(f"{m}: whole process", proc[m], "s", note="python start, imports, mesh, model, run, summary")
        )
        out.append(f(f"{m}: peak memory", rss[m], "MB"))
    out.append(
        f(
            "wall time coupled / pd",
            best["coupled"]["wall_time_s"] / best["pd"]["wall_time_s"],
            "",
            time_target,
            note="demo wall_time_s, best of each",
        )
    )
    out.append(f("whole process coupled / pd", proc["coupled"] / proc["pd"], ""))
    out.append(f("peak memory coupled / pd", rss["coupled"] / rss["pd"], "", memory_target))
    return out


@case("cantilever")
def cantilever(ctx) -> list[Figure]:
    """Pre-cracked cantilever dx = 1e-5, PMB: coupled and pure PD wall times and their ratio."""
    return demo_pair(
        ctx,
        "cantilever",
        ROOT / "demos" / "cantilever.py",
        time_target="<= 0.35",
        targets={"coupled": "<= 3", "pd": "<= 10"},
    )


# (label, demo, its arguments): damage runs of the demos' size, coupled
RANK_CASES = [
    ("cantilever coupled", "cantilever", []),
    ("griffith dx = 0.5 mm", "griffith", ["--dx", "0.5e-3", "--a", "0.02025"]),
]


@case("damage ranks", quick=False)
def damage_ranks(ctx) -> list[Figure]:
    """Damage demos on 1 and 2 ranks: wall times and the speed-up (no target; README, Performance)."""
    out = []
    for label, demo, extra in RANK_CASES:
        walls = {}
        for ranks in (1, 2):
            argv = [*extra, "--quiet", "--no-pictures", "--out", str(CACHE / f"ranks_{demo}_{ranks}")]
            ctx.worker("cantilever_runs:run_demo", ranks=ranks, demo=demo, argv=argv)  # warm-up
            runs = [
                ctx.worker("cantilever_runs:run_demo", ranks=ranks, demo=demo, argv=argv)["wall_time_s"]
                for _ in range(ctx.repeat)
            ]
            walls[ranks] = min(runs)
            note = "all runs " + ", ".join(f"{w:.2f}" for w in runs) + " s"
            out.append(
                Figure(
                    "damage ranks",
                    f"{label}: demo wall_time_s, {ranks} rank(s)",
                    walls[ranks],
                    "s",
                    note=note,
                )
            )
        out.append(
            Figure(
                "damage ranks",
                f"{label}: speed-up 1 -> 2 ranks",
                walls[1] / walls[2],
                "",
                note="rank 0 writes every step's output alone; MUMPS's multi-column solves gain nothing",
            )
        )
    return out
