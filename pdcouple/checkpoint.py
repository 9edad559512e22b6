"""Checkpoints of load-stepping runs: written atomically after every step, resumable.

A checkpoint holds the displacement, the bond history (largest stretch,
broken, damage), the load-stepping state and the curve so far, and what the
problem adds (an adaptive PD zone keeps its cells, :mod:`pdcouple.adaptive`).
Nodes are keyed by their index in the mesh file and bonds by (node, family
offset), so a run may resume on another number of ranks. The file is written
on rank 0 at the step, to a temporary name, and renamed, so a run killed at
any moment leaves the previous complete checkpoint. It goes to the disk
(fsync) at most every :data:`SYNC_EVERY` seconds and at the end of the run:
a crash of the machine, not of the run, may lose the steps since (ext4, by
default, writes a file renamed over another before the rename; a filesystem
that does not, XFS say, may leave an empty checkpoint after a power loss). (A thread
that wrote and synced it during the next step made the coupled cantilever
run 1.2-1.5 times as long on a busy machine, about 4 % longer on a quiet one:
each write's handovers of the interpreter lock stalled the step, which itself
hardly releases it.)
A fingerprint of the model, the problem (digests of its bonds,
cracks, conditions, loads and continuum: :func:`problem_fingerprint`) and the
parameters is stored and checked: a checkpoint of another mesh, crack,
condition, load, material or parameter set is refused.
"""

from __future__ import annotations

import gc
import json
import os
import sys
import time
import traceback
import warnings
from pathlib import Path

import numpy as np
from mpi4py import MPI

from . import _dolfinx as dfx
from .errors import PdcoupleError, PdcoupleWarning, raise_on_all
from .io import gather_arrays, run_on_root

FILE = "checkpoint.npz"
SYNC_EVERY = 10.0  # s: the longest a written checkpoint stays in the page cache alone
EXTRA = "extra_"  # prefix of the problem's own arrays in the file (checkpoint_arrays)


def _extra(comm, problem) -> dict | None:
    """The problem's own arrays (``checkpoint_arrays()``: name -> local rows), gathered on rank 0."""
    arrays = problem.checkpoint_arrays() if hasattr(problem, "checkpoint_arrays") else {}
    names = sorted(arrays)
    gathered = gather_arrays(comm, *(arrays[k] for k in names)) if names else ()
    return dict(zip(names, gathered)) if comm.rank == 0 else None


