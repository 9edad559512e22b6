"""Meshes from gmsh with their physical groups, read on rank 0 and distributed."""

from __future__ import annotations

import numbers
import os
import runpy
import warnings
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from . import _dolfinx as dfx
from .errors import MeshError, PdcoupleWarning, raise_on_all

if TYPE_CHECKING:
    from mpi4py import MPI


@dataclass
class Domain:
    """A distributed 2D mesh and the names of its gmsh physical groups.

    Attributes:
        mesh: the dolfinx mesh.
        cell_tags: cell markers (gmsh physical surface tags).
        facet_tags: facet markers (gmsh physical curve tags).
        cell_groups: physical surface name -> tag.
        facet_groups: physical curve name -> tag.
        source: where the mesh came from (for messages and checkpoints).
        file_tags: for a file whose node tags had gaps (renumbered 1..N to be read), the file's
            tag of each renumbered node (index: new tag - 1), else None.
    """

    mesh: dfx.Mesh
    cell_tags: object
    facet_tags: object
    cell_groups: dict[str, int] = field(default_factory=dict)
    facet_groups: dict[str, int] = field(default_factory=dict)
    source: str = ""
    file_tags: np.ndarray | None = None

    @property
    def comm(self):
        return self.mesh.comm

    @property
    def cell_type(self) -> str:
        return dfx.cell_name(self.mesh)

    def cell_tag(self, name: str | int) -> int:
        return _lookup(name, self.cell_groups, "surface", self.source, self.facet_groups)

    def facet_tag(self, name: str | int) -> int:
        return _lookup(name, self.facet_groups, "curve", self.source, self.cell_groups)

    def cells_of(self, names) -> np.ndarray:
        """Local cells (owned and ghost) in the physical surface group(s) `names`."""
        names = [names] if isinstance(names, (str, numbers.Integral)) else list(names)
        tags = [self.cell_tag(n) for n in names]
        idx, val = dfx.tag_arrays(self.cell_tags)
        return idx[np.isin(val, tags)]

    def facets_of(self, name: str | int) -> np.ndarray:
        idx, val = dfx.tag_arrays(self.facet_tags)
        return idx[val == self.facet_tag(name)]


def _lookup(name, groups: dict[str, int], kind: str, source: str, others: dict[str, int]) -> int:
    """The tag of group `name` among the `kind` groups; `others` are those of the other dimension
    (a surface group given where a curve is asked for is named as one, fresh user's ``Dirichlet("PD")``)."""
    if isinstance(name, (int, np.integer)) and int(name) in groups.values():
        return int(name)
    if name in groups:
        return groups[name]
    have = ", ".join(f"'{k}' ({v})" for k, v in sorted(groups.items())) or "none"
    other = "curve" if kind == "surface" else "surface"
    hint = f" ({name!r} is a physical {other} group)" if isinstance(name, str) and name in others else ""
    raise MeshError(
        f"physical {kind} group {name!r} not found in {source or 'the mesh'}{hint}; {kind} groups: {have}"
    )


def _physical_names(gmsh, dim: int) -> dict[str, int]:
    names = {}
    for d, tag in gmsh.model.getPhysicalGroups(dim):
        names[gmsh.model.getPhysicalName(d, tag) or str(tag)] = tag
    return names


def from_gmsh_model(
    gmsh,
    comm: MPI.Comm,
    rank: int = 0,
    source: str = "gmsh model",
    *,
    _checked: bool = False,
    _file_tags: np.ndarray | None = None,
) -> Domain:
    """Distribute the current gmsh model of `rank` (gmsh initialised there only).

    The model is checked first (:func:`check_model`); a refused one, or a gmsh
    failure on `rank`, raises a :class:`MeshError` on every rank.
    """
    groups = None
    if comm.rank == rank:
        try:
            if not _checked:  # read_mesh and mesh_from_script checked it, naming the file
                check_model(gmsh)
            _check_contiguous(gmsh)
            groups = (_physical_names(gmsh, 2), _physical_names(gmsh, 1))
        except Exception as err:  # noqa: BLE001 - reported to every rank below
            groups = f"{source}: {err}"
    groups = comm.bcast(groups, root=rank)
    if isinstance(groups, str):
        raise MeshError(groups)
    cell_groups, facet_groups = groups
    mesh, ct, ft = dfx.model_to_mesh(gmsh.model, comm, rank)
    has_map = comm.bcast(_file_tags is not None if comm.rank == rank else None, root=rank)
    file_tags = comm.bcast(_file_tags if comm.rank == rank else None, root=rank) if has_map else None
    return Domain(mesh, ct, ft, cell_groups, facet_groups, source, file_tags)


