"""The compiled torque tick of :meth:`taskprio.Stack.torque` (``taskprio.compiled``).

Every tick is compared with the same tasks on ``Stack(..., backend="reference")`` (Python
fills, the reference recursion, LAPACK's Cholesky factor) with the backend asserted on both
sides, and with Pinocchio: the torques reproduce the kernel's accelerations through RNEA and
the top level's accelerations through the frame's classical acceleration.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
import pinocchio as pin
import pytest
from numpy.typing import NDArray

from taskprio import models
from taskprio import tasks as tk
from taskprio.robot import Robot
from taskprio.stack import CompiledTorqueResult, Stack, StackTorqueResult

Array = NDArray[np.float64]

#: Relative agreement of the compiled tick with the reference backend.
RTOL = 1e-12


@functools.cache
def _robot(name: str) -> Robot:
    if name == "snake_floating":
        return models.snake(6, floating_base=True)
    return Robot.from_example_robot_data(name)


def _state(robot: Robot, rng: np.random.Generator, q: Array | None = None) -> tuple[Array, Array]:
    """A configuration inside the limits (or ``q``) and a random velocity."""
    if q is None:
        lo, hi = robot.position_limits
        q = robot.neutral()
        fin = np.isfinite(lo) & np.isfinite(hi)
        q[fin] = rng.uniform(lo[fin], hi[fin])
        if robot.floating_base:
            q[:3] = rng.normal(size=3)
            quat = rng.normal(size=4)
            q[3:7] = quat / np.linalg.norm(quat)
            q[7:] = rng.uniform(-1.0, 1.0, robot.nq - 7)
    return q, rng.normal(size=robot.nv)


def _tasks(robot: Robot, rng: np.random.Generator, ee: str, mid: str) -> list[Any]:
    """Frame, position, orientation, joint and posture tasks with random targets, gains,
    weights, masks, axes and feed-forward terms; the level structure is drawn too."""
    target = pin.SE3.Random()
    target.translation[:] = robot.frame_position(ee) + 0.1 * rng.normal(size=3)
    pose = tk.FrameTask(
        "pose",
        ee,
        target,
        kp=float(rng.uniform(10, 100)),
        kd=float(rng.uniform(1, 20)),
        axes=str(rng.choice(["world", "local"])),
        mask=[1, 1, 1, 1, 0, 1] if rng.random() < 0.3 else None,
        weight=float(rng.choice([1.0, 0.5, 3.0])),
    )
    if rng.random() < 0.5:
        pose.set_target(target, velocity=rng.normal(size=6), acceleration=rng.normal(size=6))
    elbow = tk.PositionTask(
        "elbow", mid, robot.frame_position(mid) + 0.05, kp=rng.uniform(1, 30, 3), kd=5.0
    )
    turn = tk.OrientationTask("turn", mid, pin.SE3.Random().rotation, kp=3.0, mask=[1, 0, 1])
    joint_name = robot.model.names[robot.model.njoints - 1]
    joint = tk.JointTask("joint", joint_name, 0.2, kp=4.0, kd=1.0, weight=2.0)
    qd = robot.neutral()
    posture = tk.PostureTask(
        "posture", qd[7:] if robot.floating_base and rng.random() < 0.5 else qd, kp=2.0
    )
    return [pose, [elbow, joint], turn, posture]


def _pair(levels: list[Any], **kw: Any) -> tuple[Stack, Stack]:
    return Stack(levels, **kw), Stack(levels, backend="reference", **kw)


def _compare(fast_stack: Stack, ref_stack: Stack, robot: Robot) -> CompiledTorqueResult:
    """The compiled tick against the reference backend, and against Pinocchio."""
    got = fast_stack.torque(robot)
    ref = ref_stack.torque(robot)
    assert type(got) is CompiledTorqueResult and got.backend == "compiled"
    assert not got.handed_over
    assert type(ref) is StackTorqueResult and ref.backend == "reference"
    assert ref_stack._torque_program is None
    # The acceleration rows equal the Python fills (Stack.build at acceleration level).
    prog = fast_stack._torque_program
    assert prog is not None
    M = robot.mass_matrix
    py = ref_stack.build(robot, acceleration=True, weight=M)
    np.testing.assert_allclose(prog.J, py.J, rtol=0, atol=1e-14 * max(1.0, np.abs(py.J).max()))
    np.testing.assert_allclose(prog.b, py.b, rtol=0, atol=1e-13 * max(1.0, np.abs(py.b).max()))
    scale = max(1.0, float(np.abs(ref.tau).max()))
    np.testing.assert_allclose(got.tau, ref.tau, rtol=0, atol=RTOL * scale)
    qscale = max(1.0, float(np.abs(ref.qddot).max()))
    np.testing.assert_allclose(got.qddot, ref.qddot, rtol=0, atol=RTOL * qscale)
    assert len(got.levels) == len(ref.levels)
    for a, b in zip(got.levels, ref.levels):
        assert a.rank == b.rank
        assert a.damping == b.damping
        np.testing.assert_allclose(a.sigma_min, b.sigma_min, rtol=1e-10, atol=1e-13)
        np.testing.assert_allclose(a.residual, b.residual, rtol=0, atol=RTOL * qscale * 10)
    for a, b in zip(got.errors, ref.errors):
        np.testing.assert_allclose(a, b, rtol=0, atol=RTOL * max(1.0, float(np.abs(b).max())))
    np.testing.assert_allclose(got.error_norms, ref.error_norms, rtol=1e-12, atol=1e-15)
    # tau = M qddot + h, from Pinocchio's RNEA on the kernel's own accelerations.
    data = robot.model.createData()
    rnea = pin.rnea(robot.model, data, robot.q, robot.v, got.qddot)
    np.testing.assert_allclose(got.tau, rnea, rtol=0, atol=1e-10 * scale)
    return got


ROBOTS = [("panda", "panda_hand", "panda_link4"), ("snake_floating", "ee", "link3")]


@pytest.mark.parametrize(("name", "ee", "mid"), ROBOTS, ids=[r[0] for r in ROBOTS])
@pytest.mark.parametrize("seed", range(6))
def test_random_states_equal_the_reference(name: str, ee: str, mid: str, seed: int) -> None:
    """Random states, targets and gains, fixed and floating base."""
    robot = _robot(name)
    rng = np.random.default_rng(seed)
    robot.update(*_state(robot, rng))
    fast, ref = _pair(_tasks(robot, rng, ee, mid))
    got = _compare(fast, ref, robot)
    # The top level is met: J qddot + Jdot v equals its target (Pinocchio's classical
    # acceleration of the frame at the kernel's qddot), in world-aligned axes.
    pose = fast.levels[0][0]
    if pose.axes == "world" and pose.weight == 1.0 and got.levels[0].rank == 6:
        data = robot.model.createData()
        pin.forwardKinematics(robot.model, data, robot.q, robot.v, got.qddot)
        pin.updateFramePlacements(robot.model, data)
        fid = robot.frame_id(ee)
        acc = pin.getFrameClassicalAcceleration(
            robot.model, data, fid, pin.LOCAL_WORLD_ALIGNED
        ).vector
        rows = np.asarray(pose.selected_rows)
        b = fast.build(robot, acceleration=True).b[: rows.size]
        np.testing.assert_allclose(acc[rows], b + robot.frame_drift(ee)[rows], atol=1e-8)


def test_ticks_follow_edits_of_targets_and_gains() -> None:
    """A second tick after new targets, gains and feed-forward reuses the program and still
    equals the reference."""
    robot = _robot("panda")
    rng = np.random.default_rng(7)
    robot.update(*_state(robot, rng))
    levels = _tasks(robot, rng, "panda_hand", "panda_link4")
    fast, ref = _pair(levels)
    _compare(fast, ref, robot)
    prog = fast._torque_program
    pose = levels[0]
    pose.kd = np.asarray(3.0)
    pose.set_target(pin.SE3.Random(), velocity=rng.normal(size=6), acceleration=rng.normal(size=6))
    levels[1][0].kp = np.asarray(9.0)
    robot.update(*_state(robot, rng))
    _compare(fast, ref, robot)
    assert fast._torque_program is prog


def test_near_singular_and_singular_states_equal_the_reference() -> None:
    """Panda stretched (joint 4 at its limit near straight: the pose level near-singular),
    and a second level asking the same frame position (rank lost entirely)."""
    robot = _robot("panda")
    rng = np.random.default_rng(3)
    q = robot.neutral()
    q[:7] = [0.0, 0.3, 0.0, robot.position_limits[1][3], 0.0, 0.2, 0.0]
    robot.update(*_state(robot, rng, q))
    hand = robot.frame_transform("panda_hand")
    pose = tk.FrameTask("pose", "panda_hand", hand, kp=50.0)
    pose.target_position[:] += [0.3, 0.0, 0.0]  # outward: the stretched arm cannot follow
    again = tk.PositionTask("again", "panda_hand", robot.frame_position("panda_hand") - 0.1)
    posture = tk.PostureTask("posture", robot.neutral(), kp=1.0)
    fast, ref = _pair([pose, again, posture])
    got = _compare(fast, ref, robot)
    assert got.levels[1].rank == 0  # the second level is lost to the first
    assert got.levels[0].sigma_min < 0.2  # near-singular pose level
    # the Talos legs, fixed base: straight knees at neutral
    talos = _robot("talos")
    talos.update(*_state(talos, rng, talos.neutral()))
    foot = tk.FrameTask("foot", "left_sole_link", talos.frame_transform("left_sole_link"))
    foot.target_position[:] += [0.0, 0.0, -0.05]  # pulled down: the straight leg is singular
    hand = tk.PositionTask("hand", "gripper_left_joint", talos.frame_position("gripper_left_joint"))
    fast, ref = _pair([foot, hand, tk.PostureTask("posture", talos.neutral(), kp=1.0)])
    _compare(fast, ref, talos)


@pytest.mark.parametrize("kind", ["com", "limits", "reference"])
def test_other_stacks_take_the_python_path(kind: str) -> None:
    """CoM tasks, set-based limits and the reference backend are not compiled: the Python
    fills answer (through the engine where it applies)."""
    robot = _robot("panda")
    rng = np.random.default_rng(1)
    robot.update(*_state(robot, rng))
    pose = tk.FrameTask("pose", "panda_hand", robot.frame_transform("panda_hand"))
    posture = tk.PostureTask("posture", robot.neutral())
    kw: dict[str, Any] = {}
    levels: list[Any] = [pose, posture]
    if kind == "com":
        levels.insert(1, tk.ComTask("com", robot.com + 0.01))
    elif kind == "limits":
        levels.insert(0, tk.JointLimitTask("limits", robot, band=0.1))
    else:
        kw["backend"] = "reference"
    stack = Stack(levels, **kw)
    res = stack.torque(robot)
    assert type(res) is StackTorqueResult
    assert stack._torque_program is None
    assert res.backend == ("reference" if kind == "reference" else "compiled")
