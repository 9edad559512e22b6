"""``python -m pdcouple inspect``: the counts of CoupledModel.summary(), the solver's errors."""

import re
import runpy
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mpi4py import MPI

import pdcouple as pdc
from pdcouple.cli import main

COMM = MPI.COMM_WORLD
ROOT = Path(__file__).parents[1]
RECTANGLE = ROOT / "meshes" / "rectangle.py"
PLATE = dict(length=0.06, height=0.04, dx=2e-3, pd_box=(0.02, 0.01, 0.04, 0.03), cell="tri")


def write_msh(path: Path, **params) -> Path:
    """Author a mesh with meshes/rectangle.py through gmsh on rank 0 and save it as .msh."""
    message = None
    if COMM.rank == 0:
        import gmsh

        gmsh.initialize()
        gmsh.option.setNumber("General.Terminal", 0)
        try:
            runpy.run_path(str(RECTANGLE))["build"](gmsh, **params)
            gmsh.write(str(path))
        except Exception as err:  # noqa: BLE001 - raised on every rank below
            message = str(err)
        finally:
            gmsh.finalize()
    message = COMM.bcast(message, root=0)
    if message:
        raise RuntimeError(message)
    return path


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    d = Path(COMM.bcast(str(tmp_path_factory.mktemp("inspect")), root=0))
    ok = write_msh(d / "plate.msh", band=0.008, **PLATE)
    narrow = write_msh(d / "narrow.msh", band=0.002, **PLATE)  # band of 1 dx < horizon of 3 dx
    return ok, narrow


def run(capsys, *args):
    status = main(["inspect", *map(str, args)], comm=COMM)
    out = capsys.readouterr()
    return COMM.bcast((out.out, out.err), root=0), status


def shape(message: str) -> str:
    return re.sub(r"[-+0-9.e]+", "#", message)


def number(pattern: str, text: str) -> float:
    m = re.search(pattern, text)
    assert m, f"{pattern!r} not in output:\n{text}"
    return float(m.group(1))


@pytest.mark.mpi
def test_counts_match_the_model_summary(meshes, capsys):
    ok, _ = meshes
    (out, err), status = run(capsys, ok)
    assert status == 0 and err == ""
    model = pdc.CoupledModel(
        pdc.read_mesh(ok, COMM), pdc.Material(1.0, 1 / 3), pd_zone="PD", check_poisson=False
    )
    s = model.summary()
    assert number(r"nodes\s+(\d+) \(", out) == s["n_nodes"]
    assert number(r"nodes\s+\d+ \((\d+) PD", out) == s["n_pd_nodes"]
    assert number(r"elements\s+(\d+) triangles", out) == s["n_cells"]
    assert number(r"bonds\s+(\d+) directed", out) == s["n_bonds"]
    assert number(r"dx = ([0-9.e+-]+) m", out) == pytest.approx(s["dx"], rel=1e-5)
    assert number(r"delta = ([0-9.e+-]+) m", out) == pytest.approx(s["horizon"], rel=1e-5)
    assert number(r"matrix\s+(\d+) rows", out) == 2 * s["n_nodes"]
    pd_pd, hybrid = number(r"(\d+) PD-PD", out), number(r"(\d+) hybrid PD-FEM", out)
    assert pd_pd + hybrid == s["n_bonds"] and hybrid > 0
    fem, hyb, pd_cells = (number(p, out) for p in (r"(\d+) FEM,", r"(\d+) hybrid \(", r"(\d+) PD cells"))
    assert fem + hyb + pd_cells == s["n_cells"] and pd_cells == 200  # 10 x 10 grid squares, 2 triangles each
    assert "family check       passed" in out
    assert number(r"LU factors\s+([0-9.e+]+) entries", out) > number(r"([0-9.e+]+) nonzeros", out)
    assert "trial factorization" in out


@pytest.mark.mpi
def test_narrow_band_prints_the_family_error_and_exits_1(meshes, capsys):
    _, narrow = meshes
    with pytest.raises(pdc.FamilyError) as solver:
        pdc.CoupledModel(pdc.read_mesh(narrow, COMM), pdc.Material(1.0, 1 / 3), pd_zone="PD")
    (out, err), status = run(capsys, narrow)
    assert COMM.allreduce(status, op=MPI.MAX) == 1 and COMM.allreduce(status, op=MPI.MIN) == 1
    assert err.startswith("error: ") and "band of at least one horizon" in err
    # the solver's own message (node numbers and places may differ between two partitions)
    assert shape(err.strip()) == shape(f"error: {solver.value}")
    assert "family check" not in out


