"""taskprio: task-priority control of redundant robots.

Prioritized tasks resolved with strict priorities at velocity, acceleration or torque level
(Nakamura 1987, Chiaverini 1997, Khatib 1987/2004, Sentis 2005), simulated on kinematic,
rigid-body, underwater and MuJoCo plants.
"""

from taskprio import inverses, models
from taskprio.errors import SimulationDiverged, TaskprioError, UnknownNameError
from taskprio.hierarchy import (
    Level,
    resolve_acceleration,
    resolve_hqp,
    resolve_torque,
    resolve_velocity,
)
from taskprio.inverses import Damped, InversePolicy, LowIsotropic, Pinv, VariableDamping
from taskprio.robot import Robot
from taskprio.sim import simulate
from taskprio.stack import Stack
from taskprio.tasks import (
    AngularMomentumTask,
    Bounded,
    CollisionAvoidance,
    ComTask,
    CriterionTask,
    FrameTask,
    GazeTask,
    JointAccelerationLimits,
    JointLimitTask,
    JointPositionLimits,
    JointTask,
    JointVelocityLimits,
    Obstacle,
    OrientationCone,
    OrientationTask,
    PositionTask,
    PostureTask,
    RelativeFrameTask,
    SupportPolygonCoM,
    Task,
    TorqueLimits,
)

__version__ = "0.1.0"

__all__ = [
    "AngularMomentumTask",
    "Bounded",
    "CollisionAvoidance",
    "ComTask",
    "CriterionTask",
    "Damped",
    "FrameTask",
    "GazeTask",
    "InversePolicy",
    "JointAccelerationLimits",
    "JointLimitTask",
    "JointPositionLimits",
    "JointTask",
    "JointVelocityLimits",
    "Level",
    "LowIsotropic",
    "Obstacle",
    "OrientationCone",
    "OrientationTask",
    "Pinv",
    "PositionTask",
    "PostureTask",
    "RelativeFrameTask",
    "Robot",
    "SimulationDiverged",
    "Stack",
    "SupportPolygonCoM",
    "Task",
    "TaskprioError",
    "TorqueLimits",
    "UnknownNameError",
    "VariableDamping",
    "__version__",
    "inverses",
    "models",
    "resolve_acceleration",
    "resolve_hqp",
    "resolve_torque",
    "resolve_velocity",
    "simulate",
]
