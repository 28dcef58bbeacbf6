"""Reliability of the Python API (issue #18): run-length limits, dt, CLIK speed limits, the
metrics against docs/metrics.md, and the underwater constructors."""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import pytest

from taskprio import models
from taskprio.control.clik import CLIK, VELOCITY_LIMIT_SIZE, VELOCITY_LIMIT_VALUE
from taskprio.errors import TaskprioError
from taskprio.report.metrics import TOP_LEVEL_KEYS, compute_metrics
from taskprio.robot import Robot
from taskprio.sim.base import ControlOutput
from taskprio.sim.simulate import (
    DT_ABOVE_DURATION,
    DT_TOO_SMALL,
    MAX_TICKS,
    MIN_DT,
    RUN_TOO_LONG,
    simulate,
)
from taskprio.sim.trajectory import Trajectory
from taskprio.stack import Stack
from taskprio.tasks import PositionTask, PostureTask
from taskprio.underwater import model as uw_model
from taskprio.underwater import parameters as uw_par
from taskprio.underwater import vehicles as uw_veh

DOCS = Path(__file__).resolve().parents[1] / "docs"


class Still:
    """A velocity controller commanding zero, with optional extras of ``extra_size`` floats."""

    command_kind = "velocity"
    level_names = ("one",)

    def __init__(self, nv: int, extra_size: int = 0) -> None:
        self.nv, self.extra_size, self.calls = nv, extra_size, 0

    def __call__(self, t: float, q: Any, v: Any) -> ControlOutput:
        self.calls += 1
        extras = {"big": np.zeros(self.extra_size)} if self.extra_size else {}
        return ControlOutput(np.zeros(self.nv), [0.0], [1.0], [0.0], extras)


@pytest.fixture(scope="module")
def planar3() -> Robot:
    return models.load("planar3")


# ----------------------------------------------------------------------------- item 5
@pytest.mark.parametrize(
    ("dt", "duration", "message"),
    [
        (1e-320, 1.0, DT_TOO_SMALL.format(name="dt", dt=1e-320, floor=MIN_DT)),
        (5.0, 1.0, DT_ABOVE_DURATION.format(dt=5.0, duration=1.0)),
        (
            1e-6,
            3600.0,
            RUN_TOO_LONG.format(ticks=3_600_000_001, duration=3600.0, dt=1e-6, limit=MAX_TICKS),
        ),
        (math.nan, 1.0, "dt must be finite and > 0"),
        (0.01, math.inf, "duration must be finite and > 0"),
    ],
)
def test_run_length_is_checked_before_the_first_tick(
    planar3: Robot, dt: float, duration: float, message: str
) -> None:
    ctrl = Still(planar3.nv)
    with pytest.raises(TaskprioError) as info:
        simulate(planar3, ctrl, planar3.neutral(), dt=dt, duration=duration, plant="kinematic")
    assert message in str(info.value)
    assert ctrl.calls == 0


def test_record_size_is_capped_with_the_number_in_the_message(planar3: Robot) -> None:
    # 100 000 floats of extras per tick: 3001 ticks would need about 2.3 GB of record.
    ctrl = Still(planar3.nv, extra_size=100_000)
    with pytest.raises(TaskprioError, match=r"3001 control ticks would record about 2\d{3} MB"):
        simulate(planar3, ctrl, planar3.neutral(), dt=0.01, duration=30.0, plant="kinematic")
    assert ctrl.calls == 1  # the first tick tells the extras' size; nothing more ran


def test_a_run_at_the_limits_keeps_every_tick(planar3: Robot) -> None:
    traj = simulate(
        planar3, Still(planar3.nv), planar3.neutral(), dt=0.5, duration=0.5, plant="kinematic"
    )
    assert len(traj) == 2 and traj.t[-1] == 0.5 and not traj.partial


@pytest.mark.parametrize("dt", [math.nan, math.inf, -0.1, "x"])
def test_integrate_validates_dt(planar3: Robot, dt: Any) -> None:
    with pytest.raises(TaskprioError, match="dt must"):
        planar3.integrate(planar3.neutral(), np.ones(planar3.nv), dt)


def test_integrate_with_zero_dt_returns_q(planar3: Robot) -> None:
    q = planar3.neutral() + 0.1
    np.testing.assert_array_equal(planar3.integrate(q, np.ones(planar3.nv), 0.0), q)


