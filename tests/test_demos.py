"""Every damage demo runs end to end on 2 ranks, pictures included, and exits cleanly.

Short load histories: what is checked is that nothing after the solve (summary,
pictures, the final print, destroy) calls a collective on some ranks only, which
would hang mpirun, and that the files the README promises are written. The
physics of each demo is tested elsewhere (test_validation, test_damage_input,
test_adaptive).
"""

from __future__ import annotations

import json
import re

import pytest
from _support import ROOT, mpirun, run, serial_only

from pdcouple.io import read_csv

CASES = {
    "cantilever": ["--model", "coupled", "--dx", "3e-5", "--steps", "3"],
    "three_point_bending": ["--model", "coupled", "--u-max", "0.02e-3", "--steps", "2"],
    "lpanel": ["--model", "coupled", "--dx", "10e-3", "--u-max", "0.02e-3", "--steps", "2"],
    "adaptive": ["--dx", "3e-5", "--steps", "3"],
    "griffith": ["--dx", "2e-3", "--a", "0.021", "--steps", "16"],
    "lpanel_adaptive": ["--dx", "10e-3", "--u-max", "0.1e-3", "--steps", "4"],
}


@serial_only
@pytest.mark.parametrize("demo", sorted(CASES))
def test_demo_on_two_ranks(demo, tmp_path):
    out = tmp_path / demo
    argv = [*CASES[demo], "--quiet", "--fields-every", "2", "--out", out]
    done = run(mpirun(2, ROOT / "demos" / f"{demo}.py", *argv), timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "|u| =" in done.stdout, done.stdout[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ranks"] == 2
    if demo in ("three_point_bending", "lpanel"):  # short runs: no crack at the interface
        assert summary["interface_damage_at_displacement"] is None
    if demo == "cantilever":  # at dx = 3e-5 its crack reaches the interface (a warning says so)
        assert 0 < summary["interface_damage_at_displacement"] <= 1.2e-6
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert "damage.png" in pngs, pngs
    assert (out / "curve.csv").stat().st_size > 0 and (out / "fields.xdmf").exists()
    # fields at every second step and at the last one
    steps = read_csv(out / "curve.csv")["step"]
    written = (out / "fields.xdmf").read_text().count("<Time ")
    assert written == len({s for s in steps if s % 2 == 0} | {steps[-1]}), (written, steps)


@serial_only
def test_the_readme_library_example_runs(tmp_path):
    """The README's "Using the library" block as it stands (it read a plate.msh whose coordinates
    were not the cantilever's, and failed on its crack), from a copy of the repository layout, to
    the peak and the dissipated energy its comments state (a fresh user's copy, which loaded one
    crack face only, peaked at 2103 N against the README table's 1689 N)."""
    text = (ROOT / "README.md").read_text()
    start = text.index("```python", text.index("## Using the library")) + len("```python")
    code = text[start : text.index("```", start)]
    stated = float(code.split("print(run.curve.peak())  # (", 1)[1].split(" N", 1)[0])
    (tmp_path / "meshes").symlink_to(ROOT / "meshes")
    script = tmp_path / "example.py"
    script.write_text(code)
    done = run(mpirun(2, script), timeout=300, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    assert (tmp_path / "results" / "run" / "curve.csv").exists()
    lines = done.stdout.strip().splitlines()  # every rank prints both: their lines interleave
    peak = float([ln for ln in lines if ln.startswith("(")][-1].strip("()").split(",")[0])
    assert peak == pytest.approx(stated, abs=0.005)
    # and the energy the crack spent, as its comment states
    energy = float(code.split("print(run.curve.records[-1].dissipated)  # ", 1)[1].split(" J", 1)[0])
    printed = [float(ln) for ln in lines if re.fullmatch(r"[-+0-9.e]+", ln.strip())]
    assert printed and printed[-1] == pytest.approx(energy, rel=1e-4)
