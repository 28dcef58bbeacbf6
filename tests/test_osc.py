"""Operational-space control and stack.torque: decoupling through the tasks, equivalence with
the weighted acceleration stack, torque limits reported, and the torque case studies."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from taskprio import models
from taskprio.control.osc import (
    OperationalSpaceController,
    TorqueStackController,
    constant_orientation_reference,
)
from taskprio.errors import TaskprioError
from taskprio.robot import Robot
from taskprio.scenarios import torque_cases
from taskprio.sim import RigidBodyPlant, simulate
from taskprio.stack import Stack
from taskprio.tasks import FrameTask, PositionTask, PostureTask
from taskprio.trajectories import FigureEight


@pytest.fixture(scope="module")
def panda() -> Robot:
    return Robot.from_example_robot_data("panda")


def _panda_stack(panda: Robot, rng: np.random.Generator) -> Stack:
    q = panda.random_configuration(rng)
    panda.update(q, rng.normal(scale=0.5, size=9))
    target = pin.SE3(pin.utils.rotate("x", 0.3), np.array([0.4, 0.1, 0.5]))
    pose = FrameTask("pose", "panda_hand_tcp", target, kp=100.0)
    pose.set_target(target, velocity=rng.normal(size=6), acceleration=rng.normal(size=6))
    fingers = PostureTask("posture", panda.neutral(), kp=10.0)
    return Stack([pose, fingers])


@pytest.mark.parametrize("seed", range(3))
def test_stack_torque_decouples_the_pose_task(panda, seed):
    """With stack.torque's tau, ABA gives the pose task exactly its acceleration target."""
    stack = _panda_stack(panda, np.random.default_rng(seed))
    q, v = np.array(panda.q), np.array(panda.v)
    res = stack.torque(panda)
    qdd = pin.aba(panda.model, panda.model.createData(), q, v, res.tau)
    pose = stack.task("pose")
    terms = pose.evaluate(panda)
    a = pose.acceleration_target(terms, v)
    np.testing.assert_allclose(terms.jacobian @ qdd, a, atol=1e-8 * max(np.linalg.norm(a), 1))
    assert res.levels[0].rank == 6 and res.levels[1].rank == 3
    np.testing.assert_allclose(res.error_norms[0], np.linalg.norm(terms.error))


@pytest.mark.parametrize("seed", range(3))
def test_stack_torque_is_inverse_dynamics_of_weighted_stack(panda, seed):
    stack = _panda_stack(panda, np.random.default_rng(10 + seed))
    M, h = panda.mass_matrix, panda.nonlinear_effects
    res = stack.torque(panda)
    acc = stack.acceleration(panda, weight=M)
    np.testing.assert_allclose(res.tau, M @ acc.qddot + h, atol=1e-9 * np.linalg.norm(res.tau))


def test_stack_torque_refuses_other_methods(panda):
    stack = _panda_stack(panda, np.random.default_rng(0))
    stack.method = "chiaverini"
    with pytest.raises(TaskprioError, match="method 'nakamura', projector 'exact'"):
        stack.torque(panda)


def test_osc_holds_still_under_gravity():
    """No reference: the controller holds the first pose; gravity is compensated."""
    arm = models.anthropomorphic7()
    q0 = np.array([0.3, 0.8, -0.4, 1.2, 0.5, -0.7, 0.2])
    ctrl = OperationalSpaceController(arm, "ee", kp=100.0)
    tr = simulate(arm, ctrl, q0, dt=0.002, duration=0.5, plant="rigid_body")
    assert np.max(np.abs(tr.q - q0)) < 1e-9
    arm.update(q0)
    np.testing.assert_allclose(tr.tau[0], arm.gravity, atol=1e-9)
    assert tr.level_names == ["frame", "posture"]


def test_osc_torque_limits_are_reported_never_silent():
    arm = models.anthropomorphic7()
    q0 = np.array([0.3, 0.8, -0.4, 1.2, 0.5, -0.7, 0.2])
    ctrl = OperationalSpaceController(arm, "ee", kp=100.0, torque_limits=5.0)
    tr = simulate(arm, ctrl, q0, dt=0.002, duration=0.1, plant="rigid_body")
    assert np.all(np.abs(tr.tau) <= 5.0 + 1e-12)
    sat = tr.extras["saturated"]
    assert sat.shape == (len(tr), 7) and sat.any()
    clipped = sat.astype(bool)
    assert np.all(np.abs(tr.extras["tau_desired"][clipped]) > 5.0)
    np.testing.assert_array_equal(tr.tau[~clipped], tr.extras["tau_desired"][~clipped])
    assert ctrl.saturated_ticks == int(np.count_nonzero(sat.any(axis=1)))
    with pytest.raises(TaskprioError, match="torque_limits must be > 0"):
        OperationalSpaceController(arm, "ee", torque_limits=0.0)
    with pytest.raises(TaskprioError, match="torque_limits 'urdf' unknown"):
        OperationalSpaceController(arm, "ee", torque_limits="urdf")


