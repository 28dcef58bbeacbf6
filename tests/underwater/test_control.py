"""Vehicle tasks, thrust allocation, the controller and the case studies (shortened)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from taskprio import TaskprioError
from taskprio import underwater as uw
from taskprio.underwater import scenarios
from taskprio.underwater.allocation import ThrustAllocator
from taskprio.underwater.tasks import AttitudeTask, DepthTask, HeadingTask, euler_zyx

TASKS = [
    lambda: AttitudeTask("att", "base", (0.1, -0.2)),
    lambda: HeadingTask("hdg", "base", 1.0),
    lambda: DepthTask("depth", "base", 3.0),
    lambda: DepthTask("ee_depth", "ee", 3.0),
]


def _value(task, robot, q):
    robot.update(q)
    return task.target - task.evaluate(robot).error


@pytest.mark.parametrize("make", TASKS)
def test_vehicle_task_jacobian_and_drift_by_finite_differences_on_the_manifold(make):
    model = uw.bluerov2_manipulator()
    robot = model.robot
    pm = robot.model
    task = make()
    rng = np.random.default_rng(0)
    h = 1e-6
    for _ in range(4):
        q = robot.random_configuration(rng)
        q[3:7] = pin.Quaternion(pin.rpy.rpyToMatrix(*rng.uniform(-0.6, 0.6, 3))).coeffs()
        v = rng.normal(size=robot.nv)
        robot.update(q, v)
        terms = task.evaluate(robot)
        qp, qm = pin.integrate(pm, q, h * v), pin.integrate(pm, q, -h * v)
        rate = (_value(task, robot, qp) - _value(task, robot, qm)) / (2 * h)
        np.testing.assert_allclose(terms.jacobian @ v, rate, atol=1e-6)
        robot.update(qp, v)
        jp = task.evaluate(robot).jacobian @ v
        robot.update(qm, v)
        jm = task.evaluate(robot).jacobian @ v
        np.testing.assert_allclose(terms.drift, (jp - jm) / (2 * h), atol=1e-5)


def test_euler_zyx_inverts_pinocchio_rpy():
    rng = np.random.default_rng(1)
    for _ in range(10):
        rpy = rng.uniform([-3, -1.5, -3], [3, 1.5, 3])
        np.testing.assert_allclose(euler_zyx(pin.rpy.rpyToMatrix(*rpy)), rpy, atol=1e-12)


# ------------------------------------------------------------------ allocation
def _bluerov_b():
    model = uw.bluerov2_heavy()
    return model, model.thruster_matrix(model.robot.neutral())


def test_unsaturated_allocation_is_the_weighted_pseudo_inverse():
    model, b = _bluerov_b()
    weights = np.linspace(1.0, 2.0, 8)
    alloc = ThrustAllocator.for_model(model, weights=weights)
    wrench = np.array([5.0, -3.0, 4.0, 0.2, -0.1, 0.5])
    res = alloc.allocate(b, wrench)
    winv = np.diag(1.0 / weights)
    expected = winv @ b.T @ np.linalg.solve(b @ winv @ b.T, wrench)
    np.testing.assert_allclose(res.thrust, expected, atol=1e-10)
    np.testing.assert_allclose(res.wrench, wrench, atol=1e-10)
    assert not res.saturated and not res.at_limit.any()


def test_saturated_allocation_keeps_the_highest_priority_components():
    model, b = _bluerov_b()
    alloc = ThrustAllocator.for_model(model, priorities=[(3, 4), (2,), (0, 1, 5)])
    wrench = np.array([400.0, 0.0, 30.0, 1.0, -0.8, 2.0])  # surge far beyond capacity
    res = alloc.allocate(b, wrench)
    lo, hi = model.thrust_limits
    assert res.saturated and res.at_limit.any()
    assert np.all(res.thrust >= lo - 1e-9) and np.all(res.thrust <= hi + 1e-9)
    np.testing.assert_allclose(res.wrench[[3, 4]], wrench[[3, 4]], atol=1e-5)
    np.testing.assert_allclose(res.wrench[2], wrench[2], atol=1e-5)
    assert res.group_residual[0] < 1e-5 and res.group_residual[2] > 100.0
    # the lowest group gets the bounded least-squares best: no better surge is possible
    # while holding the higher rows (checked against a tighter problem from scipy)
    from scipy.optimize import linprog

    eq = b[[3, 4, 2]]
    best = linprog(-b[0], A_eq=eq, b_eq=wrench[[3, 4, 2]], bounds=list(zip(lo, hi)))
    assert res.wrench[0] <= -best.fun + 1e-4
    assert res.wrench[0] > 0.9 * -best.fun


def test_allocation_rejects_bad_priorities():
    model, b = _bluerov_b()
    alloc = ThrustAllocator.for_model(model, priorities=[(3, 7)])
    with pytest.raises(TaskprioError, match="out of range"):
        alloc.allocate(b, 1e3 * np.ones(6))


# ------------------------------------------------------------------ case studies
def test_snake_holds_its_head_while_the_tail_moves():
    traj, m = scenarios.snake_head_hold(duration=3.0)
    assert m["head_position_error_max_m"] < 5e-3
    assert m["head_orientation_error_max_rad"] < 1e-2
    assert m["tail_tracking_error_rad"] < 1e-2
    tail = traj.meta["tail_joints"]
    assert len(tail) == 2
    # the tail actually moves
    iq = [uw.eelume_snake(10).robot.joint_q_index(n) for n in tail]
    assert np.ptp(traj.q[:, iq], axis=0).min() > 0.01


def test_vehicle_dive_reaches_depth_and_heading_keeping_level():
    traj, m = scenarios.vehicle_dive(duration=12.0)
    assert m["depth_error_m"] < 0.05
    assert m["heading_error_rad"] < 0.05
    assert m["roll_pitch_max_rad"] < 0.05
    assert set(traj.extras) >= {"thrust", "saturated", "depth", "euler"}
    lo, hi = uw.bluerov2_heavy().thrust_limits
    assert np.all(traj.extras["thrust"] >= lo - 1e-9) and np.all(traj.extras["thrust"] <= hi + 1e-9)


def test_controller_and_plant_run_under_taskprio_sim_simulate():
    from taskprio.sim.simulate import simulate
    from taskprio.underwater.control import UnderwaterTaskController

    model = uw.bluerov2_heavy()
    alloc = ThrustAllocator.for_model(model)
    controller = UnderwaterTaskController(
        model, [[AttitudeTask("rp")], [DepthTask("depth", "base", 1.0)]], allocator=alloc
    )
    plant = uw.UnderwaterPlant(model, actuation="thrusters", allocator=alloc)
    traj = simulate(
        model.robot, controller, model.robot.neutral(), dt=0.01, duration=0.5, plant=plant
    )
    assert not traj.partial
    assert traj.q[-1, 2] > 0.2  # diving towards 1 m
    assert traj.extras["thrust"].shape == (len(traj), 8)


def test_allocation_cache_follows_the_matrix_and_euler_terms_follow_the_state():
    """Fast paths against fresh computations: the cached pseudo-inverse is rebuilt when
    B(q) changes (thrusters on a snake's links), and the shared Euler terms when the
    robot's state does."""
    snake = uw.eelume_snake(4)
    rng = np.random.default_rng(3)
    cached = ThrustAllocator.for_model(snake)
    wrench = np.array([1.0, -2.0, 3.0, 0.0, 0.1, -0.2])
    for _ in range(3):
        b = snake.thruster_matrix(snake.robot.random_configuration(rng))[:6]
        fresh = ThrustAllocator.for_model(snake).allocate(b, wrench)
        np.testing.assert_allclose(cached.allocate(b, wrench).thrust, fresh.thrust, atol=1e-12)
    from taskprio.underwater.tasks import _euler_rate_terms, _euler_rate_terms_uncached

    robot = snake.robot
    for _ in range(3):
        robot.update(robot.random_configuration(rng), rng.normal(size=robot.nv))
        for got, want in zip(
            _euler_rate_terms(robot, "base"), _euler_rate_terms_uncached(robot, "base")
        ):
            np.testing.assert_array_equal(got, want)


def test_controller_solves_a_stack_with_bounds_as_a_strict_hierarchy():
    """A bound level in the controller's stack is kept (resolve_hqp), not dropped: the
    acceleration M^-1 (tau - b) of the command stays within the joint acceleration limits,
    and the same tasks without the level exceed them; without dt the stack is refused."""
    from taskprio.tasks import JointAccelerationLimits
    from taskprio.underwater.control import UnderwaterTaskController

    model = uw.bluerov2_manipulator()
    robot = model.robot
    amax = 0.5
    q = robot.neutral()
    q[2] = -2.0
    v = np.zeros(robot.nv)

    def tasks():
        return [[AttitudeTask("rp")], [DepthTask("ee_depth", "ee", 1.0)]]

    limits = JointAccelerationLimits(robot, amax)
    with pytest.raises(TaskprioError, match="dt"):
        UnderwaterTaskController(model, [[limits], *tasks()])
    bounded = UnderwaterTaskController(model, [[limits], *tasks()], dt=0.01)
    free = UnderwaterTaskController(model, tasks())
    dyn = model.terms(q, v, 0.0)
    accelerations = {}
    for name, controller in (("bounded", bounded), ("free", free)):
        out = controller(0.0, q, v)
        accelerations[name] = np.linalg.solve(dyn.mass_matrix, out.command - dyn.bias)
    joints = limits.v_indices
    assert np.max(np.abs(accelerations["bounded"][joints])) <= amax + 1e-9
    assert np.max(np.abs(accelerations["free"][joints])) > 2 * amax
