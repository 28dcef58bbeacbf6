"""resolve_torque: decoupling under Pinocchio's ABA, equivalence with the M-weighted
acceleration hierarchy (and an independent sequential KKT solve), fallbacks, bad input."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import scipy.linalg

from taskprio import models
from taskprio.errors import TaskprioError
from taskprio.hierarchy.torque import resolve_torque
from taskprio.hierarchy.velocity import resolve_acceleration
from taskprio.inverses import Damped, Pinv, VariableDamping
from taskprio.robot import Robot

DECOUPLING_RTOL = 1e-8


def _levels(robot: Robot, rng: np.random.Generator):
    """Random state and a 4-level stack: EE position, EE orientation, elbow/fingers, posture.

    Returns (q, v, levels, xddot_star, drifts) with levels (J_k, xddot*_k - Jdot_k v).
    """
    q = robot.random_configuration(rng)
    v = rng.normal(scale=0.5, size=robot.nv)
    robot.update(q, v)
    ee = "ee" if "ee" in robot.frame_names else "panda_hand_tcp"
    J = robot.frame_jacobian(ee)
    d = robot.frame_drift(ee)
    jacs = [J[:3], J[3:]]
    drifts = [d[:3], d[3:]]
    if robot.nv == 9:  # Panda: the fingers as a third, feasible level
        Jf = np.zeros((2, 9))
        Jf[0, 7] = Jf[1, 8] = 1.0
        jacs.append(Jf)
        drifts.append(np.zeros(2))
    else:  # a 3-row elbow level that only one direction is left for: infeasible
        jacs.append(robot.frame_jacobian("elbow")[:3])
        drifts.append(robot.frame_drift("elbow")[:3])
    jacs.append(np.eye(robot.nv))
    drifts.append(np.zeros(robot.nv))
    xdd = [rng.normal(size=Jk.shape[0]) for Jk in jacs]
    levels = [(Jk, x - dk) for Jk, x, dk in zip(jacs, xdd, drifts)]
    return q, v, levels, xdd, drifts


def _true_task_acceleration(robot: Robot, q, v, tau, J_rows, frame: str, h: float = 1e-5):
    """Task acceleration along the true motion, by central differences of the frame twist."""
    model, data = robot.model, robot.model.createData()
    a = pin.aba(model, data, q, v, tau)
    out = []
    for s in (-1.0, 1.0):
        qs = pin.integrate(model, q, s * h * v + 0.5 * h * h * a)
        vs = v + s * h * a
        pin.forwardKinematics(model, data, qs, vs)
        pin.updateFramePlacements(model, data)
        fid = model.getFrameId(frame)
        twist = pin.getFrameVelocity(model, data, fid, pin.LOCAL_WORLD_ALIGNED).vector
        out.append(np.asarray(twist)[J_rows])
    return (out[1] - out[0]) / (2 * h)


@pytest.mark.parametrize("name", ["arm", "panda"])
@pytest.mark.parametrize("seed", range(5))
def test_decoupling_under_aba(name, seed, request):
    """J_k qddot + Jdot_k v = xddot*_k for every feasible level, qddot from pin.aba."""
    robot = request.getfixturevalue(name)
    rng = np.random.default_rng(seed)
    q, v, levels, xdd, drifts = _levels(robot, rng)
    res = resolve_torque(levels, mass_matrix=robot.mass_matrix, bias=robot.nonlinear_effects)
    qdd = pin.aba(robot.model, robot.model.createData(), q, v, res.tau)
    feasible = [d.rank == J.shape[0] for (J, _), d in zip(levels, res.levels)]
    assert feasible[:2] == [True, True]
    assert feasible[-1] is False  # the posture cannot be met in full
    assert feasible[2] is (name == "panda")
    for (J, _), x, dk, ok in zip(levels, xdd, drifts, feasible):
        if ok:
            achieved = J @ qdd + dk
            scale = max(np.linalg.norm(x), np.linalg.norm(dk), 1.0)
            assert np.linalg.norm(achieved - x) <= DECOUPLING_RTOL * scale
    # The model's qddot is the ABA one.
    np.testing.assert_allclose(res.qddot, qdd, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("seed", range(3))
def test_drift_is_the_true_task_acceleration(arm, seed):
    """The decoupled level really accelerates as commanded along the simulated motion."""
    rng = np.random.default_rng(100 + seed)
    q, v, levels, xdd, _ = _levels(arm, rng)
    res = resolve_torque(levels, mass_matrix=arm.mass_matrix, bias=arm.nonlinear_effects)
    fd = _true_task_acceleration(arm, q, v, res.tau, slice(0, 3), "ee")
    np.testing.assert_allclose(fd, xdd[0], rtol=1e-5, atol=1e-5)


def _sequential_kkt(levels, M):
    """Independent lexicographic solve: per level, least squares on the affine set left by
    the higher levels (explicit null-space basis); then the minimum-M-norm point of the
    final set (KKT system). No projector recursion, no weighted inverse."""
    n = M.shape[0]
    C = np.zeros((0, n))
    c = np.zeros(0)
    x0 = np.zeros(n)
    for J, a in levels:
        Z = scipy.linalg.null_space(C) if C.shape[0] else np.eye(n)
        if Z.shape[1] == 0:
            break
        y, *_ = np.linalg.lstsq(J @ Z, a - J @ x0, rcond=1e-10)
        x0 = x0 + Z @ y
        C = np.vstack([C, J])
        c = np.concatenate([c, J @ x0])
    K = np.block([[M, C.T], [C, np.zeros((C.shape[0], C.shape[0]))]])
    sol, *_ = np.linalg.lstsq(K, np.concatenate([np.zeros(n), c]), rcond=1e-12)
    return sol[:n]


@pytest.mark.parametrize("name", ["arm", "panda"])
@pytest.mark.parametrize("seed", range(4))
def test_torque_equals_inverse_dynamics_of_weighted_acceleration_hierarchy(name, seed, request):
    """tau = M qddot + h with qddot the M-weighted acceleration hierarchy (two references)."""
    robot = request.getfixturevalue(name)
    q, v, levels, _, _ = _levels(robot, np.random.default_rng(10 + seed))
    M, h = robot.mass_matrix, robot.nonlinear_effects
    res = resolve_torque(levels, mass_matrix=M, bias=h)
    ref = resolve_acceleration(levels, weight=M).qddot
    kkt = _sequential_kkt(levels, M)
    scale = np.linalg.norm(res.tau)
    np.testing.assert_allclose(res.tau, M @ ref + h, atol=1e-9 * scale)
    np.testing.assert_allclose(res.qddot, kkt, atol=1e-7 * max(np.linalg.norm(kkt), 1.0))
    rnea = pin.rnea(robot.model, robot.model.createData(), q, v, kkt)
    np.testing.assert_allclose(res.tau, rnea, atol=1e-7 * scale)


def test_lower_levels_do_not_disturb_higher(arm):
    """Changing the targets of lower levels leaves the higher levels' accelerations alone."""
    rng = np.random.default_rng(3)
    _, _, levels, _, _ = _levels(arm, rng)
    M, h = arm.mass_matrix, arm.nonlinear_effects
    base = resolve_torque(levels, mass_matrix=M, bias=h)
    changed = [
        *levels[:2],
        (levels[2][0], 10 * rng.normal(size=3)),
        (levels[3][0], 10 * rng.normal(size=7)),
    ]
    other = resolve_torque(changed, mass_matrix=M, bias=h)
    for J, _ in levels[:2]:
        np.testing.assert_allclose(J @ other.qddot, J @ base.qddot, atol=1e-9)
    assert np.linalg.norm(other.tau - base.tau) > 1.0