def test_gravity_only_compensation_and_bad_mode():
    arm = models.anthropomorphic7()
    stack = Stack([PositionTask("p", "ee", (0.2, 0.1, 0.9), kp=10.0)])
    with pytest.raises(TaskprioError, match="compensation 'none' unknown; modes are: full"):
        TorqueStackController(arm, stack, compensation="none")  # type: ignore[arg-type]
    rng = np.random.default_rng(0)
    q, v = arm.random_configuration(rng), rng.normal(size=7)
    full = TorqueStackController(arm, stack, torque_limits=None)(0.0, q, v).command
    grav = TorqueStackController(arm, stack, torque_limits=None, compensation="gravity")(
        0.0, q, v
    ).command
    arm.update(q, v)
    np.testing.assert_allclose(full - grav, arm.nonlinear_effects - arm.gravity, atol=1e-9)


@pytest.mark.parametrize("plant", ["rigid_body", "mujoco"])
def test_panda_figure_eight_short(panda, plant):
    traj, m = torque_cases.panda_figure_eight(1.5, plant=plant, robot=panda)
    assert not traj.partial and len(traj) == 1501
    assert m["position_error_max"] < 0.01
    assert m["position_error_rms_settled"] < 5e-4
    assert m["saturated_ticks"] == 0.0


def test_osc_tracking_same_on_both_plants(panda):
    """The same OSC on Pinocchio and on MuJoCo (URDF import, its own joint damping): the
    end-effector paths agree to well below the tracking error."""
    q0 = torque_cases.PANDA_Q0
    panda.update(q0)
    fe = FigureEight(panda.frame_position("panda_hand_tcp"), 0.1, 2.0)
    ref = constant_orientation_reference(fe, panda.frame_rotation("panda_hand_tcp"))
    from taskprio.sim.mujoco_plant import MujocoPlant

    paths = []
    for plant in (RigidBodyPlant(panda), MujocoPlant(panda)):
        ctrl = OperationalSpaceController(panda, "panda_hand_tcp", ref, kp=400.0)
        tr = simulate(panda, ctrl, q0, dt=0.001, duration=0.5, plant=plant)
        paths.append(tr.extras["frame_position"])
    assert np.max(np.linalg.norm(paths[0] - paths[1], axis=1)) < 1e-4


def test_nakamura_path_derivatives():
    """Velocity and acceleration match finite differences (the cosine law's acceleration
    jumps at the segment ends, 0, 10 and 20 s, so no acceleration check there)."""
    path = torque_cases.NakamuraPath()
    np.testing.assert_allclose(path(0.0)[0][:2], [0.0, 0.75], atol=1e-12)
    np.testing.assert_allclose(path(10.0)[0][:2], [1.0, 0.75], atol=1e-12)
    np.testing.assert_allclose(path(20.0)[0][:2], [0.5, -0.15], atol=1e-12)
    h = 1e-5
    for t in (3.0, 9.95, 10.0, 10.07, 15.0):
        _, v0, a0 = path(t)
        pm, vm, _ = path(t - h)
        pp, vp, _ = path(t + h)
        np.testing.assert_allclose((pp - pm) / (2 * h), v0, atol=1e-6)
        if t != 10.0:
            np.testing.assert_allclose((vp - vm) / (2 * h), a0, atol=1e-5)


def test_nakamura_start_is_the_papers():
    robot = models.planar(torque_cases.NAKAMURA_LENGTHS, torque_cases.NAKAMURA_MASSES)
    robot.update(torque_cases.NAKAMURA_Q0)
    np.testing.assert_allclose(robot.frame_position("ee")[:2], [0.0, 0.75], atol=1e-3)
    assert float(np.sum(torque_cases.NAKAMURA_Q0)) == pytest.approx(math.pi / 2, abs=1e-4)


def test_nakamura_laws_short_run_agree_before_the_singularity():
    """Far from the singular region every law tracks level 1 and level 2 closely."""
    metrics = {
        law: torque_cases.nakamura_torque(1.0, law=law, dt=0.005)[1] for law in torque_cases.LAWS
    }
    for m in metrics.values():
        assert m["completed"] == 1.0
        assert m["top_error_max"] < 1e-3
        assert m["second_error_max"] < 0.05
    with pytest.raises(TaskprioError, match="law 'sr' unknown; laws are: nakamura"):
        torque_cases.nakamura_torque(1.0, law="sr")


@pytest.mark.slow
def test_nakamura_comparison_through_the_singularity():
    """Nakamura-style (and exact dynamically consistent) torques blow up at the algorithmic
    singularity; the singularity-robust laws stay bounded and keep level 1."""
    _, m = torque_cases.nakamura_comparison(11.0, dt=0.005)
    assert m["nakamura"]["completed"] == 0.0 and m["nakamura"]["torque_peak"] > 1e5
    for law in ("singularity_robust", "dynamically_consistent_damped"):
        assert m[law]["completed"] == 1.0
        assert m[law]["torque_peak"] < 2000.0
        assert m[law]["top_error_max"] < 5e-3
