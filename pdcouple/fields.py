"""XDMF time series of node and cell fields, on disk step by step.

A run's ``<name>.xdmf`` comes with two data files:

* ``<name>.h5``: the mesh, written once by dolfinx and closed at once;
* ``<name>.bin``: the fields, raw little-endian 8-byte floats, one block per
  field and step appended with MPI-IO (each rank writes the slice of its owned
  nodes, in the node order of the mesh in ``<name>.h5``); past 2 GiB the steps
  go on in ``<name>.1.bin``, ``<name>.2.bin``, ... (ParaView's Xdmf3 readers
  take offsets as 32-bit integers).

The ``.xdmf`` index is pdcouple's: one temporal collection whose every step
holds all fields (ParaView shows them as arrays of one dataset), with the
exact times. It is brought up to date after every step, and each step is also
appended to ``<name>.steps.jsonl`` until the writer closes, so that a killed
run keeps every step that reached the disk: :func:`finish_fields` writes the
index again from it.

Why not dolfinx's ``write_function``: HDF5 keeps a file's index in memory until
the file is closed (a killed run left an ``.h5`` no reader could open), and
for P1/Q1 functions it cost about 2 microseconds a node and field (a quarter of
the cantilever demo's run time). Appending raw blocks costs a copy and a write.
"""

from __future__ import annotations

import json
import math
import os
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from pathlib import Path
from xml.sax.saxutils import escape, quoteattr

import numpy as np
from mpi4py import MPI

from . import _dolfinx as dfx
from .errors import PdcoupleError, raise_on_all
from .io import atomic_write, element_kinds, run_on_root
from .nodes import owner_values

_RESERVED = ("displacement", "is_pd", "element_kind")
_LABELS = ("is_pd", "element_kind")  # written again only after relabel()
_HEAD = '<?xml version="1.0"?>\n<!DOCTYPE Xdmf SYSTEM "Xdmf.dtd" []>\n<Xdmf Version="3.0">\n  <Domain>\n'
_COLLECTION = '    <Grid Name="fields" GridType="Collection" CollectionType="Temporal">\n'
_TAIL = "    </Grid>\n  </Domain>\n</Xdmf>\n"
FORMAT = 2  # of the steps index; 1 was dolfinx's layout (before the raw data files)
SEEK_LIMIT = 2**31 - 1  # largest offset in a data file (Xdmf3 reads it as a 32-bit int)


def steps_path(path: str | os.PathLike) -> Path:
    """Where a :class:`FieldWriter` keeps its mesh and steps until it closes.

    JSON lines: the header (file names, mesh, sizes), then one line per step,
    ``[t, [[name, seek, center, components], ...]]``, appended once the
    step's data are written.
    """
    return Path(path).with_suffix(".steps.jsonl")


