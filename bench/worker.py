"""Run one bench task in this process (possibly under mpirun) and print its result as JSON.

    .venv/bin/python bench/worker.py plate:measure '{"msh": "...", "repeat": 3}'

The task ``module:function`` is looked up in this directory and called as
``function(MPI.COMM_WORLD, **params)``; rank 0 prints one line
``BENCH-RESULT {json}`` with the returned dict plus the peak memory of every
rank (``rss_mb``: sum over ranks, ``rss_max_mb``: largest rank).
"""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import RESULT_TAG, peak_rss_mb  # noqa: E402


def main() -> int:
    from mpi4py import MPI

    task, params = sys.argv[1], json.loads(sys.argv[2]) if len(sys.argv) > 2 else {}
    module, function = task.split(":")
    result = getattr(importlib.import_module(module), function)(MPI.COMM_WORLD, **params)
    rss = MPI.COMM_WORLD.gather(peak_rss_mb(), root=0)
    if MPI.COMM_WORLD.rank == 0:
        result.update(rss_mb=sum(rss), rss_max_mb=max(rss), ranks=MPI.COMM_WORLD.size)
        print(RESULT_TAG + json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
