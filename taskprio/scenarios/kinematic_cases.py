r"""The kinematic case studies of the singularity comparison (Nakamura 1987, Chiaverini 1997).

1. :func:`planar_singularity`: a planar 3-R arm (links 0.50/0.43/0.35 m) with the end-effector
   position as level 1 and the end-effector orientation :math:`\pi/2` (or the elbow height) as
   level 2, along the path (0, 0.75) -> (1.0, 0.75) -> (0.5, -0.15) m, cosine time-law,
   waypoints at 0, T/2, T. Near (1.0, 0.75) the wrist would have to lie 1.08 m from the base,
   beyond the 0.93 m the first two links reach: the second task becomes infeasible and
   :math:`J_2 N_1` loses rank (an algorithmic singularity). Nakamura's recursion with the
   pseudo-inverse then commands joint speeds growing as :math:`1/\sigma`; Chiaverini's
   singularity-robust form and variable damping stay bounded.
2. :func:`arm7_singularity`: a 7-DoF arm (the built-in anthropomorphic arm or the Franka Panda)
   tracking an end-effector pose out to and beyond the edge of its workspace (a kinematic
   singularity: the arm stretched) and back, with set-based joint limits on top, an elbow
   position task and a posture task below, under the four inverses; the joint speed limits
   scale the command (reported as saturation).
3. :func:`planar_acceleration`: the acceleration-level version of case 1 (kinematic plant
   integrating the commanded acceleration).

Each function returns ``(Trajectory, metrics)``; :func:`comparison` runs the whole grid.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from taskprio.control.clik import CLIK, AccelerationController
from taskprio.errors import SimulationDiverged, TaskprioError
from taskprio.inverses import Damped, LowIsotropic, Pinv, VariableDamping, _SpectralPolicy
from taskprio.models import ANTHROPOMORPHIC_LENGTHS, anthropomorphic7, planar
from taskprio.robot import Robot
from taskprio.sim import Trajectory, simulate
from taskprio.sim.base import ControlOutput
from taskprio.sim.plants import KinematicPlant
from taskprio.stack import Stack
from taskprio.tasks import FrameTask, JointLimitTask, OrientationTask, PositionTask, PostureTask
from taskprio.trajectories import Waypoints

Array = NDArray[np.float64]
Progress = Callable[[float, float], None]

#: Start of the planar case: end effector at (0, 0.75) m pointing along +y (Nakamura 1987).
PLANAR_Q0 = np.array([0.5977, 2.2644, -1.2913])
PLANAR_PATH = np.array([[0.0, 0.75, 0.0], [1.0, 0.75, 0.0], [0.5, -0.15, 0.0]])

#: Parameters of the damped inverses compared in the studies: singular region eps and maximum
#: damping lambda_max in the units of the Jacobians' singular values (m/rad for positions).
#: lambda_max = 4 eps keeps the planar arm's joint speed near 10 rad/s through the
#: algorithmic singularity with the top level still within 0.5 mm; lambda_max = eps
#: (0.04/0.04) lets it reach 180 rad/s and lose the top level by 0.2 m.
EPS = 0.05
LAMBDA_MAX = 0.2
DLS_DAMPING = 0.02
BETA = 0.002


def inverse_by_name(
    name: str,
    *,
    eps: float = EPS,
    lambda_max: float = LAMBDA_MAX,
    damping: float = DLS_DAMPING,
    beta: float = BETA,
) -> _SpectralPolicy:
    """The compared inverses: ``pinv``, ``dls``, ``variable_damping``, ``low_isotropic``.

    Args:
        name: the inverse.
        eps: singular region of the variable and low-isotropic damping [Jacobian units].
        lambda_max: their largest damping [Jacobian units].
        damping: the constant damping of ``dls`` [Jacobian units].
        beta: the isotropic floor of ``low_isotropic`` [Jacobian units].
    """
    table: dict[str, _SpectralPolicy] = {
        "pinv": Pinv(),
        "dls": Damped(damping=damping),
        "variable_damping": VariableDamping(eps=eps, lambda_max=lambda_max),
        "low_isotropic": LowIsotropic(eps=eps, lambda_max=lambda_max, beta=beta),
    }
    if name not in table:
        raise TaskprioError(f"inverse {name!r} unknown; inverses are: {', '.join(table)}")
    return table[name]


class _Recording:
    """Wraps a controller to record the end-effector path and its reference.

    They are the extras ``path_actual`` and ``path_desired`` (3,) [m], world frame.
    """

    def __init__(self, inner: CLIK | AccelerationController, task: PositionTask | FrameTask):
        self.inner = inner
        self.task = task
        self.command_kind = inner.command_kind
        self.level_names = inner.level_names

    def __call__(self, t: float, q: Array, v: Array) -> ControlOutput:
        out = self.inner(t, q, v)
        robot = self.inner.robot
        target = (
            self.task.target if isinstance(self.task, PositionTask) else self.task.target_position
        )
        out.extras["path_actual"] = robot.frame_position(self.task.frame)
        out.extras["path_desired"] = np.array(target, dtype=float)
        return out


def summarize(traj: Trajectory) -> dict[str, Any]:
    """Key figures of a run: per level RMS/max/final error, peak joint speed, sigma, damping."""
    speed = np.abs(traj.command) if traj.meta.get("command_kind") == "velocity" else np.abs(traj.v)
    levels = []
    for k, name in enumerate(traj.level_names):
        e = traj.level_error[:, k]
        s = traj.sigma_min[:, k]
        levels.append(
            {
                "name": name,
                "rms_error": float(np.sqrt(np.mean(e**2))),
                "max_error": float(np.max(e)),
                "final_error": float(e[-1]),
                "min_sigma": float(np.min(s[np.isfinite(s)])) if np.isfinite(s).any() else None,
                "peak_damping": float(np.max(traj.damping[:, k])),
            }
        )
    scale = traj.extras.get("velocity_scale")
    return {
        "levels": levels,
        "peak_joint_speed": float(np.max(speed)),
        "saturated_fraction": 0.0 if scale is None else float(np.mean(scale < 1.0)),
        "controller_us_median": float(np.median(traj.controller_us)),
    }


def _run(
    robot: Robot,
    ctrl: _Recording,
    q0: Array,
    plant: KinematicPlant,
    *,
    duration: float,
    dt: float,
    progress: Progress | None,
    meta: dict[str, Any],
) -> tuple[Trajectory, dict[str, Any]]:
    """Simulate and summarise.

    A run that diverges (Nakamura's recursion with the pseudo-inverse through the algorithmic
    singularity) returns its partial trajectory with ``diverged_at`` [s] in the metrics: that
    is a finding of the study, not an error.
    """
    try:
        traj = simulate(
            robot, ctrl, q0, dt=dt, duration=duration, plant=plant, progress=progress, meta=meta
        )
    except SimulationDiverged as e:
        partial: Trajectory = e.trajectory  # type: ignore[assignment]
        return partial, {**summarize(partial), "diverged_at": e.time}
    return traj, summarize(traj)


def _planar_stack(
    second: str, method: str, inverse: _SpectralPolicy
) -> tuple[Robot, Stack, PositionTask]:
    robot = planar([0.50, 0.43, 0.35], [30.0, 25.0, 20.0], name="planar3")
    ee = PositionTask("ee_position", "ee", PLANAR_PATH[0], mask=(1, 1, 0), kp=20.0)
    if second == "orientation":
        lower: OrientationTask | PositionTask = OrientationTask(
            "ee_orientation",
            "ee",
            pin.utils.rpyToMatrix(0.0, 0.0, math.pi / 2),
            mask=(0, 0, 1),
            kp=20.0,
        )
    elif second == "elbow":
        robot.update(PLANAR_Q0)
        lower = PositionTask(
            "elbow_height", "joint3", robot.frame_position("joint3"), mask=(0, 1, 0), kp=20.0
        )
    else:
        raise TaskprioError(f"second {second!r} unknown; choose 'orientation' or 'elbow'")
    return robot, Stack([ee, lower], method=method, inverse=inverse), ee


def _path(duration: float) -> Waypoints:
    return Waypoints(PLANAR_PATH, [0.0, duration / 2, duration])


def planar_singularity(
    method: str = "nakamura",
    inverse: str = "pinv",
    *,
    second: str = "orientation",
    duration: float = 20.0,
    dt: float = 0.005,
    inverse_params: Mapping[str, float] | None = None,
    progress: Progress | None = None,
) -> tuple[Trajectory, dict[str, Any]]:
    """Case 1: the planar 3-R arm through an algorithmic singularity (velocity level, CLIK).

    Args:
        method: ``"nakamura"`` or ``"chiaverini"``.
        inverse: one of :func:`inverse_by_name`.
        second: second task, ``"orientation"`` (pi/2) or ``"elbow"`` (height of joint 3).
        duration: length of the path [s] (the path is time-scaled to it).
        dt: control period [s].
        inverse_params: keyword arguments of :func:`inverse_by_name` (eps, lambda_max,
            damping, beta); the study's values by default.
        progress: called as ``progress(t, duration)`` after every tick.
    """
    policy = inverse_by_name(inverse, **(inverse_params or {}))
    robot, stack, ee = _planar_stack(second, method, policy)
    ee.follow(_path(duration))
    ctrl = _Recording(CLIK(robot, stack), ee)
    meta = {"case": "planar_singularity", "method": method, "inverse": inverse, "second": second}
    return _run(
        robot,
        ctrl,
        PLANAR_Q0,
        KinematicPlant(robot),
        duration=duration,
        dt=dt,
        progress=progress,
        meta=meta,
    )


def planar_acceleration(
    method: str = "nakamura",
    inverse: str = "pinv",
    *,
    duration: float = 20.0,
    dt: float = 0.002,
    inverse_params: Mapping[str, float] | None = None,
    progress: Progress | None = None,
) -> tuple[Trajectory, dict[str, Any]]:
    """Case 3: case 1 at acceleration level (Kp = 50/100, Kd = 10/20; kinematic plant).

    ``inverse_params`` are keyword arguments of :func:`inverse_by_name`.
    """
    policy = inverse_by_name(inverse, **(inverse_params or {}))
    robot, stack, ee = _planar_stack("orientation", method, policy)
    ee.kp, ee.kd = np.asarray(50.0), np.asarray(10.0)
    lower = stack.levels[1][0]
    lower.kp, lower.kd = np.asarray(100.0), np.asarray(20.0)
    ee.follow(_path(duration))
    ctrl = _Recording(AccelerationController(robot, stack), ee)
    meta = {"case": "planar_acceleration", "method": method, "inverse": inverse}
    plant = KinematicPlant(robot, input_kind="acceleration")
    return _run(
        robot, ctrl, PLANAR_Q0, plant, duration=duration, dt=dt, progress=progress, meta=meta
    )


#: Per 7-DoF robot: (end-effector frame, elbow frame, shoulder frame, start configuration,
#: reach [m] = largest distance from the shoulder frame to the end-effector frame). The
#: anthropomorphic arm reaches d1 + d2 + d3 when stretched; for the Panda, whose offsets keep
#: it from ever being straight, the largest distance over 20000 random configurations within
#: its limits is 0.858 m.
_ARMS: dict[str, tuple[str, str, str, Array, float]] = {
    "anthropomorphic7": (
        "ee",
        "elbow",
        "joint2",
        np.array([0.0, 0.7, 0.0, 1.3, 0.0, 0.7, 0.0]),
        sum(ANTHROPOMORPHIC_LENGTHS[1:]),
    ),
    "panda": (
        "panda_hand",
        "panda_link4",
        "panda_link2",
        np.array([0.0, -0.2, 0.0, -2.0, 0.0, 1.9, 0.785, 0.02, 0.02]),
        0.858,
    ),
}


def _arm(name: str) -> Robot:
    if name == "anthropomorphic7":
        return anthropomorphic7()
    if name == "panda":
        return Robot.from_example_robot_data("panda")
    raise TaskprioError(f"robot {name!r} unknown for this case; robots are: {', '.join(_ARMS)}")


def arm7_singularity(
    robot_name: str = "anthropomorphic7",
    inverse: str = "pinv",
    *,
    method: str = "nakamura",
    duration: float = 10.0,
    dt: float = 0.005,
    overshoot: float = 0.05,
    inverse_params: Mapping[str, float] | None = None,
    progress: Progress | None = None,
) -> tuple[Trajectory, dict[str, Any]]:
    """Case 2: a 7-DoF arm stretched to and beyond its reach (a kinematic singularity) and back.

    The end-effector target moves radially away from the shoulder to ``overshoot`` [m] beyond
    the reach of the stretched arm at T/2 and back, orientation held. Levels: joint limits >
    end-effector pose > elbow position > posture. ``inverse_params`` are keyword arguments
    of :func:`inverse_by_name`.
    """
    robot = _arm(robot_name)
    ee_frame, elbow_frame, shoulder_frame, q0, reach = _ARMS[robot_name]
    robot.update(q0)
    shoulder = robot.frame_position(shoulder_frame)
    start = robot.frame_transform(ee_frame)
    u = start.translation - shoulder
    u /= np.linalg.norm(u)
    far = shoulder + (reach + overshoot) * u
    policy = inverse_by_name(inverse, **(inverse_params or {}))
    limits = JointLimitTask("joint_limits", robot, band=0.1, kp=10.0)
    pose = FrameTask("ee_pose", ee_frame, start, kp=10.0)
    elbow = PositionTask("elbow", elbow_frame, robot.frame_position(elbow_frame), kp=5.0)
    posture = PostureTask("posture", q0, kp=1.0)
    stack = Stack([limits, pose, elbow, posture], method=method, inverse=policy)
    path = Waypoints(
        np.array([start.translation, far, start.translation]), [0.0, duration / 2, duration]
    )
    rotation = start.rotation.copy()

    def reference(t: float) -> tuple[Array, Array, Array]:
        p, v, a = path(t)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = rotation, p
        return T, np.concatenate([v, np.zeros(3)]), np.concatenate([a, np.zeros(3)])

    pose.follow(reference)
    # The arm's own joint speed limits scale the command down uniformly (direction and so
    # priorities kept): the pseudo-inverse's blow-up then shows as saturation and lost
    # tracking instead of joint speeds no actuator has.
    ctrl = _Recording(CLIK(robot, stack, velocity_limit=robot.velocity_limits), pose)
    meta = {
        "case": "arm7_singularity",
        "robot": robot_name,
        "method": method,
        "inverse": inverse,
        "reach": reach,
    }
    return _run(
        robot,
        ctrl,
        q0,
        KinematicPlant(robot),
        duration=duration,
        dt=dt,
        progress=progress,
        meta=meta,
    )


INVERSES = ("pinv", "dls", "variable_damping", "low_isotropic")
PLANAR_COMBINATIONS = (
    ("nakamura", "pinv"),
    ("nakamura", "variable_damping"),
    ("chiaverini", "pinv"),
)


def comparison(
    *,
    duration_scale: float = 1.0,
    arms: tuple[str, ...] = ("anthropomorphic7",),
    progress: Callable[[str], None] | None = None,
) -> dict[str, tuple[Trajectory, dict[str, Any]]]:
    """Run the singularity comparison grid: planar 3-R (3 combinations) and 7-DoF (4 inverses).

    Args:
        duration_scale: multiply every case's duration (1.0 = the full studies).
        arms: 7-DoF robots to include.
        progress: called with each case's label before it runs.

    Returns:
        ``{label: (trajectory, metrics)}`` with labels like ``planar/nakamura/pinv``.
    """
    out: dict[str, tuple[Trajectory, dict[str, Any]]] = {}
    for method, inverse in PLANAR_COMBINATIONS:
        label = f"planar3/{method}/{inverse}"
        if progress:
            progress(label)
        out[label] = planar_singularity(method, inverse, duration=20.0 * duration_scale)
    for arm in arms:
        for inverse in INVERSES:
            label = f"{arm}/nakamura/{inverse}"
            if progress:
                progress(label)
            out[label] = arm7_singularity(arm, inverse, duration=10.0 * duration_scale)
    return out