class FieldWriter:
    """XDMF time series of node and cell fields, one file per run.

    Every :meth:`write` appends one time step with the displacement (if
    given), the node label ``is_pd`` (1 PD, 0 FEM), the cell field
    ``element_kind`` (0 FEM, 1 hybrid, 2 PD cell) and the given node and cell fields.
    Collective: every rank calls every method. The step is on disk, and in
    the ``.xdmf``, when :meth:`write` returns (module docstring: the files).

    Example:
        >>> with FieldWriter(model, "out/fields.xdmf") as out:
        ...     for step, t in enumerate(loads):
        ...         out.write(t, u=u, fields={"damage": phi})

    Args:
        model: the :class:`~pdcouple.model.CoupledModel`.
        path: the ``.xdmf`` file (the mesh goes to the ``.h5`` beside it, the fields to the ``.bin``).
    """

    def __init__(self, model, path: str | os.PathLike):
        self.model = model
        self.comm = comm = model.comm
        self.path = Path(path).with_suffix(".xdmf")
        self.data = data_path(self.path, 0)
        where = self.path.parent
        run_on_root(comm, lambda: where.mkdir(parents=True, exist_ok=True), f"cannot create {where}")
        mesh = model.domain.mesh
        file = dfx.xdmf_file(comm, self.path, "w")
        dfx.xdmf_write_mesh(file, mesh)
        file.close()
        self._layout(model)
        self._steps: list[list] = []
        self._labels_new = True
        self._closed = False
        self._end = 0  # bytes in the data file (the same on every rank)
        self._files = 0  # data files opened so far
        self._xml = None  # rank 0: the open .xdmf and where its closing tags start
        self._mesh_xml = ""
        self._fh = self._open_data(self.data)
        try:
            run_on_root(comm, self._start_index, f"cannot write {steps_path(self.path)}")
        except PdcoupleError:
            self._fh.Close()
            raise

    def __enter__(self) -> FieldWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def n_steps(self) -> int:
        return len(self._steps)

    def write(
        self,
        t: float,
        u=None,
        fields: Mapping[str, np.ndarray] | None = None,
        cell_fields: Mapping[str, np.ndarray] | None = None,
    ) -> None:
        """Append one time step.

        Args:
            t: time or load parameter of the step (ParaView's time axis),
                increasing from step to step.
            u: displacement, a dolfinx Function on ``model.V`` or an (n, 2)
                node array; written as ``displacement``.
            fields: name -> node values over the local nodes (``n_local`` entries,
                owned first then ghosts, or ``n_owned``), shape (n,) or (n, 2).
            cell_fields: name -> one value per local cell (owned first; such as
                :func:`pdcouple.stress.stress_fields`), shape (n,).
        """
        fields, cell_fields = dict(fields or {}), dict(cell_fields or {})
        raise_on_all(self.comm, self._check(t, fields, u) or self._check_cells(fields, cell_fields))
        blocks = {}
        if u is not None:
            blocks["displacement"] = (self._displacement(u), "Node")
        if self._labels_new:  # the labels are stored when they change, steps refer to them
            blocks["is_pd"] = (self._is_pd, "Node")
            blocks["element_kind"] = (self._kinds, "Cell")
        for name, values in fields.items():
            blocks[name] = (np.asarray(values, dtype=float), "Node")
        for name, values in cell_fields.items():
            blocks[name] = (np.asarray(values, dtype=float), "Cell")
        written = self._write_blocks(blocks)  # the state changes only once every rank wrote them
        self._labels_new = False
        last = {a[0]: a for a in self._steps[-1][1]} if self._steps else {}
        attributes = [
            written.get(n) or last[n] for n in ([*written] + [n for n in _LABELS if n not in written])
        ]
        attributes.sort(key=lambda a: (a[0] != "displacement", a[0] in _LABELS, a[0]))
        step = [float(t), attributes]
        self._steps.append(step)
        run_on_root(self.comm, lambda: self._index(step), f"cannot write the index of {self.path}")

    def relabel(self, model) -> None:
        """Take the node labels and element kinds of `model` from the next step on.

        For a PD zone that grows on the same mesh (:mod:`pdcouple.adaptive`):
        `model` has the same mesh and node numbering as the one given first.
        """
        self.model = model
        self._is_pd = model.nodes.is_pd.astype(float)
        self._kinds = element_kinds(model).astype(float)
        self._labels_new = True
        self._target = None  # a displacement on model.V, for one given on another space

    def close(self, keep_index: bool = False) -> None:
        """Close the data file and write the final index (collective).

        Args:
            keep_index: keep the steps' index beside the file, as a killed run leaves it: a
                restart from an earlier step then cuts the file there (:func:`finish_fields`).
        """
        if self._closed:
            return
        self._closed = True
        self._fh.Close()

        def finish():
            if self._xml is not None:
                self._xml[0].close()
            write_xdmf(self.path, self._mesh_xml, self._steps, self._sizes())
            if not keep_index:
                steps_path(self.path).unlink(missing_ok=True)

        run_on_root(self.comm, finish, f"cannot finish {self.path}")

    # --- set-up ----------------------------------------------------------------------
    def _layout(self, model) -> None:
        """The owned nodes and cells of this rank in the mesh file's order (dolfinx writes
        each rank's owned geometry nodes and cells as one contiguous block)."""
        mesh, nodes = model.domain.mesh, model.nodes
        g0, g1, self._n_nodes = dfx.geometry_range(mesh)
        c0, c1, self._n_cells = dfx.cell_range(mesh)
        geo = dfx.geometry_dofmap(mesh, len(nodes.cells))
        node = np.full(int(geo.max()) + 1 if geo.size else 0, -1, dtype=np.int64)
        node[geo.ravel()] = nodes.cells.ravel()
        self._node = node[: g1 - g0]  # our node of every owned geometry node
        self._offsets = {"Node": g0, "Cell": c0}
        self._n_owned_cells = c1 - c0
        x = dfx.geometry_x(mesh)[: g1 - g0]
        # the node coordinates are tabulated (pushed forward): equal to round-off
        tol = 1e-9 * max(float(np.abs(nodes.x).max(initial=0.0)), 1e-300)
        bad = np.flatnonzero(
            (self._node < 0) | (np.abs(nodes.x[self._node] - x).max(axis=1, initial=0.0) > tol)
        )
        raise_on_all(
            self.comm,
            f"mesh geometry node {g0 + bad[0]} is not at its node's position (dolfinx's layout changed?)"
            if len(bad)
            else None,
        )
        self.relabel(model)

    def _open_data(self, path: Path):
        """Create (or empty) a data file for writing (collective)."""
        fh, message = None, None
        try:
            fh = MPI.File.Open(self.comm, str(path), MPI.MODE_WRONLY | MPI.MODE_CREATE)
            fh.Set_size(0)
        except MPI.Exception as err:
            message = f"cannot open {path}: {err}"
        raise_on_all(self.comm, message)
        self._files += 1
        return fh

    def _next_data_file(self, size: int) -> None:
        """Go on in a new data file if `size` more bytes would pass the offset limit (collective)."""
        if self._end == 0 or self._end + size <= SEEK_LIMIT:
            return
        path = data_path(self.path, self._files)
        fh = self._open_data(path)
        self._fh.Close()
        self._fh, self.data, self._end = fh, path, 0

    def _start_index(self) -> None:
        parts = dfx.xdmf_mesh_parts(self.path)
        for part in parts:
            ET.indent(part, space="  ", level=3)
        self._mesh_xml = "".join("      " + ET.tostring(p, encoding="unicode").rstrip() + "\n" for p in parts)
        header = {
            "format": FORMAT,
            "file": self.path.name,
            "mesh": self._mesh_xml,
            "nodes": self._n_nodes,
            "cells": self._n_cells,
        }
        steps_path(self.path).write_text(json.dumps(header) + "\n")
        write_xdmf(self.path, self._mesh_xml, [], self._sizes())

    # --- a step ----------------------------------------------------------------------
    def _write_blocks(self, blocks: Mapping[str, tuple[np.ndarray, str]]) -> dict[str, list]:
        """Append the blocks to the data file (collective); their attributes, by name.

        The file's end moves only once every rank has written: a failed step
        leaves the writer as it was.
        """
        width = {name: 3 if v.ndim == 2 else 1 for name, (v, _) in blocks.items()}  # vectors padded
        size = {name: 8 * width[name] * self._sizes()[c] for name, (_, c) in blocks.items()}
        self._next_data_file(sum(size.values()))
        out, message, end = {}, None, self._end
        for name, (values, center) in blocks.items():
            local = self._owned_values(values, center)
            try:
                self._fh.Write_at_all(
                    end + 8 * width[name] * self._offsets[center], np.ascontiguousarray(local, "<f8")
                )
            except MPI.Exception as err:
                message = message or f"cannot write {name} to {self.data}: {err}"
            out[name] = [name, self.data.name, end, center, width[name]]
            end += size[name]
        raise_on_all(self.comm, message)  # also: every rank's data are written before rank 0 indexes them
        self._end = end
        return out

    def _owned_values(self, values: np.ndarray, center: str) -> np.ndarray:
        """Values at the owned geometry nodes (or cells), 2-vectors padded to 3 (ParaView's warp)."""
        if center == "Cell":
            return values[: self._n_owned_cells]
        # collective: decided on every rank alike (a rank without ghosts has n_owned = n_local)
        if self.comm.allreduce(int(len(values) < self.model.nodes.n_local), op=MPI.MAX):
            values = self._ghosted(values)
        v = values[self._node]
        return np.column_stack([v, np.zeros(len(v))]) if v.ndim == 2 else v

    def _displacement(self, u) -> np.ndarray:
        """(n_local, 2) node values of a Function (interpolated into model.V if on another space) or array."""
        if not isinstance(u, dfx.Function):
            return np.asarray(u, dtype=float)
        if not dfx.same_space(u, self.model.V):
            if self._target is None:
                self._target = dfx.named_function(self.model.V, "displacement")
            dfx.interpolate(self._target, u)
            u = self._target
        return dfx.function_array(u).reshape(-1, 2)

    def _ghosted(self, values: np.ndarray) -> np.ndarray:
        """Node values on every local node from those given (the owned ones at least; collective)."""
        nodes = self.model.nodes
        full = np.zeros((nodes.n_local, *values.shape[1:]))
        full[: len(values)] = values
        return owner_values(nodes.imap, full)

    def _index(self, step: list) -> None:
        with open(steps_path(self.path), "a") as f:
            f.write(json.dumps(step) + "\n")
        text = _step_xml(len(self._steps) - 1, step, self._mesh_xml, self._sizes())
        if self._xml is None:  # the first step replaces the mesh alone by the collection
            f = open(self.path, "r+b")
            head = (_HEAD + _COLLECTION).encode()
            f.seek(0)
            f.write(head)
            self._xml = [f, len(head)]
        f, at = self._xml
        body = text.encode()
        f.seek(at)
        f.write(body + _TAIL.encode())
        f.truncate()
        f.flush()
        self._xml[1] = at + len(body)

    def _sizes(self) -> dict[str, int]:
        return {"Node": self._n_nodes, "Cell": self._n_cells}

    def _check_cells(self, fields, cell_fields) -> str | None:
        n_local, n_owned = len(self.model.nodes.cells), self._n_owned_cells
        for name, values in cell_fields.items():
            if _bad_name(name):
                return f"cell field name {name!r} must be a printable string without '/', not in {_RESERVED}"
            if name in fields:
                return f"field name {name!r} is both a node and a cell field"
            v = np.asarray(values)
            if v.ndim != 1 or len(v) not in (n_local, n_owned):
                return (
                    f"cell field {name!r} has shape {v.shape}; cell fields need shape (n,) with n = "
                    f"{n_local} local cells (owned first) or {n_owned} owned"
                )
        return None

    def _check(self, t, fields, u) -> str | None:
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
        named = dict(fields)
        if u is not None and not isinstance(u, dfx.Function):
            named["displacement"] = u
        for name, values in named.items():
            if name in fields and _bad_name(name):
                return (
                    f"field name {name!r} must be a non-empty printable string without '/', "
                    f"not one of {_RESERVED}"
                )
            v = np.asarray(values)
            if v.ndim not in (1, 2) or len(v) not in (nodes.n_local, nodes.n_owned):
                return (
                    f"field {name!r} has shape {v.shape}; node fields need shape (n,) or (n, 2) with "
                    f"n = {nodes.n_local} local nodes (owned first, then ghosts) or {nodes.n_owned} owned"
                )
            if v.ndim == 2 and v.shape[1] != 2:
                return f"field {name!r} has shape {v.shape}; vector node fields have 2 components"
        return None


