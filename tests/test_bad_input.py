"""Bad input gets a specific error naming the problem, on every rank (issue 7).

Every check runs serially and under mpirun: :func:`expect_error` reduces the
outcome over the ranks, so each assertion is the same on all of them and a
rank that did not raise fails the test everywhere instead of hanging.
"""

from __future__ import annotations

import math
import re
import runpy
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from _support import expect_error, mpirun, rank_streams, run
from mpi4py import MPI

import pdcouple as pdc
from pdcouple import errors
from pdcouple.laws import PMB
from pdcouple.nonlinear import DamageProblem

pytestmark = pytest.mark.mpi  # every rank must raise: also run on 3 ranks

COMM = MPI.COMM_WORLD
HERE = Path(__file__).parent
RECTANGLE = HERE.parent / "meshes" / "rectangle.py"
BAD_MESHES = HERE / "bad_meshes.py"
STEEL = pdc.Material(E=2e11, nu=1 / 3)
DX = 1e-3


def numbers_in(text: str) -> list[float]:
    return [float(v) for v in re.findall(r"-?\d+(?:\.\d*)?(?:e-?\d+)?", text)]


def rectangle(**params) -> pdc.Domain:
    p = dict(length=0.02, height=0.012, dx=DX, pd_box=(0.007, 0.004, 0.013, 0.008), cell="quad")
    p.update(params)
    return pdc.mesh_from_script(RECTANGLE, COMM, **p)


@pytest.fixture(scope="module")
def domain():
    return rectangle()


@pytest.fixture(scope="module")
def model(domain):
    return pdc.CoupledModel(domain, STEEL)


@pytest.fixture(scope="module")
def shared_dir(tmp_path_factory):
    """One directory seen by every rank (rank 0's temporary directory)."""
    path = str(tmp_path_factory.mktemp("bad_input")) if COMM.rank == 0 else None
    return Path(COMM.bcast(path, root=0))


def write_on_root(path: Path, data: bytes) -> Path:
    if COMM.rank == 0:
        path.write_bytes(data)
    COMM.barrier()
    return path


FIXED = [pdc.Dirichlet("left", ux=0.0, uy=0.0)]


# --- mesh files and physical groups --------------------------------------------------------
@pytest.mark.parametrize("rank", [-1, COMM.size, 0.5])
def test_the_reading_rank_must_be_a_rank(rank):
    """rank = 5 on 3 ranks ended in MPI_ERR_ROOT: invalid root."""
    for make in (lambda: pdc.read_mesh(RECTANGLE, COMM, rank=rank), lambda: rectangle_on(rank)):
        expect_error(errors.MeshError, make, f"rank = {rank!r}", f"one of 0..{COMM.size - 1}")


def rectangle_on(rank):
    return pdc.mesh_from_script(RECTANGLE, COMM, rank=rank, length=0.02, height=0.012, dx=DX)


def test_mesh_file_missing(shared_dir):
    missing = shared_dir / "nowhere.msh"
    expect_error(errors.MeshError, lambda: pdc.read_mesh(missing, COMM), str(missing), "does not exist")


def test_mesh_script_missing(shared_dir):
    script = shared_dir / "no_such_script.py"
    expect_error(errors.MeshError, lambda: pdc.mesh_from_script(script, COMM), str(script), "not found")


@pytest.mark.parametrize(
    "name, data",
    [
        ("words.msh", b"hello world\n"),
        ("empty.msh", b""),
        ("noise.msh", bytes(np.random.default_rng(7).integers(0, 256, 3000, dtype=np.uint8))),
        ("truncated.msh", b"$MeshFormat\n4.1 0 8\n$EndMeshFormat\n$Nodes\n1 2 3\n"),
        ("points.geo", b"Point(1) = {0, 0, 0};\nPoint(2) = {1, 0, 0};\n"),
    ],
)
def test_file_that_is_not_a_mesh(shared_dir, name, data):
    path = write_on_root(shared_dir / name, data)
    expect_error(errors.MeshError, lambda: pdc.read_mesh(path, COMM), f"cannot read {str(path)!r} as a mesh")


@pytest.mark.parametrize(
    "kind, needle",
    [
        # the surfaces named, with their counts (fresh user: which surface Blossom left triangles in)
        ("mixed", "mixes 2D cell types (Triangle 3: 96 in surface 2; Quadrilateral 4: 48 in surface 1)"),
        ("no_groups", "no physical surface group"),
        ("untagged", "belongs to no physical surface group"),
        ("quadratic", "Triangle 6"),
        ("slanted", "outline edge 3 from (0.006, 0.008) to (0, 0.004) is not axis-aligned"),
        ("repeated_vertex", "outline edge 4 from (0, 0) to (0, 0) has zero length"),
        ("xz_plane", "lies at z = 0.008, off the plane z = 0: pdcouple is 2D"),
        # a surface in two groups crashed the process in dolfinx (malloc abort), a curve in two
        # silently lost its facets from one group (reviewer)
        ("two_surface_groups", "belongs to two physical surface groups, 'PD' and 'plate'"),
        ("two_curve_groups", "belongs to two physical curve groups, 'right' and 'edges'"),
    ],
)
def test_mesh_dolfinx_cannot_take(kind, needle):
    expect_error(
        errors.MeshError, lambda: pdc.mesh_from_script(BAD_MESHES, COMM, kind=kind), "bad_meshes.py", needle
    )


def test_a_gmsh_model_without_gmsh_initialised():
    """It said "it defines no physical surface group" (never initialised) or "Could not get last
    error" (finalised) (fresh user)."""
    import gmsh

    from pdcouple.domain import from_gmsh_model

    if COMM.rank == 0:
        gmsh.initialize()
        gmsh.finalize()
    expect_error(errors.MeshError, lambda: from_gmsh_model(gmsh, COMM), "gmsh is not initialised")


def _written_rectangle(
    path: Path, version: float, drop: str | None = None, shift: int = 0, curves: bool = True
) -> Path:
    """meshes/rectangle.py's plate written as a .msh file on rank 0: without the surface group
    `drop` (and without its curve groups if not `curves`), and (format 2.2) with the node tags above
    10 moved up by `shift`, a gap in the numbering."""
    failure = None
    if COMM.rank == 0:
        import runpy

        import gmsh

        gmsh.initialize()
        try:
            gmsh.option.setNumber("General.Terminal", 0)
            build = runpy.run_path(str(HERE.parent / "meshes" / "rectangle.py"))["build"]
            build(gmsh, length=0.04, height=0.02, dx=1e-3, pd_box=(0.015, 0.007, 0.025, 0.013), band=0.004)
            for d, t in gmsh.model.getPhysicalGroups():
                if gmsh.model.getPhysicalName(d, t) == drop or (d == 1 and not curves):
                    gmsh.model.removePhysicalGroups([(d, t)])
            gmsh.option.setNumber("Mesh.MshFileVersion", version)
            gmsh.write(str(path))
            if shift:
                path.write_text(_shifted_tags(path.read_text(), shift))
        except Exception as err:  # noqa: BLE001 - on every rank below (a hang under mpirun otherwise)
            failure = repr(err)
        finally:
            gmsh.finalize()
    failure = COMM.bcast(failure, root=0)
    assert failure is None, failure
    return path


