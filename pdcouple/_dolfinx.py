"""Every call whose spelling depends on the installed dolfinx version.

pdcouple is written against dolfinx 0.5.2 (Debian 12). Nothing else in the
package touches a dolfinx name that changed between 0.5 and 0.9+, so moving to
a newer dolfinx means editing this module only. Each function notes the newer
spelling where it differs.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading

import dolfinx
import dolfinx.cpp
import dolfinx.fem
import dolfinx.fem.petsc
import dolfinx.io
import dolfinx.mesh
import numpy as np
import ufl
from dolfinx.io import gmshio
from petsc4py import PETSc

VERSION = dolfinx.__version__
# FFCx (imported with dolfinx) routes every warning of the process into logging, printed as
# "WARNING:py.warnings:file:line: ..." with the source line: Python's own printing comes back
logging.captureWarnings(False)


def _python_sigint_back() -> None:
    """Put back the SIGINT handler that importing gmsh (through gmshio) replaced.

    gmsh 4.8 sets SIGINT to the system default when imported and restores the
    previous handler only in ``gmsh.finalize()``, which runs on the rank that
    meshed: Ctrl-C killed the other ranks (and any process before its first
    mesh) without Python's KeyboardInterrupt, so without the run's message.
    A Ctrl-C during meshing now waits until gmsh returns.
    """
    import gmsh

    previous = getattr(gmsh, "oldsig", None)
    if previous is None or threading.current_thread() is not threading.main_thread():
        return
    if signal.getsignal(signal.SIGINT) is signal.SIG_DFL:  # gmsh's; a handler set since stays
        signal.signal(signal.SIGINT, previous)


_python_sigint_back()

Mesh = dolfinx.mesh.Mesh
Function = dolfinx.fem.Function
FunctionSpace = dolfinx.fem.FunctionSpace
Constant = dolfinx.fem.Constant


# --- meshes -------------------------------------------------------------------------
def model_to_mesh(model, comm, rank: int = 0):
    """Distribute the gmsh model living on `rank`: (mesh, cell_tags, facet_tags)."""
    return gmshio.model_to_mesh(model, comm, rank, gdim=2)


def create_mesh(comm, cells: np.ndarray, x: np.ndarray, cell: str) -> Mesh:
    """Mesh from cell-vertex arrays given on every rank (empty where not owned)."""
    element = ufl.VectorElement("Lagrange", cell, 1)  # 0.9+: basix.ufl.element
    return dolfinx.mesh.create_mesh(comm, cells, x, ufl.Mesh(element))


def cell_name(mesh: Mesh) -> str:
    return mesh.topology.cell_type.name  # "triangle" | "quadrilateral"


def num_owned(mesh: Mesh, dim: int) -> int:
    mesh.topology.create_entities(dim)
    return mesh.topology.index_map(dim).size_local


def num_local(mesh: Mesh, dim: int) -> int:
    mesh.topology.create_entities(dim)
    imap = mesh.topology.index_map(dim)
    return imap.size_local + imap.num_ghosts


def connectivity(mesh: Mesh, d0: int, d1: int) -> np.ndarray:
    """Entity-to-entity connectivity of fixed width as a 2D array."""
    mesh.topology.create_connectivity(d0, d1)
    adj = mesh.topology.connectivity(d0, d1)
    n = num_local(mesh, d0)
    width = len(adj.links(0)) if n else 0
    return adj.array.reshape(n, width)


def boundary_facets(mesh: Mesh) -> np.ndarray:
    """Local indices of the facets on the boundary of the whole (distributed) mesh."""
    return dolfinx.mesh.locate_entities_boundary(mesh, 1, lambda x: np.full(x.shape[1], True))


def meshtags(mesh: Mesh, dim: int, entities: np.ndarray, values: np.ndarray):
    order = np.argsort(entities)
    return dolfinx.mesh.meshtags(mesh, dim, entities[order].astype(np.int32), values[order].astype(np.int32))


def tag_arrays(tags) -> tuple[np.ndarray, np.ndarray]:
    """(entity indices, values) of a MeshTags object."""
    return np.asarray(tags.indices), np.asarray(tags.values)


# --- spaces and dofs ----------------------------------------------------------------
@contextlib.contextmanager
def _quiet_jit():
    """Keep the JIT's compiler log out of the output (elements and forms are compiled once).

    FFCx's C compile goes through distutils, which sets the root logger to INFO
    (its handler comes from ``logging.basicConfig()`` in ``ffcx/__init__``): every
    first compile printed ``INFO:root:`` lines with gcc command lines, and the root
    logger stayed at INFO afterwards (fresh user).
    """
    root, disabled = logging.getLogger(), logging.root.manager.disable
    level = root.level
    logging.disable(logging.INFO)
    try:
        yield
    finally:
        logging.disable(disabled)
        root.setLevel(level)


def vector_space(mesh: Mesh) -> FunctionSpace:
    with _quiet_jit():
        return dolfinx.fem.VectorFunctionSpace(
            mesh, ("CG", 1)
        )  # 0.9+: functionspace(mesh, ("Lagrange", 1, (2,)))


def scalar_space(mesh: Mesh) -> FunctionSpace:
    with _quiet_jit():
        return dolfinx.fem.FunctionSpace(mesh, ("CG", 1))


def cell_space(mesh: Mesh) -> FunctionSpace:
    with _quiet_jit():
        return dolfinx.fem.FunctionSpace(mesh, ("DG", 0))


def cell_dofs(V: FunctionSpace) -> np.ndarray:
    """(num_local_cells, dofs_per_cell) block dofs; for P1/Q1 column k is vertex k."""
    arr = V.dofmap.list.array  # 0.9+: V.dofmap.list is already a 2D array
    n = num_local(V.mesh, V.mesh.topology.dim)
    return arr.reshape(n, -1)


def dof_coordinates(V: FunctionSpace) -> np.ndarray:
    """(n_local, 2) coordinates of the P1/Q1 nodes as the mesh holds them (its geometry nodes,
    through the two dofmaps, whose column k is vertex k): the same bits on any partition.
    ``tabulate_dof_coordinates`` evaluates them cell by cell, and the last bits then depended on
    which cells a rank held (51 of a mesh's nodes off by up to 7e-18, dx 1 ulp apart on 3 ranks)."""
    cells = cell_dofs(V)
    imap = V.dofmap.index_map
    x = np.empty((imap.size_local + imap.num_ghosts, 2))
    x[cells.ravel()] = geometry_x(V.mesh)[geometry_dofmap(V.mesh, len(cells)).ravel()]
    return x


def index_map(V: FunctionSpace):
    return V.dofmap.index_map


def function_vector(u: Function) -> PETSc.Vec:
    return u.vector  # 0.9+: u.x.petsc_vec


def release(u: Function) -> None:
    """Destroy the PETSc vector that wraps ``u``'s values, if one was made (0.5: nothing else does;
    0.9+: ``u.x.petsc_vec`` is destroyed with its ``la.Vector``). Its values stay readable."""
    if u._petsc_x is not None:
        u._petsc_x.destroy()
        u._petsc_x = None


def collect_garbage(comm) -> None:
    """Destroy the PETSc objects of `comm` that Python dropped without destroying (collective).

    petsc4py (3.18+) only queues the objects of a parallel communicator that are
    garbage-collected, so as not to destroy them in an order that differs by rank.
    """
    PETSc.garbage_cleanup(comm)


def function_array(u: Function) -> np.ndarray:
    return u.x.array


def scatter_forward(u: Function) -> None:
    u.x.scatter_forward()
    u.vector.stateIncrease()


def assign(u: Function, values: np.ndarray, rows=slice(None)) -> None:
    """``u``'s local values at `rows` = `values`.

    Writing the array alone leaves PETSc's cached norms of ``u.vector`` in place:
    after a restore, ``u.vector.norm()`` gave the norm of the state before it.
    """
    u.x.array[rows] = values
    u.vector.stateIncrease()


def new_index_map(comm, local_size: int, ghosts: np.ndarray, owners: np.ndarray):
    """Index map with explicit ghosts (e.g. bond-family nodes owned elsewhere)."""
    return dolfinx.cpp.common.IndexMap(
        comm, local_size, np.asarray(ghosts, dtype=np.int64), np.asarray(owners, dtype=np.int32)
    )


def ghosted_vector(imap, bs: int) -> PETSc.Vec:
    return dolfinx.cpp.la.petsc.create_vector(imap, bs)


# --- forms, patterns, matrices ------------------------------------------------------
def form(expr):
    with _quiet_jit():
        return dolfinx.fem.form(expr)


def measure(kind: str, mesh: Mesh, tags=None):
    return ufl.Measure(kind, domain=mesh, subdomain_data=tags)


def empty_pattern(comm, imap, bs: int):
    return dolfinx.cpp.la.SparsityPattern(comm, [imap, imap], [bs, bs])


def finalize_pattern(pattern) -> None:
    pattern.assemble()  # 0.9+: pattern.finalize()


def matrix_from_pattern(comm, pattern) -> PETSc.Mat:
    return dolfinx.cpp.la.petsc.create_matrix(comm, pattern)


def form_pattern(a) -> tuple[np.ndarray, np.ndarray]:
    """Element couplings of a bilinear form: block CSR (offsets, global columns) of the owned rows.

    dolfinx builds and communicates the pattern (rows of ghost nodes go to
    their owners); columns are global node numbers, not sorted within a row.
    """
    pattern = dolfinx.fem.create_sparsity_pattern(a)
    pattern.assemble()  # 0.9+: finalize()
    graph = pattern.graph  # 0.9+: (columns, offsets) arrays
    n_owned = pattern.index_map(0).size_local
    offsets = np.asarray(graph.offsets[: n_owned + 1], dtype=np.int64)
    local = np.asarray(graph.array[: offsets[-1]], dtype=np.int32)
    return offsets, pattern.column_index_map().local_to_global(local).astype(np.int64)


def matrix_from_csr(comm, ptr: np.ndarray, cols: np.ndarray, n_global: int, blocks: np.ndarray, bs: int):
    """AIJ matrix holding every entry of a scalar CSR (as zeros), ready for dolfinx assembly.

    Args:
        ptr, cols: CSR of the owned rows (sorted global columns within rows).
        n_global: global number of rows (= columns).
        blocks: global block index of every local block (owned, then ghosts):
            the local-to-global map dolfinx assembles through
            (``MatSetValuesBlockedLocal``).
        bs: block size.
    """
    A = PETSc.Mat().create(comm)
    A.setSizes(((len(ptr) - 1, n_global), (len(ptr) - 1, n_global)), bsize=bs)
    A.setType(PETSc.Mat.Type.AIJ)
    A.setPreallocationCSR((np.asarray(ptr, dtype=PETSc.IntType), np.asarray(cols, dtype=PETSc.IntType)))
    lgmap = PETSc.LGMap().create(np.asarray(blocks, dtype=PETSc.IntType), bsize=bs, comm=comm)
    A.setLGMap(lgmap, lgmap)
    lgmap.destroy()
    A.setOption(PETSc.Mat.Option.NEW_NONZERO_LOCATION_ERR, True)
    A.assemble()
    return A


def matrix_for_form(a) -> PETSc.Mat:
    return dolfinx.fem.petsc.create_matrix(a)


def assemble_matrix(A: PETSc.Mat, a) -> None:
    """Add the form's element matrices into A (no final assembly, no BCs)."""
    dolfinx.fem.petsc.assemble_matrix(A, a)


def assemble_vector(b: PETSc.Vec, L) -> None:
    dolfinx.fem.petsc.assemble_vector(b, L)


def vector_for_form(L) -> PETSc.Vec:
    return dolfinx.fem.petsc.create_vector(L)


# --- files --------------------------------------------------------------------------
def xdmf_file(comm, path: str, mode: str = "w"):
    return dolfinx.io.XDMFFile(comm, str(path), mode)


def geometry_dofmap(mesh, n_cells: int) -> np.ndarray:
    """(n_cells, nodes per cell) geometry nodes of the local cells; column k is vertex k."""
    return mesh.geometry.dofmap.array.reshape(n_cells, -1)  # 0.9+: mesh.geometry.dofmap (2D)


def geometry_x(mesh) -> np.ndarray:
    """(n, 2) coordinates of the local geometry nodes, owned first."""
    return mesh.geometry.x[:, :2]


def geometry_range(mesh) -> tuple[int, int, int]:
    """(first, end, total) of this rank's owned geometry nodes in the order write_mesh stores them."""
    imap = mesh.geometry.index_map()
    first, end = imap.local_range
    return int(first), int(end), int(imap.size_global)


def cell_range(mesh) -> tuple[int, int, int]:
    """(first, end, total) of this rank's owned cells in the order write_mesh stores them."""
    imap = mesh.topology.index_map(mesh.topology.dim)
    first, end = imap.local_range
    return int(first), int(end), int(imap.size_global)


def input_node_index(mesh, cells: np.ndarray) -> np.ndarray:
    """Index of every local node in the mesh file (independent of the partition)."""
    geo = geometry_dofmap(mesh, len(cells))
    original = np.asarray(mesh.geometry.input_global_indices, dtype=np.int64)
    out = np.empty(int(cells.max()) + 1 if cells.size else 0, dtype=np.int64)
    out[cells.ravel()] = original[geo.ravel()]
    return out


def xdmf_write_mesh(file, mesh: Mesh) -> None:
    file.write_mesh(mesh)


def xdmf_mesh_parts(path) -> list:
    """The ``Topology`` and ``Geometry`` elements of the mesh that :func:`xdmf_write_mesh` wrote to
    `path`, as ``xml.etree`` elements, with every ``DataItem``'s number type stated (0.5 leaves it
    out: readers then assume 4-byte floats)."""
    import xml.etree.ElementTree as ET

    grid = ET.parse(path).getroot().find("Domain/Grid")
    parts = [grid.find("Topology"), grid.find("Geometry")]
    for item in grid.iter("DataItem"):
        if "NumberType" not in item.attrib:
            item.set("NumberType", "Float")
            item.set("Precision", "8")
    return parts


def named_function(V: FunctionSpace, name: str) -> Function:
    u = Function(V)
    u.name = name
    return u


def scalar_node_map(V: FunctionSpace) -> tuple[FunctionSpace, np.ndarray]:
    """Scalar P1/Q1 space of V's mesh and, per local scalar dof, its node of V."""
    S, parent = V.sub(0).collapse()  # parent dofs are unrolled: 2 * node + component
    return S, np.asarray(parent, dtype=np.int64) // V.dofmap.index_map_bs


def interpolate(target: Function, source: Function) -> None:
    target.interpolate(source)


def same_space(u: Function, V: FunctionSpace) -> bool:
    return u.function_space == V