def _bad_name(name) -> bool:
    """A field name XDMF cannot hold, or one the writer's own fields take."""
    return not isinstance(name, str) or not name.isprintable() or "/" in name or name in _RESERVED


# --- the index -----------------------------------------------------------------------
def data_path(path: str | os.PathLike, k: int) -> Path:
    """The k-th data file of a fields file: ``<name>.bin``, then ``<name>.1.bin``, ..."""
    path = Path(path)
    return path.with_suffix(".bin") if k == 0 else path.with_suffix(f".{k}.bin")


def _step_xml(k: int, step: list, mesh_xml: str, sizes: Mapping[str, int]) -> str:
    t, attributes = step
    lines = [f'      <Grid Name="step {k}" GridType="Uniform">\n', mesh_xml.replace("\n      ", "\n        ")]
    lines[1] = "  " + lines[1]
    lines.append(f'        <Time Value="{float(t)!r}" />\n')
    for name, data, seek, center, width in attributes:
        kind, dims = ("Vector", f"{sizes[center]} {width}") if width > 1 else ("Scalar", f"{sizes[center]}")
        lines.append(
            f'        <Attribute Name={quoteattr(name)} AttributeType="{kind}" Center="{center}">\n'
            f'          <DataItem Dimensions="{dims}" NumberType="Float" Precision="8" Format="Binary" '
            f'Endian="Little" Seek="{seek}">{escape(data)}</DataItem>\n'
            "        </Attribute>\n"
        )
    lines.append("      </Grid>\n")
    return "".join(lines)


