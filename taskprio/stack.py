r"""The user-facing stack of priority levels.

A :class:`Stack` holds levels, highest priority first; each level holds one or more tasks
whose rows are stacked. :meth:`Stack.build` evaluates the tasks on the cached robot state and
returns a frozen :class:`~taskprio.hierarchy.Problem` (stacked J, targets, sizes, the rows of
each task, errors, policies, method, projector, weight, set-based rows);
:func:`taskprio.hierarchy.resolve` solves it on the stack's ``backend``. For a velocity-level
stack of built-in tasks, :meth:`Stack.velocity` runs the compiled tick of
:mod:`taskprio.compiled` instead: one numba call that writes the rows and resolves them; a
torque-level stack of frame, posture and joint tasks, :meth:`Stack.torque` likewise.

Set-based tasks (:class:`taskprio.tasks.JointLimitTask`) contribute candidate rows: every
guarded joint inside its safety band. The engine keeps a candidate only when the solution
without it would drive the joint outward (Moe et al. 2016), re-solving inside the same call
after each growth of the active set. A level left with no active rows is skipped; its
diagnostics read ``sigma_min = inf`` (no direction to lose), ``damping = 0``, ``rank = 0``
and an empty residual.

Levels may also hold bound tasks (:class:`BoundTask`: limits, collision avoidance,
:class:`~taskprio.tasks.Bounded` outputs). A stack with one is solved at every level
(:meth:`Stack.velocity`, :meth:`Stack.acceleration`, :meth:`Stack.torque`) as a strict
hierarchy of inequalities by :func:`taskprio.hierarchy.resolve_hqp`: each level's task rows
as equalities and its bound tasks' rows (:func:`bound_rows`) as bounds, warm-started from the
previous tick's active sets.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection, Iterable, Sequence
from dataclasses import FrozenInstanceError, dataclass
from itertools import accumulate
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_matrix, as_spd, positive
from taskprio.batch import StackVelocityBatchResult, stack_velocity_batch
from taskprio.compiled import Program, RowWriter
from taskprio.errors import TaskprioError, UnknownNameError
from taskprio.hierarchy import (
    AccelerationResult,
    HQPResult,
    HQPWarmStart,
    LevelDiagnostics,
    Problem,
    Solution,
    TorqueResult,
    VelocityResult,
    resolve,
)
from taskprio.hierarchy.hqp import resolve_hqp_stacked
from taskprio.hierarchy.problem import check_backend, check_method
from taskprio.hierarchy.solve import cholesky
from taskprio.hierarchy.torque import torque_result
from taskprio.inverses import InversePolicy, InverseSpec, as_policies
from taskprio.robot import Robot
from taskprio.tasks.base import Task, TaskTerms

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


@runtime_checkable
class BoundTask(Protocol):
    r"""A task given as bounds ``lower <= J x <= upper`` on x rather than as a target.

    ``bounds`` gives rows on x = v (joint velocity), or on x = :math:`\dot v` when the
    object's ``variable`` attribute is ``"acceleration"`` (:class:`~taskprio.tasks.TorqueLimits`).
    An optional ``acceleration_bounds(robot, *, dt)`` gives its own rows on :math:`\dot v`
    (:class:`~taskprio.tasks.Bounded`); see :func:`bound_rows` for the rest. The limit,
    collision and bounded tasks of :mod:`taskprio.tasks` are such tasks.
    """

    def bounds(self, robot: Robot, *, dt: float) -> tuple[Array, Array, Array]:
        """(J (m, nv), lower (m,), upper (m,)) at the robot's cached state, for period dt [s]."""
        ...


def _is_bound(item: object) -> bool:
    return not isinstance(item, Task) and isinstance(item, BoundTask)


def bound_rows(
    task: BoundTask, robot: Robot, dt: float, *, acceleration: bool
) -> tuple[Array, Array, Array]:
    r"""The rows (J, lower, upper) of a bound task: on x = v, or on :math:`\dot v`.

    With ``acceleration`` the rows are on :math:`\dot v`.

    At acceleration level a task with ``acceleration_bounds`` gives those rows and a task
    whose ``variable`` is ``"acceleration"`` its ``bounds``; any other task's velocity rows
    :math:`l \le J v \le u` are asked of the velocity one step later,
    :math:`v^+ = v + \dot v\,dt` (the semi-implicit Euler step of the plants):

    .. math:: (l - J v)/dt \le J \dot v \le (u - J v)/dt,

    exact for constant J (joint position, velocity and acceleration limits), first order for
    collision rows (the drift :math:`\dot J v` is left out).

    Raises:
        TaskprioError: a bound on :math:`\dot v` asked for at velocity level.
    """
    on_acceleration = getattr(task, "variable", "velocity") == "acceleration"
    if not acceleration:
        if on_acceleration:
            raise TaskprioError(
                f"{type(task).__name__} bounds joint accelerations: solve the stack with "
                "stack.acceleration(robot, dt=...) or stack.torque(robot, dt=...)"
            )
        return task.bounds(robot, dt=dt)
    if on_acceleration:
        return task.bounds(robot, dt=dt)
    own = getattr(task, "acceleration_bounds", None)
    if own is not None:
        got: tuple[Array, Array, Array] = own(robot, dt=dt)
        return got
    J, lo, hi = task.bounds(robot, dt=dt)
    Jv = J @ robot.v
    return J, (lo - Jv) / dt, (hi - Jv) / dt


class _LevelErrors:
    """The ``error_norms`` of a stack result (its dataclass holds ``errors``)."""

    errors: tuple[Array, ...]

    @property
    def error_norms(self) -> Array:
        """Norm of each level's error (0.0 for an inactive level), shape (L,)."""
        return np.array([math.sqrt(float(e.dot(e))) for e in self.errors])

    @property
    def sigma_mins(self) -> Array:
        """Per level, the smallest kept singular value of its diagnostics, shape (L,)."""
        return np.array([d.sigma_min for d in self.levels])  # type: ignore[attr-defined]

    @property
    def dampings(self) -> Array:
        """Per level, the damping factor of its diagnostics, shape (L,)."""
        return np.array([d.damping for d in self.levels])  # type: ignore[attr-defined]


