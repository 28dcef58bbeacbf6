"""Typed results of the resolvers: the solution and per-level diagnostics."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


@dataclass(frozen=True)
class LevelDiagnostics:
    r"""What one priority level saw and got.

    Attributes:
        sigma_min: smallest singular value of the level's projected Jacobian
            :math:`J_k N_{k-1}` (in the weighted metric when a weight is used); 0.0 when the
            level has lost a direction (rank below min(m_k, n)); inf for a level without rows.
        damping: damping factor :math:`\lambda` applied to the level's smallest direction.
        rank: numerical rank of :math:`J_k N_{k-1}`: singular values above the level's floor
            (``LOST_DIRECTION_TOL * ||J_k||_F``, raised by the projector round-off of
            ill-conditioned higher levels; see :mod:`taskprio.hierarchy.reference`).
        residual: :math:`J_k x - b_k` for the final solution x (velocity, acceleration), shape
            (m_k,): how far the level is from its target.
    """

    sigma_min: float
    damping: float
    rank: int
    residual: Array

    @property
    def residual_norm(self) -> float:
        """Euclidean norm of :attr:`residual`."""
        return float(np.linalg.norm(self.residual))


@dataclass(frozen=True)
class VelocityResult:
    """Result of :func:`taskprio.hierarchy.resolve_velocity`.

    Attributes:
        qdot: joint velocity (n,).
        levels: one :class:`LevelDiagnostics` per level, highest priority first.
        backend: the path that produced it: ``"reference"`` or ``"compiled"``.
        handed_over: True when the engine gave the solve to the reference.
    """

    qdot: Array
    levels: tuple[LevelDiagnostics, ...]
    backend: str = "reference"
    handed_over: bool = False


@dataclass(frozen=True)
class AccelerationResult:
    """Result of :func:`taskprio.hierarchy.resolve_acceleration`.

    Attributes:
        qddot: joint acceleration (n,).
        levels: one :class:`LevelDiagnostics` per level (residual J_k qddot - a_k).
        backend: the path that produced it: ``"reference"`` or ``"compiled"``.
        handed_over: True when the engine gave the solve to the reference.
    """

    qddot: Array
    levels: tuple[LevelDiagnostics, ...]
    backend: str = "reference"
    handed_over: bool = False


@dataclass(frozen=True)
class TorqueResult:
    """Result of :func:`taskprio.hierarchy.resolve_torque`.

    Attributes:
        tau: joint torques (n,).
        qddot: the joint acceleration these torques produce under the given model,
            M^-1 (tau - h).
        levels: one :class:`LevelDiagnostics` per level (residual J_k qddot - a_k).
        backend: the path that produced it: ``"reference"`` or ``"compiled"``.
        handed_over: True when the engine gave the solve to the reference.
    """

    tau: Array
    qddot: Array
    levels: tuple[LevelDiagnostics, ...]
    backend: str = "reference"
    handed_over: bool = False
