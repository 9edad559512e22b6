"""Results on disk and on screen: JSON and CSV tables, gathers, progress.

(The XDMF fields of a run are :mod:`pdcouple.fields`.)

* :func:`write_json` and :func:`write_csv` write on rank 0 only and atomically
  (temporary file in the same directory, then ``os.replace``): a reader never
  sees half a file, a crash never leaves one.
* :func:`gather_nodes`, :func:`gather_mesh` and :func:`gather_bonds` collect
  distributed data on rank 0 in global node order (for pictures and tables).
* :class:`Progress` prints one line per load step on rank 0.
"""

from __future__ import annotations

import csv
import json
import math
import os
import sys
import tempfile
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from io import StringIO
from pathlib import Path
from typing import IO

import numpy as np

from . import _dolfinx as dfx
from .errors import PdcoupleError, raise_on_all

# element kinds written with every step and used by the pictures
FEM, HYBRID, PD_CELL = 0, 1, 2
ELEMENT_KINDS = {FEM: "FEM element", HYBRID: "hybrid element (FEM touching PD nodes)", PD_CELL: "PD cell"}


# --- atomic files ---------------------------------------------------------------------
def atomic_write(path: str | os.PathLike, write: Callable[[str], None]) -> Path:
    """Call ``write(tmp)`` on a temporary path beside `path`, then move it into place.

    The temporary name keeps the suffix of `path` (writers that pick the format
    from it keep working); it is removed if `write` fails.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}")
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes files private
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def run_on_root(comm, work: Callable[[], None], what: str) -> None:
    """Run `work` on rank 0; its failure is raised on every rank."""
    message = None
    if comm is None or comm.rank == 0:
        try:
            work()
        except Exception as err:  # noqa: BLE001 - reported to every rank below
            message = f"{what}: {type(err).__name__}: {err}"
    if comm is None or comm.size == 1:
        if message is not None:
            raise PdcoupleError(message)
        return
    message = comm.bcast(message, root=0)
    if message is not None:
        raise PdcoupleError(message)


def to_builtin(value):
    """Plain Python objects for JSON: numpy scalars and arrays, paths, non-finite floats -> None."""
    if isinstance(value, Mapping):
        return {str(k): to_builtin(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return to_builtin(value.tolist())
    if isinstance(value, (list, tuple)):
        return [to_builtin(v) for v in value]
    if isinstance(value, np.generic):
        return to_builtin(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    return value


def write_json(path: str | os.PathLike, data: Mapping, comm) -> Path:
    """Write `data` as indented JSON on rank 0 (collective: call on every rank).

    numpy scalars and arrays become numbers and lists; NaN and infinities
    become ``null`` (strict JSON).
    """
    path = Path(path)

    def work():
        text = json.dumps(to_builtin(data), indent=2, allow_nan=False) + "\n"
        atomic_write(path, lambda tmp: Path(tmp).write_text(text))

    run_on_root(comm, work, f"cannot write {path}")
    return path


def write_csv(
    path: str | os.PathLike,
    columns: Mapping[str, Sequence],
    comm,
    header: str | Sequence[str] | None = None,
) -> Path:
    """Write named columns as CSV on rank 0 (collective: call on every rank).

    Args:
        path: the file.
        columns: name -> 1D values; shorter columns are padded with empty cells.
        comm: communicator (``None`` writes from the calling process).
        header: text written first as ``# `` comment lines (units, provenance).
            Read such a file with :func:`read_csv`, ``pandas.read_csv(path,
            comment="#")`` or ``numpy.genfromtxt(path, delimiter=",", names=True,
            skip_header=k)`` (k comment lines; genfromtxt would take the first one
            for the names).
    """
    return CsvLog(path, header).write(columns, comm)


class CsvLog:
    """A CSV file rewritten as its columns grow: each write formats only the rows added since the last.

    For per-step logs such as ``curve.csv``: formatting every earlier row again
    at every step made a step cost more the longer the run. Columns must grow
    together and rows before the last do not change (fewer rows, other columns or
    another last row start the file again); the file is replaced
    atomically at each write, as :func:`write_csv` does. Format and arguments
    are those of :func:`write_csv`.
    """

    def __init__(self, path: str | os.PathLike, header: str | Sequence[str] | None = None):
        self.path, self.header = Path(path), header
        lines = [] if header is None else [header] if isinstance(header, str) else list(header)
        self._head = "".join(f"# {part}\n" for line in lines for part in (str(line).splitlines() or [""]))
        self._names: list[str] | None = None
        self._rows: list[str] = []

    def write(self, columns: Mapping[str, Sequence], comm) -> Path:
        cols = {str(k): np.asarray(v).ravel() for k, v in columns.items()}

        def line(r: int) -> str:
            return _csv_line([_cell(v[r]) if r < len(v) else "" for v in cols.values()])

        def work():
            names, n = list(cols), max((len(v) for v in cols.values()), default=0)
            done = len(self._rows) - 1  # data rows already formatted
            # Other columns, fewer rows or another last row (a curve replaced): start again.
            if names != self._names or n < done or (done > 0 and line(done - 1) != self._rows[-1]):
                self._names, self._rows = names, [_csv_line(names)]
            self._rows.extend(line(r) for r in range(len(self._rows) - 1, n))
            text = self._head + "".join(self._rows)
            atomic_write(self.path, lambda tmp: Path(tmp).write_text(text, newline=""))

        run_on_root(comm, work, f"cannot write {self.path}")
        return self.path


def _csv_line(cells: Sequence[str]) -> str:
    out = StringIO()
    csv.writer(out).writerow(cells)
    return out.getvalue()


def read_csv(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Columns of a numeric CSV file written by :func:`write_csv` (``#`` comment lines first).

    Empty cells (padding of shorter columns) read as NaN.
    """
    lines = [ln for ln in Path(path).read_text().splitlines() if ln and not ln.startswith("#")]
    rows = list(csv.reader(lines))
    if not rows:
        raise PdcoupleError(f"{path}: no header line")
    names, body = rows[0], rows[1:]
    return {
        name: np.array([float(r[k]) if k < len(r) and r[k] else np.nan for r in body])
        for k, name in enumerate(names)
    }


