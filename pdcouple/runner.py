"""A load-stepping run with everything a research run needs around it.

:func:`run_steps` drives a :class:`~pdcouple.nonlinear.DamageProblem` with a
:class:`~pdcouple.stepping.LoadStepper` and

* writes a checkpoint after every accepted step and resumes from it with
  ``restart=True`` (same model and parameters only);
* writes displacement, node damage (and with a softening law the softened share of each
  family, ``softening``) and node label as one XDMF time series
  (``fields.xdmf``; a resumed run continues in ``fields_from_step<N>.xdmf``,
  from the resumed step N on, and first finishes the file the stopped run
  left open, every step that reached the disk, see
  :class:`~pdcouple.fields.FieldWriter`);
* prints one progress line per step on rank 0;
* writes ``curve.csv`` after every step, so a killed or failed run keeps
  its curve;
* on a convergence failure stops with the message (step, load, residual),
  after everything computed so far has been written.

Demos add the pictures and ``summary.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .checkpoint import FILE as CHECKPOINT_FILE
from .checkpoint import Checkpoint, caller_mismatch, problem_fingerprint
from .errors import ConvergenceError, PdcoupleError, check_integer, on_every_rank, raise_on_all
from .fields import FieldWriter, finish_fields
from .io import CsvLog, Progress, run_on_root
from .lock import refusal as lock_refusal
from .lock import take as take_lock
from .stepping import Curve, LoadStepper, StepControl, StepRecord
from .stress import stress_fields

if TYPE_CHECKING:
    from .nonlinear import DamageProblem


@dataclass
class RunResult:
    """What a run produced (identical on every rank)."""

    curve: Curve
    stepper: LoadStepper
    wall_time: float
    resumed_from: int | None = None
    failure: str | None = None
    files: dict = field(default_factory=dict)
    wall_time_before: float = 0.0  # a resumed run: the wall time up to its checkpoint (rank 0's clock)

    @property
    def ok(self) -> bool:
        return self.failure is None

    @property
    def interface_displacement(self) -> float | None:
        """The displacement at which a bond from a PD node to a FEM node was first damaged (the
        crack reached the PD-FEM interface: beyond it the curve overestimates the load), or None."""
        lam = getattr(self.stepper.problem, "interface_load", None)
        return None if lam is None else float(self.stepper.displacement(lam))

    @property
    def continuum_displacement(self) -> float | None:
        """The displacement at which an element away from PD nodes and loads was first strained as
        far as bonds fail (:mod:`pdcouple.limits`: a crack there cannot grow), or None."""
        lam = getattr(self.stepper.problem, "continuum_load", None)
        return None if lam is None else float(self.stepper.displacement(lam))

    @property
    def peak_before_interface(self) -> tuple[float, float] | None:
        """(peak reaction, displacement) of the steps before the crack reached the PD-FEM interface
        or the continuum was strained as far as bonds fail (whichever came first), or None if
        neither happened (then ``curve.peak()`` is the model's peak)."""
        loads = [getattr(self.stepper.problem, k, None) for k in ("interface_load", "continuum_load")]
        loads = [lam for lam in loads if lam is not None]
        return self.curve.peak(before_load=min(loads)) if loads else None


@dataclass(frozen=True)
class Run:
    """What differs between kinds of load-stepping run (``run_steps(..., driver=...)``).

    Attributes:
        stepper: the stepper class, called as ``stepper(problem, control, reaction=...,
            component=..., displacement=..., checkpoint=...)``.
        configure: ``f(stepper, recorder, progress)`` once both exist (before the run).
        stops: exceptions that end the run with a failure, not an error (``RunResult.failure``).
        announced: those of `stops` that the stepper already reported (no "stopped:" line).
    """

    stepper: type = LoadStepper
    configure: object = None
    stops: tuple = (ConvergenceError,)
    announced: tuple = ()


def run_steps(
    problem: DamageProblem,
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
    load_unit: str | None = None,
    driver: Run = Run(),
    on_step: Callable[[LoadStepper, StepRecord], None] | None = None,
    stress: bool = False,
) -> RunResult:
    """Run the load history of `problem`, writing results under `out` (collective).

    Args:
        problem: the damage problem.
        control: load stepping parameters.
        out: output directory (shared by all ranks).
        reaction: Dirichlet label whose reaction is the curve's force.
        component: 0 (x) or 1 (y) of that reaction.
        displacement: load-point displacement at a load factor.
        fingerprint: the caller's run description (a dict), stored in (and checked against)
            the checkpoint with pdcouple's own entries, whose keys (:data:`FINGERPRINT_KEYS`)
            it may not use.
        restart: resume from ``out/checkpoint.npz`` if present.
        quiet: no progress lines.
        fields_every: write XDMF fields every n steps (and at the last one).
        load_name, load_unit: label and unit of the load in the progress lines (the unit: the
            model's ``length_unit`` if None).
        driver: the kind of run (:class:`Run`; :func:`pdcouple.adaptive.run_adaptive` passes its own).
        on_step: ``f(stepper, record)`` on every rank for the initial state (step 0) and after
            each accepted step, once its checkpoint and fields are written (``stepper.problem``,
            ``stepper.curve``; collective calls such as :func:`pdcouple.crackpath.crack_path`
            are fine there); after a restart, for the checkpoint's step again (the killed run may
            have been stopped between its checkpoint and its hook: key what you record by
            ``record.step``), then for the steps run after it.
        stress: also write the cell fields of :func:`pdcouple.stress.stress_fields` (strain,
            stress and the largest principal stress of every cell) with the node fields.
    """
    if getattr(problem, "_destroyed", False):  # its PETSc objects are gone: the digests segfaulted
        raise PdcoupleError(
            "run_steps: the problem was destroyed (destroy() was called, or its with block ended): "
            "make a new one to run again"
        )
    if not restart and problem.load >= control.max_load * (1 - 1e-12):  # one record, no word
        raise PdcoupleError(
            f"run_steps: the problem is at load factor {problem.load:g} already, the control's max_load "
            f"{control.max_load:g}: nothing to run (a notebook cell run again?); make a new problem, "
            "or give a larger max_load to go on from here"
        )
    check_fingerprint(problem.comm, fingerprint, FINGERPRINT_KEYS)
    load_unit = problem.model.length_unit if load_unit is None else load_unit
    out, comm, t0 = start(out, problem.comm, fields_every)
    lock = take_lock(out, comm, restart, out / CHECKPOINT_FILE)
    try:  # until the run starts: a refusal (another run's checkpoint, say) leaves no lock
        at = displacement or (lambda lam: lam)
        progress = Progress(comm, at(control.max_load), quiet=quiet, load_name=load_name, load_unit=load_unit)
        curve = {
            "reaction": reaction,
            "component": component,
            "displacement": [float(at(lam)) for lam in (0.5 * control.max_load, control.max_load)],
        }
        checkpoint = Checkpoint(out, _fingerprint(problem, control, fingerprint, curve))
        checkpoint.started = t0
        stepper = driver.stepper(
            problem,
            control,
            reaction=reaction,
            component=component,
            displacement=displacement,
            checkpoint=checkpoint,
        )
        resumed = _resume_or_start(stepper, checkpoint, restart, progress)
        if resumed is None:
            progress.restart(at(problem.load))
        else:
            progress.restart(at(0.0), before=checkpoint.time_before)
        xdmf, rec = _recording(
            stepper, checkpoint, resumed, progress, driver, fields_every, load_unit, stress
        )
        if rec is not None and on_step is not None:
            stepper.on_step = _then(stepper.on_step, on_step)
    except BaseException:
        lock.release(started=False)  # a killed run's mark (its lock) goes back
        raise
    # raising, it leaves the lock: the mark of a run that did not end
    if resumed is not None and rec is not None and on_step is not None:
        # the killed run wrote this step's checkpoint, then was stopped before its hook could
        # finish (fresh user: a row of its own per step lost for good)
        on_step(stepper, stepper.curve.records[-1])
    failure = None if rec is None else _busy_lines(problem, stepper, progress, driver, rec, checkpoint)
    checkpoint.sync(comm)  # the last checkpoint on the disk when the run returns (done: a finished run's)
    files = {"fields": str(xdmf), "curve": str(out / "curve.csv"), "checkpoint": str(checkpoint.path)}
    if resumed is not None:
        files["fields_before_restart"] = checkpoint.fields_before
        if failure is None and stepper.curve.records[-1].step == resumed:
            progress.note(f"the checkpoint (step {resumed}) is of a finished run: nothing was left to run")
    before = checkpoint.time_before  # read from the checkpoint on every rank
    lock.end()  # removed when the program exits: it writes its summary and pictures there next
    return RunResult(stepper.curve, stepper, wall_time(comm, t0), resumed, failure, files, before)


# run_steps' own entries of the fingerprint (a caller's may not replace them)
FINGERPRINT_KEYS = ("model", "problem", "law", "control", "curve")


def check_fingerprint(comm, given, reserved: tuple[str, ...]) -> None:
    """Refuse a caller's fingerprint that is not a dict or names one of the `reserved` entries
    (collective): it replaced the library's entry, and the restart no longer checked that part (a
    user's {"problem": "tension"} resumed a checkpoint with another Young's modulus)."""
    message = None
    if given is not None and not isinstance(given, dict):
        message = f"fingerprint must be a dict, got {type(given).__name__}"
    elif given:
        taken = [k for k in given if k in reserved]
        if taken:
            message = (
                f"fingerprint key {taken[0]!r} is one of pdcouple's own ({', '.join(reserved)}), "
                "which the restart checks: nest your description under another key, e.g. "
                '{"demo": ..., "args": ...}'
            )
    raise_on_all(comm, message, PdcoupleError)


def _fingerprint(problem: DamageProblem, control: StepControl, given: dict | None, curve: dict) -> dict:
    """What a checkpoint must match to be resumed: model, problem, law, control, the curve's force
    and displacement (another reaction or scale mixed two quantities in one curve), the caller's."""
    # Node and bond keys do not depend on the partition: a run may resume on another number of ranks.
    model_fp = {k: v for k, v in problem.model.summary().items() if k != "ranks"}
    fp = {
        "model": model_fp,
        "problem": problem_fingerprint(problem),
        "law": problem.law.parameters(),
        "control": vars(control),
        "curve": curve,
    }
    fp.update(given or {})
    return fp


def _then(first, second):
    """Call `first`, then `second`, with the same arguments."""

    def both(*args):
        first(*args)
        second(*args)

    return both


def _recording(
    stepper,
    checkpoint: Checkpoint,
    resumed: int | None,
    progress,
    driver: Run,
    every: int,
    unit: str,
    stress: bool = False,
):
    """The run's fields file and its :class:`Recorder` (None: a finished run resumed, nothing to
    record and no new fields file). A resumed run first finishes the killed run's fields file up to
    the step before the checkpoint's, then writes that step first in its own."""
    problem, out, comm = stepper.problem, checkpoint.directory, stepper.problem.comm
    control, displacement = stepper.control, stepper.displacement
    ended = resumed is not None and problem.load >= control.max_load * (1 - 1e-12)
    xdmf = out / "fields.xdmf"
    if resumed is not None:
        last = stepper.curve.records[-1]
        t = last.displacement if increasing(displacement, control.max_load) else last.load
        _finish_killed_fields(out, comm, progress, before=None if ended else t)
        xdmf = Path(checkpoint.fields_before[-1]) if ended else out / f"fields_from_step{resumed}.xdmf"
    if ended:
        return xdmf, None
    checkpoint.fields = [*(checkpoint.fields_before or []), str(xdmf)]
    rec = Recorder(problem, xdmf, out / "curve.csv", progress, control.max_load, every, displacement, stress)
    rec.header = _header(unit, problem.model.length_unit)
    if driver.configure is not None:
        driver.configure(stepper, rec, progress)
    if resumed is not None:  # the step resumed after: the new file's first (the old ones stop before)
        rec.write_fields(last)
    stepper.on_step = rec.on_step
    return xdmf, rec


def _resume_or_start(stepper, checkpoint: Checkpoint, restart: bool, progress) -> int | None:
    """Resume from the checkpoint (the step resumed after), or start afresh: the directory's earlier
    (finished) run's checkpoint and restart files go (collective)."""
    comm, out = stepper.problem.comm, checkpoint.directory
    run_on_root(comm, checkpoint.remove_temporaries, f"cannot remove temporary checkpoint files in {out}")
    if restart and stepper.resume():
        resumed = stepper.curve.records[-1].step
        progress.note(
            f"resumed from {checkpoint.path} after step {resumed} (load factor {stepper.problem.load:.6g})"
        )
        return resumed
    if restart:  # a mistyped --out would re-run everything without a word
        progress.note(f"no checkpoint {checkpoint.path}: the run starts from the first step", always=True)

    def clean():
        # a finished run's (lock.py refused a killed run's): its fields_from_step* would sit
        # beside this run's fields as if they were a part of it, its summary.json (the demos')
        # say "completed" until this run writes its own
        checkpoint.path.unlink(missing_ok=True)
        for old in _summary_files(out / "summary.json"):  # its pictures: a run without them kept them
            old.unlink(missing_ok=True)
        (out / "summary.json").unlink(missing_ok=True)
        for old in out.glob("fields_from_step*"):
            old.unlink()

    run_on_root(comm, clean, f"cannot remove the earlier run's checkpoint, fields and pictures in {out}")
    return None


def _summary_files(summary: Path) -> list[Path]:
    """The files a demo's summary.json lists (its "files") that lie in its own directory.

    The paths are as the demo wrote them: absolute, or relative to the working directory
    (a relative ``--out``). Only their directory is resolved: a listed symlink elsewhere
    that points into this directory names no file here.
    """
    try:
        ref = json.loads(summary.read_text())
        listed = ref.get("files") if isinstance(ref, dict) and "demo" in ref else None
        if not isinstance(listed, dict):
            return []
        here = summary.parent.resolve()
        names = [Path(v) for v in listed.values() if isinstance(v, str)]
        files = [here / p.name for p in names if p.parent.resolve() == here]
        return [f for f in files if f.is_file() or f.is_symlink()]
    except (OSError, ValueError, RuntimeError):  # none, damaged, or a path that cannot be resolved
        return []


def _busy_lines(problem, stepper, progress, driver: Run, rec, checkpoint) -> str | None:
    """:func:`_step_to_end`, with a progress line while a step takes long (the Newton iterations
    of `problem`, kept as an adaptive zone grows)."""
    problem.on_iteration = lambda n: progress.busy(stepper.curve.records[-1].step + 1, n)
    try:
        return _step_to_end(driver, stepper, rec, progress, checkpoint)
    finally:
        problem.on_iteration = None


def _step_to_end(driver: Run, stepper, rec, progress, checkpoint) -> str | None:
    """Step to the end; the reason if one of the driver's stops ended it early.

    The fields close after the last checkpoint is on disk: killed in between, a restart found
    a closed fields file beyond its checkpoint's step and wrote those steps twice. A run that
    stopped or raised keeps its fields' index, so that its restart cuts the file at the
    checkpoint's step.
    """
    failure, comm = None, stepper.problem.comm
    try:
        try:
            try:
                stepper.run()
            except driver.stops as err:
                failure = str(err)
                if not isinstance(err, driver.announced):
                    progress.note(f"stopped: {failure}", always=True)  # --quiet left only an exit status
                rec.write_last(stepper)
        except BaseException as err:
            # closing is collective: after an error not raised on every rank (Ctrl-C on one rank,
            # a bug) the others are elsewhere, and run_program aborts the job; the restart
            # finishes the fields file as a killed run's
            if comm.size == 1 or on_every_rank(err):
                try:
                    rec.close(keep_index=True)
                except Exception as later:  # noqa: BLE001 - the first error is the one to report (a
                    err.add_note(f"then, closing the fields: {type(later).__name__}: {later}")  # full disk)
            raise
        rec.close(keep_index=failure is not None)
    except KeyboardInterrupt as err:
        err.add_note(_interrupted(checkpoint))
        raise
    return failure


def _interrupted(checkpoint: Checkpoint) -> str:
    """What an interrupted run (Ctrl-C) left: the step its checkpoint holds, and how to resume."""
    step = checkpoint.saved_step()
    if step is None:
        return f"no step was finished: nothing to resume in {checkpoint.directory}"
    return f"{checkpoint.path} holds step {step}: run again with --restart (restart=True) to resume"


# Demo options that say where and how results are written, not what is computed: they stay out of
# the restart fingerprint, so a run may resume with other values.
OUTPUT_OPTIONS = ("out", "restart", "quiet", "no_pictures", "fields_every", "stress")


def positive(text: str) -> float:
    """argparse type: a finite number > 0 (``--dx 0`` ended in a ZeroDivisionError)."""
    return _finite_number(text, zero=False)


def non_negative(text: str) -> float:
    """argparse type: a finite number >= 0 (a loading patch of width 0 is a point load)."""
    return _finite_number(text, zero=True)


def _finite_number(text: str, zero: bool) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and (value > 0 or zero and value == 0)):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number {'>=' if zero else '>'} 0")
    return value


