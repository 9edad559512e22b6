"""Strain and stress of a displacement field, per cell, for output and checks.

The strain of a cell is the symmetric gradient of the P1 / Q1 interpolant of the
nodal displacements at the cell's centre: exact for a linear field, in every
cell, FEM, hybrid or PD. The stress is the continuum's, sigma = 2 mu eps +
lambda tr(eps) I with the cell's material (plane stress or strain), in PD cells
with PD's own Poisson ratio (1/3 plane stress, 1/4 plane strain), the one the
bonds have. In the PD zone these are the interpolant's strain and the stress it
would carry in a continuum: bonds have no stress of their own, and next to a free
edge the bonds are softer than that continuum (PD's surface effect), so the
stress there reads high for the forces the bonds carry. A broken bond is not
seen: across a crack the strain of a cell is its opening over the cell.
"""

from __future__ import annotations

import numpy as np

from . import _dolfinx as dfx
from .errors import PdcoupleError, raise_on_all
from .material import pd_poisson_ratio, plane_lame

# Shape function gradients at the cell centre, reference coordinates (dolfinx vertex order).
_GRAD_CENTRE = {
    "quadrilateral": 0.5 * np.array([[-1.0, -1.0], [1.0, -1.0], [-1.0, 1.0], [1.0, 1.0]]),
    "triangle": np.array([[-1.0, -1.0], [1.0, 0.0], [0.0, 1.0]]),
}
COMPONENTS = ("xx", "yy", "xy")


def _nodal(model, u) -> np.ndarray:
    """(n_local, 2) nodal displacements of a Function on ``model.V`` or an array (collective)."""
    n, U, message = model.nodes.n_local, None, None
    if isinstance(u, dfx.Function):
        if dfx.same_space(u, model.V):
            U = dfx.function_array(u).reshape(-1, 2)
        else:
            message = "u is a Function on another space than model.V (interpolate it into model.V first)"
    else:
        U = np.asarray(u, dtype=float)
        if U.shape not in ((n, 2), (2 * n,)):
            message = (
                f"u has shape {U.shape}; the nodal displacements need {n} local nodes (owned, then "
                "ghosts) by 2, or a Function on model.V"
            )
    # on every rank: owned values alone pass on a rank without ghosts (review)
    raise_on_all(model.comm, message, PdcoupleError)
    return U.reshape(-1, 2)


def cell_strain(model, u) -> np.ndarray:
    """Strain (exx, eyy, exy) at the centre of every local cell, shape (n_cells, 3) (collective).

    Args:
        model: the :class:`~pdcouple.model.CoupledModel`.
        u: displacement: a Function on ``model.V`` or an (n_local, 2) node array (owned
            nodes, then ghosts; their values must be current, as ``problem.u``'s are after a
            solve).

    Returns:
        exy is the tensor component (half the engineering shear strain).
    """
    return strain_of(*gradient_operator(model), _nodal(model, u))


def gradient_operator(model, cells: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The cells' nodes (n, k) and the gradients (n, k, 2) of their shape functions at the centre,
    for :func:`strain_of`; `cells`: local cell indices (default all)."""
    nodes = model.nodes
    dN = _GRAD_CENTRE[model.domain.cell_type]  # (k, 2)
    conn = nodes.cells if cells is None else nodes.cells[cells]
    J = np.einsum("nai,ak->nik", nodes.x[conn], dN)
    return conn, np.einsum("ak,nkj->naj", dN, np.linalg.inv(J))


def strain_of(conn: np.ndarray, grad: np.ndarray, U: np.ndarray) -> np.ndarray:
    """Strain (exx, eyy, exy) of nodal displacements U (n_local, 2) in the cells of a
    :func:`gradient_operator`."""
    G = np.einsum("nai,naj->nij", U[conn], grad)
    return np.column_stack([G[:, 0, 0], G[:, 1, 1], 0.5 * (G[:, 0, 1] + G[:, 1, 0])])


def cell_stress(model, u, eps: np.ndarray | None = None) -> np.ndarray:
    """Stress (sxx, syy, sxy) at the centre of every local cell, shape (n_cells, 3) (collective).

    Args:
        model: the :class:`~pdcouple.model.CoupledModel`.
        u: displacement, as for :func:`cell_strain`.
        eps: its :func:`cell_strain`, if at hand.
    """
    eps = cell_strain(model, u) if eps is None else eps
    nu = np.where(model.fem_cells, model.nu_cell, pd_poisson_ratio(model.plane))
    mu, lam = plane_lame(model.E_cell, nu, model.plane)
    trace = eps[:, 0] + eps[:, 1]
    return np.column_stack(
        [2 * mu * eps[:, 0] + lam * trace, 2 * mu * eps[:, 1] + lam * trace, 2 * mu * eps[:, 2]]
    )


def largest_principal(t: np.ndarray) -> np.ndarray:
    """Largest principal value of symmetric 2D tensors.

    Args:
        t: (n, 3) rows (xx, yy, xy), xy the tensor component.
    """
    xx, yy, xy = t[:, 0], t[:, 1], t[:, 2]
    return 0.5 * (xx + yy) + np.sqrt(0.25 * (xx - yy) ** 2 + xy**2)


def stress_fields(model, u) -> dict[str, np.ndarray]:
    """The cell fields that ``run_steps(..., stress=True)`` writes (collective).

    Args:
        model: the :class:`~pdcouple.model.CoupledModel`.
        u: displacement, as for :func:`cell_strain`.

    Returns:
        strain_xx, strain_yy, strain_xy, stress_xx, stress_yy, stress_xy and
        max_principal_stress, one value per local cell each.
    """
    eps = cell_strain(model, u)
    sig = cell_stress(model, u, eps)
    out = {f"strain_{c}": eps[:, k] for k, c in enumerate(COMPONENTS)}
    out |= {f"stress_{c}": sig[:, k] for k, c in enumerate(COMPONENTS)}
    out["max_principal_stress"] = largest_principal(sig)
    return out
