"""Rectangle [0, length] x [0, height] on a grid of spacing dx with a rectangular PD zone.

``pd_box``: ``(x0, y0, x1, y1)``, or a list of such boxes (a zone of several pieces, such
as the two sides of a hole), or ``None`` for a pure FEM mesh.

Used by the patch tests, the force-controlled plate and the bending case. With
``band=None`` the whole rectangle is one regular grid; with a band width, only
the PD box grown by the band is structured and the rest is unstructured
(triangles, or recombined quads for ``cell="quad"``).

``holes``: circles ``(x_c, y_c, radius)`` cut out of the plate, as staircases
of grid cells where they meet the structured grid (the PD box grown by the
band, or the whole plate without a band; :func:`pdcouple.gmshtools.staircase_circle`)
and as 64-sided polygons elsewhere.

Boundary curves: ``left``, ``right``, ``bottom``, ``top``, ``hole`` (all holes).
Surfaces: ``PD``, ``band``, ``outer``.

Standalone: ``python meshes/rectangle.py --length 0.06 --height 0.06 --dx 1e-3
--pd 0.03 0.01 0.05 0.03 -o square.msh``; ``--pd`` and ``--hole XC YC R`` may be repeated
(a plate with a hole and PD on both sides of it: ``--length 0.1 --height 0.1 --dx 5e-4
--pd 0.03 0.045 0.04 0.055 --pd 0.06 0.045 0.07 0.055 --band 0.003 --hole 0.05 0.05 0.01``).
"""

from __future__ import annotations

import argparse


def build(
    gmsh,
    length,
    height,
    dx,
    pd_box=None,
    band=None,
    cell="quad",
    diagonal="right",
    coarse=None,
    seed=0,
    growth=None,
    holes=(),
):
    import math

    from pdcouple.gmshtools import grid_body, rectangle_curves, staircase_circle

    outline = [(0.0, 0.0), (length, 0.0), (length, height), (0.0, height)]
    boxes = _boxes(pd_box)
    grid = (0.0, 0.0, length, height)
    if band is not None and boxes:  # grid_body's structured rectangle holds every box grown by the band
        x0, y0 = min(b[0] for b in boxes), min(b[1] for b in boxes)
        x1, y1 = max(b[2] for b in boxes), max(b[3] for b in boxes)
        grid = (x0 - band - dx, y0 - band - dx, x1 + band + dx, y1 + band + dx)
    polygons, curves = [], rectangle_curves((0.0, 0.0, length, height), 1e-6 * dx)
    for xc, yc, r in holes:
        meets_grid = xc + r > grid[0] and xc - r < grid[2] and yc + r > grid[1] and yc - r < grid[3]
        if meets_grid:
            polygons.append(staircase_circle((xc, yc), r, dx))
        else:
            angles = [2 * math.pi * k / 64 for k in range(64)]
            polygons.append([(xc + r * math.cos(t), yc + r * math.sin(t)) for t in angles])
    if holes:
        reach = [(xc, yc, r + 2 * dx) for xc, yc, r in holes]  # a staircase lies within a cell of it
        sides = dict(curves)  # a hole near the edge: the plate's sides stay theirs (review)
        curves["hole"] = lambda x, y: (
            not any(f(x, y) for f in sides.values())
            and any(math.hypot(x - xc, y - yc) < r for xc, yc, r in reach)
        )
    grid_body(
        gmsh,
        outline,
        dx,
        boxes,
        band,
        cell,
        diagonal,
        coarse,
        curves,
        seed=seed,
        growth=growth,
        holes=polygons,
    )


def _boxes(pd_box) -> list[tuple]:
    """The PD boxes of `pd_box`: None, one (x0, y0, x1, y1), or a list of them."""
    import numbers

    if pd_box is None:
        return []
    boxes = [pd_box] if all(isinstance(v, numbers.Real) for v in pd_box) else list(pd_box)
    for k, b in enumerate(boxes):
        if len(b) != 4 or not all(isinstance(v, numbers.Real) for v in b):
            raise ValueError(f"PD box {k} = {b!r} is not (x0, y0, x1, y1)")
    return [tuple(float(v) for v in b) for b in boxes]


if __name__ == "__main__":
    import gmsh

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--length", type=float, required=True)
    p.add_argument("--height", type=float, required=True)
    p.add_argument("--dx", type=float, required=True)
    p.add_argument("--pd", type=float, nargs=4, metavar=("X0", "Y0", "X1", "Y1"), action="append")
    p.add_argument("--hole", type=float, nargs=3, metavar=("XC", "YC", "R"), action="append", default=[])
    p.add_argument("--band", type=float)
    p.add_argument("--cell", choices=["quad", "tri"], default="quad")
    p.add_argument("--diagonal", choices=["right", "left", "alternate", "random"], default="right")
    p.add_argument("--coarse", type=float, help="largest element size outside the band (default: 10 dx)")
    p.add_argument("--growth", type=float, help="element size increase per unit distance from the band")
    p.add_argument("-o", "--output", default="rectangle.msh")
    a = p.parse_args()
    gmsh.initialize()
    gmsh.option.setNumber("General.Terminal", 0)  # its Info lines flooded the terminal
    args = (a.length, a.height, a.dx, a.pd, a.band, a.cell, a.diagonal, a.coarse)
    build(gmsh, *args, growth=a.growth, holes=a.hole)
    gmsh.write(a.output)
    gmsh.finalize()