def growth_rate(text: str) -> float:
    """argparse type: a number in (0, 1], a mesh's size increase per unit distance."""
    value = _finite_number(text, zero=False)
    if value > 1.0:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number in (0, 1]")
    return value


def interface_summary(run: RunResult) -> dict:
    """summary.json's record of the crack reaching the PD-FEM interface and of the continuum strained
    as far as bonds fail (None where it did not happen): where, and the peak (force, displacement)
    before the first of them."""
    return {
        "interface_damage_at_displacement": run.interface_displacement,
        "continuum_past_critical_at_displacement": run.continuum_displacement,
        "peak_before_interface": run.peak_before_interface,
    }


def ranks_note(theirs: int | None, mine: int) -> str:
    """' on N ranks (this run on M)' where a compared run's rank count differs from this one's: a
    fixed zone's 2-rank wall time beside a serial adaptive run's read as a 2.4 times speed-up (fresh
    user on a shared 2-core machine)."""
    if theirs is None or int(theirs) == int(mine):
        return ""
    return f" on {int(theirs)} rank{'s' * (int(theirs) > 1)} (this run on {int(mine)})"


def wall_note(run: RunResult, digits: int = 1) -> str:
    """A demo's last line's wall time: this process's part, and the whole run's when it resumed a
    checkpoint (the line said the resumed part alone, the progress lines the whole)."""
    note = f"wall {run.wall_time:.{digits}f} s"
    if run.resumed_from is not None:
        note += f" since the restart, {run.wall_time + run.wall_time_before:.{digits}f} s in all"
    return note


