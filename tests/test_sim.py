"""simulate and the plants: energy conservation and convergence order, MuJoCo against
Pinocchio, joint mapping checks, divergence and interruption, commands of every kind."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from taskprio import models
from taskprio.errors import SimulationDiverged, TaskprioError
from taskprio.robot import Robot
from taskprio.sim import (
    CommandKind,
    ControlOutput,
    KinematicPlant,
    RigidBodyPlant,
    Trajectory,
    simulate,
)
from taskprio.sim.mujoco_plant import MujocoPlant, mjcf_from_model


class Constant:
    """A tiny controller: a constant command of one kind, one dummy level."""

    def __init__(self, kind: Any, command: Any, *, stop_at: float | None = None) -> None:
        self.level_names = ["dummy"]
        self.command_kind: CommandKind = kind
        self.command = np.asarray(command, dtype=float)
        self.stop_at = stop_at
        self.calls = 0

    def __call__(self, t, q, v):
        self.calls += 1
        if self.stop_at is not None and t >= self.stop_at:
            raise KeyboardInterrupt
        return ControlOutput(
            self.command.copy(),
            np.array([float(np.linalg.norm(v))]),
            np.array([1.0]),
            np.array([0.0]),
            {"speed": np.array([v[0]])},
        )


def _passive(robot, plant, q0, v0, dt, duration):
    return simulate(
        robot, Constant("torque", np.zeros(robot.nv)), q0, v0, dt=dt, duration=duration, plant=plant
    )


def _energy(robot, traj):
    data = robot.model.createData()
    return np.array(
        [
            pin.computeKineticEnergy(robot.model, data, q, v)
            + pin.computePotentialEnergy(robot.model, data, q)
            for q, v in zip(traj.q, traj.v)
        ]
    )


Q0_ARM = np.array([0.3, 0.8, -0.4, 1.2, 0.5, -0.7, 0.2])
V0_ARM = np.array([0.5, -0.3, 0.8, 0.2, -0.6, 0.4, 1.0])


def test_rk4_conserves_energy_with_fourth_order(arm):
    """Zero torque, no damping, the 7-DoF arm falling and whipping its wrist (up to ~56
    rad/s): bounded energy drift, and energy drift and state error of order 4 in dt."""
    duration, v0 = 0.5, 0.3 * V0_ARM
    ref = _passive(arm, RigidBodyPlant(arm), Q0_ARM, v0, 0.000125, duration)
    drift, err = {}, {}
    for dt in (0.004, 0.002, 0.001):
        tr = _passive(arm, RigidBodyPlant(arm), Q0_ARM, v0, dt, duration)
        e = _energy(arm, tr)
        drift[dt] = float(np.max(np.abs(e - e[0])))
        err[dt] = float(np.linalg.norm(tr.q[-1] - ref.q[-1]))
    e0 = abs(_energy(arm, ref)[0])
    assert drift[0.001] < 1e-6 * e0
    for coarse, fine in ((0.004, 0.002), (0.002, 0.001)):
        assert 3.6 < math.log2(drift[coarse] / drift[fine]) < 4.4, drift
        assert 3.6 < math.log2(err[coarse] / err[fine]) < 4.4, err


def test_semi_implicit_euler_is_first_order_with_bounded_energy():
    """The planar 3-link arm swinging about its hanging equilibrium: first order in dt, the
    energy error oscillates without growing (symplectic)."""
    robot = models.planar([0.5, 0.43, 0.35], [30.0, 25.0, 20.0])
    q0, v0 = np.array([-np.pi / 2 + 0.3, 0.2, -0.2]), np.zeros(3)
    ref = _passive(robot, RigidBodyPlant(robot), q0, v0, 0.000125, 1.0)
    err = {}
    for dt in (0.004, 0.002, 0.001):
        tr = _passive(robot, RigidBodyPlant(robot, integrator="euler"), q0, v0, dt, 1.0)
        err[dt] = float(np.linalg.norm(tr.q[-1] - ref.q[-1]))
        e = _energy(robot, tr)
        assert np.max(np.abs(e - e[0])) < 300 * dt  # O(dt) oscillation, [J]
        assert abs(e[-1] - e[0]) < 0.1 * np.max(np.abs(e - e[0])) + 1e-12 or dt > 0.001
    for coarse, fine in ((0.004, 0.002), (0.002, 0.001)):
        assert 0.85 < math.log2(err[coarse] / err[fine]) < 1.2, err
    rk4 = _passive(robot, RigidBodyPlant(robot), q0, v0, 0.001, 1.0)
    e = _energy(robot, rk4)
    assert np.max(np.abs(e - e[0])) < 1e-9


def test_plant_energy_matches_pinocchio(arm):
    plant = RigidBodyPlant(arm)
    plant.reset(Q0_ARM, V0_ARM)
    data = arm.model.createData()
    expect = pin.computeKineticEnergy(arm.model, data, Q0_ARM, V0_ARM) + pin.computePotentialEnergy(
        arm.model, data, Q0_ARM
    )
    assert plant.energy() == pytest.approx(expect)
    # Viscous damping dissipates.
    tr = _passive(arm, RigidBodyPlant(arm, damping=0.02), Q0_ARM, 0.3 * V0_ARM, 0.001, 0.3)
    e = _energy(arm, tr)
    assert np.all(np.diff(e) < 1e-9)


@pytest.mark.parametrize("name", ["arm", "panda"])
def test_mujoco_agrees_with_rigid_body_on_passive_motion(name, request):
    """Fixed-base arm, damping/armature/friction zeroed, no limits: the two engines agree."""
    robot = request.getfixturevalue(name)
    rng = np.random.default_rng(1)
    q0 = robot.random_configuration(rng)
    v0 = rng.normal(scale=0.3, size=robot.nv)
    mj = MujocoPlant(
        robot, damping=0.0, armature=0.0, frictionloss=0.0, joint_limits=False, timestep=0.002
    )
    a = _passive(robot, mj, q0, v0, 0.002, 0.3)
    b = _passive(robot, RigidBodyPlant(robot), q0, v0, 0.002, 0.3)
    assert np.max(np.abs(a.q - b.q)) < 1e-8
    assert np.max(np.abs(a.v - b.v)) < 1e-7
    assert a.meta["plant"] == "mujoco" and b.meta["plant"] == "rigid_body"


def test_mujoco_floating_base_conventions():
    """A free-flying snake: quaternion order, world vs body velocity, mapped both ways."""
    robot = models.snake(3, floating_base=True)
    rng = np.random.default_rng(2)
    q0 = robot.random_configuration(rng)
    v0 = rng.normal(scale=0.5, size=robot.nv)
    mj = MujocoPlant(robot, joint_limits=False, timestep=0.002)
    mj.reset(q0, v0)
    q, v = mj.state
    np.testing.assert_allclose(q, q0, atol=1e-12)
    np.testing.assert_allclose(v, v0, atol=1e-12)
    # MuJoCo's own layout: [p; w x y z] and the world-frame linear velocity.
    np.testing.assert_allclose(mj.mj_data.qpos[3:7], [q0[6], *q0[3:6]], atol=1e-12)
    R = pin.Quaternion(q0[6], q0[3], q0[4], q0[5]).normalized().toRotationMatrix()
    np.testing.assert_allclose(mj.mj_data.qvel[:3], R @ v0[:3], atol=1e-12)
    # A base force is held constant in the base frame by the rigid-body plant and in the
    # world frame over each MuJoCo step: the two ZOH differ by O(dt), and the runs converge
    # to each other at first order (a wrong mapping would leave an O(1) gap).
    tau = 0.3 * rng.normal(size=robot.nv)
    gap = {}
    for dt in (0.002, 0.001):
        mj = MujocoPlant(robot, joint_limits=False, timestep=dt)
        a = simulate(robot, Constant("torque", tau), q0, v0, dt=dt, duration=0.2, plant=mj)
        b = simulate(
            robot, Constant("torque", tau), q0, v0, dt=dt, duration=0.2, plant=RigidBodyPlant(robot)
        )
        gap[dt] = float(np.max(np.abs(a.q - b.q)))
    assert gap[0.001] < 5e-4
    assert 1.8 < gap[0.002] / gap[0.001] < 2.2, gap


def test_mujoco_mapping_is_by_name_and_checked(arm):
    xml = mjcf_from_model(arm.model)
    # Another joint order in MuJoCo is fine: a copy whose bodies are declared in another
    # order is not possible in a chain, so permute via names instead: rename -> error.
    with pytest.raises(TaskprioError, match="joint 'joint3' not in the MuJoCo model"):
        MujocoPlant(arm, xml=xml.replace('name="joint3" type', 'name="j3" type'))
    heavier = xml.replace('mass="3"', 'mass="3.5"', 1)
    assert heavier != xml
    with pytest.raises(TaskprioError, match="mass matrices differ"):
        MujocoPlant(arm, xml=heavier)
    flipped = xml.replace(
        'name="joint2" type="hinge" axis="0 1 0"', 'name="joint2" type="hinge" axis="0 -1 0"'
    )
    with pytest.raises(TaskprioError, match="joint 'joint2' has axis"):
        MujocoPlant(arm, xml=flipped)
    slide = xml.replace('name="joint5" type="hinge"', 'name="joint5" type="slide"')
    with pytest.raises(TaskprioError, match="does not match MuJoCo type"):
        MujocoPlant(arm, xml=slide)


def test_mujoco_joint_order_differs_from_pinocchio():
    """Two branches declared in the other order in MuJoCo: the map still lines them up."""
    xml = """<mujoco><option gravity="0 0 -9.81"/><worldbody>
      <body name="b" pos="0 0.3 0"><joint name="jb" type="hinge" axis="1 0 0"/>
        <inertial pos="0 0.1 0" mass="2" diaginertia="0.02 0.01 0.02"/></body>
      <body name="a" pos="0.3 0 0"><joint name="ja" type="hinge" axis="0 1 0"/>
        <inertial pos="0.1 0 0" mass="1" diaginertia="0.01 0.02 0.02"/></body>
    </worldbody></mujoco>"""
    model = pin.Model()
    for name, pos, axis, mass, com, diag in (
        ("ja", [0.3, 0, 0], pin.JointModelRY(), 1.0, [0.1, 0, 0], [0.01, 0.02, 0.02]),
        ("jb", [0, 0.3, 0], pin.JointModelRX(), 2.0, [0, 0.1, 0], [0.02, 0.01, 0.02]),
    ):
        j = model.addJoint(0, axis, pin.SE3(np.eye(3), np.array(pos, float)), name)
        model.appendBodyToJoint(
            j, pin.Inertia(mass, np.array(com, float), np.diag(diag)), pin.SE3.Identity()
        )
    model.gravity = pin.Motion(np.array([0, 0, -9.81]), np.zeros(3))
    robot = Robot(model, name="branches")
    mj = MujocoPlant(robot, xml=xml)
    assert mujoco.mj_id2name(mj.mj_model, mujoco.mjtObj.mjOBJ_JOINT, 0) == "jb"
    q0, v0 = np.array([0.4, -0.2]), np.array([0.3, 0.1])
    a = _passive(robot, mj, q0, v0, 0.002, 0.2)
    b = _passive(robot, RigidBodyPlant(robot), q0, v0, 0.002, 0.2)
    assert np.max(np.abs(a.q - b.q)) < 1e-8


def test_kinematic_plant_integrates_on_the_manifold():
    robot = models.snake(2, floating_base=True)
    q0 = robot.neutral()
    qdot = np.array([0.1, 0.0, 0.0, 0.0, 0.0, 1.0, 0.2, -0.1])
    tr = simulate(robot, Constant("velocity", qdot), q0, dt=0.01, duration=0.5, plant="kinematic")
    assert len(tr) == 51 and tr.t[-1] == pytest.approx(0.5)
    np.testing.assert_allclose(tr.q[-1], pin.integrate(robot.model, q0, 0.5 * qdot), atol=1e-12)
    assert np.linalg.norm(tr.q[-1][3:7]) == pytest.approx(1.0)
    np.testing.assert_array_equal(tr.tau, 0.0)


def test_acceleration_command_on_both_plant_kinds(arm):
    """An acceleration command: double integrator on a kinematic plant, computed torque
    tau = M qddot + h (RNEA of the controller's model) on a dynamic one."""
    a = np.linspace(-1.0, 1.0, 7)
    kin = simulate(
        arm,
        Constant("acceleration", a),
        Q0_ARM,
        dt=0.001,
        duration=0.2,
        plant=KinematicPlant(arm, input_kind="acceleration"),
    )
    np.testing.assert_allclose(kin.v[-1], 0.2 * a, atol=1e-12)
    dyn = simulate(
        arm, Constant("acceleration", a), Q0_ARM, dt=0.001, duration=0.2, plant="rigid_body"
    )
    np.testing.assert_allclose(dyn.v[-1], 0.2 * a, atol=2e-3)
    data = arm.model.createData()
    np.testing.assert_allclose(dyn.tau[5], pin.rnea(arm.model, data, dyn.q[5], dyn.v[5], a))


def test_energy_blow_up_raises_with_partial_trajectory(arm):
    ctrl = Constant("torque", np.full(7, 1e4))
    with pytest.raises(SimulationDiverged) as info:
        simulate(arm, ctrl, Q0_ARM, dt=0.001, duration=2.0, max_energy_change=1e3)
    err = info.value
    assert 0.0 < err.time < 2.0 and "energy changed" in err.reason
    assert "simulation diverged at t = " in str(err)
    traj = err.trajectory
    assert isinstance(traj, Trajectory) and traj.partial
    assert traj.stop_reason.startswith("diverged: energy changed")
    assert 0 < len(traj) <= ctrl.calls and traj.t[-1] < err.time


def test_non_finite_command_raises(arm):
    with pytest.raises(SimulationDiverged, match="non-finite command") as info:
        simulate(arm, Constant("torque", np.full(7, np.nan)), Q0_ARM, dt=0.01, duration=1.0)
    assert info.value.time == 0.0 and len(info.value.trajectory) == 1


def test_keyboard_interrupt_returns_partial_trajectory(arm):
    ticks = []
    tr = simulate(
        arm,
        Constant("torque", np.zeros(7), stop_at=0.05),
        Q0_ARM,
        dt=0.01,
        duration=1.0,
        progress=lambda t, total: ticks.append((t, total)),
    )
    assert tr.partial and tr.stop_reason == "interrupted"
    assert len(tr) == 5 and tr.t[-1] == pytest.approx(0.04)
    assert [round(t, 9) for t, _ in ticks] == [0.01, 0.02, 0.03, 0.04, 0.05]
    assert all(total == pytest.approx(1.0) for _, total in ticks)


class _InterruptOnRead:
    """An array-like whose conversion raises KeyboardInterrupt (a Ctrl-C while recording)."""

    def __array__(self, dtype=None, copy=None):
        raise KeyboardInterrupt


@pytest.mark.parametrize("where", ["level_error", "extras"])
def test_interrupt_while_recording_a_tick_keeps_complete_ticks(arm, where):
    """A Ctrl-C between two appends of one tick's record drops that tick from every field."""
    inner = Constant("torque", np.zeros(7))

    def ctrl(t, q, v):
        out = inner(t, q, v)
        if inner.calls < 4:
            return out
        if where == "extras":
            return dataclasses.replace(out, extras={"speed": _InterruptOnRead()})
        return dataclasses.replace(out, level_error=_InterruptOnRead())

    ctrl.level_names = inner.level_names  # type: ignore[attr-defined]
    ctrl.command_kind = inner.command_kind  # type: ignore[attr-defined]
    tr = simulate(arm, ctrl, Q0_ARM, dt=0.01, duration=1.0)
    assert tr.partial and tr.stop_reason == "interrupted" and len(tr) == 3
    assert tr.damping.shape == (3, 1) and tr.extras["speed"].shape == (3, 1)


def test_trajectory_round_trip(arm, tmp_path):
    tr = simulate(arm, Constant("torque", np.zeros(7)), Q0_ARM, V0_ARM, dt=0.01, duration=0.1)
    assert tr.extras["speed"].shape == (11, 1)
    back = Trajectory.load(tr.save(tmp_path / "run.npz"))
    np.testing.assert_array_equal(back.q, tr.q)
    np.testing.assert_array_equal(back.extras["speed"], tr.extras["speed"])
    assert back.meta["robot"] == "anthropomorphic7" and back.level_names == ["dummy"]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"dt": 0.0}, "dt must be finite and > 0"),
        ({"duration": -1.0}, "duration must be finite and > 0"),
        ({"plant": "ode"}, "plant 'ode' unknown; plants are: kinematic, rigid_body, mujoco"),
        ({"controller": Constant("velocity", np.zeros(7))}, "a velocity command cannot drive"),
        ({"controller": Constant("torque", np.zeros(6))}, r"command must have shape \(7,\)"),
        ({"q0": np.zeros(6)}, "q0 must have length 7"),
    ],
)
def test_bad_arguments(arm, kwargs, match):
    args = {
        "controller": Constant("torque", np.zeros(7)),
        "q0": Q0_ARM,
        "dt": 0.01,
        "duration": 0.05,
    }
    args.update(kwargs)
    with pytest.raises(TaskprioError, match=match):
        simulate(arm, args.pop("controller"), args.pop("q0"), **args)


