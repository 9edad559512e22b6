"""gmsh builders of meshes that pdcouple must refuse, for the bad-input tests.

Used as a mesh script: ``pdc.mesh_from_script("tests/bad_meshes.py", comm, kind=...)``.
Every mesh is the rectangle [0, length] x [0, height] with boundary curves
``left``, ``right``, ``bottom``, ``top`` and a physical surface ``PD``:

* ``perturbed``: one grid, one PD node moved off the grid by 0.2 dx;
* ``unstructured``: unstructured triangles everywhere, all PD;
* ``two_dx``: a PD box of two blocks, the right one with spacing 2 dx along x;
* ``coarse_band``: PD strip on the grid, band left and right with spacing 2 dx
  along x (its nodes lie on the PD grid, but every other grid position is
  missing: incomplete families);
* ``mixed``: quadrilaterals on the left half, triangles on the right;
* ``no_groups``: a meshed rectangle without any physical group;
* ``untagged``: two surfaces, only the left one in a physical group;
* ``quadratic``: one grid of 6-node triangles;
* ``rotated``: one regular grid of quadrilaterals, all PD, rotated by 30 degrees;
* ``xz_plane``: the same grid turned into the x-z plane (about the x axis);
* ``slanted``: ``grid_body`` with an outline edge at 45 degrees through the PD box's band;
* ``repeated_vertex``: ``grid_body`` with the first outline vertex repeated at the end;
* ``two_surface_groups``: the ``PD`` surface also in a group ``plate``;
* ``two_curve_groups``: the ``left`` and ``right`` curves also in a group ``edges``;
* ``interior_curve``: two PD blocks side by side, the curve between them in a group ``mid``
  (a valid mesh: a traction there is what is refused);
* ``twice_in_group``: the ``left`` curve listed twice in its group (valid: gmsh's API keeps the
  duplicate, a .geo file drops it).
"""

from __future__ import annotations

KINDS = (
    "perturbed",
    "unstructured",
    "two_dx",
    "coarse_band",
    "mixed",
    "no_groups",
    "untagged",
    "quadratic",
    "rotated",
    "xz_plane",
    "slanted",
    "repeated_vertex",
    "two_surface_groups",
    "two_curve_groups",
    "interior_curve",
    "twice_in_group",
)


def build(gmsh, kind, length=0.012, height=0.008, dx=1e-3):
    if kind not in KINDS:
        raise ValueError(f"unknown kind {kind!r}")
    if kind == "perturbed":
        return _perturbed(gmsh, length, height, dx)
    if kind == "unstructured":
        return _unstructured(gmsh, length, height, dx)
    if kind in ("rotated", "xz_plane"):
        return _rotated(gmsh, length, height, dx, about_x=kind == "xz_plane")
    if kind in ("slanted", "repeated_vertex"):
        return _outline(gmsh, kind, length, height, dx)
    x0, x1 = (length / 3, 2 * length / 3)
    if kind == "two_dx":
        blocks = [((0.0, 0.5 * length), dx, "PD", True), ((0.5 * length, length), 2 * dx, "PD", True)]
    elif kind == "coarse_band":
        blocks = [
            ((0.0, x0), 2 * dx, "band", True),
            ((x0, x1), dx, "PD", True),
            ((x1, length), 2 * dx, "band", True),
        ]
    elif kind == "mixed":
        blocks = [((0.0, 0.5 * length), dx, "PD", True), ((0.5 * length, length), dx, "PD", False)]
    elif kind == "untagged":
        blocks = [((0.0, 0.5 * length), dx, "PD", True), ((0.5 * length, length), dx, None, True)]
    elif kind == "quadratic":
        blocks = [((0.0, length), dx, "PD", False)]
    elif kind == "interior_curve":
        blocks = [((0.0, 0.5 * length), dx, "PD", True), ((0.5 * length, length), dx, "PD", True)]
    elif kind in ("two_surface_groups", "two_curve_groups", "twice_in_group"):
        blocks = [((0.0, length), dx, "PD", True)]
    else:  # no_groups
        blocks = [((0.0, length), dx, None, True)]
    _blocks(gmsh, blocks, height, dx, tag_curves=kind != "no_groups")
    if kind == "interior_curve":
        mid = [c for _, c in gmsh.model.getEntities(1) if _is_at_x(gmsh, c, 0.5 * length)]
        gmsh.model.setPhysicalName(1, gmsh.model.addPhysicalGroup(1, mid), "mid")
    if kind == "twice_in_group":
        (left,) = [
            t for d, t in gmsh.model.getPhysicalGroups(1) if gmsh.model.getPhysicalName(d, t) == "left"
        ]
        curves = [int(c) for c in gmsh.model.getEntitiesForPhysicalGroup(1, left)]
        gmsh.model.removePhysicalGroups([(1, left)])
        gmsh.model.setPhysicalName(1, gmsh.model.addPhysicalGroup(1, curves + curves), "left")
    if kind == "two_surface_groups":
        gmsh.model.setPhysicalName(
            2, gmsh.model.addPhysicalGroup(2, [s for _, s in gmsh.model.getEntities(2)]), "plate"
        )
    if kind == "two_curve_groups":
        sides = {
            gmsh.model.getPhysicalName(d, t): gmsh.model.getEntitiesForPhysicalGroup(d, t)
            for d, t in gmsh.model.getPhysicalGroups(1)
        }
        edges = [int(c) for c in (*sides["left"], *sides["right"])]
        gmsh.model.setPhysicalName(1, gmsh.model.addPhysicalGroup(1, edges), "edges")
    if kind == "quadratic":
        gmsh.model.mesh.setOrder(2)


