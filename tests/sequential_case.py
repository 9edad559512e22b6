"""A sequential PMB run (the coarse pure PD cantilever, 10 steps, every step that breaks a bond
cut down to the smallest): its curve's last rows as JSON on stdout, for test_rank_count."""

from __future__ import annotations

import json
import sys
import warnings

from _support import cantilever_problem, cantilever_stepper
from mpi4py import MPI

from pdcouple.stepping import StepControl

warnings.simplefilter("ignore")
_, _, problem, _ = cantilever_problem(MPI.COMM_WORLD, "pd")
stepper = cantilever_stepper(problem, StepControl(steps=10, max_broken=0, sequential=True))
c = stepper.run().columns()
out = {k: [float(v) for v in c[k]] for k in ("load", "reaction", "broken", "dissipated")}
problem.destroy()
if MPI.COMM_WORLD.rank == 0:
    json.dump(out, sys.stdout)