_LINEAR_CELLS = {2: "triangle", 3: "quadrilateral"}  # gmsh element types pdcouple can use


def _initialised(gmsh) -> bool:
    """gmsh 4.8 has no isInitialized(): an initialised gmsh lists a model, one never initialised
    lists none, and a finalised one raises ("Could not get last error", fresh user)."""
    try:
        return bool(gmsh.model.list())
    except Exception:  # noqa: BLE001 - gmsh raises a bare Exception
        return False


def check_model(gmsh) -> None:
    """Refuse a gmsh model that dolfinx would distribute wrongly or not at all.

    dolfinx keeps only the elements of physical groups, of a single cell type:
    anything else would be dropped silently (or crash), so it is an error here.
    """
    if not _initialised(gmsh):
        raise MeshError(
            "gmsh is not initialised (or was finalised): call gmsh.initialize() before building the model"
        )
    groups = gmsh.model.getPhysicalGroups(2)
    if gmsh.model.getPhysicalGroups(3) or any(
        len(gmsh.model.mesh.getElementTypes(3, v)) for _, v in gmsh.model.getEntities(3)
    ):
        raise MeshError("it is a 3D mesh (volume elements): pdcouple models plane (2D) bodies")
    if not groups:
        raise MeshError("it defines no physical surface group (PD zone / materials)")
    _check_one_group_each(gmsh, 2, "surface")
    _check_one_group_each(gmsh, 1, "curve")
    tagged = {int(e) for d, t in groups for e in gmsh.model.getEntitiesForPhysicalGroup(d, t)}
    types = {}  # element type -> {surface: number of elements}
    for _, s in gmsh.model.getEntities(2):
        here = [int(t) for t in gmsh.model.mesh.getElementTypes(2, s)]
        if here and s not in tagged:
            raise MeshError(
                f"gmsh surface {s} holds elements but belongs to no physical surface group "
                "(dolfinx would drop them)"
            )
        for t in here:
            types.setdefault(t, {})[s] = len(gmsh.model.mesh.getElementsByType(t, s)[0])
    if not types:
        raise MeshError("it holds no 2D elements")
    if len(types) > 1:
        held = "; ".join(
            f"{gmsh.model.mesh.getElementProperties(t)[0]}: "
            + ", ".join(f"{n} in surface {s}" for s, n in sorted(where.items()))
            for t, where in sorted(types.items())
        )
        raise MeshError(
            f"it mixes 2D cell types ({held}); use one cell type (a recombination that left "
            "triangles: see README, 'Authoring a geometry in gmsh')"
        )
    if not types.keys() <= _LINEAR_CELLS.keys():
        name = gmsh.model.mesh.getElementProperties(next(iter(types)))[0]
        raise MeshError(f"its 2D elements are {name}; pdcouple needs linear triangles or quadrilaterals")
    _check_plane(gmsh)
    used = _element_nodes(gmsh)  # once: a million-node mesh's np.unique is not free
    _check_curve_groups(gmsh, used)
    _check_stray_nodes(gmsh, used)


UNION = {  # how to select two groups together without a third one overlapping them
    "surface": "pass a list of group names instead (pd_zone=['a', 'b'], a material per group)",
    "curve": "give one condition or load per group instead, or a predicate f(x)",
}


