r"""The objects a validated scenario file describes: tasks, bounds, obstacles, contacts, q0.

:func:`build_task` turns a :class:`~taskprio.scenarios.schema.TaskSpec` into a task of
:mod:`taskprio.tasks`: a task with a target (and its reference trajectory), a task with
``lower``/``upper`` (:class:`~taskprio.tasks.Bounded`, the target the origin of its output
unless given), or a limit task (:class:`~taskprio.tasks.JointPositionLimits`, ...,
:class:`~taskprio.tasks.CollisionAvoidance` with the file's obstacles).
:class:`PeriodStack` is a :class:`~taskprio.stack.Stack` that knows the control period, so a
controller that asks it for velocities, accelerations or torques gets the strict hierarchy
with inequalities (``resolve_hqp``) when a level holds bounds.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from taskprio.robot import Robot
from taskprio.scenarios.schema import (
    LIMIT_TYPES,
    ObstacleSpec,
    ScenarioSpec,
    TaskSpec,
    TrajectorySpec,
)
from taskprio.stack import Stack, StackAccelerationResult, StackTorqueResult, StackVelocityResult

__all__ = [
    "PeriodStack",
    "build_inverse",
    "build_obstacles",
    "build_stack",
    "build_task",
    "initial_configuration",
    "reference",
]

Array = NDArray[np.float64]


class PeriodStack(Stack):
    """A :class:`~taskprio.stack.Stack` that passes its control period ``dt`` [s] to every solve.

    A stack holding bound tasks needs the period (the velocity-level forms of position limits
    divide by it): a controller built on this stack without ``dt`` gets the file's period
    (:meth:`check_period`), and so does a direct call without one. Without bound tasks the
    period is not used.

    Args:
        levels: as :class:`~taskprio.stack.Stack`.
        dt: the control period [s].
        **kwargs: the other arguments of :class:`~taskprio.stack.Stack`.
    """

    def __init__(self, levels: Sequence[Sequence[Any]], *, dt: float, **kwargs: Any) -> None:
        super().__init__(levels, **kwargs)
        self.dt = float(dt)

    def check_period(self, dt: float | None, who: str = "the controller") -> float | None:
        """:meth:`Stack.check_period` of this stack's period unless ``dt`` is given."""
        return super().check_period(self.dt if dt is None else dt, who)

    def velocity(
        self, robot: Robot, *, weight: ArrayLike | None = None, dt: float | None = None
    ) -> StackVelocityResult:
        """:meth:`Stack.velocity` with this stack's period unless ``dt`` is given."""
        return super().velocity(robot, weight=weight, dt=self.dt if dt is None else dt)

    def acceleration(
        self, robot: Robot, *, weight: ArrayLike | None = None, dt: float | None = None
    ) -> StackAccelerationResult:
        """:meth:`Stack.acceleration` with this stack's period unless ``dt`` is given."""
        return super().acceleration(robot, weight=weight, dt=self.dt if dt is None else dt)

    def torque(self, robot: Robot, *, dt: float | None = None) -> StackTorqueResult:
        """:meth:`Stack.torque` with this stack's period unless ``dt`` is given."""
        return super().torque(robot, dt=self.dt if dt is None else dt)


def reference(traj: TrajectorySpec, start: Array) -> Callable[[float], tuple[Array, Array, Array]]:
    """The reference ``t -> (x, xdot, xddot)`` of a trajectory table; ``start``: the default."""
    from taskprio import trajectories as tr

    p = traj.params
    if traj.type == "constant":
        return tr.Constant(p["value"])
    if traj.type == "linear":
        return tr.Linear(p.get("start", start), p["end"], p["duration"], p.get("t0", 0.0))
    if traj.type == "circle":
        return tr.Circle(
            p.get("center", start), p["radius"], p["period"], p.get("normal", (0.0, 0.0, 1.0))
        )
    if traj.type == "figure_eight":
        return tr.FigureEight(
            p.get("center", start), p["size"], p["period"], p.get("normal", (1.0, 0.0, 0.0))
        )
    return tr.Waypoints(np.asarray(p["points"], dtype=float), p["times"])


