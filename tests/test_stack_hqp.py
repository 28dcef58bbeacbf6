"""A Stack holding bound tasks (limits, collision avoidance) is solved by resolve_hqp."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

import taskprio as tp
from taskprio.hierarchy import Level, resolve_hqp
from taskprio.tasks import JointPositionLimits, JointVelocityLimits, TorqueLimits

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


# ----------------------------------------------------------------------------- every level
V0 = np.array([0.2, -0.1, 0.3, 0.1, -0.2, 0.1, 0.3, 0.0, 0.0])


def _accel_rows_by_hand(robot: tp.Robot, tasks, dt: float):
    """Equality levels of tasks at acceleration level from their own evaluate() rows."""
    out = []
    for task in tasks:
        terms = task.evaluate(robot)
        out.append(Level(terms.jacobian, task.acceleration_target(terms, robot.v)))
    return out


def test_acceleration_tick_equals_resolve_hqp_on_rows_built_by_hand(panda: tp.Robot) -> None:
    """Stack.acceleration with a hand box, velocity limits (the one-step form
    (l - J v)/dt <= J vdot <= (u - J v)/dt written out here) and a weight equals resolve_hqp
    on the same rows assembled independently."""
    hand, posture = _tasks(panda, 0.3)
    box = tp.Bounded(tp.PositionTask("box", "panda_hand"), upper=[0.6, 0.1, 0.7], gain=5.0)
    vel = JointVelocityLimits(panda, limits=0.5)
    stack = tp.Stack([[vel, box], hand, posture])
    panda.update(Q0, V0)
    M = panda.mass_matrix
    for weight in (None, M):
        got = stack.acceleration(panda, dt=DT, weight=weight)
        assert got.backend.startswith("hqp:")
        Jv, lv, uv = vel.bounds(panda, dt=DT)
        Jb, lb, ub = box.acceleration_bounds(panda, dt=DT)
        top = Level(
            np.vstack([Jv, Jb]),
            np.concatenate([(lv - Jv @ V0) / DT, lb]),
            np.concatenate([(uv - Jv @ V0) / DT, ub]),
        )
        ref = resolve_hqp([top, *_accel_rows_by_hand(panda, (hand, posture), DT)], weight=weight)
        np.testing.assert_allclose(got.qddot, ref.x, rtol=0, atol=1e-9)
        for d, r in zip(got.levels, ref.levels):
            np.testing.assert_allclose(d.residual, r.slack, rtol=0, atol=1e-9)


def test_torque_tick_equals_resolve_hqp_and_rnea(panda: tp.Robot) -> None:
    """Stack.torque with TorqueLimits: qddot is resolve_hqp's M-weighted answer on rows built
    by hand, and tau equals Pinocchio's RNEA at (q, v, qddot), within the limits."""
    hand, posture = _tasks(panda, 0.4)
    hand.kp, posture.kp = np.asarray(400.0), np.asarray(50.0)
    limits = TorqueLimits(panda, limits=0.3 * panda.torque_limits)
    stack = tp.Stack([limits, hand, posture])
    panda.update(Q0, V0)
    got = stack.torque(panda, dt=DT)
    assert got.backend.startswith("hqp:")
    J0, l0, u0 = limits.bounds(panda, dt=DT)
    levels = [Level(J0, l0, u0), *_accel_rows_by_hand(panda, (hand, posture), DT)]
    ref = resolve_hqp(levels, weight=panda.mass_matrix)
    np.testing.assert_allclose(got.qddot, ref.x, rtol=0, atol=1e-9)
    tau = pin.rnea(panda.model, panda.model.createData(), Q0, V0, got.qddot)
    np.testing.assert_allclose(got.tau, tau, rtol=0, atol=1e-8)
    assert np.all(np.abs(tau) <= 0.3 * panda.torque_limits + 1e-8)
    assert np.any(np.abs(tau) > 0.3 * panda.torque_limits - 1e-6)  # a limit binds


