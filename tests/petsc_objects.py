"""PETSc objects left alive by pdcouple's problems: run as a script (tests/test_lifecycle.py).

Prints one JSON line per case: the live objects of every PETSc class (creations
minus destructions in PETSc's log) before the case and after it. Run on its own
so that PETSc's logging, which must start before the objects it counts, does
not reach the rest of the suite.
"""

from __future__ import annotations

import json
import os
import re
import sys
import tempfile

from petsc4py import PETSc

PETSc.Log.begin()

import numpy as np  # noqa: E402
from mpi4py import MPI  # noqa: E402

import pdcouple as pdc  # noqa: E402
from pdcouple.laws import PMB  # noqa: E402
from pdcouple.nonlinear import DamageProblem  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
COMM = MPI.COMM_WORLD


def alive() -> dict[str, int]:
    """Live objects per PETSc class, from the object table of PETSc's log."""
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "log.txt")
        viewer = PETSc.Viewer().createASCII(path, comm=PETSc.COMM_SELF)
        PETSc.Log.view(viewer)
        viewer.destroy()
        text = open(path).read()
    table = text.split("Creations   Destructions")[1]
    out = {}
    for line in table.splitlines()[1:]:
        if line.strip().startswith("="):
            break
        m = re.match(r"\s*(\S.*?)\s{2,}(\d+)\s+(\d+)", line)
        if m and m.group(1) != "Viewer":  # the log's own viewers
            out[m.group(1)] = out.get(m.group(1), 0) + int(m.group(2)) - int(m.group(3))
    return {k: v for k, v in out.items() if v}


def model():
    domain = pdc.mesh_from_script(
        os.path.join(ROOT, "meshes", "rectangle.py"),
        COMM,
        length=6.9e-4,
        height=4.5e-4,
        dx=3e-5,
        pd_box=(0.0, 1.5e-4, 6.6e-4, 3.0e-4),
    )
    return pdc.CoupledModel(domain, pdc.Material(E=72e9, nu=1 / 3), pd_zone="PD", thickness=1.0)


BCS = [
    pdc.Dirichlet("right", ux=0.0, uy=0.0, name="clamp"),
    pdc.Dirichlet(lambda x: np.isclose(x[0], 0.0) & (x[1] > 4.0e-4), uy=1.2e-6, name="top"),
]
CRACK = [[(0.0, 2.25e-4), (2.3e-4, 2.25e-4)]]


def linear(m):
    with pdc.LinearProblem(m, BCS, loads=[pdc.Traction("left", (0.0, 1e6))]) as p:
        p.solve()
        p.reactions()


def damage(m):
    with DamageProblem(m, PMB(m.critical_stretch(G0=5.0)), BCS, cracks=CRACK) as p:
        for load in (0.5, 1.0, 1.5):
            p.solve(load)
            p.commit()


def refused(make):
    try:
        make()
    except pdc.PdcoupleError:
        return
    raise AssertionError("not refused")


def not_exact(m):
    """A preonly solve that is not one: refused after the solve, inside the `with` block."""
    try:
        with pdc.LinearProblem(m, BCS, petsc_options={"ksp_type": "preonly", "pc_type": "jacobi"}) as p:
            p.solve()
    except pdc.ConvergenceError:
        return
    raise AssertionError("not refused")


CASES = {
    "linear": linear,
    "damage": damage,
    "refused ksp_type": lambda m: refused(
        lambda: pdc.LinearProblem(m, BCS, petsc_options={"ksp_type": "no"})
    ),
    "refused snes_type": lambda m: refused(
        lambda: DamageProblem(m, None, BCS, petsc_options={"snes_type": "no"})
    ),
    "refused crack": lambda m: refused(
        lambda: DamageProblem(m, None, BCS, cracks=[[(1.0, 1.0), (2.0, 1.0)]])
    ),
    "refused cholesky": lambda m: refused(
        lambda: pdc.LinearProblem(m, BCS, petsc_options={"pc_type": "cholesky"})
    ),
    "refused cholesky (damage)": lambda m: refused(
        lambda: DamageProblem(m, None, BCS, petsc_options={"pc_type": "cholesky"})
    ),
    "inexact preonly": lambda m: not_exact(m),
    "refused nodal force": lambda m: refused(
        lambda: pdc.LinearProblem(m, BCS, loads=[pdc.NodalForce(lambda x: x[0] > 1.0, (1.0, 0.0))])
    ),
}

if __name__ == "__main__":
    m = model()
    for name in sys.argv[1:] or CASES:
        CASES[name](m)  # once first: whatever is made once per process (caches) is made now
        before = alive()
        CASES[name](m)
        print(json.dumps({"case": name, "before": before, "after": alive()}), flush=True)