def _cell(v) -> str:
    if v is None:  # a missing value (equilibrium.csv said "None"): an empty cell, NaN for read_csv
        return ""
    if isinstance(v, (float, np.floating)):
        return "" if not np.isfinite(v) else repr(float(v))
    if isinstance(v, (np.integer, np.bool_)):
        return str(v.item())
    return str(v)


# --- gathers on rank 0 ----------------------------------------------------------------
def _owned(model, values, name: str = "values") -> np.ndarray:
    nodes = model.nodes
    v = np.asarray(values)
    if v.ndim == 0 or len(v) not in (nodes.n_local, nodes.n_owned):
        got = "a scalar" if v.ndim == 0 else f"{len(v)} entries"
        raise PdcoupleError(
            f"{name} has {got}; a node field needs one entry per local node "
            f"({nodes.n_local}, owned first then ghosts) or per owned node ({nodes.n_owned})"
        )
    return v[: nodes.n_owned]


def gather_arrays(comm, *arrays: np.ndarray) -> tuple[np.ndarray, ...] | None:
    """Every rank's arrays concatenated in rank order, on rank 0 (None elsewhere; collective)."""
    parts = comm.gather(arrays, root=0)
    if comm.rank != 0:
        return None
    return tuple(np.concatenate([p[k] for p in parts]) for k in range(len(arrays)))


def gather_nodes(model, values, root: int = 0) -> np.ndarray | None:
    """Gather a node field to `root` in global node order (collective).

    Args:
        model: the :class:`~pdcouple.model.CoupledModel`.
        values: (n_local, ...) or (n_owned, ...) values; a dolfinx Function on
            ``model.V`` gives its (n, 2) node displacements.

    Returns:
        (n_nodes, ...) array on `root`, ``None`` on the other ranks.
    """
    if isinstance(values, dfx.Function):
        values = node_values(model, values)
    message = None
    try:
        v = _owned(model, values)
    except PdcoupleError as err:
        message, v = str(err), None
    raise_on_all(model.comm, message)
    g = model.nodes.global_index[: model.nodes.n_owned]
    comm = model.comm
    parts = [(g, v)] if comm.size == 1 else comm.gather((g, v), root=root)
    if comm.rank != root:
        return None
    out = np.empty((model.n_nodes,) + v.shape[1:], dtype=v.dtype)
    for gi, vi in parts:
        out[gi] = vi
    return out


def node_values(model, u) -> np.ndarray:
    """(n_local, 2) node displacements of a dolfinx Function on ``model.V``."""
    return dfx.function_array(u).reshape(-1, 2)[: model.nodes.n_local].copy()


def element_kinds(model) -> np.ndarray:
    """Kind of every local cell: FEM (0), hybrid FEM touching PD nodes (1), PD cell (2)."""
    pd_nodes = model.nodes.is_pd[model.nodes.cells]
    kind = np.full(len(pd_nodes), FEM, dtype=np.int32)
    kind[pd_nodes.any(axis=1)] = HYBRID
    kind[pd_nodes.all(axis=1)] = PD_CELL
    return kind


