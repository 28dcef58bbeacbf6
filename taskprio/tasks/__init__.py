"""Task types: each gives error, Jacobian and drift from the cached :class:`taskprio.Robot`.

See :mod:`taskprio.tasks.base` for the interface and the targets it builds.
"""

from taskprio.tasks.base import Task, TaskTerms
from taskprio.tasks.bounded import Bounded, OrientationCone, SupportPolygonCoM
from taskprio.tasks.collision import CollisionAvoidance, Obstacle
from taskprio.tasks.criterion import CriterionTask
from taskprio.tasks.frame import FrameTask, OrientationTask, PositionTask, RelativeFrameTask
from taskprio.tasks.gaze import GazeTask
from taskprio.tasks.joint import ComTask, JointLimitTask, JointTask, PostureTask
from taskprio.tasks.limits import (
    JointAccelerationLimits,
    JointPositionLimits,
    JointVelocityLimits,
    TorqueLimits,
)
from taskprio.tasks.momentum import AngularMomentumTask

__all__ = [
    "AngularMomentumTask",
    "Bounded",
    "CollisionAvoidance",
    "ComTask",
    "CriterionTask",
    "FrameTask",
    "GazeTask",
    "JointAccelerationLimits",
    "JointLimitTask",
    "JointPositionLimits",
    "JointTask",
    "JointVelocityLimits",
    "Obstacle",
    "OrientationCone",
    "OrientationTask",
    "PositionTask",
    "PostureTask",
    "RelativeFrameTask",
    "SupportPolygonCoM",
    "Task",
    "TaskTerms",
    "TorqueLimits",
]
