r"""The user-facing stack of priority levels.

A :class:`Stack` holds levels, highest priority first; each level holds one or more tasks
whose rows are stacked. Per tick it evaluates the tasks on the cached robot state, builds
:math:`(J_k, b_k)` per level and calls the pure resolvers of :mod:`taskprio.hierarchy`.

Set-based tasks (:class:`taskprio.tasks.JointLimitTask`) contribute rows only when active:
the stack first solves without them, activates the guarded joints that the solution would
drive out of their band, and solves again (at most once per guarded joint; Moe et al. 2016).
A level left with no rows is skipped by the resolver; its diagnostics read
``sigma_min = inf`` (no direction to lose), ``damping = 0``, ``rank = 0`` and an empty
residual.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from taskprio.errors import TaskprioError, UnknownNameError
from taskprio.hierarchy import (
    AccelerationResult,
    LevelDiagnostics,
    TorqueResult,
    VelocityResult,
    resolve_acceleration,
    resolve_velocity,
)
from taskprio.hierarchy.torque import resolve_torque
from taskprio.hierarchy.velocity import METHODS, PROJECTORS, InverseSpec, _policies
from taskprio.robot import Robot
from taskprio.tasks.base import Task, TaskTerms
from taskprio.tasks.joint import JointLimitTask

Array = NDArray[np.float64]

#: Tolerance [rad/s or rad/s^2] by which a guarded joint may exceed its band target before its
#: row is activated (round-off of the resolver).
ACTIVATION_TOL = 1e-9


@dataclass(frozen=True)
class StackVelocityResult(VelocityResult):
    """:class:`VelocityResult` with one entry per stack level and the task errors.

    Attributes:
        errors: per level, the stacked task errors e = x_d - x (empty when inactive).
    """

    errors: tuple[Array, ...] = ()

    @property
    def error_norms(self) -> Array:
        """Norm of each level's error (0.0 for an inactive level), shape (L,)."""
        return np.array([float(np.linalg.norm(e)) for e in self.errors])


@dataclass(frozen=True)
class StackTorqueResult(TorqueResult):
    """:class:`TorqueResult` with one entry per stack level and the task errors."""

    errors: tuple[Array, ...] = ()

    @property
    def error_norms(self) -> Array:
        """Norm of each level's error (0.0 for an inactive level), shape (L,)."""
        return np.array([float(np.linalg.norm(e)) for e in self.errors])


@dataclass(frozen=True)
class StackAccelerationResult(AccelerationResult):
    """:class:`AccelerationResult` with one entry per stack level and the task errors."""

    errors: tuple[Array, ...] = ()

    @property
    def error_norms(self) -> Array:
        """Norm of each level's error (0.0 for an inactive level), shape (L,)."""
        return np.array([float(np.linalg.norm(e)) for e in self.errors])


_INACTIVE = LevelDiagnostics(math.inf, 0.0, 0, np.zeros(0))


