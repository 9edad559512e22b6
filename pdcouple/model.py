"""The coupled model: node labels, PD families and the continuum on one mesh.

Coupling after Zaccariotto et al. (2018): FEM-node rows of the stiffness get
element contributions only, PD-node rows get bond contributions only. A bond
from a PD node to a FEM node writes the PD row; an element touching PD nodes
writes its FEM rows. No blending, no overlap. ``pd_zone=None`` gives pure FEM
and ``pd_zone="all"`` pure PD: the two limits of the same code path.
"""

from __future__ import annotations

import math
import numbers
import warnings
from collections.abc import Sequence

import numpy as np
import ufl
from mpi4py import MPI

from . import _dolfinx as dfx
from .domain import Domain
from .errors import (
    MaterialError,
    MeshError,
    PdcoupleWarning,
    check_positive,
    choose,
    raise_on_all,
    same_on_every_rank,
)
from .family import MOMENT_TOLERANCE, RULES, Family, _gather, build_family, elastic_moment_error
from .geometry import LENGTH_UNITS, Boundary
from .material import (
    PLANES,
    Material,
    cell_materials,
    critical_stretch,
    micromodulus,
    plane_lame,
    poisson_band,
)
from .nodes import Grid, Nodes, find_grid, make_nodes

ALL = "all"


def vertex_to_node(mesh, cells: np.ndarray) -> np.ndarray:
    """Node (dof block) of every local vertex, from matching cell orderings."""
    c2v = dfx.connectivity(mesh, mesh.topology.dim, 0)
    v2n = np.empty(dfx.num_local(mesh, 0), dtype=np.int64)
    v2n[c2v.ravel()] = cells.ravel()
    return v2n


def boundary_segments(mesh, cells: np.ndarray, x: np.ndarray) -> np.ndarray:
    """End points of the boundary facets owned by this rank."""
    facets = dfx.boundary_facets(mesh)
    facets = facets[facets < dfx.num_owned(mesh, 1)]
    f2v = dfx.connectivity(mesh, 1, 0)
    nodes = vertex_to_node(mesh, cells)[f2v[facets]]
    return x[nodes]


def _refuse_ranks_without_cells(domain: Domain) -> None:
    """Refuse, on every rank, a partition that left a rank without cells (collective).

    dolfinx gives a rank no cells when the mesh has about as few cells as there are
    ranks; the node and family arrays of such a rank are empty, and it failed deep in
    the model's construction (review: a 2-cell plate on 4 ranks).
    """
    comm = domain.comm
    if comm.size == 1:
        return
    owned = comm.allgather(dfx.num_owned(domain.mesh, domain.mesh.topology.dim))
    empty = [r for r, n in enumerate(owned) if n == 0]
    if empty:
        ranks, n = ", ".join(map(str, empty)), sum(owned)
        raise MeshError(
            f"{domain.source or 'the mesh'} has {n} cell{'s' * (n != 1)} for {comm.size} ranks, and "
            f"rank(s) {ranks} own none of them: run on fewer ranks (every rank needs cells of "
            "its own), or refine the mesh"
        )


