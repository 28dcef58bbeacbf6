r"""Benchmark scenarios: one robot, one stack of tasks, one start state each.

A velocity row is a :class:`Scenario`: its tasks are described by :class:`TaskSpec`, so that
the same tasks can be given to the peers (pink, mink) as weighted costs (a strict level of
ours is a cost of weight :data:`PEER_COSTS` there, decreasing with the priority). A torque
row is a :class:`TorqueScenario` (no peer). Every row has a twin named ``<row> +limits``
(:meth:`Scenario.with_limits`, :meth:`TorqueScenario.with_limits`) whose stack has
``JointLimitTask("limits", robot, band=0.1)`` as its first level (:func:`limit_task`). The
Panda, Talos and G1 velocity rows have a second twin ``<row> +hard limits``
(:meth:`Scenario.with_hard_limits`): hard position and velocity limits as one inequality
level on top (:func:`hard_limit_tasks`), solved as a strict hierarchy by
:func:`taskprio.hierarchy.resolve_hqp`. ``panda collision`` (:func:`panda_collision`) puts
:class:`~taskprio.tasks.CollisionAvoidance` on 3 pairs (hand and link 5 against a table box
and a pole capsule) on top of the Panda's pose > elbow > posture.

This module builds no peer: the MuJoCo twin a scenario names for mink is built by
:mod:`taskprio.bench.twins`, and :mod:`taskprio.bench.peers` reads the scenarios.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, Self

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from taskprio.bench.twins import mjcf_from_example_robot, mjcf_snake
from taskprio.models import snake
from taskprio.robot import Robot
from taskprio.stack import Stack
from taskprio.tasks import (
    ComTask,
    FrameTask,
    JointLimitTask,
    JointPositionLimits,
    JointVelocityLimits,
    OrientationTask,
    PositionTask,
    PostureTask,
    Task,
)
from taskprio.tasks.collision import CollisionAvoidance, Obstacle

Array = NDArray[np.float64]

#: Time step of the integrated tick [s].
DT = 1e-3

#: Snake sizes of the scaling rows.
SNAKE_SIZES = (7, 14, 28, 56, 112)

#: Width of the joint-limit safety band of the ``+limits`` rows [rad or m].
LIMIT_BAND = 0.1

#: Suffix of the name of a row with the joint-limit level on top.
LIMITS_SUFFIX = " +limits"

#: Suffix of the name of a row with hard position and velocity limits on top.
HARD_LIMITS_SUFFIX = " +hard limits"

#: Position-limit gain of the ``+hard limits`` rows, on every side: the fraction of the
#: distance to a limit one step may cover (pink's default; mink's ConfigurationLimit gets the
#: same instead of its 0.95).
HARD_LIMIT_GAIN = 0.5

#: Peer cost of a level: strict priorities approximated by weights 1, 1e-1, 1e-2, 1e-3.
PEER_COSTS = (1.0, 1e-1, 1e-2, 1e-3)


def limit_task(robot: Robot) -> JointLimitTask:
    """The set-based joint-limit task of the ``+limits`` rows (every finite limit guarded)."""
    return JointLimitTask("limits", robot, band=LIMIT_BAND)


def hard_limit_tasks(robot: Robot) -> list[Task]:
    """The top level of the ``+hard limits`` rows, as bounds on v.

    Position limits at gain :data:`HARD_LIMIT_GAIN` and the model's velocity limits.
    """
    return [JointPositionLimits(robot, gain=HARD_LIMIT_GAIN), JointVelocityLimits(robot)]  # type: ignore[list-item]


@dataclass(frozen=True)
class CollisionSpec:
    r"""Collision pairs of a row, the same for every side.

    Attributes:
        pairs: (robot frame, obstacle) names; each frame carries one collision geometry.
        obstacles: the static obstacles (also added to the peers' models).
        d_safe: distance never to go below [m].
        d_influence: distance below which a pair's row binds [m].
        gain: approach speed allowed at ``d_influence`` [m/s] (our velocity damper
            :math:`\dot d \ge -\xi (d - d_s)/(d_i - d_s)`; the peers get the same rate
            :math:`\xi/(d_i - d_s)`, see :mod:`taskprio.bench.peers`).
    """

    pairs: tuple[tuple[str, str], ...]
    obstacles: tuple[Obstacle, ...]
    d_safe: float
    d_influence: float
    gain: float

    def task(self) -> CollisionAvoidance:
        """Our collision-avoidance task on these pairs (a fresh object)."""
        return CollisionAvoidance(
            self.pairs, self.d_safe, self.d_influence, self.gain, obstacles=self.obstacles
        )


@dataclass(frozen=True)
class TaskSpec:
    """A task described independently of the library that implements it.

    Attributes:
        kind: ``"pose"`` (6-D frame), ``"position"`` (3-D frame origin), ``"com"`` or
            ``"posture"``.
        frame: frame name (pose, position); the MuJoCo body or site has the same name.
        level: priority level (0 highest); the peers weight it by ``PEER_COSTS[level]``.
        target_position: world position [m] (pose, position, com).
        target_rotation: world rotation (pose).
    """

    kind: str
    frame: str = ""
    level: int = 0
    target_position: Array = field(default_factory=lambda: np.zeros(3))
    target_rotation: Array = field(default_factory=lambda: np.eye(3))


class _Twinned:
    """What a row and its ``+limits`` twin share: the name, the twin, the stack."""

    base_name: str
    robot: Robot
    limits: bool
    #: The row has hard position and velocity limits on top (velocity rows only).
    hard_limits: bool = False
    #: Collision pairs whose avoidance is the top level (velocity rows only).
    collision: CollisionSpec | None = None

    @property
    def name(self) -> str:
        """Row name (``<base_name> +limits`` or ``+hard limits`` for a row with limits)."""
        if self.hard_limits:
            return self.base_name + HARD_LIMITS_SUFFIX
        return self.base_name + (LIMITS_SUFFIX if self.limits else "")

    def with_limits(self) -> Self:
        """The same row with the joint-limit level on top (the robot is shared)."""
        return replace(self, limits=True)  # type: ignore[type-var]

    def task_levels(self) -> list[list[Task]]:
        """Fresh task objects of the row without limits, one list per level."""
        raise NotImplementedError

    def levels(self) -> list[list[Task]]:
        """Fresh task objects, one list per level, highest priority first.

        The joint-limit level comes first in a ``+limits`` row, the hard limits in a
        ``+hard limits`` row, the collision avoidance in a collision row.
        """
        out = self.task_levels()
        if self.collision is not None:
            out = [[self.collision.task()], *out]  # type: ignore[list-item]
        if self.hard_limits:
            return [hard_limit_tasks(self.robot), *out]
        return [[limit_task(self.robot)], *out] if self.limits else out

    def stack(self, backend: str = "auto") -> Stack:
        """The row's stack on ``backend`` (fresh tasks each call)."""
        return Stack(self.levels(), backend=backend)

    @property
    def bounded(self) -> bool:
        """The stack holds bound tasks (solved by resolve_hqp, which needs the period)."""
        return self.hard_limits or self.collision is not None


@dataclass(frozen=True)
class Scenario(_Twinned):
    """A velocity-level row: robot, start configuration and tasks.

    Attributes:
        base_name: row name without the limits suffix.
        robot: our robot model.
        q0: start configuration (Pinocchio order).
        tasks: the task specifications, highest priority first.
        twin: builder of the MuJoCo model for mink (None: mink is not run on this row).
        limits: the stack has the joint-limit level on top, the peers their configuration
            limits.
        hard_limits: the stack has hard position and velocity limits on top
            (:func:`hard_limit_tasks`), the peers their configuration and velocity limits
            with the same gain and bounds.
        collision: the stack has collision avoidance on these pairs on top, the peers
            theirs on the same pairs.
        hard_twin: the row has a ``+hard limits`` twin in the run.
    """

    base_name: str
    robot: Robot
    q0: Array
    tasks: tuple[TaskSpec, ...]
    twin: Callable[[], Any] | None = None
    limits: bool = False
    hard_limits: bool = False
    collision: CollisionSpec | None = None
    hard_twin: bool = False

    def with_hard_limits(self) -> Scenario:
        """The same row with hard position and velocity limits on top (the robot is shared)."""
        return replace(self, hard_limits=True, limits=True)

    def task_levels(self) -> list[list[Task]]:
        """Our tasks of the specifications, one list per ``level`` value (fresh objects)."""
        by_level: dict[int, list[Task]] = {}
        for i, spec in enumerate(self.tasks):
            by_level.setdefault(spec.level, []).append(_our_task(spec, i, self.q0))
        return [by_level[k] for k in sorted(by_level)]


def _our_task(spec: TaskSpec, i: int, q0: Array) -> Task:
    name = f"{spec.kind}{i}"
    if spec.kind == "pose":
        T = pin.SE3(spec.target_rotation, spec.target_position)
        return FrameTask(name, spec.frame, T, kp=1.0)
    if spec.kind == "position":
        return PositionTask(name, spec.frame, spec.target_position, kp=1.0)
    if spec.kind == "com":
        return ComTask(name, spec.target_position, kp=1.0)
    return PostureTask(name, q0, kp=0.1)


def _offset_targets(robot: Robot, q0: Array, specs: list[TaskSpec]) -> tuple[TaskSpec, ...]:
    """Targets a few cm from the start so that every level has work to do."""
    robot.update(q0)
    out = []
    for s in specs:
        if s.kind in ("pose", "position"):
            p = robot.frame_position(s.frame) + np.array([0.03, -0.02, 0.02])
            R = robot.frame_rotation(s.frame)
            out.append(TaskSpec(s.kind, s.frame, s.level, p, R))
        elif s.kind == "com":
            out.append(TaskSpec("com", "", s.level, robot.com + np.array([0.01, 0.0, -0.01])))
        else:
            out.append(s)
    return tuple(out)


def _panda_q0(robot: Robot) -> Array:
    q0 = robot.neutral()
    q0[:7] = [0.0, -0.4, 0.0, -2.0, 0.0, 1.6, 0.8]
    return q0


def panda(three_levels: bool) -> Scenario:
    """Panda (fixed base): hand pose > [elbow position >] posture."""
    robot = Robot.from_example_robot_data("panda")
    q0 = _panda_q0(robot)
    specs = [TaskSpec("pose", "panda_hand", 0)]
    if three_levels:
        specs.append(TaskSpec("position", "panda_link4", 1))
    specs.append(TaskSpec("posture", level=len(specs)))
    name = "panda pose>elbow>posture" if three_levels else "panda pose>posture"
    return Scenario(
        name,
        robot,
        q0,
        _offset_targets(robot, q0, specs),
        lambda: mjcf_from_example_robot("panda", floating=False),
        hard_twin=True,
    )


#: Distances and approach speed of the ``panda collision`` row: d_safe, d_influence [m] and
#: the speed allowed at d_influence [m/s].
COLLISION_D_SAFE, COLLISION_D_INFLUENCE, COLLISION_GAIN = 0.02, 0.10, 0.5


def panda_collision() -> Scenario:
    """Panda pose > elbow > posture under collision avoidance of 3 pairs.

    A table box 17 cm below the hand and a vertical pole capsule 18 cm beside it, both within
    the influence distance at the start: pairs (hand, table), (hand, pole), (link 5, pole).
    """
    base = panda(True)
    robot = base.robot
    robot.update(base.q0)
    hand = robot.frame_position("panda_hand")
    obstacles = (
        Obstacle("table", "box", (0.6, 0.8, 0.04), hand + np.array([0.0, 0.0, -0.17])),
        Obstacle("pole", "capsule", (0.03, 0.8), hand + np.array([0.0, 0.18, 0.0])),
    )
    spec = CollisionSpec(
        (("panda_hand", "table"), ("panda_hand", "pole"), ("panda_link5", "pole")),
        obstacles,
        COLLISION_D_SAFE,
        COLLISION_D_INFLUENCE,
        COLLISION_GAIN,
    )
    return replace(
        base,
        base_name="panda collision",
        twin=lambda: mjcf_from_example_robot("panda", floating=False, obstacles=obstacles),
        collision=spec,
        hard_twin=False,
    )


_HUMANOID_FEET = {
    "talos": ("left_sole_link", "right_sole_link"),
    "g1": ("left_ankle_roll_link", "right_ankle_roll_link"),
}


def humanoid(name: str) -> Scenario:
    """Talos or G1 (floating base): left foot 6-D > right foot 6-D > CoM > posture."""
    robot = Robot.from_example_robot_data(name)
    q0 = robot.neutral()
    q0[2] = 1.0
    left, right = _HUMANOID_FEET[name]
    specs = [
        TaskSpec("pose", left, 0),
        TaskSpec("pose", right, 1),
        TaskSpec("com", level=2),
        TaskSpec("posture", level=3),
    ]
    return Scenario(
        f"{name} lfoot>rfoot>com>posture",
        robot,
        q0,
        _offset_targets(robot, q0, specs),
        lambda: mjcf_from_example_robot(name, floating=True),
        hard_twin=True,
    )


def snake_row(n: int) -> Scenario:
    """Serial snake of n joints: tip pose > middle link position > posture."""
    robot = snake(n)
    q0 = robot.neutral()
    q0[:] = 0.3 * np.sin(np.arange(n))
    specs = [
        TaskSpec("pose", "ee", 0),
        TaskSpec("position", f"link{max(1, n // 2)}", 1),
        TaskSpec("posture", level=2),
    ]
    return Scenario(
        f"snake{n} 3 levels",
        robot,
        q0,
        _offset_targets(robot, q0, specs),
        lambda: mjcf_snake(n),
    )


def _snake_builder(n: int) -> Callable[[], Scenario]:
    return lambda: snake_row(n)


def all_scenarios(quick: bool) -> list[Callable[[], Scenario]]:
    """Builders of every velocity row without limits (``quick``: the snakes 7 and 14 only).

    Each row's ``+limits`` twin is :meth:`Scenario.with_limits`, its ``+hard limits`` twin
    (rows with ``hard_twin``) :meth:`Scenario.with_hard_limits`; ``panda collision`` is
    :func:`collision_scenarios`.
    """
    rows: list[Callable[[], Scenario]] = [
        lambda: panda(False),
        lambda: panda(True),
        lambda: humanoid("talos"),
        lambda: humanoid("g1"),
    ]
    sizes = SNAKE_SIZES[:2] if quick else SNAKE_SIZES
    rows += [_snake_builder(n) for n in sizes]
    return rows


def collision_scenarios() -> list[Callable[[], Scenario]]:
    """Builders of the collision rows (no twins)."""
    return [panda_collision]


@dataclass(frozen=True)
class TorqueScenario(_Twinned):
    """A torque-level row: ``Robot.update(q, v)`` + ``Stack.torque(robot)`` per tick.

    Attributes:
        base_name: row name without the limits suffix.
        robot: our robot model (with masses).
        q0, v0: start state.
        tasks: builder of fresh task objects, one per level, highest priority first.
        limits: the stack has the joint-limit level on top.
    """

    base_name: str
    robot: Robot
    q0: Array
    v0: Array
    tasks: Callable[[], list[Task]]
    limits: bool = False

    def task_levels(self) -> list[list[Task]]:
        """One level per task of ``tasks``, as fresh objects.

        Nakamura with exact projectors, what ``Stack.torque`` resolves.
        """
        return [[t] for t in self.tasks()]


def _pose_near(robot: Robot, frame: str, name: str, kp: float = 100.0) -> FrameTask:
    T = robot.frame_transform(frame)
    T.translation[:] += [0.03, -0.02, 0.02]
    return FrameTask(name, frame, T, kp=kp)


def _position_near(robot: Robot, frame: str, name: str, kp: float = 100.0) -> PositionTask:
    return PositionTask(
        name, frame, robot.frame_position(frame) + np.array([0.02, 0.01, -0.02]), kp=kp
    )


def panda_torque(levels: int) -> TorqueScenario:
    """Panda at torque level: OSC of the hand + posture (2 levels), or 4 levels.

    The 4 levels are hand position > hand orientation > elbow position > posture.
    """
    robot = Robot.from_example_robot_data("panda")
    q0 = _panda_q0(robot)
    v0 = 0.1 * np.sin(np.arange(robot.nv))
    robot.update(q0)

    def tasks() -> list[Task]:
        robot.update(q0)
        posture = PostureTask("posture", q0, kp=10.0)
        if levels == 2:
            return [_pose_near(robot, "panda_hand", "osc"), posture]
        R = robot.frame_rotation("panda_hand")
        return [
            _position_near(robot, "panda_hand", "hand"),
            OrientationTask("hand_R", "panda_hand", R, kp=100.0),
            _position_near(robot, "panda_link4", "elbow"),
            posture,
        ]

    name = "panda torque osc+posture" if levels == 2 else "panda torque 4 levels"
    return TorqueScenario(name, robot, q0, v0, tasks)


def talos_torque() -> TorqueScenario:
    """Talos, fixed base: left foot 6-D > right foot 6-D > left gripper position > posture."""
    robot = Robot.from_example_robot_data("talos", floating_base=False)
    q0 = robot.neutral()
    v0 = 0.1 * np.sin(np.arange(robot.nv))

    def tasks() -> list[Task]:
        robot.update(q0)
        return [
            _pose_near(robot, "left_sole_link", "lfoot"),
            _pose_near(robot, "right_sole_link", "rfoot"),
            _position_near(robot, "gripper_left_base_link", "lhand"),
            PostureTask("posture", q0, kp=10.0),
        ]

    return TorqueScenario("talos fixed torque 4 levels", robot, q0, v0, tasks)


def torque_scenarios() -> list[Callable[[], TorqueScenario]]:
    """Builders of the torque-level rows without limits (each has a ``+limits`` twin)."""
    return [lambda: panda_torque(2), lambda: panda_torque(4), talos_torque]
