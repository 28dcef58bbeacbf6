"""The batched fill of ``Stack.velocity_batch`` writes the rows ``Stack.build`` writes.

``Stack.build`` fills the rows task by task in Python with ``pinocchio.getFrameJacobian`` and
the tasks' own errors; the batched fill computes them from ``data.J`` and the frame
placements over the whole batch. They are compared entry by entry at random Panda
configurations (orientation errors near pi included), with weights, per-row gains, masks
and feed-forward velocities, and the stacks the batched fill does not take are checked to
go through the Python fill with the same answer.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from taskprio.batch import BatchFill, stack_velocity_batch
from taskprio.jit import HAVE_NUMBA
from taskprio.robot import Robot
from taskprio.stack import Stack
from taskprio.tasks import (
    FrameTask,
    JointLimitTask,
    JointTask,
    OrientationTask,
    PositionTask,
    PostureTask,
)

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="the batch kernel needs numba")

Q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8, 0.02, 0.02])


def _rich_stack(robot: Robot) -> Stack:
    """Every kind of the batched fill, with weights, vector gains, masks and feed-forward."""
    robot.update(Q0)
    hand = FrameTask("hand", "panda_hand", robot.frame_transform("panda_hand"), kp=3.0)
    hand.set_target(robot.frame_transform("panda_hand"), velocity=np.array([0.1, 0, 0, 0, 0.2, 0]))
    elbow = PositionTask(
        "elbow",
        "panda_link4",
        robot.frame_position("panda_link4") + 0.05,
        mask=[True, False, True],
        kp=np.array([1.0, 4.0]),
        weight=2.5,
    )
    wrist = OrientationTask("wrist", "panda_link6", pin.rpy.rpyToMatrix(0.3, -2.9, 1.0), kp=2.0)
    finger = JointTask("finger", "panda_finger_joint1", 0.03, kp=1.5, weight=0.5)
    posture = PostureTask("posture", Q0, kp=np.linspace(0.5, 2.0, 9))
    return Stack([hand, [elbow, wrist], finger, posture], inverse="pinv")


def test_rows_equal_stack_build(panda: Robot) -> None:
    stack = _rich_stack(panda)
    rng = np.random.default_rng(0)
    Q = np.array([panda.random_configuration(rng) for _ in range(64)])
    panda.update(Q[0])
    plan = BatchFill.plan(stack, panda)
    assert plan is not None
    J, b = plan.fill(Q)
    angles = []
    for i, q in enumerate(Q):
        panda.update(q)
        p = stack.build(panda)
        assert np.max(np.abs(J[i] - p.J)) <= 1e-14 * max(1.0, float(np.max(np.abs(p.J))))
        assert np.max(np.abs(b[i] - p.b)) <= 1e-13 * max(1.0, float(np.max(np.abs(p.b))))
        angles.append(float(np.linalg.norm(p.errors[1][-3:])))  # the wrist's rotation error
    assert max(angles) > 2.8  # orientation errors near pi are among them


def test_velocity_batch_uses_the_batched_fill(panda: Robot) -> None:
    stack = _rich_stack(panda)
    rng = np.random.default_rng(1)
    Q = np.array([panda.random_configuration(rng) for _ in range(32)])
    panda.update(Q0)
    res = stack.velocity_batch(panda, Q)
    assert res.fill == "batched" and res.structures == 1 and res.backend == "compiled"
    assert np.array_equal(panda.q, Q0)
    for i, q in enumerate(Q):
        panda.update(q)
        one = stack.velocity(panda)
        assert one.backend == "compiled"
        scale = max(1.0, float(np.max(np.abs(one.qdot))))
        assert np.max(np.abs(res.qdot[i] - one.qdot)) <= 1e-12 * scale, i
        assert res.rank[i].tolist() == [lv.rank for lv in one.levels]


@pytest.mark.parametrize("kind", ["local-axes", "joint-limits"])
def test_other_stacks_take_the_python_fill(panda: Robot, kind: str) -> None:
    panda.update(Q0)
    first: list = (
        [FrameTask("hand", "panda_hand", panda.frame_transform("panda_hand"), axes="local")]
        if kind == "local-axes"
        else [JointLimitTask("limits", panda, band=0.3)]
    )
    stack = Stack([*first, PostureTask("posture", Q0)])
    assert BatchFill.plan(stack, panda) is None
    rng = np.random.default_rng(2)
    Q = np.array([panda.random_configuration(rng) for _ in range(8)])
    res = stack_velocity_batch(stack, panda, Q)
    assert res.fill == "python"
    for i, q in enumerate(Q):
        panda.update(q)
        assert np.allclose(res.qdot[i], stack.velocity(panda).qdot, rtol=1e-12, atol=1e-12)
