"""Direct access to the value arrays of an assembled PETSc AIJ matrix.

The bond stiffness changes at every Newton iteration while the sparsity
pattern does not. Rather than calling MatSetValues per block, the positions of
every bond entry in PETSc's own CSR arrays are found once, and each refresh
writes the new values there with one numpy assignment (tens of millions of
bonds per second). The matrix is a ``seqaij`` or ``mpiaij`` matrix as created
by dolfinx; for ``mpiaij`` the local rows live in a diagonal block (owned
columns) and an off-diagonal block (other columns, compressed by ``colmap``).
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass

import numpy as np
from petsc4py import PETSc

_lib = None


def _petsc():
    global _lib
    if _lib is None:
        with open("/proc/self/maps") as maps:  # closed (a ResourceWarning, third fresh user)
            paths = sorted({line.split()[-1] for line in maps if "libpetsc" in line})
        if not paths:
            raise RuntimeError("libpetsc is not loaded: import petsc4py first")
        _lib = ctypes.CDLL(paths[0])
    return _lib


_INT = ctypes.c_int64 if np.dtype(PETSc.IntType).itemsize == 8 else ctypes.c_int32
_INT_NP = np.dtype(PETSc.IntType)
_SCALAR = ctypes.c_double


def _check(ierr: int, what: str) -> None:
    if ierr:
        raise RuntimeError(f"PETSc {what} failed with error code {ierr}")


def _csr(handle) -> tuple[np.ndarray, np.ndarray]:
    lib = _petsc()
    n, done = _INT(), ctypes.c_int()
    ia, ja = ctypes.POINTER(_INT)(), ctypes.POINTER(_INT)()
    _check(
        lib.MatGetRowIJ(
            handle, _INT(0), 0, 0, ctypes.byref(n), ctypes.byref(ia), ctypes.byref(ja), ctypes.byref(done)
        ),
        "MatGetRowIJ",
    )
    rows = n.value
    ptr = np.ctypeslib.as_array(ia, shape=(rows + 1,)).astype(np.int64) if rows else np.zeros(1, np.int64)
    cols = np.ctypeslib.as_array(ja, shape=(int(ptr[-1]),)).copy() if ptr[-1] else np.zeros(0, _INT_NP)
    lib.MatRestoreRowIJ(
        handle, _INT(0), 0, 0, ctypes.byref(n), ctypes.byref(ia), ctypes.byref(ja), ctypes.byref(done)
    )
    return ptr, cols


def _values(handle, nnz: int) -> np.ndarray:
    lib = _petsc()
    arr = ctypes.POINTER(_SCALAR)()
    _check(lib.MatSeqAIJGetArray(handle, ctypes.byref(arr)), "MatSeqAIJGetArray")
    view = np.ctypeslib.as_array(arr, shape=(nnz,)) if nnz else np.zeros(0)
    _check(lib.MatSeqAIJRestoreArray(handle, ctypes.byref(arr)), "MatSeqAIJRestoreArray")
    return view


@dataclass
class Slots:
    """Positions of a list of entries: ``values[sel[p]]`` goes to ``part p`` at ``pos[p]``.

    ``sel`` is ``[None]`` when a single part takes all ``n_values`` values in
    order (no gather).
    """

    sel: list[np.ndarray | None]
    pos: list[np.ndarray]
    n_values: int | None = None  # length of the value arrays, if known

    def __post_init__(self):
        if len(self.sel) == 1 and self.n_values is not None and _is_range(self.sel[0], self.n_values):
            self.sel = [None]

    def position_of_value(self) -> list[np.ndarray]:
        """Per part, the position of every value (-1: not in that part), for writing a few values."""
        out = []
        for sel, pos in zip(self.sel, self.pos):
            small = len(pos) == 0 or int(pos.max()) < 2**31 - 1  # int32 halves the maps' memory
            n = self.n_values if sel is not None else len(pos)
            at = np.full(n, -1, dtype=np.int32 if small else np.int64)
            at[slice(None) if sel is None else sel] = pos
            out.append(at)
        return out


class CSRView:
    """Value arrays and CSR structure of the local rows of an assembled AIJ matrix.

    The views stay valid as long as the matrix keeps its nonzero pattern (no
    new nonzeros after assembly, which dolfinx matrices forbid).
    """

    def __init__(self, A: PETSc.Mat):
        self.A = A
        self.rstart, _ = A.getOwnershipRange()
        self.cstart, self.cend = A.getOwnershipRangeColumn()
        kind = A.getType()
        handle = ctypes.c_void_p(A.handle)
        if kind == PETSc.Mat.Type.SEQAIJ:
            parts, colmap = [handle], None
        elif kind == PETSc.Mat.Type.MPIAIJ:
            ad, ao = ctypes.c_void_p(), ctypes.c_void_p()
            cm = ctypes.POINTER(_INT)()
            _check(
                _petsc().MatMPIAIJGetSeqAIJ(handle, ctypes.byref(ad), ctypes.byref(ao), ctypes.byref(cm)),
                "MatMPIAIJGetSeqAIJ",
            )
            parts = [ad, ao]
            rows, cols = _INT(), _INT()
            _petsc().MatGetSize(ao, ctypes.byref(rows), ctypes.byref(cols))
            colmap = (
                np.ctypeslib.as_array(cm, shape=(cols.value,)).astype(np.int64)
                if cols.value
                else np.zeros(0, np.int64)
            )
        else:
            raise TypeError(f"CSRView needs an AIJ matrix, got {kind}")
        self.ptr, self.cols, self.vals = [], [], []
        for h in parts:
            ptr, cols = _csr(h)
            self.ptr.append(ptr)
            self.cols.append(cols)
            self.vals.append(_values(h, len(cols)))
        self.colmap = colmap
        self.n_rows = len(self.ptr[0]) - 1

    def _part_col(self, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.colmap is None:
            return np.zeros(len(cols), np.int64), cols - self.cstart
        own = (cols >= self.cstart) & (cols < self.cend)
        local = np.where(own, cols - self.cstart, 0)
        k = (
            np.searchsorted(self.colmap, cols[~own])
            if len(self.colmap)
            else np.zeros(np.count_nonzero(~own), int)
        )
        local[~own] = k
        return (~own).astype(np.int64), local

    def locate(self, rows: np.ndarray, cols: np.ndarray) -> Slots:
        """Slots of entries (local row, global column); raises if one is not in the pattern."""
        rows = np.asarray(rows, dtype=np.int64)
        cols = np.asarray(cols, dtype=np.int64)
        part, lcol = self._part_col(cols)
        sel, pos = [], []
        for p in range(len(self.ptr)):
            s = np.flatnonzero(part == p)
            sel.append(s)
            pos.append(_find(self.ptr[p], self.cols[p], rows[s], lcol[s]))
        return Slots(sel, pos)

    def locate_blocks(self, rows: np.ndarray, cols: np.ndarray, bs: int = 2) -> Slots:
        """Slots of the bs x bs entries of blocks (local block row, global block column).

        Entry ``k * bs * bs + a * bs + b`` of the values is entry (a, b) of block k.
        Searches only the first scalar row of each queried block row, block by
        block (bs^2 fewer keys than :meth:`locate`); checks that those rows
        store full blocks.
        """
        rows = np.asarray(rows, dtype=np.int64)
        part, lcol = self._part_col(bs * np.asarray(cols, dtype=np.int64))
        sel, pos = [], []
        for p in range(len(self.ptr)):
            s = np.flatnonzero(part == p)
            r = rows[s]
            used, rank = _rows_used(r, self.n_rows // bs)
            bptr, bcols, lead = _block_rows(self.ptr[p], self.cols[p], used, bs)
            k = _find(bptr, bcols, rank[r], lcol[s] // bs)  # block position within the used rows
            first = lead[rank[r]] + bs * (k - bptr[rank[r]])  # entry (0, 0) of each block
            step = self.ptr[p][bs * r + 1] - self.ptr[p][bs * r]  # entries per scalar row of the block row
            at = first[:, None] + step[:, None] * np.arange(bs)  # (n, a)
            pos.append((at[:, :, None] + np.arange(bs)).reshape(-1))
            sel.append((bs * bs * s[:, None] + np.arange(bs * bs)).reshape(-1))
        return Slots(sel, pos)

    def row_slots(self, rows: np.ndarray) -> list[np.ndarray]:
        """Positions of every stored entry of the given local rows, per part."""
        out = []
        for ptr in self.ptr:
            starts, ends = ptr[rows], ptr[np.asarray(rows) + 1]
            n = ends - starts
            out.append(np.repeat(starts, n) + (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)))
        return out

    def write(self, slots: Slots, values: np.ndarray) -> None:
        for vals, s, p in zip(self.vals, slots.sel, slots.pos):
            vals[p] = values if s is None else values[s]

    def write_some(self, positions: list[np.ndarray], which: np.ndarray, values: np.ndarray) -> None:
        """Write values[k] as value ``which[k]`` of the slots whose `positions` these are."""
        for vals, at in zip(self.vals, positions):
            p = at[which]
            keep = p >= 0
            vals[p[keep]] = values[keep]

    def zero_rows(self, rows: np.ndarray) -> None:
        for vals, pos in zip(self.vals, self.row_slots(rows)):
            vals[pos] = 0.0

    def changed(self) -> None:
        """Tell PETSc (and solvers holding the matrix) that the values changed."""
        lib = _petsc()
        ptr = ctypes.POINTER(_SCALAR)()
        for h in self._handles():
            lib.MatSeqAIJGetArray(h, ctypes.byref(ptr))
            lib.MatSeqAIJRestoreArray(h, ctypes.byref(ptr))
        self.A.assemble()

    def _handles(self):
        handle = ctypes.c_void_p(self.A.handle)
        if self.colmap is None:
            return [handle]
        ad, ao = ctypes.c_void_p(), ctypes.c_void_p()
        cm = ctypes.POINTER(_INT)()
        _petsc().MatMPIAIJGetSeqAIJ(handle, ctypes.byref(ad), ctypes.byref(ao), ctypes.byref(cm))
        return [ad, ao]


def _is_range(s: np.ndarray, n: int) -> bool:
    return len(s) == n and (n == 0 or (s[0] == 0 and s[-1] == n - 1 and bool(np.all(np.diff(s) == 1))))


def _rows_used(rows: np.ndarray, n_rows: int) -> tuple[np.ndarray, np.ndarray]:
    """Sorted distinct rows, and the rank of every row among them (O(n), no sort)."""
    mark = np.zeros(n_rows + 1, dtype=bool)
    mark[rows] = True
    return np.flatnonzero(mark[:-1]), np.cumsum(mark) - 1


def _block_rows(ptr, cols, used: np.ndarray, bs: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Block CSR of the block rows `used` (pointers, block columns) and where each row's entries start.

    Raises unless those rows store whole bs x bs blocks (every scalar row of a
    block row holds the same runs of bs consecutive columns from a multiple of bs).
    """
    lead = ptr[bs * used]
    n = ptr[bs * used + 1] - lead
    at = np.repeat(lead - (np.cumsum(n) - n), n) + np.arange(int(n.sum()))
    runs = cols[at].reshape(-1, bs) if len(at) % bs == 0 else None
    ok = runs is not None and not np.any(runs[:, 0] % bs) and np.all(runs == runs[:, :1] + np.arange(bs))
    for a in range(1, bs):
        if not ok:
            break
        start = ptr[bs * used + a]
        ok = np.array_equal(ptr[bs * used + a + 1] - start, n) and np.array_equal(
            cols[at + np.repeat(start - lead, n)], cols[at]
        )
    if not ok:
        raise RuntimeError(f"the matrix does not store full {bs} x {bs} blocks")
    bptr = np.concatenate([[0], np.cumsum(n // bs)])
    return bptr, runs[:, 0] // bs, lead


def _find(ptr: np.ndarray, cols: np.ndarray, rows: np.ndarray, want: np.ndarray) -> np.ndarray:
    """Positions of entries (row, column) in a CSR with sorted columns; raises if one is missing.

    Only the queried rows are searched: keys (row rank, column) of their
    entries are sorted by construction.
    """
    if len(rows) == 0:
        return np.zeros(0, dtype=np.int64)
    used, rank = _rows_used(rows, len(ptr) - 1)
    starts = ptr[used]
    n = ptr[used + 1] - starts
    at = np.repeat(starts - (np.cumsum(n) - n), n) + np.arange(int(n.sum()))
    width = np.int64(max(int(cols.max(initial=0)), int(want.max(initial=0))) + 1)
    keys = np.repeat(np.arange(len(used), dtype=np.int64), n) * width + cols[at]
    q = rank[rows] * width + want
    k = np.minimum(np.searchsorted(keys, q), max(len(keys) - 1, 0))
    if len(keys) == 0 or np.any(keys[k] != q):
        raise RuntimeError("an entry is missing from the matrix pattern")
    return at[k]