def interface_marks(run: RunResult, scale: float = 1.0) -> list[tuple[float, str]]:
    """plot_curves' mark where the crack reached the PD-FEM interface (displacement times
    `scale`), none if it did not: beyond it the curve overestimates the load (a fresh user
    wished to see it on the curve, not only in the summary)."""
    marks = [(run.interface_displacement, "crack reached the PD-FEM interface")]
    marks.append((run.continuum_displacement, "continuum strained as far as bonds fail"))
    marks = [(scale * at, label) for at, label in marks if at is not None]
    if len(marks) == 2 and marks[0][0] == marks[1][0]:  # one step: one line (Griffith's overlapped)
        return [(marks[0][0], f"{marks[0][1]}; {marks[1][1]}")]
    return marks


# what a demo's last line says of each limit: the peak came before it, or the run went past it
LIMITS = {
    "interface_damage_at_displacement": (
        "the crack reached the PD-FEM interface after it, at {at}",
        "past the PD-FEM interface, reached at {at}",
    ),
    "continuum_past_critical_at_displacement": (
        "the continuum was strained as far as bonds fail after it, at {at}",
        "past the continuum strained as far as bonds fail, at {at}",
    ),
}


def _first_limit(summary: Mapping) -> tuple[float | None, str]:
    """The displacement of the first limit of :data:`LIMITS` the run reached, and its key."""
    events = [(summary.get(key), key) for key in LIMITS if summary.get(key) is not None]
    return min(events, key=lambda e: abs(e[0])) if events else (None, "")


