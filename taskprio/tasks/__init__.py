"""Task types: each gives error, Jacobian and drift from the cached :class:`taskprio.Robot`.

See :mod:`taskprio.tasks.base` for the interface and the targets it builds.
"""

from taskprio.tasks.base import Task, TaskTerms
from taskprio.tasks.criterion import CriterionTask
from taskprio.tasks.frame import FrameTask, OrientationTask, PositionTask, RelativeFrameTask
from taskprio.tasks.gaze import GazeTask
from taskprio.tasks.joint import ComTask, JointLimitTask, JointTask, PostureTask
from taskprio.tasks.momentum import AngularMomentumTask

__all__ = [
    "AngularMomentumTask",
    "ComTask",
    "CriterionTask",
    "FrameTask",
    "GazeTask",
    "JointLimitTask",
    "JointTask",
    "OrientationTask",
    "PositionTask",
    "PostureTask",
    "RelativeFrameTask",
    "Task",
    "TaskTerms",
]