@dataclass
class MeshData:
    """The whole mesh on one rank, in global node numbers.

    Attributes:
        x: (n_nodes, 2) coordinates.
        cells: (n_cells, k) global nodes of each cell (dolfinx vertex order).
        cell_type: ``"triangle"`` or ``"quadrilateral"``.
        is_pd: (n_nodes,) PD label.
        kind: (n_cells,) element kind (FEM 0, hybrid 1, PD cell 2).
        dx: PD grid spacing (``None`` for pure FEM).
        horizon: delta (``None`` for pure FEM).
    """

    x: np.ndarray
    cells: np.ndarray
    cell_type: str
    is_pd: np.ndarray
    kind: np.ndarray
    dx: float | None
    horizon: float | None

    @property
    def n_nodes(self) -> int:
        return len(self.x)


def gather_mesh(model, root: int = 0) -> MeshData | None:
    """Gather nodes, owned cells and labels on `root` (collective)."""
    nodes = model.nodes
    x, is_pd = gather_nodes(model, nodes.x, root), gather_nodes(model, nodes.is_pd, root)
    n_cells = dfx.num_owned(model.domain.mesh, 2)
    cells = nodes.global_index[nodes.cells[:n_cells]]
    kind = element_kinds(model)[:n_cells]
    comm = model.comm
    parts = [(cells, kind)] if comm.size == 1 else comm.gather((cells, kind), root=root)
    if comm.rank != root:
        return None
    grid = model.grid
    return MeshData(
        x,
        np.concatenate([p[0] for p in parts]),
        model.domain.cell_type,
        is_pd,
        np.concatenate([p[1] for p in parts]),
        grid.dx if grid else None,
        model.horizon if grid else None,
    )


@dataclass
class BondData:
    """Directed bonds on one rank: global end nodes and the intact flag."""

    i: np.ndarray
    j: np.ndarray
    intact: np.ndarray

    @property
    def n_bonds(self) -> int:
        return len(self.i)


def gather_bonds(model, intact=None, root: int = 0) -> BondData | None:
    """Gather the bonds (global i, j) and optionally their intact mask on `root` (collective)."""
    fam = model.family
    if fam is None:
        i = j = np.zeros(0, dtype=np.int64)
    else:
        i, j = fam.global_index[fam.i], fam.global_index[fam.j]
    ok = np.ones(len(i), dtype=bool) if intact is None else np.asarray(intact, dtype=bool)
    raise_on_all(
        model.comm,
        None if len(ok) == len(i) else f"intact mask has {len(ok)} entries for {len(i)} local bonds",
    )
    comm = model.comm
    parts = [(i, j, ok)] if comm.size == 1 else comm.gather((i, j, ok), root=root)
    if comm.rank != root:
        return None
    return BondData(*(np.concatenate([p[k] for p in parts]) for k in range(3)))


# --- progress -------------------------------------------------------------------------
RECENT_STEPS = 10  # steps whose rate estimates the time left (Progress)
BUSY_EVERY = 10.0  # s without a line after which a step being solved prints one (Progress.busy)