def peak_stands(summary: Mapping) -> bool:
    """Whether a run's peak is the model's own: the crack never reached the PD-FEM interface nor
    strained the continuum as far as bonds fail, or did after the peak (from its summary, see
    :func:`interface_summary`)."""
    at, before = _first_limit(summary)[0], summary.get("peak_before_interface")
    return at is None or (before is not None and abs(before[0]) >= abs(summary.get("peak_force", 0.0)))


def interface_note(summary: Mapping, scale: float = 1.0, unit: str = "m") -> str:
    """What a demo's last line adds when the crack reached the PD-FEM interface or strained the
    continuum as far as bonds fail (from its summary: see :func:`interface_summary`),
    displacements times `scale`."""
    (at, key), before = _first_limit(summary), summary.get("peak_before_interface")
    if at is None or before is None:
        return ""
    after, past = LIMITS[key]
    where = f"{at * scale:.4g} {unit}"
    if peak_stands(summary):  # the peak came first
        return f" ({after.format(at=where)})"
    return f" ({past.format(at=where)}; before it: {before[0]:.6g} N at {before[1] * scale:.4g} {unit})"


def refuse_inverted_boxes(parser: argparse.ArgumentParser, args, names: list[str]) -> None:
    """Refuse box options ``X0 Y0 X1 Y1`` (argparse ``nargs=4``) without X0 < X1 and Y0 < Y1.

    Given upper right corner first, gmsh aborted the process with a C++ exception (fresh user).
    """
    for name in names:
        box = getattr(args, name)
        if box is not None and not (box[0] < box[2] and box[1] < box[3]):
            flag = "--" + name.replace("_", "-")
            parser.error(
                f"{flag} {' '.join(f'{v:g}' for v in box)}: give X0 Y0 X1 Y1 with X0 < X1 and Y0 < Y1"
            )