def write_xdmf(path: Path, mesh_xml: str, steps: list, sizes: Mapping[str, int]) -> None:
    """Write the whole index of a fields file: the mesh alone if there is no step."""
    if not steps:
        grids = (
            '    <Grid Name="mesh" GridType="Uniform">\n' + mesh_xml + "    </Grid>\n  </Domain>\n</Xdmf>\n"
        )
    else:
        body = "".join(_step_xml(k, s, mesh_xml, sizes) for k, s in enumerate(steps))
        grids = _COLLECTION + body + _TAIL
    atomic_write(path, lambda tmp: Path(tmp).write_text(_HEAD + grids, encoding="utf-8"))


def read_steps(index: Path) -> tuple[dict, list]:
    """The header and the complete step lines of an index (a killed append leaves half a line)."""
    lines = index.read_text().splitlines()
    steps = []
    for line in lines[1:]:
        try:
            steps.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return json.loads(lines[0]), steps


def finish_fields(directory: str | os.PathLike, comm=None, before: float | None = None) -> list[Path]:
    """Finish the fields files a killed run left in `directory` (collective).

    A :class:`FieldWriter` keeps its steps' index beside the file until it
    closes; a file with such an index was not closed. Its ``.xdmf`` is written
    again from the index (every step that reached the disk, or those of time
    below `before`: a restart computes its checkpoint's step and the later ones
    again), and the index is removed. A file that cannot be finished (an index from an older pdcouple,
    data missing from the ``.bin``) does not stop the others: its index is
    renamed ``*.steps.jsonl.unfinished`` and, once all are done, an error
    names it.

    Returns:
        The finished files.
    """
    finished: list[Path] = []
    failed: list[str] = []

    def work():
        for index in sorted(Path(directory).glob("*.steps.jsonl")):
            try:
                path = _finish(index, before)
                if path is not None:
                    finished.append(path)
                index.unlink()
            except Exception as err:  # noqa: BLE001 - named with the file, raised on every rank below
                failed.append(f"{index}: {type(err).__name__}: {err}")
                try:
                    index.rename(index.with_name(index.name + ".unfinished"))
                except OSError as later:  # a read-only directory, say: the first error is the one
                    failed[-1] += f" (and it cannot be renamed: {later})"
        if failed:
            raise PdcoupleError("; ".join(failed))

    run_on_root(comm, work, "cannot finish a fields file")
    return comm.bcast(finished, root=0) if comm is not None and comm.size > 1 else finished