def test_one_level_is_khatib_1987(arm):
    """One level: tau = J^T Lambda (xddot* - Jdot v) + h (Lambda from explicit inverses)."""
    rng = np.random.default_rng(4)
    q = arm.random_configuration(rng)
    arm.update(q, rng.normal(size=7))
    J, d = arm.frame_jacobian("ee"), arm.frame_drift("ee")
    x = rng.normal(size=6)
    M, h = arm.mass_matrix, arm.nonlinear_effects
    Lam = np.linalg.inv(J @ np.linalg.inv(M) @ J.T)
    res = resolve_torque([(J, x - d)], mass_matrix=M, bias=h)
    np.testing.assert_allclose(res.tau, J.T @ Lam @ (x - d) + h, rtol=1e-8, atol=1e-8)


def test_singular_level_uses_pseudo_inverse_fallback(arm):
    """At the stretched-elbow singularity Lambda does not exist: finite torques, rank 2, the
    M-weighted least-squares acceleration (Eq. 37), diagnostics say so."""
    q = np.array([0.3, 0.5, 0.2, 0.0, 0.4, 0.6, 0.1])  # elbow stretched (joint4 = 0)
    arm.update(q, np.zeros(7))
    J = arm.frame_jacobian("wrist")[:3]
    M, h = arm.mass_matrix, arm.nonlinear_effects
    radial = arm.frame_position("wrist") - arm.frame_position("joint2")
    a = radial / np.linalg.norm(radial)  # along the stretched arm: unreachable
    res = resolve_torque([(J, a), (np.eye(7), np.zeros(7))], mass_matrix=M, bias=h)
    assert np.all(np.isfinite(res.tau))
    assert res.levels[0].rank == 2
    assert res.levels[0].sigma_min == 0.0
    L = np.linalg.cholesky(M)
    expect = np.linalg.solve(L.T, np.linalg.pinv(np.linalg.solve(L, J.T).T, rcond=1e-10) @ a)
    np.testing.assert_allclose(J @ res.qddot, J @ expect, atol=1e-12)
    np.testing.assert_allclose(res.levels[0].residual, J @ res.qddot - a)


