r"""Kinematic controllers on a :class:`taskprio.stack.Stack`.

:class:`CLIK` (closed-loop inverse kinematics) commands the joint velocity
:math:`\dot q` of the stack's velocity-level hierarchy with targets
:math:`\dot x_d + K_p (x_d \ominus x)`; integrated on the configuration manifold
(:meth:`CLIK.step`, or the kinematic plant of :mod:`taskprio.sim`), a fulfilled task yields
zero velocity and a reachable target is approached with the error decaying as
:math:`e^{-K_p t}` per level (in continuous time, while lower levels do not conflict).

:class:`AccelerationController` commands :math:`\ddot q` from the acceleration-level
hierarchy with targets :math:`\ddot x_d + K_d(\dot x_d - \dot x) + K_p e - \dot J v`,
optionally M-weighted; a dynamic plant receives :math:`\tau = M \ddot q + h`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from taskprio.compiled import warm_up
from taskprio.errors import TaskprioError
from taskprio.robot import Robot
from taskprio.sim.base import CommandKind, ControlOutput
from taskprio.stack import Stack

Array = NDArray[np.float64]


#: Messages of a bad ``CLIK(velocity_limit=...)`` (``str.format`` fields in braces).
VELOCITY_LIMIT_SIZE = "velocity_limit must be one number or {nv} (nv) numbers, got shape {shape}"
VELOCITY_LIMIT_VALUE = "velocity_limit[{index}] must be > 0 (inf for no limit), got {value!r}"


def _velocity_limit(value: ArrayLike, nv: int) -> Array:
    """Per-joint speed bounds (nv,) from one number or nv numbers; ``inf`` is no bound."""
    try:
        raw = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as e:
        raise TaskprioError(f"velocity_limit must be real numbers: {e}") from e
    if raw.ndim == 0:
        raw = np.full(nv, float(raw))
    if raw.shape != (nv,):
        raise TaskprioError(VELOCITY_LIMIT_SIZE.format(nv=nv, shape=raw.shape))
    bad = np.flatnonzero(~(raw > 0))  # NaN, zero, negative
    if bad.size:
        i = int(bad[0])
        raise TaskprioError(VELOCITY_LIMIT_VALUE.format(index=i, value=float(raw[i])))
    return raw.copy()


class CLIK:
    """Closed-loop inverse kinematics: the Stack's joint velocity as the command.

    Args:
        robot: the controller's model (its cache is updated every tick).
        stack: the priority levels.
        velocity_limit: optional bound on the joint speeds [rad/s, m/s]: one number for
            every joint or one per joint (nv); ``inf`` means "no limit" (what
            :attr:`Robot.velocity_limits <taskprio.robot.Robot.velocity_limits>` returns where
            the model gives none, so ``velocity_limit=robot.velocity_limits`` works on every
            robot); each bound is > 0 (a zero bound would stop the whole command: it is
            refused). The command is scaled down uniformly (direction kept, so priorities are
            kept) when a joint would exceed its bound; the scale is reported in
            ``extras["velocity_scale"]``.
        dt: the control period [s], passed to every solve; required when the stack holds
            bound tasks (e.g. :class:`~taskprio.tasks.JointPositionLimits`: their velocity
            bounds are the distance to the limit divided by dt).

    Raises:
        TaskprioError: ``velocity_limit`` of the wrong length, NaN, zero or negative
            (:data:`VELOCITY_LIMIT_SIZE`, :data:`VELOCITY_LIMIT_VALUE`); a bad ``dt``, or
            none for a stack with bound tasks.
    """

    command_kind: CommandKind = "velocity"

    def __init__(
        self,
        robot: Robot,
        stack: Stack,
        *,
        velocity_limit: ArrayLike | None = None,
        dt: float | None = None,
    ):
        stack.check(robot)
        self.dt = stack.check_period(dt, "CLIK")
        warm_up()  # compile or load the resolver kernels before the first tick
        self.robot = robot
        self.stack = stack
        self.level_names = stack.level_names
        if velocity_limit is None:
            self.velocity_limit: Array | None = None
        else:
            self.velocity_limit = _velocity_limit(velocity_limit, robot.nv)

    def __call__(self, t: float, q: Array, v: Array) -> ControlOutput:
        """Joint velocity for the measured configuration q at time t (v is not used)."""
        return self._command(t, q, self.dt)

    def _command(self, t: float, q: Array, dt: float | None) -> ControlOutput:
        """The command at (t, q), the stack solved for the control period dt."""
        self.stack.update_references(t)
        self.robot.update(q)
        res = self.stack.velocity(self.robot, dt=dt)
        qdot = res.qdot
        extras: dict[str, Array] = {}
        if self.velocity_limit is not None:
            ratio = float(np.max(np.abs(qdot) / self.velocity_limit))
            scale = 1.0 / ratio if ratio > 1.0 else 1.0
            qdot = qdot * scale
            extras["velocity_scale"] = np.array(scale)
        return ControlOutput(qdot, res.error_norms, res.sigma_mins, res.dampings, extras)

    def step(self, q: ArrayLike, dt: float, t: float = 0.0) -> tuple[Array, ControlOutput]:
        """One CLIK step: command at (t, q), then integrate on the manifold for dt seconds.

        The stack is solved for this ``dt`` (bound tasks included).
        """
        qq = self.robot.check_configuration(q)
        out = self._command(t, qq, self.stack.check_period(dt, "CLIK.step"))
        return self.robot.integrate(qq, out.command, dt), out


class AccelerationController:
    """Acceleration-resolved control: the Stack's joint acceleration as the command.

    Args:
        robot: the controller's model.
        stack: the priority levels.
        weighted: use the mass matrix as the weight of every inverse (dynamically consistent
            null spaces).
        dt: the control period [s], passed to every solve; required when the stack holds
            bound tasks.

    Raises:
        TaskprioError: a bad ``dt``, or none for a stack with bound tasks.
    """

    command_kind: CommandKind = "acceleration"

    def __init__(
        self, robot: Robot, stack: Stack, *, weighted: bool = False, dt: float | None = None
    ) -> None:
        stack.check(robot)
        self.dt = stack.check_period(dt, "AccelerationController")
        warm_up()  # compile or load the resolver kernels before the first tick
        self.robot = robot
        self.stack = stack
        self.weighted = weighted
        self.level_names = stack.level_names

    def __call__(self, t: float, q: Array, v: Array) -> ControlOutput:
        """Joint acceleration for the measured state (q, v) at time t."""
        self.stack.update_references(t)
        self.robot.update(q, v)
        weight = self.robot.mass_matrix if self.weighted else None
        res = self.stack.acceleration(self.robot, weight=weight, dt=self.dt)
        return ControlOutput(res.qddot, res.error_norms, res.sigma_mins, res.dampings)
