"""Tasks: Jacobians and drifts against finite differences on the manifold; targets; errors."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

import taskprio as tp
from taskprio.errors import TaskprioError, UnknownNameError
from taskprio.tasks import (
    ComTask,
    CriterionTask,
    FrameTask,
    JointTask,
    OrientationTask,
    PositionTask,
    PostureTask,
    RelativeFrameTask,
)

H = 1e-6


def _task_value(task, robot, q):
    """Task error at q (a function of q only: the drift is its second derivative along v)."""
    robot.update(q)
    return task.compute(robot)[0]


def _check_jacobian_and_drift(task, robot, q, v, *, rotational=False):
    r"""J v = -d/dt e along q(t) = q (+) v t, and Jdot v = d/dt (J v), by central differences.

    For orientation errors e = log(R_d R^T) the relation d e/dt = -J v only holds at e = 0, so
    the rotational tasks are checked with the target set to the current rotation.
    """
    robot.update(q, v)
    _, J, drift = task.compute(robot)
    qp = pin.integrate(robot.model, q, v * H)
    qm = pin.integrate(robot.model, q, -v * H)
    de = (_task_value(task, robot, qp) - _task_value(task, robot, qm)) / (2 * H)
    np.testing.assert_allclose(J @ v, -de, atol=1e-6, err_msg=f"{task}: Jacobian")
    # d/dt (J(q(t)) v) with v constant is the drift at qddot = 0.
    robot.update(qp, v)
    Jp = task.compute(robot)[1]
    robot.update(qm, v)
    Jm = task.compute(robot)[1]
    np.testing.assert_allclose(drift, (Jp - Jm) @ v / (2 * H), atol=1e-5, err_msg=f"{task}: drift")


@pytest.fixture(scope="module")
def panda():
    return tp.Robot.from_example_robot_data("panda")


@pytest.fixture(scope="module")
def humanoid():
    return tp.Robot(pin.buildSampleModelHumanoid(), name="sample_humanoid")


def _state(robot, seed):
    rng = np.random.default_rng(seed)
    q = robot.random_configuration(rng)
    return q, rng.normal(size=robot.nv)


def test_position_task_derivatives(panda):
    q, v = _state(panda, 1)
    task = PositionTask("p", "panda_hand", [0.3, 0.1, 0.5], mask=(1, 0, 1))
    _check_jacobian_and_drift(task, panda, q, v)


@pytest.mark.parametrize("axes", ["local", "panda_link3"])
def test_task_axes_rotate_the_world_equations(panda, axes):
    """In other axes the rows are the world rows rotated by the current R^T, then masked."""
    q, v = _state(panda, 1)
    panda.update(q, v)
    world = PositionTask("w", "panda_hand", [0.3, 0.1, 0.5]).compute(panda)
    rotated = PositionTask("r", "panda_hand", [0.3, 0.1, 0.5], axes=axes, mask=(1, 0, 1))
    R = panda.frame_rotation("panda_hand" if axes == "local" else axes).T
    for got, ref in zip(rotated.compute(panda), world):
        np.testing.assert_allclose(got, (R @ ref)[[0, 2]], atol=1e-12)


def test_frame_and_orientation_tasks_derivatives(panda):
    q, v = _state(panda, 2)
    panda.update(q)
    target = panda.frame_transform("panda_hand")
    _check_jacobian_and_drift(FrameTask("f", "panda_hand", target), panda, q, v)
    _check_jacobian_and_drift(
        OrientationTask("o", "panda_hand", target.rotation), panda, q, v, rotational=True
    )


def test_relative_frame_task_derivatives(panda):
    q, v = _state(panda, 3)
    panda.update(q)
    rel = panda.frame_transform("panda_link3").inverse() * panda.frame_transform("panda_hand")
    task = RelativeFrameTask("r", "panda_hand", "panda_link3", rel)
    _check_jacobian_and_drift(task, panda, q, v)
    # Off target the position rows still obey de/dt = -J v exactly.
    q2, v2 = _state(panda, 4)
    _check_jacobian_and_drift(
        RelativeFrameTask("r2", "panda_hand", "panda_link3", rel, mask=(1, 1, 1, 0, 0, 0)),
        panda,
        q2,
        v2,
    )


@pytest.mark.parametrize("seed", [5, 6])
def test_floating_base_tasks_derivatives(humanoid, seed):
    q, v = _state(humanoid, seed)
    frame = humanoid.frame_names[-1]
    _check_jacobian_and_drift(PositionTask("p", frame, [0.1, 0.2, 0.3]), humanoid, q, v)
    _check_jacobian_and_drift(ComTask("c", [0.0, 0.0, 0.5]), humanoid, q, v)
    _check_jacobian_and_drift(PostureTask("post", humanoid.neutral()), humanoid, q, v)


def test_joint_and_posture_tasks_derivatives(panda):
    q, v = _state(panda, 7)
    _check_jacobian_and_drift(JointTask("j", "panda_joint4", -1.0), panda, q, v)
    _check_jacobian_and_drift(PostureTask("post", panda.neutral()), panda, q, v)


def test_orientation_error_is_the_so3_log(panda):
    q, _ = _state(panda, 8)
    panda.update(q)
    R = panda.frame_rotation("panda_hand")
    delta = pin.exp3(np.array([0.3, -0.2, 0.1]))
    task = OrientationTask("o", "panda_hand", delta @ R)
    np.testing.assert_allclose(task.compute(panda)[0], [0.3, -0.2, 0.1], atol=1e-12)


def test_targets_follow_the_documented_laws(panda):
    q, v = _state(panda, 9)
    panda.update(q, v)
    task = PositionTask("p", "panda_hand", [0.3, 0.1, 0.5], kp=4.0, kd=3.0)
    task.set_target([0.3, 0.1, 0.5], velocity=[0.1, 0, 0], acceleration=[0, 0.2, 0])
    terms = task.evaluate(panda)
    np.testing.assert_allclose(task.velocity_target(terms), [0.1, 0, 0] + 4.0 * terms.error)
    expected = [0, 0.2, 0] + 3.0 * ([0.1, 0, 0] - terms.jacobian @ v) + 4.0 * terms.error
    np.testing.assert_allclose(task.acceleration_target(terms, v), expected - terms.drift)


def test_target_is_copied(panda):
    target = np.array([0.3, 0.1, 0.5])
    task = PositionTask("p", "panda_hand", target)
    target[0] = 9.0
    assert task.target[0] == 0.3


def test_weight_scales_rows(panda):
    q, _ = _state(panda, 10)
    panda.update(q)
    a = PositionTask("a", "panda_hand", [0.3, 0.1, 0.5]).evaluate(panda)
    b = PositionTask("b", "panda_hand", [0.3, 0.1, 0.5], weight=3.0).evaluate(panda)
    np.testing.assert_allclose(b.jacobian, 3.0 * a.jacobian)
    np.testing.assert_allclose(b.error, 3.0 * a.error)


def test_joint_limit_criterion_gradient_matches_finite_differences(panda):
    q, _ = _state(panda, 11)
    panda.update(q)
    task = CriterionTask("c", "joint_limits")
    g = task.gradient(panda)
    for i in range(panda.nv):
        dq = np.zeros(panda.nv)
        dq[i] = 1e-6
        fd = (task.value(panda, q + dq) - task.value(panda, q - dq)) / 2e-6
        assert abs(g[i] - fd) < 1e-8


def test_manipulability_criterion_gradient_ascends(panda):
    q, _ = _state(panda, 12)
    panda.update(q)
    task = CriterionTask("m", "manipulability", frame="panda_hand", gain=1.0)
    g = task.gradient(panda)
    w0 = task.value(panda)
    w1 = task.value(panda, pin.integrate(panda.model, q, 1e-3 * g / np.linalg.norm(g)))
    assert w1 > w0


def test_bad_task_input(panda):
    with pytest.raises(TaskprioError, match="target must have length 3"):
        PositionTask("p", "panda_hand", [1.0, 2.0])
    with pytest.raises(TaskprioError, match="contains NaN"):
        PositionTask("p", "panda_hand", [np.nan, 0, 0])
    with pytest.raises(TaskprioError, match="not a rotation matrix"):
        OrientationTask("o", "panda_hand", 2 * np.eye(3))
    with pytest.raises(TaskprioError, match="mask selects no axis"):
        PositionTask("p", "panda_hand", mask=(0, 0, 0))
    with pytest.raises(TaskprioError, match="criterion 'foo' unknown"):
        CriterionTask("c", "foo")
    with pytest.raises(UnknownNameError, match="frame 'nope' not found; frames are:"):
        PositionTask("p", "nope").check(panda)
    with pytest.raises(UnknownNameError, match="joint 'nope' not found"):
        JointTask("j", "nope").check(panda)