def _finish(index: Path, before: float | None = None) -> Path | None:
    header, steps = read_steps(index)
    if before is not None:
        steps = [step for step in steps if step[0] < before - 1e-12 * abs(before)]
    if header.get("format") != FORMAT:
        raise PdcoupleError(
            f"index of format {header.get('format', 1)}, not {FORMAT} (an older pdcouple wrote it)"
        )
    path = index.parent / header["file"]
    if not path.with_suffix(".h5").exists():
        return None
    sizes = {"Node": header["nodes"], "Cell": header["cells"]}
    have: dict[str, int] = {}
    for _, attributes in steps:
        for _, data, *_ in attributes:
            if data not in have:
                file = index.parent / data
                have[data] = file.stat().st_size if file.exists() else 0

    def end(step) -> tuple[str, int] | None:  # a data file that ends before `step`'s data does
        for _, data, seek, center, width in step[1]:
            if have[data] < seek + 8 * width * sizes[center]:
                return data, seek + 8 * width * sizes[center]
        return None

    short = next(((k, end(step)) for k, step in enumerate(steps) if end(step)), None)
    write_xdmf(path, header["mesh"], steps if short is None else steps[: short[0]], sizes)
    if short is not None:  # the .xdmf keeps the whole steps (it pointed past the file's end)
        k, (data, n) = short
        raise PdcoupleError(
            f"{index.parent / data} holds {have[data]} bytes, its step {k + 1} needs {n}: "
            f"{path.name} keeps the first {k} of {len(steps)} steps"
        )
    return path
