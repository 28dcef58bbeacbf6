r"""Whole-body case studies on MuJoCo with real floor contacts (Khatib 2004; Sentis 2005).

Humanoids of example-robot-data (``"talos"``, ``"g1"``) stand on both feet (6-D flat-foot
contacts) and are controlled by :class:`~taskprio.control.wholebody.WholeBodyController`
with the hierarchy

1. set-based joint limits (:class:`~taskprio.tasks.JointLimitTask`),
2. balance: the centre of mass (3-D) and the pelvis orientation,
3. operational tasks: a hand position (reaching case only),
4. posture (the initial joint configuration),

the contacts being above all of them (built into :math:`N_s`). The plant is
:class:`~taskprio.sim.mujoco_contact.ContactPlant`: the controller sees only the measured
(q, v) from MuJoCo. Control period 2 ms, MuJoCo step 1 ms.

Cases (each a function ``(robot, duration) -> (Trajectory, metrics)``):

- :func:`push_recovery`: standing balance; a horizontal force on the pelvis for 0.1 s.
- :func:`reach`: a hand reaches a target in front of the robot, outside the support polygon,
  switched on and off with activation ramps; the CoM stays over the feet.
- :func:`squat`: the CoM height follows a cosine squat while the CoM stays over the feet.

Metrics (all SI): ``com_error_max``/``com_error_rms`` [m], ``pelvis_height_min`` [m],
``foot_slip_max`` [m] (horizontal displacement of a sole from its start),
``foot_lift_max`` [m], ``peak_torque`` [N m] (and ``peak_torque_ratio`` to the limits),
``saturated_ticks``, ``unilateral_violation_max``/``friction_violation_max`` [N],
``cop_violation_max`` [m], ``support_margin_min`` [m], ``controller_us_median``/``_p95``.

Measured figures (10 s, Talos and G1: CoM error, foot slip, peak torques, contact-force
violations, controller time per tick) are in ``docs/wholebody.md``. In short: no fall, slip
below 1.2 mm, base torques exactly 0, pushes recovered in 0.36-0.38 s, median controller tick
0.7-0.8 ms (G1) and 1.0-1.5 ms (Talos).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from taskprio.control.wholebody import Contact, WholeBodyController, foot_contacts
from taskprio.errors import TaskprioError
from taskprio.robot import Robot
from taskprio.sim import Trajectory, simulate
from taskprio.sim.mujoco_contact import ContactPlant
from taskprio.stack import Stack
from taskprio.tasks import ComTask, JointLimitTask, OrientationTask, PositionTask, PostureTask
from taskprio.tasks.gaze import GazeTask

__all__ = [
    "HUMANOIDS",
    "Humanoid",
    "case_metrics",
    "humanoid",
    "push_recovery",
    "reach",
    "run_case",
    "squat",
    "standing_stack",
]

Array = NDArray[np.float64]

#: Control period [s] and MuJoCo step [s].
CONTROL_DT = 2e-3
MUJOCO_DT = 1e-3

#: Balance gains [1/s^2]: CoM and pelvis orientation (critically damped, about 6 rad/s: low
#: enough that the commanded CoM accelerations stay within what a centre of pressure inside
#: the feet can produce).
BALANCE_KP = 40.0
#: Hand position gain [1/s^2].
HAND_KP = 50.0
#: Gaze gain [1/s^2] (the error is the sine of the pointing angle).
GAZE_KP = 20.0
#: Posture gain [1/s^2].
POSTURE_KP = 30.0


@dataclass(frozen=True)
class Humanoid:
    """Names and the standing pose of a known humanoid.

    Attributes:
        name: example-robot-data name.
        pelvis: pelvis link (frame and MuJoCo body).
        left_hand: frame of the left hand.
        head: the head camera frame whose +x axis the gaze task points (Talos: the RGB-D
            camera on the neck; G1, which has no neck: the D435 camera on the torso, pitched
            down about 48 deg, pointed by the waist).
        pose: joint name -> angle [rad] of the standing pose (other joints 0).
    """

    name: str
    pelvis: str
    left_hand: str
    head: str
    pose: dict[str, float]


def _talos_pose() -> dict[str, float]:
    pose: dict[str, float] = {}
    # PAL's half-sitting: knees bent, arms slightly forward (as in TSID's Talos examples).
    for side in ("left", "right"):
        for j, a in zip(range(1, 7), (0.0, 0.0, -0.411354, 0.859395, -0.448041, -0.001708)):
            pose[f"leg_{side}_{j}_joint"] = a
    pose.update(
        {
            "torso_2_joint": 0.006761,
            "arm_left_1_joint": 0.25847,
            "arm_left_2_joint": 0.173046,
            "arm_left_4_joint": -0.525366,
            "arm_right_1_joint": -0.25847,
            "arm_right_2_joint": -0.173046,
            "arm_right_4_joint": -0.525366,
        }
    )
    return pose


HUMANOIDS: dict[str, Humanoid] = {
    "talos": Humanoid("talos", "base_link", "gripper_left_base_link", "rgbd_link", _talos_pose()),
    "g1": Humanoid(
        "g1",
        "pelvis",
        "left_rubber_hand",
        "d435_link",
        {
            "left_hip_pitch_joint": -0.3,
            "left_knee_joint": 0.6,
            "left_ankle_pitch_joint": -0.3,
            "right_hip_pitch_joint": -0.3,
            "right_knee_joint": 0.6,
            "right_ankle_pitch_joint": -0.3,
            "left_shoulder_roll_joint": 0.2,
            "right_shoulder_roll_joint": -0.2,
            "left_elbow_joint": 0.9,
            "right_elbow_joint": 0.9,
        },
    ),
}


def humanoid(name: str) -> tuple[Robot, Humanoid, list[Contact], Array]:
    """The robot, its names, its foot contacts and a standing q0 with the soles on z = 0."""
    if name not in HUMANOIDS:
        raise TaskprioError(f"robot {name!r} unknown; robots are: {', '.join(HUMANOIDS)}")
    spec = HUMANOIDS[name]
    robot = Robot.from_example_robot_data(name)
    q0 = robot.neutral()
    for joint, angle in spec.pose.items():
        q0[robot.joint_q_index(joint)] = angle
    contacts = foot_contacts(name)
    robot.update(q0)
    q0[2] -= min(float(c.world_points(robot)[:, 2].min()) for c in contacts)
    robot.update(q0)
    return robot, spec, contacts, q0


@contextlib.contextmanager
def _single_threaded_blas() -> Iterator[None]:
    """One BLAS thread while the case runs (threadpoolctl, if installed).

    The controller's matrices are small (38 x 38 for Talos): a multithreaded BLAS spends more
    time synchronizing than computing on them (Talos tick 6.2 ms with 2 threads, 2.2 ms with
    one, on 2 cores).
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # optional: the case runs as fast as the default BLAS lets it
        yield
        return
    with threadpool_limits(limits=1, user_api="blas"):
        yield


