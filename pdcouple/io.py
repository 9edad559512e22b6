"""Results on disk and on screen: XDMF time series, JSON and CSV tables, gathers, progress.

* :class:`FieldWriter` writes node fields (displacement, damage, the PD/FEM
  label, ...) per load step with dolfinx's XDMF writer: one ``.xdmf`` + ``.h5``
  pair per run, also under MPI. On closing, the XDMF index is rearranged into a
  single time series whose every step carries all fields, so ParaView shows
  them as arrays of one dataset (warp by displacement, colour by damage).
* :func:`write_json` and :func:`write_csv` write on rank 0 only and atomically
  (temporary file in the same directory, then ``os.replace``): a reader never
  sees half a file, a crash never leaves one.
* :func:`gather_nodes`, :func:`gather_mesh` and :func:`gather_bonds` collect
  distributed data on rank 0 in global node order (for pictures and tables).
* :class:`Progress` prints one line per load step on rank 0.
"""

from __future__ import annotations

import copy
import csv
import json
import math
import os
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from io import StringIO
from pathlib import Path
from typing import IO

import numpy as np
from mpi4py import MPI

from . import _dolfinx as dfx
from .errors import PdcoupleError, raise_on_all

# element kinds written with every step and used by the pictures
FEM, HYBRID, PD_CELL = 0, 1, 2
ELEMENT_KINDS = {FEM: "FEM element", HYBRID: "hybrid element (FEM touching PD nodes)", PD_CELL: "PD cell"}
_RESERVED = ("displacement", "is_pd", "element_kind")
_LABELS = ("is_pd", "element_kind")  # written again only after relabel()
_XI = "http://www.w3.org/2001/XInclude"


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


