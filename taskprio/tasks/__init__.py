"""Task types: each gives error, Jacobian and drift from the cached :class:`taskprio.Robot`.

See :mod:`taskprio.tasks.base` for the interface and the targets it builds.
"""

from taskprio.tasks.base import Task, TaskTerms
from taskprio.tasks.criterion import CriterionTask
from taskprio.tasks.frame import FrameTask, OrientationTask, PositionTask, RelativeFrameTask
from taskprio.tasks.joint import ComTask, JointLimitTask, JointTask, PostureTask

__all__ = [
    "ComTask",
    "CriterionTask",
    "FrameTask",
    "JointLimitTask",
    "JointTask",
    "OrientationTask",
    "PositionTask",
    "PostureTask",
    "RelativeFrameTask",
    "Task",
    "TaskTerms",
]