def _feet_centre(robot: Robot, contacts: list[Contact]) -> Array:
    return np.asarray(np.mean([c.world_points(robot).mean(axis=0) for c in contacts], axis=0))


def standing_stack(
    robot: Robot, spec: Humanoid, contacts: list[Contact], q0: Array, *, com_height: float
) -> tuple[Stack, ComTask]:
    """The standing hierarchy of the module docstring and its CoM task.

    Levels: set-based joint limits; the CoM over the feet centre at ``com_height`` [m] and the
    pelvis orientation of q0; the posture q0.
    """
    robot.update(q0)
    centre = _feet_centre(robot, contacts)
    com = ComTask("com", [centre[0], centre[1], com_height], kp=BALANCE_KP)
    trunk = OrientationTask(
        "pelvis_orientation", spec.pelvis, robot.frame_rotation(spec.pelvis), kp=BALANCE_KP
    )
    posture = PostureTask("posture", q0[7:], kp=POSTURE_KP)
    stack = Stack([[JointLimitTask("joint_limits", robot)], [com, trunk], [posture]])
    return stack, com


def run_case(
    rb: Robot,
    ctrl: WholeBodyController,
    q0: Array,
    plant: ContactPlant,
    duration: float,
    meta: dict[str, Any],
    *,
    progress: Any = None,
) -> Trajectory:
    """Simulate a case at the control period on single-threaded BLAS.

    Single-threaded BLAS is faster for these small matrices. ``progress(t, duration)`` is
    called after every tick when given.
    """
    with _single_threaded_blas():
        return simulate(
            rb,
            ctrl,
            q0,
            dt=CONTROL_DT,
            duration=duration,
            plant=plant,
            meta=meta,
            progress=progress,
        )


