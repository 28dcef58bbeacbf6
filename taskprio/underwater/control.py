r"""Torque-level task-priority control with the hydrodynamic model inside, and allocation.

Every tick: the tasks of each level give :math:`(J_k, a_k)`,
:math:`a_k = \ddot x_d + K_d(\dot x_d - J_k v) + K_p e_k - \dot J_k v`; the controller's own
:class:`~taskprio.underwater.model.UnderwaterModel` gives :math:`M(q)` (with added mass)
and :math:`b = C\zeta + D\zeta + g` (added-mass Coriolis, damping in the current it assumes,
buoyancy); the dynamically consistent hierarchy
(``taskprio.hierarchy.resolve_torque``, Khatib 2004 / Sentis 2005) returns
:math:`\tau = M \ddot q + b`. Thrust allocation is the last stage: the base rows of
:math:`\tau` are allocated to the thrusters with
:class:`~taskprio.underwater.allocation.ThrustAllocator`; the command is the achievable
generalized force (base rows :math:`B_0 u`, joint rows as resolved), and saturation is
reported in the tick's extras.

Set-based joint limits (:class:`taskprio.tasks.JointLimitTask`, Moe et al. 2016) may sit
in any level: the levels form a :class:`taskprio.stack.Stack`; its problem
(:meth:`~taskprio.stack.Stack.build`, weighted by M) is resolved by the engine, which keeps a
guarded joint's row whenever the resolved acceleration :math:`\ddot q = M^{-1}(\tau - b)`
would drive it out of its safety band.

A model "without hydrodynamics" (:meth:`UnderwaterModel.without_hydrodynamics`) gives the
controller that ignores the fluid, which the case studies compare against.

:class:`VelocityTrackingController` is the kinematic-level alternative: a velocity-level
stack (``taskprio.control.CLIK``) commands :math:`\zeta_d`, and a low-level velocity loop
on the same underwater model tracks it,
:math:`\tau = M(q)\,(\dot\zeta_d + K_v(\zeta_d - \zeta)) + b(q, \zeta)`, allocated to
the thrusters like the torque-level stack.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from taskprio._validation import positive
from taskprio.errors import TaskprioError
from taskprio.hierarchy.solve import cholesky
from taskprio.hierarchy.torque import torque_result
from taskprio.robot import Robot
from taskprio.sim.base import CommandKind, Controller, ControlOutput
from taskprio.stack import Stack
from taskprio.tasks.base import Task
from taskprio.underwater.allocation import AllocationResult, ThrustAllocator
from taskprio.underwater.model import UnderwaterModel

__all__ = ["UnderwaterTaskController", "VelocityTrackingController"]

Array = NDArray[np.float64]

#: Default gain of the low-level velocity loop [1/s]: ten times the task gains of the case
#: studies (their slowest pole 1/s), so that the velocity loop is the fast inner loop.
DEFAULT_VELOCITY_GAIN = 10.0


class _Allocation:
    """The last stage shared by the controllers: base rows of tau to the thrusters."""

    def __init__(self, model: UnderwaterModel, allocator: ThrustAllocator | None) -> None:
        self.model = model
        self.allocator = allocator
        self.nb = (6 if model.floating_base else model.nv) if model.n_thrusters else 0
        self.last: AllocationResult | None = None

    def __call__(self, q: Array, tau: Array, extras: dict[str, Array]) -> Array:
        """The achievable command: base rows B_0 u, joint rows as resolved."""
        command = tau.copy()
        if self.allocator is None or not self.nb:
            return command
        b = self.model.thruster_matrix(q)
        alloc = self.allocator.allocate(b[: self.nb], tau[: self.nb])
        self.last = alloc
        command[: self.nb] = alloc.wrench
        extras["thrust"] = alloc.thrust
        extras["saturated"] = np.array([float(alloc.saturated)])
        return command


class UnderwaterTaskController:
    r"""Prioritized task stack at torque level on an underwater model, with allocation.

    Implements :class:`taskprio.sim.base.Controller` (``command_kind = "torque"``).

    Args:
        model: the controller's model (its hydrodynamics and assumed current).
        levels: tasks per level, highest priority first (rows of a level are stacked), or a
            :class:`taskprio.stack.Stack` (method ``"nakamura"``, exact projectors). A
            :class:`taskprio.tasks.JointLimitTask` may sit in any level.
        allocator: thrust allocator for the base rows (None: no allocation; the command's
            base rows are the resolved wrench).
        inverse: inverse policy of the hierarchy (``"pinv"`` or a
            :mod:`taskprio.inverses` policy), for ``levels`` given as lists.
        dt: the control period [s]; required when a level holds a bound task (e.g.
            :class:`taskprio.underwater.thrust_limits.ThrustLimits`, joint position limits):
            such a stack is then solved as a strict hierarchy with inequalities
            (:meth:`Stack.acceleration <taskprio.stack.Stack.acceleration>` with the weight
            M, that is :func:`taskprio.hierarchy.resolve_hqp`), and
            :math:`\tau = M \dot v + b`.

    Attributes:
        stack: the :class:`~taskprio.stack.Stack` of the levels.
        last_allocation: the :class:`AllocationResult` of the last tick (None before).
    """

    command_kind: CommandKind = "torque"

    def __init__(
        self,
        model: UnderwaterModel,
        levels: Sequence[Sequence[Task]] | Stack,
        *,
        allocator: ThrustAllocator | None = None,
        inverse: Any = "pinv",
        dt: float | None = None,
    ) -> None:
        if isinstance(levels, Stack):
            stack = levels
        else:
            if not levels or any(len(lv) == 0 for lv in levels):
                raise TaskprioError("levels must be a non-empty list of non-empty task lists")
            stack = Stack([list(lv) for lv in levels], inverse=inverse)
        if len(stack) == 0:
            raise TaskprioError("levels must be a non-empty list of non-empty task lists")
        self.model = model
        self.robot = Robot(model.robot.model, name=model.robot.name)
        stack.check(self.robot)
        self.dt = stack.check_period(dt, "UnderwaterTaskController")
        self.stack = stack
        self.level_names = list(stack.level_names)
        self.allocator = allocator
        self._allocation = _Allocation(model, allocator)

    @property
    def levels(self) -> list[list[Task]]:
        """The tasks per level (the stack's)."""
        return self.stack.levels

    @property
    def last_allocation(self) -> AllocationResult | None:
        """The allocation of the last tick (None before the first or without thrusters)."""
        return self._allocation.last

    def __call__(self, t: float, q: Array, v: Array) -> ControlOutput:
        """Torque command (nv,) for the measured state at time t [s]."""
        start = time.perf_counter()
        robot = self.robot
        robot.update(q, v)
        self.stack.update_references(t)
        # robot.update validated (q, v): the model's unchecked per-tick path
        dyn = self.model._terms(robot.q, robot.v, float(t), None)
        mass, bias = dyn.mass_matrix, dyn.bias

        if self.stack.has_bounds:
            bounded = self.stack.acceleration(robot, weight=mass, dt=self.dt)
            tau = mass @ bounded.qddot + bias
            diags, errors = bounded.levels, bounded.errors
        else:
            chol = cholesky(mass)
            problem = self.stack.build(robot, acceleration=True, weight=mass)
            sol = self.stack.solve(problem, chol=chol)
            res = torque_result(sol, chol, bias)
            tau, diags, errors = res.tau, res.levels, Stack.errors(problem, sol)
        extras: dict[str, Array] = {}
        command = self._allocation(q, tau, extras)
        extras["controller_s"] = np.array([time.perf_counter() - start])
        return ControlOutput(
            command=command,
            level_error=np.array([float(np.linalg.norm(e)) for e in errors]),
            sigma_min=np.array([d.sigma_min for d in diags]),
            damping=np.array([d.damping for d in diags]),
            extras=extras,
        )


class VelocityTrackingController:
    r"""A kinematic-level controller's velocity, tracked at torque level on an underwater model.

    Every tick the kinematic controller (``command_kind = "velocity"``, e.g.
    ``taskprio.control.CLIK`` on a :class:`taskprio.stack.Stack` of vehicle tasks, end
    effector and joint limits) gives :math:`\zeta_d` (nv,) [m/s, rad/s; base twist in the
    base frame]; the velocity loop commands

    .. math:: \tau = M(q)\,\bigl(\dot\zeta_d + K_v (\zeta_d - \zeta)\bigr) + b(q, \zeta, t),

    with :math:`\dot\zeta_d` the backward difference of :math:`\zeta_d` over the ticks
    (zero at the first), :math:`M` and :math:`b` those of ``model`` (added mass, damping in
    the assumed current, buoyancy), and allocates the base rows to the thrusters.

    Args:
        model: the velocity loop's model.
        kinematic: the kinematic controller (its ``robot`` and ``level_names`` are used).
        allocator: thrust allocator (None: no allocation).
        velocity_gain: :math:`K_v` [1/s] (> 0).
        feedforward: whether to add :math:`\dot\zeta_d`.

    Attributes:
        last_velocity: the last :math:`\zeta_d`.
    """

    command_kind: CommandKind = "torque"

    def __init__(
        self,
        model: UnderwaterModel,
        kinematic: Controller,
        *,
        allocator: ThrustAllocator | None = None,
        velocity_gain: float = DEFAULT_VELOCITY_GAIN,
        feedforward: bool = True,
    ) -> None:
        if getattr(kinematic, "command_kind", None) != "velocity":
            raise TaskprioError("the kinematic controller must command velocities")
        self.model = model
        self.kinematic = kinematic
        self.robot: Robot = kinematic.robot  # type: ignore[attr-defined]
        self.level_names = list(kinematic.level_names)
        self.velocity_gain = positive(velocity_gain, "velocity_gain")
        self.feedforward = bool(feedforward)
        self.allocator = allocator
        self._allocation = _Allocation(model, allocator)
        self.last_velocity: Array | None = None
        self._last_t = 0.0

    @property
    def last_allocation(self) -> AllocationResult | None:
        """The allocation of the last tick (None before the first or without thrusters)."""
        return self._allocation.last

    def __call__(self, t: float, q: Array, v: Array) -> ControlOutput:
        """Torque command (nv,) tracking the kinematic controller's velocity at (t, q, v)."""
        start = time.perf_counter()
        out = self.kinematic(t, q, v)
        zeta_d = np.asarray(out.command, dtype=float)
        accel = self.velocity_gain * (zeta_d - v)
        if self.feedforward and self.last_velocity is not None and t > self._last_t:
            accel += (zeta_d - self.last_velocity) / (t - self._last_t)
        self.last_velocity, self._last_t = zeta_d.copy(), float(t)
        dyn = self.model.terms(q, v, t)
        tau = dyn.mass_matrix @ accel + dyn.bias
        extras = dict(out.extras)
        extras["velocity_command"] = zeta_d
        command = self._allocation(q, tau, extras)
        extras["controller_s"] = np.array([time.perf_counter() - start])
        return ControlOutput(command, out.level_error, out.sigma_min, out.damping, extras)
