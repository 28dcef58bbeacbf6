"""A Stack holding bound tasks (limits, collision avoidance) is solved by resolve_hqp."""

from __future__ import annotations

import numpy as np
import pytest

import taskprio as tp
from taskprio.hierarchy import Level, resolve_hqp
from taskprio.tasks import JointPositionLimits, JointVelocityLimits

Q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8, 0.02, 0.02])
DT = 0.01


@pytest.fixture(scope="module")
def panda() -> tp.Robot:
    return tp.Robot.from_example_robot_data("panda")


def _tasks(robot: tp.Robot, reach: float) -> tuple[tp.FrameTask, tp.PostureTask]:
    robot.update(Q0)
    target = robot.frame_transform("panda_hand")
    target.translation[0] += reach
    return tp.FrameTask("hand", "panda_hand", target, kp=5.0), tp.PostureTask("p", Q0, kp=1.0)


def test_one_tick_equals_resolve_hqp_on_rows_built_by_hand(panda: tp.Robot) -> None:
    """The stack's HQP tick equals resolve_hqp on levels assembled independently: the bound
    task's rows, then each task's own evaluate() rows with velocity targets."""
    hand, posture = _tasks(panda, 0.3)
    limits = JointPositionLimits(panda)
    stack = tp.Stack([limits, hand, posture])
    panda.update(Q0)
    got = stack.velocity(panda, dt=DT)
    assert got.backend.startswith("hqp:")
    J0, lo, hi = limits.bounds(panda, dt=DT)
    levels = [Level(J0, lo, hi)]
    for task in (hand, posture):
        terms = task.evaluate(panda)
        levels.append(Level(terms.jacobian, task.velocity_target(terms)))
    ref = resolve_hqp(levels)
    np.testing.assert_allclose(got.qdot, ref.x, rtol=0, atol=1e-10)
    for d, r in zip(got.levels, ref.levels):
        np.testing.assert_allclose(d.residual, r.slack, rtol=0, atol=1e-10)


def test_bounds_that_never_bind_give_the_recursion(panda: tp.Robot) -> None:
    """Velocity bounds far above any request change nothing: the answer equals the same
    tasks without them on the reference recursion (backend asserted)."""
    hand, posture = _tasks(panda, 0.05)
    wide = JointVelocityLimits(panda, limits=1e3 * np.ones(panda.nv))
    with_bounds = tp.Stack([wide, hand, posture])
    plain = tp.Stack([hand, posture], backend="reference")
    panda.update(Q0)
    got = with_bounds.velocity(panda, dt=DT)
    ref = plain.velocity(panda)
    assert got.backend.startswith("hqp:") and ref.backend == "reference"
    np.testing.assert_allclose(got.qdot, ref.qdot, rtol=0, atol=1e-9)


def test_position_limits_hold_in_closed_loop(panda: tp.Robot) -> None:
    """A hand target out of reach drives joints towards their limits: with the bounds on
    top no joint ever passes a limit, and the hand still gets closer."""
    hand, posture = _tasks(panda, 0.5)
    stack = tp.Stack([JointPositionLimits(panda), hand, posture])
    lo, hi = panda.position_limits
    q = Q0.copy()
    first = None
    for _ in range(200):
        panda.update(q)
        res = stack.velocity(panda, dt=DT)
        first = res.error_norms[1] if first is None else first
        q = panda.integrate(q, res.qdot, DT)
        assert np.all(q <= hi + 1e-9) and np.all(q >= lo - 1e-9)
    assert res.error_norms[1] < first


def test_bound_stacks_name_what_they_need(panda: tp.Robot) -> None:
    hand, posture = _tasks(panda, 0.1)
    stack = tp.Stack([JointPositionLimits(panda), hand, posture])
    panda.update(Q0)
    with pytest.raises(tp.TaskprioError, match="dt="):
        stack.velocity(panda)
    mixed = tp.Stack([tp.JointLimitTask("jl", panda), JointPositionLimits(panda), hand])
    with pytest.raises(tp.TaskprioError, match="set-based tasks and bound tasks"):
        mixed.velocity(panda, dt=DT)
    with pytest.raises(tp.TaskprioError, match="bound tasks"):
        tp.Stack([object()])  # type: ignore[list-item]
