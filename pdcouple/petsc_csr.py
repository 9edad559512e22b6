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
        paths = sorted({line.split()[-1] for line in open("/proc/self/maps") if "libpetsc" in line})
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
        lib.MatGetRowIJ(handle, _INT(0), 0, 0, ctypes.byref(n), ctypes.byref(ia), ctypes.byref(ja), ctypes.byref(done)),
        "MatGetRowIJ",
    )
    rows = n.value
    ptr = np.ctypeslib.as_array(ia, shape=(rows + 1,)).astype(np.int64) if rows else np.zeros(1, np.int64)
    cols = np.ctypeslib.as_array(ja, shape=(int(ptr[-1]),)).astype(np.int64) if ptr[-1] else np.zeros(0, np.int64)
    lib.MatRestoreRowIJ(handle, _INT(0), 0, 0, ctypes.byref(n), ctypes.byref(ia), ctypes.byref(ja), ctypes.byref(done))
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
    """Positions of a list of entries: ``values[sel[p]]`` goes to ``part p`` at ``pos[p]``."""

    sel: list[np.ndarray]
    pos: list[np.ndarray]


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
            colmap = np.ctypeslib.as_array(cm, shape=(cols.value,)).astype(np.int64) if cols.value else np.zeros(0, np.int64)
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
        k = np.searchsorted(self.colmap, cols[~own]) if len(self.colmap) else np.zeros(np.count_nonzero(~own), int)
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
            r, c = rows[s], lcol[s]
            ptr, jcols = self.ptr[p], self.cols[p]
            width = np.int64(max(int(jcols.max(initial=0)), int(c.max(initial=0))) + 1)
            keys = np.repeat(np.arange(self.n_rows, dtype=np.int64), np.diff(ptr)) * width + jcols
            want = r * width + c
            at = np.minimum(np.searchsorted(keys, want), max(len(keys) - 1, 0))
            if len(want) and (len(keys) == 0 or np.any(keys[at] != want)):
                raise RuntimeError("an entry is missing from the matrix pattern")
            sel.append(s)
            pos.append(at)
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
            vals[p] = values[s]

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