def positive_int(text: str) -> int:
    """argparse type: an integer > 0."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer > 0")
    return value


def check_initial_box(flag: str, value: float, box, dx: float, horizon: float) -> None:
    """Refuse a demo's initial PD box that is empty on the grid, naming the option that sized it.

    Args:
        flag, value: the option (``--start-box``) and its value, in horizons.
        box: (x0, y0, x1, y1) as snapped to the grid.
        dx, horizon: the grid spacing and the horizon (m).
    """
    if box[2] - box[0] < 0.5 * dx or box[3] - box[1] < 0.5 * dx:
        raise PdcoupleError(
            f"{flag} {value:g}: the initial PD zone {tuple(float(f'{v:.6g}') for v in box)} spans no grid "
            f"cell at dx = {dx:g} m; give at least {dx / horizon:.3g} horizons"
        )


def refuse_inapplicable(parser: argparse.ArgumentParser, args, rules) -> None:
    """Refuse options given where they have no effect (``--k-r`` with ``--law pmb``, say).

    Args:
        parser: the front that parsed `args` (its defaults tell what was given).
        args: the parsed arguments.
        rules: ``(dest, applies, where)`` triples: the option of ``dest`` is refused
            when its value is not the default and ``applies`` is false; ``where``
            says when it applies ("with --law bilinear").

    Exits through ``parser.error`` (status 2) on every rank alike: the arguments are.
    """
    for dest, applies, where in rules:
        if not applies and getattr(args, dest) != parser.get_default(dest):
            option = "--" + dest.replace("_", "-")
            parser.error(f"{option} has an effect only {where}; it would be ignored here")


def add_output_arguments(parser, out: str) -> None:
    """The output options of a damage demo's argparse front (``OUTPUT_OPTIONS``); `out` is the default."""
    a = parser.add_argument
    a("--out", default=out)
    a("--restart", action="store_true", help="resume from OUT/checkpoint.npz")
    a("--quiet", action="store_true")
    a("--no-pictures", action="store_true")
    a(
        "--fields-every",
        type=positive_int,
        default=1,
        help="write the XDMF fields every n steps (and the last)",
    )
    a("--stress", action="store_true", help="write strain and stress cell fields too (pdcouple.stress)")


