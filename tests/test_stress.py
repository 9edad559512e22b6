"""Cell strain and stress (pdcouple.stress): exact for linear fields, the applied stress in a patch
test, and written to fields.xdmf as ParaView reads it (1-3 ranks)."""

from __future__ import annotations

import numpy as np
import pytest
from _support import read_xdmf, small_plate
from mpi4py import MPI

import pdcouple as pdc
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


@pytest.mark.parametrize("cell, plane", [("tri", "stress"), ("quad", "strain")])
def test_a_linear_field_gives_its_strain_and_the_cells_stress_in_every_cell(cell, plane):
    """u = grad u . x on a graded mesh: the strain of every cell (FEM, hybrid, PD) to round-off;
    the stress with the cell's own material, PD's nu in PD cells (1/3, 1/4)."""
    E, nu = 2.0e11, 0.2
    domain = small_plate(COMM, cell).domain
    model = pdc.CoupledModel(domain, pdc.Material(E, nu), pd_zone="PD", plane=plane, band_poisson=True)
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
    # the band's cells took PD's nu (band_poisson), the far field keeps 0.2
    assert COMM.allreduce(int(np.any(model.nu_cell[model.fem_cells] == nu)), op=MPI.MAX)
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
    owned = len(model.nodes.cells) if COMM.size == 1 else None
    if COMM.rank == 0:
        times, steps = read_xdmf(shared_tmp / "fields.xdmf")
        assert len(steps) == 4 and all(set(names) <= set(s["cell"]) for s in steps)
        if owned is not None:  # one rank: the file's cell order is the model's
            for n in names:
                assert np.allclose(steps[-1]["cell"][n], expect[n][:owned], rtol=1e-12, atol=0)
        assert steps[-1]["cell"]["stress_xx"].mean() > 0  # pulled in x
