"""Helpers shared by the tests: demo modules, shared directories, errors on every rank, subprocesses."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mpi4py import MPI

ROOT = Path(__file__).resolve().parent.parent
PYTHON = sys.executable
# yield_when_idle: waiting ranks sleep instead of spinning (the machine is shared, often oversubscribed)
MPI_ENV = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1")
MPI_ENV["OMPI_MCA_mpi_yield_when_idle"] = "1"
# A test that starts mpirun itself must run from a serial pytest (not nested under mpirun).
serial_only = pytest.mark.skipif(
    MPI.COMM_WORLD.size > 1, reason="starts processes itself: run from a serial pytest"
)


def load_demo(name: str):
    """Import ``demos/<name>.py`` (its case definitions) without copying code into the tests."""
    module_name = f"demos_{name}"
    if module_name in sys.modules:
        return sys.modules[module_name]
    spec = importlib.util.spec_from_file_location(module_name, ROOT / "demos" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module  # dataclasses look their module up while the class is built
    spec.loader.exec_module(module)
    return module


def cantilever_problem(comm, model="pd", dx=3e-5, m=3.0, law="pmb", petsc_option=()):
    """``demos/cantilever.py``'s build as its command line makes it (at dx = 3e-5: 24 x 16 nodes):
    (geometry, model, problem, crack)."""
    import argparse

    demo = load_demo("cantilever")
    options = dict(k_r=demo.K_R, G0=demo.G0, petsc_option=list(petsc_option))
    return demo.build(argparse.Namespace(model=model, dx=dx, m=m, law=law, **options), comm)


def cantilever_stepper(problem, control):
    """A load stepper of the cantilever demo's history: U from 0 to its U_MAX, the top's reaction."""
    from pdcouple.stepping import LoadStepper

    U = load_demo("cantilever").U_MAX
    return LoadStepper(problem, control, reaction="top", displacement=lambda lam: lam * U)


def shared_dir(comm, tmp_path: Path) -> Path:
    """Rank 0's temporary directory, the same path on every rank."""
    return Path(comm.bcast(str(tmp_path), root=0))


def expect_error(kind: type[Exception], fn, *needles: str, comm=MPI.COMM_WORLD) -> str:
    """Run `fn` on every rank; assert it raised `kind` everywhere with all `needles` in the message.

    Returns the message (identical on every rank).
    """
    try:
        fn()
        outcome = (None, False, "no error")
    except Exception as err:  # noqa: BLE001 - compared on every rank below
        outcome = (type(err).__name__, isinstance(err, kind), str(err))
    seen = comm.allgather(outcome)
    assert all(ok for _, ok, _ in seen), f"expected {kind.__name__} on every rank, got {seen}"
    messages = {m for *_, m in seen}
    assert len(messages) == 1, f"ranks disagree on the message: {messages}"
    message = messages.pop()
    missing = [n for n in needles if n not in message]
    assert not missing, f"message lacks {missing}: {message}"
    return message


def mpirun(n: int, *args, tag: bool = False) -> list[str]:
    """Command line running ``python args`` on n ranks (oversubscribed: the machine may have fewer cores)."""
    cmd = ["mpirun", "-n", str(n), "--oversubscribe"] + (["--tag-output"] if tag else [])
    return cmd + [PYTHON, *map(str, args)]


def run(cmd: list[str], timeout: float = 120, cwd=None) -> subprocess.CompletedProcess:
    """Run `cmd` (in `cwd`) in a session of its own; on a timeout kill everything in it and fail (a hang)."""
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=MPI_ENV,
        start_new_session=True,
        cwd=cwd,
    )
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        kill_session(proc)
        out, err = proc.communicate()
        pytest.fail(f"{' '.join(cmd)} hung (killed after {timeout} s)\n{err[-2000:]}")
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)


def kill_session(proc: subprocess.Popen) -> None:
    """SIGKILL a process started with ``start_new_session=True`` and everything in its session.

    Open MPI puts every rank in a process group of its own (in mpirun's
    session), so killing mpirun's group would leave the ranks running.
    """
    for _ in range(100):
        alive = session_processes(proc.pid)
        if not alive:
            break
        for pid in alive:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
    proc.wait()


