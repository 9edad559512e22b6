"""A unit plate whose right edge is a circle arc, drawn with gmsh's geo kernel (a mesh script for
the bad-input tests): the arc's centre point is meshed as a node of its own that belongs to no
element (gmsh's renumbering makes it the last node, which dolfinx drops).

* ``renumber=False``: gmsh's renumbering off (``Mesh.Renumber`` 0): the centre, made first, is
  node 1, on which dolfinx crashed (a segfault);
* ``grouped_centre``: the centre point in a physical point group too (kept: refused);
* ``loose_curve``: a line away from the plate, in no group (its nodes in no element either);
* ``tail``: a line from the plate's corner (1, 1) outwards to (2, 2), in no group.
"""

from __future__ import annotations


def build(
    gmsh,
    dx: float = 0.1,
    grouped_centre: bool = False,
    loose_curve: bool = False,
    tail: bool = False,
    renumber: bool = True,
) -> None:
    geo = gmsh.model.geo
    gmsh.model.add("arc plate")
    centre = geo.addPoint(0.5, 0.5, 0.0, dx)
    p = [geo.addPoint(x, y, 0.0, dx) for x, y in ((0, 0), (1, 0), (1, 1), (0, 1))]
    bottom, top, left = geo.addLine(p[0], p[1]), geo.addLine(p[2], p[3]), geo.addLine(p[3], p[0])
    right = geo.addCircleArc(p[1], centre, p[2])
    if loose_curve:
        geo.addLine(geo.addPoint(2.0, 0.0, 0.0, dx), geo.addPoint(2.0, 1.0, 0.0, dx))
    if tail:
        geo.addLine(p[2], geo.addPoint(2.0, 2.0, 0.0, dx))
    surface = geo.addPlaneSurface([geo.addCurveLoop([bottom, right, top, left])])
    geo.synchronize()
    gmsh.model.setPhysicalName(2, gmsh.model.addPhysicalGroup(2, [surface]), "body")
    for name, curve in (("left", left), ("right", right), ("bottom", bottom), ("top", top)):
        gmsh.model.setPhysicalName(1, gmsh.model.addPhysicalGroup(1, [curve]), name)
    if grouped_centre:
        gmsh.model.addPhysicalGroup(0, [centre])
    gmsh.option.setNumber("Mesh.Renumber", int(renumber))
    gmsh.model.mesh.generate(2)
