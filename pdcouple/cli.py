"""Command line: ``python -m pdcouple inspect MESH.msh`` (also under mpirun).

``inspect`` builds the coupled model of a mesh exactly as a solver would
(node labels, PD grid, families with their completeness check) and reports
what a run on it will hold: node, PD node, element and bond counts, the grid
spacing found in the PD zone, the matrix size and the memory of the matrix and
of its MUMPS LU factors. A mesh the solver would refuse prints the solver's
error and exits with status 1.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .errors import PdcoupleError
from .figure import check_size
from .geometry import LENGTH_UNITS
from .nodes import _fmt
from .runner import refuse_inapplicable

PLACEHOLDER = "inspection uses a placeholder material E = 1, nu = 1/3 (check_poisson=False): counts, "
PLACEHOLDER += "sizes and the family check do not depend on it"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m pdcouple", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command")
    p = sub.add_parser(
        "inspect",
        help="counts, grid, family check, matrix size and memory of a mesh",
        description="Build the coupled model of a gmsh mesh and report what a run on it holds. "
        + PLACEHOLDER,
        epilog="Example: python -m pdcouple inspect plate.msh --picture model.png --node 2.3e-4 2.25e-4",
    )
    p.add_argument("mesh", help="gmsh .msh (or .geo) file with physical groups")
    p.add_argument(
        "--pd-tag",
        default="PD",
        help="physical surface group(s) of the PD zone, comma separated; 'all' = pure PD, 'none' = pure FEM "
        "(default: PD)",
    )
    p.add_argument(
        "--horizon-factor", type=float, default=3.0, metavar="M", help="horizon = M dx (default 3)"
    )
    p.add_argument(
        "--partial-volume",
        default="exact",
        choices=["exact", "linear", "none"],
        help="partial-volume rule (default exact)",
    )
    p.add_argument(
        "--length-unit",
        default="m",
        choices=list(LENGTH_UNITS),
        help="the unit of the mesh's coordinates, for the labels (default m)",
    )
    p.add_argument("--picture", metavar="PNG", help="also draw the model (elements, PD nodes, one family)")
    p.add_argument(
        "--node",
        type=float,
        nargs=2,
        metavar=("X", "Y"),
        help="show the family of the PD node closest to X Y",
    )
    p.add_argument(
        "--size", type=int, nargs=2, default=(1800, 800), metavar=("W", "H"), help="picture size in pixels"
    )
    p.add_argument(
        "--no-factor",
        action="store_true",
        help="estimate the LU memory from a formula instead of a trial MUMPS factorization",
    )
    p.set_defaults(command_parser=p)  # its defaults tell which options were given
    return parser


def main(argv: Sequence[str] | None, comm) -> int:
    """Run the command line on `comm`; returns the exit status (the same on every rank)."""
    args = build_parser().parse_args(argv)
    if args.command != "inspect":
        if comm.rank == 0:
            build_parser().print_help()
        return 2
    drawn = "with --picture"
    refuse_inapplicable(
        args.command_parser, args, [("node", args.picture, drawn), ("size", args.picture, drawn)]
    )
    try:
        return inspect(args, comm)
    except PdcoupleError as err:  # raised on every rank together
        if comm.rank == 0:
            print(f"error: {err}", file=sys.stderr, flush=True)
        return 1


def _pd_zone(tag: str):
    if tag.lower() == "none":
        return None
    if tag.lower() == "all":
        return "all"
    names = [t.strip() for t in tag.split(",") if t.strip()]
    return names[0] if len(names) == 1 else names


def inspect(args, comm) -> int:
    """Build the model of ``args.mesh`` and print the report on rank 0."""
    from . import CoupledModel, Material, read_mesh

    out = _Printer(comm)
    if args.picture:  # before the report, not after it (a raw traceback there, third fresh user)
        try:
            check_size(args.size)
        except ValueError as err:
            raise PdcoupleError(f"--size: {err}") from None
        if Path(args.picture).suffix.lower() != ".png":  # it wrote PNG data under a .jpg name
            raise PdcoupleError(f"--picture {args.picture}: the picture is a PNG; give a .png file name")
    domain = read_mesh(args.mesh, comm)
    out(f"pdcouple inspect: {args.mesh} on {comm.size} rank(s)")
    out.row("physical surfaces", _groups(domain.cell_groups))
    out.row("physical curves", _groups(domain.facet_groups))
    model = CoupledModel(
        domain,
        Material(1.0, 1.0 / 3.0),
        pd_zone=_pd_zone(args.pd_tag),
        horizon_factor=args.horizon_factor,
        partial_volume=args.partial_volume,
        check_poisson=False,
        length_unit=args.length_unit,
    )
    report = model_report(model)
    s = report["summary"]
    out.row("nodes", f"{s['n_nodes']} ({s['n_pd_nodes']} PD, {s['n_nodes'] - s['n_pd_nodes']} FEM)")
    k = report["elements"]
    out.row(
        "elements",
        f"{s['n_cells']} {s['cell_type']}s: {k['fem']} FEM, {k['hybrid']} hybrid (FEM touching "
        f"PD nodes), {k['pd']} PD cells (no element stiffness)",
    )
    if model.grid is not None:
        g = model.grid
        out.row("PD grid", f"dx = {g.dx:.6g} {model.length_unit} from origin {_fmt(g.origin)}")
        out.row(
            "horizon",
            f"delta = {model.horizon:.6g} {model.length_unit} = {model.horizon_factor:g} dx, "
            f"{len(model.family.template.beta)} bonds in a full family, "
            f"partial volume {model.partial_volume}",
        )
        b = report["bonds"]
        out.row(
            "bonds",
            f"{s['n_bonds']} directed: {b['pd_pd']} PD-PD, {b['hybrid']} hybrid PD-FEM; "
            f"{b['cut']} not created (they would leave the body)",
        )
        out.row(
            "family check",
            "passed: every PD family is complete (regular grid over one horizon around the PD zone)",
        )
    else:
        out.row("PD zone", "none (pure FEM)")
    m = matrix_report(model, factor=not args.no_factor)
    out.row(
        "matrix",
        f"{m['rows']} rows, {m['nonzeros']:.4g} nonzeros (from the sparsity pattern), "
        f"{m['nonzeros'] / m['rows']:.1f} per row",
    )
    out.row("matrix memory", f"{_mb(m['matrix_bytes'])} for A and the element matrix K ({m['how_matrix']})")
    out.row("LU factors", f"{m['factor_entries']:.4g} entries, {_mb(m['factor_bytes'])}")
    out.row("", f"({m['how_factor']})")
    if args.picture:
        from .plot import plot_model

        path = plot_model(model, args.picture, node=args.node, size=tuple(args.size))
        out.row("picture", str(path))
    return 0


def model_report(model) -> dict:
    """Counts beyond ``model.summary()``: element kinds and bond kinds (collective)."""
    from . import _dolfinx as dfx
    from .io import FEM, HYBRID, PD_CELL, element_kinds

    n_cells = dfx.num_owned(model.domain.mesh, 2)
    kind = np.bincount(element_kinds(model)[:n_cells], minlength=3)
    kind = model.comm.allreduce(kind)
    fam = model.family
    hybrid = int(np.count_nonzero(~fam.is_pd[fam.j])) if fam is not None else 0
    n = fam.n_bonds if fam is not None else 0
    cut = fam.n_cut_invisible if fam is not None else 0
    hybrid, n, cut = (model.comm.allreduce(v) for v in (hybrid, n, cut))
    return {
        "summary": model.summary(),
        "elements": {"fem": int(kind[FEM]), "hybrid": int(kind[HYBRID]), "pd": int(kind[PD_CELL])},
        "bonds": {"pd_pd": n - hybrid, "hybrid": hybrid, "cut": cut},
    }


def matrix_report(model, factor: bool = True) -> dict:
    """Matrix rows and nonzeros from the real sparsity pattern, and the LU memory (collective).

    The matrix is built as a solver builds it (no boundary conditions). With
    `factor`, a copy shifted by 1e-6 of its largest diagonal entry (the
    unconstrained matrix is singular) is factored once by MUMPS, which reports
    the memory it estimated and used; else the factor size is estimated as
    0.6 (nonzeros/N) N log2 N entries of 12 bytes (2D nested dissection; the
    constant fits MUMPS on pdcouple matrices with m = 3 within ~30%).
    """
    from petsc4py import PETSc

    from .assembly import CoupledOperator

    op = CoupledOperator(model, np.zeros(0, dtype=np.int64))
    try:
        A = op.jacobian()
        info = A.getInfo(PETSc.Mat.InfoType.GLOBAL_SUM)
        k_info = op.K.getInfo(PETSc.Mat.InfoType.GLOBAL_SUM)
        rows = A.getSize()[0]
        idx = np.dtype(PETSc.IntType).itemsize
        val = np.dtype(PETSc.ScalarType).itemsize
        nnz, k_nnz = int(info["nz_used"]), int(k_info["nz_used"])
        report = {
            "rows": rows,
            "nonzeros": nnz,
            "matrix_bytes": (nnz + k_nnz) * (val + idx) + 2 * (rows + model.comm.size) * idx,
            "how_matrix": f"AIJ: {val + idx} bytes per nonzero",
        }
        if factor:
            report.update(_trial_factorization(A, model.comm))
        else:
            entries = 0.6 * nnz / rows * rows * math.log2(max(rows, 2))
            report.update(
                factor_entries=entries,
                factor_bytes=12.0 * entries,
                how_factor="estimated as 0.6 (nonzeros/N) N log2 N entries x 12 bytes, not measured",
            )
        return report
    finally:
        op.destroy()


def _trial_factorization(A, comm) -> dict:
    from petsc4py import PETSc

    B = A.copy()
    ksp = PETSc.KSP().create(comm)
    try:
        d = B.getDiagonal()
        B.shift(1e-6 * d.norm(PETSc.NormType.INFINITY))
        d.destroy()
        ksp.setOptionsPrefix("pdcouple_inspect_")
        ksp.setType("preonly")
        pc = ksp.getPC()
        pc.setType("lu")
        pc.setFactorSolverType("mumps")
        ksp.setOperators(B)
        ksp.setFromOptions()
        pc.setFactorSetUpSolverType()
        F = pc.getFactorMatrix()
        F.setMumpsIcntl(24, 1)  # null-pivot detection: never fail on the shifted copy
        pc.setUp()
        entries = F.getMumpsInfog(9)
        entries = -entries * 1e6 if entries < 0 else entries  # MUMPS: negative = millions
        est_total, used_total, used_max = F.getMumpsInfog(17), F.getMumpsInfog(22), F.getMumpsInfog(21)
        return {
            "factor_entries": float(entries),
            "factor_bytes": float(used_total) * 2**20,
            "factor_estimated_bytes": float(est_total) * 2**20,
            "how_factor": f"MUMPS memory (factors and work space, whole MB per rank, summed) in a "
            f"trial factorization; largest rank {used_max} MB, analysis estimate {est_total} MB",
        }
    finally:
        ksp.destroy()
        B.destroy()


def _groups(groups: dict) -> str:
    return ", ".join(f"{k} ({v})" for k, v in sorted(groups.items(), key=lambda kv: kv[1])) or "none"


def _mb(n: float) -> str:
    return f"{n / 2**20:.3g} MB" if n >= 2**20 else f"{n / 2**10:.3g} kB"


class _Printer:
    """Aligned report lines, printed on rank 0."""

    def __init__(self, comm):
        self.comm = comm

    def __call__(self, text: str) -> None:
        if self.comm.rank == 0:
            print(text, flush=True)

    def row(self, key: str, value: str) -> None:
        self(f"  {key:<18} {value}")