def _mix(h: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser (uint64 arithmetic wraps, as it should)."""
    h = h + np.uint64(0x9E3779B97F4A7C15)
    h = (h ^ (h >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    h = (h ^ (h >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return h ^ (h >> np.uint64(31))


def _weights(keys: np.ndarray, salt: int) -> np.ndarray:
    """A pseudo-random weight in [0.5, 1.5) for every integer key, one independent set per salt."""
    h = _mix(_mix(keys.astype(np.uint64)) + np.uint64(salt))
    return 0.5 + (h >> np.uint64(11)).astype(np.float64) * 2.0**-53


def _sums(comm, keys: np.ndarray, values: np.ndarray, salt: int) -> list[float]:
    """Two sums that identify `values` (keyed) up to round-off: w1 |v| and w2 max(v, 0).

    Both sums are of non-negative terms, so the 1e-9 relative comparison of
    fingerprints holds whatever the partition (the order of summation); weights
    drawn from the keys make a change at any single key show.
    """
    v = np.asarray(values, dtype=np.float64)
    w1, w2 = _weights(keys, salt), _weights(keys, salt + 1)
    local = np.array([np.sum(w1 * np.abs(v)), np.sum(w2 * np.maximum(v, 0))])
    return [float(x) for x in comm.allreduce(local)]


def _mask(comm, keys: np.ndarray, mask: np.ndarray, salt: int) -> dict:
    """Count and weighted sum of the keys where `mask` holds."""
    chosen = keys[np.asarray(mask, dtype=bool)]
    return {
        "count": int(comm.allreduce(len(chosen))),
        "sum": float(comm.allreduce(float(np.sum(_weights(chosen, salt))))),
    }


def problem_fingerprint(problem) -> dict:
    """What defines a damage problem beyond its mesh counts, independent of the partition (collective).

    Bond stiffness (material, thickness, partial volumes, moment correction), the
    bonds cut by the initial cracks, the no-fail bonds and nodes, the Dirichlet dofs and
    values, the external loads and the continuum stiffness (applied to a
    pseudo-random field of the node keys): a checkpoint of the same mesh with
    another crack, condition, load or material is refused by name. Floats agree
    to round-off between partitions (see :func:`_sums`).
    """
    comm, op = problem.comm, problem.op
    node_key, bond_key = node_bond_keys(problem)
    n_own = problem.model.nodes.n_owned
    dof_key = (2 * node_key[:n_own, None] + np.arange(2)).ravel()
    cons = problem.constraints
    probe = op.K.createVecRight()
    probe.getArray()[:] = _weights(dof_key, 11)
    y = op.K.createVecLeft()
    op.K.mult(probe, y)
    out = {
        "Dirichlet dofs": _mask(comm, dof_key, np.isin(np.arange(len(dof_key)), cons.dofs), 1),
        "Dirichlet values": _sums(comm, dof_key[cons.dofs], cons.values, 3),
        "loads": _sums(comm, dof_key, problem.f_ext.getArray(readonly=True), 5),
        "continuum stiffness": _sums(comm, dof_key, y.getArray(readonly=True), 7),
    }
    for vec in (probe, y):
        vec.destroy()
    if op.has_bonds:
        out["bond stiffness"] = _sums(comm, bond_key, op.k, 13)
        out["bonds cut by the initial cracks"] = _mask(comm, bond_key, problem.initial_cut, 15)
        out["no-fail bonds"] = _mask(comm, bond_key, problem.state.no_fail, 17)
    if problem.no_fail is not None:  # the nodes too: an adaptive zone may not reach them yet
        picked = np.zeros(n_own, bool)
        picked[problem.no_fail_nodes] = True
        distance = float(problem.no_fail[1])
        out["no-fail nodes"] = {**_mask(comm, node_key[:n_own], picked, 19), "distance": distance}
    return out


def node_bond_keys(problem) -> tuple[np.ndarray, np.ndarray]:
    """Keys of the local nodes (mesh-file index) and bonds (node key, offset): partition independent."""
    model = problem.model
    nodes = model.nodes
    node_key = dfx.input_node_index(model.domain.mesh, nodes.cells)
    fam = model.family
    bond_key = np.zeros(0, dtype=np.int64)
    if fam is not None:
        T = np.int64(len(fam.template.beta))
        bond_key = node_key[fam.i] * T + fam.kind
    return node_key, bond_key


class Checkpoint:
    """Save and restore a :class:`~pdcouple.stepping.LoadStepper` run in `directory`.

    Args:
        directory: where ``checkpoint.npz`` lives (created if needed).
        fingerprint: JSON-serialisable description of the run; a checkpoint
            is only resumed when it matches exactly.
    """

    def __init__(self, directory: str | os.PathLike, fingerprint: dict):
        self.directory = Path(directory)
        self.path = self.directory / FILE
        self.fingerprint = json.loads(json.dumps(fingerprint, sort_keys=True, default=str))
        self._saved = None  # (what the keys depend on, gathered keys, sort orders)
        self.fields: list[str] = []  # the run's field files so far (each restart starts one)
        self.fields_before: list[str] | None = None  # those of the run a restart resumed
        self.started: float | None = None  # perf_counter at the run's start (set by the runner)
        self.time_before = 0.0  # wall time of the run before the restart this one resumed
        self._synced = -float("inf")  # time.monotonic() of the last fsync (rank 0)
        self._unsynced = False  # the file on rank 0 was replaced since (not on the disk yet)
        self.step: int | None = None  # the step of the last save asked for (or resumed), every rank

    def save(self, stepper) -> None:
        """Write the state after the last accepted step (collective)."""
        p, comm = stepper.problem, stepper.problem.comm
        n_own = p.model.nodes.n_owned
        # The keys change only when the bonds do (an adaptive PD zone replaces the family).
        fam = p.model.family
        depends = (p.model, fam, None if fam is None else fam.i)
        stale = self._saved is None or any(a is not b for a, b in zip(self._saved[0], depends))
        if comm.allreduce(int(stale), op=MPI.MAX):  # the gathers below are collective
            node_key, bond_key = node_bond_keys(p)
            keys = gather_arrays(comm, node_key[:n_own], bond_key)
            order = (np.argsort(keys[0]), np.argsort(keys[1])) if comm.rank == 0 else None
            self._saved = (depends, keys, order)
        _, keys, order = self._saved
        U = dfx.function_array(p.u).reshape(-1, 2)[:n_own]
        st = p.state
        nodes = gather_arrays(comm, U)
        bonds = gather_arrays(comm, st.smax, st.broken, st.damage)
        extra = _extra(comm, p)
        message = None
        if comm.rank == 0:
            try:
                # self.step is set on rank 0 as the file is renamed (Ctrl-C may come in the bcast
                # below), on the others after it
                step = stepper.curve.records[-1].step
                self._write_file(self._meta(stepper), keys, order, nodes, bonds, extra, step)
            except Exception as err:  # any failure on rank 0 must reach every rank (no hang)
                message = f"cannot write checkpoint {self.path}: {type(err).__name__}: {err}"
        raise_on_all(comm, comm.bcast(message, root=0), PdcoupleError)
        self.step = stepper.curve.records[-1].step

    def saved_step(self) -> int | None:
        """The step the file holds, read from it (this process, not collective; for the Ctrl-C
        note: a signal between the rename and the bookkeeping left ``step`` one behind)."""
        try:
            with np.load(self.path) as z:
                curve = json.loads(str(z["meta"]))["curve"]
            return int(curve[-1]["step"]) if curve else None
        except Exception:  # noqa: BLE001 - no file, or one being written: the bookkeeping's step
            return self.step

    def sync(self, comm) -> None:
        """Put the last checkpoint written on the disk (collective; the end of a run)."""

        def work():
            if self._unsynced and self.path.is_file():
                fd = os.open(self.path, os.O_RDONLY)
                try:
                    os.fsync(fd)
                finally:
                    os.close(fd)
                self._synced, self._unsynced = time.monotonic(), False

        run_on_root(comm, work, f"cannot write checkpoint {self.path} to the disk")

    def _write(self, stepper, keys, order, nodes, bonds, extra=None) -> None:
        """Write the checkpoint of gathered arrays (rank 0)."""
        self._write_file(self._meta(stepper), keys, order, nodes, bonds, extra)

    def _meta(self, stepper) -> str:
        meta = {
            "fingerprint": self.fingerprint,
            "stepper": stepper.state_dict(),
            "problem": stepper.problem.state_dict(),
            "fields": self.fields,
            "wall_time": self.time_before + (time.perf_counter() - self.started if self.started else 0.0),
        }
        # The curve grows by one record per step: its JSON comes encoded record by record.
        return json.dumps(meta, default=float)[:-1] + ', "curve": ' + stepper.curve.to_json() + "}"

    def _write_file(self, text: str, keys, order, nodes, bonds, extra=None, step: int | None = None) -> None:
        self.directory.mkdir(parents=True, exist_ok=True)
        tmp = self.directory / f".{FILE}.{os.getpid()}.tmp"
        try:
            sync = time.monotonic() >= self._synced + SYNC_EVERY
            self._savez(tmp, keys, order, nodes, bonds, text, extra, sync)
            os.replace(tmp, self.path)
            if step is not None:
                self.step = step
            self._unsynced = not sync
            if sync:
                self._synced = time.monotonic()
        except BaseException:  # a full disk, say: no partial file left behind
            tmp.unlink(missing_ok=True)
            raise

    @staticmethod
    def _savez(tmp: Path, keys, order, nodes, bonds, text: str, extra, sync: bool = True) -> None:
        o, b = order
        with open(tmp, "wb") as f:
            try:
                np.savez(
                    f,
                    node_key=keys[0][o],
                    u=nodes[0][o],
                    bond_key=keys[1][b],
                    smax=bonds[0][b],
                    broken=bonds[1][b],
                    damage=bonds[2][b],
                    meta=np.array(text),
                    **{EXTRA + k: v for k, v in (extra or {}).items()},
                )
            except BaseException as err:
                # an interrupted savez leaves its ZipFile to the garbage collector, which closed it
                # after f: "Exception ignored in ZipFile.__del__ ... seek of closed file" after a
                # Ctrl-C (review). Freed with the traceback's frames, it closes now, into f; on a
                # full disk that close fails again, its error unraisable ("Exception ignored in ...
                # No space left on device" before the run's own message, fresh user): hushed, as
                # the error raised here names it
                hook, sys.unraisablehook = sys.unraisablehook, _ignore
                try:
                    traceback.clear_frames(err.__traceback__)
                    gc.collect()
                finally:
                    sys.unraisablehook = hook
                raise
            f.flush()
            if sync:
                os.fsync(f.fileno())

    def remove_temporaries(self) -> None:
        """Remove the temporary files of writes a kill interrupted (rank 0; the run holds the lock):
        the checkpoint's and those of :func:`pdcouple.io.atomic_write` (summary, tables, pictures:
        a killed picture write left ``.curve.*.tmp.png`` for good)."""
        for pattern in (f".{FILE}.*.tmp", ".*.*.tmp.*"):
            for tmp in self.directory.glob(pattern):
                tmp.unlink(missing_ok=True)

    def exists(self, comm) -> bool:
        return bool(comm.bcast(self.path.is_file(), root=0))

    def load(self, stepper) -> int:
        """Restore the run; returns the step it resumes after (collective)."""
        p, comm = stepper.problem, stepper.problem.comm
        data, message = None, None
        if comm.rank == 0:
            try:
                with np.load(self.path) as z:
                    data = {k: z[k] for k in z.files}
                meta = json.loads(str(data["meta"]))
                message = self._compare(meta["fingerprint"])
            except Exception as err:  # any failure on rank 0 must reach every rank (no hang)
                message = (
                    f"cannot read checkpoint {self.path}: {type(err).__name__}: {err} (damaged, or not "
                    "a pdcouple checkpoint; remove it to start over)"
                )
        message = comm.bcast(message, root=0)
        raise_on_all(comm, message, PdcoupleError)
        data = comm.bcast(data, root=0)
        meta = json.loads(str(data["meta"]))
        # in this directory (it may have been moved since; a checkpoint of stop 19 lists no fields)
        self.fields_before = [
            str(self.directory / Path(f).name) for f in meta.get("fields") or ["fields.xdmf"]
        ]
        self.time_before = float(meta.get("wall_time") or 0.0)
        if hasattr(p, "restore_checkpoint_arrays"):  # e.g. the adaptive zone, before its bonds are matched
            p.restore_checkpoint_arrays({k[len(EXTRA) :]: v for k, v in data.items() if k.startswith(EXTRA)})
        node_key, bond_key = node_bond_keys(p)
        n_own = p.model.nodes.n_owned
        node_pos, message = _find(data["node_key"], node_key[:n_own], "node", self.path)
        bond_pos, message2 = _find(data["bond_key"], bond_key, "bond", self.path)
        raise_on_all(comm, message or message2, PdcoupleError)
        dfx.assign(p.u, data["u"][node_pos].ravel(), slice(0, 2 * n_own))
        dfx.scatter_forward(p.u)
        pos = bond_pos
        p.state.smax[:] = data["smax"][pos]
        p.state.broken[:] = data["broken"][pos]
        p.state.damage[:] = data["damage"][pos]
        p.load_state_dict(meta["problem"])
        stepper.load_state_dict(meta["stepper"], meta["curve"])
        self.step = stepper.curve.records[-1].step
        return self.step

    def _compare(self, stored: dict) -> str | None:
        here = self.fingerprint
        if "problem" not in stored and "problem" in here:  # written before the digests (stop 18)
            here = {k: v for k, v in here.items() if k != "problem"}
            warnings.warn(
                f"checkpoint {self.path} was written before the problem digests: its cracks, "
                "conditions, loads and material are not checked against this run's",
                PdcoupleWarning,
                stacklevel=2,
            )
        if "curve" not in stored:  # written before the curve's reaction and displacement were kept
            here = {k: v for k, v in here.items() if k != "curve"}
        diff = _first_difference(stored, here)
        if diff is None:
            return None
        key, there, here = diff
        cause = _CAUSES.get(key.split(".")[1] if key.startswith("problem.") else "", "")
        return (
            f"checkpoint {self.path} belongs to another model or parameter set: {key}{cause} is "
            f"{there!r} there but {here!r} here; use another directory, or remove the checkpoint to "
            "start over"
        )


def caller_mismatch(path: Path, given: dict) -> str | None:
    """Why the checkpoint file `path` was written by another run than the caller's fingerprint
    `given` describes (its entries only: the model's are checked once it exists); None if there is
    no file or the entries agree (rank 0, not collective)."""
    if not path.is_file():
        return None
    try:
        with np.load(path) as z:
            stored = json.loads(str(z["meta"]))["fingerprint"]
    except Exception as err:  # noqa: BLE001 - named as the run's own read names it
        return (
            f"cannot read checkpoint {path}: {type(err).__name__}: {err} (damaged, or not a pdcouple "
            "checkpoint; remove it to start over)"
        )
    mine = Checkpoint(path.parent, given)
    return mine._compare({k: stored.get(k, _MISSING) for k in mine.fingerprint})


_MISSING = "(missing)"
# what changed, where a digest of problem_fingerprint differs and the mesh counts do not
_CAUSES = {
    "continuum stiffness": " (the nodes, the cells joining them, the material or the thickness changed)",
    "bond stiffness": " (the node coordinates, the material, the horizon or the partial volumes changed)",
    "bonds cut by the initial cracks": " (the initial cracks changed)",
    "Dirichlet dofs": " (the Dirichlet conditions select other nodes)",
    "Dirichlet values": " (the Dirichlet values changed)",
    "loads": " (the loads changed)",
}
# "law" before its parameters: PMB -> bilinear read "law.k_r is '(missing)' there" (fresh user);
# "model" before "law": another horizon read "law.s0 is ... there" (a fresh user's m)
_FIRST = ("demo", "args", "model", "law", "n_cells", "n_nodes", "n_pd_nodes", "n_bonds")
_LAST = ("problem",)  # the digests (problem_fingerprint): other entries name a cause better


def _same(a, b) -> bool:
    """Equal, with floats equal to 1e-9 relative: dx and the constants derived from it are
    computed from node coordinates and may differ in the last bits between partitions."""
    if isinstance(a, bool) or isinstance(b, bool):
        return a == b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return a == b or abs(a - b) <= 1e-9 * max(abs(a), abs(b))
    if isinstance(a, dict) and isinstance(b, dict):
        return set(a) == set(b) and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def _first_difference(a, b, path: str = "") -> tuple[str, object, object] | None:
    """Dotted path and values of the first entry where nested dicts `a` and `b` differ.

    The user's arguments, then the mesh counts are compared first and the
    problem's digests last: that order names the cause best when several
    entries differ.
    """
    if _same(a, b):
        return None
    if isinstance(a, dict) and isinstance(b, dict):
        rank = {k: n for n, k in enumerate(_FIRST)} | {k: len(_FIRST) + 1 for k in _LAST}
        keys = sorted(set(a) | set(b), key=lambda k: (rank.get(k, len(_FIRST)), k))
        for k in keys:
            there, here = a.get(k, _MISSING), b.get(k, _MISSING)
            if there is _MISSING and here is None and path.endswith("args"):
                continue  # an option added since, left at its default None: the same run (review)
            d = _first_difference(there, here, f"{path}.{k}" if path else k)
            if d is not None:
                return d
        return None
    return path or "the fingerprint", a, b


def _find(stored: np.ndarray, keys: np.ndarray, what: str, path) -> tuple[np.ndarray, str | None]:
    """Positions of `keys` in the sorted `stored` keys; a message if one is missing (another mesh)."""
    pos = np.minimum(np.searchsorted(stored, keys), max(len(stored) - 1, 0))
    missing = np.flatnonzero(stored[pos] != keys) if len(stored) else np.arange(len(keys))
    if len(missing) == 0:
        return pos, None
    return pos, (
        f"checkpoint {path} holds no {what} with key {int(keys[missing[0]])} of this model "
        f"({len(missing)} missing on this rank): it was written for another mesh"
    )


def _ignore(unraisable) -> None:
    """An unraisable-exception hook that drops it (see ``Checkpoint._savez``)."""
