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
from collections.abc import Callable, Collection, Iterable, Sequence
from dataclasses import FrozenInstanceError, dataclass
from typing import TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from taskprio.compiled import Program
from taskprio.errors import TaskprioError, UnknownNameError
from taskprio.hierarchy import (
    AccelerationResult,
    LevelDiagnostics,
    TorqueResult,
    VelocityResult,
)
from taskprio.hierarchy import fast as _fast
from taskprio.hierarchy.torque import _resolve_torque_stacked, resolve_torque
from taskprio.hierarchy.velocity import METHODS, PROJECTORS, InverseSpec, _policies
from taskprio.robot import Robot
from taskprio.tasks.base import Task, TaskTerms
from taskprio.tasks.joint import JointLimitTask

Array = NDArray[np.float64]

#: Tolerance [rad/s or rad/s^2] by which a guarded joint may exceed its band target before its
#: row is activated (round-off of the resolver).
ACTIVATION_TOL = 1e-9


class _LevelErrors:
    """The ``error_norms`` of a stack result (its dataclass holds ``errors``)."""

    errors: tuple[Array, ...]

    @property
    def error_norms(self) -> Array:
        """Norm of each level's error (0.0 for an inactive level), shape (L,)."""
        return np.array([float(np.linalg.norm(e)) for e in self.errors])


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


class _CompiledVelocityResult(StackVelocityResult):
    """A :class:`StackVelocityResult` of the compiled tick (:mod:`taskprio.compiled`), read
    from the kernel's output ``raw`` = (out, n, offs), out = [qdot (n), diag (3 L), residuals
    (M), errors (M)]: its per-level diagnostics and errors are built on first read. Given
    ``levels`` and ``errors`` (as :func:`dataclasses.replace` passes them) it holds those."""

    def __init__(
        self,
        qdot: Array,
        levels: tuple[LevelDiagnostics, ...] | None = None,
        errors: tuple[Array, ...] | None = None,
        *,
        raw: tuple[Array, int, NDArray[np.int64]] | None = None,
    ) -> None:
        d = self.__dict__
        d["qdot"] = qdot
        d["_raw"] = raw
        if raw is None:
            d["_levels"] = () if levels is None else tuple(levels)
            d["_errors"] = () if errors is None else tuple(errors)

    def __setattr__(self, name: str, value: object) -> None:
        raise FrozenInstanceError(f"cannot assign to field {name!r}")

    def __delattr__(self, name: str) -> None:
        raise FrozenInstanceError(f"cannot delete field {name!r}")

    def _parts(self) -> tuple[Array, Array, Array, NDArray[np.int64]]:
        """(diag (L, 3), residuals (M,), errors (M,), level row offsets) of the output."""
        out, n, offs = self.__dict__["_raw"]
        L, M = len(offs) - 1, int(offs[-1])
        diag = out[n : n + 3 * L].reshape(L, 3)
        return diag, out[n + 3 * L : n + 3 * L + M], out[n + 3 * L + M :], offs

    @property
    def levels(self) -> tuple[LevelDiagnostics, ...]:
        got = self.__dict__.get("_levels")
        if got is None:
            diag, res, _, offs = self._parts()
            got = tuple(
                LevelDiagnostics(d[0], d[1], int(d[2]), res[offs[k] : offs[k + 1]])
                for k, d in enumerate(diag.tolist())
            )
            self.__dict__["_levels"] = got
        return got

    @property
    def errors(self) -> tuple[Array, ...]:  # type: ignore[override]
        got = self.__dict__.get("_errors")
        if got is None:
            _, _, errs, offs = self._parts()
            got = tuple(errs[offs[k] : offs[k + 1]] for k in range(len(offs) - 1))
            self.__dict__["_errors"] = got
        return got


_INACTIVE = LevelDiagnostics(math.inf, 0.0, 0, np.zeros(0))
_EMPTY = np.zeros(0)
_EMPTY.flags.writeable = False
R = TypeVar("R")


