"""``python -m pdcouple``: see :mod:`pdcouple.cli`. The program's communicator is chosen here."""

from mpi4py import MPI

from .cli import main

raise SystemExit(main(None, MPI.COMM_WORLD))