def _shifted_tags(text: str, shift: int) -> str:
    """A MSH 2.2 file's node tags above 10 moved up by `shift`, in $Nodes and $Elements."""
    out, section = [], None
    move = lambda t: str(int(t) + shift if int(t) > 10 else int(t))  # noqa: E731
    for line in text.splitlines():
        if line.startswith("$"):
            section = None if line.startswith("$End") else line
        else:
            f = line.split()
            if section == "$Nodes" and len(f) == 4:
                f[0] = move(f[0])
            elif section == "$Elements" and len(f) > 3:
                head = 3 + int(f[2])
                f = f[:head] + [move(v) for v in f[head:]]
            line = " ".join(f)
        out.append(line)
    return "\n".join(out) + "\n"


def test_node_tags_with_gaps_are_renumbered(shared_dir):
    """dolfinx's reader asserts node tags 1..N (a bare AssertionError, a hang under MPI): a file
    numbered with a gap reads as the same mesh, and messages name its nodes by the file's tags."""
    plain = pdc.read_mesh(_written_rectangle(shared_dir / "plain.msh", 2.2), COMM)
    gap_file = _written_rectangle(shared_dir / "gap.msh", 2.2, shift=100)
    gap = pdc.read_mesh(gap_file, COMM)
    sizes = [d.mesh.topology.index_map(k).size_global for d in (plain, gap) for k in (0, 2)]
    assert sizes[:2] == sizes[2:]
    assert gap.cell_groups == plain.cell_groups and gap.facet_groups == plain.facet_groups
    tags = []
    for domain in (plain, gap):
        model = pdc.CoupledModel(domain, STEEL)
        bcs = FIXED + [pdc.Dirichlet(lambda x: np.isclose(x[0], 0.04) & np.isclose(x[1], 0.01), ux=np.nan)]
        message = expect_error(
            errors.BoundaryConditionError, lambda m=model, b=bcs: pdc.LinearProblem(m, b), "at node"
        )
        tags.append(int(message.split("at node ")[1].split()[0]))
    assert tags[1] == tags[0] + 100 * (tags[0] > 10)  # the file's own tag (renumbered, it said 33)


def test_a_gmsh_model_of_ones_own_with_gaps_is_refused(shared_dir):
    """A caller's model is not renumbered behind its back (its tags would change): refused."""
    import gmsh

    from pdcouple.domain import from_gmsh_model

    path = _written_rectangle(shared_dir / "gap_own.msh", 2.2, shift=100)
    if COMM.rank == 0:
        gmsh.initialize()
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.open(str(path))
    try:
        expect_error(errors.MeshError, lambda: from_gmsh_model(gmsh, COMM), "gaps", "renumberNodes")
    finally:
        if COMM.rank == 0:
            gmsh.finalize()


