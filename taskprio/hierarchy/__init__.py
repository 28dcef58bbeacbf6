"""Prioritized resolution of stacked linear tasks at velocity, acceleration and torque level.

Pure numerics: matrices in, a solution and per-level diagnostics out. See
:mod:`taskprio.hierarchy.velocity` for the velocity/acceleration recursions and
:mod:`taskprio.hierarchy.torque` for the dynamically consistent torque hierarchy.
"""

from taskprio.hierarchy.results import (
    AccelerationResult,
    LevelDiagnostics,
    TorqueResult,
    VelocityResult,
)
from taskprio.hierarchy.torque import resolve_torque
from taskprio.hierarchy.velocity import (
    LOST_DIRECTION_TOL,
    resolve_acceleration,
    resolve_velocity,
    validate_levels,
)

__all__ = [
    "LOST_DIRECTION_TOL",
    "AccelerationResult",
    "LevelDiagnostics",
    "TorqueResult",
    "VelocityResult",
    "resolve_acceleration",
    "resolve_torque",
    "resolve_velocity",
    "validate_levels",
]