@pytest.mark.mpi
def test_missing_group_and_picture(meshes, capsys, shared_tmp):
    ok, _ = meshes
    (out, err), status = run(capsys, ok, "--pd-tag", "crack_zone")
    assert status == 1 and "'crack_zone' not found" in err and "'PD' (1)" in err
    png = shared_tmp / "model.png"
    (out, err), status = run(
        capsys, ok, "--picture", png, "--node", 0.03, 0.02, "--size", 640, 400, "--no-factor"
    )
    assert status == 0 and f"picture            {png}" in out and "not measured" in out
    size = COMM.bcast(__import__("PIL.Image").Image.open(png).size if COMM.rank == 0 else None, root=0)
    assert size == (640, 400)


@pytest.mark.mpi
def test_a_picture_size_too_small_is_refused_before_the_report(meshes, capsys, shared_tmp):
    """It was checked after the whole report and died with a traceback (third fresh user)."""
    ok, _ = meshes
    (out, err), status = run(capsys, ok, "--picture", shared_tmp / "z.png", "--size", 0, 0)
    assert status == 1 and "pdcouple inspect:" not in out
    assert COMM.rank != 0 or "error: --size: picture size [0, 0] must be at least 200 x 150 pixels" in err


@pytest.mark.mpi
def test_nodes_know_their_gmsh_tags(meshes):
    """Messages name nodes by their tag in the .msh file (they gave dolfinx's numbering)."""
    ok, _ = meshes
    nodes = pdc.CoupledModel(pdc.read_mesh(ok, COMM), pdc.Material(1.0, 1 / 3), pd_zone="PD").nodes
    by_tag = None
    if COMM.rank == 0:
        import gmsh

        gmsh.initialize()
        gmsh.option.setNumber("General.Terminal", 0)
        try:
            gmsh.open(str(ok))
            tags, xyz, _ = gmsh.model.mesh.getNodes()
        finally:
            gmsh.finalize()
        by_tag = np.full((int(tags.max()) + 1, 2), np.nan)
        by_tag[tags.astype(int)] = xyz.reshape(-1, 3)[:, :2]
    by_tag = COMM.bcast(by_tag, root=0)
    assert COMM.allreduce(float(np.abs(by_tag[nodes.gmsh_tag] - nodes.x).max()), op=MPI.MAX) < 1e-15
    assert not np.array_equal(nodes.gmsh_tag - 1, nodes.global_index) or COMM.size == 1


@pytest.mark.mpi
@pytest.mark.parametrize("options", [("--node", 0.03, 0.02), ("--size", 640, 400)], ids=["node", "size"])
def test_picture_options_without_a_picture_are_refused(meshes, capsys, options):
    """They were ignored without a word (fresh user)."""
    ok, _ = meshes
    with pytest.raises(SystemExit) as exit_:
        run(capsys, ok, *options)
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and f"{options[0]} has an effect only with --picture" in err


@pytest.mark.skipif(COMM.size > 1, reason="starts a serial python process")
def test_module_entry_point(meshes):
    _, narrow = meshes
    r = subprocess.run(
        [sys.executable, "-m", "pdcouple", "inspect", str(narrow), "--no-factor"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert r.returncode == 1, r.stdout + r.stderr
    assert "error: " in r.stderr and "not on the PD grid" in r.stderr


@pytest.mark.mpi
def test_what_is_not_a_2d_mesh_is_named(meshes, capsys, shared_tmp):
    """A mesh script, a 3D mesh and a .jpg picture: each said something beside the point (a fresh
    user: 'it defines no physical surface group'; the .jpg got PNG data)."""
    ok, _ = meshes
    (_, err), status = run(capsys, RECTANGLE)
    assert status == 1
    assert COMM.rank != 0 or "is a mesh script, not a mesh: pdcouple.mesh_from_script builds it" in err
    cube = shared_tmp / "cube.msh"
    if COMM.rank == 0:
        import gmsh

        gmsh.initialize()
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.occ.addBox(0, 0, 0, 1, 1, 1)
        gmsh.model.occ.synchronize()
        gmsh.model.addPhysicalGroup(3, [1])
        gmsh.model.mesh.generate(3)
        gmsh.write(str(cube))
        gmsh.finalize()
    COMM.barrier()
    (_, err), status = run(capsys, cube)
    assert status == 1 and (COMM.rank != 0 or "it is a 3D mesh (volume elements)" in err)
    (out, err), status = run(capsys, ok, "--picture", shared_tmp / "model.jpg")
    assert status == 1 and "pdcouple inspect:" not in out
    assert COMM.rank != 0 or "the picture is a PNG; give a .png file name" in err