@dataclass(frozen=True)
class StackVelocityResult(_LevelErrors, VelocityResult):
    """:class:`VelocityResult` with one entry per stack level and the task errors.

    Attributes:
        errors: per level, the stacked task errors e = x_d - x (empty when inactive).
    """

    errors: tuple[Array, ...] = ()


@dataclass(frozen=True)
class StackAccelerationResult(_LevelErrors, AccelerationResult):
    """:class:`AccelerationResult` with one entry per stack level and the task errors."""

    errors: tuple[Array, ...] = ()


@dataclass(frozen=True)
class StackTorqueResult(_LevelErrors, TorqueResult):
    """:class:`TorqueResult` with one entry per stack level and the task errors."""

    errors: tuple[Array, ...] = ()


class _Frozen:
    """A result whose fields live in its ``__dict__``, some decoded on first read: no assignment."""

    def _once(self, key: str, build: Callable[[], Any]) -> Any:
        """``__dict__[key]``, built by ``build`` on first read."""
        d = self.__dict__
        got = d.get(key)
        if got is None:
            got = d[key] = build()
        return got

    def __setattr__(self, name: str, value: object) -> None:
        raise FrozenInstanceError(f"cannot assign to field {name!r}")

    def __delattr__(self, name: str) -> None:
        raise FrozenInstanceError(f"cannot delete field {name!r}")


class _CompiledOutput(_Frozen):
    """The lazy per-level decode of a compiled tick's output (see :mod:`taskprio.compiled`).

    ``raw`` = (out, n, offs), out = [x (n), diag (3 L), residuals (M), errors (M), active (M),
    ...]: the per-level diagnostics and errors (over the active rows) are built on first read;
    without ``raw`` the result holds the ``levels`` and ``errors`` it was given (as
    :func:`dataclasses.replace` passes them).
    """

    def _parts(
        self,
    ) -> tuple[Array, Array, Array, NDArray[np.bool_], list[int], bool]:
        """The kernel's output decoded once per result.

        (diag (L, 3), residuals (M,), errors (M,), active rows (M,), level row offsets,
        whether every row is active).
        """
        d = self.__dict__
        got: tuple[Array, Array, Array, NDArray[np.bool_], list[int], bool] | None = d.get(
            "_decoded"
        )
        if got is None:
            out, n, offs = d["_raw"]
            L, M = len(offs) - 1, int(offs[-1])
            o = n + 3 * L
            act = out[o + 2 * M : o + 3 * M] != 0.0
            got = (
                out[n:o].reshape(L, 3),
                out[o : o + M],
                out[o + M : o + 2 * M],
                act,
                offs.tolist(),
                bool(act.all()),
            )
            d["_decoded"] = got
        return got

    @property
    def sigma_mins(self) -> Array:
        """Per level, the smallest kept singular value, read from the kernel's output."""
        if self.__dict__["_raw"] is None:
            return super().sigma_mins  # type: ignore[misc]
        return self._parts()[0][:, 0].copy()

    @property
    def dampings(self) -> Array:
        """Per level, the damping factor, read from the kernel's output."""
        if self.__dict__["_raw"] is None:
            return super().dampings  # type: ignore[misc]
        return self._parts()[0][:, 1].copy()

    @property
    def levels(self) -> tuple[LevelDiagnostics, ...]:
        """Per level, its diagnostics (decoded from the kernel's output on first read)."""
        got = self.__dict__.get("_levels")
        if got is None:
            diag, res, _, act, offs, every = self._parts()
            got = tuple(
                LevelDiagnostics(d[0], d[1], int(d[2]), _rows(res, act, offs, k, every))
                for k, d in enumerate(diag.tolist())
            )
            self.__dict__["_levels"] = got
        return got

    @property
    def errors(self) -> tuple[Array, ...]:
        """Per level, the task errors of its active rows (decoded on first read)."""
        got = self.__dict__.get("_errors")
        if got is None:
            _, _, errs, act, offs, every = self._parts()
            got = tuple(_rows(errs, act, offs, k, every) for k in range(len(offs) - 1))
            self.__dict__["_errors"] = got
        return got


class CompiledVelocityResult(_CompiledOutput, StackVelocityResult):  # type: ignore[override]
    """A :class:`StackVelocityResult` of the compiled tick (:mod:`taskprio.compiled`).

    It is read from the kernel's output ``raw`` = (out, n, offs), out = [qdot (n), diag (3 L),
    residuals (M), errors (M), active (M)]: its per-level diagnostics and errors (over the
    active rows) are built on first read. Given ``levels``, ``backend``, ``handed_over`` and
    ``errors`` (as :func:`dataclasses.replace` passes them) it holds those.
    """

    def __init__(
        self,
        qdot: Array,
        *fields: Any,
        raw: tuple[Array, int, IntArray] | None = None,
        **named: Any,
    ) -> None:
        self.__dict__["qdot"] = qdot
        _hold(self, raw, *fields, **named)


class CompiledTorqueResult(_CompiledOutput, StackTorqueResult):  # type: ignore[override]
    r"""A :class:`StackTorqueResult` of the compiled torque tick (:mod:`taskprio.compiled`).

    ``raw`` as for :class:`CompiledVelocityResult`, with qddot first and tau after the active
    rows; its per-level diagnostics (residuals :math:`J_k \ddot q - a_k`) and errors are
    built on first read; the other fields as for :class:`CompiledVelocityResult`.
    """

    def __init__(
        self,
        tau: Array,
        qddot: Array,
        *fields: Any,
        raw: tuple[Array, int, IntArray] | None = None,
        **named: Any,
    ) -> None:
        self.__dict__["tau"] = tau
        self.__dict__["qddot"] = qddot
        _hold(self, raw, *fields, **named)