def output_options(args) -> dict:
    """run_steps' keyword arguments from the output options of :func:`add_output_arguments`."""
    return dict(restart=args.restart, quiet=args.quiet, fields_every=args.fields_every, stress=args.stress)


def computed_arguments(args, *more_output: str) -> dict:
    """The parsed arguments without the output options (and `more_output`): for a run's fingerprint.

    PETSc options that only report (monitors, views, ``converged_reason``,
    ``options_left``) are left out of ``--petsc-option`` too: a run resumed with
    ``snes_monitor`` added was refused as another parameter set.
    """
    skip = OUTPUT_OPTIONS + more_output
    out = {k: v for k, v in vars(args).items() if k not in skip}
    if isinstance(out.get("petsc_option"), list):
        out["petsc_option"] = [kv for kv in out["petsc_option"] if not reports_only(kv.split("=", 1)[0])]
    return out


def reports_only(key: str) -> bool:
    """Whether PETSc option `key` (without prefix or '-') only prints or draws, changing no result."""
    key = key.lstrip("-")
    return (
        key.endswith(("_monitor", "_view", "converged_reason", "options_left"))
        or "_monitor_" in key
        or key == "malloc_dump"
    )


def _finish_killed_fields(out: Path, comm, progress, before: float | None) -> None:
    """The fields files of the killed run (or runs) as time series of the times below `before`; a
    damaged one is reported, not fatal."""
    try:
        for path in finish_fields(out, comm, before):
            progress.note(f"finished {path} (left open by the run that stopped)")
    except PdcoupleError as err:
        progress.note(f"{err}; the run goes on")