def _gains(s: Mapping[str, Any]) -> dict[str, float]:
    return {k: float(s[k]) for k in ("kp", "kd") if k in s}


def build_obstacles(spec: ScenarioSpec) -> list[Any]:
    """The file's ``[[obstacles]]`` as :class:`taskprio.tasks.Obstacle` (pose in the world)."""
    from taskprio.tasks import Obstacle

    return [_obstacle(o, Obstacle) for o in spec.obstacles]


def _obstacle(o: ObstacleSpec, cls: Any) -> Any:
    pose = pin.SE3(np.asarray(o.rotation, dtype=float), np.asarray(o.position, dtype=float))
    return cls(o.name, o.shape, tuple(o.size), pose)


def _limit_task(t: TaskSpec, robot: Robot, obstacles: Sequence[Any]) -> Any:
    from taskprio import tasks as T

    s = t.settings
    if t.type == "joint_position_limits":
        return T.JointPositionLimits(robot, **({"gain": s["gain"]} if "gain" in s else {}))
    if t.type == "joint_velocity_limits":
        return T.JointVelocityLimits(robot, limits=s.get("limits"))
    if t.type == "joint_acceleration_limits":
        return T.JointAccelerationLimits(robot, s["limits"])
    if t.type == "torque_limits":
        return T.TorqueLimits(robot, limits=s.get("limits"))
    pairs = [(a, b) for a, b in s["pairs"]]
    return T.CollisionAvoidance(
        pairs, s["d_safe"], s["d_influence"], s["gain"], obstacles=list(obstacles)
    )


def _origin(t: TaskSpec, robot: Robot) -> dict[str, Any]:
    """The target a bounded task measures its output from: the origin unless given."""
    s = t.settings
    if t.type == "joint":
        return {"target": s.get("target", 0.0)}
    if t.type in ("position", "com"):
        return {"target": s.get("target", [0.0, 0.0, 0.0])}
    return {
        "target": s.get("target", [0.0, 0.0, 0.0]),
        "target_rpy": s.get("target_rpy", [0.0] * 3),
    }


def build_task(t: TaskSpec, robot: Robot, q0: Array, obstacles: Sequence[Any] = ()) -> Any:
    """The task (or bound task) of ``t`` for ``robot``, its defaults taken at ``q0``.

    A target not given is the task's value at ``q0`` (the task holds still); a task with
    ``lower``/``upper`` is a :class:`~taskprio.tasks.Bounded` around its target, the origin
    unless given (so its output is the position [m], CoM [m], joint angle [rad] or the
    rotation vector from the identity [rad]).
    """
    from taskprio import tasks as T

    if t.type in LIMIT_TYPES:
        return _limit_task(t, robot, obstacles)
    bounded = "lower" in t.settings or "upper" in t.settings
    s = {**t.settings, **_origin(t, robot)} if bounded else t.settings
    robot.update(q0)
    kw: dict[str, Any] = _gains(s)
    if "mask" in s:
        kw["mask"] = tuple(s["mask"])
    if "axes" in s:
        kw["axes"] = s["axes"]
    if t.type == "position":
        start = robot.frame_position(s["frame"])
        task: Any = T.PositionTask(t.name, s["frame"], s.get("target", start), **kw)
    elif t.type == "orientation":
        rot = (
            pin.rpy.rpyToMatrix(*s["target_rpy"])
            if "target_rpy" in s
            else robot.frame_rotation(s["frame"])
        )
        task = T.OrientationTask(t.name, s["frame"], rot, **kw)
    elif t.type == "pose":
        pose = robot.frame_transform(s["frame"])
        if "target" in s:
            pose.translation = np.asarray(s["target"], dtype=float)
        if "target_rpy" in s:
            pose.rotation = pin.rpy.rpyToMatrix(*s["target_rpy"])
        start = np.array(pose.translation)
        task = T.FrameTask(t.name, s["frame"], pose, **kw)
    elif t.type == "posture":
        task = T.PostureTask(t.name, s.get("target", q0), **_gains(s))
    elif t.type == "joint":
        task = T.JointTask(
            t.name,
            s["joint"],
            s.get("target", float(q0[robot.joint_q_index(s["joint"])])),
            **_gains(s),
        )
        start = np.array([task.target[0]])
    elif t.type == "com":
        start = np.array(robot.com)
        task = T.ComTask(t.name, s.get("target", start), **kw)
    elif t.type == "joint_limits":
        task = T.JointLimitTask(t.name, robot, band=s.get("band", 0.05), **_gains(s))
    else:
        extra = {"frame": s["frame"]} if "frame" in s else {}
        task = T.CriterionTask(t.name, s["criterion"], gain=s.get("gain", 1.0), **extra)
    if bounded:
        gain = {"gain": s["gain"]} if "gain" in s else {}
        return T.Bounded(task, lower=s.get("lower"), upper=s.get("upper"), **gain)
    if t.trajectory is not None:
        if t.type == "position":
            start = np.asarray(s.get("target", start), dtype=float)
        ref = reference(t.trajectory, start)
        if t.type == "pose":
            rotation = np.array(task.target_rotation)

            def pose_ref(
                time: float, ref: Any = ref, rotation: Array = rotation
            ) -> tuple[Array, Array, Array]:
                x, xd, xdd = ref(time)
                m = np.eye(4)
                m[:3, :3], m[:3, 3] = rotation, x
                return m, np.concatenate([xd, np.zeros(3)]), np.concatenate([xdd, np.zeros(3)])

            task.follow(pose_ref)
        else:
            task.follow(ref)
    return task