class Stack:
    """Priority levels of tasks.

    Args:
        levels: highest priority first; each entry a task or a sequence of tasks.
        method: ``"nakamura"`` or ``"chiaverini"`` (see :mod:`taskprio.hierarchy.velocity`).
        inverse: ``"pinv"``, a policy, or one per level.
        projector: ``"exact"`` or ``"damped"``.
    """

    def __init__(
        self,
        levels: Iterable[Task | Sequence[Task]] = (),
        *,
        method: str = "nakamura",
        inverse: InverseSpec | Sequence[InverseSpec] = "pinv",
        projector: str = "exact",
    ) -> None:
        self._levels: list[list[Task]] = []
        for level in levels:
            tasks = [level] if isinstance(level, Task) else list(level)
            self.add_level(tasks)
        self.method = method
        self.inverse = inverse
        self.projector = projector

    # ----------------------------------------------------------------- settings
    @property
    def method(self) -> str:
        """Resolution method."""
        return self._method

    @method.setter
    def method(self, value: str) -> None:
        if value not in METHODS:
            raise TaskprioError(f"method {value!r} unknown; methods are: {', '.join(METHODS)}")
        self._method = value

    @property
    def projector(self) -> str:
        """Projector kind."""
        return self._projector

    @projector.setter
    def projector(self, value: str) -> None:
        if value not in PROJECTORS:
            raise TaskprioError(
                f"projector {value!r} unknown; projectors are: {', '.join(PROJECTORS)}"
            )
        self._projector = value

    @property
    def inverse(self) -> InverseSpec | Sequence[InverseSpec]:
        """Inverse policy, one for all levels or one per level."""
        return self._inverse

    @inverse.setter
    def inverse(self, value: InverseSpec | Sequence[InverseSpec]) -> None:
        if not isinstance(value, str) and isinstance(value, Sequence):
            _policies(value, len(value))
        else:
            _policies(value, 1)
        self._inverse = value

    # ----------------------------------------------------------------- structure
    @property
    def levels(self) -> list[list[Task]]:
        """The levels (copies of the lists; the tasks themselves are shared)."""
        return [list(level) for level in self._levels]

    @property
    def tasks(self) -> list[Task]:
        """All tasks, highest priority first."""
        return [t for level in self._levels for t in level]

    @property
    def level_names(self) -> list[str]:
        """One name per level: its tasks' names joined by '+'."""
        return ["+".join(t.name for t in level) for level in self._levels]

    def __len__(self) -> int:
        return len(self._levels)

    def add_level(self, tasks: Task | Sequence[Task], index: int | None = None) -> None:
        """Insert a level at ``index`` (default: lowest priority)."""
        new = [tasks] if isinstance(tasks, Task) else list(tasks)
        if not new:
            raise TaskprioError("a level needs at least one task")
        names = {t.name for t in self.tasks}
        for t in new:
            if not isinstance(t, Task):
                raise TaskprioError(f"levels hold Task objects, got {type(t).__name__}")
            if t.name in names:
                raise TaskprioError(f"task name {t.name!r} is already in the stack")
            names.add(t.name)
        self._levels.insert(len(self._levels) if index is None else index, new)

    def add(self, task: Task, level: int | None = None) -> None:
        """Add a task to an existing level, or as a new lowest level when ``level`` is None."""
        if level is None:
            self.add_level([task])
            return
        if not 0 <= level < len(self._levels):
            raise TaskprioError(f"level {level} out of range 0..{len(self._levels) - 1}")
        if task.name in {t.name for t in self.tasks}:
            raise TaskprioError(f"task name {task.name!r} is already in the stack")
        self._levels[level].append(task)

    def remove(self, name: str) -> Task:
        """Remove a task by name (an emptied level disappears) and return it."""
        for level in self._levels:
            for t in level:
                if t.name == name:
                    level.remove(t)
                    if not level:
                        self._levels.remove(level)
                    return t
        raise UnknownNameError("task", name, [t.name for t in self.tasks])

    def task(self, name: str) -> Task:
        """The task called ``name``."""
        for t in self.tasks:
            if t.name == name:
                return t
        raise UnknownNameError("task", name, [t.name for t in self.tasks])

    def __getitem__(self, name: str) -> Task:
        return self.task(name)

    def check(self, robot: Robot) -> None:
        """Raise early if a task names a frame or joint the robot lacks."""
        for t in self.tasks:
            check = getattr(t, "check", None)
            if check is not None:
                check(robot)

    def update_references(self, t: float) -> None:
        """Sample every task's followed reference at time t [s]."""
        for task in self.tasks:
            task.update_reference(t)

    # ----------------------------------------------------------------- assembly
    def _assemble(
        self, robot: Robot, acceleration: bool
    ) -> tuple[list[tuple[Array, Array]], list[int], list[Array]]:
        """(J_k, b_k) of the non-empty levels, their stack indices, and every level's errors."""
        if not self._levels:
            raise TaskprioError("the stack is empty: add at least one level")
        mats: list[tuple[Array, Array]] = []
        index: list[int] = []
        errors: list[Array] = []
        v = robot.v
        for k, level in enumerate(self._levels):
            terms: list[TaskTerms] = [t.evaluate(robot) for t in level]
            targets = [
                t.acceleration_target(tt, v) if acceleration else t.velocity_target(tt)
                for t, tt in zip(level, terms)
            ]
            e = np.concatenate([tt.error for tt in terms])
            errors.append(e)
            if e.size == 0:
                continue
            mats.append((np.vstack([tt.jacobian for tt in terms]), np.concatenate(targets)))
            index.append(k)
        return mats, index, errors

    def _level_inverse(self, index: list[int]) -> InverseSpec | list[InverseSpec]:
        inv = self._inverse
        if not isinstance(inv, str) and isinstance(inv, Sequence):
            if len(inv) != len(self._levels):
                raise TaskprioError(
                    f"inverse has {len(inv)} entries for {len(self._levels)} levels"
                )
            return [inv[k] for k in index]
        return inv

    def _solve(
        self,
        robot: Robot,
        acceleration: bool,
        solve: Callable[[list[tuple[Array, Array]], list[int]], tuple[Array, Any]],
        empty: Callable[[], tuple[Array, Any]],
    ) -> tuple[Any, tuple[LevelDiagnostics, ...], list[Array]]:
        """Assemble, solve and re-solve while set-based rows activate (at most once each).

        ``solve(mats, index)`` returns (the joint velocity or acceleration the activation test
        reads, the resolver's result); ``empty()`` does so for a stack with no active rows.
        """
        limit_tasks = [t for t in self.tasks if isinstance(t, JointLimitTask)]
        for t in limit_tasks:
            t.set_active(np.zeros_like(t.active))
        guarded = sum(t.active.size for t in limit_tasks)
        for _ in range(guarded + 1):
            mats, index, errors = self._assemble(robot, acceleration)
            x, res = solve(mats, index) if mats else empty()
            if not self._activate(robot, limit_tasks, x, acceleration):
                break
        full = [_INACTIVE] * len(self._levels)
        for k, d in zip(index, res.levels if mats else ()):
            full[k] = d
        return res, tuple(full), errors

    @staticmethod
    def _activate(robot: Robot, tasks: list[JointLimitTask], x: Array, acceleration: bool) -> bool:
        """Activate guarded joints that ``x`` drives outward; True if the active set grew."""
        grew = False
        v = robot.v
        for t in tasks:
            cand = t.candidates(robot)
            if not cand.any():
                continue
            before: NDArray[np.bool_] = t.active
            t.set_active(cand)
            terms = t.evaluate(robot)
            target = t.acceleration_target(terms, v) if acceleration else t.velocity_target(terms)
            rows = np.flatnonzero(cand)
            sign = t.outward(robot)[rows]
            moving = sign * (x[t.guarded_v_indices[rows]] - target) > ACTIVATION_TOL
            after: NDArray[np.bool_] = before.copy()
            after[rows[moving]] = True
            t.set_active(after)
            grew = grew or bool(np.any(after & ~before))
        return grew

    # ----------------------------------------------------------------- public solves
    def velocity(self, robot: Robot, *, weight: ArrayLike | None = None) -> StackVelocityResult:
        r"""Joint velocity for the stack at the robot's cached state (velocity targets
        :math:`\dot x_d + K_p e`); ``weight`` (SPD) makes every inverse the weighted one."""

        def solve(mats: list[tuple[Array, Array]], index: list[int]) -> tuple[Array, Any]:
            res = resolve_velocity(
                mats,
                method=self._method,
                inverse=self._level_inverse(index),
                projector=self._projector,
                weight=weight,
            )
            return res.qdot, res

        def empty() -> tuple[Array, Any]:
            return np.zeros(robot.nv), VelocityResult(np.zeros(robot.nv), ())

        res, diags, errors = self._solve(robot, False, solve, empty)
        return StackVelocityResult(res.qdot, diags, tuple(errors))

    def acceleration(
        self, robot: Robot, *, weight: ArrayLike | None = None
    ) -> StackAccelerationResult:
        r"""Joint acceleration for the stack (targets :math:`\ddot x^* - \dot J v`);
        ``weight`` (e.g. ``robot.mass_matrix``) makes every inverse the weighted one."""

        def solve(mats: list[tuple[Array, Array]], index: list[int]) -> tuple[Array, Any]:
            res = resolve_acceleration(
                mats,
                method=self._method,
                inverse=self._level_inverse(index),
                projector=self._projector,
                weight=weight,
            )
            return res.qddot, res

        def empty() -> tuple[Array, Any]:
            return np.zeros(robot.nv), AccelerationResult(np.zeros(robot.nv), ())

        res, diags, errors = self._solve(robot, True, solve, empty)
        return StackAccelerationResult(res.qddot, diags, tuple(errors))

    def torque(self, robot: Robot) -> StackTorqueResult:
        r"""Joint torques for the stack with the robot's cached M(q) and h(q, v).

        The acceleration targets go through :func:`taskprio.hierarchy.resolve_torque`: every
        feasible level gets :math:`J_k \ddot q = a_k`, lower levels act through dynamically
        consistent null spaces (Khatib 2004, Sentis 2005). That recursion is Nakamura's with
        exact projectors in the :math:`M^{-1}` metric: a stack set to ``method="chiaverini"``
        or ``projector="damped"`` is refused rather than solved another way.

        Raises:
            TaskprioError: such a stack, an empty stack, a robot without masses.
        """
        if self._method != "nakamura" or self._projector != "exact":
            raise TaskprioError(
                "stack.torque resolves the dynamically consistent recursion (method "
                f"'nakamura', projector 'exact'); this stack has method {self._method!r} and "
                f"projector {self._projector!r}"
            )
        M, h = robot.mass_matrix, robot.nonlinear_effects

        def solve(mats: list[tuple[Array, Array]], index: list[int]) -> tuple[Array, Any]:
            res = resolve_torque(mats, mass_matrix=M, bias=h, inverse=self._level_inverse(index))
            return res.qddot, res

        def empty() -> tuple[Array, Any]:
            return np.zeros(robot.nv), TorqueResult(h.copy(), np.zeros(robot.nv), ())

        res, diags, errors = self._solve(robot, True, solve, empty)
        return StackTorqueResult(res.tau, res.qddot, diags, tuple(errors))
