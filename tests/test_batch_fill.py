"""The batched fill of ``Stack.velocity_batch`` writes the rows ``Stack.build`` writes.

``Stack.build`` fills the rows task by task in Python with ``pinocchio.getFrameJacobian`` and
the tasks' own errors; the batched fill computes them in numba from the joint placements of
one ``pinocchio.forwardKinematics`` per configuration. They are compared entry by entry at
random configurations of the Panda, a floating-base snake and Talos (orientation errors near
pi included), with weights, per-row gains, masks and feed-forward velocities; the rows are
checked against finite differences of the kinematics (their defining property); the solved
velocities against B single ``Stack.velocity`` calls on the reference backend at random,
near-singular and singular configurations; and the stacks the batched fill does not take
are checked to go through the Python fill with the same answer.
"""

from __future__ import annotations

from functools import cache

import numba
import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from taskprio import models
from taskprio.batch import BatchFill, stack_velocity_batch
from taskprio.errors import TaskprioError
from taskprio.hierarchy import resolve
from taskprio.inverses import VariableDamping
from taskprio.jit import HAVE_NUMBA
from taskprio.robot import QUATERNION_NORM_TOL, Robot
from taskprio.stack import Stack
from taskprio.tasks import (
    ComTask,
    FrameTask,
    JointLimitTask,
    JointTask,
    OrientationTask,
    PositionTask,
    PostureTask,
)

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="the batch kernels need numba")

Q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8, 0.02, 0.02])
EPS = np.finfo(float).eps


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


def _floating_stack(robot: Robot) -> Stack:
    """Frame tasks and a posture on a floating-base robot (snake or Talos) at its neutral."""
    q = robot.neutral()
    robot.update(q)
    if robot.nv > 20:  # Talos: both soles, a gripper, the torso's orientation, the posture
        ends = [("left_sole_link", "pose"), ("right_sole_link", "pose")]
        ends += [("gripper_left_base_link", "position"), ("torso_2_link", "orientation")]
    else:
        ends = [("ee", "pose"), ("link3", "position"), ("head", "orientation")]
    tasks: list[FrameTask | PositionTask | OrientationTask | PostureTask] = []
    for k, (frame, kind) in enumerate(ends):
        M = robot.frame_transform(frame)
        turn = pin.exp3(np.array([0.2, -0.1, 0.3]) * (k + 1))
        if kind == "pose":
            target = pin.SE3(turn @ M.rotation, M.translation + 0.05)
            tasks.append(FrameTask(f"t{k}", frame, target, kp=1.0 + k, weight=1.0 + 0.5 * k))
        elif kind == "position":
            tasks.append(PositionTask(f"t{k}", frame, M.translation - 0.1, mask=[1, 1, 0]))
        else:
            tasks.append(OrientationTask(f"t{k}", frame, turn @ M.rotation, kp=2.0))
    joints = q[7:] + 0.1
    tasks.append(PostureTask("posture", joints, kp=np.linspace(0.5, 1.5, joints.size)))
    return Stack([tasks[:2], tasks[2:-1], tasks[-1]], inverse="pinv")


def _floating_robot(name: str) -> Robot:
    """A six-joint snake on a free flyer, or Talos (nq 39, nv 38)."""
    if name == "snake":
        return models.snake(6, floating_base=True)
    return Robot.from_example_robot_data("talos")