def test_a_surface_left_out_of_a_msh_4_file_is_warned_of(shared_dir):
    """gmsh writes the elements of physical groups only: a .msh 4 file without the 'outer' group (and
    its curves) is the PD box and band alone. Its empty surface entity says so (on rank 0)."""
    full = pdc.read_mesh(_written_rectangle(shared_dir / "full41.msh", 4.1), COMM)
    path = _written_rectangle(shared_dir / "no_outer.msh", 4.1, drop="outer", curves=False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        part = pdc.read_mesh(path, COMM)
    said = [str(w.message) for w in caught if issubclass(w.category, pdc.PdcoupleWarning)]
    assert len(said) == int(COMM.rank == 0)
    assert all("hold no elements and belong to no physical surface group" in m for m in said)
    assert part.mesh.topology.index_map(2).size_global < full.mesh.topology.index_map(2).size_global


def test_an_entity_listed_twice_in_one_group_is_accepted():
    """It was refused as "in two physical curve groups, 'left' and 'left'" (reviewer)."""
    twice = pdc.mesh_from_script(BAD_MESHES, COMM, kind="twice_in_group")
    owned = twice.facets_of("left")
    owned = owned[owned < pdc._dolfinx.num_owned(twice.mesh, 1)]
    assert COMM.allreduce(len(owned)) == 8  # the left edge: 8 grid cells, each once


@pytest.mark.parametrize("zone", [lambda: {"PD"}, lambda: (g for g in ["PD"]), lambda: ["PD"]])
def test_a_pd_zone_given_as_any_iterable_is_the_same_zone(domain, zone):
    """A set's repr depends on each process's hash seed and a generator's on its address: compared
    between ranks as given, they were refused at random, or always (reviewer)."""
    assert pdc.CoupledModel(domain, STEEL, pd_zone=zone()).n_pd == pdc.CoupledModel(domain, STEEL).n_pd


def test_an_outline_vertex_off_the_grid_lines_is_named():
    """A 5 mm load patch's edge at x = 0.4675 inside an L-panel zone's band at dx = 10 mm: it said
    only "coordinate 0.4675 is not on the grid" (fresh user)."""
    expect_error(
        errors.MeshError,
        lambda: pdc.mesh_from_script(
            HERE.parent / "meshes" / "lpanel.py",
            COMM,
            dx=0.01,
            pd_box=(0.0, 0.0, 0.4, 0.45),
            band=0.08,
            patch=(0.47, 0.005),
        ),
        "outline vertex 3 at (0.4675, 0.25): its x lies within the structured grid",
        "move the vertex (a load patch's edge, say) onto a grid line",
    )


def _own_rectangle(gmsh, name: str, width: float, height: float, mesh: bool = False) -> None:
    """A gmsh session of the caller's own on rank 0, its model `name` a rectangle without groups."""
    if COMM.rank == 0:
        gmsh.initialize()
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add(name)
        gmsh.model.occ.addRectangle(0.0, 0.0, 0.0, width, height)
        gmsh.model.occ.synchronize()
        if mesh:
            gmsh.model.mesh.generate(2)


def test_a_gmsh_model_of_ones_own_is_checked_on_every_rank():
    """``from_gmsh_model`` (a script's own gmsh model): a model dolfinx cannot take is refused on
    every rank (the other ranks waited in a broadcast for a failure on the gmsh rank)."""
    import gmsh

    from pdcouple.domain import from_gmsh_model

    _own_rectangle(gmsh, "no groups", 1.0, 1.0, mesh=True)
    try:
        expect_error(errors.MeshError, lambda: from_gmsh_model(gmsh, COMM), "no physical surface group")
    finally:
        if COMM.rank == 0:
            gmsh.finalize()


def test_pd_group_not_found(domain):
    msg = expect_error(
        errors.MeshError, lambda: pdc.CoupledModel(domain, STEEL, pd_zone="crack"), "'crack'", "not found"
    )
    for name, tag in domain.cell_groups.items():  # lists the groups that exist
        assert f"'{name}' ({tag})" in msg


def test_material_group_not_found(domain):
    materials = {"PD": STEEL, "bulk": STEEL}
    msg = expect_error(errors.MeshError, lambda: pdc.CoupledModel(domain, materials), "'bulk'", "not found")
    assert all(f"'{name}'" in msg for name in domain.cell_groups)


def test_material_missing_for_a_group(domain):
    expect_error(
        errors.MaterialError, lambda: pdc.CoupledModel(domain, {"PD": STEEL}), "no material", "'band'"
    )


@pytest.mark.parametrize("where", ["Dirichlet", "Traction"])
def test_boundary_group_not_found(model, where):
    if where == "Dirichlet":
        make = lambda: pdc.LinearProblem(model, FIXED + [pdc.Dirichlet("rigth", ux=1e-5)])  # noqa: E731
    else:
        make = lambda: pdc.LinearProblem(model, FIXED, loads=[pdc.Traction("rigth", (1e6, 0.0))])  # noqa: E731
    msg = expect_error(errors.MeshError, make, "physical curve group 'rigth' not found")
    for name, tag in model.domain.facet_groups.items():
        assert f"'{name}' ({tag})" in msg


def test_a_surface_group_given_for_a_curve_is_named_as_one(model):
    """Dirichlet("PD", ...) said only "physical curve group 'PD' not found" (Brazilian disc user)."""
    expect_error(
        errors.MeshError,
        lambda: pdc.LinearProblem(model, FIXED + [pdc.Dirichlet("PD", ux=0.0)]),
        "physical curve group 'PD' not found in",
        "('PD' is a physical surface group); curve groups: ",
    )


# --- Dirichlet conditions -------------------------------------------------------------------
def test_empty_dirichlet_set(model):
    nowhere = pdc.Dirichlet(lambda x: x[0] > 1.0, ux=0.0, name="beyond the plate")
    expect_error(
        errors.BoundaryConditionError,
        lambda: pdc.LinearProblem(model, FIXED + [nowhere]),
        "'beyond the plate' selects no node",
    )


@pytest.mark.parametrize(
    "bcs, needle",
    [
        (
            [pdc.Dirichlet("left", ux=0.0, uy=0.0), pdc.Dirichlet("bottom", ux=1e-3)],
            "Dirichlet conditions 'left' and 'bottom' both fix ux of the node at (0, 0), to 0 and 0.001",
        ),
        ([pdc.Dirichlet("left", value=lambda x: np.zeros((2, x.shape[1])), ux=0.0)], "gives value and ux/uy"),
        ([pdc.Dirichlet("left", ux=0.0, uy=0.0), pdc.Dirichlet("right")], "'right' fixes no component"),
    ],
    ids=["conflict", "value-and-ux", "no-component"],
)
def test_dirichlet_conditions_that_say_two_things_or_nothing(model, bcs, needle):
    """Third fresh user: the first of two conflicting conditions won at a shared corner, value= beat
    ux=, and a condition without a component did nothing; each silently."""
    expect_error(errors.BoundaryConditionError, lambda: pdc.LinearProblem(model, bcs), needle)


def test_a_corner_two_conditions_fix_alike_is_accepted(model):
    bcs = [pdc.Dirichlet("left", ux=0.0, uy=0.0), pdc.Dirichlet("bottom", uy=0.0)]
    with pdc.LinearProblem(model, bcs) as problem:
        assert problem.constraints.labels == ["left", "bottom"]


def _fails_on_rank_0(x):
    """A node predicate that works on every rank but rank 0 (raises there)."""
    if COMM.rank == 0:
        raise IndexError("index 7 is out of bounds")
    return np.isclose(x[0], 0.0)


def _scalar_on_rank_0(x):
    """A predicate returning one bool, not one per node, on rank 0 only."""
    return False if COMM.rank == 0 else np.isclose(x[0], 0.0)


@pytest.mark.parametrize(
    "predicate, said", [(_fails_on_rank_0, "IndexError"), (_scalar_on_rank_0, "shape ()")]
)
@pytest.mark.parametrize("where", ["Dirichlet", "NodalForce", "no-fail"])
def test_a_node_predicate_failing_on_one_rank_is_raised_on_every_rank(model, predicate, said, where):
    """It hung: the other ranks went on into the next collective (1-3 ranks)."""
    if where == "Dirichlet":
        make = lambda: pdc.LinearProblem(model, FIXED + [pdc.Dirichlet(predicate, ux=0.0, name="edge")])  # noqa: E731
        names = "Dirichlet condition 'edge'"
    elif where == "NodalForce":
        load = pdc.NodalForce(predicate, (1.0, 0.0))
        make = lambda: pdc.LinearProblem(model, FIXED, loads=[load])  # noqa: E731
        names = "NodalForce 0 (a predicate)"  # its position, not a function repr (reviewer)
    else:
        make = lambda: DamageProblem(model, PMB(1e-3), FIXED, no_fail=([predicate], 3 * DX))  # noqa: E731
        names = "no-fail zone"
    expect_error(errors.BoundaryConditionError, make, names, said)


@pytest.mark.parametrize("where", [(1.0, 1.0), 2.5, None, True])
def test_a_selector_that_is_neither_a_group_nor_a_predicate_is_named(model, where):
    """NodalForce((1.0, 1.0), ...) said "physical curve group (1.0, 1.0) not found"."""
    make = lambda: pdc.LinearProblem(model, FIXED, loads=[pdc.NodalForce(where, (0.0, 1.0))])  # noqa: E731
    expect_error(errors.BoundaryConditionError, make, f"where = {where!r} is neither a physical curve group")
    make = lambda: pdc.LinearProblem(model, FIXED + [pdc.Dirichlet(where, ux=0.0, name="d")])  # noqa: E731
    expect_error(errors.BoundaryConditionError, make, "Dirichlet condition 'd'", "is neither")


def test_a_no_fail_zone_without_selectors_is_refused(model):
    """no_fail=([], h) was accepted: no zone, nothing said."""
    make = lambda: DamageProblem(model, PMB(1e-3), FIXED, no_fail=([], 3 * DX))  # noqa: E731
    expect_error(errors.BoundaryConditionError, make, "no-fail zone: no selector given")


def test_a_no_fail_zone_selecting_nothing_is_refused(model):
    """It was accepted: no bond held next to the clamp it was meant for, and nothing said so."""
    expect_error(
        errors.BoundaryConditionError,
        lambda: DamageProblem(model, PMB(1e-3), FIXED, no_fail=(["left", lambda x: x[0] > 1.0], 3 * DX)),
        "no-fail zone",
        "selects no node",
    )


def test_no_dirichlet_condition(model):
    expect_error(
        errors.BoundaryConditionError,
        lambda: pdc.LinearProblem(model, []),
        "no Dirichlet condition",
        "singular",
    )


@pytest.mark.parametrize(
    "bcs, mode",
    [
        ([pdc.Dirichlet("left", ux=0.0)], "y translation"),
        ([pdc.Dirichlet("bottom", uy=0.0), pdc.Dirichlet("top", uy=1e-5)], "x translation"),
        ([pdc.Dirichlet(lambda x: np.isclose(x[0], 0) & np.isclose(x[1], 0), ux=0.0, uy=0.0)], "rotation"),
    ],
    ids=["ux-only", "uy-only", "one-point"],
)
def test_rigid_body_mode_left_free(model, bcs, mode):
    expect_error(
        errors.BoundaryConditionError,
        lambda: pdc.LinearProblem(model, bcs),
        "rigid-body motion free",
        mode,
        "singular",
    )


def test_enough_dirichlet_is_accepted(model):
    """The rigid-body check does not refuse a well-posed problem (its counterpart)."""
    bcs = [pdc.Dirichlet("left", ux=0.0), pdc.Dirichlet(lambda x: np.isclose(x[1], 0.0), uy=0.0)]
    problem = pdc.LinearProblem(model, bcs + [pdc.Dirichlet("right", ux=1e-5)])
    u = problem.solve()
    assert COMM.allreduce(bool(np.all(np.isfinite(u.x.array))), op=MPI.LAND)
    problem.destroy()


def test_dirichlet_value_function_failing_on_some_ranks(model):
    """ux(x) that fails where a rank holds none of the selected nodes (x[0].max() of nothing): every
    rank raises, naming the condition (the others waited in a collective call before)."""
    corner = pdc.Dirichlet(lambda x: np.isclose(x[0], 0.02) & np.isclose(x[1], 0.0), name="corner", ux=1e-6)
    corner.ux = lambda x: 1e-6 * x[0] / x[0].max()  # x[0] = 0.02 where it holds the node
    n = pdc.bcs.select_nodes(model, corner.where)
    some_without = COMM.allreduce(int(np.count_nonzero(n < model.nodes.n_owned) == 0), op=MPI.MAX)
    make = lambda: pdc.LinearProblem(model, FIXED + [corner])  # noqa: E731
    if some_without:
        expect_error(
            errors.BoundaryConditionError, make, "Dirichlet condition 'corner': its values", "ValueError"
        )
    else:
        make().destroy()


def test_dirichlet_value_of_the_wrong_shape(model):
    bad = pdc.Dirichlet("right", value=lambda x: np.zeros((3, x.shape[1])))
    expect_error(
        errors.BoundaryConditionError, lambda: pdc.LinearProblem(model, FIXED + [bad]), "expected (2,"
    )
    # one pair for every node is accepted
    same = pdc.Dirichlet("right", value=lambda x: np.array([1e-6, 0.0]))
    pdc.LinearProblem(model, FIXED + [same]).destroy()


def test_unnamed_conditions_are_labelled_by_position(model):
    """Labels of predicate conditions are the same on every rank (id() was not), and conditions
    sharing a label add their reactions."""
    bcs = [
        pdc.Dirichlet("left", ux=0.0),
        pdc.Dirichlet("left", uy=0.0),
        pdc.Dirichlet(lambda x: np.isclose(x[0], 0.02), ux=1e-5),
    ]
    fem = pdc.CoupledModel(model.domain, STEEL, pd_zone=None)  # conservative: reactions balance
    problem = pdc.LinearProblem(fem, bcs)
    problem.solve()
    assert problem.constraints.labels == ["left", "left", "dirichlet_2"]
    assert COMM.allgather(problem.constraints.labels) == [problem.constraints.labels] * COMM.size
    R = problem.reactions()
    assert R["left"][0] == pytest.approx(-R["dirichlet_2"][0], rel=1e-9) and R["left"][0] != 0.0
    problem.destroy()


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_non_finite_dirichlet_value(model, value):
    msg = expect_error(
        errors.BoundaryConditionError,
        lambda: pdc.LinearProblem(model, FIXED + [pdc.Dirichlet("right", ux=value)]),
        "Dirichlet condition 'right' ux",
        "at node",
        "not a finite number",
    )
    assert np.isclose(numbers_in(msg.split("at node")[1])[1], 0.02)  # the node is on the right edge


@pytest.mark.parametrize("value", [(np.nan, 0.0), ("a", 0.0), (None, 0.0), (1.0, 2.0, 3.0)])
def test_load_values_that_are_not_two_numbers(model, value):
    """A string or None gave numpy's "ufunc 'isfinite' not supported" TypeError, which named no
    load and leaked the operator's PETSc objects on 2 ranks (reviewer)."""
    expect_error(
        errors.BoundaryConditionError,
        lambda: pdc.LinearProblem(model, FIXED, loads=[pdc.Traction("right", value)]),
        "Traction on 'right': value",
        "must be two finite numbers",
    )


@pytest.mark.parametrize("value", [np.array([0.0]), np.array(1e-6), np.array([1e-6] * 3), "0"])
def test_dirichlet_values_are_numbers_or_functions(model, value):
    """An array was taken as per-node values unchecked: an IndexError on the ranks holding nodes of
    the condition, and a hang under MPI on the others (reviewer)."""
    expect_error(
        errors.BoundaryConditionError,
        lambda: pdc.LinearProblem(model, [pdc.Dirichlet("left", ux=value, uy=0.0)]),
        "Dirichlet condition 'left': ux",
        "is not a number or a function",
    )


@pytest.mark.parametrize("what", ["bcs", "loads"])
def test_a_condition_or_load_given_bare_is_refused(model, what):
    bare = {"bcs": (FIXED[0], []), "loads": (FIXED, pdc.Traction("right", (1.0, 0.0)))}[what]
    expect_error(
        errors.BoundaryConditionError,
        lambda: pdc.LinearProblem(model, bare[0], loads=bare[1]),
        f"{what} =",
        "must be a list",
    )


def test_a_traction_inside_the_body_is_refused():
    """A traction on a curve between two cells applied no force at all (ds integrates over the
    boundary only); NodalForce and Dirichlet on such a curve work."""
    domain = pdc.mesh_from_script(BAD_MESHES, COMM, kind="interior_curve")
    model = pdc.CoupledModel(domain, STEEL)
    expect_error(
        errors.BoundaryConditionError,
        lambda: pdc.LinearProblem(model, FIXED, loads=[pdc.Traction("mid", (1e6, 0.0))]),
        "Traction on 'mid'",
        "of its facets lie inside the body",
    )
    with pdc.LinearProblem(model, FIXED, loads=[pdc.NodalForce("mid", (1.0, 0.0))]) as p:
        assert p.applied_load() == pytest.approx([1.0, 0.0])


@pytest.mark.skipif(COMM.size == 1, reason="input that differs between ranks")
@pytest.mark.parametrize("case", ["traction value", "traction group", "conditions", "thickness"])
def test_input_that_differs_between_ranks_is_refused_on_every_rank(domain, model, case):
    """A NaN traction, a misspelt group or one more condition on one rank, a negative thickness on
    one rank: that rank raised and the others went on into a collective call (mpirun hung)."""
    odd = COMM.rank == COMM.size - 1
    loads = [pdc.Traction("rihgt" if odd and case == "traction group" else "right", (1e6, 0.0))]
    if odd and case == "traction value":
        loads = [pdc.Traction("right", (np.nan, 0.0))]
    bcs = FIXED + ([pdc.Dirichlet("right", uy=0.0)] if odd and case == "conditions" else [])
    if case == "thickness":
        make = lambda: pdc.CoupledModel(domain, STEEL, thickness=-1.0 if odd else 0.01)  # noqa: E731
        expect_error(errors.MaterialError, make, "the model's parameters differ between ranks")
        return
    expect_error(
        errors.BoundaryConditionError,
        lambda: pdc.LinearProblem(model, bcs, loads=loads),
        "differ between ranks",
        f"rank {COMM.size - 1} has",
    )


# --- the PD grid and families ---------------------------------------------------------------
@pytest.mark.parametrize(
    "kind, needle",
    [
        ("perturbed", "(0.0062, 0.004)"),  # every edge it names ends at the node moved by 0.2 dx
        ("unstructured", "is not along a grid line"),
        ("two_dx", "has length 0.002"),  # right block has 2 dx along x
    ],
)
def test_pd_zone_not_a_regular_grid(kind, needle):
    domain = pdc.mesh_from_script(BAD_MESHES, COMM, kind=kind)
    expect_error(
        errors.MeshError,
        lambda: pdc.CoupledModel(domain, STEEL),
        "the PD zone is not a regular grid",
        needle,
        f"dx = {DX:g}",
        "gmshtools.grid_body",  # what builds one (a fresh user's PD zone against a curved hole)
    )


def test_a_pd_zone_given_another_poisson_ratio_is_refused(domain):
    """PD bonds have nu = 1/3 (plane stress) whatever the material says: a PD group given nu = 0.2
    was accepted and silently ignored. band_poisson=True gives it the PD value, like the band."""
    material = {"PD": pdc.Material(E=2e11, nu=0.2), "default": STEEL}
    expect_error(
        errors.MaterialError,
        lambda: pdc.CoupledModel(domain, material),
        "the PD zone (group 'PD') is given nu = 0.2",
        "nu = 0.333333",
    )
    assert np.allclose(pdc.CoupledModel(domain, material, band_poisson=True).nu_cell, 1 / 3)


def test_a_pd_grid_not_along_x_and_y_is_named():
    """A regular grid rotated by 30 degrees was reported as "the PD zone holds no cells"."""
    domain = pdc.mesh_from_script(BAD_MESHES, COMM, kind="rotated")
    expect_error(errors.MeshError, lambda: pdc.CoupledModel(domain, STEEL), "aligned with the x and y axes")


@pytest.mark.parametrize(
    "version, needles",
    [
        # both formats keep its boundary curves' elements, and dolfinx crashed on them (segfault)
        (4.1, ("physical curve group", "in no 2D element")),
        (2.2, ("physical curve group", "in no 2D element")),
    ],
)
def test_a_mesh_file_without_one_of_its_surfaces_is_refused(shared_dir, version, needles):
    """gmsh writes the elements of physical groups only: a .msh whose right half is in no physical
    surface is missing that half."""
    import runpy

    import gmsh

    path = shared_dir / f"half{version}.msh"
    if COMM.rank == 0:
        gmsh.initialize()
        gmsh.option.setNumber("General.Terminal", 0)
        runpy.run_path(str(BAD_MESHES))["build"](gmsh, kind="untagged")
        gmsh.option.setNumber("Mesh.MshFileVersion", version)
        gmsh.write(str(path))
        gmsh.finalize()
    COMM.barrier()
    expect_error(errors.MeshError, lambda: pdc.read_mesh(path, COMM), *needles)


@pytest.mark.parametrize("cell", ["quad", "tri"])
def test_band_narrower_than_horizon(cell):
    """A structured band of 2 dx with coarser elements beyond it, horizon 3 dx."""
    domain = rectangle(
        length=0.03, height=0.02, pd_box=(0.012, 0.008, 0.018, 0.012), band=2 * DX, coarse=3 * DX, cell=cell
    )
    msg = expect_error(
        errors.FamilyError,
        lambda: pdc.CoupledModel(domain, STEEL),
        "lies in a family cell of PD node",
        "is not on the PD grid",
        "at least one horizon (3 dx) around it, to the farthest family cell (3.606 dx)",
    )
    node = numbers_in(msg.split(" at ", 1)[1])[:2]
    pd = numbers_in(msg.split("PD node at", 1)[1])[:3]
    distance = np.hypot(node[0] - pd[0], node[1] - pd[1])
    assert 0 < distance <= (np.sqrt(13) + 0.5 * np.sqrt(2)) * DX + 1e-9  # within a family cell
    assert distance / DX == pytest.approx(pd[2], abs=1e-3)  # the distance the message gives
    if COMM.size > 1:  # the same PD node as on 1 rank (the nearest: 1 and 2 ranks named different ones)
        params = dict(length=0.03, height=0.02, pd_box=(0.012, 0.008, 0.018, 0.012), band=2 * DX)
        alone = pdc.mesh_from_script(RECTANGLE, MPI.COMM_SELF, dx=DX, coarse=3 * DX, cell=cell, **params)
        serial = expect_error(errors.FamilyError, lambda: pdc.CoupledModel(alone, STEEL), comm=MPI.COMM_SELF)
        assert serial == msg


@pytest.mark.mpi
def test_off_grid_nodes_beyond_every_family_cell_are_accepted():
    """A band of exactly one horizon (3 dx) with fine triangles beyond it: gmsh may put a node 3.59 dx
    from a PD node, inside the template's reach (3.606 dx) but in no family cell. Refused before
    ('lies within the horizon'), depending on where gmsh put its nodes; the families are those of
    a mesh coarsened differently (the same 5324 bonds)."""
    plate = dict(length=0.06, height=0.04, dx=2e-3, pd_box=(0.02, 0.01, 0.04, 0.03), band=0.006, cell="tri")
    counts = []
    # 0.25 mm: two such nodes round to one grid position, refused as duplicates until they left the
    # candidates (a node in no family cell is never a member)
    for coarse in (0.001, 0.00025, 0.0015):
        model = pdc.CoupledModel(
            rectangle(**plate, coarse=coarse), pdc.Material(1.0, 1 / 3), check_poisson=False
        )
        counts.append(model.n_bonds)
    assert counts == [5324, 5324, 5324]


def test_family_incomplete_inside_body():
    """Band nodes on the grid, but every other grid column missing (spacing 2 dx there)."""
    domain = pdc.mesh_from_script(BAD_MESHES, COMM, kind="coarse_band")
    msg = expect_error(
        errors.FamilyError,
        lambda: pdc.CoupledModel(domain, STEEL, check_poisson=False),
        "incomplete family: PD node",
        "has no mesh node at grid position",
        "inside the body",
    )
    node = int(re.search(r"PD node (\d+) \(gmsh node tag\) at", msg).group(1))
    at = np.array(numbers_in(msg.split("PD node", 1)[1].split("has no")[0])[1:3])
    missing = np.array(numbers_in(msg.split("grid position", 1)[1])[:2])
    # The named node is a node of the PD strip [4, 8] mm at that position; the named
    # position lies in the body, within the horizon, and no mesh node sits there.
    fem = pdc.CoupledModel(domain, STEEL, pd_zone=None)
    n = fem.nodes
    own = slice(0, n.n_owned)
    x_all = np.concatenate(COMM.allgather(n.x[own]))
    g_all = np.concatenate(COMM.allgather(n.gmsh_tag[own]))  # the message names the gmsh tag
    assert np.allclose(x_all[g_all == node], at, atol=1e-12)
    assert 0.004 - 1e-12 <= at[0] <= 0.008 + 1e-12
    assert 0.0 <= missing[0] <= 0.012 and 0.0 <= missing[1] <= 0.008
    assert np.hypot(*(missing - at)) <= 3 * DX * np.sqrt(2) + 1e-12
    assert np.min(np.hypot(*(x_all - missing).T)) > 0.5 * DX


# --- parameters -----------------------------------------------------------------------------
@pytest.mark.parametrize("E", [0.0, -2e11, np.nan, np.inf, -np.inf, True, "2e11"])
def test_young_modulus_out_of_range(E):
    expect_error(errors.MaterialError, lambda: pdc.Material(E=E, nu=0.3), f"parameter E = {E!r}", "> 0")


@pytest.mark.parametrize("nu", [0.5, 0.6, -1.0, -1.5, np.nan, np.inf])
def test_poisson_ratio_out_of_range(nu):
    make = lambda: pdc.Material(E=2e11, nu=nu)  # noqa: E731
    expect_error(errors.MaterialError, make, f"parameter nu = {nu!r}", "(-1.0, 0.5)")


def test_numpy_scalars_are_numbers():
    """The range checks take numpy scalars like Python numbers (the error would be misleading)."""
    mat = pdc.Material(E=np.float32(2e11), nu=np.float64(0.25))
    assert np.isclose(mat.E, 2e11, rtol=1e-6) and mat.nu == 0.25
    pdc.Material(E=np.int64(70_000_000_000), nu=0)


@pytest.mark.parametrize(
    "option, value, needle",
    [
        ("thickness", 0.0, "parameter thickness = 0.0"),
        ("thickness", -1e-3, "parameter thickness = -0.001"),
        ("thickness", np.nan, "parameter thickness = nan"),
        ("horizon_factor", 0.5, "parameter horizon_factor = 0.5 must be >= 1"),
        ("horizon_factor", 0.0, "parameter horizon_factor = 0.0"),
        ("horizon_factor", np.inf, "parameter horizon_factor = inf"),
        ("horizon_factor", np.nan, "parameter horizon_factor = nan"),
        ("plane", "axisymmetric", "plane = 'axisymmetric' is not one of 'stress', 'strain'"),
        ("plane", None, "plane = None"),
        ("partial_volume", "cubic", "partial_volume = 'cubic' is not one of 'exact', 'linear', 'none'"),
    ],
)
def test_model_parameter_out_of_range(domain, option, value, needle):
    expect_error(errors.MaterialError, lambda: pdc.CoupledModel(domain, STEEL, **{option: value}), needle)


def test_nearest_neighbour_lattice_is_refused(domain):
    """partial_volume='none' with m < sqrt(2): only the 4 axial bonds, no shear stiffness; pure PD
    under a body force gave max |u| = 2e9 m without a word, with the moment correction a raw
    LinAlgError (review). m = sqrt(2) takes the diagonals in."""
    for m, correct in ((1.2, False), (1.2, True), (1.0, False)):
        expect_error(
            errors.MaterialError,
            lambda m=m, correct=correct: pdc.CoupledModel(
                domain, STEEL, horizon_factor=m, partial_volume="none", moment_correction=correct
            ),
            f"partial_volume='none' with horizon_factor = {m!r} < sqrt(2)",
            "no shear stiffness",
        )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", errors.PdcoupleWarning)  # coarse families: the last test
        model = pdc.CoupledModel(domain, STEEL, horizon_factor=math.sqrt(2.0), partial_volume="none")
        assert COMM.allreduce(model.family.n_bonds) > 0
        assert pdc.CoupledModel(domain, STEEL, horizon_factor=1.2).n_bonds > 0  # the exact rule: diagonals
    # no PD zone, no bonds: nothing to refuse (review)
    assert pdc.CoupledModel(domain, STEEL, pd_zone=None, horizon_factor=1.2, partial_volume="none").n_pd == 0


@pytest.mark.parametrize("G0", [0.0, -10.0, np.nan, np.inf])
def test_fracture_energy_out_of_range(G0):
    expect_error(
        errors.MaterialError,
        lambda: pdc.critical_stretch(G0, 2e11, 3e-3, "stress"),
        f"parameter G0 = {G0!r}",
        "> 0",
    )


def test_fracture_energy_of_model(model):
    expect_error(errors.MaterialError, lambda: model.critical_stretch(-1.0), "parameter G0 = -1.0")
    s0 = model.critical_stretch(1000.0)
    assert np.isclose(s0, np.sqrt(4 * np.pi * 1000.0 / (9 * 2e11 * model.horizon)), rtol=1e-14)


def test_critical_stretch_plane_unknown():
    make = lambda: pdc.critical_stretch(1.0, 2e11, 3e-3, "shell")  # noqa: E731
    expect_error(errors.MaterialError, make, "plane = 'shell'")


# --- no hang under mpirun -------------------------------------------------------------------
HANG_CASES = {
    "missing_pd_group": "MeshError: physical surface group 'crack' not found",
    "incomplete_family": "FamilyError: incomplete family: PD node",
    "young_modulus": "MaterialError: parameter E = 0.0 must be a finite number > 0",
    # hung before the model check: rank 0 raised inside dolfinx's model_to_mesh, rank 1 waited
    "no_groups": "MeshError: gmsh script bad_meshes.py failed: it defines no physical surface group",
    "rigid_free": "BoundaryConditionError: the Dirichlet conditions leave a rigid-body motion free",
}


@pytest.mark.skipif(COMM.size > 1, reason="starts mpirun itself: run from a serial pytest")
@pytest.mark.parametrize("case", sorted(HANG_CASES))
def test_bad_input_exits_under_mpirun(case):
    """Two ranks, one bad input: the job exits non-zero with the error, printed once by rank 0 without
    a traceback (each rank printed its traceback), well before the timeout."""
    proc = run(mpirun(2, HERE / "bad_input_cases.py", case, tag=True), timeout=60)
    out, err = proc.stdout, proc.stderr
    assert proc.returncode != 0, f"exit status 0; stdout: {out}"
    assert "raised no error" not in out
    streams = rank_streams(err)
    assert f"bad_input_cases.py: {HANG_CASES[case]}" in streams.get(0, ""), f"error missing:\n{err[-3000:]}"
    assert "Traceback" not in err and HANG_CASES[case] not in streams.get(1, "")


@pytest.mark.skipif(COMM.size > 1, reason="starts mpirun itself: run from a serial pytest")
def test_a_family_error_names_the_same_node_on_every_rank_count():
    """The lowest failing rank's message was raised: the incomplete family of another PD node on 2
    ranks than on 1 (fresh user); now the node of the smallest gmsh tag on any rank count."""
    errors_seen = []
    for ranks in (1, 2, 3):
        proc = run(mpirun(ranks, HERE / "bad_input_cases.py", "incomplete_family", tag=True), timeout=60)
        line = next(x for x in rank_streams(proc.stderr).get(0, "").splitlines() if "FamilyError" in x)
        errors_seen.append(line.split("FamilyError: ", 1)[1])
    assert errors_seen[0].startswith("incomplete family: PD node") and "more rank" not in errors_seen[1]
    assert errors_seen[1] == errors_seen[0] and errors_seen[2] == errors_seen[0], errors_seen


@pytest.mark.skipif(COMM.size > 1, reason="starts mpirun itself: run from a serial pytest")
@pytest.mark.parametrize("ranks", [2, 3])
def test_ctrl_c_on_one_rank_ends_the_job(ranks):
    """A KeyboardInterrupt on one rank mid-run: the run's clean-up skips the collective close of
    its fields (the job hung, review), and run_program aborts the job."""
    proc = run(mpirun(ranks, HERE / "bad_input_cases.py", "interrupt_on_one_rank", tag=True), timeout=60)
    assert proc.returncode != 0 and "raised no error" not in proc.stdout
    assert "KeyboardInterrupt" in rank_streams(proc.stderr).get(ranks - 1, ""), proc.stderr[-3000:]


@pytest.mark.skipif(COMM.size > 1, reason="starts mpirun itself: run from a serial pytest")
@pytest.mark.parametrize("ranks", [2, 3])
def test_an_input_error_on_one_rank_ends_the_job(ranks):
    """run_program waits for the other ranks on a communicator of its own, then aborts (review)."""
    proc = run(mpirun(ranks, HERE / "bad_input_cases.py", "input_error_on_one_rank", tag=True), timeout=60)
    assert proc.returncode != 0 and "raised no error" not in proc.stdout
    assert "PdcoupleError: bad input on rank 0 alone" in rank_streams(proc.stderr).get(0, "")


@pytest.mark.skipif(COMM.size > 1, reason="starts mpirun itself: run from a serial pytest")
@pytest.mark.parametrize("ranks", [2, 3])
@pytest.mark.parametrize("case", ["error_on_one_rank", "error_in_a_with_block_on_one_rank"])
def test_an_unexpected_error_on_one_rank_ends_the_job(ranks, case):
    """An error that is not raised on every rank (a bug, a full disk) left the others in a barrier and
    mpirun hung; pdcouple.run_program, which the demos run under, aborts the job after printing it.
    A problem's `with` block does not destroy it then (a collective call on one rank)."""
    proc = run(mpirun(ranks, HERE / "bad_input_cases.py", case, tag=True), timeout=60)
    assert proc.returncode != 0 and "raised no error" not in proc.stdout
    streams = rank_streams(proc.stderr)
    assert f"RuntimeError: unexpected failure on rank {ranks - 1} alone" in streams.get(ranks - 1, "")


@pytest.mark.skipif(COMM.size == 1, reason="a partition that leaves a rank without cells needs 2 ranks")
def test_a_rank_without_cells_is_refused_by_name():
    """A 2 x 1 cell plate on 4 ranks left two ranks without cells; they failed with a bare
    "cannot reshape array of size 0" deep in the model's construction (rank-count review)."""
    domain = rectangle(length=DX, height=DX, pd_box=None)  # one cell: every rank but one is empty
    message = expect_error(
        errors.MeshError,
        lambda: pdc.CoupledModel(domain, STEEL, pd_zone="all"),
        f"has 1 cell for {COMM.size} ranks",
        "own none of them",
        "run on fewer ranks",
    )
    listed = re.search(r"rank\(s\) ([\d, ]+) own none", message).group(1).split(", ")
    assert len(listed) == COMM.size - 1, message


def test_a_horizon_of_a_cell_or_so_warns_of_its_elastic_constants(domain):
    """m = 1 was accepted without a word; the plate then took twice the load of m = 3 and no crack
    grew (fresh user). The full family's fourth moments against the disc's, computed here by
    quadrature-free sums over the template's bonds, set C11 and C12 = C66."""
    for m, rule, c11, c12 in (
        (1.0, "exact", "+30 %", "-57 %"),
        (1.5, "exact", "+2 %", "-13 %"),
        (2.0, "linear", "+12 %", "+4 %"),
    ):
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            pdc.CoupledModel(domain, STEEL, horizon_factor=m, partial_volume=rule)
        texts = [str(w.message) for w in seen if issubclass(w.category, errors.PdcoupleWarning)]
        if COMM.rank:
            assert not texts  # rank 0 warns
            continue
        assert len(texts) == 1, texts
        for needle in (
            f"horizon_factor = {m:g} with partial_volume = {rule!r}",
            f"{c11} (C11)",
            f"{c12} (C12 = C66)",
        ):
            assert needle in texts[0], texts[0]
        assert (
            "partial_volume='exact' with horizon_factor >= 2" in texts[0]
            and "moment_correction=True" in texts[0]
        )
    for m, rule, correct in (
        (2.0, "exact", False),
        (3.0, "exact", False),
        (3.0, "linear", False),
        (1.0, "exact", True),
    ):
        with warnings.catch_warnings():
            warnings.simplefilter("error", errors.PdcoupleWarning)
            pdc.CoupledModel(domain, STEEL, horizon_factor=m, partial_volume=rule, moment_correction=correct)


def test_a_coarse_family_warning_raised_as_an_error_leaves_no_rank_waiting(domain):
    """Under ``-W error`` rank 0 raises the warning; it was issued before the model's last
    collective calls, so the other ranks waited in them for good (review): now they finish."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", errors.PdcoupleWarning)
        try:
            pdc.CoupledModel(domain, STEEL, horizon_factor=1.0)
            outcome = "built"
        except errors.PdcoupleWarning:
            outcome = "raised"
    assert COMM.allgather(outcome) == ["raised"] + ["built"] * (COMM.size - 1)


def test_pure_pd_on_a_graded_mesh_says_the_whole_mesh_must_be_the_grid():
    """A coupled model's mesh (coarse beyond its band) read for pure PD said only that the PD zone
    is not a regular grid (fresh user)."""
    from _support import small_plate

    domain = small_plate(COMM).domain
    expect_error(
        errors.MeshError,
        lambda: pdc.CoupledModel(domain, pdc.Material(1.0, 1 / 3), pd_zone="all"),
        "the PD zone is not a regular grid",
        'With pd_zone="all" every cell is PD: the whole mesh must be that grid',
    )


def test_a_circle_arcs_centre_node_is_cleared_or_named():
    """gmsh meshes every point, a geo-kernel circle arc's centre too: a node in no element. Numbered
    before the elements' nodes (gmsh's renumbering off, or in a point group), dolfinx crashed on it
    in model_to_mesh (a segfault, no message: a fresh user's Brazilian disc); numbered after them,
    dolfinx drops it. mesh_from_script clears such points (and loose lines, one from the plate's
    corner too); a model of one's own is refused where dolfinx would crash, naming the node."""
    import gmsh

    from pdcouple.domain import _element_nodes, from_gmsh_model

    arc = HERE / "arc_plate.py"

    def own(**kw):
        if COMM.rank == 0:
            gmsh.initialize()
            gmsh.option.setNumber("General.Terminal", 0)
            runpy.run_path(str(arc))["build"](gmsh, **kw)
        try:
            n = COMM.bcast(len(_element_nodes(gmsh)) if COMM.rank == 0 else None, root=0)
            return n, from_gmsh_model(gmsh, COMM)
        finally:
            if COMM.rank == 0:
                gmsh.finalize()

    in_cells, trailing = own()  # the centre numbered last: read, and dropped
    assert trailing.mesh.topology.index_map(0).size_global == in_cells
    expect_error(
        errors.MeshError,
        lambda: own(renumber=False),
        "1 mesh node(s) belong to no 2D element, e.g. node 1 at (0.5, 0.5)",
        "numbered before the elements' nodes",
        "renumberNodes()",
    )
    for kw in ({}, {"renumber": False}, {"loose_curve": True}, {"tail": True}):
        domain = pdc.mesh_from_script(arc, COMM, **kw)
        assert domain.mesh.topology.index_map(0).size_global == in_cells, kw
    expect_error(
        errors.MeshError,
        lambda: pdc.mesh_from_script(arc, COMM, grouped_centre=True),
        "arc_plate.py failed: physical point group '",
        "' holds node ",
        "at (0.5, 0.5), which belongs to no 2D element",
    )


def test_a_callers_gmsh_session_is_left_as_it_was():
    """A notebook's own gmsh session, open while mesh_from_script builds the next case: the script
    drew into the caller's current model (gmsh aborted the process on the overlapping geometry), and
    the session was finalised under the caller (its next call: "Could not get last error")."""
    import gmsh

    _own_rectangle(gmsh, "mine", 3.0, 2.0)
    try:
        plain = pdc.mesh_from_script(BAD_MESHES, COMM, kind="interior_curve")
        arc = pdc.mesh_from_script(HERE / "arc_plate.py", COMM)  # a script that adds a model of its own
        assert plain.mesh.topology.index_map(2).size_global > 0 < arc.mesh.topology.index_map(2).size_global
        if COMM.rank == 0:
            assert gmsh.model.list() == ["", "mine"] and gmsh.model.getCurrent() == "mine"
            assert gmsh.model.getEntities(2) == [(2, 1)] and gmsh.model.getBoundingBox(2, 1)[
                3
            ] == pytest.approx(3.0)
    finally:
        if COMM.rank == 0:
            gmsh.finalize()


@pytest.mark.skipif(COMM.size > 1, reason="starts a process of its own")
def test_a_warning_is_shown_for_every_run_of_a_process():
    """Python shows a warning once per text and line of code: the second case of a loop with the
    same interface or option note said nothing (fresh user's parametric study). A user's filter
    still wins."""
    code = (
        "import warnings, pdcouple\n"
        "from pdcouple.errors import PdcoupleWarning\n"
        "for _ in range(3):\n"
        "    warnings.warn('the same note', PdcoupleWarning)\n"
    )
    shown = run([sys.executable, "-c", code])
    assert shown.returncode == 0 and shown.stderr.count("PdcoupleWarning: the same note") == 3, shown.stderr
    quiet = run([sys.executable, "-W", "ignore::UserWarning", "-c", code])
    assert quiet.returncode == 0 and "the same note" not in quiet.stderr
