"""crack_path: the tracer follows a known curve of damaged nodes and a computed crack (1-3 ranks)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from _support import cantilever_problem, cantilever_stepper, expect_error, load_demo
from mpi4py import MPI

import pdcouple as pdc
from pdcouple.crackpath import crack_path
from pdcouple.errors import PdcoupleError
from pdcouple.stepping import StepControl

pytestmark = pytest.mark.mpi

COMM = MPI.COMM_WORLD
DX = 1e-3
RECTANGLE = Path(__file__).resolve().parents[1] / "meshes" / "rectangle.py"


@pytest.fixture(scope="module")
def plate():
    """A pure PD plate of 40 x 30 mm at dx = 1 mm."""
    domain = pdc.mesh_from_script(RECTANGLE, COMM, length=0.04, height=0.03, dx=DX, pd_box=None, cell="quad")
    return pdc.CoupledModel(domain, pdc.Material(E=7e10, nu=1 / 3), pd_zone="all")


def _arc(t):
    """A crack that kinks up from (5, 10) mm: a circle of radius 20 mm through it, centre above."""
    c, r = np.array([0.005, 0.030]), 0.020
    a = -0.5 * math.pi + t  # t = 0 at the bottom of the circle, (5, 10) mm
    return c + r * np.column_stack([np.cos(a), np.sin(a)])


def _distance_to_arc(p, t_max):
    t = np.linspace(0.0, t_max, 4001)
    q = _arc(t)
    return np.min(np.linalg.norm(p[:, None, :] - q[None, :, :], axis=2), axis=1)


def test_the_path_follows_a_curved_band_of_damaged_nodes(plate):
    """Damage 0.45 on the nodes within 0.75 dx of a 60 degree arc, 0.1 elsewhere: the path keeps
    within half a cell of the arc, ends on the band's last nodes, within a cell and a half of the
    arc's end, and is as long as the arc to two cells."""
    t_max = math.radians(60.0)
    x = plate.nodes.x[: plate.nodes.n_owned]
    damage = np.where(_distance_to_arc(x, t_max) <= 0.75 * DX, 0.45, 0.1)
    path = crack_path(plate, damage, start=_arc(np.zeros(1))[0], direction=(1.0, 0.0))
    assert COMM.allgather(path.tobytes()) == [path.tobytes()] * COMM.size  # the same on every rank
    assert len(path) > 10
    off = _distance_to_arc(path, t_max)
    assert np.max(off[:-1]) < 0.5 * DX and off[-1] <= 0.75 * DX  # the last: a node of the band's end
    end = _arc(np.array([t_max]))[0]
    assert np.linalg.norm(path[-1] - end) < 1.5 * DX
    length = np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1))
    assert length == pytest.approx(0.020 * t_max, abs=2 * DX)


def test_the_path_of_the_cantilever_crack_ends_at_its_farthest_broken_bond():
    """The coarse PMB cantilever: the path from the cut's tip runs along the crack line and ends
    where the farthest broken bond across it lies (crack_front, from the bonds themselves)."""
    demo = load_demo("cantilever")
    g, model, problem, _ = cantilever_problem(COMM, "coupled")
    with problem:
        cantilever_stepper(problem, StepControl(steps=30)).run()
        front = demo.crack_front(model, problem, g["crack_y"])
        path = crack_path(
            model, problem.node_damage(), start=(demo.CRACK_TIP, g["crack_y"]), direction=(1, 0)
        )
    dx = model.grid.dx
    assert front > demo.CRACK_TIP + 3 * dx  # the crack grew
    assert np.max(np.abs(path[:, 1] - g["crack_y"])) < 0.5 * dx
    assert abs(path[-1, 0] - front) <= 1.5 * dx