def _configurations(robot: Robot, B: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.array([robot.random_configuration(rng) for _ in range(B)])


def _assert_rows_equal_build(stack: Stack, robot: Robot, Q: np.ndarray) -> None:
    robot.update(Q[0])
    plan = BatchFill.plan(stack, robot)
    assert plan is not None
    J, b = plan.fill(Q)
    for i, q in enumerate(Q):
        robot.update(q)
        p = stack.build(robot)
        assert np.max(np.abs(J[i] - p.J)) <= 1e-14 * max(1.0, float(np.max(np.abs(p.J)))), i
        assert np.max(np.abs(b[i] - p.b)) <= 1e-14 * max(1.0, float(np.max(np.abs(p.b)))), i


def test_rows_equal_stack_build(panda: Robot) -> None:
    stack = _rich_stack(panda)
    Q = _configurations(panda, 64, 0)
    _assert_rows_equal_build(stack, panda, Q)
    angles = []
    for q in Q:
        panda.update(q)
        angles.append(float(np.linalg.norm(stack.build(panda).errors[1][-3:])))  # the wrist's
    assert max(angles) > 2.8  # orientation errors near pi are among them


@pytest.mark.parametrize("name", ["snake", "talos"])
def test_rows_equal_stack_build_on_a_floating_base(name: str) -> None:
    robot = _floating_robot(name)
    assert robot.floating_base
    _assert_rows_equal_build(_floating_stack(robot), robot, _configurations(robot, 24, 1))


def _rotation_vector(R: np.ndarray) -> np.ndarray:
    """The rotation vector of R from its quaternion (an SO(3) log independent of log3's)."""
    quat = pin.Quaternion(R).normalized()
    w, v = quat.w, np.array([quat.x, quat.y, quat.z])
    s = float(np.linalg.norm(v))
    return np.zeros(3) if s == 0.0 else 2.0 * np.arctan2(s, w) * v / s


@pytest.mark.parametrize("name", ["panda", "snake"])
def test_frame_rows_are_the_derivatives_of_the_kinematics(panda: Robot, name: str) -> None:
    """J v equals central differences of the frame's position and rotation along v."""
    robot = panda if name == "panda" else models.snake(6, floating_base=True)
    frame = "panda_hand" if name == "panda" else "ee"
    robot.update(robot.neutral())
    target = pin.SE3(pin.exp3(np.array([0.5, -2.0, 1.0])), np.array([0.3, 0.2, 0.5]))
    stack = Stack([FrameTask("pose", frame, target, kp=1.0)])
    Q = _configurations(robot, 8, 2)
    robot.update(Q[0])
    plan = BatchFill.plan(stack, robot)
    assert plan is not None
    J, b = plan.fill(Q)
    rng = np.random.default_rng(3)
    h = 1e-5
    for i, q in enumerate(Q):
        v = rng.normal(size=robot.nv)
        robot.update(robot.integrate(q, v, h))
        p1, R1 = robot.frame_position(frame).copy(), robot.frame_rotation(frame).copy()
        robot.update(robot.integrate(q, -v, h))
        p0, R0 = robot.frame_position(frame).copy(), robot.frame_rotation(frame).copy()
        twist = np.concatenate([(p1 - p0) / (2 * h), _rotation_vector(R1 @ R0.T) / (2 * h)])
        assert np.allclose(J[i] @ v, twist, rtol=0.0, atol=1e-7 * max(1.0, np.abs(twist).max()))
        # The errors (kp = 1, no feed-forward: b = e): p_d - p and the rotation vector of
        # R_d R^T, of norm at most pi (the log's defining property, through an exp).
        robot.update(q)
        assert np.allclose(b[i, :3], target.translation - robot.frame_position(frame), atol=1e-15)
        Rerr = target.rotation @ robot.frame_rotation(frame).T
        assert np.linalg.norm(b[i, 3:]) <= np.pi + 1e-15
        assert np.allclose(pin.exp3(b[i, 3:]), Rerr, rtol=0.0, atol=1e-10)


def _kept_condition(J: np.ndarray) -> float:
    """sigma_max / sigma_min of a level's rows over the directions above its floor (1e-10)."""
    s = np.linalg.svd(J, compute_uv=False)
    return float(s[0] / s[s > 1e-10 * s[0]][-1]) if s[0] > 0.0 else 1.0


def _compare_with_reference(stack: Stack, robot: Robot, Q: np.ndarray) -> None:
    """The batch (compiled engine) against single reference ticks and the single engine.

    Both recursions are backward stable: they differ by about n eps kappa relative on a level
    of condition number kappa (docs/architecture.md), the bound added to 1e-12 here; the
    single engine on the same rows gives the batch's answer to 1e-12.
    """
    robot.update(Q[0])
    res = stack.velocity_batch(robot, Q)
    assert res.fill == "batched" and res.backend == "compiled" and not res.handed_over.any()
    stack.backend = "reference"
    try:
        for i, q in enumerate(Q):
            robot.update(q)
            one = stack.velocity(robot)
            assert one.backend == "reference"
            p = stack.build(robot)
            kappa = max(_kept_condition(p.level(k)[0]) for k in range(len(p.sizes)))
            scale = max(1.0, float(np.max(np.abs(one.qdot))))
            tol = (1e-12 + robot.nv * EPS * kappa) * scale
            assert np.max(np.abs(res.qdot[i] - one.qdot)) <= tol, i
            engine = resolve(p, "compiled")
            assert engine.backend == "compiled"
            assert np.max(np.abs(res.qdot[i] - engine.x)) <= 1e-12 * scale, i
            assert res.rank[i].tolist() == [lv.rank for lv in one.levels], i
    finally:
        stack.backend = "auto"


def test_velocity_batch_uses_the_batched_fill(panda: Robot) -> None:
    stack = _rich_stack(panda)
    Q = _configurations(panda, 32, 1)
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


def test_velocity_batch_equals_reference_ticks(panda: Robot) -> None:
    _compare_with_reference(_rich_stack(panda), panda, _configurations(panda, 24, 4))


@pytest.mark.parametrize("name", ["snake", "talos"])
def test_velocity_batch_equals_reference_ticks_on_a_floating_base(name: str) -> None:
    robot = _floating_robot(name)
    _compare_with_reference(_floating_stack(robot), robot, _configurations(robot, 12, 5))


@pytest.mark.parametrize("inverse", ["pinv", "variable-damping"])
@pytest.mark.parametrize("scale", [1e-2, 1e-4, 1e-6, 0.0], ids=["1e-2", "1e-4", "1e-6", "0"])
def test_near_singular_and_singular_configurations(scale: float, inverse: str) -> None:
    """A snake about its stretched-out configuration, singular there (no motion along it)."""
    robot = models.snake(6)
    robot.update(robot.neutral())
    pose = pin.SE3(pin.exp3(np.array([0.1, 0.2, 0.3])), np.array([1.0, 0.1, 0.1]))
    policy = "pinv" if inverse == "pinv" else VariableDamping(eps=0.04, lambda_max=0.04)
    stack = Stack(
        [FrameTask("ee", "ee", pose, kp=2.0), PostureTask("posture", robot.neutral(), kp=0.5)],
        inverse=policy,
    )
    Q = scale * np.random.default_rng(6).uniform(-1.0, 1.0, size=(16, robot.nq))
    robot.update(Q[0])
    J, _ = BatchFill.plan(stack, robot).fill(Q)  # type: ignore[union-attr]
    smallest = np.linalg.svd(J[:, :6], compute_uv=False)[:, -1]
    assert smallest.max() <= (1e-15 if scale == 0.0 else 0.2 * scale)  # sigma_min ~ 0.13 scale
    _compare_with_reference(stack, robot, Q)


@pytest.mark.parametrize("gap", [0.1, 1e-3, 1e-6, 0.0], ids=["0.1", "1e-3", "1e-6", "0"])
def test_orientation_errors_near_pi(panda: Robot, gap: float) -> None:
    """Targets turned pi - gap from the frame: log3's band below pi and its branch at pi."""
    panda.update(Q0)
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    turn = pin.exp3((np.pi - gap) * axis)
    wrist = OrientationTask(
        "wrist", "panda_link6", turn @ panda.frame_rotation("panda_link6"), kp=1
    )
    hand = FrameTask("hand", "panda_hand", panda.frame_transform("panda_hand"), kp=2.0)
    hand.target_rotation = pin.exp3((np.pi - gap) * axis[::-1]) @ hand.target_rotation
    stack = Stack([wrist, hand, PostureTask("posture", Q0)], inverse="pinv")
    rng = np.random.default_rng(7)
    Q = Q0 + np.vstack([np.zeros(9), 1e-3 * rng.uniform(-1.0, 1.0, size=(11, 9))])
    _assert_rows_equal_build(stack, panda, Q)
    panda.update(Q[0])
    angle = np.linalg.norm(BatchFill.plan(stack, panda).fill(Q)[1][:, :3], axis=1)  # type: ignore[union-attr]
    assert angle[0] == pytest.approx(np.pi - gap, abs=1e-9)
    assert angle.min() > np.pi - gap - 0.02
    _compare_with_reference(stack, panda, Q)


def test_rows_do_not_depend_on_the_thread_count(panda: Robot) -> None:
    stack = _rich_stack(panda)
    Q = _configurations(panda, 40, 8)
    panda.update(Q[0])
    plan = BatchFill.plan(stack, panda)
    assert plan is not None
    threads = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = plan.fill(Q)
    finally:
        numba.set_num_threads(threads)
    every = plan.fill(Q)
    assert np.array_equal(one[0], every[0]) and np.array_equal(one[1], every[1])


def test_a_replaced_data_object_is_read_again() -> None:
    """The model's constants are kept per robot; a new ``robot.data`` is viewed anew."""
    robot = Robot.from_example_robot_data("panda")
    stack = _rich_stack(robot)
    Q = _configurations(robot, 8, 10)
    _assert_rows_equal_build(stack, robot, Q)
    robot.data = robot.model.createData()
    _assert_rows_equal_build(stack, robot, Q)
    twin = robot.copy()
    _assert_rows_equal_build(_rich_stack(twin), twin, Q)


def test_bad_configurations_name_the_first_bad_index() -> None:
    robot = models.snake(6, floating_base=True)
    stack = _floating_stack(robot)
    Q = _configurations(robot, 6, 9)
    with pytest.raises(TaskprioError, match=r"shape \(B, nq\) = \(B, 13\).*shape \(6, 12\)"):
        stack_velocity_batch(stack, robot, Q[:, :-1])
    with pytest.raises(TaskprioError, match=r"B >= 1"):
        stack_velocity_batch(stack, robot, Q[:0])
    with pytest.raises(TaskprioError, match=r"not real numbers"):
        stack_velocity_batch(stack, robot, Q.astype(complex))
    bad = Q.copy()
    bad[4, 3:7] = [2.0, 0.0, 0.0, 0.0]
    bad[2, 9] = np.nan
    with pytest.raises(TaskprioError, match=r"Q\[2\]"):
        stack_velocity_batch(stack, robot, bad)
    bad[2, 9] = 0.0
    with pytest.raises(TaskprioError, match=r"Q\[4\]\[3:7\] is the base quaternion"):
        stack_velocity_batch(stack, robot, bad)
    bad[4, 3:7] = [1.0 + QUATERNION_NORM_TOL * (1.0 - 1e-12), 0.0, 0.0, 0.0]
    robot.check_configuration(bad[4])  # the robot accepts it: so does the batch
    res = stack_velocity_batch(stack, robot, bad)
    assert res.fill == "batched" and np.isfinite(res.qdot).all()
    bad[4, 3] = 1.0 + 1.01 * QUATERNION_NORM_TOL
    with pytest.raises(TaskprioError, match=r"Q\[4\]\[3:7\] is the base quaternion"):
        stack_velocity_batch(stack, robot, bad)


@pytest.mark.parametrize("kind", ["local-axes", "joint-limits", "com", "spherical-joint"])
def test_other_stacks_take_the_python_fill(panda: Robot, kind: str) -> None:
    robot = panda
    if kind == "spherical-joint":  # a joint outside CONSTANT_SUBSPACE_JOINTS
        model = pin.Model()
        j = model.addJoint(0, pin.JointModelSpherical(), pin.SE3.Identity(), "ball")
        model.appendBodyToJoint(j, pin.Inertia.FromBox(1.0, 0.1, 0.1, 0.4), pin.SE3.Identity())
        tip = pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.4]))
        model.addFrame(pin.Frame("tip", j, tip, pin.FrameType.OP_FRAME))
        robot = Robot(model, name="ball")
    q0 = Q0 if robot is panda else robot.neutral()
    robot.update(q0)
    first = {
        "local-axes": lambda: FrameTask(
            "hand", "panda_hand", robot.frame_transform("panda_hand"), axes="local"
        ),
        "joint-limits": lambda: JointLimitTask("limits", robot, band=0.3),
        "com": lambda: ComTask("com", robot.com + 0.01),
        "spherical-joint": lambda: PositionTask("tip", "tip", [0.1, 0.0, 0.35]),
    }[kind]()
    stack = Stack([first, PostureTask("posture", q0)])
    assert BatchFill.plan(stack, robot) is None
    Q = _configurations(robot, 8, 2)
    res = stack_velocity_batch(stack, robot, Q)
    assert res.fill == "python"
    for i, q in enumerate(Q):
        robot.update(q)
        assert np.allclose(res.qdot[i], stack.velocity(robot).qdot, rtol=1e-12, atol=1e-12)


