"""Machinery of the performance suite: figures, the case registry, workers, timers, machine load.

A *case* is one function ``f(ctx) -> list[Figure]`` registered with :func:`case`.
It runs in the orchestrator (``bench/run.py``) and does its measuring in worker
processes (:meth:`Context.worker`): a fresh process per measurement keeps peak
memory figures honest (the high-water mark is per process, :func:`peak_rss_mb`) and
lets a case run under ``mpirun``. A worker task is a function
``task(comm, **params) -> dict`` in a module of this directory, called as
``bench/worker.py module:task '{json params}'``.

Timings are best of ``ctx.repeat`` runs (after one warm-up where it matters).
The machine is shared: :func:`machine_load` records what else was running
just before each case, and the tables carry it.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path

BENCH = Path(__file__).resolve().parent
ROOT = BENCH.parent
CACHE = BENCH / ".cache"
PYTHON = ROOT / ".venv" / "bin" / "python"
RESULT_TAG = "BENCH-RESULT "
MPI_ENV = {
    "OMPI_ALLOW_RUN_AS_ROOT": "1",
    "OMPI_ALLOW_RUN_AS_ROOT_CONFIRM": "1",
    "OMPI_MCA_rmaps_base_oversubscribe": "1",
}


# --- figures and the registry ---------------------------------------------------------
@dataclass
class Figure:
    """One measured figure: ``value`` in ``unit`` against ``target``.

    ``target`` is ``"<= 2"``, ``">= 1.5"``, ``"within 5%"`` (a ratio near 1) or None.
    """

    case: str
    figure: str
    value: float | None
    unit: str
    target: str | None = None
    note: str = ""
    load: float | None = None  # busy cores (other processes) just before the case

    @property
    def passed(self) -> bool | None:
        if self.target is None or self.value is None:
            return None
        op, limit = self.target.split()
        if op == "within":  # a ratio within limit % of 1
            return abs(self.value - 1.0) <= float(limit.rstrip("%")) / 100.0
        return self.value <= float(limit) if op == "<=" else self.value >= float(limit)

    def as_dict(self) -> dict:
        d = asdict(self)
        d["pass"] = self.passed
        return {k: d[k] for k in ("case", "figure", "value", "unit", "target", "pass", "note", "load")}


@dataclass
class Case:
    name: str
    run: Callable
    quick: bool
    doc: str


CASES: dict[str, Case] = {}


def case(name: str, quick: bool = True):
    """Register ``f(ctx) -> list[Figure]`` as a bench case (``quick=False``: skipped by ``--quick``)."""

    def register(f):
        CASES[name] = Case(name, f, quick, (f.__doc__ or "").strip().splitlines()[0])
        return f

    return register


# --- running workers ------------------------------------------------------------------
@dataclass
class Context:
    """What a case gets: repetitions, quick mode and a way to run worker tasks."""

    repeat: int = 3
    quick: bool = False
    timeout: float = 900.0
    log: Callable[[str], None] = print
    runs: list = field(default_factory=list)

    def worker(self, task: str, ranks: int = 1, **params) -> dict:
        """Run ``bench/worker.py task params`` (under mpirun for ranks > 1); its result dict.

        Adds ``process_s``: wall time of the whole process seen from outside.
        """
        cmd = [str(PYTHON), str(BENCH / "worker.py"), task, json.dumps(params)]
        if ranks > 1:
            cmd = ["mpirun", "-n", str(ranks), *cmd]
        env = {**os.environ, **MPI_ENV}
        start = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=self.timeout, env=env, cwd=ROOT)
        elapsed = time.perf_counter() - start
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith(RESULT_TAG)]
        if proc.returncode != 0 or not lines:
            tail = "\n".join((proc.stdout + proc.stderr).splitlines()[-25:])
            raise RuntimeError(
                f"worker {task} {params} on {ranks} rank(s) failed ({proc.returncode}):\n{tail}"
            )
        result = json.loads(lines[-1][len(RESULT_TAG) :])
        result["process_s"] = elapsed
        self.runs.append({"task": task, "ranks": ranks, "params": params, "result": result})
        return result

    def command(self, cmd: list[str]) -> float:
        """Run a command (cwd = repository root); its wall time in seconds."""
        start = time.perf_counter()
        proc = subprocess.run(
            cmd, capture_output=True, text=True, timeout=self.timeout, env={**os.environ, **MPI_ENV}, cwd=ROOT
        )
        elapsed = time.perf_counter() - start
        if proc.returncode != 0:
            tail = "\n".join((proc.stdout + proc.stderr).splitlines()[-25:])
            raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{tail}")
        return elapsed


# --- timing helpers (inside workers) --------------------------------------------------
def best_of(n: int, f: Callable[[], object]) -> tuple[float, list[float]]:
    """Best and all wall times of n calls of f."""
    times = []
    for _ in range(n):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return min(times), times


class Probe:
    """Wall time spent in chosen functions, by label, while :meth:`watch` is active.

    Patches the attributes for the duration only, so the package is measured
    as it is, without timing code in it.
    """

    def __init__(self):
        self.times: dict[str, float] = {}

    @contextmanager
    def watch(self, *targets: tuple[object, str, str]):
        """targets: (owner object or class, attribute name, label)."""
        saved = []
        for owner, name, label in targets:
            original = getattr(owner, name)
            saved.append((owner, name, original))
            setattr(owner, name, self._wrap(original, label))
        try:
            yield self
        finally:
            for owner, name, original in reversed(saved):
                setattr(owner, name, original)

    def _wrap(self, f, label):
        def timed(*args, **kwargs):
            t = time.perf_counter()
            try:
                return f(*args, **kwargs)
            finally:
                self.times[label] = self.times.get(label, 0.0) + time.perf_counter() - t

        return timed


def peak_rss_mb() -> float:
    """High-water mark of this process's resident memory (MB).

    VmHWM where Linux has it: ``ru_maxrss`` of a child also holds the resident
    size its parent had when it forked (Linux keeps the larger of the old and
    the new address space at exec), so a small worker of a large orchestrator
    would report the orchestrator's size.
    """
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def load_demo(name: str):
    """Import ``demos/<name>.py`` (its case definitions), as ``tests/_support.py`` does."""
    sys.path.insert(0, str(ROOT / "tests"))
    try:
        from _support import load_demo as load
    finally:
        sys.path.pop(0)
    return load(name)


# --- machine --------------------------------------------------------------------------
def _cpu_jiffies() -> tuple[int, int]:
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:]]
    idle = v[3] + v[4]
    return sum(v) - idle, sum(v)


def machine_load(seconds: float = 1.0) -> float:
    """Busy cores over the next `seconds` (nothing of ours runs meanwhile: the others' load)."""
    b0, t0 = _cpu_jiffies()
    time.sleep(seconds)
    b1, t1 = _cpu_jiffies()
    return (os.cpu_count() or 1) * (b1 - b0) / max(t1 - t0, 1)


def blas_library() -> str:
    """Which BLAS libblas.so.3 resolves to (the LU factorisation depends on it)."""
    try:
        return os.path.realpath("/etc/alternatives/libblas.so.3-x86_64-linux-gnu")
    except OSError:
        return "unknown"


# --- meshes ---------------------------------------------------------------------------
def rectangle_msh(name: str, **params) -> Path:
    """``meshes/rectangle.py`` written once to ``bench/.cache/<name>.msh`` (keyed by the parameters).

    Binary ``.msh``: gmsh parses the million-node plate's file in 0.09 s against 0.85 s as text.
    """
    CACHE.mkdir(exist_ok=True)
    key = json.dumps({**params, "format": "binary"}, sort_keys=True)  # the stamp: regenerate text files
    path = CACHE / f"{name}.msh"
    stamp = path.with_suffix(".json")
    if path.exists() and stamp.exists() and stamp.read_text() == key:
        return path
    script = str(ROOT / "meshes" / "rectangle.py")
    code = (
        "import gmsh, json, runpy, sys\n"
        "gmsh.initialize(); gmsh.option.setNumber('General.Terminal', 0)\n"
        f"runpy.run_path({script!r})['build'](gmsh, **json.loads(sys.argv[1]))\n"
        "gmsh.option.setNumber('Mesh.Binary', 1); gmsh.write(sys.argv[2]); gmsh.finalize()\n"
    )
    built = json.dumps(params, sort_keys=True)
    subprocess.run([str(PYTHON), "-c", code, built, str(path)], check=True, cwd=ROOT, capture_output=True)
    stamp.write_text(key)
    return path