def _check_one_group_each(gmsh, dim: int, kind: str) -> None:
    """Refuse an entity in two physical groups of dimension `dim`: dolfinx's tags hold one value per
    cell or facet (a surface in two groups crashed the process in create_mesh, a curve in two lost
    its facets from one of them)."""
    owner: dict[int, str] = {}
    for d, tag in gmsh.model.getPhysicalGroups(dim):
        name = gmsh.model.getPhysicalName(d, tag) or str(tag)
        for entity in {int(e) for e in gmsh.model.getEntitiesForPhysicalGroup(d, tag)}:  # listed twice: once
            if entity in owner:
                raise MeshError(
                    f"gmsh {kind} {entity} belongs to two physical {kind} groups, '{owner[entity]}' and "
                    f"'{name}': each {kind} may be in one group only (dolfinx tags each cell or facet "
                    f"with one value); {UNION[kind]}"
                )
            owner[entity] = name


def _empty_surfaces(gmsh) -> list[int]:
    """Surface entities of a .msh file without elements or a physical group (format 4 keeps them)."""
    tagged = {
        int(e)
        for d, t in gmsh.model.getPhysicalGroups(2)
        for e in gmsh.model.getEntitiesForPhysicalGroup(d, t)
    }
    return [
        int(s)
        for _, s in gmsh.model.getEntities(2)
        if s not in tagged and not len(gmsh.model.mesh.getElementTypes(2, s))
    ]


def _has_gaps(gmsh) -> bool:
    tags = np.asarray(gmsh.model.mesh.getNodes()[0])
    return bool(len(tags)) and (tags.min() != 1 or tags.max() != len(tags))


def _check_contiguous(gmsh) -> None:
    """dolfinx's reader asserts node tags 1..N (a bare AssertionError, a hang under MPI): a gmsh model
    of one's own with gaps is refused (read_mesh renumbers a file's nodes itself)."""
    if _has_gaps(gmsh):
        raise MeshError(
            "its node tags are not 1..N (they have gaps), and dolfinx reads only such meshes: call "
            "gmsh.model.mesh.renumberNodes() first (it changes the tags), or write the mesh to a "
            ".msh file and read it with pdcouple.read_mesh"
        )


def _renumbered(gmsh) -> np.ndarray | None:
    """Renumber the nodes 1..N if their tags have gaps (a file written with a surface left out of the
    physical groups, or edited); returns the file's tag of each new tag (index: new tag - 1), matched
    by position (gmsh's renumbering keeps no order), or None if there were no gaps."""
    if not _has_gaps(gmsh):
        return None
    old, x_old, _ = gmsh.model.mesh.getNodes()
    gmsh.model.mesh.renumberNodes()
    new, x_new, _ = gmsh.model.mesh.getNodes()
    x_old, x_new = np.asarray(x_old).reshape(-1, 3), np.asarray(x_new).reshape(-1, 3)
    a, b = np.lexsort(x_old.T[::-1]), np.lexsort(x_new.T[::-1])  # the same positions, in one order
    file_tags = np.zeros(len(new), dtype=np.int64)
    file_tags[np.asarray(new)[b].astype(np.int64) - 1] = np.asarray(old)[a]
    return file_tags


def _check_plane(gmsh) -> None:
    """Refuse nodes off the plane z = 0: dolfinx keeps x and y only (a mesh drawn in the x-z plane
    became a line of zero-area elements, read as 'not a regular grid, dx = 0', fresh user)."""
    tags, xyz, _ = gmsh.model.mesh.getNodes()
    if len(tags) == 0:
        return
    xyz = np.asarray(xyz).reshape(-1, 3)
    size = max(float(np.ptp(xyz[:, :2], axis=0).max()), 1e-300)
    k = int(np.argmax(np.abs(xyz[:, 2])))
    if abs(xyz[k, 2]) > 1e-9 * size:
        raise MeshError(
            f"its node {int(tags[k])} lies at z = {xyz[k, 2]:.6g}, off the plane z = 0: pdcouple is 2D and "
            "reads x and y only; draw the body in the x-y plane"
        )


