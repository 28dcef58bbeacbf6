"""Prioritized resolution of stacked linear tasks at velocity, acceleration and torque level.

Pure numerics: matrices in, a solution and per-level diagnostics out. The recursion and its
rules are stated once in :mod:`taskprio.hierarchy.reference` (the NumPy reference); the
compiled engine (:mod:`taskprio.hierarchy.engine`) follows them. :func:`resolve` solves a
:class:`Problem` (what :meth:`taskprio.Stack.build` returns) on a chosen backend; the
functions ``resolve_velocity``, ``resolve_acceleration`` and ``resolve_torque`` take levels as
``(J_k, b_k)`` pairs.
"""

from taskprio.hierarchy.hqp import HQPLevel, HQPResult, HQPWarmStart, Level, resolve_hqp
from taskprio.hierarchy.problem import BACKENDS, Problem, Solution, validate_levels
from taskprio.hierarchy.reference import LOST_DIRECTION_TOL, NOISE_MARGIN
from taskprio.hierarchy.results import (
    AccelerationResult,
    LevelDiagnostics,
    TorqueResult,
    VelocityResult,
)
from taskprio.hierarchy.solve import resolve
from taskprio.hierarchy.torque import resolve_torque
from taskprio.hierarchy.velocity import resolve_acceleration, resolve_velocity

__all__ = [
    "BACKENDS",
    "LOST_DIRECTION_TOL",
    "NOISE_MARGIN",
    "AccelerationBatchResult",
    "AccelerationResult",
    "BatchEntryError",
    "BatchSolution",
    "HQPLevel",
    "HQPResult",
    "HQPWarmStart",
    "Level",
    "LevelDiagnostics",
    "Problem",
    "Solution",
    "TorqueResult",
    "VelocityBatchResult",
    "VelocityResult",
    "resolve",
    "resolve_acceleration",
    "resolve_acceleration_batch",
    "resolve_hqp",
    "resolve_torque",
    "resolve_velocity",
    "resolve_velocity_batch",
    "solve_batch",
    "validate_levels",
]