def test_dependent_rows_and_conflicting_targets():
    """Duplicated rows with conflicting targets: least squares, no NaN, rank reported."""
    robot = models.anthropomorphic7()
    rng = np.random.default_rng(5)
    robot.update(robot.random_configuration(rng), np.zeros(7))
    J = robot.frame_jacobian("ee")[:3]
    Jd = np.vstack([J, J[:1]])
    a = np.array([1.0, 0.0, 0.0, -1.0])
    res = resolve_torque([(Jd, a)], mass_matrix=robot.mass_matrix, bias=robot.gravity)
    assert res.levels[0].rank == 3
    np.testing.assert_allclose(J[0] @ res.qddot, 0.0, atol=1e-10)  # mean of +1 and -1


def test_damped_lower_level_keeps_top_level_exact(arm):
    """A damped policy on a level near singular damps it, and the top level stays exact."""
    rng = np.random.default_rng(6)
    _, _, levels, _, _ = _levels(arm, rng)
    M, h = arm.mass_matrix, arm.nonlinear_effects
    policy = VariableDamping(eps=10.0, lambda_max=1.0)  # wide region: always damped
    res = resolve_torque(levels, mass_matrix=M, bias=h, inverse=[Pinv(), policy, policy, policy])
    J1, a1 = levels[0]
    np.testing.assert_allclose(J1 @ res.qddot, a1, atol=1e-9)
    assert res.levels[1].damping > 0.0
    exact = resolve_torque(levels, mass_matrix=M, bias=h)
    assert np.linalg.norm(res.levels[1].residual) > np.linalg.norm(exact.levels[1].residual)
    # A damped policy for every level equals the acceleration hierarchy with the same policy.
    ref = resolve_acceleration(levels, weight=M, inverse=Damped(damping=0.3)).qddot
    damped = resolve_torque(levels, mass_matrix=M, bias=h, inverse=Damped(damping=0.3))
    np.testing.assert_allclose(damped.qddot, ref, atol=1e-9)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"levels": []}, "non-empty sequence"),
        ({"mass_matrix": -np.eye(7)}, "positive definite"),
        ({"mass_matrix": np.triu(np.ones((7, 7))) + 7 * np.eye(7)}, "symmetric"),
        ({"mass_matrix": np.eye(6)}, "mass_matrix must have 7 columns"),
        ({"bias": np.zeros(6)}, "bias must have length 7"),
        ({"bias": np.full(7, np.nan)}, "bias contains NaN"),
        ({"levels": [(np.ones((3, 7)), [0.0, np.inf, 0.0])]}, "contains NaN or infinite"),
        ({"levels": [(np.ones((3, 6)), np.zeros(3))]}, "mass_matrix must have 6 columns"),
        ({"levels": [(np.ones((3, 7)), np.zeros(2))]}, "must have length 3"),
        ({"levels": [(np.zeros((0, 7)), np.zeros(0))]}, "zero rows"),
        ({"inverse": "svd"}, "not understood"),
    ],
)
def test_bad_input_raises_clearly(kwargs, match):
    args = {
        "levels": [(np.ones((3, 7)), np.zeros(3))],
        "mass_matrix": np.eye(7),
        "bias": np.zeros(7),
    }
    args.update(kwargs)
    with pytest.raises(TaskprioError, match=match):
        resolve_torque(args.pop("levels"), **args)


def test_zero_jacobian_level_gives_bias_only():
    """A level with an all-zero Jacobian (every direction lost) contributes nothing."""
    res = resolve_torque(
        [(np.zeros((2, 4)), np.ones(2))], mass_matrix=2 * np.eye(4), bias=np.arange(4.0)
    )
    np.testing.assert_array_equal(res.tau, np.arange(4.0))
    assert res.levels[0].rank == 0 and res.levels[0].sigma_min == 0.0
    np.testing.assert_array_equal(res.levels[0].residual, -np.ones(2))