def _check_curve_groups(gmsh, surface_nodes: np.ndarray) -> None:
    """Refuse physical-curve elements off the 2D elements: a .msh written without one of its
    physical surfaces keeps that surface's boundary curves, and dolfinx crashed on them (segfault)."""
    for dim, tag in gmsh.model.getPhysicalGroups(1):
        for curve in gmsh.model.getEntitiesForPhysicalGroup(dim, tag):
            for nodes in gmsh.model.mesh.getElements(1, curve)[2]:
                off = np.unique(np.asarray(nodes)[~np.isin(nodes, surface_nodes)])
                if len(off):
                    name = gmsh.model.getPhysicalName(dim, tag) or str(tag)
                    x = gmsh.model.mesh.getNode(int(off[0]))[0][:2]
                    raise MeshError(
                        f"physical curve group '{name}' has {len(off)} node(s) in no 2D element, "
                        f"e.g. node {int(off[0])} at ({x[0]:.6g}, {x[1]:.6g}): the surface elements "
                        "there are missing (a physical surface left out when the mesh was written?)"
                    )


def _element_nodes(gmsh) -> np.ndarray:
    """The tags of the nodes of the 2D elements, sorted."""
    parts = [
        np.asarray(n) for _, s in gmsh.model.getEntities(2) for n in gmsh.model.mesh.getElements(2, s)[2]
    ]
    return np.unique(np.concatenate(parts)) if parts else np.zeros(0, dtype=np.uint64)


def _stray_nodes(gmsh, used: np.ndarray | None = None) -> np.ndarray:
    """The tags of the nodes in no 2D element (`used`: those in one, if at hand)."""
    tags = np.asarray(gmsh.model.mesh.getNodes()[0])
    return np.sort(tags[~np.isin(tags, _element_nodes(gmsh) if used is None else used)])


def _clear_stray_points(gmsh) -> bool:
    """Clear the mesh of the points and curves in no physical group whose nodes are all in no 2D
    element (a geo-kernel circle arc's centre: gmsh meshes every point); whether any was cleared
    (the node tags then have a gap). A point is kept while a curve kept ends there."""
    stray = _stray_nodes(gmsh)
    if len(stray) == 0:
        return False
    groups = gmsh.model.getPhysicalGroups()
    grouped = {(d, int(e)) for d, t in groups for e in gmsh.model.getEntitiesForPhysicalGroup(d, t)}

    def loose(entity) -> bool:
        # its own nodes all stray, and one at least of them or of its ends (a line from the body's
        # corner outwards goes, its end on the body stays: review)
        own = np.asarray(gmsh.model.mesh.getNodes(*entity, includeBoundary=False)[0])
        ends = np.asarray(gmsh.model.mesh.getNodes(*entity, includeBoundary=True)[0])
        return entity not in grouped and bool(np.isin(own, stray).all()) and bool(np.isin(ends, stray).any())

    curves = {(1, int(c)) for _, c in gmsh.model.getEntities(1) if loose((1, c))}
    points = [
        (0, int(p))
        for _, p in gmsh.model.getEntities(0)
        if loose((0, p)) and all((1, int(c)) in curves for c in gmsh.model.getAdjacencies(0, p)[0])
    ]
    clear = sorted(curves) + points
    if clear:
        gmsh.model.mesh.clear(clear)
    return bool(clear)


