"""Torque-level resolution of a Stack: :meth:`taskprio.stack.Stack.torque`.

``stack_torque(stack, robot)`` is the function form of ``stack.torque(robot)``.
"""

from __future__ import annotations

from taskprio.robot import Robot
from taskprio.stack import Stack, StackTorqueResult

__all__ = ["StackTorqueResult", "stack_torque"]


def stack_torque(stack: Stack, robot: Robot) -> StackTorqueResult:
    """Joint torques for ``stack`` at the robot's cached state; see :meth:`Stack.torque`."""
    return stack.torque(robot)
