"""Gaze and centroidal angular-momentum tasks against finite differences on the manifold."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from helpers import manifold_directional, manifold_jacobian, manifold_second_derivative

from taskprio.errors import TaskprioError
from taskprio.robot import Robot
from taskprio.tasks.gaze import GazeTask
from taskprio.tasks.momentum import AngularMomentumTask, centroidal_momentum_terms

HEADS = {"talos": "rgbd_link", "g1": "d435_link"}


@pytest.fixture(scope="module")
def robots() -> dict[str, Robot]:
    return {n: Robot.from_example_robot_data(n) for n in ("g1", "talos")}


def _random_state(robot: Robot, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    q = robot.random_configuration(rng)
    v = rng.normal(size=robot.nv)
    robot.update(q, v)
    return q, v


@pytest.mark.parametrize("name", ["g1", "talos"])
@pytest.mark.parametrize("axis", [(1.0, 0.0, 0.0), (0.2, -0.5, 1.0)])
def test_gaze_jacobian_and_drift_match_finite_differences(
    robots: dict[str, Robot], name: str, axis: tuple[float, float, float], rng: np.random.Generator
) -> None:
    robot = robots[name]
    for _ in range(2):
        q, v = _random_state(robot, rng)
        target = robot.frame_position(HEADS[name]) + rng.normal(size=3)
        task = GazeTask("gaze", HEADS[name], target, axis=axis)
        e, J, drift = task.compute(robot)
        assert e.shape == (2,) and J.shape == (2, robot.nv)

        def x(qq: np.ndarray, task: GazeTask = task) -> np.ndarray:
            robot.update(qq)
            return -task.compute(robot)[0]  # x = -e

        def xdot(qq: np.ndarray, task: GazeTask = task, v: np.ndarray = v) -> np.ndarray:
            robot.update(qq, v)
            return task.compute(robot)[1] @ v

        np.testing.assert_allclose(J, manifold_jacobian(x, robot, q), atol=1e-7)
        # Drift two independent ways: d/dt (J v) and d^2/dt^2 x along q(t) = q (+) t v.
        np.testing.assert_allclose(drift, manifold_directional(xdot, robot, q, v), atol=1e-6)
        np.testing.assert_allclose(
            drift,
            manifold_second_derivative(x, robot, q, v),
            atol=1e-4 * max(1.0, np.abs(drift).max()),
        )
        robot.update(q, v)


def test_gaze_error_geometry(robots: dict[str, Robot]) -> None:
    robot = robots["talos"]
    q = robot.neutral()
    robot.update(q)
    head = robot.frame_transform(HEADS["talos"])
    ahead = head.translation + 2.0 * head.rotation[:, 0]
    task = GazeTask("gaze", HEADS["talos"], ahead)
    np.testing.assert_allclose(task.compute(robot)[0], 0.0, atol=1e-12)
    assert task.pointing_angle(robot) == pytest.approx(0.0, abs=1e-7)
    # 30 degrees to the left (+y of the head): |e| = sin(30 deg).
    side = head.translation + head.rotation @ np.array([np.cos(0.5236), np.sin(0.5236), 0.0])
    task.set_target(side)
    assert np.linalg.norm(task.compute(robot)[0]) == pytest.approx(np.sin(0.5236), rel=1e-9)
    assert task.pointing_angle(robot) == pytest.approx(0.5236, rel=1e-9)
    # Aliasing: the task keeps its own copy of the target.
    p = side.copy()
    task.set_target(p)
    p[0] += 1.0
    assert task.target[0] == pytest.approx(side[0])
    with pytest.raises(TaskprioError, match="axis must be nonzero"):
        GazeTask("g", HEADS["talos"], ahead, axis=(0, 0, 0))
    task.set_target(head.translation)
    with pytest.raises(TaskprioError, match=r"the target is .* m from frame 'rgbd_link'"):
        task.compute(robot)


def test_gaze_closed_loop_error_decreases(robots: dict[str, Robot]) -> None:
    """Velocity level on the fixed-base kinematics: the pointing angle decays monotonically."""
    robot = robots["talos"]
    q = robot.neutral()
    robot.update(q)
    head = robot.frame_transform(HEADS["talos"])
    target = head.translation + np.array([1.0, 0.6, -0.4])
    task = GazeTask("gaze", HEADS["talos"], target, kp=5.0)
    angles = []
    for _ in range(60):
        robot.update(q)
        angles.append(task.pointing_angle(robot))
        terms = task.evaluate(robot)
        qdot = np.linalg.pinv(terms.jacobian[:, 6:]) @ task.velocity_target(terms)
        q = robot.integrate(q, np.concatenate([np.zeros(6), qdot]), 0.02)
    assert angles[0] > 0.5
    assert np.all(np.diff(angles) < 0)
    assert angles[-1] < 0.05 * angles[0]


@pytest.mark.parametrize("name", ["g1", "talos"])
def test_angular_momentum_matches_finite_differences(
    robots: dict[str, Robot], name: str, rng: np.random.Generator
) -> None:
    robot = robots[name]
    model = robot.model
    q, v = _random_state(robot, rng)
    task = AngularMomentumTask("k", kd=8.0)
    e, J, drift = task.compute(robot)
    np.testing.assert_array_equal(e, 0.0)
    # Independent: the angular momentum about the CoM from the bodies' spatial momenta.
    data = model.createData()
    pin.forwardKinematics(model, data, q, v)
    c = pin.centerOfMass(model, data, q, v)
    k = np.zeros(3)
    for i in range(1, model.njoints):
        hi = data.oMi[i].act(model.inertias[i] * data.v[i])  # world frame, about the origin
        k += hi.angular - np.cross(c, hi.linear)
    np.testing.assert_allclose(J @ v, k, atol=1e-9 * max(1.0, np.abs(k).max()))

    def kg(qq: np.ndarray) -> np.ndarray:
        robot.update(qq, v)
        return task.compute(robot)[1] @ v

    # Drift = d/dt (A_k v) along q(t) = q (+) t v at constant v.
    np.testing.assert_allclose(
        drift, manifold_directional(kg, robot, q, v), atol=1e-6 * max(1.0, np.abs(drift).max())
    )
    robot.update(q, v)
    Ag, _ = centroidal_momentum_terms(robot)
    np.testing.assert_allclose(Ag[:3] @ v, robot.total_mass * (robot.com_jacobian @ v), atol=1e-8)
    # Targets: damping to k_d at the acceleration level, k_d at the velocity level.
    task.set_target([1.0, 0.0, 0.0])
    terms = task.evaluate(robot)
    np.testing.assert_allclose(task.velocity_target(terms), [1.0, 0.0, 0.0])
    np.testing.assert_allclose(
        task.acceleration_target(terms, v), 8.0 * (np.array([1.0, 0, 0]) - J @ v) - drift
    )