@dataclass(frozen=True)
class Assembly:
    """The stack's levels at one state, as the resolvers take them.

    Attributes:
        mats: (J_k, b_k) of the levels that have rows, highest priority first.
        index: the stack index of each of those levels.
        errors: every stack level's task errors (empty for a level without rows).
        inverse: the inverse policy, or one per level of ``mats``.
        count: the number of stack levels.
        stacked: ``(J, b, sizes)``, the rows of ``mats`` in one buffer (``mats`` are views
            of it), or None. The Stack reuses these buffers: ``mats`` and ``stacked`` hold
            their values until the next :meth:`Stack.assemble` of the same stack; copy them
            to keep them longer.
    """

    mats: list[tuple[Array, Array]]
    index: list[int]
    errors: list[Array]
    inverse: InverseSpec | list[InverseSpec]
    count: int
    stacked: tuple[Array, Array, tuple[int, ...]] | None = None

    def expand(self, levels: Sequence[LevelDiagnostics]) -> tuple[LevelDiagnostics, ...]:
        """Per-level diagnostics of ``mats`` spread over all stack levels (inactive: inf)."""
        if len(self.index) == self.count and len(levels) == self.count:
            return tuple(levels)
        full = [_INACTIVE] * self.count
        for k, d in zip(self.index, levels):
            full[k] = d
        return tuple(full)


class _Layout:
    """Preallocated rows of one assembly structure: the (M, n) buffers and their views."""

    __slots__ = ("J", "b", "index", "level_of", "mats", "sizes", "stacked", "views")

    def __init__(self, n: int, levels: list[list[Task]], rows: list[int]) -> None:
        total = sum(rows)
        self.J = np.zeros((total, n))
        self.b = np.zeros(total)
        sizes: list[int] = []
        self.index: list[int] = []
        self.views: list[tuple[Array, Array]] = []
        self.level_of: list[int] = []
        self.mats: list[tuple[Array, Array]] = []
        r0 = 0
        i = 0
        for k, level in enumerate(levels):
            start = r0
            for _ in level:
                m = rows[i]
                self.views.append((self.J[r0 : r0 + m], self.b[r0 : r0 + m]))
                self.level_of.append(k)
                r0 += m
                i += 1
            if r0 > start:
                sizes.append(r0 - start)
                self.index.append(k)
                self.mats.append((self.J[start:r0], self.b[start:r0]))
        self.sizes = tuple(sizes)
        self.stacked = (self.J, self.b, self.sizes)


