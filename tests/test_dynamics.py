"""Operational-space quantities: identities, task-space dynamics under ABA, fallback."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from taskprio import models
from taskprio.dynamics import (
    frame_operational_space,
    operational_space,
    pseudo_inverse_null_space,
)
from taskprio.errors import TaskprioError
from taskprio.hierarchy.torque import resolve_torque
from taskprio.inverses import Damped
from taskprio.robot import Robot


def _state(robot: Robot, seed: int) -> None:
    rng = np.random.default_rng(seed)
    robot.update(robot.random_configuration(rng), rng.normal(scale=0.5, size=robot.nv))


CASES = [
    ("arm", "ee", "pose"),
    ("arm", "ee", "position"),
    ("arm", "wrist", "position"),
    ("panda", "panda_hand_tcp", "pose"),
    ("panda", "panda_hand_tcp", "orientation"),
]


@pytest.mark.parametrize(("name", "frame", "rows"), CASES)
@pytest.mark.parametrize("seed", range(3))
def test_identities(name, frame, rows, seed, request):
    """J Jbar = I, N idempotent, J M^-1 N^T = 0, and the Moore-Penrose projector leaks."""
    robot = request.getfixturevalue(name)
    _state(robot, seed)
    os_ = frame_operational_space(robot, frame, rows=rows)
    J, M = os_.jacobian, robot.mass_matrix
    Minv = np.linalg.inv(M)
    m = J.shape[0]
    assert not os_.singular
    np.testing.assert_allclose(J @ os_.jbar, np.eye(m), atol=1e-10)
    N = os_.null_space
    np.testing.assert_allclose(N @ N, N, atol=1e-10)
    np.testing.assert_allclose(J @ Minv @ N.T, 0.0, atol=1e-10)
    # Independent closed forms with explicit inverses.
    Lam = np.linalg.inv(J @ Minv @ J.T)
    np.testing.assert_allclose(os_.inertia, Lam, rtol=1e-8, atol=1e-10 * np.abs(Lam).max())
    np.testing.assert_allclose(os_.jbar, Minv @ J.T @ Lam, rtol=1e-8, atol=1e-10)
    # The kinematic projector I - J^+ J is a projector too, but not dynamically consistent.
    P = pseudo_inverse_null_space(J)
    np.testing.assert_allclose(P @ P, P, atol=1e-10)
    leak = np.linalg.norm(J @ Minv @ P.T) / np.linalg.norm(J @ Minv)
    assert leak > 1e-2
    assert np.linalg.norm(J @ Minv @ N.T) / np.linalg.norm(J @ Minv) < 1e-10


@pytest.mark.parametrize("seed", range(3))
def test_task_space_dynamics_under_aba(arm, seed):
    """With tau = J^T F, ABA gives Lambda xddot + mu + p = F (Khatib 1987 Eq. 10)."""
    _state(arm, seed)
    q, v = np.array(arm.q), np.array(arm.v)
    os_ = frame_operational_space(arm, "ee")
    F = np.random.default_rng(50 + seed).normal(size=6)
    qdd = pin.aba(arm.model, arm.model.createData(), q, v, os_.jacobian.T @ F)
    xdd = os_.jacobian @ qdd + arm.frame_drift("ee")
    np.testing.assert_allclose(os_.inertia @ xdd + os_.mu + os_.p, F, atol=1e-9)
    # p is the gravity part: at zero velocity mu vanishes.
    arm.update(q, np.zeros(7))
    os0 = frame_operational_space(arm, "ee")
    np.testing.assert_allclose(os0.mu, 0.0, atol=1e-12)
    Minv = np.linalg.inv(arm.mass_matrix)
    J = os0.jacobian
    np.testing.assert_allclose(
        os0.p, np.linalg.inv(J @ Minv @ J.T) @ J @ Minv @ arm.gravity, rtol=1e-8, atol=1e-9
    )


@pytest.mark.parametrize("seed", range(3))
def test_khatib_law_with_posture_equals_resolve_torque(arm, seed):
    """Khatib's Gamma = J^T(Lambda F* + mu + p) + N^T Gamma_0 with Gamma_0 = h (the bias left
    in the null space compensated) is the one-level resolve_torque."""
    _state(arm, seed)
    os_ = frame_operational_space(arm, "ee")
    xdd = np.random.default_rng(seed).normal(size=6)
    tau = os_.torque(xdd, posture_torque=arm.nonlinear_effects)
    drift = arm.frame_drift("ee")
    res = resolve_torque(
        [(os_.jacobian, xdd - drift)], mass_matrix=arm.mass_matrix, bias=arm.nonlinear_effects
    )
    np.testing.assert_allclose(tau, res.tau, rtol=1e-8, atol=1e-8)


def test_singular_fallback_is_documented_pseudo_inverse(arm):
    """At the stretched elbow Lambda does not exist: pinv of J M^-1 J^T (Eq. 37), finite."""
    arm.update(np.array([0.3, 0.5, 0.2, 0.0, 0.4, 0.6, 0.1]), np.zeros(7))
    os_ = frame_operational_space(arm, "wrist", rows="position")
    assert os_.singular and os_.rank == 2 and os_.sigma_min == 0.0
    J, M = os_.jacobian, arm.mass_matrix
    Minv = np.linalg.inv(M)
    expect = np.linalg.pinv(J @ Minv @ J.T, rcond=1e-10)
    np.testing.assert_allclose(os_.inertia, expect, rtol=1e-6, atol=1e-8 * np.abs(expect).max())
    for a in (os_.inertia, os_.jbar, os_.null_space, os_.mu, os_.p):
        assert np.all(np.isfinite(a))
    N = os_.null_space
    np.testing.assert_allclose(N @ N, N, atol=1e-9)
    np.testing.assert_allclose(J @ Minv @ N.T, 0.0, atol=1e-9)


def test_damped_inertia(arm):
    """A damped policy gives (J M^-1 J^T + lambda^2 I)^-1 and a true projector still."""
    _state(arm, 7)
    lam = 0.2
    os_ = frame_operational_space(arm, "ee", rows="position", inverse=Damped(damping=lam))
    J = os_.jacobian
    G = J @ np.linalg.inv(arm.mass_matrix) @ J.T
    np.testing.assert_allclose(os_.inertia, np.linalg.inv(G + lam**2 * np.eye(3)), rtol=1e-9)
    assert os_.damping == pytest.approx(lam)
    np.testing.assert_allclose(os_.null_space @ os_.null_space, os_.null_space, atol=1e-10)


def test_bad_input(arm):
    _state(arm, 0)
    with pytest.raises(TaskprioError, match="jacobian must have 7 columns"):
        operational_space(arm, np.ones((3, 6)))
    with pytest.raises(TaskprioError, match="drift must have length 3"):
        operational_space(arm, np.ones((3, 7)), np.zeros(2))
    with pytest.raises(TaskprioError, match="NaN"):
        operational_space(arm, np.full((3, 7), np.nan))
    with pytest.raises(TaskprioError, match="rows 'twist' unknown; rows are: pose"):
        frame_operational_space(arm, "ee", rows="twist")
    with pytest.raises(TaskprioError, match="frame 'hand' not found"):
        frame_operational_space(arm, "hand")
    kinematic = models.planar([1.0, 1.0])
    with pytest.raises(TaskprioError, match="no inertial parameters"):
        frame_operational_space(kinematic, "ee", rows="position")