def _check_stray_nodes(gmsh, used: np.ndarray) -> None:
    """Refuse the nodes in no 2D element that dolfinx crashes on (a segfault in model_to_mesh, no
    message: a fresh user's Brazilian disc drawn with geo-kernel circle arcs, whose centre point gmsh
    meshes as a node of its own): those of a physical point group, and any that are numbered before
    an element's node. Numbered after them all, as gmsh's own renumbering leaves them, dolfinx drops
    them (review). read_mesh and mesh_from_script clear the ungrouped ones first."""
    stray = _stray_nodes(gmsh, used)
    if len(stray) == 0:
        return
    for dim, tag in gmsh.model.getPhysicalGroups(0):
        for point in gmsh.model.getEntitiesForPhysicalGroup(dim, tag):
            held = np.intersect1d(np.asarray(gmsh.model.mesh.getNodes(0, point)[0]), stray)
            if len(held):
                name = gmsh.model.getPhysicalName(dim, tag) or str(tag)
                x = gmsh.model.mesh.getNode(int(held[0]))[0][:2]
                raise MeshError(
                    f"physical point group '{name}' holds node {int(held[0])} at ({x[0]:.6g}, {x[1]:.6g}), "
                    "which belongs to no 2D element, and dolfinx crashes on it: remove the point from "
                    "the group (pdcouple reads no point groups), or put it on the surfaces' mesh"
                )
    if stray.min() > used.max():
        return
    x = gmsh.model.mesh.getNode(int(stray[0]))[0][:2]
    raise MeshError(
        f"{len(stray)} mesh node(s) belong to no 2D element, e.g. node {int(stray[0])} at "
        f"({x[0]:.6g}, {x[1]:.6g}) (the centre of a circle arc: gmsh meshes every point), numbered "
        "before the elements' nodes, and dolfinx crashes on them: clear their mesh "
        "(gmsh.model.mesh.clear([(0, point)]), then gmsh.model.mesh.renumberNodes()), or build the "
        "mesh with pdcouple.mesh_from_script or read it with pdcouple.read_mesh, which clear them"
    )


SESSION_OPTIONS = (  # the global options pdcouple.gmshtools sets: a caller's session gets its own back
    "Mesh.Algorithm",
    "Mesh.RecombinationAlgorithm",
    "Mesh.MeshSizeExtendFromBoundary",
    "Mesh.MeshSizeFromPoints",
    "Mesh.MeshSizeFromCurvature",
)


class _GmshSession:
    """gmsh as pdcouple found it on the meshing rank: started here (finalised at the end), or the
    caller's own session, left as it was. pdcouple builds in a model of its own and removes it, and
    any model its script added, at the end; the caller's current model is current again. (It built
    into the caller's current model, on top of its geometry, where gmsh aborted the process, and
    finalised the caller's session: a fresh user's notebook.)"""

    def __init__(self, gmsh):
        self.started = not _initialised(gmsh)
        if self.started:
            gmsh.initialize()
            gmsh.option.setNumber("General.Terminal", 0)
            self.current, self.models = None, []
        else:
            self.current, self.models = gmsh.model.getCurrent(), list(gmsh.model.list())
            self.options = {k: gmsh.option.getNumber(k) for k in SESSION_OPTIONS}
        gmsh.model.add("pdcouple")

    def close(self, gmsh) -> None:
        if self.started:
            gmsh.finalize()
            return
        for name in (Counter(gmsh.model.list()) - Counter(self.models)).elements():
            gmsh.model.setCurrent(name)
            gmsh.model.remove()
        gmsh.model.setCurrent(self.current)
        for k, v in self.options.items():  # Mesh.MeshSizeFromPoints = 0 had taken a caller's sizes
            gmsh.option.setNumber(k, v)
        # gmsh keeps the last synchronised model's bounding box, which bounds the element sizes: a
        # caller's unit square meshed with 2,449 nodes for 513 after pdcouple's 20 mm plate (review)
        gmsh.model.occ.synchronize()


def _on_root(comm, rank: int, work: Callable[[], None], what: str, sessions: list) -> None:
    """Run gmsh work on `rank` and raise its failure on every rank; the gmsh session it opened goes
    to `sessions` (for :func:`_finalize`, also after a failure)."""
    message = None
    if comm.rank == rank:
        try:
            import gmsh

            sessions.append(_GmshSession(gmsh))
            work()
        except Exception as err:  # noqa: BLE001 - reported to every rank below
            message = f"{what}: {err}"
    message = comm.bcast(message, root=rank)
    if message is not None:
        raise MeshError(message)


def _finalize(comm, rank: int, sessions: list) -> None:
    import gmsh

    if comm.rank == rank and sessions:
        try:
            sessions.pop().close(gmsh)
        except Exception:  # noqa: BLE001 - the caller's session changed meanwhile (its own script)
            pass