def case_metrics(
    robot: Robot, traj: Trajectory, contacts: list[Contact], com_target: Array | None
) -> dict[str, Any]:
    """The metrics of the module docstring from a trajectory (CoM errors with a target)."""
    model, data = robot.model, robot.model.createData()
    fids = [robot.frame_id(c.frame) for c in contacts]
    start = []
    slip = 0.0
    lift = 0.0
    for i, q in enumerate(traj.q):
        pin.framesForwardKinematics(model, data, q)
        pos = [np.array(data.oMf[f].translation) for f in fids]
        if i == 0:
            start = pos
        for p, p0 in zip(pos, start):
            slip = max(slip, float(np.linalg.norm(p[:2] - p0[:2])))
            lift = max(lift, float(p[2] - p0[2]))
    tau = np.abs(traj.tau[:, 6:])
    limits = robot.torque_limits[6:]
    ex = traj.extras
    out: dict[str, Any] = {
        "robot": robot.name,
        "duration": float(traj.t[-1]),
        "pelvis_height_min": float(traj.q[:, 2].min()),
        "pelvis_height_start": float(traj.q[0, 2]),
        "foot_slip_max": slip,
        "foot_lift_max": lift,
        "peak_torque": float(tau.max()),
        "peak_torque_ratio": float(np.max(tau / limits)),
        "base_torque_max": float(np.abs(traj.tau[:, :6]).max()),
        "saturated_ticks": int(np.count_nonzero(ex["saturated"][:, 0] > 0)),
        "unilateral_violation_max": float(ex["unilateral_violation"].max()),
        "friction_violation_max": float(ex["friction_violation"].max()),
        "cop_violation_max": float(ex["cop_violation"].max()),
        "violation_ticks": int(
            np.count_nonzero(
                (ex["unilateral_violation"].max(axis=1) > 1e-6)
                | (ex["friction_violation"].max(axis=1) > 1e-6)
                | (ex["cop_violation"].max(axis=1) > 1e-6)
            )
        ),
        "support_margin_min": float(ex["support_margin"].min()),
        "controller_us_median": float(np.median(traj.controller_us)),
        "controller_us_p95": float(np.percentile(traj.controller_us, 95)),
    }
    if com_target is not None:
        err = np.linalg.norm(ex["com"] - com_target, axis=1)
        out["com_error_max"] = float(err.max())
        out["com_error_rms"] = float(np.sqrt(np.mean(err**2)))
        out["com_error_final"] = float(err[-1])
    return out


def push_recovery(
    robot: str = "g1",
    duration: float = 10.0,
    *,
    push_time: float = 2.0,
    push_duration: float = 0.1,
    push_per_kg: float = 1.5,
    direction: tuple[float, float, float] = (1.0, 0.0, 0.0),
    recovered_tol: float = 0.005,
    friction: float | None = None,
    keep_forces_inside: bool = False,
    relax_levels: int = 1,
) -> tuple[Trajectory, dict[str, Any]]:
    r"""Standing balance under a push on the pelvis.

    A world-frame force of ``push_per_kg`` x total mass [N] along ``direction`` acts on the
    pelvis for ``push_duration`` s from ``push_time`` (1.5 N/kg for 0.1 s: an impulse of
    0.15 m/s x mass). The balance level brings the CoM back over the feet. ``friction`` sets
    the controller's friction coefficient of the contacts (the plant's stays 1),
    ``keep_forces_inside`` the controller's force level and ``relax_levels`` the levels it
    may override (1: posture; 2: posture and balance).

    Returns:
        The trajectory and the metrics of the module docstring plus ``push_force`` [N],
        ``com_deviation_after_push`` [m] (largest CoM error after the push) and
        ``recovery_time`` [s] (from the end of the push until the CoM error stays below
        ``recovered_tol``; ``inf`` if never), ``recovered`` (bool).
    """
    rb, spec, contacts, q0 = humanoid(robot)
    if friction is not None:
        contacts = foot_contacts(robot, friction=friction)
    rb.update(q0)
    stack, com = standing_stack(rb, spec, contacts, q0, com_height=float(rb.com[2]))
    ctrl = WholeBodyController(
        rb, stack, contacts, keep_forces_inside=keep_forces_inside, relax_levels=relax_levels
    )
    plant = ContactPlant(rb, contacts, timestep=MUJOCO_DT)
    d = np.asarray(direction, dtype=float)
    force = push_per_kg * rb.total_mass * d / np.linalg.norm(d)
    plant.apply_force(spec.pelvis, force, push_time, push_duration)
    traj = run_case(
        rb, ctrl, q0, plant, duration, {"scenario": "push_recovery", "push_force": force.tolist()}
    )
    m = case_metrics(rb, traj, contacts, com.target)
    err = np.linalg.norm(traj.extras["com"] - com.target, axis=1)
    after = traj.t >= push_time
    end = push_time + push_duration
    m["push_force"] = float(np.linalg.norm(force))
    m["com_deviation_after_push"] = float(err[after].max()) if after.any() else math.nan
    bad = np.flatnonzero((traj.t >= end) & (err > recovered_tol))
    if not (traj.t >= end).any():
        m["recovery_time"] = math.nan
    elif bad.size == 0:
        m["recovery_time"] = 0.0
    elif bad[-1] == len(traj.t) - 1:
        m["recovery_time"] = math.inf
    else:
        m["recovery_time"] = float(traj.t[bad[-1] + 1] - end)
    m["recovered"] = bool(math.isfinite(m["recovery_time"]))
    return traj, m


