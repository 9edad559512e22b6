"""Exact solves that reuse one LU factorisation while bonds break.

Between two factorisations the Jacobian changes only where bond tangents
changed (a bond breaking, softening, unloading). Each directed bond b with a
tangent change dt_b adds a rank-one term to the matrix::

    A = A0 + sum_b u_b d_b v_b^T,   d_b = k_b dt_b,
    u_b = e_b at the (unconstrained) dofs of node i,   v_b^T x = e_b . (x_i - x_j) = L_b s_b(x)

so A^{-1} follows from the factorisation of A0 by the Sherman-Morrison-Woodbury
formula: with W = A0^{-1} U (one multi-right-hand-side solve per batch of new
bonds) and the small dense capacitance matrix C = I + D V^T W,

    A^{-1} b = y - W C^{-1} D V^T y,   y = A0^{-1} b

(this form needs no D^{-1}: a tangent that goes back to its factorised value,
as at the kink of the bilinear law, simply gives d_b = 0).

``V^T x`` is the bond stretch of x times L, so no V matrix is stored; W is kept
with its ghost rows (bond-family nodes of other ranks) so that V^T W needs no
further communication. V^T W reads W only at bond ends; where those are few
among the nodes (a small PD zone in a large mesh) W is stored at the bond ends
only, and W z is applied as A0^{-1} (U z), one more triangular solve.

A new factorisation is made when the rank would pass ``max_rank``, when a
node's singularity guard switches, after a factorisation that found null pivots
(a singular Jacobian, its free motion fixed: the corrections need A0 itself), or
when C is ill-conditioned (a reference
factorisation made while part of the body hung by bonds of nearly zero
tangent: the corrections would lose digits, :data:`RCOND_MIN`). The result is
exact up to round-off: Newton sees its true Jacobian.

Used as a PETSc ``python`` preconditioner under KSP ``preonly``.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla
from mpi4py import MPI
from petsc4py import PETSc

# bytes of W (all nodes incl. ghosts, max_rank columns, summed over ranks) from which rows="auto"
# keeps the bond ends only: a memory threshold (bench "lowrank rows": 0.73 of the memory, 1.01-1.11
# of the time at 322,000 dofs); below it the memory saved is not worth one more solve per application
ROWS_BUDGET = 512 * 2**20
ROWS = ("auto", "all", "bond-ends")  # the choices of LowRankLU's `rows`
# smallest reciprocal condition number of the capacitance matrix C before a refactorisation: the
# corrections lose about log10(1 / rcond) digits (1e-10 of the solution at 1e-8, 6e-7 at 2.4e-13, when
# the reference factorisation had a part hanging by bonds of tangent 1e-12); the damage runs of
# the demos stay above 1.9e-6
RCOND_MIN = 1e-8


class LowRankLU:
    """PETSc python PC context: LU of a reference Jacobian + Woodbury corrections.

    Args:
        operator: the :class:`~pdcouple.assembly.CoupledOperator` whose matrix A
            is the Jacobian (its ``tangent`` and ``guarded`` describe A).
        prefix: options prefix; the inner LU solver uses ``<prefix>lu_``.
        max_rank: largest number of bond corrections before refactorising.
        chunk: columns per multi-right-hand-side solve (bounds the work memory).
        rows: rows of W kept: ``"all"`` nodes, the ``"bond-ends"`` only, or
            ``"auto"``: the bond ends when they are at most half of the nodes and
            W at `max_rank` columns on all nodes would take more than
            :data:`ROWS_BUDGET` bytes.
    """

    def __init__(self, operator, prefix: str, max_rank: int = 400, chunk: int = 64, rows: str = "auto"):
        self.op = operator
        if rows not in ROWS:
            raise ValueError(f"rows = {rows!r} is not one of {', '.join(ROWS)}")
        self.comm = operator.comm
        self.max_rank = int(max_rank)
        self.chunk = max(min(int(chunk), self.max_rank), 1)  # a page holds `chunk` columns
        self.P = operator.A.duplicate(copy=False)
        self.lu = PETSc.KSP().create(self.comm)
        self.lu.setOptionsPrefix(prefix + "lu_")
        self.lu.setType("preonly")
        pc = self.lu.getPC()
        pc.setType("lu")
        pc.setFactorSolverType("mumps")
        self.lu.setFromOptions()
        self.t_ref = None
        self.guard_ref = None
        self._failed = False  # the last factorisation failed (singular matrix): redo it from scratch
        self.failed_factorisations = 0
        self.factorisations = 0
        self.null_pivots = 0  # of the last factorisation (MUMPS INFOG(28), with ICNTL(24) on)
        self.reasons = {"guard": 0, "split": 0, "rank": 0, "conditioning": 0, "null pivots": 0}
        self.n_dof = 2 * operator.n_owned
        # W = A0^{-1} U on every local node incl. ghosts (or at the bond ends only, `_row_of`), in
        # pages of `chunk` columns: a batch of new
        # columns is stored without copying the old ones, and the pages are kept across factorisations
        # (allocating W again after each one fragmented the heap: the process grew by W's size at
        # every refactorisation)
        self._n_ext = operator.model.family.n_ext if operator.has_bonds else 0
        self._row_of = self._kept_rows(rows)  # node -> row of W, or None: all nodes
        self._kept = None if self._row_of is None else np.flatnonzero(self._row_of >= 0)
        self._n_rows = self._n_ext if self._kept is None else len(self._kept)
        self._pages: list[np.ndarray] = []
        self._w = self._t = None  # work vectors of the bond-end storage
        self._reset()

    def _kept_rows(self, rows: str) -> np.ndarray | None:
        """Row of W of every local node (-1: not stored), or None when W keeps all nodes."""
        if not self.op.has_bonds or rows == "all":
            return None
        fam = self.op.model.family
        ends = np.unique(np.concatenate([fam.i, fam.j]))
        if rows == "auto":  # the same decision on every rank (apply's extra solve is collective)
            n_ends, n_ext = self.comm.allreduce(len(ends)), self.comm.allreduce(self._n_ext)
            if 2 * n_ends > n_ext or 16 * self.max_rank * n_ext <= ROWS_BUDGET:
                return None
        row_of = np.full(self._n_ext, -1, dtype=np.int64)
        row_of[ends] = np.arange(len(ends))
        return row_of

    def _reset(self) -> None:
        self.cols = np.zeros(0, dtype=np.int64)  # local bond of each local column
        self.mates = np.zeros(0, dtype=np.int64)  # reverse bond merged into the column, or -1
        self.counts: list[np.ndarray] = []  # per block: columns on every rank
        self._rank = 0  # their sum
        self.perm = np.zeros(0, dtype=np.int64)  # rank-major gather -> block-major columns
        self.gcols = np.zeros(0, dtype=np.int64)  # global column of each local column
        self.C = np.zeros((0, 0))
        self.C_lu = None
        self.included = np.zeros(self.op.n_bonds, bool)

    @property
    def rank(self) -> int:
        """Number of columns (corrections) since the last factorisation."""
        return self._rank

    # --- PETSc python PC interface ----------------------------------------------------
    def setUp(self, pc) -> None:
        op = self.op
        if self.t_ref is None or not op.has_bonds or self._failed:
            return self._refactor()
        if self.null_pivots:  # the factor is of A0 with its null pivots fixed, not of A0: the
            # corrections of A0 did not give the new A (a pure PD beam's relaxation stalled, review)
            self.reasons["null pivots"] += 1
            return self._refactor()
        dt = op.tangent - self.t_ref
        new = np.flatnonzero((dt != 0.0) & ~self.included)
        m = self.mates >= 0
        split = np.any(dt[self.cols[m]] != dt[self.mates[m]])
        reps, mates = self._pair(new, dt) if len(new) else (new, new)
        n_new = self.comm.allreduce(len(reps))  # columns: a pair changing alike takes one
        guard = not np.array_equal(op.guarded, self.guard_ref)
        why = self.comm.allreduce(int(guard) | 2 * int(split), op=MPI.BOR)  # the same on every rank
        if why or self.rank + n_new > self.max_rank:
            self.reasons["guard" if why & 1 else "split" if why else "rank"] += 1
            return self._refactor()
        if n_new:
            self._add(new, reps, mates)
        if self.rank:
            d = (op.k * dt)[self.cols]
            self.d = np.concatenate(self.comm.allgather(d))[self.perm] if self.comm.size > 1 else d
            # C = I + D V^T W: defined also for columns whose tangent went back (d = 0).
            C = self.d[:, None] * self.C
            C[np.diag_indices_from(C)] += 1.0
            self.C_lu = sla.lu_factor(C, check_finite=False)
            if self._ill_conditioned(C):
                self.reasons["conditioning"] += 1
                return self._refactor()

    def apply(self, pc, b: PETSc.Vec, x: PETSc.Vec) -> None:
        self.lu.solve(b, x)
        if self.lu.getConvergedReason() < 0:  # the factorisation failed (the same on every rank)
            # MUMPS does not recover from a failed factorisation: the next one starts afresh.
            # A NaN step makes SNES report the failure (a Python PC cannot set its failed reason).
            self._failed = True
            self.failed_factorisations += 1
            x.set(np.nan)
            return
        if not self.rank:
            return
        z = sla.lu_solve(self.C_lu, self.d * self._vt(self.op.gather(x)), check_finite=False)
        if self._row_of is not None:
            return self._subtract_solve(x, z)
        y, n, c0 = x.getArray(), self.op.n_owned, 0
        for page, k in self._used_pages():
            y -= page[:n].reshape(self.n_dof, -1)[:, :k] @ z[c0 : c0 + k]
            c0 += k

    def _subtract_solve(self, x: PETSc.Vec, z: np.ndarray) -> None:
        """x -= A0^{-1} (U z): W z without W's rows away from the bond ends."""
        if self._w is None:
            self._w, self._t = x.duplicate(), x.duplicate()
        w = self._w.getArray()
        w[:] = 0.0
        nodes, vectors, column = self._u_entries(self.cols, self.mates)
        np.add.at(w.reshape(-1, 2), nodes, vectors * z[self.gcols[column], None])
        w[self.op.constrained] = 0.0
        self.lu.solve(self._w, self._t)
        x.axpy(-1.0, self._t)

    # --- internals --------------------------------------------------------------------
    def _ill_conditioned(self, C: np.ndarray) -> bool:
        """C's reciprocal condition number (LAPACK's estimate from its LU) below :data:`RCOND_MIN`.

        C is the same on every rank (built from gathered columns); the minimum over the
        ranks makes the decision collective all the same.
        """
        rcond, _ = sla.lapack.dgecon(self.C_lu[0], np.abs(C).sum(axis=0).max(), norm="1")
        return self.comm.allreduce(rcond, op=MPI.MIN) < RCOND_MIN

    def _vt(self, X: np.ndarray) -> np.ndarray:
        """V^T of nodal fields X (n_ext, 2[, m]) for the columns, in global column order."""
        fam = self.op.model.family
        b = self.cols
        d = X[fam.i[b]] - X[fam.j[b]]
        local = np.einsum("bc,bc...->b...", self.op.e[b], d)
        if self.comm.size == 1:
            return local
        return np.concatenate(self.comm.allgather(local))[self.perm]

    def _refactor(self) -> None:
        if self._failed:
            self.lu.reset()
            self._failed = False
        self.op.A.copy(self.P, structure=PETSc.Mat.Structure.SAME_NONZERO_PATTERN)
        self.lu.setOperators(self.P)
        self.lu.setUp()
        self.factorisations += 1
        F = self.lu.getPC().getFactorMatrix()
        self.null_pivots = int(F.getMumpsInfog(28)) if F.getMumpsInfog(1) >= 0 else 0
        if self.op.has_bonds:
            self.t_ref = self.op.tangent.copy()
            self.guard_ref = self.op.guarded.copy()
        self._reset()

    def _pair(self, bonds: np.ndarray, dt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Merge i -> j and j -> i into one column when both change alike.

        Their v vectors are equal (e_ji = -e_ij), so u_ij d v^T + u_ji d v^T
        = (u_ij + u_ji) d v^T: a broken PD-PD bond pair costs one column.
        """
        mate = self.op.partner[bonds]
        is_new = np.zeros(self.op.n_bonds, bool)
        is_new[bonds] = True
        ok = mate >= 0
        ok[ok] = is_new[mate[ok]] & (dt[mate[ok]] == dt[bonds[ok]])
        keep = ~ok | (bonds < mate)
        return bonds[keep], np.where(ok, mate, -1)[keep]

    def _add(self, bonds: np.ndarray, reps: np.ndarray, mates: np.ndarray) -> None:
        """Append the columns of newly changed bonds (`reps`, with merged `mates`, see
        :meth:`_pair`): W, and the capacitance blocks."""
        op, fam, comm = self.op, self.op.model.family, self.comm
        counts = np.array(comm.allgather(len(reps)))
        n, off = int(counts.sum()), int(counts[: comm.rank].sum())
        r_old = self.rank
        # Capacitance blocks: old rows x new columns, new rows x all columns.
        old_new = np.zeros((r_old, n))
        for c0, X in self._solve_columns(reps, mates, off, n):
            self._store(r_old + c0, X)
            if r_old:
                old_new[:, c0 : c0 + X.shape[2]] = self._vt(X)
        self.cols = np.concatenate([self.cols, reps])
        self.mates = np.concatenate([self.mates, mates])
        self.gcols = np.concatenate([self.gcols, r_old + off + np.arange(len(reps))])
        self.counts.append(counts)
        self._rank += n
        self._permutation()
        m = self.rank
        d = self._rows(fam.i[reps]) - self._rows(fam.j[reps])
        new_rows = np.einsum("bc,bc...->b...", op.e[reps], d)
        new_rows = np.concatenate(comm.allgather(new_rows)) if comm.size > 1 else new_rows
        C = np.zeros((m, m))
        C[:r_old, :r_old] = self.C
        C[:r_old, r_old:] = old_new
        C[r_old:, :] = new_rows
        self.C = C
        self.included[bonds] = True

    def _solve_columns(self, reps: np.ndarray, mates: np.ndarray, off: int, n: int):
        """A0^{-1} U for the n new global columns (this rank's from `off`), ``chunk`` at a time.

        Yields (first column, values (n_ext, 2, k)); the values are valid until the
        next one is asked for. The dense work matrices hold rows x chunk values, not rows x n.
        U goes to MUMPS as a sparse right-hand side (two or four entries a column),
        so that the forward elimination visits only the fronts on the paths from
        those entries to the root (a third to a half faster than dense columns).
        """
        op = self.op
        rows, N = op.A.getLocalSize()[0], op.A.getSize()[0]
        F = self.lu.getPC().getFactorMatrix()
        nodes, vectors, column = self._u_entries(reps, mates)
        dofs = 2 * nodes[:, None] + np.arange(2)
        free = ~np.isin(dofs, op.constrained)
        r0 = op.A.getOwnershipRange()[0]
        gdofs, gcol = (r0 + dofs)[free], np.broadcast_to((off + column)[:, None], dofs.shape)[free]
        values = vectors[free]
        for c0 in range(0, n, self.chunk):
            k = min(self.chunk, n - c0)
            mine = (gcol >= c0) & (gcol < c0 + k)
            B, Bt = _sparse_rhs(self.comm, N, k, gcol[mine] - c0, gdofs[mine], values[mine])
            X = PETSc.Mat().createDense([(rows, N), (None, k)], comm=self.comm)
            X.setUp()
            try:
                F.matSolve(B, X)
                if self.comm.size == 1:  # no ghosts: the rows are all the nodes
                    yield c0, X.getDenseArray().reshape(-1, 2, k)
                else:
                    yield c0, np.stack([self._column_ext(X, c) for c in range(k)], axis=2)
            finally:  # also when the consumer fails or stops early
                for obj in (B, Bt, X):
                    obj.destroy()

    def _u_entries(self, reps: np.ndarray, mates: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """U's columns for bonds `reps` with merged `mates`: (owned node, e, column) of each entry.

        Column c is e_b at the dofs of node i of its bond b, plus e_m at node i of its
        merged reverse bond m (another node), zero elsewhere.
        """
        fam, e = self.op.model.family, self.op.e
        paired = np.flatnonzero(mates >= 0)
        nodes = np.concatenate([fam.i[reps], fam.i[mates[paired]]])
        vectors = np.concatenate([e[reps], e[mates[paired]]])
        return nodes, vectors, np.concatenate([np.arange(len(reps)), paired])

    def _used_pages(self) -> list[tuple[np.ndarray, int]]:
        """(page, columns used in it) over the columns of W."""
        r, q = self.rank, self.chunk
        return [(page, min(q, r - p * q)) for p, page in enumerate(self._pages[: -(-r // q)])]

    def _rows(self, nodes: np.ndarray) -> np.ndarray:
        """W at the given local nodes (bond ends), (len(nodes), 2, rank)."""
        rows = nodes if self._row_of is None else self._row_of[nodes]
        blocks = [page[rows, :, :k] for page, k in self._used_pages()]
        return np.concatenate(blocks, axis=2) if blocks else np.zeros((len(nodes), 2, 0))

    def _store(self, start: int, X: np.ndarray) -> None:
        """Write columns X (n_ext, 2, k) of W from column `start` on, adding pages as needed."""
        if self._row_of is not None:
            X = X[self._kept]  # row_of numbers the bond ends in increasing order
        q, c = self.chunk, 0
        while c < X.shape[2]:
            p, slot = divmod(start + c, q)
            while p >= len(self._pages):
                self._pages.append(np.empty((self._n_rows, 2, q)))
            k = min(q - slot, X.shape[2] - c)
            self._pages[p][:, :, slot : slot + k] = X[:, :, c : c + k]
            c += k

    def _column_ext(self, Wm: PETSc.Mat, c: int) -> np.ndarray:
        v = Wm.getColumnVector(c)
        out = self.op.gather(v).copy()
        v.destroy()
        return out

    def _permutation(self) -> None:
        """Map the rank-major allgather of local columns to block-major global columns."""
        counts = np.array(self.counts)  # blocks x ranks
        nb, nr = counts.shape
        starts = np.concatenate([[0], np.cumsum(counts.ravel())])  # block-major, rank-minor
        per_rank = [
            np.concatenate([np.arange(starts[b * nr + r], starts[b * nr + r + 1]) for b in range(nb)])
            for r in range(nr)
        ]
        gathered = np.concatenate(per_rank)  # column index of each gathered entry
        self.perm = np.argsort(gathered, kind="stable")

    def destroy(self, pc=None) -> None:
        self._pages = []  # W: the problem may outlive its solver (e.g. for its fields)
        for v in (self._w, self._t):
            if v is not None:
                v.destroy()
        self._w = self._t = None
        self.lu.destroy()
        self.P.destroy()


def _sparse_rhs(comm, N: int, k: int, cols: np.ndarray, dofs: np.ndarray, values: np.ndarray):
    """The N x k right-hand side with entries (dofs, cols) = values, as MUMPS takes it sparse.

    MUMPS reads a sparse right-hand side by columns, so PETSc passes it as the
    transpose of an AIJ matrix; under MPI it reads it on the host alone (the
    diagonal block of rank 0), so the k x N matrix lives there whole and the
    other ranks send their entries at assembly.
    """
    root = comm.rank == 0
    Bt = PETSc.Mat().createAIJ([(k if root else 0, k), (N if root else 0, N)], comm=comm)
    Bt.setPreallocationNNZ((np.full(k, 4, dtype=PETSc.IntType), 0) if root else (0, 0))
    Bt.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, False)
    Bt.setUp()
    if len(cols):
        order = np.argsort(cols, kind="stable")
        rows, start = np.unique(cols[order], return_index=True)
        ptr, J = np.append(start, len(cols)).astype(PETSc.IntType), dofs[order].astype(PETSc.IntType)
        add = PETSc.InsertMode.ADD_VALUES
        Bt.setValuesIJV(ptr, J, values[order], addv=add, rowmap=rows.astype(PETSc.IntType))
    Bt.assemble()
    return PETSc.Mat().createTranspose(Bt), Bt