def test_bounds_that_never_bind_give_the_recursion_at_every_level(panda: tp.Robot) -> None:
    """Wide bounds at acceleration and torque level change nothing: the answers equal the
    reference recursion of the same tasks without them (backends asserted)."""
    hand, posture = _tasks(panda, 0.05)
    wide_box = tp.Bounded(tp.ComTask("com"), lower=-1e3, upper=1e3)
    wide_tau = TorqueLimits(panda, limits=1e6)
    panda.update(Q0, V0)
    plain = tp.Stack([hand, posture], backend="reference")
    ref_a = plain.acceleration(panda)
    ref_t = plain.torque(panda)
    got_a = tp.Stack([wide_box, hand, posture]).acceleration(panda, dt=DT)
    got_t = tp.Stack([wide_tau, hand, posture]).torque(panda, dt=DT)
    assert ref_a.backend == ref_t.backend == "reference"
    assert got_a.backend.startswith("hqp:") and got_t.backend.startswith("hqp:")
    np.testing.assert_allclose(got_a.qddot, ref_a.qddot, rtol=0, atol=1e-8)
    np.testing.assert_allclose(got_t.qddot, ref_t.qddot, rtol=0, atol=1e-8)
    np.testing.assert_allclose(got_t.tau, ref_t.tau, rtol=0, atol=1e-7)


def _hand_position(robot: tp.Robot):
    model = robot.model
    data = model.createData()
    fid = model.getFrameId("panda_hand")

    def at(q: np.ndarray) -> pin.SE3:
        pin.framesForwardKinematics(model, data, q)
        return data.oMf[fid]

    return at


def test_box_bound_holds_in_closed_loop_at_velocity_and_acceleration(panda: tp.Robot) -> None:
    """A hand target beyond a box wall: the hand, from Pinocchio at every next state, stays in
    the box at velocity level (Euler steps) and at acceleration level (semi-implicit Euler),
    and ends pressed against the wall."""
    hand, posture = _tasks(panda, 0.4)
    panda.update(Q0)
    wall = float(panda.frame_position("panda_hand")[0]) + 0.15
    box = tp.Bounded(tp.PositionTask("box", "panda_hand"), upper=[wall, np.inf, np.inf], gain=5.0)
    where = _hand_position(panda)
    for level in ("velocity", "acceleration"):
        stack = tp.Stack([[JointPositionLimits(panda), box], hand, posture])
        if level == "acceleration":
            hand.kp, hand.kd = np.asarray(25.0), np.asarray(10.0)
        q, v = Q0.copy(), np.zeros(panda.nv)
        for _ in range(300):
            panda.update(q, v)
            if level == "velocity":
                v = stack.velocity(panda, dt=DT).qdot
            else:
                v = v + DT * stack.acceleration(panda, dt=DT).qddot
            q = panda.integrate(q, v, DT)
            assert where(q).translation[0] <= wall + 1e-4
        assert where(q).translation[0] > wall - 5e-3


def test_cone_bound_holds_in_closed_loop(panda: tp.Robot) -> None:
    """An orientation target 1 rad away about x, the hand's z axis kept within 0.3 rad of its
    start: the angle from Pinocchio's rotation at every next state stays within the cone."""
    panda.update(Q0)
    start = panda.frame_transform("panda_hand")
    axis = start.rotation[:, 2].copy()
    target = start.copy()
    target.rotation = pin.utils.rotate("x", 1.0) @ start.rotation
    pose = tp.FrameTask("pose", "panda_hand", target, kp=5.0)
    cone = tp.OrientationCone("panda_hand", (0, 0, 1), 0.3, world_axis=axis, gain=5.0)
    stack = tp.Stack([[JointPositionLimits(panda), cone], pose, tp.PostureTask("p", Q0, kp=1.0)])
    where = _hand_position(panda)
    q = Q0.copy()
    worst = 0.0
    for _ in range(250):
        panda.update(q)
        q = panda.integrate(q, stack.velocity(panda, dt=DT).qdot, DT)
        worst = max(worst, float(np.arccos(np.clip(where(q).rotation[:, 2] @ axis, -1, 1))))
    assert worst <= 0.3 + 1e-4
    assert worst > 0.29  # the target pulled it to the edge


def test_support_polygon_holds_in_closed_loop(panda: tp.Robot) -> None:
    """The CoM ground projection kept within 2 cm ahead of its start while the hand reaches
    0.4 m forward: Pinocchio's CoM at every next state stays inside."""
    hand, posture = _tasks(panda, 0.4)
    panda.update(Q0)
    cx, cy = panda.com[:2]
    square = [
        [cx - 0.2, cy - 0.2],
        [cx + 0.02, cy - 0.2],
        [cx + 0.02, cy + 0.2],
        [cx - 0.2, cy + 0.2],
    ]
    poly = tp.SupportPolygonCoM(square, gain=5.0)
    # joint speeds bounded too: without them the top level lets the arm whirl at 45 rad/s
    # to keep the CoM back, where one step's second-order motion is no longer small
    limits = [JointPositionLimits(panda), JointVelocityLimits(panda), poly]
    stack = tp.Stack([limits, hand, posture])
    data = panda.model.createData()
    q = Q0.copy()
    front = []
    for _ in range(60):
        panda.update(q)
        q = panda.integrate(q, stack.velocity(panda, dt=DT).qdot, DT)
        front.append(float(pin.centerOfMass(panda.model, data, q)[0]))
    assert max(front) <= cx + 0.02 + 1e-3
    assert max(front) > cx + 0.015


