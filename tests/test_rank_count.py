"""Same answer at every rank count: damage runs of the cantilever demo on 1, 2 and 3 ranks (issue 7).

pytest under mpirun runs one rank count at a time, so this serial test starts
the demo itself (``demos/cantilever.py`` at dx = 3e-5 m, 24 x 16 nodes, 30
PMB load steps; 1 rank = plain python) and compares the outputs: the same
bonds broken (by partition-independent bond key), the reaction curve within
1e-8 relative. Each rank count partitions the mesh differently. The linear
coupled case is compared across rank counts in test_parallel.py.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from _support import compare_runs, mpirun, read_curve, run, serial_only

pytestmark = [pytest.mark.mpi, pytest.mark.slow]

CURVE_TOL = 1e-8


@serial_only
@pytest.mark.parametrize("case", ["pd", "coupled"])
def test_damage_run_does_not_depend_on_the_rank_count(cantilever_runs, case):
    reference = cantilever_runs(case, 1)
    broken = read_curve(reference)["broken"]
    assert broken[-1] > broken[0] > 0  # the initial crack, then bonds break as it grows
    for ranks in (2, 3):
        diff = compare_runs(cantilever_runs(case, ranks), reference)
        print(f"{case}: {ranks} ranks vs 1: {diff}")
        assert diff["broken bonds differing"] == 0 and diff["broken"] == 0.0, diff
        assert diff["displacement"] == 0.0 and diff["load"] == 0.0, diff  # same steps and step cuts
        assert diff["reaction"] <= CURVE_TOL and diff["u"] <= CURVE_TOL, diff
        assert diff["work"] <= CURVE_TOL and diff["dissipated"] <= CURVE_TOL, diff


@serial_only
def test_sequential_breaking_does_not_depend_on_the_rank_count():
    """Sequential PMB breaks the most stretched bond per solve; the mirror bonds of the symmetric
    cantilever tie to round-off, and which came first followed the partition: 1 rank took 138
    steps to a peak of 1786 N, 2 ranks 146 steps to 1689 N (review). Ties now break together."""
    script = Path(__file__).with_name("sequential_case.py")
    curves = []
    for ranks in (1, 2, 3):
        proc = run(mpirun(ranks, script), timeout=240)
        assert proc.returncode == 0, proc.stderr[-3000:]
        curves.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    for other in curves[1:]:
        assert other["load"] == curves[0]["load"] and other["broken"] == curves[0]["broken"]
        for key in ("reaction", "dissipated"):
            a, b = np.array(other[key]), np.array(curves[0][key])
            assert np.abs(a - b).max() <= CURVE_TOL * np.abs(b).max(), key