def _check_source(comm, rank: int, path: Path, missing: str) -> None:
    """`rank` is a rank of `comm`, and `path` a file there (only that rank reads it), on every rank."""
    if not (isinstance(rank, numbers.Integral) and 0 <= rank < comm.size):
        raise MeshError(f"rank = {rank!r}: the rank that reads the mesh must be one of 0..{comm.size - 1}")
    exists = comm.bcast(path.is_file() if comm.rank == rank else None, root=rank)
    raise_on_all(comm, None if exists else missing, MeshError)


def read_mesh(path: str | os.PathLike, comm: MPI.Comm, rank: int = 0) -> Domain:
    """Read a ``.msh`` file or mesh a ``.geo`` file with gmsh (on `rank`) and distribute it.

    Args:
        path: the file (the same on every rank; rank `rank` reads it).
        comm: the communicator the mesh is distributed over.
        rank: the rank that runs gmsh.
    """
    path = Path(path)
    _check_source(comm, rank, path, f"mesh file {str(path)!r} does not exist")
    if path.suffix.lower() == ".py":  # the same on every rank; other formats gmsh reads go to it
        raise MeshError(
            f"{str(path)!r} is a mesh script, not a mesh: pdcouple.mesh_from_script builds it (run "
            "standalone it writes a .msh)"
        )
    import gmsh

    def load():
        gmsh.model.add(path.stem)
        gmsh.merge(str(path))
        if path.suffix.lower() == ".geo":
            gmsh.model.mesh.generate(2)
        _clear_stray_points(gmsh)  # the tags' gap: renumbered below, messages keep the file's tags
        check_model(gmsh)
        tags.append(_renumbered(gmsh))
        if path.suffix.lower() != ".geo":
            empty.extend(_empty_surfaces(gmsh))

    tags, empty, sessions = [], [], []
    try:
        _on_root(comm, rank, load, f"cannot read {str(path)!r} as a mesh", sessions)
        file_tags = tags[0] if tags else None
        domain = from_gmsh_model(gmsh, comm, rank, source=str(path), _checked=True, _file_tags=file_tags)
    finally:
        _finalize(comm, rank, sessions)
    if empty:  # on the reading rank, after the last collective call
        warnings.warn(
            f"{str(path)!r}: gmsh surface(s) {', '.join(map(str, empty))} hold no elements and belong to "
            "no physical surface group, so that part of the body is not in the mesh: gmsh writes the "
            "elements of physical groups only (put every surface that is part of the body in a physical "
            "surface group; an unmeshed inclusion left as a hole is what you get)",
            PdcoupleWarning,
            stacklevel=2,
        )
    return domain


def mesh_from_script(script: str | os.PathLike, comm: MPI.Comm, rank: int = 0, **params) -> Domain:
    """Build a mesh with the ``build(gmsh, **params)`` function of a gmsh script.

    The scripts under ``meshes/`` author each geometry with the gmsh Python API;
    run standalone they write a ``.msh`` file instead.

    Args:
        script: the Python file defining ``build(gmsh, **params)``.
        comm: the communicator the mesh is distributed over.
        rank: the rank that runs gmsh.
        params: the script's parameters (``meshes/rectangle.py``: length, height, dx,
            pd_box, cell, ...).
    """
    script = Path(script)
    _check_source(comm, rank, script, f"mesh script {str(script)!r} not found")
    import gmsh

    def build():
        runpy.run_path(str(script))["build"](gmsh, **params)
        if _clear_stray_points(gmsh):
            gmsh.model.mesh.renumberNodes()
        check_model(gmsh)

    sessions = []
    try:
        _on_root(comm, rank, build, f"gmsh script {script.name} failed", sessions)
        source = f"{script.name} {params}" if params else script.name  # not "lpanel.py {}"
        return from_gmsh_model(gmsh, comm, rank, source=source, _checked=True)
    finally:
        _finalize(comm, rank, sessions)
