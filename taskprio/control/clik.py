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

from taskprio._validation import positive
from taskprio.compiled import warm_up
from taskprio.robot import Robot
from taskprio.sim.base import CommandKind, ControlOutput
from taskprio.stack import Stack

Array = NDArray[np.float64]


def _diagnostics(result: object) -> tuple[Array, Array]:
    levels = result.levels  # type: ignore[attr-defined]
    return (np.array([d.sigma_min for d in levels]), np.array([d.damping for d in levels]))


class CLIK:
    """Closed-loop inverse kinematics: the Stack's joint velocity as the command.

    Args:
        robot: the controller's model (its cache is updated every tick).
        stack: the priority levels.
        velocity_limit: optional bound on the joint speed [rad/s]: the command is scaled down
            uniformly (direction kept, so priorities are kept) when a joint would exceed its
            bound; the scale is reported in ``extras["velocity_scale"]``.
    """

    command_kind: CommandKind = "velocity"

    def __init__(self, robot: Robot, stack: Stack, *, velocity_limit: ArrayLike | None = None):
        stack.check(robot)
        warm_up()  # compile or load the resolver kernels before the first tick
        self.robot = robot
        self.stack = stack
        self.level_names = stack.level_names
        if velocity_limit is None:
            self.velocity_limit: Array | None = None
        else:
            lim = np.broadcast_to(np.asarray(velocity_limit, dtype=float), (robot.nv,)).copy()
            for x in lim:
                positive(x, "velocity_limit")
            self.velocity_limit = lim

    def __call__(self, t: float, q: Array, v: Array) -> ControlOutput:
        """Joint velocity for the measured configuration q at time t (v is not used)."""
        self.stack.update_references(t)
        self.robot.update(q)
        res = self.stack.velocity(self.robot)
        qdot = res.qdot
        extras: dict[str, Array] = {}
        if self.velocity_limit is not None:
            ratio = float(np.max(np.abs(qdot) / self.velocity_limit))
            scale = 1.0 / ratio if ratio > 1.0 else 1.0
            qdot = qdot * scale
            extras["velocity_scale"] = np.array(scale)
        sigma, damping = _diagnostics(res)
        return ControlOutput(qdot, res.error_norms, sigma, damping, extras)

    def step(self, q: ArrayLike, dt: float, t: float = 0.0) -> tuple[Array, ControlOutput]:
        """One CLIK step: command at (t, q), then integrate on the manifold for dt seconds."""
        qq = self.robot.check_configuration(q)
        out = self(t, qq, np.zeros(self.robot.nv))
        return self.robot.integrate(qq, out.command, dt), out


class AccelerationController:
    """Acceleration-resolved control: the Stack's joint acceleration as the command.

    Args:
        robot: the controller's model.
        stack: the priority levels.
        weighted: use the mass matrix as the weight of every inverse (dynamically consistent
            null spaces).
    """

    command_kind: CommandKind = "acceleration"

    def __init__(self, robot: Robot, stack: Stack, *, weighted: bool = False) -> None:
        stack.check(robot)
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
        res = self.stack.acceleration(self.robot, weight=weight)
        sigma, damping = _diagnostics(res)
        return ControlOutput(res.qddot, res.error_norms, sigma, damping)