class CoupledModel:
    """A 2D coupled FEM-PD model on a gmsh mesh.

    Args:
        domain: the mesh and its physical groups.
        material: a :class:`Material` or a dict {surface group: Material}
            (key ``"default"`` for the rest).
        pd_zone: physical surface group(s) of the PD zone; ``"all"`` for a
            pure PD model, ``None`` for pure FEM.
        plane: ``"stress"`` or ``"strain"``.
        thickness: h (m).
        horizon_factor: m, horizon delta = m * dx.
        partial_volume: ``"exact"``, ``"linear"`` or ``"none"``.
        band_poisson: give the continuum within one horizon of the PD zone the
            PD Poisson ratio (1/3 plane stress, 1/4 plane strain), E unchanged.
        check_poisson: refuse a model whose continuum there has another nu.
        moment_correction: scale the bond stiffness so that a full family has
            exactly the continuum elastic response (see
            :func:`pdcouple.family.moment_correction`); off by default, as in
            the thesis.
        length_unit: the unit of the mesh's coordinates, for the labels of pictures and
            messages only (``"m"``, ``"mm"``, ...: :data:`pdcouple.geometry.LENGTH_UNITS`);
            the solver takes any consistent units.
    """

    def __init__(
        self,
        domain: Domain,
        material: Material | dict[str, Material],
        *,
        pd_zone: str | Sequence[str] | None = "PD",
        plane: str = "stress",
        thickness: float = 1.0,
        horizon_factor: float = 3.0,
        partial_volume: str = "exact",
        band_poisson: bool = False,
        check_poisson: bool = True,
        moment_correction: bool = False,
        length_unit: str = "m",
        _warn: bool = True,
    ):
        self.domain = domain
        self.comm = domain.comm
        if pd_zone is not None and not isinstance(pd_zone, (str, numbers.Integral)):
            pd_zone = list(pd_zone)  # a set or a generator: read once, in one order
        given = dict(
            pd_zone=sorted(map(str, pd_zone)) if isinstance(pd_zone, list) else pd_zone,
            material=(
                sorted((str(k), repr(v)) for k, v in material.items())
                if isinstance(material, dict)
                else repr(material)
            ),
            plane=plane,
            thickness=thickness,
            horizon_factor=horizon_factor,
            partial_volume=partial_volume,
            band_poisson=band_poisson,
            check_poisson=check_poisson,
            moment_correction=moment_correction,
            length_unit=length_unit,
        )
        same_on_every_rank(self.comm, "the model's parameters", repr(given), MaterialError)
        _refuse_ranks_without_cells(domain)
        self.plane = choose("plane", plane, PLANES)
        check_positive("thickness", thickness)
        check_positive("horizon_factor", horizon_factor)
        if horizon_factor < 1.0:
            raise MaterialError(f"parameter horizon_factor = {horizon_factor!r} must be >= 1")
        self.thickness = float(thickness)
        self.horizon_factor = float(horizon_factor)
        self.partial_volume = choose("partial_volume", partial_volume, RULES)
        self.moment_correction = bool(moment_correction)
        # what the coordinates are in, for labels only (pictures, inspect, messages): the solver
        # takes any consistent units, the pictures had taken every model for one in metres
        self.length_unit = choose("length_unit", length_unit, tuple(LENGTH_UNITS))
        mesh = domain.mesh
        self.V = dfx.vector_space(mesh)
        pd_cells = self._pd_cells(pd_zone)
        self.nodes: Nodes = make_nodes(self.V, pd_cells)
        if domain.file_tags is not None:  # a file renumbered to be read: messages give its own tags
            self.nodes.gmsh_tag = domain.file_tags[self.nodes.gmsh_tag - 1]
        self.n_nodes = self.V.dofmap.index_map.size_global
        self.n_pd = self.comm.allreduce(int(np.count_nonzero(self.nodes.is_pd[: self.nodes.n_owned])))
        if self.n_pd and self.partial_volume == "none" and horizon_factor < math.sqrt(2.0) - 1e-12:
            # within delta, a node's nearest diagonal neighbours are sqrt(2) dx away (no PD zone:
            # no bonds, nothing to refuse)
            raise MaterialError(
                f"partial_volume='none' with horizon_factor = {horizon_factor!r} < sqrt(2) bonds each "
                "node to its 4 axial neighbours only: such a lattice has no shear stiffness (the "
                "matrix is singular); use horizon_factor >= sqrt(2) or another partial-volume rule"
            )
        self.n_cells = self.comm.allreduce(dfx.num_owned(mesh, 2))
        E, nu = cell_materials(domain, material, self.comm)
        n_cells = len(self.nodes.cells)
        self.fem_cells = ~self.nodes.is_pd[self.nodes.cells].all(axis=1)
        self.grid: Grid | None = None
        self.family: Family | None = None
        self.boundary: Boundary | None = None
        if self.n_pd:
            self._build_pd(pd_cells, E, domain)
            (x_pd,) = _gather(self.comm, self.nodes.x[self.nodes.pd_owned])
            nu = poisson_band(
                self.nodes,
                self.fem_cells,
                x_pd,
                self.horizon,
                nu,
                self.plane,
                domain,
                band_poisson=band_poisson,
                check=check_poisson,
                comm=self.comm,
            )
        self.E_cell, self.nu_cell = E, nu
        self.n_bonds = self.comm.allreduce(self.family.n_bonds if self.family else 0)
        self.a = self._continuum_form(n_cells)
        if _warn:  # after the last collective call: under -W error
            self._warn_of_coarse_families()  # rank 0 raises alone (it hung the others, review)

    # --- set-up ---------------------------------------------------------------------
    def _pd_cells(self, pd_zone) -> np.ndarray | None:
        if pd_zone is None:
            return None
        n = dfx.num_local(self.domain.mesh, 2)
        if isinstance(pd_zone, str) and pd_zone == ALL and ALL not in self.domain.cell_groups:
            return np.arange(n)
        cells = self.domain.cells_of(pd_zone)
        total = self.comm.allreduce(int(np.count_nonzero(cells < dfx.num_owned(self.domain.mesh, 2))))
        if total == 0:
            raise MeshError(f"the PD zone group {pd_zone!r} holds no cells")
        return cells

    def _build_pd(self, pd_cells, E, domain) -> None:
        comm = self.comm
        whole = comm.allreduce(int(len(pd_cells) < dfx.num_local(domain.mesh, 2))) == 0  # pd_zone="all"
        self.grid = find_grid(self.nodes, pd_cells, domain.cell_type, comm, whole=whole)
        dx = self.grid.dx
        segments = _gather(comm, boundary_segments(domain.mesh, self.nodes.cells, self.nodes.x))[0]
        self.boundary = Boundary(segments, tol=1e-6 * dx)
        self.family = build_family(
            self.nodes,
            self.grid,
            self.horizon_factor,
            self.boundary,
            self.partial_volume,
            comm,
            self.moment_correction,
        )
        self.E_pd = pd_modulus(E, pd_cells, comm)

    def _warn_of_coarse_families(self) -> None:
        """Warn (rank 0) when the discrete family's elastic constants are far from the continuum's:
        a horizon of a cell or so gave twice the load without a crack growing (fresh user, m = 1).
        Once a model: not for the models an adaptive zone builds as it grows (``_warn``)."""
        if self.family is None:
            return
        tmpl = self.family.template
        c11, c12 = elastic_moment_error(tmpl, self.horizon_factor)
        if max(abs(c11), abs(c12)) > MOMENT_TOLERANCE and self.comm.rank == 0:
            warnings.warn(
                f"horizon_factor = {self.horizon_factor:g} with partial_volume = {self.partial_volume!r}: "
                f"the {len(tmpl.beta)} bonds of a full family give elastic constants {100 * c11:+.0f} % "
                f"(C11) and {100 * c12:+.0f} % (C12 = C66) off the continuum's, so the PD zone is another "
                "material than the one given (stiffer, softer or anisotropic); take partial_volume='exact' "
                "with horizon_factor >= 2 (3 is usual: +2 % and -1 %), or moment_correction=True",
                PdcoupleWarning,
                stacklevel=3,
            )

    def _continuum_form(self, n_cells: int):
        mesh = self.domain.mesh
        Q = dfx.cell_space(mesh)
        mu_l, lam_l = plane_lame(self.E_cell, self.nu_cell, self.plane)
        mu, lam = dfx.Function(Q), dfx.Function(Q)
        cell_dof = dfx.cell_dofs(Q)[:, 0]
        dfx.function_array(mu)[cell_dof] = mu_l
        dfx.function_array(lam)[cell_dof] = lam_l
        self._coefficients = (mu, lam)
        u, v = ufl.TrialFunction(self.V), ufl.TestFunction(self.V)
        eps = lambda w: ufl.sym(ufl.grad(w))  # noqa: E731
        sigma = 2.0 * mu * eps(u) + lam * ufl.tr(eps(u)) * ufl.Identity(2)
        cells = np.flatnonzero(self.fem_cells[:n_cells]).astype(np.int32)
        tags = dfx.meshtags(mesh, 2, cells, np.ones(len(cells), dtype=np.int32))
        self.dx_fem = dfx.measure("dx", mesh, tags)(1)
        return dfx.form(self.thickness * ufl.inner(sigma, eps(v)) * self.dx_fem)

    # --- PD quantities ----------------------------------------------------------------
    @property
    def is_pure_fem(self) -> bool:
        return self.n_pd == 0

    @property
    def horizon(self) -> float:
        return self.horizon_factor * self.grid.dx if self.grid else 0.0

    @property
    def volume(self) -> float:
        """Nodal volume V = h dx^2 of every node in a PD family."""
        return self.thickness * self.grid.dx**2

    @property
    def micromodulus(self) -> float:
        return micromodulus(self.E_pd, self.horizon, self.thickness, self.plane)

    def critical_stretch(self, G0: float) -> float:
        return critical_stretch(G0, self.E_pd, self.horizon, self.plane)

    def bond_stiffness(self) -> np.ndarray:
        """Truss stiffness k = c beta V_i V_j / L of every local bond."""
        f = self.family
        return self.micromodulus * f.beta * f.factor * self.volume**2 / f.length

    def summary(self) -> dict:
        """Counts and sizes for reports (identical on every rank; not collective, so one rank may
        ask alone: the counts are taken at construction)."""
        return {
            "n_nodes": int(self.n_nodes),
            "n_pd_nodes": int(self.n_pd),
            "n_bonds": int(self.n_bonds),
            "n_cells": int(self.n_cells),
            "cell_type": self.domain.cell_type,
            # to 12 digits: dx is measured on node coordinates (0.0004999999999999796 for 5e-4)
            "dx": float(f"{self.grid.dx:.12g}") if self.grid else None,
            "horizon": float(f"{self.horizon:.12g}") if self.grid else None,
            "plane": self.plane,
            "ranks": self.comm.size,
        }


def pd_modulus(E: np.ndarray, pd_cells: np.ndarray, comm) -> float:
    """The one Young's modulus of the PD zone's cells (collective; refused if they differ)."""
    lo = comm.allreduce(float(E[pd_cells].min()) if len(pd_cells) else np.inf, op=MPI.MIN)
    hi = comm.allreduce(float(E[pd_cells].max()) if len(pd_cells) else -np.inf, op=MPI.MAX)
    message = None
    if hi > lo * (1 + 1e-12):
        message = f"the PD zone must have one Young's modulus; found {lo:.6g} to {hi:.6g}"
    raise_on_all(comm, message, MaterialError)
    return lo