@cache
def _fuzz_robot(name: str) -> Robot:
    if name == "panda":
        return Robot.from_example_robot_data("panda")
    return models.snake(5, floating_base=name == "floating snake")


@st.composite
def _stacks(draw: st.DrawFn) -> tuple[Robot, Stack, np.ndarray]:
    """A robot of the batched fill, a random stack of its kinds and four configurations."""
    robot = _fuzz_robot(draw(st.sampled_from(["panda", "snake", "floating snake"])))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    frames = [f for f in robot.frame_names if f != "universe"]
    robot.update(robot.random_configuration(rng))
    tasks: list[FrameTask | PositionTask | OrientationTask | JointTask | PostureTask] = []
    for k in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["pose", "position", "orientation", "joint", "posture"]))
        frame = draw(st.sampled_from(frames))
        size = {"pose": 6, "position": 3, "orientation": 3, "joint": 1}.get(kind, 0)
        mask = draw(st.lists(st.booleans(), min_size=size, max_size=size)) if size > 1 else []
        mask = mask if any(mask) else None
        m = sum(mask) if mask else size if size else robot.nv - (6 if robot.floating_base else 0)
        gain = rng.uniform(0.1, 5.0, size=m) if draw(st.booleans()) else rng.uniform(0.1, 5.0)
        gains = {"kp": gain, "weight": draw(st.sampled_from([1.0, 0.3, 2.5]))}
        # The frame's own rotation turned by an angle up to pi (pi itself included).
        axis = rng.normal(size=3)
        angle = draw(st.sampled_from([0.0, 1.0, 2.9, np.pi - 1e-3, np.pi]))
        R = pin.exp3(angle * axis / np.linalg.norm(axis)) @ robot.frame_rotation(frame)
        p = robot.frame_position(frame) + rng.normal(scale=0.1, size=3)
        name = f"t{k}"
        target: object
        if kind == "pose":
            task, target = FrameTask(name, frame, mask=mask, **gains), pin.SE3(R, p)
        elif kind == "position":
            task, target = PositionTask(name, frame, mask=mask, **gains), p
        elif kind == "orientation":
            task, target = OrientationTask(name, frame, mask=mask, **gains), R
        elif kind == "joint":
            joint = draw(st.sampled_from(robot.joint_names[:3]))
            task, target = JointTask(name, joint, **gains), float(rng.uniform(-1, 1))
        else:
            q = robot.random_configuration(rng)
            target = q[7:] if robot.floating_base and draw(st.booleans()) else q
            task = PostureTask(name, target, **gains)
        velocity = rng.normal(size=size or m) if draw(st.booleans()) else None
        task.set_target(target, velocity=velocity)  # type: ignore[arg-type]
        tasks.append(task)
    levels = draw(st.integers(1, len(tasks)))
    cut = np.array_split(np.arange(len(tasks)), levels)
    stack = Stack([[tasks[i] for i in part] for part in cut])
    return robot, stack, np.array([robot.random_configuration(rng) for _ in range(4)])


def _check_random_stack(case: tuple[Robot, Stack, np.ndarray]) -> None:
    robot, stack, Q = case
    _assert_rows_equal_build(stack, robot, Q)


@settings(max_examples=30, derandomize=True, deadline=None)
@given(case=_stacks())
def test_random_stacks_rows_equal_stack_build(case: tuple[Robot, Stack, np.ndarray]) -> None:
    _check_random_stack(case)


@pytest.mark.fuzz
@settings(max_examples=5000, derandomize=False, deadline=None)
@given(case=_stacks())
def test_random_stacks_rows_equal_stack_build_fuzz(case: tuple[Robot, Stack, np.ndarray]) -> None:
    _check_random_stack(case)