class Progress:
    """One line per load step on rank 0: load, reaction, bonds broken, Newton iterations, times.

    The time left is estimated from the load still to apply at the median rate of the last
    :data:`RECENT_STEPS` steps, or at the mean rate since the start until that many steps
    were printed (after a restart too: its first step pays for the set-up). Past a peak,
    where steps are cut and damage relaxed, steps take longer: the mean rate of the whole
    run kept promising seconds for many minutes; one slow step among fast ones does not
    set the median.

    Args:
        comm: communicator (lines are printed by its rank 0).
        target: final load (for the estimated time left); ``None`` for none.
        quiet: print nothing but the notes that say why a run did not go as asked
            (``note(..., always=True)``: a run stopped early, a restart without checkpoint).
        load_name, load_unit, reaction_unit: labels of the columns.
        stream: where to print (default ``sys.stdout``).
    """

    def __init__(
        self,
        comm,
        target: float | None = None,
        *,
        quiet: bool = False,
        load_name: str = "load",
        load_unit: str = "",
        reaction_unit: str = "N",
        stream: IO[str] | None = None,
    ):
        self.comm = comm
        self.target = target
        self.quiet = quiet or comm.rank != 0
        self._root = comm.rank == 0
        self.load_name, self.load_unit, self.reaction_unit = load_name, load_unit, reaction_unit
        self.stream = stream
        self.start = time.perf_counter()
        self.start_load: float | None = None
        self.lines = 0
        self._recent: deque[tuple[float, float]] = deque(maxlen=RECENT_STEPS + 1)  # (elapsed, load)
        self._step_start = self._last_line = self.start  # perf_counter of the last step line, any line
        self._base: int | None = None  # the Newton count before the step being solved

    def restart(self, load: float = 0.0, before: float = 0.0) -> None:
        """Start the clock at `load`, the load the estimate counts from.

        A resumed run passes the wall time of the run before its restart (`before`, s) and the
        load the whole run started from: the estimate then takes the mean rate of the whole run
        (from the first step after the restart alone, which pays for the set-up and the first
        factorisation, a resumed run with 4 s to go printed 19 minutes, fresh user).
        """
        self.start = time.perf_counter() - max(float(before), 0.0)
        self.start_load = float(load)
        self._recent.clear()

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def time_left(self, load: float) -> float | None:
        """Estimated seconds left (``None`` if unknown): see the class."""
        if self.target is None:
            return None
        done = load - (self.start_load or 0.0)
        rest = self.target - load
        if rest == 0:
            return 0.0
        if done == 0 or done * rest < 0:  # nothing applied yet, or past the target
            return None
        if len(self._recent) == self._recent.maxlen:
            # the median step's rate: one slow step (a separation, 200 s) made the mean of the
            # last ten promise an hour with 20 s to go (fresh user)
            t, lam = np.array(self._recent).T
            dt, dl = np.diff(t), np.diff(lam)
            ahead = dl * rest > 0
            if ahead.any():
                return float(np.median(dt[ahead] / dl[ahead])) * rest
        return self.elapsed() * rest / done

    def step(
        self,
        step: int,
        load: float,
        reaction,
        broken: int = 0,
        iterations: int = 0,
        imbalance: float | None = None,
        cuts: int = 0,
    ) -> str:
        """Print (and return) the line of one converged load step.

        Args:
            imbalance: relative out-of-balance force (overall equilibrium), if known.
            cuts: times the step was cut before this try was accepted (shown when any: a step
                that took minutes said nothing of its rejected tries, fresh user).
        """
        self._recent.append((self.elapsed(), float(load)))
        left = self.time_left(float(load))
        unit = f" {self.load_unit}" if self.load_unit else ""
        balance = "" if imbalance is None else f"  imbalance {imbalance:.1e}"
        cut = f"  cuts {int(cuts)}" if cuts else ""
        line = (
            f"step {step:4d}  {self.load_name} {float(load): .4e}{unit}  reaction {_reaction(reaction)} "
            f"{self.reaction_unit}  broken {int(broken):7d}  newton {int(iterations):3d}{cut}{balance}  "
            f"elapsed {_duration(self.elapsed())}  left {'?' if left is None else '~' + _duration(left)}"
        )
        self.note(line)
        self._step_start, self._base = time.perf_counter(), None
        return line

    def busy(self, step: int, iterations: int) -> None:
        """While step `step` is solved (`iterations`: a running count of Newton iterations): a line
        when nothing was printed for :data:`BUSY_EVERY` seconds (a step past a peak took 200 s of
        1633 iterations in silence, fresh user). It counts the iterations of every try of the step,
        the cut ones too; the step's line, those of the try accepted."""
        if self._base is None:
            self._base = iterations - 1
        now = time.perf_counter()
        if self.quiet or now - self._last_line < BUSY_EVERY:
            return
        self.note(
            f"step {step:4d}  still solving: {iterations - self._base} Newton iterations (all tries) in "
            f"{_duration(now - self._step_start).strip()}  elapsed {_duration(self.elapsed())}"
        )

    def note(self, text: str, always: bool = False) -> None:
        """Print a free line (step cut, restart) on rank 0 unless quiet (`always`: also then)."""
        if self.quiet and not (always and self._root):
            return
        print(text, file=self.stream or sys.stdout, flush=True)
        self.lines += 1
        self._last_line = time.perf_counter()


def _reaction(r) -> str:
    v = np.atleast_1d(np.asarray(r, dtype=float))
    return " ".join(f"{x: .4e}" for x in v)


def _duration(seconds: float) -> str:
    if seconds < 60:
        return f"{seconds:5.1f} s"
    if seconds < 3600:
        return f"{int(seconds // 60):2d} min {int(seconds % 60):02d} s"
    return f"{int(seconds // 3600)} h {int(seconds % 3600 // 60):02d} min"
