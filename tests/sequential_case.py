"""A sequential PMB run (the coarse pure PD cantilever, 10 steps, every step that breaks a bond
cut down to the smallest): its curve's last rows as JSON on stdout, for test_rank_count."""

from __future__ import annotations

import argparse
import json
import sys
import warnings

from _support import load_demo
from mpi4py import MPI

from pdcouple.stepping import LoadStepper, StepControl

warnings.simplefilter("ignore")
cantilever = load_demo("cantilever")
args = argparse.Namespace(
    model="pd", dx=3e-5, m=3.0, law="pmb", k_r=cantilever.K_R, G0=cantilever.G0, petsc_option=[]
)
_, _, problem, _ = cantilever.build(args, MPI.COMM_WORLD)
control = StepControl(steps=10, max_broken=0, sequential=True)
stepper = LoadStepper(problem, control, reaction="top", displacement=lambda lam: lam * cantilever.U_MAX)
c = stepper.run().columns()
out = {k: [float(v) for v in c[k]] for k in ("load", "reaction", "broken", "dissipated")}
problem.destroy()
if MPI.COMM_WORLD.rank == 0:
    json.dump(out, sys.stdout)