def reach(
    robot: str = "g1",
    duration: float = 10.0,
    *,
    reach_forward: float | None = None,
    switch_on: float = 1.0,
    switch_off: float | None = None,
    ramp: float = 1.0,
    gaze: bool | None = None,
    friction: float | None = None,
    keep_forces_inside: bool = False,
) -> tuple[Trajectory, dict[str, Any]]:
    r"""A hand reaches a target out of the support polygon while the CoM stays over the feet.

    The left-hand position task (level 3) starts off and is ramped on at ``switch_on`` over
    ``ramp`` s, and off again at ``switch_off`` (default: 0.7 x duration). The target lies
    ``reach_forward`` m (default 0.25 m for G1, 0.35 m for Talos) in front of the hand's
    start, 5 cm higher, which is beyond the toes. With ``gaze`` (default: Talos only), a
    :class:`~taskprio.tasks.gaze.GazeTask` on the head camera (:attr:`Humanoid.head`, its +x
    axis) looks at the hand target from the start, on its own level below the hand. G1 has
    no neck: its camera turns with the torso, and any level below the hand that holds the
    torso's roll (the gaze of a tilted camera does, as does a plain torso-orientation task;
    pitch and yaw alone do not) makes this case diverge after about 1.5 s, hence off.
    ``friction`` sets the controller's friction coefficient of the contacts (the plant's
    stays 1), ``keep_forces_inside`` the controller's force-constraint level.

    Returns:
        The trajectory and the metrics plus ``hand_target_x_beyond_toes`` [m] (> 0: the
        target is outside the support polygon), ``hand_error_at_switch_off`` [m],
        ``hand_error_min`` [m], ``torque_rate_max`` [N m/s] (largest change of a joint torque
        per second between ticks, within the switching windows) and ``support_margin_min``
        [m] (> 0: the CoM's ground projection stayed inside the polygon); with ``gaze``,
        ``gaze_angle_start``/``_final`` [rad] between the camera axis and the target.
    """
    rb, spec, contacts, q0 = humanoid(robot)
    if friction is not None:
        contacts = foot_contacts(robot, friction=friction)
    rb.update(q0)
    stack, com = standing_stack(rb, spec, contacts, q0, com_height=float(rb.com[2]))
    forward = (0.25 if robot == "g1" else 0.35) if reach_forward is None else reach_forward
    hand0 = rb.frame_position(spec.left_hand)
    target = hand0 + np.array([forward, 0.0, 0.05])
    hand = PositionTask("left_hand", spec.left_hand, target, kp=HAND_KP)
    stack.add_level([hand], index=2)
    look = GazeTask("gaze", spec.head, target, kp=GAZE_KP)
    gaze = (robot == "talos") if gaze is None else gaze
    if gaze:
        stack.add_level([look], index=3)
    ctrl = WholeBodyController(
        rb, stack, contacts, inactive=["left_hand"], keep_forces_inside=keep_forces_inside
    )
    off = 0.7 * duration if switch_off is None else switch_off
    ctrl.switch("left_hand", True, start=switch_on, duration=ramp)
    ctrl.switch("left_hand", False, start=off, duration=ramp)
    plant = ContactPlant(rb, contacts, timestep=MUJOCO_DT)
    traj = run_case(
        rb, ctrl, q0, plant, duration, {"scenario": "reach", "hand_target": target.tolist()}
    )
    m = case_metrics(rb, traj, contacts, com.target)
    toes = max(float(c.world_points(rb)[:, 0].max()) for c in contacts)
    model, data = rb.model, rb.model.createData()
    fid = rb.frame_id(spec.left_hand)
    hand_err = []
    for q in traj.q:
        pin.framesForwardKinematics(model, data, q)
        hand_err.append(float(np.linalg.norm(data.oMf[fid].translation - target)))
    herr = np.array(hand_err)
    i_off = int(np.searchsorted(traj.t, off))
    m["hand_target_x_beyond_toes"] = float(target[0] - toes)
    m["hand_error_at_switch_off"] = float(herr[min(i_off, len(herr) - 1)])
    m["hand_error_min"] = float(herr.min())
    # Torque rate over the switching windows (the first ticks hold the landing transient).
    window = ((traj.t >= switch_on) & (traj.t <= switch_on + ramp + 0.5)) | (
        (traj.t >= off) & (traj.t <= off + ramp + 0.5)
    )
    rate = np.abs(np.diff(traj.tau[:, 6:], axis=0)) / max(traj.dt, 1e-12)
    sel = window[1:]
    m["torque_rate_max"] = float(rate[sel].max()) if sel.any() else math.nan
    if gaze:
        angles = []
        for q in (traj.q[0], traj.q[-1]):
            rb.update(q)
            angles.append(look.pointing_angle(rb))
        m["gaze_angle_start"], m["gaze_angle_final"] = angles
    return traj, m


