"""One PETSc matrix for the coupled system: dolfinx elements plus bond trusses.

The sparsity pattern holds the element couplings and every bond coupling
(PD row i, family column j, possibly owned by another rank: the extended index
map ghosts it) before the matrix is created. dolfinx assembles the continuum
into it; the rows of PD nodes are then cleared, and the bond stiffness is
written into them through precomputed positions in PETSc's CSR arrays. Rows of
constrained dofs are identity rows (the matrix is not symmetric anyway), so the
reactions come from the unconstrained operator.

Bond kinematics are linearised (small displacements): stretch
``s = e . (u_j - u_i) / L`` along the reference direction e. A bond law returns
per bond a force factor ``phi(s)`` and tangent ``dphi/ds`` (``phi = s`` when
elastic); the internal force of PD node i is ``-sum_j k L phi e`` and its
stiffness ``k dphi/ds e e^T`` (k = c beta V_i V_j / L).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from petsc4py import PETSc

from . import _dolfinx as dfx
from .petsc_csr import CSRView, Slots

_BLOCK_R = np.array([0, 0, 1, 1])  # row of each entry of a 2 x 2 block, row-major


class CoupledOperator:
    """Stiffness, internal forces and reactions of a :class:`CoupledModel`.

    Args:
        model: the coupled model.
        constrained: owned local scalar dofs with a Dirichlet condition.
    """

    def __init__(self, model, constrained: np.ndarray):
        self.model = model
        self.comm = model.comm
        nodes, fam = model.nodes, model.family
        self.n_owned = nodes.n_owned
        self.constrained = np.unique(np.asarray(constrained, dtype=np.int64))
        self.imap = fam.imap if fam is not None else nodes.imap
        # Every entry of the pattern is stored (as zero) from the start, so that
        # every bond entry has a fixed place in PETSc's CSR arrays.
        ptr, cols = _scalar_csr(*self._pattern())
        blocks = fam.global_index if fam is not None else nodes.global_index
        self.A = dfx.matrix_from_csr(self.comm, ptr, cols, 2 * self.imap.size_global, blocks, 2)
        self._A = CSRView(self.A)
        self._assemble_continuum()
        self._setup_bonds()
        self._u_ext = dfx.ghosted_vector(self.imap, 2) if self.comm.size > 1 else None

    # --- structure ------------------------------------------------------------------
    def _pattern(self) -> tuple[np.ndarray, np.ndarray]:
        """Block CSR (owned rows, sorted global columns): elements, bonds, diagonal.

        dolfinx gives the element couplings of the FEM cells (rows of
        partition-boundary nodes gathered from every rank); the bonds belong
        to the rank owning their PD node, so they need no communication.
        """
        model, nodes, fam = self.model, self.model.nodes, self.model.family
        n_own = nodes.n_owned
        offsets, ecols = dfx.form_pattern(model.a)
        rows = [np.repeat(np.arange(n_own), np.diff(offsets)), np.arange(n_own)]
        cols = [ecols, nodes.global_index[:n_own]]
        if fam is not None and fam.n_bonds:
            rows.append(fam.i)
            cols.append(fam.global_index[fam.j])
        rows, cols = np.concatenate(rows), np.concatenate(cols)
        ones = np.ones(len(rows), dtype=np.int8)
        adj = sp.csr_matrix((ones, (rows, cols)), shape=(n_own, self.imap.size_global))
        adj.sum_duplicates()  # sorts the columns of every row
        return adj.indptr.astype(np.int64), adj.indices.astype(np.int64)

    def _assemble_continuum(self) -> None:
        """Continuum into A (once); K = its element rows, for the internal forces.

        K is a copy of A without the PD rows (their entries removed, so K's
        product costs the element rows only); A then gets its PD rows cleared
        and identity rows at the constrained dofs.
        """
        pd_rows = _dofs(self.model.nodes.pd_owned)
        self.A.zeroEntries()
        dfx.assemble_matrix(self.A, self.model.a)
        self.A.assemble()
        self.K = self.A.duplicate(copy=True)
        self.K.setOption(PETSc.Mat.Option.KEEP_NONZERO_PATTERN, False)
        self.K.zeroRows((pd_rows + self._A.rstart).astype(PETSc.IntType), diag=0.0)
        self._A.zero_rows(np.concatenate([pd_rows, self.constrained]))
        if len(self.constrained):
            rows = self.constrained
            one = self._A.locate(rows, rows + self._A.rstart)
            self._A.write(one, np.ones(len(rows)))

    def _setup_bonds(self) -> None:
        model, fam = self.model, self.model.family
        # `has_bonds` is the same on every rank (a PD zone exists); a rank may own no bond.
        self.has_bonds = fam is not None
        self.n_bonds = fam.n_bonds if fam is not None else 0
        self._written = None  # tangent last written into A
        self._at_off = self._at_diag = None
        if not self.has_bonds:
            return
        self.k = model.bond_stiffness()
        e = fam.direction
        self.kL = self.k * fam.length
        self.e = e
        self._ee = np.column_stack([e[:, 0] ** 2, e[:, 0] * e[:, 1], e[:, 0] * e[:, 1], e[:, 1] ** 2])
        self._kee = self.k[:, None] * self._ee
        self._off = self._slots(fam.i, fam.global_index[fam.j])
        self.pd_nodes = model.nodes.pd_owned
        # PD nodes with a constrained dof have an identity row there: the block's pivot is the
        # other dof's diagonal entry (both constrained: never singular, never guarded)
        fixed = np.zeros(2 * self.n_owned, dtype=bool)
        fixed[self.constrained] = True
        self._fixed_x, self._fixed_y = fixed[2 * self.pd_nodes], fixed[2 * self.pd_nodes + 1]
        self._owner = np.searchsorted(self.pd_nodes, fam.i)
        # Bonds are sorted by node: the diagonal blocks are sums over runs of bonds.
        self._with_bonds, self._first = np.unique(self._owner, return_index=True)
        self._diag = self._slots(self.pd_nodes, fam.global_index[self.pd_nodes])
        # Full intact stiffness of each PD node: the scale of the singularity guard
        # (a node without any bond gets the mean, so its block stays invertible).
        k_ref = np.bincount(self._owner, self.k, minlength=len(self.pd_nodes))
        k_mean = self.comm.allreduce(float(self.k.sum())) / max(self.comm.allreduce(len(self.k)), 1)
        k_ref[k_ref == 0] = k_mean * len(model.family.template.beta)
        self._k_ref = k_ref
        # Sparse kinematics: stretch = S u (n_bonds x 2 n_ext), PD force = G (k L phi).
        self._S = _stretch_matrix(fam, e)
        nb = self.n_bonds
        rows2 = np.column_stack([2 * fam.i, 2 * fam.i + 1]).ravel()
        self._G = sp.csr_matrix(
            (-e.ravel(), (rows2, np.repeat(np.arange(nb), 2))), shape=(2 * self.n_owned, nb)
        )
        self.partner = _partners(fam)

    def _slots(self, nodes: np.ndarray, columns: np.ndarray) -> Slots:
        """Slots of the 2 x 2 blocks (local node, global node) outside constrained rows."""
        slots = self._A.locate_blocks(nodes, columns, 2)
        free = np.ones(2 * self.n_owned, dtype=bool)
        free[self.constrained] = False
        rows = (2 * np.asarray(nodes, dtype=np.int64)[:, None] + _BLOCK_R).ravel()
        keep = [free[rows[s]] for s in slots.sel]
        sel = [s[k] for s, k in zip(slots.sel, keep)]
        return Slots(sel, [p[k] for p, k in zip(slots.pos, keep)], n_values=len(rows))

    # --- kinematics -----------------------------------------------------------------
    def gather(self, u: PETSc.Vec) -> np.ndarray:
        """Displacements (n_ext, 2) of all local nodes incl. bond-family ghosts."""
        if self._u_ext is None:
            return u.getArray(readonly=True).reshape(-1, 2)
        self._u_ext.getArray()[:] = u.getArray(readonly=True)
        self._u_ext.ghostUpdate(addv=PETSc.InsertMode.INSERT, mode=PETSc.ScatterMode.FORWARD)
        with self._u_ext.localForm() as loc:
            return loc.getArray(readonly=True).reshape(-1, 2).copy()

    def stretch(self, U: np.ndarray) -> np.ndarray:
        """Linearised stretch of every local bond for nodal displacements U (n_ext, 2)."""
        if not self.has_bonds:
            return np.zeros(0)
        return self._S @ U.reshape(-1)

    # --- operators ------------------------------------------------------------------
    def jacobian(self, tangent: np.ndarray | None = None) -> PETSc.Mat:
        """Refresh the PD rows of A with bond tangents ``k dphi/ds`` (1 = elastic).

        Only the entries of bonds whose tangent changed since the last call, and
        the diagonal blocks of their nodes, are written (a few dozen bonds in a
        Newton iteration of a softening run); each diagonal block is summed
        afresh over all bonds of its node, so A is the same, to the last bit, as
        when written whole.
        """
        if self.has_bonds:
            t = np.ones(self.n_bonds) if tangent is None else np.asarray(tangent, dtype=float)
            changed = None if self._written is None else np.flatnonzero(t != self._written)
            if changed is None or 4 * len(changed) > self.n_bonds:
                self._write_all(t)
            elif len(changed):
                self._write_changed(t, changed)
            self.tangent = t
        self._A.changed()
        return self.A

    def _write_all(self, t: np.ndarray) -> None:
        kt = self._kee * t[:, None]
        diag = np.zeros((len(self.pd_nodes), 4))
        if self.n_bonds:
            diag[self._with_bonds] = np.add.reduceat(kt, self._first, axis=0)
        self._diag_sum = diag.copy()
        self.guarded = self._guard(diag)
        np.negative(kt, out=kt)
        self._A.write(self._off, kt.reshape(-1))
        self._A.write(self._diag, diag.reshape(-1))
        self._written = t.copy()

    def _write_changed(self, t: np.ndarray, changed: np.ndarray) -> None:
        if self._at_off is None:  # value -> CSR position maps, built when first needed
            self._at_off, self._at_diag = self._off.position_of_value(), self._diag.position_of_value()
        nodes = np.unique(self._owner[changed])
        k = np.searchsorted(self._with_bonds, nodes)
        start, stop = self._first[k], np.append(self._first, self.n_bonds)[k + 1]
        n = stop - start
        bonds = np.repeat(start - (np.cumsum(n) - n), n) + np.arange(int(n.sum()))
        self._diag_sum[nodes] = np.add.reduceat(self._kee[bonds] * t[bonds, None], np.cumsum(n) - n, axis=0)
        diag = self._diag_sum.copy()
        self.guarded = self._guard(diag)  # a block's guard changes only with its own bonds
        four = np.arange(4)
        self._A.write_some(self._at_diag, (4 * nodes[:, None] + four).ravel(), diag[nodes].ravel())
        kt = -(self._kee[changed] * t[changed, None])
        self._A.write_some(self._at_off, (4 * changed[:, None] + four).ravel(), kt.ravel())
        self._written[changed] = t[changed]

    def _guard(self, diag: np.ndarray) -> np.ndarray:
        """Keep the diagonal block of a PD node invertible when its bonds are broken.

        Only the Jacobian changes (the residual of a detached node is its load,
        zero in practice), so Newton converges to the same solution. Only the
        eigenvalue nearest zero counts: a block made negative by softening bonds
        is invertible and is left alone (guarding it would change the matrix,
        and force a new factorisation, each time softening bonds tip a block over).
        """
        a, b, d = diag[:, 0], diag[:, 1], diag[:, 3]
        mean, radius = 0.5 * (a + d), np.sqrt(0.25 * (a - d) ** 2 + b * b)
        # the eigenvalue nearest zero: a block can be negative one way and detached the other
        smallest = np.minimum(np.abs(mean - radius), np.abs(mean + radius))
        fx, fy = self._fixed_x, self._fixed_y
        smallest = np.where(fx, np.abs(d), np.where(fy, np.abs(a), smallest))
        weak = (smallest < 1e-8 * self._k_ref) & ~(fx & fy)
        if np.any(weak):
            reg = 1e-6 * self._k_ref[weak]
            diag[weak, 0] += reg
            diag[weak, 3] += reg
        return weak

    def internal_force(self, u: PETSc.Vec, f: PETSc.Vec, phi: np.ndarray | None = None, U=None) -> None:
        """f = element forces (FEM rows) + bond forces (PD rows) of displacement u.

        Args:
            phi: force factor per bond (``None``: elastic, phi = s).
            U: gathered displacements, if already at hand.
        """
        self.K.mult(u, f)
        if not self.has_bonds:
            return
        if phi is None:
            phi = self.stretch(self.gather(u) if U is None else U)
        f.getArray()[:] += self._G @ (self.kL * phi)

    def destroy(self) -> None:
        for obj in (self.A, self.K, self._u_ext):
            if obj is not None:
                obj.destroy()


def _partners(fam) -> np.ndarray:
    """Index of the reverse bond j -> i held on this rank, or -1.

    A node has at most one bond per template offset, so the reverse of bond
    (i, kind) is entry (j, opposite kind) of a table of bond numbers.
    """
    nb = fam.n_bonds
    if nb == 0:
        return np.zeros(0, dtype=np.int64)
    nodes = np.unique(fam.i)
    table = np.full((len(nodes), len(fam.template.beta)), -1, dtype=np.int64)
    table[np.searchsorted(nodes, fam.i), fam.kind] = np.arange(nb)
    at = np.minimum(np.searchsorted(nodes, fam.j), len(nodes) - 1)
    held = nodes[at] == fam.j
    out = np.full(nb, -1, dtype=np.int64)
    out[held] = table[at[held], fam.template.opposite[fam.kind[held]]]
    return out


def _scalar_csr(ptr: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Scalar CSR of a block CSR with full 2 x 2 blocks: block (r, c) -> rows 2r, 2r+1 x cols 2c, 2c+1."""
    n = np.diff(ptr)
    pair = (2 * cols[:, None] + np.arange(2)).ravel()  # scalar columns of each block row, in order
    length = np.repeat(2 * n, 2)  # both scalar rows of block row r hold the same 2 n_r columns
    start = np.repeat(2 * ptr[:-1], 2)
    sptr = np.concatenate([[0], np.cumsum(length)])
    gather = np.repeat(start - sptr[:-1], length) + np.arange(sptr[-1])
    return sptr, pair[gather]


