"""Cell strain and stress (pdcouple.stress): exact for linear fields, the applied stress in a patch
test, and written to fields.xdmf as ParaView reads it (1-3 ranks)."""

from __future__ import annotations

import numpy as np
import pytest
from _support import expect_error, read_xdmf, small_plate
from mpi4py import MPI

import pdcouple as pdc
from pdcouple import _dolfinx as dfx
from pdcouple.laws import PMB
from pdcouple.runner import run_steps
from pdcouple.stepping import StepControl
from pdcouple.stress import cell_strain, cell_stress, largest_principal, stress_fields

pytestmark = pytest.mark.mpi
COMM = MPI.COMM_WORLD
EPS = np.array([2e-3, -0.7e-3, 0.4e-3])  # exx, eyy, exy


def _elastic(E, nu, plane, eps):
    """sigma of plane stress or strain, written out (not through the Lame constants)."""
    exx, eyy, exy = eps
    if plane == "stress":
        f = E / (1 - nu**2)
        return np.array([f * (exx + nu * eyy), f * (eyy + nu * exx), E / (1 + nu) * exy])
    f = E / ((1 + nu) * (1 - 2 * nu))
    return np.array([f * ((1 - nu) * exx + nu * eyy), f * ((1 - nu) * eyy + nu * exx), E / (1 + nu) * exy])


@pytest.mark.parametrize(
    "cell, plane, band", [("tri", "stress", True), ("quad", "strain", True), ("quad", "stress", False)]
)
def test_a_linear_field_gives_its_strain_and_the_cells_stress_in_every_cell(cell, plane, band):
    """u = grad u . x on a graded mesh: the strain of every cell (FEM, hybrid, PD) to round-off;
    the stress with the cell's own material, PD's nu in PD cells (1/3, 1/4) also where the
    model's cells keep another (check_poisson=False: review)."""
    E, nu = 2.0e11, 0.2
    domain = small_plate(COMM, cell).domain
    poisson = dict(band_poisson=True) if band else dict(check_poisson=False)
    model = pdc.CoupledModel(domain, pdc.Material(E, nu), pd_zone="PD", plane=plane, **poisson)
    grad = np.array([[EPS[0], EPS[2] + 1e-3], [EPS[2] - 1e-3, EPS[1]]])  # with a rotation
    u = model.nodes.x @ grad.T
    eps, sig = cell_strain(model, u), cell_stress(model, u)
    assert np.abs(eps - EPS).max() <= 1e-12 * np.abs(EPS).max()
    pd_cell = ~model.fem_cells
    assert COMM.allreduce(int(pd_cell.sum())) > 0
    nu_pd = 1 / 3 if plane == "stress" else 1 / 4
    for k in range(len(sig)):
        expect = _elastic(model.E_cell[k], nu_pd if pd_cell[k] else model.nu_cell[k], plane, EPS)
        assert np.abs(sig[k] - expect).max() <= 1e-12 * np.abs(expect).max()
    # the far field keeps 0.2; without the band the PD cells do too, and their stress takes PD's nu
    assert COMM.allreduce(int(np.any(model.nu_cell[model.fem_cells] == nu)), op=MPI.MAX)
    if not band:
        assert COMM.allreduce(int(np.any(model.nu_cell[pd_cell] == nu)), op=MPI.MAX)
    s1 = largest_principal(np.array([EPS]))[0]
    assert s1 == pytest.approx(np.linalg.eigvalsh(np.array([[EPS[0], EPS[2]], [EPS[2], EPS[1]]])).max())


def test_a_uniform_tension_reads_the_applied_stress_in_every_cell():
    """A traction of 1e-3 on the right side of the coupled plate (E = 1, nu = 1/3): sxx = 1e-3,
    syy = sxy = 0 in FEM, hybrid and PD cells (the patch test holds to round-off)."""
    model = small_plate(COMM, "tri")
    bcs = [pdc.Dirichlet("left", ux=0.0), pdc.Dirichlet(lambda x: np.isclose(x[1], 0.0), uy=0.0)]
    with pdc.LinearProblem(model, bcs, [pdc.Traction("right", (1e-3, 0.0))]) as problem:
        sig = cell_stress(model, problem.solve())
    assert np.abs(sig - [1e-3, 0.0, 0.0]).max() <= 1e-10 * 1e-3


def test_run_steps_writes_strain_and_stress_cell_fields_when_asked(shared_tmp):
    """run_steps(stress=True): the seven cell fields at every step, as ParaView's reader sees them,
    equal to stress_fields() of the state written last."""
    model = small_plate(COMM, "quad")
    bcs = [pdc.Dirichlet("left", ux=0.0, uy=0.0, name="left"), pdc.Dirichlet("right", ux=2e-5, name="right")]
    with pdc.DamageProblem(model, PMB(1.0), bcs) as problem:
        control = StepControl(steps=3)
        run_steps(problem, control, shared_tmp, reaction="right", component=0, quiet=True, stress=True)
        expect = stress_fields(model, problem.u)
    names = sorted(expect)
    assert names == sorted(
        ["max_principal_stress", *(f"{q}_{c}" for q in ("strain", "stress") for c in ("xx", "yy", "xy"))]
    )
    # every rank's owned cells, by centre: the file's order is the ranks' (review: a test that
    # compared on one rank only let a shuffled order pass on two)
    owned = dfx.num_owned(model.domain.mesh, 2)
    centres = model.nodes.x[model.nodes.cells[:owned]].mean(axis=1)
    mine = np.column_stack([centres, *(expect[n][:owned] for n in names)])
    everyone = COMM.gather(mine, root=0)
    if COMM.rank == 0:
        times, steps = read_xdmf(shared_tmp / "fields.xdmf")
        assert len(steps) == 4 and all(set(names) <= set(s["cell"]) for s in steps)
        ref = np.concatenate(everyone)
        got = np.column_stack([steps[-1]["centres"], *(steps[-1]["cell"][n] for n in names)])
        order = lambda a: a[np.lexsort(np.round(a[:, 1::-1].T, 12))]  # noqa: E731  by (x, y)
        ref, got = order(ref), order(got)
        assert np.allclose(got[:, :2], ref[:, :2], rtol=0, atol=1e-12)
        scale = np.abs(ref[:, 2:]).max(axis=0)
        assert np.all(np.abs(got[:, 2:] - ref[:, 2:]) <= 1e-12 * scale)
        assert steps[-1]["cell"]["stress_xx"].mean() > 0  # pulled in x


def test_a_displacement_of_the_wrong_shape_or_space_is_refused_on_every_rank():
    """Owned values alone passed on one rank and failed with an IndexError on two; a function on
    another space (P2) gave wrong strains without a word (review)."""
    model = small_plate(COMM, "tri")
    owned = np.zeros((model.nodes.n_owned + (COMM.size == 1), 2))
    expect_error(pdc.PdcoupleError, lambda: cell_strain(model, owned), "local nodes (owned, then ghosts)")
    other = dfx.Function(dfx.scalar_space(model.domain.mesh))
    expect_error(pdc.PdcoupleError, lambda: cell_stress(model, other), "another space than model.V")
