"""The Poisson ratio near the PD zone: refused by default, fixed by the band option, and why.

Bond-based PD has nu = 1/3 (plane stress) or 1/4 (plane strain) built in. The
continuum within one horizon of the PD zone must have the same nu, or bending
comes out several times too stiff; the patch tests cannot see this (see
``demos/patch_tests.py``). The bending numbers use the demo's case function.
"""

from __future__ import annotations

import numpy as np
import pytest
from _support import load_demo
from mpi4py import MPI
from scipy.spatial import cKDTree

import pdcouple as pdc
from pdcouple.family import _gather

patch = load_demo("patch_tests")
COMM = MPI.COMM_WORLD
E = patch.E


@pytest.fixture(scope="module")
def square():
    """61 x 61 grid, PD square 21 x 21 nodes; groups PD and band."""
    return patch.make_domain("uniaxial", "grid-Q4", COMM)


def everywhere(mask: np.ndarray) -> bool:
    """True on every rank iff `mask` is all true on every rank."""
    return COMM.allreduce(bool(np.all(mask)), op=MPI.LAND)


def refusal(domain, material, **options) -> str:
    with pytest.raises(pdc.MaterialError) as err:
        pdc.CoupledModel(domain, material, **options)
    return str(err.value)


def test_refused_by_default_naming_group_and_value(square):
    message = refusal(square, pdc.Material(E, 0.18))
    assert "group 'band'" in message
    assert "nu = 0.18" in message
    assert "needs nu = 0.333333" in message
    assert "band_poisson=True" in message and "check_poisson=False" in message


def test_refusal_names_the_offending_group():
    """A band of exactly one horizon with nu = 1/3: the unstructured group next to it is too close."""
    mats = {"PD": pdc.Material(E, 1 / 3), "band": pdc.Material(E, 1 / 3), "outer": pdc.Material(E, 0.18)}
    g = patch.SQUARE
    size = dict(length=g.length, height=g.height, dx=g.dx, pd_box=g.pd_box)
    narrow = pdc.mesh_from_script(patch.RECTANGLE, COMM, cell="tri", band=3 * g.dx, coarse=4 * g.dx, **size)
    message = refusal(narrow, mats)
    assert "group 'outer'" in message
    assert "those beyond a band exactly one horizon wide do" in message  # a fresh user's band = delta
    # every offending group, with its value, on every rank count (one rank named the first cell's
    # group 'band', two ranks 'outer': fresh user)
    message = refusal(narrow, {**mats, "band": pdc.Material(E, 0.2)})
    assert "(groups 'band', 'outer') has nu = 0.18 and 0.2, but" in message, message
    assert "more rank(s) failed" not in message  # the same message on every rank
    wide = patch.make_domain("uniaxial", "gmsh-TRI", COMM)  # band 5 dx
    assert pdc.CoupledModel(wide, mats).n_pd == 441


def test_band_poisson_gives_exactly_the_elements_within_one_horizon(square):
    model = pdc.CoupledModel(square, pdc.Material(E, 0.18), band_poisson=True)
    nodes = model.nodes
    (x_pd,) = _gather(COMM, nodes.x[nodes.pd_owned])
    dist, _ = cKDTree(x_pd).query(nodes.x)
    near = (dist <= model.horizon * (1 + 1e-9))[nodes.cells].any(axis=1) & model.fem_cells
    nu = model.nu_cell
    assert everywhere(np.abs(nu[near] - 1 / 3) <= 1e-15)
    assert everywhere(nu[~near & model.fem_cells] == 0.18)
    assert everywhere(np.abs(nu[~model.fem_cells] - 1 / 3) <= 1e-15)  # the PD cells: what the bonds have
    assert COMM.allreduce(int(np.count_nonzero(near))) > 0
    assert COMM.allreduce(int(np.count_nonzero(~near & model.fem_cells))) > 0


def test_check_can_be_overridden(square):
    model = pdc.CoupledModel(square, pdc.Material(E, 0.18), check_poisson=False)
    assert everywhere(model.nu_cell == 0.18)


def test_plane_strain_needs_one_quarter(square):
    message = refusal(square, pdc.Material(E, 1 / 3), plane="strain")
    assert "plane strain has nu = 0.25" in message and "needs nu = 0.25" in message
    assert pdc.CoupledModel(square, pdc.Material(E, 0.25), plane="strain").n_pd == 441
    banded = pdc.CoupledModel(square, pdc.Material(E, 0.18), plane="strain", band_poisson=True)
    values = set().union(*COMM.allgather(set(np.unique(banded.nu_cell).tolist())))
    assert values == {0.18, 0.25}
    assert "nu = 0.333333" in refusal(square, pdc.Material(E, 0.25))  # plane stress wants 1/3


def test_pure_models_need_no_band(square):
    """No continuum next to PD nodes (pure PD) or no PD at all (pure FEM): no band to check. A pure
    PD model given another nu than PD's is refused: its bonds have nu = 1/3 whatever it says."""
    assert pdc.CoupledModel(square, pdc.Material(E, 0.18), pd_zone=None).n_pd == 0
    assert pdc.CoupledModel(square, pdc.Material(E, 1 / 3), pd_zone=pdc.ALL).n_pd == 61 * 61
    message = refusal(square, pdc.Material(E, 0.18), pd_zone=pdc.ALL)
    assert "the PD zone" in message and "is given nu = 0.18" in message


# --- bending (issue 2, case 4) ----------------------------------------------------------------
BENDING = [patch.DEFAULT, patch.LOW_NU_BAND]


@pytest.mark.parametrize("variant", BENDING, ids=[v.name for v in BENDING])
def test_bending_coupled_within_6_percent_of_fem(variant):
    r = patch.run_case(patch.Case("bending", "coupled", "grid-Q4", variant), COMM)
    assert r["n_nodes"] == 161 * 41 and r["n_pd_nodes"] == 41 * 21
    assert abs(r["tip_force_ratio"] - 1) <= patch.BENDING_TOL
    assert r["fem_tip_force"] > 0


def test_bending_without_the_band_is_several_times_too_stiff():
    """What the refusal protects from: nu = 0.18 up to the PD zone (check overridden)."""
    wrong = patch.Variant("nu=0.18, check off", 0.18, check_poisson=False)
    r = patch.run_case(patch.Case("bending", "coupled", "grid-Q4", wrong), COMM)
    assert r["tip_force_ratio"] > 2.0


def test_bending_refused_by_default():
    r = patch.refusal(patch.BENDING_REFUSED, COMM)
    assert r["refused"] and "group 'band'" in r["message"]