# ----------------------------------------------------------------------------- item 11
def _clik(robot: Robot, limit: Any) -> CLIK:
    robot.update(robot.neutral())
    tip = PositionTask("tip", robot.frame_names[-1], robot.frame_position(robot.frame_names[-1]))
    tip.target = tip.target + np.array([0.05, 0.05, 0.0])
    stack = Stack([tip, PostureTask("posture", robot.neutral() + 0.2, kp=1.0)])
    return CLIK(robot, stack, velocity_limit=limit)


@pytest.mark.parametrize("limit", [[1.0, 1.0], np.ones((3, 1))])
def test_velocity_limit_of_the_wrong_size_is_named(planar3: Robot, limit: Any) -> None:
    shape = np.asarray(limit).shape
    with pytest.raises(TaskprioError) as info:
        _clik(planar3, limit)
    assert str(info.value) == VELOCITY_LIMIT_SIZE.format(nv=planar3.nv, shape=shape)


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan])
def test_velocity_limit_zero_negative_nan_refused(planar3: Robot, bad: float) -> None:
    with pytest.raises(TaskprioError) as info:
        _clik(planar3, [np.inf, bad, 1.0])
    assert str(info.value) == VELOCITY_LIMIT_VALUE.format(index=1, value=bad)


def test_inf_means_no_limit_and_bounds_a_subset(planar3: Robot) -> None:
    q = planar3.neutral() + 0.3
    free = _clik(planar3, None)(0.0, q, np.zeros(3)).command
    assert np.all(np.abs(free) > 1e-3)
    unlimited = _clik(planar3, np.inf)(0.0, q, np.zeros(3))
    np.testing.assert_allclose(unlimited.command, free, atol=1e-14)
    assert unlimited.extras["velocity_scale"] == 1.0
    bound = 0.5 * abs(free[2])
    one = _clik(planar3, [np.inf, np.inf, bound])(0.0, q, np.zeros(3))
    assert abs(one.command[2]) == pytest.approx(bound)
    np.testing.assert_allclose(one.command, free * bound / abs(free[2]), rtol=1e-12)


def test_robot_velocity_limits_work_on_a_floating_base() -> None:
    robot = uw_veh.bluerov2_manipulator().robot
    assert np.all(np.isinf(robot.velocity_limits[:6]))
    robot.update(robot.neutral())
    stack = Stack([PostureTask("posture", robot.neutral(), kp=1.0)])
    ctrl = CLIK(robot, stack, velocity_limit=robot.velocity_limits)
    assert ctrl.velocity_limit is not None and ctrl.velocity_limit.shape == (robot.nv,)


# ----------------------------------------------------------------------------- item 12
def _documented_types() -> dict[str, set[str]]:
    """Key -> the JSON types the first table of docs/metrics.md gives it."""
    types: dict[str, set[str]] = {}
    text = (DOCS / "metrics.md").read_text(encoding="utf-8")
    for line in text.split("Each entry of `levels`")[0].splitlines():
        m = re.match(r"\| `(\w+)` \| ([^|]+(?:\\\|[^|]+)*) \|", line)
        if m and m.group(1) in TOP_LEVEL_KEYS:
            types[m.group(1)] = {t.strip() for t in m.group(2).split("\\|")}
    return types


def _json_type(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "bool"
    if isinstance(value, int):
        return "integer"
    return {float: "number", str: "string", list: "array", dict: "object"}[type(value)]


def _trajectory(ticks: int, *, kind: str = "velocity", nan_level: bool = False) -> Trajectory:
    t = 0.01 * np.arange(ticks)
    z = np.zeros((ticks, 3))
    err = np.full((ticks, 1), np.nan) if nan_level else np.ones((ticks, 1))
    return Trajectory(
        t, z, z, z, z, err, err.copy(), err.copy(), np.ones(ticks), ["one"],
        meta={"command_kind": kind, "dt": 0.01, "duration": 0.01 * max(ticks - 1, 0)},
    )  # fmt: skip


def test_docs_list_every_metrics_key_in_order() -> None:
    assert tuple(_documented_types()) == TOP_LEVEL_KEYS


@pytest.mark.parametrize(
    "traj",
    [
        _trajectory(0),
        _trajectory(1),
        _trajectory(5, nan_level=True),
        _trajectory(5, kind="acceleration"),
        _trajectory(5),
    ],
    ids=["no tick", "one tick", "level never active", "acceleration, kinematic", "plain"],
)
def test_metrics_edge_cases_have_the_documented_types(traj: Trajectory) -> None:
    documented = _documented_types()
    m = compute_metrics(traj)
    for key in TOP_LEVEL_KEYS:
        assert _json_type(m[key]) in documented[key], (key, m[key])
    assert m["simulated_time"] == pytest.approx(traj.t[-1] if len(traj) else 0.0)
    assert m["peak_torque"] is None  # no torque: velocity, or acceleration on a kinematic plant


def test_simulated_time_of_a_complete_run_is_its_duration(planar3: Robot) -> None:
    traj = simulate(
        planar3, Still(planar3.nv), planar3.neutral(), dt=0.01, duration=0.2, plant="kinematic"
    )
    m = compute_metrics(traj)
    assert m["simulated_time"] == pytest.approx(0.2) == m["duration"]
    assert m["ticks"] == 21


def _ghost() -> Robot:
    """A free-flying body without mass."""
    model = pin.Model()
    jid = model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "base_joint")
    model.appendBodyToJoint(jid, pin.Inertia.Zero(), pin.SE3.Identity())
    model.addJointFrame(jid)
    model.addBodyFrame("base", jid, pin.SE3.Identity(), -1)
    model.gravity = pin.Motion(np.array([0.0, 0.0, 9.81]), np.zeros(3))
    return Robot(model, name="ghost")


