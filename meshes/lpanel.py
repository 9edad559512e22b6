"""L-shaped panel (Winkler 2001): the square [0, 0.5]^2 m minus the quadrant [0.25, 0.5] x [0, 0.25].

The re-entrant corner is at (0.25, 0.25); the lower face of the horizontal leg
is y = 0.25, 0.25 <= x <= 0.5. With ``pd_box`` the PD zone is that rectangle
(clipped to the panel), structured on the grid of spacing ``dx`` together with
a band ``band`` wide around it; the rest of the panel is unstructured, from
``dx`` at the band to ``coarse`` (growing by ``growth`` per unit distance, see
:func:`pdcouple.gmshtools.grid_body`). Without ``pd_box`` the whole panel is one
regular grid (pure PD or FEM reference).

``patch=(x_c, width)`` puts outline vertices at x_c - width/2, x_c, x_c + width/2
on the lower face y = 0.25 (so nodes lie exactly at the ends of the loading
patch) and refines the unstructured mesh there to ``patch_size`` (default
min(dx, width / 4)); ``width = 0`` puts one vertex at x_c (a point load). The
vertices must lie on the grid if the patch is in the structured region (always
the case without ``pd_box``, where the patch is not needed).

Boundary curves: ``support`` (bottom of the vertical leg, y = 0), ``ledge``
(lower face of the horizontal leg, y = 0.25), ``patch`` (the part of the
ledge under the loading patch), ``left``, ``top``, ``right``, ``inner``
(x = 0.25, y < 0.25). Surfaces: ``PD``, ``band``, ``outer``; with ``candidate_box``
(a rectangle on the grid where an adaptive PD zone may grow, structured with
its band too) also ``candidate``.

Standalone: ``python meshes/lpanel.py --dx 5e-3 --pd 0 0.2 0.28 0.35 --band 0.015
--patch 0.47 0.02 -o lpanel.msh``.
"""

from __future__ import annotations

import argparse

SIZE = 0.5
CORNER = (0.25, 0.25)


def outline(patch=None) -> list[tuple[float, float]]:
    """Counter-clockwise outline, with the patch vertices on the ledge if given."""
    a, c = SIZE, CORNER
    ledge = []
    if patch is not None:
        xc, w = patch
        ledge = [(xc - 0.5 * w, c[1]), (xc, c[1]), (xc + 0.5 * w, c[1])] if w > 0 else [(xc, c[1])]
    return [(0.0, 0.0), (c[0], 0.0), c, *ledge, (a, c[1]), (a, a), (0.0, a)]


def curves(tol: float, patch=None) -> dict:
    c = CORNER

    def on_patch(x, y):
        return patch is not None and abs(y - c[1]) < tol and abs(x - patch[0]) < 0.5 * patch[1] - tol

    return {
        "support": lambda x, y: abs(y) < tol and x < c[0],
        "ledge": lambda x, y: abs(y - c[1]) < tol and x > c[0] and not on_patch(x, y),
        "patch": on_patch,
        "left": lambda x, y: abs(x) < tol,
        "top": lambda x, y: abs(y - SIZE) < tol,
        "right": lambda x, y: abs(x - SIZE) < tol,
        "inner": lambda x, y: abs(x - c[0]) < tol and y < c[1],
    }


def build(
    gmsh,
    dx,
    pd_box=None,
    band=None,
    cell="tri",
    diagonal="right",
    coarse=None,
    patch=None,
    patch_size=None,
    candidate_box=None,
    growth=None,
):
    from pdcouple.gmshtools import grid_body

    refine = ()
    if patch is not None and pd_box is not None:
        size = patch_size or (min(dx, 0.25 * patch[1]) if patch[1] > 0 else dx)
        refine = [(patch[0], CORNER[1], size)]
    grid_body(
        gmsh,
        outline(patch),
        dx,
        [tuple(pd_box)] if pd_box is not None else [],
        band if pd_box is not None else None,
        cell,
        diagonal,
        coarse,
        curves(1e-6 * dx, patch),
        refine=refine,
        candidate_boxes=[tuple(candidate_box)] if candidate_box is not None else (),
        growth=growth,
    )


if __name__ == "__main__":
    import gmsh

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dx", type=float, required=True)
    p.add_argument("--pd", type=float, nargs=4, metavar=("X0", "Y0", "X1", "Y1"))
    p.add_argument("--band", type=float)
    p.add_argument("--cell", choices=["quad", "tri"], default="tri")
    p.add_argument("--coarse", type=float)
    p.add_argument("--growth", type=float)
    p.add_argument("--patch", type=float, nargs=2, metavar=("XC", "WIDTH"))
    p.add_argument("-o", "--output", default="lpanel.msh")
    a = p.parse_args()
    gmsh.initialize()
    gmsh.option.setNumber("General.Terminal", 0)  # its Info lines flooded the terminal
    build(gmsh, a.dx, a.pd, a.band, a.cell, coarse=a.coarse, patch=a.patch, growth=a.growth)
    gmsh.write(a.output)
    gmsh.finalize()