def _hold(
    res: _Frozen,
    raw: object,
    levels: tuple[LevelDiagnostics, ...] | None = None,
    backend: str = "compiled",
    handed_over: bool = False,
    errors: tuple[Array, ...] | None = None,
) -> None:
    """Store a compiled result's fields (its levels and errors when there is no ``raw``)."""
    d = res.__dict__
    d["backend"] = backend
    d["handed_over"] = handed_over
    d["_raw"] = raw
    if raw is None:
        d["_levels"] = () if levels is None else tuple(levels)
        d["_errors"] = () if errors is None else tuple(errors)


def _rows(a: Array, active: NDArray[np.bool_], offs: list[int], k: int, every: bool) -> Array:
    """The entries of level k of ``a`` (per row) on its active rows (all of them: ``every``)."""
    sl = slice(offs[k], offs[k + 1])
    return a[sl] if every else a[sl][active[sl]]


class _HQPOutput(_Frozen):
    """The lazy per-level decode of a bound stack's compiled-rows tick (:class:`_BoundRows`).

    ``raw`` = (HQP result, the stack levels with rows, the number of stack levels, the errors
    of every row, per stack level the rows of its tasks): the diagnostics (one per stack
    level, see :func:`_hqp_diagnostics`) and the task errors are built on first read; without
    ``raw`` the result holds the ``levels`` and ``errors`` it was given.
    """

    @property
    def levels(self) -> tuple[LevelDiagnostics, ...]:
        """Per stack level, its diagnostics (built on first read)."""
        raw = self.__dict__["_raw"]
        got: tuple[LevelDiagnostics, ...] = self._once(
            "_levels", lambda: _hqp_diagnostics(raw[0], raw[1], raw[2])
        )
        return got

    @property
    def errors(self) -> tuple[Array, ...]:
        """Per stack level, its task errors (built on first read)."""
        raw = self.__dict__["_raw"]
        got: tuple[Array, ...] = self._once("_errors", lambda: tuple(raw[3][sl] for sl in raw[4]))
        return got


class BoundVelocityResult(_HQPOutput, StackVelocityResult):  # type: ignore[override]
    """A :class:`StackVelocityResult` of a bound stack whose rows :class:`_BoundRows` wrote.

    Its diagnostics and errors are built on first read (see :class:`_HQPOutput`); given
    ``levels``, ``backend``, ``handed_over`` and ``errors`` (as :func:`dataclasses.replace`
    passes them) it holds those.
    """

    def __init__(self, qdot: Array, *fields: Any, raw: Any = None, **named: Any) -> None:
        self.__dict__["qdot"] = qdot
        _hold(self, raw, *fields, **named)


_EMPTY = np.zeros(0)
_EMPTY.flags.writeable = False


class _Layout:
    """Preallocated rows of one structure (rows per task): the (M, n) buffers and views."""

    __slots__ = ("J", "b", "level_of", "modes", "rows", "sizes", "views")

    def __init__(self, n: int, levels: list[list[Task]], counts: list[int]) -> None:
        total = sum(counts)
        self.J = np.zeros((total, n))
        self.b = np.zeros(total)
        self.modes = np.zeros(total, dtype=np.int8)
        self.views: list[tuple[Array, Array]] = []
        self.level_of: list[int] = []
        self.rows: dict[str, slice] = {}
        sizes: list[int] = []
        r0 = 0
        i = 0
        for k, level in enumerate(levels):
            start = r0
            for t in level:
                m = counts[i]
                self.views.append((self.J[r0 : r0 + m], self.b[r0 : r0 + m]))
                self.rows[t.name] = slice(r0, r0 + m)
                self.level_of.append(k)
                r0 += m
                i += 1
            sizes.append(r0 - start)
        self.sizes = tuple(sizes)


#: Layouts kept per stack (structures seen: candidate sets of set-based tasks, includes).
_MAX_LAYOUTS = 64