def test_plant_options_are_validated(arm):
    with pytest.raises(TaskprioError, match="integrator 'rk45' unknown; integrators are: rk4"):
        RigidBodyPlant(arm, integrator="rk45")  # type: ignore[arg-type]
    with pytest.raises(TaskprioError, match="damping must be finite and >= 0"):
        RigidBodyPlant(arm, damping=-1.0)
    with pytest.raises(TaskprioError, match="input_kind 'torque' unknown"):
        KinematicPlant(arm, input_kind="torque")
    with pytest.raises(TaskprioError, match="integrator 'rk45' unknown"):
        MujocoPlant(arm, integrator="rk45")


@pytest.mark.parametrize("seed", range(3))
def test_clik_outputs_are_the_stack_result_per_level(seed):
    """CLIK's level errors, sigma_min and damping are, per level, the norm of the stack's task
    errors and its diagnostics (compiled tick), checked against the reference backend with
    the norm taken independently (the root of the sum of squares); the command is qdot."""
    from taskprio.control import CLIK
    from taskprio.inverses import Damped
    from taskprio.stack import Stack
    from taskprio.tasks import FrameTask, JointLimitTask, PositionTask, PostureTask

    robot = models.anthropomorphic7()
    rng = np.random.default_rng(seed)
    q = robot.random_configuration(rng)
    robot.update(robot.random_configuration(rng))

    def levels() -> list[Any]:
        return [
            JointLimitTask("limits", robot, band=0.3),
            FrameTask("pose", "ee", robot.frame_transform("ee")),
            PositionTask("elbow", "elbow", robot.frame_position("elbow") + 0.05),
            PostureTask("posture", robot.neutral()),
        ]

    ctrl = CLIK(robot, Stack(levels(), inverse=Damped(damping=0.01)))
    ref_stack = Stack(levels(), inverse=Damped(damping=0.01), backend="reference")
    out = ctrl(0.0, q, np.zeros(robot.nv))
    assert ctrl.stack.velocity(robot).backend == "compiled"  # what CLIK's tick ran
    robot.update(q)
    ref = ref_stack.velocity(robot)
    assert ref.backend == "reference"
    np.testing.assert_allclose(out.command, ref.qdot, rtol=1e-10, atol=1e-12)
    norms = [math.sqrt(sum(float(x) ** 2 for x in e)) for e in ref.errors]
    np.testing.assert_allclose(out.level_error, norms, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(out.sigma_min, [d.sigma_min for d in ref.levels], rtol=1e-9)
    np.testing.assert_allclose(out.damping, [d.damping for d in ref.levels], rtol=1e-9)


def _limited_stack(robot, bound: bool):
    """Joint 4 of the Panda driven 0.3 rad past its upper limit (level 2), posture below;
    with ``bound`` the joint position limits are a bound level on top."""
    from taskprio.stack import Stack
    from taskprio.tasks import JointPositionLimits, JointTask, PostureTask

    hi = robot.position_limits[1][robot.joint_q_index("panda_joint4")]
    push = JointTask("push", "panda_joint4", hi + 0.3, kp=20.0, kd=9.0)
    rest = PostureTask("posture", robot.neutral(), kp=1.0, kd=2.0)
    levels: list[Any] = [push, rest]
    if bound:
        levels.insert(0, JointPositionLimits(robot, gain=0.5))
    return Stack(levels)


def _limit_excess(robot, traj) -> float:
    """Largest excursion of the recorded configurations past the model's position limits."""
    lo, hi = robot.position_limits
    fin = np.isfinite(lo) & np.isfinite(hi)
    q = traj.q[:, fin]
    return float(max(np.max(q - hi[fin]), np.max(lo[fin] - q)))


@pytest.mark.parametrize("kind", ["clik", "torque"])
def test_controllers_hold_bound_joint_limits_in_closed_loop(kind):
    """CLIK (kinematic plant) and the torque controller (rigid-body plant, semi-implicit
    Euler) with JointPositionLimits on top pass the control period to the stack: the
    recorded joints stay inside the model's limits while the same stack without the limit
    level drives joint 4 past its upper limit."""
    from taskprio.control import CLIK, TorqueStackController

    robot = Robot.from_example_robot_data("panda")
    q0 = robot.neutral()
    q0[:7] = [0.0, -0.3, 0.0, -0.4, 0.0, 1.5, 0.7]
    dt = 0.01

    def run(bound: bool):
        stack = _limited_stack(robot, bound)
        if kind == "clik":
            ctrl: Any = CLIK(robot, stack, dt=dt)
            plant: Any = KinematicPlant(robot)
        else:
            ctrl = TorqueStackController(robot, stack, torque_limits=None, dt=dt)
            plant = RigidBodyPlant(robot, integrator="euler")
        return simulate(robot, ctrl, q0, dt=dt, duration=1.5, plant=plant)

    free, held = run(False), run(True)
    assert _limit_excess(robot, free) > 0.05  # the task alone leaves the limits
    assert _limit_excess(robot, held) <= 1e-9
    j4 = robot.joint_q_index("panda_joint4")
    hi = robot.position_limits[1][j4]
    assert held.q[-1, j4] > hi - 0.05  # pressed against the limit, not stopped far from it


def test_controllers_refuse_a_bound_stack_without_a_period():
    from taskprio.control import CLIK, AccelerationController, TorqueStackController

    robot = Robot.from_example_robot_data("panda")
    for make in (
        lambda s: CLIK(robot, s),
        lambda s: AccelerationController(robot, s),
        lambda s: TorqueStackController(robot, s),
    ):
        with pytest.raises(TaskprioError, match="pass the control period dt"):
            make(_limited_stack(robot, True))
        with pytest.raises(TaskprioError, match="dt must be finite and > 0"):
            CLIK(robot, _limited_stack(robot, True), dt=-1.0)
        make(_limited_stack(robot, False))  # no bound task: no period needed
