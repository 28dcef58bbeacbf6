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

A model "without hydrodynamics" (:meth:`UnderwaterModel.without_hydrodynamics`) gives the
controller that ignores the fluid, which the case studies compare against.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from taskprio.errors import TaskprioError
from taskprio.robot import Robot
from taskprio.sim.base import CommandKind, ControlOutput
from taskprio.tasks.base import Task
from taskprio.underwater.allocation import ThrustAllocator
from taskprio.underwater.model import UnderwaterModel

__all__ = ["UnderwaterTaskController"]

Array = NDArray[np.float64]


def _resolve_torque(
    levels: list[tuple[Array, Array]], mass: Array, bias: Array, inverse: object
) -> tuple[Array, list[float], list[float]]:
    """resolve_torque of taskprio.hierarchy (sigma_min and damping per level)."""
    from taskprio.hierarchy.torque import resolve_torque

    res = resolve_torque(levels, mass_matrix=mass, bias=bias, inverse=inverse)  # type: ignore[arg-type]
    return (
        res.tau,
        [lv.sigma_min for lv in res.levels],
        [lv.damping for lv in res.levels],
    )


class UnderwaterTaskController:
    """Prioritized task stack at torque level on an underwater model, with allocation.

    Implements :class:`taskprio.sim.base.Controller` (``command_kind = "torque"``).

    Args:
        model: the controller's model (its hydrodynamics and assumed current).
        levels: tasks per level, highest priority first (rows of a level are stacked).
        allocator: thrust allocator for the base rows (None: no allocation; the command's
            base rows are the resolved wrench).
        inverse: inverse policy of the hierarchy (``"pinv"`` or a
            :mod:`taskprio.inverses` policy).

    Attributes:
        last_allocation: the :class:`AllocationResult` of the last tick.
    """

    command_kind: CommandKind = "torque"

    def __init__(
        self,
        model: UnderwaterModel,
        levels: Sequence[Sequence[Task]],
        *,
        allocator: ThrustAllocator | None = None,
        inverse: object = "pinv",
    ) -> None:
        if not levels or any(len(lv) == 0 for lv in levels):
            raise TaskprioError("levels must be a non-empty list of non-empty task lists")
        self.model = model
        self.robot = Robot(model.robot.model, name=model.robot.name)
        self.levels = [list(lv) for lv in levels]
        self.level_names = ["+".join(t.name for t in lv) for lv in self.levels]
        self.allocator = allocator
        self.inverse = inverse
        self.last_allocation = None
        self._nb = 6 if model.floating_base else 0

    def __call__(self, t: float, q: Array, v: Array) -> ControlOutput:
        """Torque command (nv,) for the measured state at time t [s]."""
        start = time.perf_counter()
        robot = self.robot
        robot.update(q, v)
        stack: list[tuple[Array, Array]] = []
        errors = []
        for level in self.levels:
            js, targets, es = [], [], []
            for task in level:
                task.update_reference(t)
                terms = task.evaluate(robot)
                js.append(terms.jacobian)
                targets.append(task.acceleration_target(terms, robot.v))
                es.append(terms.error)
            stack.append((np.vstack(js), np.concatenate(targets)))
            errors.append(float(np.linalg.norm(np.concatenate(es))))
        dyn = self.model.terms(q, v, t)
        tau, sigma, damping = _resolve_torque(stack, dyn.mass_matrix, dyn.bias, self.inverse)
        command = tau.copy()
        extras: dict[str, Array] = {}
        if self.allocator is not None and self.model.n_thrusters:
            b = self.model.thruster_matrix(q)
            nb = self._nb if self._nb else self.model.nv
            alloc = self.allocator.allocate(b[:nb], tau[:nb])
            self.last_allocation = alloc  # type: ignore[assignment]
            command[:nb] = alloc.wrench
            extras["thrust"] = alloc.thrust
            extras["saturated"] = np.array([float(alloc.saturated)])
        extras["controller_s"] = np.array([time.perf_counter() - start])
        return ControlOutput(
            command=command,
            level_error=np.array(errors),
            sigma_min=np.array(sigma),
            damping=np.array(damping),
            extras=extras,
        )
