"""Limit tasks (taskprio.tasks.limits) against closed forms and independent computations.

Position limits: one step of any velocity inside the bounds keeps q within its limits and
covers at most the gain's fraction of the distance to them (checked by integrating with
Pinocchio). Velocity and acceleration limits: the model's numbers and the velocity one step of
bounded acceleration reaches. Torque limits: for accelerations at and inside the bounds the
torque from Pinocchio's RNEA (never formed from M and h here) is within the limits.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from taskprio.errors import TaskprioError
from taskprio.hierarchy.hqp import Level, resolve_hqp
from taskprio.robot import Robot
from taskprio.tasks.limits import (
    JointAccelerationLimits,
    JointPositionLimits,
    JointVelocityLimits,
    TorqueLimits,
)

DT = 0.01


def _samples(rng: np.random.Generator, lower: np.ndarray, upper: np.ndarray, count: int):
    """Points inside the box and on its corners' faces (finite bounds)."""
    for _ in range(count):
        t = rng.uniform(size=lower.size)
        t[rng.random(lower.size) < 0.3] = 0.0
        t[rng.random(lower.size) < 0.3] = 1.0
        yield lower + t * (upper - lower)


def test_position_limits_keep_one_step_inside(panda: Robot) -> None:
    rng = np.random.default_rng(1)
    lo, hi = panda.position_limits
    for gain in (0.2, 0.5, 1.0):
        task = JointPositionLimits(panda, gain=gain)
        for _ in range(20):
            q = panda.random_configuration(rng)
            panda.update(q)
            J, lower, upper = task.bounds(panda, dt=DT)
            assert J.shape == (task.v_indices.size, panda.nv)
            assert np.all(lower <= upper)
            for dq in _samples(rng, lower, upper, 10):
                v = np.zeros(panda.nv)
                v[task.v_indices] = dq
                q1 = pin.integrate(panda.model, q, v * DT)
                iq = task.v_indices  # Panda: q and v indices coincide
                assert np.all(q1[iq] <= hi[iq] + 1e-12) and np.all(q1[iq] >= lo[iq] - 1e-12)
                moved = np.abs(q1[iq] - q[iq])
                room = np.where(dq >= 0, hi[iq] - q[iq], q[iq] - lo[iq])
                assert np.all(moved <= gain * room + 1e-12)
            np.testing.assert_allclose(J @ np.ones(panda.nv), np.ones(task.v_indices.size))


def test_position_limits_rows_are_the_limited_joints(arm: Robot) -> None:
    task = JointPositionLimits(arm)
    lo, hi = arm.position_limits
    finite = np.flatnonzero(np.isfinite(lo) & np.isfinite(hi))
    np.testing.assert_array_equal(task.v_indices, finite)


def test_velocity_limits_are_the_model_limits(panda: Robot) -> None:
    task = JointVelocityLimits(panda)
    J, lower, upper = task.bounds(panda, dt=DT)
    vmax = np.asarray(panda.model.velocityLimit)
    np.testing.assert_array_equal(J, np.eye(panda.nv))
    np.testing.assert_array_equal(upper, vmax)
    np.testing.assert_array_equal(lower, -vmax)


def test_acceleration_limits_reach_of_one_step(panda: Robot) -> None:
    rng = np.random.default_rng(2)
    amax = rng.uniform(1.0, 10.0, size=panda.nv)
    task = JointAccelerationLimits(panda, amax)
    q = panda.random_configuration(rng)
    v0 = rng.normal(size=panda.nv)
    panda.update(q, v0)
    J, lower, upper = task.bounds(panda, dt=DT)
    for v in _samples(rng, lower, upper, 50):
        acc = (J.T @ v - v0)[task.v_indices] / DT  # finite-difference acceleration
        assert np.all(np.abs(acc) <= amax + 1e-9)
    scalar = JointAccelerationLimits(panda, 5.0).bounds(panda, dt=DT)
    np.testing.assert_allclose(scalar[2] - scalar[1], 2 * 5.0 * DT * np.ones(panda.nv))


def test_torque_limits_hold_through_rnea(panda: Robot) -> None:
    rng = np.random.default_rng(3)
    tmax = np.asarray(panda.model.effortLimit)
    task = TorqueLimits(panda)
    data = panda.model.createData()
    for _ in range(10):
        q = panda.random_configuration(rng)
        v = rng.normal(size=panda.nv)
        panda.update(q, v)
        J, lower, upper = task.bounds(panda, dt=DT)
        target = rng.normal(scale=50.0, size=panda.nv)  # accelerations asking too much
        res = resolve_hqp([Level(J, lower, upper), Level(np.eye(panda.nv), target)])
        tau = pin.rnea(panda.model, data, q, v, res.x)
        assert np.all(np.abs(tau) <= tmax * (1 + 1e-9) + 1e-9)
        # The rows are exactly tau = M a + h on the limited joints (any a).
        a = rng.normal(size=panda.nv)
        np.testing.assert_allclose(
            J @ a,
            pin.rnea(panda.model, data, q, v, a) - pin.rnea(panda.model, data, q, v, 0 * a),
            atol=1e-9,
        )