def _blocks(gmsh, blocks, height, dy, tag_curves=True):
    """Side-by-side transfinite blocks: ((xa, xb), spacing along x, group, quads?)."""
    occ = gmsh.model.occ
    tags = [occ.addRectangle(xa, 0.0, 0.0, xb - xa, height) for (xa, xb), *_ in blocks]
    if len(tags) > 1:
        _, out = occ.fragment([(2, tags[0])], [(2, t) for t in tags[1:]])
        tags = [m[0][1] for m in out]
    occ.synchronize()
    mesh = gmsh.model.mesh
    for tag, (_, hx, _, quads) in zip(tags, blocks, strict=True):
        for _, c in gmsh.model.getBoundary([(2, tag)], oriented=False):
            bb = gmsh.model.getBoundingBox(1, c)
            horizontal = bb[3] - bb[0] > bb[4] - bb[1]
            n = round((bb[3] - bb[0]) / hx) if horizontal else round((bb[4] - bb[1]) / dy)
            mesh.setTransfiniteCurve(c, n + 1)
        mesh.setTransfiniteSurface(tag)
        if quads:
            mesh.setRecombine(2, tag)
    mesh.generate(2)
    groups = {}
    for tag, (_, _, name, _) in zip(tags, blocks, strict=True):
        if name:
            groups.setdefault(name, []).append(tag)
    for name, members in groups.items():
        gmsh.model.setPhysicalName(2, gmsh.model.addPhysicalGroup(2, members), name)
    if tag_curves:
        _name_sides(gmsh, (0.0, 0.0, max(b[0][1] for b in blocks), height))


def _is_at_x(gmsh, curve: int, x: float) -> bool:
    """Whether `curve` is the vertical line at x."""
    bb = gmsh.model.getBoundingBox(1, curve)
    tol = 1e-6  # gmsh pads bounding boxes by 1e-7
    return abs(bb[0] - x) < tol and abs(bb[3] - x) < tol


def _name_sides(gmsh, box):
    from pdcouple.gmshtools import _name_curves, rectangle_curves

    _name_curves(gmsh, rectangle_curves(box, 1e-9))


def _perturbed(gmsh, length, height, dx):
    from pdcouple.gmshtools import grid_body, rectangle_curves

    box = (0.0, 0.0, length, height)
    outline = [(0.0, 0.0), (length, 0.0), (length, height), (0.0, height)]
    grid_body(gmsh, outline, dx, [box], None, "quad", curves=rectangle_curves(box, 1e-9))
    tags, coords, _ = gmsh.model.mesh.getNodes(2, -1, includeBoundary=False, returnParametricCoord=False)
    xy = coords.reshape(-1, 3)
    k = int(((xy[:, 0] - 0.5 * length) ** 2 + (xy[:, 1] - 0.5 * height) ** 2).argmin())
    gmsh.model.mesh.setNode(int(tags[k]), [xy[k, 0] + 0.2 * dx, xy[k, 1], 0.0], [])


def _outline(gmsh, kind, length, height, dx):
    from pdcouple.gmshtools import grid_body

    box = (length / 3, height / 4, 2 * length / 3, 3 * height / 4)  # on the grid
    if kind == "slanted":  # the top-left corner cut at 45 degrees, through the band
        outline = [(0.0, 0.0), (length, 0.0), (length, height), (0.5 * length, height), (0.0, 0.5 * height)]
    else:
        outline = [(0.0, 0.0), (length, 0.0), (length, height), (0.0, height), (0.0, 0.0)]
    grid_body(gmsh, outline, dx, [box], 2 * dx, "tri")


def _unstructured(gmsh, length, height, dx):
    occ = gmsh.model.occ
    s = occ.addRectangle(0.0, 0.0, 0.0, length, height)
    occ.synchronize()
    gmsh.option.setNumber("Mesh.MeshSizeMin", dx)
    gmsh.option.setNumber("Mesh.MeshSizeMax", dx)
    gmsh.model.mesh.generate(2)
    gmsh.model.setPhysicalName(2, gmsh.model.addPhysicalGroup(2, [s]), "PD")
    _name_sides(gmsh, (0.0, 0.0, length, height))


def _rotated(gmsh, length, height, dx, about_x=False):
    import math

    occ = gmsh.model.occ
    s = occ.addRectangle(0.0, 0.0, 0.0, length, height)
    if about_x:
        occ.rotate([(2, s)], 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, math.pi / 2)
    else:
        occ.rotate([(2, s)], 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, math.pi / 6)
    occ.synchronize()
    mesh = gmsh.model.mesh
    for _, c in gmsh.model.getBoundary([(2, s)], oriented=False):
        mesh.setTransfiniteCurve(c, round(gmsh.model.occ.getMass(1, c) / dx) + 1)
    mesh.setTransfiniteSurface(s)
    mesh.setRecombine(2, s)
    mesh.generate(2)
    gmsh.model.setPhysicalName(2, gmsh.model.addPhysicalGroup(2, [s]), "PD")