class Stack:
    """Priority levels of tasks.

    Args:
        levels: highest priority first; each entry a task or a sequence of tasks.
        method: ``"nakamura"`` or ``"chiaverini"`` (see :mod:`taskprio.hierarchy.reference`).
        inverse: ``"pinv"``, a policy, or one per level.
        projector: ``"exact"`` or ``"damped"``.
        backend: ``"auto"`` (the compiled engine where it can answer), ``"reference"`` (the
            NumPy reference recursion) or ``"compiled"`` (the engine; an error without numba).
    """

    def __init__(
        self,
        levels: Iterable[Task | BoundTask | Sequence[Task | BoundTask]] = (),
        *,
        method: str = "nakamura",
        inverse: InverseSpec | Sequence[InverseSpec] = "pinv",
        projector: str = "exact",
        backend: str = "auto",
    ) -> None:
        self._levels: list[list[Task]] = []
        #: Per level, its bound tasks (solved with resolve_hqp, see :meth:`velocity`).
        self._bounds: list[list[BoundTask]] = []
        self._warm = HQPWarmStart()
        self._policies: tuple[InversePolicy, ...] | None = None
        self._changed()
        for level in levels:
            self.add_level(level)
        self.method = method
        self.inverse = inverse
        self.projector = projector
        self.backend = backend

    # ----------------------------------------------------------------- settings
    @property
    def method(self) -> str:
        """Resolution method."""
        return self._method

    @method.setter
    def method(self, value: str) -> None:
        check_method(value, "exact")
        self._method = value
        self._drop_program()

    @property
    def projector(self) -> str:
        """Projector kind."""
        return self._projector

    @projector.setter
    def projector(self, value: str) -> None:
        check_method("chiaverini", value)
        self._projector = value
        self._drop_program()

    @property
    def backend(self) -> str:
        """Which implementation resolves: ``"auto"``, ``"reference"`` or ``"compiled"``."""
        return self._backend

    @backend.setter
    def backend(self, value: str) -> None:
        self._backend = check_backend(value)
        self._drop_program()

    @property
    def inverse(self) -> InverseSpec | Sequence[InverseSpec]:
        """Inverse policy, one for all levels or one per level.

        A per-level sequence is kept as a tuple: assign a new sequence to change it.
        """
        return self._inverse

    @inverse.setter
    def inverse(self, value: InverseSpec | Sequence[InverseSpec]) -> None:
        if not isinstance(value, str) and isinstance(value, Sequence):
            as_policies(value, len(value))
            value = tuple(value)  # a copy: the stack notices every change through the setter
        else:
            as_policies(value, 1)
        self._inverse = value
        self._drop_program()

    def policies(self) -> tuple[InversePolicy, ...]:
        """One inverse policy per level.

        Raises:
            TaskprioError: a per-level ``inverse`` whose length is not the number of levels.
        """
        got = self._policies
        if got is None:
            got = tuple(as_policies(self._inverse, len(self._levels)))
            self._policies = got
        return got

    def __getstate__(self) -> dict[str, object]:
        """Copies and pickles leave the compiled tick behind.

        It reads the memory of one robot's Pinocchio data, which a copy does not share; it is
        rebuilt on first use.
        """
        state = self.__dict__.copy()
        state["_program"] = state["_torque_program"] = None
        state["_no_program"] = state["_no_torque_program"] = None
        state["_bound_rows"] = state["_no_bound_rows"] = None
        return state

    # ----------------------------------------------------------------- structure
    def _drop_program(self) -> None:
        """Forget the compiled tick and the policies (structure or settings changed)."""
        self._program: Program | None = None
        self._no_program: Robot | None = None  # the robot a program could not be built for
        self._torque_program: Program | None = None  # the same for Stack.torque
        self._no_torque_program: Robot | None = None
        self._bound_rows: _BoundRows | None = None  # the compiled rows of a bound stack
        self._no_bound_rows: Robot | None = None
        self._policies = None

    def _changed(self) -> None:
        """Drop everything derived from the structure (levels and tasks)."""
        self._drop_program()
        self._layouts: dict[object, _Layout] = {}
        self._flat: list[Task] | None = None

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
        """One name per level: its tasks' names joined by '+'.

        A level of bound tasks only is named after them (their ``name``, else their class).
        """
        return [
            "+".join(t.name for t in level)
            or "+".join(str(getattr(b, "name", type(b).__name__)) for b in bounded)
            for level, bounded in zip(self._levels, self._bounds)
        ]

    def __len__(self) -> int:
        return len(self._levels)

    def add_level(
        self, tasks: Task | BoundTask | Sequence[Task | BoundTask], index: int | None = None
    ) -> None:
        """Insert a level at ``index`` (default: lowest priority).

        A level holds tasks and bound tasks (objects with ``bounds(robot, *, dt)``, e.g.
        :class:`~taskprio.tasks.JointPositionLimits`).
        """
        single = isinstance(tasks, Task) or _is_bound(tasks) or not isinstance(tasks, Sequence)
        new: list[Task | BoundTask] = [tasks] if single else list(tasks)  # type: ignore[list-item,arg-type]
        if not new:
            raise TaskprioError("a level needs at least one task")
        names = {t.name for t in self.tasks}
        plain: list[Task] = []
        bounded: list[BoundTask] = []
        for t in new:
            if _is_bound(t):
                bounded.append(t)  # type: ignore[arg-type]
                continue
            if not isinstance(t, Task):
                raise TaskprioError(
                    f"levels hold Task objects or bound tasks (with bounds(robot, *, dt)), got "
                    f"{type(t).__name__}"
                )
            if t.name in names:
                raise TaskprioError(f"task name {t.name!r} is already in the stack")
            names.add(t.name)
            plain.append(t)
        at = len(self._levels) if index is None else index
        self._levels.insert(at, plain)
        self._bounds.insert(at, bounded)
        self._changed()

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
        self._changed()

    def remove(self, name: str) -> Task:
        """Remove a task by name (an emptied level disappears) and return it."""
        for k, level in enumerate(self._levels):
            for t in level:
                if t.name == name:
                    level.remove(t)
                    if not level and not self._bounds[k]:
                        del self._levels[k], self._bounds[k]
                    self._changed()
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

    @property
    def has_bounds(self) -> bool:
        """Whether a level holds a bound task (the stack is then solved by resolve_hqp)."""
        return any(self._bounds)

    def check_period(self, dt: float | None, who: str = "the controller") -> float | None:
        """The control period ``dt`` [s] a controller passes to every solve, validated.

        None is accepted for a stack without bound tasks (its solves do not use it).

        Raises:
            TaskprioError: ``dt`` not finite and > 0, or None for a stack with bound tasks
                (their velocity-level position limits divide by it), naming ``who``.
        """
        if dt is None:
            if any(self._bounds):
                bounded = (b for level in self._bounds for b in level)
                names = [str(getattr(b, "name", type(b).__name__)) for b in bounded]
                raise TaskprioError(
                    f"{who}: the stack holds bound tasks ({', '.join(names)}); pass the control "
                    "period dt [s]"
                )
            return None
        return positive(dt, f"{who}: dt")

    def check(self, robot: Robot) -> None:
        """Raise early if a task or bound task names a frame or joint the robot lacks."""
        for t in [*self.tasks, *(b for level in self._bounds for b in level)]:
            check = getattr(t, "check", None)
            if check is not None:
                check(robot)

    def update_references(self, t: float) -> None:
        """Sample every task's followed reference at time t [s].

        Bound tasks with an ``update_reference`` (a :class:`~taskprio.tasks.Bounded` whose
        task follows a reference: a moving box) are sampled too.
        """
        for task in self.tasks:
            task.update_reference(t)
        for level in self._bounds:
            for bound in level:
                update = getattr(bound, "update_reference", None)
                if update is not None:
                    update(t)

    # ----------------------------------------------------------------- the problem
    def build(
        self,
        robot: Robot,
        *,
        acceleration: bool = False,
        weight: ArrayLike | None = None,
        include: Collection[str] | None = None,
    ) -> Problem:
        """The stack's frozen problem at the robot's cached state.

        Every task's rows and targets: velocity targets, or with ``acceleration`` the targets
        minus the drift.

        Args:
            robot: the updated robot.
            acceleration: build acceleration targets (else velocity targets).
            weight: optional SPD metric (nv, nv) of the solve (e.g. ``robot.mass_matrix``).
            include: names of the tasks to take (default: all); the others give no rows.

        Returns:
            A :class:`~taskprio.hierarchy.Problem` owning copies of the rows (read-only).

        Raises:
            TaskprioError: the stack is empty, or the per-level inverses do not match it.
        """
        p = self._problem(robot, acceleration, weight, include)
        J, b = p.J.copy(), p.b.copy()
        modes = None if p.modes is None else p.modes.copy()
        for a in (J, b, modes):
            if a is not None:
                a.flags.writeable = False
        return Problem(
            J,
            b,
            p.sizes,
            p.method,
            p.projector,
            p.policies,
            p.weight,
            modes,
            None,
            dict(p.rows),
            tuple(e.copy() for e in p.errors),
            p.names,
        )

    def _problem(
        self,
        robot: Robot,
        acceleration: bool,
        weight: ArrayLike | None,
        include: Collection[str] | None,
    ) -> Problem:
        """:meth:`build` on the stack's own buffers (valid until the next build)."""
        if not self._levels:
            raise TaskprioError("the stack is empty: add at least one level")
        nv = robot.nv
        W = None if weight is None else as_matrix(weight, "weight", cols=nv)
        if include is None:
            levels = self._levels
            flat = self._flat
            if flat is None:
                flat = self._flat = [t for level in levels for t in level]
            key: tuple[object, ...] = (nv,)
        else:
            levels = [[t for t in level if t.name in include] for level in self._levels]
            flat = [t for level in levels for t in level]
            key = (nv, frozenset(t.name for t in flat))
        counts: list[int] = []
        pre: list[TaskTerms | None] = []
        signs: list[Array | None] = []
        for t in flat:
            sign = None
            if t.set_based:
                cand = t.candidates(robot)  # type: ignore[attr-defined]
                t.set_active(cand)  # type: ignore[attr-defined]
                sign = t.outward(robot)[cand]  # type: ignore[attr-defined]
            signs.append(sign)
            m = t.fill_size(robot)
            if m is None:
                terms = t.evaluate(robot)
                if terms.jacobian.shape != (terms.dim, nv) or terms.error.ndim != 1:
                    raise TaskprioError(
                        f"task {t.name!r}: Jacobian of shape {terms.jacobian.shape} and error "
                        f"of shape {terms.error.shape}, expected ({terms.dim}, {nv}) and "
                        f"({terms.dim},)"
                    )
                pre.append(terms)
                counts.append(terms.dim)
            else:
                pre.append(None)
                counts.append(m)
        key = (*key, *counts)
        layout = self._layouts.get(key)
        if layout is None:
            if len(self._layouts) >= _MAX_LAYOUTS:
                self._layouts.clear()
            layout = _Layout(nv, levels, counts)
            self._layouts[key] = layout
        v = robot.v
        errs: list[list[Array]] = [[] for _ in levels]
        any_set = False
        for t, done, (Jv, bv), k, sign, name in zip(
            flat, pre, layout.views, layout.level_of, signs, (t.name for t in flat)
        ):
            if done is not None:
                t.write_terms(done, Jv, bv, acceleration=acceleration, v=v)
                errs[k].append(done.error)
            elif Jv.shape[0]:
                errs[k].append(t.fill(robot, Jv, bv, acceleration=acceleration, v=v))
            else:
                errs[k].append(_EMPTY)
            if sign is not None:
                layout.modes[layout.rows[name]] = sign
                any_set = True
        errors = tuple(
            _EMPTY if not e else (e[0] if len(e) == 1 else np.concatenate(e)) for e in errs
        )
        return Problem(
            layout.J,
            layout.b,
            layout.sizes,
            self._method,
            self._projector,
            self.policies(),
            W,
            layout.modes if any_set else None,
            None,
            layout.rows,
            errors,
            tuple("+".join(t.name for t in level) for level in self._levels),
        )

    def solve(self, problem: Problem, *, chol: Array | None = None) -> Solution:
        """Resolve a problem of this stack on its backend.

        The set-based tasks then hold the rows the solution kept (their ``active``).
        """
        sol = resolve(problem, self._backend, chol=chol)
        self.record_active(problem, sol.active)
        return sol

    def record_active(self, problem: Problem, active: NDArray[np.bool_]) -> None:
        """Set each set-based task's active rows to those a solution of ``problem`` kept.

        ``active`` holds one flag per row of the problem.
        """
        if problem.modes is None:
            return
        for t in self.tasks:
            if t.set_based and t.name in problem.rows:
                mask = t.active  # type: ignore[attr-defined]
                mask[mask] = active[problem.rows[t.name]]
                t.set_active(mask)  # type: ignore[attr-defined]

    @staticmethod
    def errors(problem: Problem, solution: Solution) -> tuple[Array, ...]:
        """Per level, the task errors of the rows the solution kept."""
        if problem.modes is None:
            return problem.errors
        offs = problem.offsets
        return tuple(
            e if e.size == 0 else e[solution.active[offs[k] : offs[k + 1]]]
            for k, e in enumerate(problem.errors)
        )

    # ----------------------------------------------------------------- public solves
    def _run_program(self, robot: Robot, acceleration: bool) -> tuple[Array, Program] | None:
        """One tick of the stack's compiled program, or None for the Python path.

        The velocity tick, or with ``acceleration`` the torque tick.
        """
        prog = self._torque_program if acceleration else self._program
        out = False if prog is None else prog.run(robot)
        if out is False:  # no program yet, or one of another robot or task structure
            if robot is (self._no_torque_program if acceleration else self._no_program):
                return None
            prog = Program.build(
                robot, self._levels, self._method, self.policies(), self._projector, acceleration
            )
            if acceleration:
                self._torque_program = prog
                self._no_torque_program = robot if prog is None else None
            else:
                self._program = prog
                self._no_program = robot if prog is None else None
            if prog is None:
                return None
            out = prog.run(robot)
        if prog is None or not isinstance(out, np.ndarray):
            return None
        for task, flags in prog.set_based:
            task.set_active(out[flags] != 0.0)  # type: ignore[attr-defined]
        return out, prog

    def _compiled_velocity(self, robot: Robot) -> StackVelocityResult | None:
        """The compiled tick of :mod:`taskprio.compiled`, or None for the Python path."""
        got = self._run_program(robot, False)
        if got is None:
            return None
        out, prog = got
        return CompiledVelocityResult(out[: robot.nv], raw=(out, robot.nv, prog.offs))

    def _compiled_torque(self, robot: Robot) -> StackTorqueResult | None:
        """The compiled torque tick of :mod:`taskprio.compiled`, or None for the Python path."""
        got = self._run_program(robot, True)
        if got is None:
            return None
        out, prog = got
        n = robot.nv
        return CompiledTorqueResult(out[-n:], out[:n], raw=(out, n, prog.offs))

    def velocity(
        self, robot: Robot, *, weight: ArrayLike | None = None, dt: float | None = None
    ) -> StackVelocityResult:
        r"""Joint velocity for the stack at the robot's cached state.

        The velocity targets are :math:`\dot x_d + K_p e`; ``weight`` (SPD) makes every inverse
        the weighted one.

        A stack holding bound tasks is solved as a strict hierarchy with inequalities by
        :func:`taskprio.hierarchy.resolve_hqp` (each level: its tasks' rows as equalities and
        its bound tasks' rows as bounds); ``dt`` [s], the control period, is then required
        (the velocity-level forms of position limits divide by it), and the result's
        ``backend`` is ``"hqp:"`` followed by the HQP's path.
        """
        if any(self._bounds):
            if weight is None and self._backend != "reference":
                fast = self._compiled_bound_velocity(robot, dt)
                if fast is not None:
                    return fast
            res, errors, diags = self._hqp(robot, False, weight, dt)
            backend = f"hqp:{res.backend}"
            return StackVelocityResult(res.x, diags, backend, False, errors)
        if weight is None and self._backend != "reference":
            fast = self._compiled_velocity(robot)
            if fast is not None:
                return fast
        problem = self._problem(robot, False, weight, None)
        sol = self.solve(problem, chol=_cholesky(problem))
        return StackVelocityResult(
            sol.x, sol.levels, sol.backend, sol.handed_over, self.errors(problem, sol)
        )

    def velocity_batch(self, robot: Robot, Q: ArrayLike) -> StackVelocityBatchResult:
        """Joint velocities at B configurations ``Q`` (B, nq), in batched engine calls.

        The rows are filled per configuration and resolved by
        :func:`taskprio.batch.stack_velocity_batch`; the robot is left as it was.

        Raises:
            TaskprioError: the stack holds bound tasks (the batch resolves equalities only:
                call :meth:`velocity` per configuration).
        """
        if any(self._bounds):
            raise TaskprioError(
                "velocity_batch resolves equality levels only; this stack holds bound tasks: "
                "call stack.velocity(robot, dt=...) per configuration"
            )
        return stack_velocity_batch(self, robot, Q)

    def _hqp(
        self, robot: Robot, acceleration: bool, weight: ArrayLike | None, dt: float | None
    ) -> tuple[HQPResult, tuple[Array, ...], tuple[LevelDiagnostics, ...]]:
        """Resolve a stack with bound tasks by resolve_hqp (x = v, or with ``acceleration`` vdot).

        Level k is its tasks' rows as equalities (the Problem's rows: velocity targets, or
        acceleration targets minus the drift) followed by its bound tasks' rows (see
        :class:`BoundTask`); a level with no row is left out. Returns the HQP result, the
        task errors per stack level and one diagnostics entry per stack level (``rank``: the
        active rows, ``residual``: the slack of every row, ``sigma_min`` NaN, ``damping`` 0).

        :meth:`velocity` without a weight (backend not ``"reference"``) first tries
        :meth:`_compiled_bound_velocity`.
        """
        dt = self._check_bound_solve(acceleration, dt)
        problem = self._problem(robot, acceleration, weight, None)
        offs = [0, *accumulate(problem.sizes)]
        J_all, b_all = problem.J, problem.b
        rows = [
            [bound_rows(bt, robot, dt, acceleration=acceleration) for bt in bounded]
            for bounded in self._bounds
        ]
        counts = [
            offs[k + 1] - offs[k] + sum(Jb.shape[0] for Jb, _, _ in got)
            for k, got in enumerate(rows)
        ]
        index = [k for k, m in enumerate(counts) if m]
        if not index:
            raise TaskprioError("the stack has no rows at this state: nothing to resolve")
        # The levels are written straight into the warm start's stacked buffers: nothing else
        # is copied and no Level is built (resolve_hqp_stacked).
        J, lo, hi = self._warm.rows([counts[k] for k in index], robot.nv)
        r = 0
        for k in index:
            a, m = offs[k], offs[k + 1] - offs[k]
            J[r : r + m] = J_all[a : a + m]
            lo[r : r + m] = hi[r : r + m] = b_all[a : a + m]
            r += m
            for Jb, lb, ub in rows[k]:
                m = Jb.shape[0]
                J[r : r + m], lo[r : r + m], hi[r : r + m] = Jb, lb, ub
                r += m
        res = resolve_hqp_stacked(
            J, lo, hi, [counts[k] for k in index], weight=problem.weight, warm_start=self._warm
        )
        return res, problem.errors, _hqp_diagnostics(res, index, len(self._bounds))

    def _check_bound_solve(self, acceleration: bool, dt: float | None) -> float:
        """The period ``dt`` of a solve of this bound stack; raises what it lacks."""
        if dt is None:
            call = "acceleration" if acceleration else "velocity"
            raise TaskprioError(
                "this stack holds bound tasks (limits, collision avoidance): pass the control "
                f"period, stack.{call}(robot, dt=...)"
            )
        flat = self._flat
        if flat is None:
            flat = self._flat = [t for level in self._levels for t in level]
        if any(t.set_based for t in flat):
            raise TaskprioError(
                "set-based tasks and bound tasks in one stack: give the limits as bounds "
                "(taskprio.tasks.JointPositionLimits) instead of a JointLimitTask"
            )
        return dt

    def _compiled_bound_velocity(
        self, robot: Robot, dt: float | None
    ) -> StackVelocityResult | None:
        """:meth:`velocity` of a bound stack on the rows of :class:`_BoundRows`.

        The rows are written by :class:`taskprio.compiled.RowWriter` straight into the warm
        start's buffers (the built-in tasks and joint limits in one numba call, the other parts
        by their own ``fill`` and :func:`bound_rows`) and solved by
        :func:`~taskprio.hierarchy.hqp.resolve_hqp_stacked`: the problem :meth:`_hqp` solves,
        its rows equal to the Python fills'. None when they cannot be written (no numba, a
        robot the writer does not read, a bad value the Python path names).
        """
        period = positive(self._check_bound_solve(False, dt), "dt")
        rows = self._bound_rows
        for _attempt in range(2):
            if rows is None or rows.writer.robot is not robot:
                if self._no_bound_rows is robot:
                    return None
                rows = _BoundRows.build(self, robot, period)
                self._bound_rows = rows
                self._no_bound_rows = robot if rows is None else None
                if rows is None:
                    return None
            got = rows.solve(robot, period, self._warm)
            if got is None:
                return None
            if isinstance(got, tuple):
                res, E = got
                raw = (res, rows.index, len(self._bounds), E, rows.errors)
                return BoundVelocityResult(res.x, raw=raw, backend=f"hqp:{res.backend}")
            rows = None  # the tasks' structure changed: build the rows again
        return None

    def acceleration(
        self, robot: Robot, *, weight: ArrayLike | None = None, dt: float | None = None
    ) -> StackAccelerationResult:
        r"""Joint acceleration for the stack (targets :math:`\ddot x^* - \dot J v`).

        ``weight`` (e.g. ``robot.mass_matrix``) makes every inverse the weighted one.

        A stack holding bound tasks is solved by :func:`taskprio.hierarchy.resolve_hqp` on
        x = :math:`\dot v` (each bound task's acceleration rows, see :func:`bound_rows`);
        ``dt`` [s] is then required and ``backend`` is ``"hqp:"`` and the HQP's path.
        """
        if any(self._bounds):
            res, errors, diags = self._hqp(robot, True, weight, dt)
            backend = f"hqp:{res.backend}"
            return StackAccelerationResult(res.x, diags, backend, False, errors)
        problem = self._problem(robot, True, weight, None)
        sol = self.solve(problem, chol=_cholesky(problem))
        return StackAccelerationResult(
            sol.x, sol.levels, sol.backend, sol.handed_over, self.errors(problem, sol)
        )

    def torque(self, robot: Robot, *, dt: float | None = None) -> StackTorqueResult:
        r"""Joint torques for the stack with the robot's cached M(q) and h(q, v).

        The acceleration targets are resolved with the weight M (Khatib 2004, Sentis 2005):
        every feasible level gets :math:`J_k \ddot q = a_k`, lower levels act through
        dynamically consistent null spaces, and :math:`\tau = M \ddot q + h`. That recursion
        is Nakamura's with exact projectors in the :math:`M^{-1}` metric: a stack set to
        ``method="chiaverini"`` or ``projector="damped"`` is refused rather than solved
        another way.

        A stack holding bound tasks (e.g. :class:`~taskprio.tasks.TorqueLimits`) is solved by
        :func:`taskprio.hierarchy.resolve_hqp` on x = :math:`\ddot q` with the weight M (the
        least :math:`\ddot q^T M \ddot q` among the lexicographic optima); ``dt`` [s] is then
        required and ``backend`` is ``"hqp:"`` and the HQP's path.

        A stack of frame, posture and joint tasks (no bound task, no user policy, backend not
        ``"reference"``) runs the compiled torque tick of :mod:`taskprio.compiled`: one numba
        call writes the acceleration rows from Pinocchio's data, solves them on
        :math:`J L^{-T}` (:attr:`Robot.mass_cholesky <taskprio.robot.Robot.mass_cholesky>`)
        and returns :math:`\tau = M \ddot q + h` (a :class:`CompiledTorqueResult`).

        Raises:
            TaskprioError: such a stack, an empty stack, a robot without masses, a stack with
                bound tasks and no ``dt``.
        """
        if self._method != "nakamura" or self._projector != "exact":
            raise TaskprioError(
                "stack.torque resolves the dynamically consistent recursion (method "
                f"'nakamura', projector 'exact'); this stack has method {self._method!r} and "
                f"projector {self._projector!r}"
            )
        if self._backend != "reference" and not any(self._bounds):
            fast = self._compiled_torque(robot)
            if fast is not None:
                return fast
        M, h = robot.mass_matrix, robot.nonlinear_effects
        if any(self._bounds):
            hqp, errors, diags = self._hqp(robot, True, M, dt)
            tau = M @ hqp.x + h
            backend = f"hqp:{hqp.backend}"
            return StackTorqueResult(tau, hqp.x, diags, backend, False, errors)
        chol = cholesky(M)
        problem = self._problem(robot, True, M, None)
        sol = self.solve(problem, chol=chol)
        res = torque_result(sol, chol, h)
        return StackTorqueResult(
            res.tau, res.qddot, res.levels, res.backend, res.handed_over, self.errors(problem, sol)
        )