def test_torque_and_position_limits_hold_in_closed_loop(panda: tp.Robot) -> None:
    """Torque limits (40 % of the model's) over position and speed limits (0.5 rad/s) at torque
    level, the plant integrated by Pinocchio's ABA under the commanded torque: |tau| never
    exceeds its limit, no joint passes a position limit, and ABA's acceleration is the
    commanded one. (The speed limit keeps the one-step position bound within the braking the
    torque limits allow.)"""
    hand, posture = _tasks(panda, 0.5)
    hand.kp, hand.kd = np.asarray(100.0), np.asarray(20.0)
    tmax = 0.4 * panda.torque_limits  # above gravity (at most 26 % of a limit here)
    joints = [JointPositionLimits(panda), JointVelocityLimits(panda, limits=0.5)]
    stack = tp.Stack([TorqueLimits(panda, limits=tmax), joints, hand, posture])
    lo, hi = panda.position_limits
    data = panda.model.createData()
    q, v = Q0.copy(), np.zeros(panda.nv)
    bound = False
    for _ in range(100):
        panda.update(q, v)
        res = stack.torque(panda, dt=DT)
        assert np.all(np.abs(res.tau) <= tmax + 1e-7)
        bound |= bool(np.any(np.abs(res.tau) > tmax - 1e-6))
        a = pin.aba(panda.model, data, q, v, res.tau)
        np.testing.assert_allclose(a, res.qddot, rtol=0, atol=1e-6)
        v = v + DT * a
        q = panda.integrate(q, v, DT)
        assert np.all(q <= hi + 1e-9) and np.all(q >= lo - 1e-9)
        assert np.all(res.levels[1].residual == 0.0)  # the joint level was feasible throughout
    assert bound


def test_every_level_names_what_it_needs(panda: tp.Robot) -> None:
    hand, posture = _tasks(panda, 0.1)
    panda.update(Q0, V0)
    tau_stack = tp.Stack([TorqueLimits(panda), hand, posture])
    with pytest.raises(tp.TaskprioError, match=r"stack.acceleration\(robot, dt=...\)"):
        tau_stack.acceleration(panda)
    with pytest.raises(tp.TaskprioError, match="dt="):
        tau_stack.torque(panda)
    with pytest.raises(tp.TaskprioError, match="TorqueLimits bounds joint accelerations"):
        tau_stack.velocity(panda, dt=DT)
    with pytest.raises(tp.TaskprioError, match="nakamura"):
        tp.Stack([TorqueLimits(panda), hand], method="chiaverini").torque(panda, dt=DT)
    with pytest.raises(tp.TaskprioError, match="velocity_batch resolves equality levels only"):
        tau_stack.velocity_batch(panda, Q0[None, :])


def test_levels_of_bound_tasks_are_named_after_them(panda: tp.Robot) -> None:
    hand, posture = _tasks(panda, 0.1)
    cone = tp.OrientationCone("panda_hand", (0, 0, 1), 0.3, name="cone")
    stack = tp.Stack([[JointPositionLimits(panda), cone], [hand, cone], posture])
    assert stack.level_names == ["JointPositionLimits+cone", "hand", "p"]


def test_a_moving_box_and_unknown_frames(panda: tp.Robot) -> None:
    """A bound whose task follows a reference moves with it (stack.update_references), and
    stack.check names a frame a bound task lacks."""
    hand, posture = _tasks(panda, 0.1)
    task = tp.PositionTask("origin", "panda_hand")
    box = tp.Bounded(task, lower=-0.05, upper=0.05)
    task.follow(lambda t: (np.array([t, 0.0, 0.0]), np.zeros(3), np.zeros(3)))
    stack = tp.Stack([box, hand, posture])
    panda.update(Q0)
    stack.update_references(0.3)
    np.testing.assert_allclose(
        box.output(panda), panda.frame_position("panda_hand") - [0.3, 0.0, 0.0], atol=1e-14
    )
    bad = tp.Stack([tp.OrientationCone("no_such_frame", (0, 0, 1), 0.3), hand])
    with pytest.raises(tp.UnknownNameError, match="no_such_frame"):
        bad.check(panda)
