"""Kinematic-level stacks for the underwater robots and joint limits in the dynamic ones."""

from __future__ import annotations

import numpy as np
import pytest

from taskprio import TaskprioError
from taskprio import underwater as uw
from taskprio.control import CLIK
from taskprio.sim.plants import KinematicPlant
from taskprio.stack import Stack
from taskprio.tasks import JointLimitTask, JointTask, PositionTask
from taskprio.underwater import scenarios
from taskprio.underwater.allocation import ThrustAllocator
from taskprio.underwater.control import UnderwaterTaskController, VelocityTrackingController
from taskprio.underwater.tasks import AttitudeTask, DepthTask

#: Narrowed upper limit of the VMS's joint 2 [rad] (it starts at 0.6 rad) and the target
#: beyond it that a lower-priority joint task asks for.
LIMIT, BEYOND, BAND = 0.8, 1.4, 0.1


def test_kinematic_vms_holds_the_end_effector_on_both_plants_and_the_model_matters():
    _, ideal = scenarios.vms_inspection_kinematic(duration=4.0, plant="kinematic")
    _, tracked = scenarios.vms_inspection_kinematic(duration=4.0)
    _, dry = scenarios.vms_inspection_kinematic(duration=4.0, controller_hydrodynamics=False)
    assert ideal["ee_position_error_m"] < 1e-3 and ideal["roll_pitch_max_rad"] < 1e-6
    # the velocity loop on the exact model tracks CLIK's command in the 0.3 m/s current
    assert tracked["ee_position_error_m"] < 2e-3 and tracked["roll_pitch_max_rad"] < 1e-2
    assert tracked["completed"] == 1.0 and tracked["saturation_time_s"] == 0.0
    assert dry["ee_position_error_m"] > 5.0 * tracked["ee_position_error_m"]


def _narrowed_vms() -> uw.UnderwaterModel:
    model = uw.bluerov2_manipulator()
    iq = model.robot.joint_q_index("joint2")
    model.robot.model.upperPositionLimit[iq] = LIMIT
    return model


def _limit_stack(model: uw.UnderwaterModel, *, dynamic: bool) -> list:
    levels = [
        [JointLimitTask("limits", model.robot, band=BAND)],
        [AttitudeTask("level", "base", kp=4.0), DepthTask("depth", "base", 5.0, kp=1.0)],
        [JointTask("push", "joint2", BEYOND, kp=4.0 if dynamic else 2.0)],
    ]
    return levels


def test_clik_stack_keeps_a_joint_inside_its_limit_band():
    model = _narrowed_vms()
    robot = model.robot
    clik = CLIK(robot, Stack(_limit_stack(model, dynamic=False)))
    plant = KinematicPlant(robot)
    q = robot.neutral()
    q[2], q[7:] = 5.0, (0.0, 0.6, -1.2, 0.0)
    plant.reset(q, np.zeros(model.nv))
    iq = robot.joint_q_index("joint2")
    peak = 0.0
    for k in range(300):
        out = clik(0.01 * k, q, np.zeros(model.nv))
        q, _ = plant.step(out.command, 0.01)
        peak = max(peak, q[iq])
    # entering the band at up to ~1.4 rad/s, one 10 ms step overshoots its edge by < 15 mrad
    assert peak <= LIMIT - BAND + 0.015
    assert q[iq] == pytest.approx(LIMIT - BAND, abs=1e-3)  # and held pressed at the edge


def test_dynamic_underwater_stack_keeps_a_joint_inside_its_limit():
    model = _narrowed_vms()
    alloc = ThrustAllocator.for_model(model, priorities=scenarios.VEHICLE_PRIORITIES)
    controller = UnderwaterTaskController(model, _limit_stack(model, dynamic=True), allocator=alloc)
    plant = uw.UnderwaterPlant(model, actuation="thrusters", allocator=alloc)
    q0 = model.robot.neutral()
    q0[2], q0[7:] = 5.0, (0.0, 0.6, -1.2, 0.0)
    traj = scenarios.run(controller, plant, q0, np.zeros(model.nv), duration=3.0)
    joint2 = traj.q[:, model.robot.joint_q_index("joint2")]
    assert not traj.partial
    assert joint2.max() < LIMIT  # never reaches the limit itself
    assert joint2[-1] == pytest.approx(LIMIT - BAND, abs=0.02)
    # without the limit task the same stack drives the joint through the limit
    free = UnderwaterTaskController(model, _limit_stack(model, dynamic=True)[1:], allocator=alloc)
    traj = scenarios.run(free, plant, q0, np.zeros(model.nv), duration=3.0)
    assert traj.q[:, model.robot.joint_q_index("joint2")].max() > LIMIT


def test_velocity_tracking_controller_validates_its_inner_controller():
    model = uw.bluerov2_heavy()
    torque = UnderwaterTaskController(model, [[AttitudeTask("rp")]])
    with pytest.raises(TaskprioError, match="must command velocities"):
        VelocityTrackingController(model, torque)
    with pytest.raises(TaskprioError, match="plants are: underwater, mujoco, kinematic"):
        scenarios.vms_inspection_kinematic(duration=0.1, plant="rigid")


def _tidal(t: float) -> np.ndarray:
    """A cross current swinging 0.1 -> 0.3 m/s east with a 10 s period, plus a 0.05 m/s
    north component (world NED) [m/s]."""
    return np.array([0.05, 0.2 + 0.1 * np.sin(2.0 * np.pi * t / 10.0), 0.0])


def test_time_varying_current_known_to_the_controller_is_rejected():
    """The vehicle holds depth and position in a current that changes with time: with the
    current (and its acceleration, in the added-mass inertia force) in the controller's
    model the position error stays millimetric; assuming still water it does not."""
    current = uw.Current(_tidal)
    true = uw.bluerov2_heavy(current=current)
    alloc = ThrustAllocator.for_model(true, priorities=scenarios.VEHICLE_PRIORITIES)

    def levels() -> list:
        return [
            [AttitudeTask("rp", "base", kp=9.0)],
            [DepthTask("depth", "base", 2.0, kp=1.0)],
            [PositionTask("xy", "base", (0.0, 0.0, 0.0), mask=[1, 1, 0], kp=1.0)],
        ]

    q0 = true.robot.neutral()
    q0[2] = 2.0
    errors = {}
    for label, ctrl_model in (("known", true), ("still", true.with_current(None))):
        controller = UnderwaterTaskController(ctrl_model, levels(), allocator=alloc)
        plant = uw.UnderwaterPlant(true, actuation="thrusters", allocator=alloc)
        traj = scenarios.run(controller, plant, q0, np.zeros(6), duration=4.0)
        assert not traj.partial
        errors[label] = float(np.max(np.linalg.norm(traj.q[100:, :3] - q0[:3], axis=1)))
    assert errors["known"] < 2e-3
    assert errors["still"] > 10.0 * errors["known"]