def check_output(out: str | Path, comm, *, restart: bool = False, fingerprint: dict | None = None) -> Path:
    """Refuse, before the model is built, an output directory that :func:`run_steps` would refuse
    once it is (collective; a PdcoupleError on every rank). Nothing is created or taken.

    Refused: `out` (or a directory on its path) is a file or not writable; another run is using
    it; it holds the checkpoint of a run that did not end and `restart` is false; with `restart`,
    its checkpoint was written with another `fingerprint` (the caller's entries: ``run_steps``
    compares the model's once it exists). Call it as a script starts, with the arguments that it
    will pass to :func:`run_steps`: a large model's mesh and families took minutes before a typo
    in ``--out`` was named.
    """
    check_fingerprint(comm, fingerprint, FINGERPRINT_KEYS)
    out = Path(out)

    def why() -> str | None:
        there = out
        while not os.path.lexists(there) and there != there.parent:  # a dangling symlink is there
            there = there.parent
        if there.is_symlink() and not there.exists():  # start()'s mkdir(exist_ok=True) raised on it
            target = os.readlink(there)
            return f"cannot create output directory {out}: {there} is a symlink to {target}, which is missing"
        if there == out and not out.is_dir():
            return f"output directory {out} is a file"
        if not there.is_dir():
            return f"cannot create output directory {out}: {there} is a file"
        if not os.access(there, os.W_OK | os.X_OK):
            return (
                f"output directory {out} is not writable"
                if there == out
                else (f"cannot create output directory {out}: {there} is not writable")
            )
        if there != out:
            return None  # a new directory: nothing in it yet
        checkpoint = out / CHECKPOINT_FILE
        stale = lock_refusal(out, restart, checkpoint)
        if stale or not (restart and fingerprint):
            return stale
        return caller_mismatch(checkpoint, fingerprint)

    message = None
    if comm.rank == 0:
        try:
            message = why()
        except Exception as err:  # noqa: BLE001 - any failure on rank 0 must reach every rank
            message = f"cannot check output directory {out}: {type(err).__name__}: {err}"
    raise_on_all(comm, comm.bcast(message, root=0), PdcoupleError)
    return out


def start(out: str | Path, comm, fields_every: int = 1) -> tuple[Path, object, float]:
    """Check the output options, create the output directory (rank 0, then everyone waits); the start time."""
    check_integer("fields_every", fields_every, 1)
    out = Path(out)
    run_on_root(comm, lambda: out.mkdir(parents=True, exist_ok=True), f"cannot create output directory {out}")
    return out, comm, time.perf_counter()


def wall_time(comm, t0: float) -> float:
    """Seconds since `t0` on the slowest rank (the same on every rank)."""
    from mpi4py import MPI

    return comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)


