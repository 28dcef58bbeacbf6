"""taskprio: task-priority control of redundant robots.

Prioritized tasks resolved with strict priorities at velocity, acceleration or torque level
(Nakamura 1987, Chiaverini 1997, Khatib 1987/2004, Sentis 2005), simulated on kinematic,
rigid-body, underwater and MuJoCo plants.
"""

from taskprio import inverses, models
from taskprio.errors import SimulationDiverged, TaskprioError, UnknownNameError
from taskprio.robot import Robot

__version__ = "0.1.0"

__all__ = [
    "Robot",
    "SimulationDiverged",
    "TaskprioError",
    "UnknownNameError",
    "__version__",
    "inverses",
    "models",
]