def _dofs(nodes: np.ndarray) -> np.ndarray:
    return (2 * np.asarray(nodes, dtype=np.int64)[:, None] + np.arange(2)).ravel()


def _stretch_matrix(fam, e: np.ndarray) -> sp.csr_matrix:
    """S with stretch = S u: row b holds e_b / L_b at node j's dofs and -e_b / L_b at node i's.

    Each row's four entries are stored (and so summed) in the order of the two nodes' global
    numbers: i -> j and j -> i of a PD-PD pair then sum the same four products in the same order
    and their stretches are equal to the last bit on any partition. Summed in the order of the
    local dofs (CSR's sorted columns), a pair split between two ranks came out 1 ulp apart in a
    third of the cases: sequential PMB broke one direction of it and went on (review).
    """
    nb = fam.n_bonds
    ve = e / fam.length[:, None]
    near = np.column_stack([2 * fam.i, 2 * fam.i + 1])
    far = np.column_stack([2 * fam.j, 2 * fam.j + 1])
    first = (fam.global_index[fam.i] < fam.global_index[fam.j])[:, None]
    cols = np.where(first, np.hstack([near, far]), np.hstack([far, near]))
    vals = np.where(first, np.hstack([-ve, ve]), np.hstack([ve, -ve]))
    indptr = 4 * np.arange(nb + 1, dtype=np.int64)
    S = sp.csr_matrix((vals.ravel(), cols.ravel(), indptr), shape=(nb, 2 * fam.n_ext))
    S.has_sorted_indices = False  # the order is the point: nothing may sort it
    return S