def test_run_steps_calls_on_step_after_every_accepted_step(shared_tmp):
    """A research user's per-step hook (here the crack's length, traced collectively) on every
    rank: once for the initial state and once per accepted step, with its record."""
    from pdcouple.runner import run_steps

    demo = load_demo("cantilever")
    g, model, problem, _ = cantilever_problem(COMM, "coupled")
    tip, seen = (demo.CRACK_TIP, g["crack_y"]), []

    def hook(stepper, rec):
        path = crack_path(model, stepper.problem.node_damage(), start=tip, direction=(1, 0))
        seen.append((rec.step, rec.broken, float(path[-1, 0] - tip[0])))

    with problem:
        run = run_steps(problem, StepControl(steps=20), shared_tmp, reaction="top", quiet=True, on_step=hook)
    assert [(s, b) for s, b, _ in seen] == [(r.step, r.broken) for r in run.curve.records]
    assert [s for s, *_ in seen] == list(range(21))
    grown = np.array([length for *_, length in seen])
    assert grown[-1] > 3 * model.grid.dx and np.all(np.diff(grown) >= -model.grid.dx)


def test_bad_arguments_are_named(plate):
    damage = np.zeros(plate.nodes.n_owned)
    expect_error(PdcoupleError, lambda: crack_path(plate, damage, (0.0,)), "start [0.0] is not a point")
    expect_error(PdcoupleError, lambda: crack_path(plate, damage, (0, 0), (0, 0)), "is not a direction")
    expect_error(PdcoupleError, lambda: crack_path(plate, damage, (0, 0), step=-1.0), "step")
    assert len(crack_path(plate, damage, (0.01, 0.01))) == 1  # nothing damaged: the start alone


@pytest.mark.parametrize("angle", [5.0, -5.7, -10.0, -20.0, 100.0])
def test_the_path_turns_where_the_crack_kinks_at_its_start(plate, angle):
    """An initial crack at 45 degrees ending at (15, 15.5) mm (half-way between node rows, as crack
    lines are), its nodes damaged, and the grown crack leaving it at `angle` degrees from the x axis
    (kinks of -40 to -65 and +55 degrees), 10 mm long; traced from the tip in the initial crack's
    direction. With the first step in the same 60 degree cone as the others, a user's 45-degree
    crack stopped after one step, and so did one of these."""
    tip, L = np.array([0.015, 0.0155]), 0.010
    a = math.radians(angle)
    end = tip + L * np.array([math.cos(a), math.sin(a)])
    x = plate.nodes.x[: plate.nodes.n_owned]
    initial = tip - 0.008 * np.array([1, 1]) / math.sqrt(2)
    near = np.minimum(_to_segment(x, tip, end), _to_segment(x, initial, tip))
    damage = np.where(near <= 0.75 * DX, 0.45, 0.0)
    path = crack_path(plate, damage, start=tip, direction=(1, 1))
    assert np.linalg.norm(path[-1] - end) < 1.5 * DX, path
    assert np.max(_to_segment(path[1:], tip, end)) <= 0.75 * DX


def _to_segment(points, p, q):
    """Distance of each point to the segment p q."""
    t = np.clip((points - p) @ (q - p) / ((q - p) @ (q - p)), 0.0, 1.0)
    return np.linalg.norm(points - (p + t[:, None] * (q - p)), axis=1)


def test_the_path_stops_at_another_crack_or_at_a_length(plate):
    """Two notches from the plate's sides, 5 mm deep at y = 15.5 mm, whose cracks grew into each
    other: one band of damaged nodes from edge to edge. From the left tip the path ran on along
    the right notch to the plate's edge (fresh user); `stop_at` ends it at that notch, within a
    step, and `max_length` after 10 mm."""
    y = 0.0155
    left, right = [(0.0, y), (0.005, y)], [(0.040, y), (0.035, y)]
    x = plate.nodes.x[: plate.nodes.n_owned]
    damage = np.where(np.abs(x[:, 1] - y) <= 0.75 * DX, 0.45, 0.0)
    start, ahead = (0.005, y), (1.0, 0.0)
    along = crack_path(plate, damage, start, ahead)
    assert along[-1, 0] >= 0.040 - DX  # the band runs to the far edge
    stopped = crack_path(plate, damage, start, ahead, stop_at=[left, right])  # its own notch too
    assert 0.035 - 2 * DX <= stopped[-1, 0] <= 0.035 and len(stopped) > 20
    short = crack_path(plate, damage, start, ahead, max_length=0.010)
    length = np.sum(np.linalg.norm(np.diff(short, axis=0), axis=1))
    assert 0.010 - DX < length <= 0.010 + 1e-12
    expect_error(PdcoupleError, lambda: crack_path(plate, damage, start, max_length=0.0), "max_length")