# --- XDMF time series -----------------------------------------------------------------
class FieldWriter:
    """XDMF time series of node (and element-kind) fields, one file per run.

    Every :meth:`write` appends one time step with the displacement (if
    given), the node label ``is_pd`` (1 PD, 0 FEM), the cell field
    ``element_kind`` (0 FEM, 1 hybrid, 2 PD cell) and the given node fields.
    Collective: every rank calls every method. Until :meth:`close` the file
    is dolfinx's own layout with the step number as time; closing writes the
    real times.

    HDF5 keeps a file's index in memory until the file is closed: a process
    killed with the file open leaves an ``.h5`` that no reader opens, every
    step lost. With `durable` (the default) the file is closed after every
    step and opened again to append (about 1 ms a step on one rank, 0.05 s
    over the cantilever demo's 61 steps; about 5 ms a step on two ranks, where
    the open is collective: 0.3 s of the demo's 4.6 s), so a killed run leaves every
    step written before the one in progress,
    and the steps' times are kept beside it (``<name>.steps.jsonl``):
    :func:`finish_fields` turns such a file into the time series that
    :meth:`close` writes (a resumed :func:`~pdcouple.runner.run_steps` does it).

    Example:
        >>> with FieldWriter(model, "out/fields.xdmf") as out:
        ...     for step, t in enumerate(loads):
        ...         out.write(t, u=u, fields={"damage": phi})

    Args:
        model: the :class:`~pdcouple.model.CoupledModel`.
        path: the ``.xdmf`` file (the data go to the ``.h5`` beside it).
        durable: close the file after every step (and append to it at the next).
    """

    def __init__(self, model, path: str | os.PathLike, durable: bool = True):
        self.model = model
        self.comm = model.comm
        self.path = Path(path).with_suffix(".xdmf")
        where = self.path.parent
        run_on_root(self.comm, lambda: where.mkdir(parents=True, exist_ok=True), f"cannot create {where}")
        mesh = model.domain.mesh
        self.durable = bool(durable)
        self._file = dfx.xdmf_file(self.comm, self.path, "w")
        dfx.xdmf_write_mesh(self._file, mesh)
        if self.durable:  # the mesh on disk: a run killed before its first step leaves a readable file
            self._sync(lambda: steps_path(self.path).write_text(json.dumps({"file": self.path.name}) + "\n"))
        self._S, self._scalar_node = dfx.scalar_node_map(model.V)
        self._Q = dfx.cell_space(mesh)
        self._functions: dict[str, dfx.Function] = {}
        self._steps: list[tuple[float, list[str], set[str]]] = []
        self._is_pd = model.nodes.is_pd.astype(float)
        self._labels_new = True
        kind = self._function("element_kind", self._Q)
        dfx.function_array(kind)[dfx.cell_dofs(self._Q)[:, 0]] = element_kinds(model)
        self._closed = False

    def __enter__(self) -> FieldWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def n_steps(self) -> int:
        return len(self._steps)

    def write(self, t: float, u=None, fields: Mapping[str, np.ndarray] | None = None) -> None:
        """Append one time step.

        Args:
            t: time or load parameter of the step (ParaView's time axis),
                increasing from step to step.
            u: displacement, a dolfinx Function (on ``model.V`` or interpolable
                into it) or an (n, 2) node array; written as ``displacement``.
            fields: name -> node values over the local nodes (``n_local`` entries,
                owned first then ghosts, or ``n_owned``), shape (n,) or (n, 2).
        """
        fields = dict(fields or {})
        raise_on_all(self.comm, self._check(t, fields))
        names = []
        if u is not None:
            self._set_displacement(u)
            names.append("displacement")
        fresh = set(names)
        if self._labels_new:  # the labels are stored when they change, steps refer to them
            self._set_node("is_pd", self._is_pd)
            fresh.update(_LABELS)
            self._labels_new = False
        names += list(_LABELS)
        for name, values in fields.items():
            self._set_node(name, np.asarray(values, dtype=float))
            names.append(name)
            fresh.add(name)
        # dolfinx names the HDF5 datasets after the time as printed with 6 digits:
        # the step number keeps them unique; the exact time goes into the index on closing.
        for name in names:
            if name in fresh:
                dfx.xdmf_write_function(self._file, self._functions[name], len(self._steps))
        self._steps.append((float(t), names, fresh))
        if self.durable:  # the HDF5 index on disk, so that a killed run keeps this step
            line = json.dumps([float(t), names, sorted(fresh)]) + "\n"
            self._sync(lambda: _append(steps_path(self.path), line))

    def _sync(self, index: Callable[[], None]) -> None:
        """Close the file (HDF5 writes its index), open it to append; then `index` on rank 0."""
        self._file.close()
        self._file = dfx.xdmf_file(self.comm, self.path, "a")
        run_on_root(self.comm, index, f"cannot write {steps_path(self.path)}")

    def relabel(self, model) -> None:
        """Take the node labels and element kinds of `model` from the next step on.

        For a PD zone that grows on the same mesh (:mod:`pdcouple.adaptive`):
        `model` has the same mesh and node numbering as the one given first.
        """
        self.model = model
        self._is_pd = model.nodes.is_pd.astype(float)
        self._labels_new = True
        kind = self._functions["element_kind"]
        dfx.function_array(kind)[dfx.cell_dofs(self._Q)[:, 0]] = element_kinds(model)

    def close(self) -> None:
        """Close the file and rearrange its index into one time series (collective)."""
        if self._closed:
            return
        self._closed = True
        self._file.close()
        self.comm.barrier()
        steps = self._steps

        def finish():
            merge_time_series(self.path, steps)
            steps_path(self.path).unlink(missing_ok=True)

        run_on_root(self.comm, finish, f"cannot finish {self.path}")

    # --- helpers ---------------------------------------------------------------------
    def _check(self, t, fields) -> str | None:
        if self._closed:
            return f"{self.path} is closed"
        if not (isinstance(t, (int, float, np.number)) and math.isfinite(t)):
            return f"time t = {t!r} must be a finite number"
        if self._steps and not t > self._steps[-1][0]:
            return (
                f"time t = {t!r} of step {len(self._steps)} does not exceed the previous one "
                f"({self._steps[-1][0]!r}); XDMF readers merge steps of equal time: write once per load "
                "level or pass the step number as t"
            )
        nodes = self.model.nodes
        for name, values in fields.items():
            if not isinstance(name, str) or not name or "/" in name or name in _RESERVED:
                return f"field name {name!r} must be a non-empty string without '/', not one of {_RESERVED}"
            v = np.asarray(values)
            if v.ndim not in (1, 2) or len(v) not in (nodes.n_local, nodes.n_owned):
                return (
                    f"field {name!r} has shape {v.shape}; node fields need shape (n,) or (n, 2) with "
                    f"n = {nodes.n_local} local nodes (owned first, then ghosts) or {nodes.n_owned} owned"
                )
            if v.ndim == 2 and v.shape[1] != 2:
                return f"field {name!r} has shape {v.shape}; vector node fields have 2 components"
        return None

    def _function(self, name: str, V) -> dfx.Function:
        if name not in self._functions:
            self._functions[name] = dfx.named_function(V, name)
        return self._functions[name]

    def _set_displacement(self, u) -> None:
        target = self._function("displacement", self.model.V)
        if isinstance(u, dfx.Function):
            if dfx.same_space(u, self.model.V):
                dfx.function_array(target)[:] = dfx.function_array(u)
            else:
                dfx.interpolate(target, u)
            return
        self._set_node("displacement", np.asarray(u, dtype=float))

    def _set_node(self, name: str, values: np.ndarray) -> None:
        nodes = self.model.nodes
        vector = values.ndim == 2
        f = self._function(name, self.model.V if vector else self._S)
        arr = dfx.function_array(f)
        if vector:
            arr.reshape(-1, 2)[: len(values)] = values
        else:
            node = self._scalar_node
            have = node < len(values)
            arr[have] = values[node[have]]
        # collective: decided on every rank alike (a rank without ghosts has n_owned = n_local)
        if self.comm.allreduce(int(len(values) < nodes.n_local), op=MPI.MAX):
            dfx.scatter_forward(f)


