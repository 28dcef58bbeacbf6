r"""The three underwater case studies, each returning (Trajectory, metrics).

1. :func:`vms_inspection`: the BlueROV2 vehicle-manipulator holds its end effector at an
   inspection point in a 0.3 m/s cross current (towards east, the vehicle heading north),
   roll and pitch level. Levels: joint limits (set-based) > end-effector pose (6) >
   roll/pitch (2) > heading + arm posture. :func:`vms_inspection_kinematic` is the same
   case at kinematic level (CLIK and a low-level velocity loop, or the kinematic plant).
2. :func:`snake_head_hold`: the Eelume-like snake (10 links) holds its head pose while the
   last two yaw joints of its tail swing sinusoidally in the horizontal plane. Levels: head
   pose (6) > tail joints (2) > posture.
3. :func:`vehicle_dive`: the BlueROV2 Heavy dives from 0.5 m to 5 m and turns to heading
   90 deg. Levels: roll/pitch > depth > heading > horizontal position.

The vehicle cases take ``vehicle=`` another vehicle (a
:func:`~taskprio.underwater.vehicles.fossen_vehicle` hull for the dive, the same hull with
the arm of :func:`~taskprio.underwater.vehicles.mount_arm` for the vehicle-manipulator).

Each simulates ``duration`` seconds (30 s by default) headless: the true model (with the
current) in :class:`~taskprio.underwater.plant.UnderwaterPlant` with thruster saturation,
the controller :class:`~taskprio.underwater.control.UnderwaterTaskController` on the exact
model or, with ``controller_hydrodynamics=False``, on the rigid robot alone.

Model mismatch (the true system is not the controller's model):

- ``model_error=`` a :class:`~taskprio.underwater.mismatch.ModelError` (e.g.
  :data:`~taskprio.underwater.mismatch.DEFAULT_MODEL_ERROR`: +20 % added mass, -20 %
  damping, the hull's centre of buoyancy 5 cm forward) perturbs the true plant's
  parameters; the controller keeps the nominal ones.
- ``plant="mujoco"`` (vehicle dive and vehicle-manipulator) makes MuJoCo's fluid model the
  true plant (:class:`~taskprio.underwater.mujoco_plant.MujocoFluidPlant`): its ellipsoid
  drag along the velocity replaces the Fossen damping tables, it has no
  :math:`-M_A\dot v` term, buoyancy is applied at the centres of buoyancy, the current is
  MuJoCo's ``wind``.

Metrics are
plain floats: steady-state errors (the mean over the last quarter of the run), thrust
saturation time [s], controller time per tick [us] (median), energy of the last state [J].
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from taskprio.control.clik import CLIK
from taskprio.errors import TaskprioError
from taskprio.robot import Robot
from taskprio.sim.base import Plant
from taskprio.sim.plants import KinematicPlant
from taskprio.sim.trajectory import Trajectory
from taskprio.stack import Stack
from taskprio.tasks import FrameTask, JointLimitTask, JointTask, PositionTask, PostureTask
from taskprio.tasks.base import Task
from taskprio.underwater.allocation import ThrustAllocator
from taskprio.underwater.control import (
    DEFAULT_VELOCITY_GAIN,
    UnderwaterTaskController,
    VelocityTrackingController,
)
from taskprio.underwater.current import Current
from taskprio.underwater.mismatch import ModelError, perturbed
from taskprio.underwater.model import UnderwaterModel
from taskprio.underwater.mujoco_plant import MujocoFluidPlant
from taskprio.underwater.plant import UnderwaterPlant
from taskprio.underwater.tasks import AttitudeTask, DepthTask, HeadingTask, euler_zyx
from taskprio.underwater.vehicles import bluerov2_heavy, bluerov2_manipulator, eelume_snake

__all__ = [
    "PLANTS",
    "VehicleBuilder",
    "run",
    "snake_head_hold",
    "vehicle_dive",
    "vms_inspection",
    "vms_inspection_kinematic",
]

Array = NDArray[np.float64]
#: A plant of the case studies.
AnyPlant = UnderwaterPlant | MujocoFluidPlant
#: The true plants a case study can run on.
PLANTS = ("underwater", "mujoco")
#: MuJoCo time step of the fluid plant [s] (RK4; 5 steps per control period).
MUJOCO_STEP = 0.002

#: Control period of the case studies [s] (100 Hz) and the plant's RK4 step [s].
CONTROL_DT, PLANT_STEP = 0.01, 0.005
#: Allocation priorities of the wrench components [X Y Z K M N]: roll and pitch moments
#: first (a vehicle that rolls loses every other task), then heave and yaw, then surge/sway.
VEHICLE_PRIORITIES = ((3, 4), (2, 5), (0, 1))


def run(
    controller: Any,
    plant: Plant,
    q0: Array,
    v0: Array,
    *,
    duration: float,
    dt: float = CONTROL_DT,
    record: dict[str, Any] | None = None,
    meta: dict[str, Any] | None = None,
) -> Trajectory:
    """Closed loop: controller against plant for ``duration`` [s] at period dt [s].

    ``controller`` is any :class:`taskprio.sim.base.Controller` with a ``robot`` and
    ``level_names`` (:class:`~taskprio.underwater.control.UnderwaterTaskController`,
    :class:`~taskprio.underwater.control.VelocityTrackingController`, ``CLIK``).

    ``record`` maps extras names to functions ``(robot) -> array`` evaluated on the
    controller's robot after its update (end-effector position, ...). A controller or plant
    failure (divergence) ends the run early: the trajectory is then ``partial`` with the
    ``stop_reason``.
    """
    plant.reset(q0, v0)
    q, v = np.array(q0, dtype=float), np.array(v0, dtype=float)
    nv = v.size

    def applied() -> Array:
        # a kinematic plant applies no force and has no thrusters
        return np.array(getattr(plant, "last_tau", np.zeros(nv)), dtype=float)

    def thrust() -> Array:
        return np.array(getattr(plant, "last_thrust", np.zeros(0)), dtype=float)

    n = max(1, round(duration / dt))
    rows: dict[str, list[Array]] = {k: [] for k in ("t", "q", "v", "command", "tau", "us")}
    lev: dict[str, list[Array]] = {"e": [], "s": [], "d": []}
    extras: dict[str, list[Array]] = {}
    stop_reason = ""
    try:
        stop_reason = _loop(
            controller, plant, q, v, n, dt, record, rows, lev, extras, applied, thrust
        )
    except KeyboardInterrupt:
        # Ctrl-C between two appends of one tick: keep the complete ticks only.
        stop_reason = "interrupted"
        done = min(len(rows["tau"]), len(rows["t"]))
        for group in (rows, lev):
            for key in group:
                del group[key][done:]
        for key in extras:
            del extras[key][done:]
        if len(extras.get("plant_thrust", [])) < done:
            extras.setdefault("plant_thrust", []).append(thrust())
    if not stop_reason:
        extras.setdefault("plant_thrust", []).append(thrust())
    return _trajectory(controller, rows, lev, extras, stop_reason, meta)


def _loop(
    controller: Any,
    plant: Any,
    q: Array,
    v: Array,
    n: int,
    dt: float,
    record: dict[str, Any] | None,
    rows: dict[str, list[Array]],
    lev: dict[str, list[Array]],
    extras: dict[str, list[Array]],
    applied: Any,
    thrust: Any,
) -> str:
    """The ticks of :func:`run`, appended to ``rows``, ``lev`` and ``extras``.

    Returns the stop reason ("" for a complete run).
    """
    stop_reason = ""
    for k in range(n + 1):
        t = k * dt
        start = time.perf_counter()
        try:
            out = controller(t, q, v)
        except TaskprioError as e:
            stop_reason = f"controller failed at t = {t:.3f} s: {e}"
            break
        elapsed = (time.perf_counter() - start) * 1e6
        rows["t"].append(np.array(t))
        rows["q"].append(q)
        rows["v"].append(v)
        rows["command"].append(out.command)
        rows["us"].append(np.array(elapsed))
        lev["e"].append(out.level_error)
        lev["s"].append(out.sigma_min)
        lev["d"].append(out.damping)
        for key, val in out.extras.items():
            extras.setdefault(key, []).append(np.asarray(val, dtype=float))
        for key, fn in (record or {}).items():
            extras.setdefault(key, []).append(np.asarray(fn(controller.robot), dtype=float))
        if k == n:
            rows["tau"].append(applied())
            break
        try:
            q, v = plant.step(out.command, dt)
        except TaskprioError as e:
            rows["tau"].append(applied())
            extras.setdefault("plant_thrust", []).append(thrust())
            stop_reason = f"plant failed at t = {t:.3f} s: {e}"
            break
        rows["tau"].append(applied())
        extras.setdefault("plant_thrust", []).append(thrust())
    return stop_reason


def _trajectory(
    controller: Any,
    rows: dict[str, list[Array]],
    lev: dict[str, list[Array]],
    extras: dict[str, list[Array]],
    stop_reason: str,
    meta: dict[str, Any] | None,
) -> Trajectory:
    """The recorded ticks of :func:`run` as a trajectory (partial when ``stop_reason``)."""
    return Trajectory(
        t=np.array(rows["t"]),
        q=np.array(rows["q"]),
        v=np.array(rows["v"]),
        command=np.array(rows["command"]),
        tau=np.array(rows["tau"]),
        level_error=np.array(lev["e"]),
        sigma_min=np.array(lev["s"]),
        damping=np.array(lev["d"]),
        controller_us=np.array(rows["us"]),
        level_names=list(controller.level_names),
        extras={k: np.array(v) for k, v in extras.items()},
        meta=meta or {},
        partial=bool(stop_reason),
        stop_reason=stop_reason,
    )


def _tail_mean(x: Array, fraction: float = 0.25) -> float:
    k = max(1, int(len(x) * fraction))
    return float(np.mean(x[-k:]))


def _common_metrics(traj: Trajectory, plant: Plant) -> dict[str, float]:
    sat = traj.extras.get("saturated")
    return {
        "saturation_time_s": float(np.sum(sat) * traj.dt) if sat is not None else 0.0,
        "controller_us_median": float(np.median(traj.controller_us)),
        "final_energy_J": float(plant.energy()),
        "duration_s": float(traj.t[-1]),
        "completed": float(not traj.partial),
    }


def _controller_model(model: UnderwaterModel, hydrodynamics: bool) -> UnderwaterModel:
    return model if hydrodynamics else model.without_hydrodynamics()


def _plant(
    nominal: UnderwaterModel,
    allocator: ThrustAllocator,
    plant: str,
    model_error: ModelError | None,
) -> AnyPlant:
    """The true plant: taskprio's (parameters perturbed by ``model_error``) or MuJoCo's."""
    if plant == "underwater":
        return UnderwaterPlant(
            perturbed(nominal, model_error),
            actuation="thrusters",
            allocator=allocator,
            max_step=PLANT_STEP,
        )
    if plant == "mujoco":
        if model_error is not None:
            raise TaskprioError("model_error applies to plant='underwater' only")
        return MujocoFluidPlant(
            nominal, timestep=MUJOCO_STEP, actuation="thrusters", allocator=allocator
        )
    raise TaskprioError(f"plant {plant!r} unknown; plants are: {', '.join(PLANTS)}")


def _case_meta(plant: str, model_error: ModelError | None) -> dict[str, Any]:
    err = None
    if model_error is not None:
        err = {
            "added_mass": model_error.added_mass,
            "damping": model_error.damping,
            "buoyancy": model_error.buoyancy,
            "center_of_buoyancy": list(model_error.center_of_buoyancy),
        }
    return {"plant": plant, "model_error": err}


# ---------------------------------------------------------------------------- 1: VMS
#: Cross current of the inspection case [m/s] (world NED: towards east).
CROSS_CURRENT = (0.0, 0.3, 0.0)
#: Initial arm configuration [rad] and the inspection point offset from the initial tip [m].
VMS_ARM0 = (0.0, 0.6, -1.2, 0.0)
VMS_TARGET_OFFSET = (0.10, 0.05, 0.05)


#: A vehicle of a case study built in a given current: ``vehicle(current) -> model``.
VehicleBuilder = Callable[[Current], UnderwaterModel]


def _vms_setup(
    current: Sequence[float], vehicle: VehicleBuilder | None
) -> tuple[UnderwaterModel, Array, pin.SE3]:
    """The VMS in the current, its initial configuration and the inspection pose.

    ``vehicle`` (None: the built-in :func:`bluerov2_manipulator`) must carry the 4-DoF arm
    with its tip frame ``ee``, e.g. :func:`~taskprio.underwater.vehicles.mount_arm` on a hull.
    """
    water = Current(np.asarray(current, float))
    true = bluerov2_manipulator(current=water) if vehicle is None else vehicle(water)
    if true.nq != 7 + len(VMS_ARM0) or not true.robot.model.existFrame("ee"):
        raise TaskprioError(
            f"vehicle {true.name!r} must be a free flyer carrying the 4-DoF arm (nq = "
            f"{7 + len(VMS_ARM0)}, tip frame 'ee'; see mount_arm), got nq = {true.nq}"
        )
    robot = true.robot
    q0 = robot.neutral()
    q0[:3] = (0.0, 0.0, 5.0)
    q0[7:] = VMS_ARM0
    robot.update(q0)
    start = robot.frame_transform("ee")
    target = pin.SE3(start.rotation, start.translation + np.asarray(VMS_TARGET_OFFSET))
    return true, q0, target


def _vms_metrics(traj: Trajectory, p_target: Array, sim: Plant) -> dict[str, float]:
    pos_err = np.linalg.norm(traj.extras["path_actual"] - p_target, axis=1)
    k = max(1, len(traj) // 4)
    return {
        "ee_position_error_m": _tail_mean(pos_err),
        "ee_position_error_max_m": float(np.max(pos_err[-k:])),
        "ee_orientation_error_rad": _tail_mean(traj.extras["ee_rotation_error"][:, 0]),
        "roll_pitch_max_rad": float(np.max(np.abs(traj.extras["roll_pitch"][-k:]))),
        **_common_metrics(traj, sim),
    }


def _vms_record(target: pin.SE3) -> dict[str, Callable[[Robot], Array]]:
    p_target = np.array(target.translation)
    r_target = np.array(target.rotation)
    return {
        "path_actual": lambda r: r.frame_position("ee"),
        "path_desired": lambda r: p_target,
        "ee_rotation_error": lambda r: np.array(
            [np.linalg.norm(pin.log3(r_target @ r.frame_rotation("ee").T))]
        ),
        "roll_pitch": lambda r: euler_zyx(r.frame_rotation("base"))[:2],
    }


def _run_vms(
    controller: Any,
    sim: Plant,
    true: Any,
    q0: Array,
    target: pin.SE3,
    duration: float,
    current: Sequence[float],
    meta: dict[str, Any],
    plant: str,
    model_error: ModelError | None,
) -> tuple[Trajectory, dict[str, float]]:
    """Run a vehicle-manipulator hold from rest and measure it (both control levels)."""
    traj = run(
        controller,
        sim,
        q0,
        np.zeros(true.nv),
        duration=duration,
        record=_vms_record(target),
        meta={
            **meta,
            "current": list(map(float, current)),
            **_case_meta(plant, model_error),
        },
    )
    return traj, _vms_metrics(traj, np.array(target.translation), sim)


def vms_inspection(
    *,
    duration: float = 30.0,
    controller_hydrodynamics: bool = True,
    current: Sequence[float] = CROSS_CURRENT,
    plant: str = "underwater",
    model_error: ModelError | None = None,
    vehicle: VehicleBuilder | None = None,
) -> tuple[Trajectory, dict[str, float]]:
    """Vehicle-manipulator end-effector hold in a cross current (see the module docstring).

    Args:
        duration: simulated time [s].
        controller_hydrodynamics: whether the controller's model has the hydrodynamics.
        current: the current in the NED world [m/s] (constant).
        plant: the true plant, ``"underwater"`` or ``"mujoco"``.
        model_error: perturbation of the true plant's parameters (``"underwater"`` only).
        vehicle: ``vehicle(current) -> UnderwaterModel``, another vehicle-manipulator (the
            4-DoF arm and its ``ee`` frame, e.g. :func:`~taskprio.underwater.vehicles.mount_arm`
            on a :func:`~taskprio.underwater.vehicles.fossen_vehicle` hull) instead of the
            built-in :func:`~taskprio.underwater.vehicles.bluerov2_manipulator`.

    Metrics: ``ee_position_error_m`` and ``ee_orientation_error_rad`` (steady state),
    ``ee_position_error_max_m``, ``roll_pitch_max_rad`` (steady state), plus the common
    ones.
    """
    true, q0, target = _vms_setup(current, vehicle)
    ee = FrameTask("ee_pose", "ee", target, kp=4.0)
    attitude = AttitudeTask("roll_pitch", "base", kp=4.0)
    heading = HeadingTask("heading", "base", 0.0, kp=1.0)
    posture = PostureTask("arm_posture", np.asarray(VMS_ARM0), kp=1.0)
    # set-based joint limits on top (inactive unless a joint enters its 0.1 rad band)
    limits = JointLimitTask("arm_limits", true.robot, band=0.1)
    levels: list[list[Task]] = [[limits], [ee], [attitude], [heading, posture]]
    allocator = ThrustAllocator.for_model(true, priorities=VEHICLE_PRIORITIES)
    controller = UnderwaterTaskController(
        _controller_model(true, controller_hydrodynamics), levels, allocator=allocator
    )
    sim = _plant(true, allocator, plant, model_error)
    meta = {"scenario": "vms_inspection", "controller_hydrodynamics": controller_hydrodynamics}
    return _run_vms(controller, sim, true, q0, target, duration, current, meta, plant, model_error)


#: Plants of the kinematic-level VMS case: the dynamic ones and the kinematic plant.
KINEMATIC_CASE_PLANTS = (*PLANTS, "kinematic")
#: Task gains of the kinematic-level VMS case [1/s]: end effector, attitude, heading and
#: posture. Their poles sit well below the velocity loop's K_v = 10/s.
KINEMATIC_GAINS = (2.0, 2.0, 1.0, 0.5)


def vms_inspection_kinematic(
    *,
    duration: float = 30.0,
    controller_hydrodynamics: bool = True,
    current: Sequence[float] = CROSS_CURRENT,
    plant: str = "underwater",
    model_error: ModelError | None = None,
    velocity_gain: float = DEFAULT_VELOCITY_GAIN,
    vehicle: VehicleBuilder | None = None,
) -> tuple[Trajectory, dict[str, float]]:
    r"""The VMS inspection case with a kinematic-level stack and a low-level velocity loop.

    ``taskprio.control.CLIK`` on a :class:`taskprio.stack.Stack` of joint limits
    (set-based, :class:`taskprio.tasks.JointLimitTask`) > end-effector pose > roll/pitch >
    heading + arm posture commands the velocity :math:`\zeta_d`; on the dynamic plants a
    :class:`~taskprio.underwater.control.VelocityTrackingController` tracks it with the
    underwater model (or the dry one with ``controller_hydrodynamics=False``) and allocates
    the thrust; on ``plant="kinematic"`` the velocity is integrated directly (the ideal
    actuator, no fluid).

    Args:
        duration: simulated time [s].
        controller_hydrodynamics: whether the velocity loop's model has the hydrodynamics.
        current: the current in the NED world [m/s] (constant).
        plant: ``"underwater"``, ``"mujoco"`` or ``"kinematic"``.
        model_error: perturbation of the true plant's parameters (``"underwater"`` only).
        velocity_gain: :math:`K_v` of the velocity loop [1/s].
        vehicle: another vehicle-manipulator, as for :func:`vms_inspection`.

    Metrics: as :func:`vms_inspection`.
    """
    if plant not in KINEMATIC_CASE_PLANTS:
        raise TaskprioError(
            f"plant {plant!r} unknown; plants are: {', '.join(KINEMATIC_CASE_PLANTS)}"
        )
    true, q0, target = _vms_setup(current, vehicle)
    k_ee, k_att, k_hdg, k_post = KINEMATIC_GAINS
    robot = Robot(true.robot.model, name=true.robot.name)
    stack = Stack(
        [
            [JointLimitTask("arm_limits", robot, band=0.1)],
            [FrameTask("ee_pose", "ee", target, kp=k_ee)],
            [AttitudeTask("roll_pitch", "base", kp=k_att)],
            [
                HeadingTask("heading", "base", 0.0, kp=k_hdg),
                PostureTask("arm_posture", np.asarray(VMS_ARM0), kp=k_post),
            ],
        ]
    )
    clik = CLIK(robot, stack)
    sim: Plant
    controller: Any
    if plant == "kinematic":
        controller, sim = clik, KinematicPlant(robot)
    else:
        allocator = ThrustAllocator.for_model(true, priorities=VEHICLE_PRIORITIES)
        controller = VelocityTrackingController(
            _controller_model(true, controller_hydrodynamics),
            clik,
            allocator=allocator,
            velocity_gain=velocity_gain,
        )
        sim = _plant(true, allocator, plant, model_error)
    meta = {
        "scenario": "vms_inspection_kinematic",
        "controller_hydrodynamics": controller_hydrodynamics,
        "velocity_gain": float(velocity_gain),
    }
    return _run_vms(controller, sim, true, q0, target, duration, current, meta, plant, model_error)


# ---------------------------------------------------------------------------- 2: snake
#: Tail motion: amplitude [rad], frequency [Hz], phase step between joints [rad], and the
#: ramp time [s] over which the amplitude grows (smoothstep) so the motion starts at rest.
TAIL_AMPLITUDE, TAIL_FREQUENCY, TAIL_PHASE, TAIL_RAMP = 0.25, 0.1, 1.0, 4.0
#: Number of tail yaw joints that swing.
TAIL_JOINTS = 2
#: Allocation priorities of the snake: its roll authority is small (thrusters 0.1 m off the
#: axis), so roll comes last and is left to the passive restoring moment (CG below CB).
SNAKE_PRIORITIES = ((2, 4), (0, 1, 5), (3,))


def _sinusoid(
    amplitude: float, omega: float, phase: float, ramp: float
) -> Callable[[float], tuple[Array, Array, Array]]:
    r"""Reference x = A r(t) sin(w t + phase), with the smoothstep ramp r = 3 s^2 - 2 s^3.

    Here s = t / ramp, clipped to [0, 1].
    """

    def ref(t: float) -> tuple[Array, Array, Array]:
        u = min(max(t / ramp, 0.0), 1.0)
        r = 3 * u**2 - 2 * u**3
        dr = (6 * u - 6 * u**2) / ramp if u < 1.0 else 0.0
        ddr = (6 - 12 * u) / ramp**2 if u < 1.0 else 0.0
        s, c = np.sin(omega * t + phase), np.cos(omega * t + phase)
        x = amplitude * r * s
        dx = amplitude * (dr * s + r * omega * c)
        ddx = amplitude * (ddr * s + 2 * dr * omega * c - r * omega**2 * s)
        return np.array([x]), np.array([dx]), np.array([ddx])

    return ref


def snake_head_hold(
    *,
    duration: float = 30.0,
    controller_hydrodynamics: bool = True,
    n_links: int = 10,
    plant: str = "underwater",
    model_error: ModelError | None = None,
) -> tuple[Trajectory, dict[str, float]]:
    """The snake holds its head pose while the last two yaw joints of its tail swing.

    ``plant`` and ``model_error`` choose the true plant as for :func:`vms_inspection`.

    Metrics: ``head_position_error_m`` and ``head_orientation_error_rad`` (steady state)
    and their maxima over the run after 2 s, ``tail_tracking_error_rad`` (steady state),
    plus the common ones.
    """
    true = eelume_snake(n_links)
    robot = true.robot
    q0 = robot.neutral()
    q0[:3] = (0.0, 0.0, 5.0)
    robot.update(q0)
    head0 = robot.frame_transform("base")
    head = FrameTask("head_pose", "base", head0, kp=4.0)
    joints = robot.joint_names
    # the tail swings in the horizontal plane: its last yaw joints (odd joints are
    # yaw); an out-of-plane swing would load the head in roll, where thrusters are weak
    tail_names = [n for i, n in enumerate(joints) if i % 2 == 0][-TAIL_JOINTS:]
    tail = []
    omega = 2.0 * np.pi * TAIL_FREQUENCY
    for i, name in enumerate(tail_names):
        task = JointTask(f"tail_{name}", name, 0.0, kp=25.0)
        task.follow(_sinusoid(TAIL_AMPLITUDE, omega, -TAIL_PHASE * i, TAIL_RAMP))
        tail.append(task)
    posture = PostureTask("posture", np.zeros(len(joints)), kp=4.0)
    levels: list[list[Task]] = [[head], list(tail), [posture]]
    allocator = ThrustAllocator.for_model(true, priorities=SNAKE_PRIORITIES)
    controller = UnderwaterTaskController(
        _controller_model(true, controller_hydrodynamics), levels, allocator=allocator
    )
    sim = _plant(true, allocator, plant, model_error)
    p0 = np.array(head0.translation)
    r0 = np.array(head0.rotation)

    def tail_error(r: Robot) -> Array:
        return np.array([t.evaluate(r).error[0] for t in tail])

    traj = run(
        controller,
        sim,
        q0,
        np.zeros(true.nv),
        duration=duration,
        record={
            "head_position": lambda r: r.frame_position("base"),
            "head_rotation_error": lambda r: np.array(
                [np.linalg.norm(pin.log3(r0 @ r.frame_rotation("base").T))]
            ),
            "tail_error": tail_error,
        },
        meta={
            "scenario": "snake_head_hold",
            "tail_joints": tail_names,
            "controller_hydrodynamics": controller_hydrodynamics,
            **_case_meta(plant, model_error),
        },
    )
    pos_err = np.linalg.norm(traj.extras["head_position"] - p0, axis=1)
    rot_err = traj.extras["head_rotation_error"][:, 0]
    after = traj.t >= min(2.0, 0.5 * traj.t[-1])
    metrics = {
        "head_position_error_m": _tail_mean(pos_err),
        "head_position_error_max_m": float(np.max(pos_err[after])),
        "head_orientation_error_rad": _tail_mean(rot_err),
        "head_orientation_error_max_rad": float(np.max(rot_err[after])),
        "tail_tracking_error_rad": _tail_mean(np.abs(traj.extras["tail_error"]).max(axis=1)),
        **_common_metrics(traj, sim),
    }
    return traj, metrics


# ---------------------------------------------------------------------------- 3: dive
#: Dive: start and target depth [m], target heading [rad].
DIVE_START, DIVE_DEPTH, DIVE_HEADING = 0.5, 5.0, np.pi / 2


def vehicle_dive(
    *,
    duration: float = 30.0,
    controller_hydrodynamics: bool = True,
    current: Sequence[float] = (0.0, 0.0, 0.0),
    plant: str = "underwater",
    model_error: ModelError | None = None,
    vehicle: VehicleBuilder | None = None,
) -> tuple[Trajectory, dict[str, float]]:
    """BlueROV2 Heavy dive to 5 m and turn to heading 90 deg, holding x, y, roll, pitch.

    Args:
        duration: simulated time [s].
        controller_hydrodynamics: whether the controller's model has the hydrodynamics.
        current: constant current in the NED world [m/s] (known to the controller).
        plant: the true plant, ``"underwater"`` or ``"mujoco"``.
        model_error: perturbation of the true plant's parameters (``"underwater"`` only).
        vehicle: ``vehicle(current) -> UnderwaterModel``, another single-hull vehicle (frame
            ``base``, its thrusters) to dive instead of the BlueROV2 Heavy, e.g. one built by
            :func:`~taskprio.underwater.vehicles.fossen_vehicle`.

    Metrics also give ``xy_error_m``, the steady-state horizontal position error [m].

    Metrics: ``depth_error_m``, ``heading_error_rad``, ``roll_pitch_max_rad`` (whole run),
    ``depth_settling_time_s`` (last time outside 5 cm), plus the common ones.
    """
    water = Current(np.asarray(current, float))
    true = bluerov2_heavy(current=water) if vehicle is None else vehicle(water)
    q0 = true.robot.neutral()
    q0[2] = DIVE_START
    levels: list[list[Task]] = [
        [AttitudeTask("roll_pitch", "base", kp=9.0)],
        [DepthTask("depth", "base", DIVE_DEPTH, kp=1.0)],
        [HeadingTask("heading", "base", DIVE_HEADING, kp=1.0)],
        [PositionTask("hold_xy", "base", (0.0, 0.0, 0.0), mask=[1, 1, 0], kp=1.0)],
    ]
    allocator = ThrustAllocator.for_model(true, priorities=VEHICLE_PRIORITIES)
    controller = UnderwaterTaskController(
        _controller_model(true, controller_hydrodynamics), levels, allocator=allocator
    )
    sim = _plant(true, allocator, plant, model_error)
    traj = run(
        controller,
        sim,
        q0,
        np.zeros(6),
        duration=duration,
        record={
            "euler": lambda r: euler_zyx(r.frame_rotation("base")),
            "depth": lambda r: r.frame_position("base")[2:],
            "xy": lambda r: r.frame_position("base")[:2],
        },
        meta={
            "scenario": "vehicle_dive",
            "controller_hydrodynamics": controller_hydrodynamics,
            "current": list(map(float, current)),
            **_case_meta(plant, model_error),
        },
    )
    depth_err = np.abs(traj.extras["depth"][:, 0] - DIVE_DEPTH)
    heading = traj.extras["euler"][:, 2]
    heading_err = np.abs((DIVE_HEADING - heading + np.pi) % (2 * np.pi) - np.pi)
    outside = np.flatnonzero(depth_err > 0.05)
    settle = float(traj.t[outside[-1]]) if outside.size else 0.0
    metrics = {
        "depth_error_m": _tail_mean(depth_err),
        "heading_error_rad": _tail_mean(heading_err),
        "roll_pitch_max_rad": float(np.max(np.abs(traj.extras["euler"][:, :2]))),
        "depth_settling_time_s": settle,
        "xy_error_m": _tail_mean(np.linalg.norm(traj.extras["xy"], axis=1)),
        **_common_metrics(traj, sim),
    }
    return traj, metrics
