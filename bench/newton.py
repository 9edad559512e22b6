"""One coupled Newton step against a pure dolfinx elasticity assemble + solve, same mesh and solver.

On the force-controlled plate mesh (37,901 nodes, 1 rank), with the KSP
options pdcouple uses (``preonly`` + MUMPS LU, ``pdcouple.linear.KSP_DEFAULTS``):

* coupled, fresh factorisation: ``CoupledOperator.jacobian(tangent)`` with new
  tangents, then ``KSP.solve``. The nonzero pattern is unchanged, so PETSc
  reuses MUMPS' symbolic analysis and refactorises numerically only; this is
  what every Newton iteration costs without :class:`pdcouple.solvers.LowRankLU`.
* coupled, factorisation reused (``LowRankLU``, the default of
  ``DamageProblem``): the Jacobian refresh with ``breaks`` newly broken PD-PD
  bond pairs, then the Woodbury-corrected solve (solves for the new columns,
  the capacitance update, one LU solve). No factorisation at all, so its
  ratio to a refactorising dolfinx step is not like for like: it is reported
  as what a Newton iteration costs here, not as the target figure.
* dolfinx: ``A.zeroEntries(); dolfinx.fem.petsc.assemble_matrix(A, a, bcs);
  A.assemble()`` and ``KSP.solve`` (numeric refactorisation, symbolic reused).

Both first solves (analysis + factorisation) are reported as well, and the
MUMPS factor sizes, which explain most of the difference: the bonds add
couplings out to 3 dx in the PD rows.
"""

from __future__ import annotations

import dolfinx.fem as fem
import dolfinx.fem.petsc as fem_petsc
import dolfinx.mesh as dmesh
import numpy as np
import ufl
from harness import Figure, best_of, case
from petsc4py import PETSc
from pipeline import PT, solve
from plate import plate_msh

from pdcouple.linear import make_ksp
from pdcouple.material import plane_lame
from pdcouple.solvers import LowRankLU

NAME = "newton step"


def _factor_entries(ksp) -> int:
    return int(ksp.getPC().getFactorMatrix().getMumpsInfog(29))


def _rhs(problem) -> tuple[PETSc.Vec, PETSc.Vec]:
    b = problem.f_ext.copy()
    b.getArray()[problem.constraints.dofs] = problem.constraints.values
    return b, b.duplicate()


def coupled_steps(problem, n: int, breaks: int) -> dict:
    op, comm = problem.operator, problem.model.comm
    b, x = _rhs(problem)
    ksp, _ = make_ksp(comm, op.A, "benchnewton_", None)
    t_first, _ = best_of(1, lambda: (op.jacobian(), ksp.solve(b, x)))
    scale = iter(np.linspace(0.99, 0.9, 10 * n))

    def fresh():
        op.jacobian(np.full(op.n_bonds, next(scale)))
        ksp.setOperators(op.A)
        ksp.solve(b, x)

    t_fresh, _ = best_of(n, fresh)
    t_jac, _ = best_of(n, lambda: op.jacobian(np.full(op.n_bonds, next(scale))))
    entries = _factor_entries(ksp)
    ksp.destroy()

    # LowRankLU: breaks new PD-PD bond pairs per step, nearest the zone centre first.
    fam = op.model.family
    pairs = np.flatnonzero(fam.is_pd[fam.j] & (op.partner > np.arange(op.n_bonds)))
    centre = fam.x[fam.i[pairs]].mean(axis=0)
    pairs = pairs[np.argsort(np.linalg.norm(fam.x[fam.i[pairs]] - centre, axis=1), kind="stable")]
    lr = LowRankLU(op, "benchlr_")
    ksp = PETSc.KSP().create(comm)
    ksp.setType("preonly")
    ksp.getPC().setType("python")
    ksp.getPC().setPythonContext(lr)
    tangent = np.ones(op.n_bonds)
    op.jacobian(tangent)
    ksp.setOperators(op.A)
    ksp.solve(b, x)
    batches = iter(np.array_split(pairs[: breaks * 4 * n], 4 * n))

    def reuse():
        new = next(batches)
        tangent[new] = 0.0
        tangent[op.partner[new]] = 0.0
        op.jacobian(tangent)
        ksp.setOperators(op.A)
        ksp.solve(b, x)

    t_reuse, all_reuse = best_of(n, reuse)
    out = {
        "first": t_first,
        "fresh": t_fresh,
        "jacobian": t_jac,
        "reuse": t_reuse,
        "reuse_all": all_reuse,
        "factor_entries": entries,
        "factorisations": lr.factorisations,
        "rank": lr.rank,
    }
    for obj in (ksp, b, x):
        obj.destroy()
    lr.destroy()
    return out