class Recorder:
    """What a run writes after every accepted step: XDMF fields, curve.csv, the progress line.

    Args:
        problem: the damage problem (its ``u``, ``node_damage()`` and ``model``).
        xdmf, curve_csv: output files.
        progress: the run's :class:`~pdcouple.io.Progress`.
        max_load: load factor of the last step (its fields are always written).
        fields_every: write fields every n steps.
        displacement: the run's load-point displacement at a load factor. The
            fields' time axis (which must increase) is the displacement where
            it increases with the load factor over the run, else the load factor.
        stress: also write the strain and stress cell fields (:mod:`pdcouple.stress`).

    ``columns(stepper)`` and ``header`` give curve.csv's content (attributes, so
    a variant of the run can replace them).
    """

    def __init__(
        self,
        problem,
        xdmf: Path,
        curve_csv: Path,
        progress,
        max_load: float,
        fields_every: int = 1,
        displacement=None,
        stress: bool = False,
    ):
        self.problem, self.curve_csv, self.progress = problem, curve_csv, progress
        self.stress = bool(stress)
        self.max_load, self.fields_every = max_load, fields_every
        self.time_is_displacement = displacement is None or increasing(displacement, max_load)
        if not self.time_is_displacement:
            progress.note("fields: time = load factor (the displacement does not increase with it)")
        self.writer = FieldWriter(problem.model, xdmf)
        self.columns = lambda stepper: curve_columns(stepper.curve)
        self.header = _header(problem.model.length_unit, problem.model.length_unit)
        self.written = -1

    @property
    def header(self) -> str | list[str] | None:
        """The ``#`` comment lines at the top of curve.csv."""
        return self.csv.header

    @header.setter
    def header(self, value: str | list[str] | None) -> None:
        self.csv = CsvLog(self.curve_csv, value)

    def write_fields(self, rec) -> None:
        p = self.problem
        t = rec.displacement if self.time_is_displacement else rec.load
        fields = {"damage": p.node_damage()}
        if not p.law.smooth:  # a softening law: its process zone too
            fields["softening"] = p.node_damage(softening=True)
        cells = stress_fields(p.model, p.u) if self.stress else None
        self.writer.write(t, u=p.u, fields=fields, cell_fields=cells)
        self.written = rec.step

    def on_step(self, stepper, rec) -> None:
        if rec.step % self.fields_every == 0 or rec.load >= self.max_load * (1 - 1e-12):
            self.write_fields(rec)
        self.csv.write(self.columns(stepper), self.problem.comm)
        self.progress.step(
            rec.step, rec.displacement, rec.reaction, rec.broken, rec.newton, rec.imbalance, cuts=rec.cuts
        )

    def write_last(self, stepper) -> None:
        """After a failure: the fields of the last accepted step (the state is back there)."""
        last = stepper.curve.records[-1]
        if self.written != last.step:
            if self.writer.model is not self.problem.model:  # an adaptive zone went back
                self.writer.relabel(self.problem.model)
            self.write_fields(last)

    def close(self, keep_index: bool = False) -> None:
        self.writer.close(keep_index)


def increasing(displacement, max_load: float, samples: int = 201) -> bool:
    """Whether ``displacement(lam)`` increases strictly over 0 <= lam <= max_load (sampled)."""
    d = np.array([float(displacement(lam)) for lam in np.linspace(0.0, max_load, samples)])
    return bool(np.all(np.diff(d) > 0))


def _header(unit: str, length: str = "m") -> list[str]:
    """curve.csv's comment lines: the displacement in `unit`, energies in N times `length`."""
    return [
        f"load history of a pdcouple run; displacement in {unit}, reaction in N,",
        "broken = physical bonds broken so far (PD-PD pairs once), newton = Newton iterations of the step,",
        "imbalance = |sum of internal forces| / load scale (overall equilibrium, 0 if conservative),",
        "new_broken = bonds broken in the step, load = load factor, solves = equilibrium (Newton) solves",
        "of the step (PMB: one per round of breaking bonds; each Newton iteration solves a linear system),",
        "residual = last residual norm (N), cuts = halvings of the step, elapsed = s since the run started,",
        "work = work of the loads and reactions so far, elastic_energy = u . f_int / 2 (what unloading",
        "gives back), dissipated = work - elastic_energy (broken and softened bonds), all three in "
        f"N {length}",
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
        "work",
        "elastic_energy",
        "dissipated",
    ]
    return {k: cols[k] for k in order}