def steps_path(path: str | os.PathLike) -> Path:
    """Where a durable :class:`FieldWriter` keeps the times and fields of its steps until closed.

    JSON lines: ``{"file": name}``, then ``[t, names, fresh]`` per step, appended
    once the step is on disk.
    """
    return Path(path).with_suffix(".steps.jsonl")


def _append(path: Path, line: str) -> None:
    with open(path, "a") as f:
        f.write(line)


def read_steps(index: Path) -> tuple[str, list]:
    """The file name and the complete step lines of an index (a killed append leaves half a line)."""
    lines = index.read_text().splitlines()
    steps = []
    for line in lines[1:]:
        try:
            steps.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return json.loads(lines[0])["file"], steps


def finish_fields(directory: str | os.PathLike, comm=None) -> list[Path]:
    """Finish the XDMF files a killed run left open in `directory` (collective).

    A durable :class:`FieldWriter` keeps its steps' index beside the file until
    it closes; a file with such an index was not closed. It is rewritten as the
    time series :meth:`FieldWriter.close` writes, with the steps of the index
    (all that reached the disk), and the index is removed. A file already in
    that form (killed between its rewrite and the index's removal) keeps it.
    A file that cannot be finished (its XDMF cut short, say) does not stop the
    others: its index is renamed ``*.steps.jsonl.unfinished`` and, once all are
    done, an error names it.

    Returns:
        The finished files.
    """
    finished: list[Path] = []
    failed: list[str] = []

    def work():
        for index in sorted(Path(directory).glob("*.steps.jsonl")):
            try:
                name, steps = read_steps(index)
                path = index.parent / name
                if path.exists():
                    merge_time_series(path, steps)
                    finished.append(path)
                index.unlink()
            except Exception as err:  # noqa: BLE001 - named with the file, raised on every rank below
                failed.append(f"{index}: {type(err).__name__}: {err}")
                index.rename(index.with_name(index.name + ".unfinished"))
        if failed:
            raise PdcoupleError("; ".join(failed))

    run_on_root(comm, work, "cannot finish a fields file")
    return comm.bcast(finished, root=0) if comm is not None and comm.size > 1 else finished


def _merged(path: Path) -> bool:
    """Whether an XDMF file already holds the one time series of :func:`merge_time_series`."""
    domain = ET.parse(path).getroot().find("Domain")
    grids = [] if domain is None else domain.findall("Grid")
    return len(grids) == 1 and grids[0].get("Name") == "fields"