#: Layouts kept per stack (structures seen: active sets of set-based tasks, includes).
_MAX_LAYOUTS = 64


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
        self._changed()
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
        self._drop_program()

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
        self._drop_program()

    @property
    def inverse(self) -> InverseSpec | Sequence[InverseSpec]:
        """Inverse policy, one for all levels or one per level (a tuple: assign a new
        sequence to change it)."""
        return self._inverse

    @inverse.setter
    def inverse(self, value: InverseSpec | Sequence[InverseSpec]) -> None:
        if not isinstance(value, str) and isinstance(value, Sequence):
            _policies(value, len(value))
            value = tuple(value)  # a copy: the stack notices every change through the setter
        else:
            _policies(value, 1)
        self._inverse = value
        self._drop_program()

    def __getstate__(self) -> dict[str, object]:
        """Copies and pickles leave the compiled tick behind: it reads the memory of one
        robot's Pinocchio data, which a copy does not share (it is rebuilt on first use)."""
        state = self.__dict__.copy()
        state["_program"] = None
        state["_no_program"] = None
        return state

    # ----------------------------------------------------------------- structure
    def _drop_program(self) -> None:
        """Forget the compiled tick (structure or settings changed)."""
        self._program: Program | None = None
        self._no_program: Robot | None = None  # the robot a program could not be built for

    def _changed(self) -> None:
        """Drop everything derived from the structure (levels and tasks)."""
        self._drop_program()
        self._layouts: dict[object, _Layout] = {}
        self._limit_tasks: list[JointLimitTask] | None = None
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
        for level in self._levels:
            for t in level:
                if t.name == name:
                    level.remove(t)
                    if not level:
                        self._levels.remove(level)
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
    def assemble(
        self, robot: Robot, *, acceleration: bool, include: Collection[str] | None = None
    ) -> Assembly:
        """Evaluate the tasks at the robot's cached state and stack their rows per level.

        Args:
            robot: the updated robot.
            acceleration: build acceleration targets (else velocity targets).
            include: names of the tasks to take (default: all); a level left without rows
                is skipped, as is an inactive set-based task.

        Raises:
            TaskprioError: the stack is empty, or the per-level inverses do not match it.
        """
        if not self._levels:
            raise TaskprioError("the stack is empty: add at least one level")
        if include is None:
            levels = self._levels
            key: tuple[object, ...] = (robot.nv,)
        else:
            levels = [[t for t in level if t.name in include] for level in self._levels]
            key = (robot.nv, frozenset(t.name for level in levels for t in level))
        flat = self._flat if include is None else None
        if flat is None:
            flat = [t for level in levels for t in level]
            if include is None:
                self._flat = flat
        rows: list[int] = []
        pre: list[TaskTerms | None] = []
        nv = robot.nv
        for t in flat:
            m = t.fill_size(robot)
            if m is None:
                terms = t.evaluate(robot)
                if terms.jacobian.shape != (terms.dim, nv) or terms.error.ndim != 1:
                    return self._assemble_lists(robot, levels, acceleration)
                pre.append(terms)
                rows.append(terms.dim)
            else:
                pre.append(None)
                rows.append(m)
        key = (*key, *rows)
        layout = self._layouts.get(key)
        if layout is None:
            if len(self._layouts) >= _MAX_LAYOUTS:
                self._layouts.clear()
            layout = _Layout(nv, levels, rows)
            self._layouts[key] = layout
        v = robot._v
        errs: list[list[Array]] = [[] for _ in levels]
        for t, done, (Jv, bv), k in zip(flat, pre, layout.views, layout.level_of):
            if done is not None:
                t.write_terms(done, Jv, bv, acceleration=acceleration, v=v)
                errs[k].append(done.error)
            elif Jv.shape[0]:
                errs[k].append(t.fill(robot, Jv, bv, acceleration=acceleration, v=v))
            else:
                errs[k].append(_EMPTY)
        errors = [
            np.zeros(0)
            if not e or (len(e) == 1 and e[0] is _EMPTY)
            else (e[0] if len(e) == 1 else np.concatenate(e))
            for e in errs
        ]
        index = layout.index
        return Assembly(
            list(layout.mats),
            list(index),
            errors,
            self._level_inverse(index),
            len(self._levels),
            layout.stacked,
        )

    def _assemble_lists(
        self, robot: Robot, levels: list[list[Task]], acceleration: bool
    ) -> Assembly:
        """Assembly by concatenation (tasks whose terms do not fit a preallocated layout)."""
        mats: list[tuple[Array, Array]] = []
        index: list[int] = []
        errors: list[Array] = []
        v = robot.v
        for k, tasks in enumerate(levels):
            terms: list[TaskTerms] = [t.evaluate(robot) for t in tasks]
            e = np.concatenate([tt.error for tt in terms]) if terms else np.zeros(0)
            errors.append(e)
            if e.size == 0:
                continue
            targets = [
                t.acceleration_target(tt, v) if acceleration else t.velocity_target(tt)
                for t, tt in zip(tasks, terms)
            ]
            mats.append((np.vstack([tt.jacobian for tt in terms]), np.concatenate(targets)))
            index.append(k)
        return Assembly(mats, index, errors, self._level_inverse(index), len(self._levels))

    def _level_inverse(self, index: list[int]) -> InverseSpec | list[InverseSpec]:
        inv = self._inverse
        if not isinstance(inv, str) and isinstance(inv, Sequence):
            if len(inv) != len(self._levels):
                raise TaskprioError(
                    f"inverse has {len(inv)} entries for {len(self._levels)} levels"
                )
            return [inv[k] for k in index]
        return inv

    def resolve_with(
        self,
        robot: Robot,
        solve: Callable[[Assembly], tuple[Array, R]],
        *,
        acceleration: bool,
        include: Collection[str] | None = None,
    ) -> tuple[R, Assembly]:
        """Assemble and solve, re-solving while set-based rows activate (Moe et al. 2016).

        ``solve(assembly)`` returns (the joint velocity or acceleration that the activation
        test reads, the solver's result); it is also called for an assembly without levels.
        Each guarded joint can activate once per call, so there are at most that many
        re-solves.
        """
        limit_tasks = self._limit_tasks
        if limit_tasks is None or include is not None:
            limit_tasks = [
                t
                for t in self.tasks
                if isinstance(t, JointLimitTask) and (include is None or t.name in include)
            ]
            if include is None:
                self._limit_tasks = limit_tasks
        guarded = 0
        for t in limit_tasks:
            n_guarded = t.active.size
            t.set_active(np.zeros(n_guarded, dtype=bool))
            guarded += n_guarded
        for _ in range(guarded + 1):
            assembly = self.assemble(robot, acceleration=acceleration, include=include)
            x, res = solve(assembly)
            if not self._activate(robot, limit_tasks, x, acceleration):
                break
        return res, assembly

    @staticmethod
    def _activate(robot: Robot, tasks: list[JointLimitTask], x: Array, acceleration: bool) -> bool:
        """Activate guarded joints that ``x`` drives outward; True if the active set grew."""
        if not tasks:
            return False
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

    def _without_limits(self) -> bool:
        """Whether the stack holds no set-based task (no activation loop needed)."""
        limits = self._limit_tasks
        if limits is None:
            limits = [t for t in self.tasks if isinstance(t, JointLimitTask)]
            self._limit_tasks = limits
        return not limits

    # ----------------------------------------------------------------- public solves
    def _solve(
        self, asm: Assembly, weight: ArrayLike | None
    ) -> tuple[Array, tuple[LevelDiagnostics, ...]]:
        """The fast resolver (equal to the reference of taskprio.hierarchy.velocity)."""
        if asm.stacked is not None:
            J, b, sizes = asm.stacked
            return _fast.solve_stacked(
                J, b, sizes, self._method, asm.inverse, self._projector, weight
            )
        return _fast._resolve(asm.mats, self._method, asm.inverse, self._projector, weight, None)

    def _compiled_velocity(self, robot: Robot) -> StackVelocityResult | None:
        """The compiled tick of :mod:`taskprio.compiled`, or None for the Python path."""
        prog = self._program
        out = False if prog is None else prog.run(robot)
        if out is False:  # no program yet, or one of another robot or task structure
            if robot is self._no_program:
                return None
            prog = Program.build(robot, self._levels, self._method, self._inverse, self._projector)
            self._program = prog
            if prog is None:
                self._no_program = robot
                return None
            out = prog.run(robot)
        if prog is None or not isinstance(out, np.ndarray):
            return None
        return _CompiledVelocityResult(out[: robot.nv], raw=(out, robot.nv, prog.offs))

    def velocity(self, robot: Robot, *, weight: ArrayLike | None = None) -> StackVelocityResult:
        r"""Joint velocity for the stack at the robot's cached state (velocity targets
        :math:`\dot x_d + K_p e`); ``weight`` (SPD) makes every inverse the weighted one."""

        if self._without_limits():
            if weight is None:
                fast = self._compiled_velocity(robot)
                if fast is not None:
                    return fast
            asm = self.assemble(robot, acceleration=False)
            if not asm.mats:
                return StackVelocityResult(np.zeros(robot.nv), asm.expand(()), tuple(asm.errors))
            x, diags = self._solve(asm, weight)
            return StackVelocityResult(x, asm.expand(diags), tuple(asm.errors))

        def solve(asm: Assembly) -> tuple[Array, VelocityResult]:
            if not asm.mats:
                return np.zeros(robot.nv), VelocityResult(np.zeros(robot.nv), ())
            x, diags = self._solve(asm, weight)
            return x, VelocityResult(x, diags)

        res, asm = self.resolve_with(robot, solve, acceleration=False)
        return StackVelocityResult(res.qdot, asm.expand(res.levels), tuple(asm.errors))

    def acceleration(
        self, robot: Robot, *, weight: ArrayLike | None = None
    ) -> StackAccelerationResult:
        r"""Joint acceleration for the stack (targets :math:`\ddot x^* - \dot J v`);
        ``weight`` (e.g. ``robot.mass_matrix``) makes every inverse the weighted one."""

        if self._without_limits():
            asm = self.assemble(robot, acceleration=True)
            if not asm.mats:
                return StackAccelerationResult(
                    np.zeros(robot.nv), asm.expand(()), tuple(asm.errors)
                )
            x, diags = self._solve(asm, weight)
            return StackAccelerationResult(x, asm.expand(diags), tuple(asm.errors))

        def solve(asm: Assembly) -> tuple[Array, AccelerationResult]:
            if not asm.mats:
                return np.zeros(robot.nv), AccelerationResult(np.zeros(robot.nv), ())
            x, diags = self._solve(asm, weight)
            return x, AccelerationResult(x, diags)

        res, asm = self.resolve_with(robot, solve, acceleration=True)
        return StackAccelerationResult(res.qddot, asm.expand(res.levels), tuple(asm.errors))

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

        def solve(asm: Assembly) -> tuple[Array, TorqueResult]:
            if not asm.mats:
                return np.zeros(robot.nv), TorqueResult(h.copy(), np.zeros(robot.nv), ())
            if asm.stacked is not None:
                J, b, sizes = asm.stacked
                chol = robot._mass_cholesky()
                res = _resolve_torque_stacked(J, b, sizes, M, h, asm.inverse, chol)
            else:
                res = resolve_torque(asm.mats, mass_matrix=M, bias=h, inverse=asm.inverse)
            return res.qddot, res

        res, asm = self.resolve_with(robot, solve, acceleration=True)
        return StackTorqueResult(res.tau, res.qddot, asm.expand(res.levels), tuple(asm.errors))