def dolfinx_steps(problem, n: int) -> dict:
    """Pure dolfinx linear elasticity on the same mesh, space, loads and supports."""
    model = problem.model
    mesh, V, h = model.domain.mesh, model.V, model.thickness
    mu, lam = plane_lame(np.array([PT.E]), np.array([PT.DEFAULT.nu]), "stress")
    eps = lambda w: ufl.sym(ufl.grad(w))  # noqa: E731
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    sigma = 2.0 * float(mu[0]) * eps(u) + float(lam[0]) * ufl.tr(eps(u)) * ufl.Identity(2)
    a = fem.form(h * ufl.inner(sigma, eps(v)) * ufl.dx)
    ds = ufl.Measure("ds", domain=mesh, subdomain_data=model.domain.facet_tags)
    traction = fem.Constant(mesh, np.array([PT.SIGMA, 0.0]))
    L = fem.form(h * ufl.inner(traction, v) * ds(model.domain.facet_tag("right")))
    left = model.domain.facets_of("left")
    corner = dmesh.locate_entities_boundary(mesh, 0, lambda x: np.isclose(x[0], 0) & np.isclose(x[1], 0))
    zero = PETSc.ScalarType(0)
    bcs = [
        fem.dirichletbc(zero, fem.locate_dofs_topological(V.sub(0), 1, left), V.sub(0)),
        fem.dirichletbc(zero, fem.locate_dofs_topological(V.sub(1), 0, corner), V.sub(1)),
    ]
    A = fem_petsc.create_matrix(a)
    b = fem_petsc.assemble_vector(L)
    fem_petsc.apply_lifting(b, [a], [bcs])
    b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
    fem_petsc.set_bc(b, bcs)
    x = b.duplicate()

    def assemble():
        A.zeroEntries()
        fem_petsc.assemble_matrix(A, a, bcs)
        A.assemble()

    ksp, _ = make_ksp(model.comm, A, "benchdolfinx_", None)

    def step():
        assemble()
        ksp.setOperators(A)
        ksp.solve(b, x)

    t_first, _ = best_of(1, step)
    t_step, _ = best_of(n, step)
    t_asm, _ = best_of(n, assemble)
    # The same answer as the coupled solve? (fem and coupled are exact for this loading.)
    n_own = model.nodes.n_owned
    U = x.getArray(readonly=True).reshape(-1, 2)[:n_own]
    xn = model.nodes.x[:n_own]
    err = PT.max_rel_error(U, PT.make_loading(PT.Case("plate", "fem", "grid-Q4")).exact(xn.T).T, model.comm)
    out = {
        "first": t_first,
        "step": t_step,
        "assemble": t_asm,
        "factor_entries": _factor_entries(ksp),
        "max_rel_error": err,
    }
    for obj in (ksp, A, b, x):
        obj.destroy()
    return out


def step_times(comm, msh: str, repeat: int, breaks: int = 10) -> dict:
    """Worker task: coupled and dolfinx step times on the plate mesh."""
    _, problem = solve(comm, msh, "coupled")
    n = max(5, repeat)
    try:
        return {
            "coupled": coupled_steps(problem, n, breaks),
            "dolfinx": dolfinx_steps(problem, n),
            "n_bonds": problem.model.n_bonds,
            "breaks": breaks,
        }
    finally:
        problem.destroy()


@case(NAME)
def newton_step(ctx) -> list[Figure]:
    """One coupled Newton step (Jacobian + solve) / dolfinx assemble + solve, plate mesh, 1 rank."""
    r = ctx.worker("newton:step_times", msh=str(plate_msh()), repeat=ctx.repeat)
    c, d = r["coupled"], r["dolfinx"]
    f = lambda *a, **k: Figure(NAME, *a, **k)  # noqa: E731
    fill = c["factor_entries"] / d["factor_entries"]
    return [
        f(
            "coupled / dolfinx, fresh factorisation",
            c["fresh"] / d["step"],
            "",
            "<= 1.5",
            note=f"coupled Jacobian + LU (numeric) + solve {c['fresh']:.3f} s / "
            f"dolfinx assemble + LU + solve {d['step']:.3f} s; MUMPS factor entries "
            f"{c['factor_entries']:.3g} / {d['factor_entries']:.3g} = {fill:.2f}",
        ),
        f("  coupled Jacobian refresh + numeric LU + solve", c["fresh"], "s"),
        f("  coupled Jacobian refresh alone", c["jacobian"], "s"),
        f(
            "  dolfinx assemble + numeric LU + solve",
            d["step"],
            "s",
            note=f"dolfinx max_rel_error {d['max_rel_error']:.1e}",
        ),
        f("  dolfinx assemble alone", d["assemble"], "s"),
        f(
            "coupled / dolfinx, factorisation reused (LowRankLU)",
            c["reuse"] / d["step"],
            "",
            note=f"coupled step with {r['breaks']} new broken bond pairs {c['reuse']:.4f} s (best; all "
            f"{', '.join(f'{v:.4f}' for v in c['reuse_all'])}); no LU at all, so not like for like",
        ),
        f(
            "first step coupled / dolfinx (analysis + LU)",
            c["first"] / d["first"],
            "",
            note=f"{c['first']:.3f} s / {d['first']:.3f} s",
        ),
    ]
