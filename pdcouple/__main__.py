"""``python -m pdcouple``: see :mod:`pdcouple.cli`. The program's communicator is chosen here."""

from mpi4py import MPI

from .cli import main
from .errors import run_program

raise SystemExit(run_program(lambda: main(None, MPI.COMM_WORLD), MPI.COMM_WORLD))