def squat(
    robot: str = "g1",
    duration: float = 10.0,
    *,
    depth: float | None = None,
    period: float = 5.0,
) -> tuple[Trajectory, dict[str, Any]]:
    r"""CoM height tracking: :math:`z_d(t) = z_0 - \tfrac{d}{2}(1 - \cos(2\pi t / T))`.

    ``depth`` d defaults to 0.08 m (G1) or 0.12 m (Talos); the horizontal CoM target stays
    at the feet centre. The reference feeds velocity and acceleration forward.

    Returns:
        The trajectory and the metrics plus ``com_height_error_max``/``_rms`` [m] and
        ``depth`` [m].
    """
    rb, spec, contacts, q0 = humanoid(robot)
    rb.update(q0)
    z0 = float(rb.com[2])
    stack, com = standing_stack(rb, spec, contacts, q0, com_height=z0)
    d = (0.08 if robot == "g1" else 0.12) if depth is None else depth
    xy = com.target[:2].copy()
    w = 2.0 * math.pi / period

    def ref(t: float) -> tuple[Array, Array, Array]:
        z = z0 - 0.5 * d * (1.0 - math.cos(w * t))
        zd = -0.5 * d * w * math.sin(w * t)
        zdd = -0.5 * d * w * w * math.cos(w * t)
        return np.array([xy[0], xy[1], z]), np.array([0.0, 0.0, zd]), np.array([0.0, 0.0, zdd])

    com.follow(ref)
    ctrl = WholeBodyController(rb, stack, contacts)
    plant = ContactPlant(rb, contacts, timestep=MUJOCO_DT)
    traj = run_case(rb, ctrl, q0, plant, duration, {"scenario": "squat"})
    targets = np.array([ref(float(t))[0] for t in traj.t])
    m = case_metrics(rb, traj, contacts, None)
    err = np.linalg.norm(traj.extras["com"] - targets, axis=1)
    zerr = np.abs(traj.extras["com"][:, 2] - targets[:, 2])
    m["com_error_max"] = float(err.max())
    m["com_error_rms"] = float(np.sqrt(np.mean(err**2)))
    m["com_height_error_max"] = float(zerr.max())
    m["com_height_error_rms"] = float(np.sqrt(np.mean(zerr**2)))
    m["depth"] = d
    return traj, m