def build_inverse(controller: Mapping[str, Any], name: str) -> Any:
    """The inverse policy ``name`` with the controller table's parameters."""
    from taskprio.inverses import Damped, LowIsotropic, Pinv, VariableDamping

    if name == "pinv":
        return Pinv()
    if name == "dls":
        return Damped(damping=controller["damping"])
    if name == "variable_damping":
        return VariableDamping(eps=controller["eps"], lambda_max=controller["lambda_max"])
    return LowIsotropic(
        eps=controller["eps"], lambda_max=controller["lambda_max"], beta=controller["beta"]
    )


def build_stack(
    spec: ScenarioSpec,
    robot: Robot,
    controller: Mapping[str, Any],
    simulation: Mapping[str, Any],
) -> tuple[PeriodStack, Array, list[list[Any]]]:
    """The stack of a file's levels, its q0 (:func:`initial_configuration`) and its tasks."""
    q0 = initial_configuration(spec, robot)
    obstacles = build_obstacles(spec)
    built = [[build_task(t, robot, q0, obstacles) for t in level.tasks] for level in spec.levels]
    stack = PeriodStack(
        built,
        dt=simulation["dt"],
        method=controller["method"],
        inverse=build_inverse(controller, controller["inverse"]),
        projector=controller["projector"],
    )
    robot.update(q0)
    return stack, q0, built


def initial_configuration(spec: ScenarioSpec, robot: Robot) -> Array:
    """The run's q0: ``[robot] q0``, or the neutral configuration with ``[robot] pose``.

    A whole-body file's robot is then lowered (or raised) so that its lowest contact point
    is on the floor, z = 0.
    """
    q0 = np.asarray(spec.q0, dtype=float) if spec.q0 is not None else robot.neutral()
    for joint, angle in spec.pose.items():
        q0[robot.joint_q_index(joint)] = angle
    if spec.contacts:
        robot.update(q0)
        lowest = min(
            float(
                (
                    np.asarray(c.points) @ np.asarray(robot.frame_rotation(c.frame)).T
                    + robot.frame_position(c.frame)
                )[:, 2].min()
            )
            for c in spec.contacts
        )
        q0[2] -= lowest
    robot.update(q0)
    return q0
