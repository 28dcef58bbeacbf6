"""Prioritized resolution of stacked linear tasks at velocity, acceleration and torque level.

Pure numerics: matrices in, a solution and per-level diagnostics out.
"""

from taskprio.hierarchy.results import (
    AccelerationResult,
    LevelDiagnostics,
    TorqueResult,
    VelocityResult,
)

__all__ = ["AccelerationResult", "LevelDiagnostics", "TorqueResult", "VelocityResult"]