def session_processes(sid: int) -> list[int]:
    """Live (not zombie) processes of session `sid` (Linux /proc)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[3]) == sid and fields[0] != "Z":
            pids.append(int(entry.name))
    return pids


def rank_streams(text: str) -> dict[int, str]:
    """Split mpirun --tag-output stderr into one stream per rank.

    Open MPI tags every chunk a rank writes with ``[job,rank]<stderr>:``, and a
    Python traceback arrives in many small chunks, interleaved between ranks.
    """
    parts = re.split(r"\[\d+,(\d+)\]<stderr>:", text)
    streams: dict[int, str] = {}
    for rank, chunk in zip(parts[1::2], parts[2::2], strict=True):
        streams[int(rank)] = streams.get(int(rank), "") + chunk
    return streams


# --- the coarse cantilever demo as a subprocess -----------------------------------------------
CANTILEVER = ROOT / "demos" / "cantilever.py"
# 24 x 16 nodes, 30 load steps (bonds break from step 14 on); the coupled case has 6 PD node
# rows around the crack (138 PD nodes), Q4 elsewhere.
COARSE_CASES = {
    "pd": ["--model", "pd", "--dx", "3e-5", "--steps", "30"],
    "coupled": ["--model", "coupled", "--dx", "3e-5", "--steps", "30"],
}


def demo_command(ranks: int, out: Path, *options, script: Path = CANTILEVER) -> list[str]:
    """The cantilever demo (or `script`) writing to `out`: plain python on 1 rank, else under mpirun."""
    args = [script, *options, "--no-pictures", "--quiet", "--out", out]
    return [PYTHON, *map(str, args)] if ranks == 1 else mpirun(ranks, *args)


def read_curve(out: Path) -> dict[str, np.ndarray]:
    """Columns of ``out/curve.csv`` (any number of ``#`` comment lines before the names)."""
    lines = [line for line in (out / "curve.csv").read_text().splitlines() if not line.startswith("#")]
    names = lines[0].split(",")
    rows = [[float(v) if v else np.nan for v in line.split(",")] for line in lines[1:]]
    data = np.array(rows, dtype=float).reshape(-1, len(names))
    return {name: data[:, k] for k, name in enumerate(names)}


def read_checkpoint(out: Path) -> dict:
    with np.load(out / "checkpoint.npz") as z:
        data = {k: z[k] for k in z.files}
    data["meta"] = json.loads(str(data["meta"]))
    return data


def relative_difference(a, b) -> float:
    """max |a - b| / max |b| (0 for two zero arrays)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    assert a.shape == b.shape, (a.shape, b.shape)
    scale = np.abs(b).max(initial=0.0)
    return float(np.abs(a - b).max(initial=0.0) / scale) if scale > 0 else float(np.abs(a).max(initial=0.0))


def compare_runs(out: Path, reference: Path) -> dict[str, float]:
    """Relative differences of two finished demo runs: curve columns and final bond/node state.

    Asserts first that both hold the same steps and the same bond and node keys.
    """
    ca, cb = read_curve(out), read_curve(reference)
    za, zb = read_checkpoint(out), read_checkpoint(reference)
    assert np.array_equal(ca["step"], cb["step"]), (ca["step"], cb["step"])
    assert np.array_equal(za["bond_key"], zb["bond_key"]) and np.array_equal(za["node_key"], zb["node_key"])
    columns = ("displacement", "load", "reaction", "broken", "work", "dissipated")
    diff = {k: relative_difference(ca[k], cb[k]) for k in columns}
    diff.update({k: relative_difference(za[k], zb[k]) for k in ("u", "smax", "damage")})
    diff["broken bonds differing"] = int(np.count_nonzero(za["broken"] != zb["broken"]))
    return diff


def small_plate(comm, cell: str = "tri", **mesh):
    """0.06 x 0.04 m plate, dx = 2 mm, PD square [0.02, 0.04] x [0.01, 0.03], 8 mm band (writers)."""
    import pdcouple as pdc

    domain = pdc.mesh_from_script(
        ROOT / "meshes" / "rectangle.py",
        comm,
        length=0.06,
        height=0.04,
        dx=2e-3,
        pd_box=(0.02, 0.01, 0.04, 0.03),
        band=0.008,
        cell=cell,
        **mesh,
    )
    return pdc.CoupledModel(domain, pdc.Material(1.0, 1 / 3), pd_zone="PD", check_poisson=False)


# --- XDMF as ParaView reads it ------------------------------------------------------------
def read_xdmf(path):
    """Every step of the file as VTK (ParaView's reader) sees it: times, then arrays per step.

    A mesh ``.h5`` that HDF5 cannot open fails here (VTK's reader would crash the process).
    """
    from pdcouple import _dolfinx as dfx
    from pdcouple.figure import vtk_loading

    try:
        dfx.xdmf_file(MPI.COMM_SELF, path, "r").close()
    except RuntimeError as err:
        raise AssertionError(f"{path}: {err}") from err
    with vtk_loading():
        import pyvista as pv

        reader = pv.get_reader(str(path))
        steps = []
        for k in range(reader.number_time_points):
            reader.set_active_time_point(k)
            grid = reader.read()
            if not isinstance(grid, pv.UnstructuredGrid):
                raise AssertionError(f"step {k}: one dataset expected, got {type(grid).__name__}")
            steps.append(
                {
                    "points": np.asarray(grid.points[:, :2]),
                    "centres": np.asarray(grid.cell_centers().points[:, :2]),
                    "point": {n: np.asarray(grid.point_data[n]) for n in grid.point_data.keys()},
                    "cell": {n: np.asarray(grid.cell_data[n]) for n in grid.cell_data.keys()},
                }
            )
        return list(reader.time_values), steps