def merge_time_series(
    path: str | os.PathLike, steps: Sequence[tuple[float, Sequence[str]] | tuple[float, Sequence[str], set]]
) -> None:
    """Rewrite a dolfinx XDMF file as one temporal collection of all fields.

    dolfinx writes the mesh and one temporal collection per function, which
    ParaView shows as separate blocks. Here the file holds one collection: step
    k is one grid (the mesh's topology and geometry, the exact time value) with
    the attributes of every function listed for step k. A step given as
    ``(t, names, fresh)`` lists in `fresh` the functions written at that step;
    the others (the node labels between relabellings) refer to their last
    written data. ``(t, names)`` means all were written. Data items without a
    number type (dolfinx 0.5 leaves them out: readers then assume 4-byte
    floats) are declared as the 8-byte floats dolfinx stores. A file already
    rewritten so is left as it is (a writer killed before removing its index).
    """
    path = Path(path)
    if not steps or _merged(path):  # the mesh alone (an empty collection crashed VTK's reader), or done
        return
    ET.register_namespace("xi", _XI)
    tree = ET.parse(path)
    domain = tree.getroot().find("Domain")
    series, mesh = {}, None
    for grid in list(domain.findall("Grid")):
        if grid.get("GridType") == "Collection":
            series[grid.get("Name")] = list(grid.findall("Grid"))
        elif mesh is None:
            mesh = grid
        domain.remove(grid)
    shape = [mesh.find("Topology"), mesh.find("Geometry")]
    collection = ET.SubElement(
        domain, "Grid", Name="fields", GridType="Collection", CollectionType="Temporal"
    )
    last = {name: -1 for name in series}
    for k, (t, names, *rest) in enumerate(steps):
        fresh = set(rest[0]) if rest else set(names)
        step = ET.SubElement(collection, "Grid", Name=f"step {k}", GridType="Uniform")
        step.extend(copy.deepcopy(shape))
        ET.SubElement(step, "Time", Value=repr(float(t)))
        for name in names:
            if name in fresh:
                last[name] += 1
            attributes = series[name][last[name]].findall("Attribute")
            step.extend(attributes if name in fresh else copy.deepcopy(attributes))
    for item in domain.iter("DataItem"):
        if "NumberType" not in item.attrib:
            item.set("NumberType", "Float")
            item.set("Precision", "8")
    ET.indent(tree, space="  ")
    text = '<?xml version="1.0"?>\n<!DOCTYPE Xdmf SYSTEM "Xdmf.dtd" []>\n' + ET.tostring(
        tree.getroot(), encoding="unicode"
    )
    atomic_write(path, lambda tmp: Path(tmp).write_text(text + "\n"))


# --- progress -------------------------------------------------------------------------
class Progress:
    """One line per load step on rank 0: load, reaction, bonds broken, Newton iterations, times.

    The time left is estimated from the load still to apply at the mean rate so
    far (elapsed / load applied since the start).

    Args:
        comm: communicator (lines are printed by its rank 0).
        target: final load (for the estimated time left); ``None`` for none.
        quiet: print nothing.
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
        self.load_name, self.load_unit, self.reaction_unit = load_name, load_unit, reaction_unit
        self.stream = stream
        self.start = time.perf_counter()
        self.start_load: float | None = None
        self.lines = 0

    def restart(self, load: float = 0.0) -> None:
        """Start the clock (and the load the estimate counts from)."""
        self.start = time.perf_counter()
        self.start_load = float(load)

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def time_left(self, load: float) -> float | None:
        """Estimated seconds left at the mean rate so far (``None`` if unknown)."""
        if self.target is None:
            return None
        done = load - (self.start_load or 0.0)
        rest = self.target - load
        if rest == 0:
            return 0.0
        if done == 0 or done * rest < 0:  # nothing applied yet, or past the target
            return None
        return self.elapsed() * rest / done

    def step(
        self,
        step: int,
        load: float,
        reaction,
        broken: int = 0,
        iterations: int = 0,
        imbalance: float | None = None,
    ) -> str:
        """Print (and return) the line of one converged load step.

        Args:
            imbalance: relative out-of-balance force (overall equilibrium), if known.
        """
        left = self.time_left(float(load))
        unit = f" {self.load_unit}" if self.load_unit else ""
        balance = "" if imbalance is None else f"  imbalance {imbalance:.1e}"
        line = (
            f"step {step:4d}  {self.load_name} {float(load): .4e}{unit}  reaction {_reaction(reaction)} "
            f"{self.reaction_unit}  broken {int(broken):7d}  newton {int(iterations):3d}{balance}  "
            f"elapsed {_duration(self.elapsed())}  left {'?' if left is None else '~' + _duration(left)}"
        )
        self.note(line)
        return line

    def note(self, text: str) -> None:
        """Print a free line (step cut, restart) on rank 0 unless quiet."""
        if self.quiet:
            return
        print(text, file=self.stream or sys.stdout, flush=True)
        self.lines += 1


def _reaction(r) -> str:
    v = np.atleast_1d(np.asarray(r, dtype=float))
    return " ".join(f"{x: .4e}" for x in v)


def _duration(seconds: float) -> str:
    if seconds < 60:
        return f"{seconds:5.1f} s"
    if seconds < 3600:
        return f"{int(seconds // 60):2d} min {int(seconds % 60):02d} s"
    return f"{int(seconds // 3600)} h {int(seconds % 3600 // 60):02d} min"