def test_a_massless_underwater_model_is_refused() -> None:
    with pytest.raises(TaskprioError) as info:
        uw_model.UnderwaterModel(_ghost(), [uw_par.LinkHydro("base")])
    assert str(info.value) == uw_model.MASSLESS.format(name="ghost")
    # Added mass in every direction gives it inertia: accepted.
    uw_model.UnderwaterModel(_ghost(), [uw_par.LinkHydro("base", added_mass=np.eye(6))])


_FOSSEN = {
    "M_RB": pin.Inertia(10.0, np.zeros(3), np.eye(3)).matrix(),
    "M_A": np.eye(6),
    "D_linear": np.eye(6),
    "D_quadratic": np.eye(6),
    "weight": 98.1,
    "buoyancy": 98.1,
    "r_g": np.zeros(3),
    "r_b": np.zeros(3),
}


@pytest.mark.parametrize(
    ("build", "words"),
    [
        (lambda: uw_veh.fossen_vehicle(**{**_FOSSEN, "M_A": "abc"}), "M_A must be a real"),
        (lambda: uw_veh.fossen_vehicle(**{**_FOSSEN, "M_A": 1j * np.eye(6)}), "M_A must be a real"),
        (lambda: uw_veh.fossen_vehicle(**{**_FOSSEN, "thrusters": [1]}), "thrusters[0] must be"),
        (lambda: uw_veh.fossen_vehicle(**{**_FOSSEN, "current": "x"}), "current must be"),
        (lambda: uw_veh.fossen_vehicle(**{**_FOSSEN, "name": 3}), "name must be"),
        (lambda: uw_veh.fossen_vehicle(**{**_FOSSEN, "shape": "x"}), "shape must be"),
        (lambda: uw_veh.eelume_snake("a"), "n_links must be an integer"),  # type: ignore[arg-type]
        (lambda: uw_veh.bluerov2_manipulator(rho=-1.0), "rho must be finite and > 0"),
        (lambda: uw_par.LinkHydro(3), "frame must be a frame name"),  # type: ignore[arg-type]
        (lambda: uw_par.LinkHydro("b", strips="x"), "strips must be"),  # type: ignore[arg-type]
        (lambda: uw_par.LinkHydro("b").scaled(-1.0), "factor must be finite and >= 0"),
        (lambda: uw_par.LinkHydro.from_sname("b", center_of_buoyancy="x"), "center_of_buoyancy"),
        (lambda: uw_par.cylinder_link("b", radius=0.1, length=1, n_strips=math.inf), "n_strips"),  # type: ignore[arg-type]
        (lambda: uw_par.cylinder_link("b", radius=0.1, length=1, drag_coefficient=-1), "drag"),
        (lambda: uw_par.cylinder_inertia(-1.0, 0.1, 1.0), "mass must be finite and > 0"),
        (lambda: uw_par.spheroid_added_mass(1.0, 0.2, rho=-1.0), "rho must be finite and > 0"),
        (lambda: uw_par.Ellipsoid((1.0, 0.0, 1.0)), "semi_axes must be > 0"),
        (lambda: uw_par.StripDrag(np.zeros((2, 3)), np.ones(3), 1.0, 1.0), "axis must be a unit"),
        (lambda: uw_model.UnderwaterModel("robot"), "robot must be a taskprio.Robot"),  # type: ignore[arg-type]
    ],
)
def test_underwater_constructors_raise_taskprio_errors(build: Any, words: str) -> None:
    with pytest.raises(TaskprioError) as info:
        build()
    assert words in str(info.value)
