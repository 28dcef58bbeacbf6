r"""Torque-level resolution of a :class:`taskprio.Stack`: ``stack.torque(robot)``.

The stack's levels give :math:`(J_k, a_k)` with the acceleration targets of the tasks,
:math:`a_k = \ddot x_d + K_d(\dot x_d - J_k v) + K_p e - \dot J_k v` (see
:mod:`taskprio.tasks.base`), and :func:`taskprio.hierarchy.torque.resolve_torque` turns them
into torques with the robot's cached :math:`M(q)` and :math:`h(q, v)`:
every feasible level then gets :math:`J_k \ddot q = a_k` with dynamically consistent null
spaces (Khatib 2004, Sentis 2005). Set-based joint-limit tasks are activated as in
:meth:`taskprio.Stack.acceleration` (solve, activate the guarded joints the solution drives
outward, solve again).

The torque hierarchy is the recursion on the projected Jacobians in the :math:`M^{-1}`
metric with exact projectors; a stack set to ``method="chiaverini"`` or
``projector="damped"`` is refused rather than silently solved another way. Inverse policies
(one for all levels or one per level) are honoured.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from taskprio.errors import TaskprioError
from taskprio.hierarchy.results import LevelDiagnostics, TorqueResult
from taskprio.hierarchy.torque import resolve_torque
from taskprio.robot import Robot
from taskprio.stack import Stack
from taskprio.tasks.joint import JointLimitTask

__all__ = ["StackTorqueResult", "stack_torque"]

Array = NDArray[np.float64]

#: Diagnostics of a level that has no rows this tick (all its set-based rows inactive).
_INACTIVE = LevelDiagnostics(float("inf"), 0.0, 0, np.zeros(0))


@dataclass(frozen=True)
class StackTorqueResult(TorqueResult):
    """:class:`TorqueResult` with one entry per stack level and the task errors.

    Attributes:
        errors: per level, the stacked task errors e = x_d - x (empty when inactive).
    """

    errors: tuple[Array, ...] = ()

    @property
    def error_norms(self) -> Array:
        """Norm of each level's error (0.0 for an inactive level), shape (L,)."""
        return np.array([float(np.linalg.norm(e)) for e in self.errors])


def stack_torque(stack: Stack, robot: Robot) -> StackTorqueResult:
    r"""Joint torques for the stack at the robot's cached state (q, v).

    Args:
        stack: the priority levels; their references must already be sampled
            (:meth:`taskprio.Stack.update_references`).
        robot: the robot, updated at the current (q, v) (its M and h are read).

    Returns:
        :class:`StackTorqueResult`: ``tau`` [N m, N], the model acceleration ``qddot``, one
        :class:`LevelDiagnostics` per stack level (``sigma_min = inf`` for a level with no
        active rows), and the task errors.

    Raises:
        TaskprioError: an empty stack, a method or projector the torque hierarchy does not
            implement, a robot without masses.
    """
    if stack.method != "nakamura" or stack.projector != "exact":
        raise TaskprioError(
            f"stack.torque resolves the dynamically consistent recursion (method 'nakamura', "
            f"projector 'exact'); this stack has method {stack.method!r} and projector "
            f"{stack.projector!r}"
        )
    M = robot.mass_matrix
    h = robot.nonlinear_effects
    limit_tasks = [t for t in stack.tasks if isinstance(t, JointLimitTask)]
    for t in limit_tasks:
        t.set_active(np.zeros_like(t.active))
    guarded = sum(t.active.size for t in limit_tasks)
    for _ in range(guarded + 1):
        mats, index, errors = stack._assemble(robot, True)
        if mats:
            res = resolve_torque(mats, mass_matrix=M, bias=h, inverse=stack._level_inverse(index))
            tau, qddot, diags = res.tau, res.qddot, res.levels
        else:
            tau, qddot, diags = h.copy(), np.zeros(robot.nv), ()
        if not stack._activate(robot, limit_tasks, qddot, True):
            break
    full = [_INACTIVE] * len(stack)
    for k, d in zip(index, diags):
        full[k] = d
    return StackTorqueResult(tau, qddot, tuple(full), tuple(errors))
