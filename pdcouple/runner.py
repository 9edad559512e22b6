"""A load-stepping run with everything a research run needs around it.

:func:`run_steps` drives a :class:`~pdcouple.nonlinear.DamageProblem` with a
:class:`~pdcouple.stepping.LoadStepper` and

* writes a checkpoint after every accepted step and resumes from it with
  ``restart=True`` (same model and parameters only);
* writes displacement, node damage and node label as one XDMF time series
  (``fields.xdmf``; a resumed run continues in ``fields_from_step<N>.xdmf``);
* prints one progress line per step on rank 0;
* writes ``curve.csv`` after every step, so a killed or failed run keeps
  its curve;
* on a convergence failure stops with the message (step, load, residual),
  after everything computed so far has been written.

Demos add the pictures and ``summary.json``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .checkpoint import Checkpoint
from .errors import ConvergenceError
from .io import FieldWriter, Progress, write_csv
from .stepping import Curve, LoadStepper, StepControl


@dataclass
class RunResult:
    """What a run produced (identical on every rank)."""

    curve: Curve
    stepper: LoadStepper
    wall_time: float
    resumed_from: int | None = None
    failure: str | None = None
    files: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.failure is None


def run_steps(
    problem,
    control: StepControl,
    out: str | Path,
    *,
    reaction: str,
    component: int = 1,
    displacement=None,
    fingerprint: dict | None = None,
    restart: bool = False,
    quiet: bool = False,
    fields_every: int = 1,
    load_name: str = "U",
    load_unit: str = "m",
) -> RunResult:
    """Run the load history of `problem`, writing results under `out`.

    Args:
        problem: the damage problem.
        control: load stepping parameters.
        out: output directory (shared by all ranks).
        reaction: Dirichlet label whose reaction is the curve's force.
        component: 0 (x) or 1 (y) of that reaction.
        displacement: load-point displacement at a load factor.
        fingerprint: run description stored in (and checked against) the checkpoint.
        restart: resume from ``out/checkpoint.npz`` if present.
        quiet: no progress lines.
        fields_every: write XDMF fields every n steps (and at the last one).
    """
    out = Path(out)
    comm = problem.comm
    if comm.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    comm.barrier()
    t0 = time.perf_counter()
    displacement = displacement or (lambda lam: lam)
    progress = Progress(
        comm, displacement(control.max_load), quiet=quiet, load_name=load_name, load_unit=load_unit
    )
    # Node and bond keys do not depend on the partition: a run may resume on another number of ranks.
    model_fp = {k: v for k, v in problem.model.summary().items() if k != "ranks"}
    fp = {"model": model_fp, "law": problem.law.parameters(), "control": vars(control)}
    fp.update(fingerprint or {})
    checkpoint = Checkpoint(out, fp)
    xdmf = out / "fields.xdmf"
    curve_csv = out / "curve.csv"
    resumed = None
    stepper = LoadStepper(
        problem,
        control,
        reaction=reaction,
        component=component,
        displacement=displacement,
        checkpoint=checkpoint,
    )
    if restart and stepper.resume():
        resumed = stepper.curve.records[-1].step
        progress.note(f"resumed from {checkpoint.path} after step {resumed} (load factor {problem.load:.6g})")
    elif checkpoint.exists(comm) and comm.rank == 0:
        checkpoint.path.unlink()
    progress.restart(displacement(problem.load))
    if resumed is not None:
        xdmf = out / f"fields_from_step{resumed}.xdmf"
    writer = FieldWriter(problem.model, xdmf)
    written = [-1]

    def write_fields(rec):
        writer.write(rec.displacement, u=problem.u, fields={"damage": problem.node_damage()})
        written[0] = rec.step

    def on_step(st, rec):
        if rec.step % fields_every == 0 or rec.load >= control.max_load * (1 - 1e-12):
            write_fields(rec)
        write_csv(curve_csv, curve_columns(st.curve), comm, header=_header(load_unit))
        progress.step(rec.step, rec.displacement, rec.reaction, rec.broken, rec.newton, rec.imbalance)

    stepper.on_step = on_step
    failure = None
    try:
        stepper.run()
    except ConvergenceError as err:
        failure = str(err)
        progress.note(f"stopped: {failure}")
        last = stepper.curve.records[-1]
        if written[0] != last.step:  # the state is back at the last accepted step
            write_fields(last)
    finally:
        writer.close()
    files = {"fields": str(xdmf), "curve": str(curve_csv), "checkpoint": str(checkpoint.path)}
    from mpi4py import MPI

    wall = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
    return RunResult(stepper.curve, stepper, wall, resumed, failure, files)


def _header(unit: str) -> list[str]:
    return [
        f"load history of a pdcouple run; displacement in {unit}, reaction in N,",
        "broken = physical bonds broken so far (PD-PD pairs once), newton = Newton iterations of the step,",
        "imbalance = |sum of internal forces| / load scale (overall equilibrium, 0 if conservative)",
    ]


def curve_columns(curve: Curve) -> dict[str, np.ndarray]:
    """The columns of curve.csv, in their order."""
    cols = curve.columns()
    order = [
        "step",
        "displacement",
        "reaction",
        "broken",
        "new_broken",
        "load",
        "newton",
        "solves",
        "residual",
        "cuts",
        "imbalance",
        "elapsed",
    ]
    return {k: cols[k] for k in order}