def _cholesky(problem: Problem) -> Array | None:
    """The lower Cholesky factor of the problem's weight (None without one).

    Raises a TaskprioError saying whether the weight is not symmetric or not positive definite.
    """
    if problem.weight is None:
        return None
    return as_spd(problem.weight, "weight", size=problem.n)


def _hqp_diagnostics(
    res: HQPResult, index: Sequence[int], levels: int
) -> tuple[LevelDiagnostics, ...]:
    """One diagnostics entry per stack level of an HQP result on its levels with rows ``index``.

    ``rank``: the level's active rows, ``residual``: the slack of each of its rows; an empty
    entry for a level without rows.
    """
    diags = [_NO_ROWS] * levels
    for k, lev in zip(index, res.levels):
        diags[k] = LevelDiagnostics(math.nan, 0.0, int(lev.active.size), lev.slack)
    return tuple(diags)


_NO_ROWS = LevelDiagnostics(math.nan, 0.0, 0, _EMPTY)


@dataclass
class _BoundRows:
    """The stacked rows of a bound stack at velocity level, one structure on one robot.

    Level k of the HQP is the rows of its tasks then of its bound tasks (levels without rows
    left out, ``index`` the stack levels kept, ``sizes`` their rows). ``writer``
    (:class:`taskprio.compiled.RowWriter`) writes the built-in tasks' rows and the joint
    limits' in one call; ``tasks`` are the other tasks with their rows (filled by their own
    ``fill``), ``bounds`` the other bound tasks with theirs (:func:`bound_rows`), and
    ``errors`` per stack level the rows of its tasks (their errors are read there).
    """

    writer: RowWriter
    index: list[int]
    sizes: tuple[int, ...]
    tasks: list[tuple[Task, slice]]
    bounds: list[tuple[BoundTask, slice]]
    errors: list[slice]

    @classmethod
    def build(cls, stack: Stack, robot: Robot, dt: float) -> _BoundRows | None:
        """The rows of ``stack`` on ``robot`` (None when the writer cannot be built)."""
        entries: list[object] = []
        own: list[tuple[int, Task | BoundTask]] = []
        ends: list[tuple[int, int, int]] = []  # per level: first entry, task entries, end
        for level, bounded in zip(stack._levels, stack._bounds):
            first = len(entries)
            for t in level:
                if RowWriter.covers(t):
                    entries.append(t)
                    continue
                m = t.fill_size(robot)
                own.append((len(entries), t))
                entries.append(t.evaluate(robot).dim if m is None else m)
            tasks_end = len(entries)
            for bt in bounded:
                if RowWriter.covers(bt):
                    entries.append(bt)
                    continue
                own.append((len(entries), bt))
                entries.append(bound_rows(bt, robot, dt, acceleration=False)[0].shape[0])
            ends.append((first, tasks_end, len(entries)))
        writer = RowWriter.build(robot, entries)
        if writer is None:
            return None
        rows = writer.rows
        tasks = [(t, rows[i]) for i, t in own if isinstance(t, Task)]
        bounds = [(b, rows[i]) for i, b in own if not isinstance(b, Task)]
        index: list[int] = []
        sizes: list[int] = []
        errors: list[slice] = []
        for k, (first, tasks_end, end) in enumerate(ends):
            start = rows[first].start if end > first else 0
            stop = rows[end - 1].stop if end > first else 0
            task_stop = rows[tasks_end - 1].stop if tasks_end > first else start
            errors.append(slice(start, task_stop))
            if stop > start:
                index.append(k)
                sizes.append(stop - start)
        if not sizes:
            raise TaskprioError("the stack has no rows at this state: nothing to resolve")
        return cls(writer, index, tuple(sizes), tasks, bounds, errors)

    def solve(
        self, robot: Robot, dt: float, warm: HQPWarmStart
    ) -> tuple[HQPResult, Array] | bool | None:
        """Write the rows into the warm start's buffers and resolve them (resolve_hqp_stacked).

        Returns the result and the errors of every row (the task rows' are meaningful, see
        ``errors``); False when the structure
        changed (build the rows again), None when a value must be named by the Python path.
        """
        nv = robot.nv
        A, lo, hi = warm.rows(self.sizes, nv)
        E = self.writer.write(robot, A, lo, hi, dt)
        if not isinstance(E, np.ndarray):
            return E
        v = robot.v
        for t, sl in self.tasks:
            m = t.fill_size(robot)
            Jv, bv = A[sl], lo[sl]
            if m is None:
                terms = t.evaluate(robot)
                if terms.jacobian.shape != Jv.shape or terms.error.shape != bv.shape:
                    return False
                t.write_terms(terms, Jv, bv, acceleration=False, v=v)
                E[sl] = terms.error
            elif m != bv.shape[0]:
                return False
            else:
                E[sl] = t.fill(robot, Jv, bv, acceleration=False, v=v)
            hi[sl] = bv
        for bt, sl in self.bounds:
            write = getattr(bt, "write_bounds", None)
            if write is not None and bt.rows(robot) == sl.stop - sl.start:  # type: ignore[attr-defined]
                write(robot, A[sl], lo[sl], hi[sl], dt=dt)
                continue
            Jb, lb, ub = bound_rows(bt, robot, dt, acceleration=False)
            if np.shape(Jb) != (sl.stop - sl.start, nv):
                return False
            A[sl], lo[sl], hi[sl] = Jb, lb, ub
        return resolve_hqp_stacked(A, lo, hi, self.sizes, warm_start=warm), E
