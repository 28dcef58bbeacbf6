"""The Stack, CLIK, set-based joint limits and the kinematic case studies."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import scipy.linalg

import taskprio as tp
from taskprio.control import CLIK
from taskprio.errors import TaskprioError, UnknownNameError
from taskprio.inverses import VariableDamping
from taskprio.scenarios import kinematic_cases as cases
from taskprio.stack import Stack
from taskprio.tasks import FrameTask, JointLimitTask, PositionTask, PostureTask


@pytest.fixture()
def panda():
    return tp.Robot.from_example_robot_data("panda")


Q_PANDA = np.array([0.1, -0.3, 0.2, -2.0, 0.1, 1.8, 0.7, 0.02, 0.02])


def _panda_stack(robot, q):
    robot.update(q)
    target = robot.frame_transform("panda_hand")
    target.translation[:] += [0.05, -0.03, 0.02]
    pose = FrameTask("pose", "panda_hand", target, kp=5.0)
    elbow = PositionTask("elbow", "panda_link4", robot.frame_position("panda_link4") + 0.05)
    posture = PostureTask("posture", robot.neutral(), kp=1.0)
    return Stack([pose, elbow, posture]), pose


def test_stack_levels_match_the_resolver_on_the_assembled_matrices(panda):
    stack, _ = _panda_stack(panda, Q_PANDA)
    res = stack.velocity(panda)
    levels = []
    for level in stack.levels:
        terms = [t.evaluate(panda) for t in level]
        levels.append(
            (
                np.vstack([x.jacobian for x in terms]),
                np.concatenate([t.velocity_target(x) for t, x in zip(level, terms)]),
            )
        )
    # Independent sequential least squares with scipy null spaces.
    x = np.linalg.lstsq(levels[0][0], levels[0][1], rcond=None)[0]
    stacked = levels[0][0]
    for J, b in levels[1:]:
        Z = scipy.linalg.null_space(stacked)
        x = x + Z @ np.linalg.lstsq(J @ Z, b - J @ x, rcond=None)[0]
        stacked = np.vstack([stacked, J])
    np.testing.assert_allclose(res.qdot, x, atol=1e-9)
    assert res.levels[0].residual_norm < 1e-12
    assert len(res.levels) == len(res.errors) == 3


def test_fulfilled_task_yields_zero_velocity(panda):
    panda.update(Q_PANDA)
    pose = FrameTask("pose", "panda_hand", panda.frame_transform("panda_hand"))
    posture = PostureTask("posture", Q_PANDA)
    res = Stack([pose, posture]).velocity(panda)
    np.testing.assert_allclose(res.qdot, 0.0, atol=1e-12)


def test_clik_reaches_a_reachable_target_with_strictly_decreasing_error(panda):
    stack, _ = _panda_stack(panda, Q_PANDA)
    ctrl = CLIK(panda, stack)
    q = Q_PANDA.copy()
    errors = []
    for i in range(400):
        q, out = ctrl.step(q, 0.01, t=i * 0.01)
        errors.append(out.level_error[0])
    errors = np.array(errors)
    assert np.all(np.diff(errors[errors > 1e-10]) < 0)
    assert errors[-1] < 1e-6


def test_tasks_can_be_added_removed_and_retargeted(panda):
    stack, pose = _panda_stack(panda, Q_PANDA)
    assert stack.level_names == ["pose", "elbow", "posture"]
    stack.remove("elbow")
    assert stack.level_names == ["pose", "posture"]
    stack.add(PositionTask("elbow", "panda_link4", [0, 0, 0.5]), level=1)
    assert stack.level_names == ["pose", "posture+elbow"]
    pose.set_target(pin.SE3.Identity())
    assert stack.velocity(panda).qdot.shape == (panda.nv,)
    with pytest.raises(TaskprioError, match="already in the stack"):
        stack.add(PositionTask("elbow", "panda_link4"))
    with pytest.raises(UnknownNameError, match="task 'nope' not found"):
        stack.remove("nope")


def test_stack_bad_input(panda):
    panda.update(Q_PANDA)
    with pytest.raises(TaskprioError, match="the stack is empty"):
        Stack().velocity(panda)
    with pytest.raises(TaskprioError, match="method 'foo' unknown"):
        Stack(method="foo")
    with pytest.raises(TaskprioError, match="projector 'foo' unknown"):
        Stack(projector="foo")
    with pytest.raises(TaskprioError, match="inverse 'svd' not understood"):
        Stack(inverse="svd")
    with pytest.raises(UnknownNameError, match="frame 'hand' not found"):
        CLIK(panda, Stack([PositionTask("p", "hand")]))


def test_singular_stack_never_raises_nor_returns_nan(panda):
    q = panda.neutral()  # Panda at zero: shoulder and wrist singular
    panda.update(q)
    pose = FrameTask("pose", "panda_hand", pin.SE3(np.eye(3), np.array([2.0, 0, 0])))
    dup = FrameTask("dup", "panda_hand", pin.SE3(np.eye(3), np.array([-2.0, 0, 0])))
    for method in ("nakamura", "chiaverini"):
        res = Stack([pose, dup], method=method).velocity(panda)
        assert np.all(np.isfinite(res.qdot))


def test_joint_limit_task_holds_a_joint_at_its_band(panda):
    """A lower task drives joint 4 beyond its upper limit; the set-based task holds it at the
    band edge, and between ticks the joint never passes the limit by more than one step."""
    from taskprio.tasks import JointTask

    lo, hi = panda.position_limits
    q = Q_PANDA.copy()
    band = 0.1
    limits = JointLimitTask("limits", panda, band=band, kp=10.0)
    push = JointTask("push", "panda_joint4", hi[3] + 1.0, kp=5.0)
    ctrl = CLIK(panda, Stack([limits, push, PostureTask("posture", Q_PANDA)]))
    dt = 0.01
    ever_active = False
    for i in range(400):
        q_next, out = ctrl.step(q, dt, t=i * dt)
        ever_active = ever_active or bool(limits.active.any())
        step = np.abs(out.command) * dt
        assert q_next[3] <= hi[3] + step[3] + 1e-12
        q = q_next
    assert ever_active
    assert abs(q[3] - (hi[3] - band)) < 1e-3
    assert np.all(q[:7] <= hi[:7]) and np.all(q[:7] >= lo[:7])


def test_set_based_task_is_inactive_inside_the_band(panda):
    panda.update(Q_PANDA)
    limits = JointLimitTask("limits", panda, band=0.05)
    res = Stack([limits, PostureTask("posture", Q_PANDA)]).velocity(panda)
    assert res.levels[0].rank == 0 and res.levels[0].sigma_min == np.inf
    assert res.errors[0].size == 0


def test_planar_case_pinv_blows_up_while_robust_methods_stay_bounded():
    pinv = cases.planar_singularity("nakamura", "pinv", duration=10.0)[1]
    vd = cases.planar_singularity("nakamura", "variable_damping", duration=10.0)[1]
    sr = cases.planar_singularity("chiaverini", "pinv", duration=10.0)[1]
    assert pinv["peak_joint_speed"] > 50 * sr["peak_joint_speed"]
    assert pinv["peak_joint_speed"] > 10 * vd["peak_joint_speed"]
    # The top level keeps tracking under the robust laws.
    assert sr["levels"][0]["max_error"] < 1e-3
    assert pinv["levels"][1]["min_sigma"] < 1e-3 < vd["levels"][0]["min_sigma"]


def test_variable_damping_speed_bound_in_the_planar_case():
    r"""||qdot|| <= g ||b1|| + g (||b2|| + ||J2|| g ||b1||), g = max(1/eps, 1/(2 lambda_max)).

    Each variable-damping inverse has norm <= g (its filter s/(s^2 + lambda^2) peaks at
    1/(2 lambda) inside the singular region and is 1/s <= 1/eps outside); b1 is bounded by the
    path speed plus Kp e1, b2 by Kp e2, and the orientation row of the planar arm has norm
    sqrt(3).
    """
    duration = 10.0
    traj, _ = cases.planar_singularity("nakamura", "variable_damping", duration=duration)
    g = max(1 / cases.EPS, 1 / (2 * cases.LAMBDA_MAX))
    seg = np.linalg.norm(np.diff(cases.PLANAR_PATH, axis=0), axis=1).max()
    path_speed = np.pi / 2 * seg / (duration / 2)
    b1 = path_speed + 20.0 * traj.level_error[:, 0]
    b2 = 20.0 * traj.level_error[:, 1]
    bound = g * b1 + g * (b2 + np.sqrt(3) * g * b1)
    assert np.all(np.linalg.norm(traj.command, axis=1) <= bound + 1e-9)


def test_arm7_case_pinv_saturates_while_variable_damping_recovers():
    traj, pinv = cases.arm7_singularity("anthropomorphic7", "pinv", duration=10.0)
    _, vd = cases.arm7_singularity("anthropomorphic7", "variable_damping", duration=10.0)
    limit = traj.meta.get("velocity_limit", 5.0)
    assert np.max(np.abs(traj.command)) <= limit + 1e-9
    assert pinv["saturated_fraction"] > 10 * vd["saturated_fraction"]
    # Variable damping comes back to the start pose and posture.
    assert vd["levels"][1]["final_error"] < 1e-3
    assert vd["levels"][3]["final_error"] < 1e-2


def test_acceleration_case_robust_methods_track_the_top_level():
    _, met = cases.planar_acceleration("chiaverini", "pinv", duration=6.0, dt=0.004)
    assert met["levels"][0]["rms_error"] < 1e-2


def test_velocity_weight_makes_null_space_motion_weighted(panda):
    stack, _ = _panda_stack(panda, Q_PANDA)
    res = stack.velocity(panda, weight=panda.mass_matrix)
    assert res.levels[0].residual_norm < 1e-10
    with pytest.raises(TaskprioError, match="weight must be positive definite"):
        stack.velocity(panda, weight=-np.eye(panda.nv))


def test_policy_per_level(panda):
    stack, _ = _panda_stack(panda, Q_PANDA)
    stack.inverse = ["pinv", VariableDamping(eps=0.1, lambda_max=0.1), "pinv"]
    assert np.all(np.isfinite(stack.velocity(panda).qdot))
    stack.inverse = ["pinv"]
    with pytest.raises(TaskprioError, match="inverse has 1 entries for 3 levels"):
        stack.velocity(panda)


def test_acceleration_case_nakamura_pinv_diverges_and_says_when():
    traj, met = cases.planar_acceleration("nakamura", "pinv", duration=20.0, dt=0.004)
    assert traj.partial and "generalized speed exceeds" in traj.stop_reason
    assert 0.0 < met["diverged_at"] < 20.0
    assert np.all(np.isfinite(traj.q)) and np.all(np.isfinite(traj.command))


@pytest.mark.parametrize("in_band", [False, True])
def test_per_level_arrays_of_a_result_match_its_levels(panda, in_band):
    """error_norms, sigma_mins and dampings, read from the compiled tick's output, are the
    norms of the reference's errors and the reference's per-level diagnostics (some candidate
    rows of the limit level inactive, or every row active)."""
    q = Q_PANDA.copy()
    if in_band:
        q[3] = panda.position_limits[1][3] - 0.01  # joint 4 in its upper band
    _, pose = _panda_stack(panda, q)
    limits = JointLimitTask("limits", panda, band=0.1)
    rest = PostureTask("posture", panda.neutral(), kp=1.0)
    got = {}
    for backend in ("auto", "reference"):
        stack = Stack([limits, pose, rest], backend=backend)
        panda.update(q)
        got[backend] = stack.velocity(panda)
    fast, ref = got["auto"], got["reference"]
    assert type(fast).__name__ == "CompiledVelocityResult" and fast.backend == "compiled"
    assert ref.backend == "reference"
    norms = [np.sqrt(np.sum(np.square(e))) for e in ref.errors]
    np.testing.assert_allclose(fast.error_norms, norms, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(fast.sigma_mins, [d.sigma_min for d in ref.levels], rtol=1e-10)
    np.testing.assert_array_equal(fast.dampings, [d.damping for d in ref.levels])
    np.testing.assert_array_equal(ref.sigma_mins, [d.sigma_min for d in ref.levels])
    for a, b in zip(fast.errors, ref.errors):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)
    assert (fast.levels[0].residual.size >= 1) == in_band
