"""Rectangle [0, length] x [0, height] with an initial PD zone and a candidate region for it to grow in.

For adaptive runs (:mod:`pdcouple.adaptive`): the PD zone is a union of
rectangles (e.g. a strip along an initial crack and a box around its tip),
the candidate region another union of rectangles, both on the grid of spacing
dx. With ``band=None`` the whole rectangle is one regular grid; with a band
width, the PD and candidate boxes grown by the band are structured and the
rest is unstructured.

Surfaces: ``PD`` (initial PD zone), ``candidate`` (where it may grow, outside
the PD boxes), ``band``, ``outer``. Boundary curves: ``left``, ``right``,
``bottom``, ``top``.

Standalone: ``python meshes/adaptive_rectangle.py --length 0.06 --height 0.04 --dx 0.002
--pd 0.02 0.016 0.03 0.024 --candidate 0.0 0.01 0.05 0.03 -o adaptive.msh``.
"""

from __future__ import annotations

import argparse


def build(
    gmsh,
    length,
    height,
    dx,
    pd_boxes=(),
    candidate_boxes=(),
    band=None,
    cell="quad",
    diagonal="right",
    coarse=None,
    seed=0,
):
    from pdcouple.gmshtools import grid_body, rectangle_curves

    outline = [(0.0, 0.0), (length, 0.0), (length, height), (0.0, height)]
    grid_body(
        gmsh,
        outline,
        dx,
        [tuple(b) for b in pd_boxes],
        band,
        cell,
        diagonal,
        coarse,
        rectangle_curves((0.0, 0.0, length, height), 1e-6 * dx),
        seed=seed,
        candidate_boxes=[tuple(b) for b in candidate_boxes],
    )


if __name__ == "__main__":
    import gmsh

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--length", type=float, required=True)
    p.add_argument("--height", type=float, required=True)
    p.add_argument("--dx", type=float, required=True)
    p.add_argument("--pd", type=float, nargs=4, action="append", default=[], metavar=("X0", "Y0", "X1", "Y1"))
    p.add_argument(
        "--candidate", type=float, nargs=4, action="append", default=[], metavar=("X0", "Y0", "X1", "Y1")
    )
    p.add_argument("--band", type=float)
    p.add_argument("--cell", choices=["quad", "tri"], default="quad")
    p.add_argument("-o", "--output", default="adaptive.msh")
    a = p.parse_args()
    gmsh.initialize()
    gmsh.option.setNumber("General.Terminal", 0)  # its Info lines flooded the terminal
    build(gmsh, a.length, a.height, a.dx, a.pd, a.candidate, a.band, a.cell)
    gmsh.write(a.output)
    gmsh.finalize()
