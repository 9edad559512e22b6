"""Materials, bond-based PD constants and the Poisson ratio near the PD zone.

Bond-based PD in 2D has a fixed Poisson ratio: nu = 1/3 in plane stress and
nu = 1/4 in plane strain. Matching the strain energy density of an isotropic
deformation with the classical one gives the micromodulus, matching the energy
to break every bond across a crack with G0 gives the critical stretch
(delta = horizon, h = thickness):

    plane stress: c = 9 E / (pi h delta^3),       s0 = sqrt(4 pi G0 / (9 E delta))
    plane strain: c = 48 E / (5 pi h delta^3),    s0 = sqrt(5 pi G0 / (12 E delta))
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

from .errors import MaterialError, check_positive, check_range, choose, raise_on_all

PLANES = ("stress", "strain")


@dataclass(frozen=True)
class Material:
    """Isotropic linear elastic material.

    Args:
        E: Young's modulus (Pa).
        nu: Poisson ratio, in (-1, 0.5).
    """

    E: float
    nu: float

    def __post_init__(self):
        check_positive("E", self.E)
        check_range("nu", self.nu, -1.0, 0.5)

    def with_nu(self, nu: float) -> Material:
        return replace(self, nu=nu)


def pd_poisson_ratio(plane: str) -> float:
    """The Poisson ratio built into 2D bond-based PD: 1/3 in plane stress, 1/4 in plane strain.

    Args:
        plane: ``"stress"`` or ``"strain"``.
    """
    return 1.0 / 3.0 if choose("plane", plane, PLANES) == "stress" else 0.25


def micromodulus(E: float, horizon: float, thickness: float, plane: str) -> float:
    """Bond micromodulus c of 2D bond-based PD (force per volume^2 per stretch).

    c = 9 E / (pi h delta^3) in plane stress, 48 E / (5 pi h delta^3) in plane strain.

    Args:
        E: Young's modulus.
        horizon: delta (m dx).
        thickness: h.
        plane: ``"stress"`` or ``"strain"``.
    """
    check_positive("E", E)
    check_positive("horizon", horizon)
    check_positive("thickness", thickness)
    if choose("plane", plane, PLANES) == "stress":
        return 9.0 * E / (math.pi * thickness * horizon**3)
    return 48.0 * E / (5.0 * math.pi * thickness * horizon**3)


def critical_stretch(G0: float, E: float, horizon: float, plane: str) -> float:
    """Critical bond stretch s0 from the fracture energy G0 (J/m^2).

    s0 = sqrt(4 pi G0 / (9 E delta)) in plane stress, sqrt(5 pi G0 / (12 E delta)) in plane
    strain; :func:`pdcouple.laws.pmb_fracture_energy` is the inverse.

    Args:
        G0: fracture energy of the brittle (PMB) law.
        E: Young's modulus.
        horizon: delta (m dx).
        plane: ``"stress"`` or ``"strain"``.
    """
    check_positive("G0", G0)
    check_positive("E", E)
    check_positive("horizon", horizon)
    if choose("plane", plane, PLANES) == "stress":
        return math.sqrt(4.0 * math.pi * G0 / (9.0 * E * horizon))
    return math.sqrt(5.0 * math.pi * G0 / (12.0 * E * horizon))


def plane_lame(E: np.ndarray, nu: np.ndarray, plane: str) -> tuple[np.ndarray, np.ndarray]:
    """(mu, lambda) of the 2D constitutive law sigma = 2 mu eps + lambda tr(eps) I."""
    mu = E / (2.0 * (1.0 + nu))
    if choose("plane", plane, PLANES) == "stress":
        return mu, E * nu / (1.0 - nu**2)
    return mu, E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))


def cell_materials(domain, material, comm) -> tuple[np.ndarray, np.ndarray]:
    """Young's modulus and Poisson ratio of every local cell.

    Args:
        material: one :class:`Material`, or a dict from physical surface name
            to material; the key ``"default"`` covers groups not listed.
    """
    from . import _dolfinx as dfx

    n = dfx.num_local(domain.mesh, 2)
    if isinstance(material, Material):
        return np.full(n, material.E), np.full(n, material.nu)
    if not isinstance(material, dict) or not all(isinstance(m, Material) for m in material.values()):
        raise MaterialError("material must be a Material or a dict {group name: Material}")
    E, nu = np.full(n, np.nan), np.full(n, np.nan)
    for name, mat in material.items():
        if name != "default":
            cells = domain.cells_of(name)
            E[cells], nu[cells] = mat.E, mat.nu
    if "default" in material:
        rest = np.isnan(E)
        E[rest], nu[rest] = material["default"].E, material["default"].nu
    missing = np.flatnonzero(np.isnan(E))
    message = None
    if len(missing):
        idx, val = dfx.tag_arrays(domain.cell_tags)
        tag = val[np.searchsorted(idx, missing[0])] if len(idx) else None
        names = [k for k, v in domain.cell_groups.items() if v == tag]
        message = (
            f"no material for physical surface group {names[0] if names else tag!r}; "
            f"give it in the material dict or add a 'default' entry"
        )
    raise_on_all(comm, message, MaterialError)
    return E, nu


def poisson_band(
    nodes,
    cells: np.ndarray,
    x_pd: np.ndarray,
    horizon: float,
    nu: np.ndarray,
    plane: str,
    domain,
    *,
    band_poisson: bool,
    check: bool,
    comm,
) -> np.ndarray:
    """Give or check the PD Poisson ratio in the continuum within one horizon of the PD zone.

    Args:
        cells: mask of local cells that are assembled as continuum.
        x_pd: coordinates of all PD nodes (every rank).
        band_poisson: set nu = nu_PD in those cells (E unchanged).
        check: otherwise refuse a model whose band has another nu.

    Returns:
        the Poisson ratio of every local cell after the band option.
    """
    nu_pd = pd_poisson_ratio(plane)
    nu = nu.copy()
    if len(x_pd) == 0:
        return nu
    dist, _ = cKDTree(x_pd).query(nodes.x, distance_upper_bound=horizon * (1 + 1e-9))
    near_node = np.isfinite(dist)
    band = cells & near_node[nodes.cells].any(axis=1)
    pd_cell = ~cells  # every node PD: bonds alone, whose nu is nu_pd whatever the material says
    if band_poisson:
        nu[band | pd_cell] = nu_pd
        return nu
    message = None
    off = np.abs(nu - nu_pd) > 1e-12
    in_band = _groups_of(domain, np.flatnonzero(band & off), nu, comm) if check else []
    in_zone = _groups_of(domain, np.flatnonzero(pd_cell & off), nu, comm) if check else []
    if in_band:  # the one to mend first: band_poisson=True mends both
        message = (
            f"the continuum within one horizon of the PD zone ({_listed(in_band)}) has "
            f"{_values(in_band)}, but bond-based PD in plane {plane} has nu = {nu_pd:.6g}; the coupling "
            f"needs nu = {nu_pd:.6g} there (else bending comes out several times too stiff). Pass "
            f"band_poisson=True to give those elements nu = {nu_pd:.6g}, or check_poisson=False to "
            "override this check (an element with a vertex at one horizon or closer counts as "
            "within: those beyond a band exactly one horizon wide do)"
        )
    elif in_zone:
        message = (
            f"the PD zone ({_listed(in_zone)}) is given {_values(in_zone)}, but bond-based PD in plane "
            f"{plane} has nu = {nu_pd:.6g} whatever the material says; give it nu = {nu_pd:.6g} "
            "(band_poisson=True does, and in the continuum within one horizon of the zone), or "
            "check_poisson=False to override this check"
        )
    raise_on_all(comm, message, MaterialError)
    return nu


def _groups_of(domain, cells: np.ndarray, nu: np.ndarray, comm) -> list[tuple[str, float]]:
    """The (group name, nu) pairs of local `cells` over all ranks, sorted: the same on every rank
    count (the first cell's group alone named 'band' on one rank and 'outer' on two: fresh user).
    Collective."""
    from . import _dolfinx as dfx

    idx, val = dfx.tag_arrays(domain.cell_tags)
    tags = np.full(len(cells), -1, dtype=np.int64)  # -1: a cell in no group
    if len(idx):
        k = np.minimum(np.searchsorted(idx, cells), len(idx) - 1)
        tagged = idx[k] == cells
        tags[tagged] = val[k[tagged]]
    names = {v: n for n, v in domain.cell_groups.items()} | {-1: "no group"}
    mine = {(names.get(int(t), str(int(t))), round(float(v), 12)) for t, v in zip(tags, nu[cells])}
    every = set().union(*comm.allgather(mine)) if comm.size > 1 else mine
    return sorted(every)


def _listed(groups: list[tuple[str, float]]) -> str:
    names = sorted({g for g, _ in groups})
    return ("group " if len(names) == 1 else "groups ") + ", ".join(f"'{n}'" for n in names)


def _values(groups: list[tuple[str, float]]) -> str:
    values = sorted({v for _, v in groups})
    return "nu = " + " and ".join(f"{v:.6g}" for v in values)