def test_limits_through_the_hqp_keep_the_joints_inside(panda: Robot) -> None:
    """Hard position and velocity limits on top of a target velocity that violates both."""
    rng = np.random.default_rng(4)
    pos, vel = JointPositionLimits(panda, gain=0.5), JointVelocityLimits(panda)
    lo, hi = panda.position_limits
    q = panda.random_configuration(rng)
    for _ in range(200):
        panda.update(q)
        levels = [Level(*pos.bounds(panda, dt=DT)), Level(*vel.bounds(panda, dt=DT))]
        want = rng.normal(scale=20.0, size=panda.nv)
        res = resolve_hqp([*levels, Level(np.eye(panda.nv), want)])
        assert res.levels[0].slack_norm == 0.0 and res.levels[1].slack_norm == 0.0
        assert np.all(np.abs(res.x) <= panda.velocity_limits * (1 + 1e-9))
        q = pin.integrate(panda.model, q, res.x * DT)
        assert np.all(q <= hi + 1e-12) and np.all(q >= lo - 1e-12)


def test_bad_arguments(panda: Robot) -> None:
    with pytest.raises(TaskprioError, match="gain"):
        JointPositionLimits(panda, gain=1.5)
    with pytest.raises(TaskprioError, match="dt"):
        JointPositionLimits(panda).bounds(panda, dt=0.0)
    with pytest.raises(TaskprioError, match="acceleration limits"):
        JointAccelerationLimits(panda, -1.0)
    with pytest.raises(TaskprioError, match="acceleration limits"):
        JointAccelerationLimits(panda, [1.0, 2.0])
    with pytest.raises(TaskprioError, match="velocity limits"):
        JointVelocityLimits(panda, limits=np.zeros(panda.nv))


def test_floating_base_gets_no_rows() -> None:
    robot = Robot(pin.buildSampleModelHumanoid())
    assert robot.floating_base
    for task in (
        JointVelocityLimits(robot, limits=np.ones(robot.nv)),
        JointAccelerationLimits(robot, 1.0),
    ):
        assert task.v_indices.min() >= 6
        assert task.v_indices.size == robot.nv - 6


def test_acceleration_level_rows_keep_the_next_state_inside(panda: Robot) -> None:
    """At acceleration level (taskprio.stack.bound_rows) every acceleration inside the rows
    keeps, after one semi-implicit Euler step v+ = v + a dt, q+ = q (+) v+ dt (Pinocchio),
    the joints inside their limits, their speeds within the limits and |a| within the
    acceleration limits; TorqueLimits' rows are its own (on accelerations already)."""
    from taskprio.stack import bound_rows

    rng = np.random.default_rng(5)
    lo, hi = panda.position_limits
    vmax = panda.velocity_limits
    amax = rng.uniform(5.0, 50.0, size=panda.nv)
    pos, vel = JointPositionLimits(panda), JointVelocityLimits(panda)
    acc = JointAccelerationLimits(panda, amax)
    for _ in range(20):
        q = panda.random_configuration(rng)
        v = rng.uniform(-1.0, 1.0, size=panda.nv) * vmax * 0.5
        panda.update(q, v)
        for task, check in (
            (pos, lambda a, q1, v1: np.all(q1 <= hi + 1e-12) and np.all(q1 >= lo - 1e-12)),
            (vel, lambda a, q1, v1: np.all(np.abs(v1) <= vmax * (1 + 1e-12))),
            (acc, lambda a, q1, v1: np.all(np.abs(a) <= amax * (1 + 1e-12))),
        ):
            J, lower, upper = bound_rows(task, panda, DT, acceleration=True)
            np.testing.assert_array_equal(J, task.bounds(panda, dt=DT)[0])
            for a_rows in _samples(rng, lower, upper, 10):
                a = J.T @ a_rows
                v1 = v + DT * a
                q1 = pin.integrate(panda.model, q, v1 * DT)
                assert check(a, q1, v1), type(task).__name__
    tau = TorqueLimits(panda)
    assert tau.variable == "acceleration"
    got = bound_rows(tau, panda, DT, acceleration=True)
    for a, b in zip(got, tau.bounds(panda, dt=DT)):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(TaskprioError, match="TorqueLimits bounds joint accelerations"):
        bound_rows(tau, panda, DT, acceleration=False)
