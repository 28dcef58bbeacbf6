r"""Strict task priorities at velocity and acceleration level: the public resolvers.

Levels are pairs :math:`(J_k, b_k)`, :math:`J_k \in \mathbb{R}^{m_k \times n}`, highest priority
first; the unknown x is :math:`\dot q` (velocity level, :math:`b_k = \dot x^*_k`) or
:math:`\ddot q` (acceleration level, :math:`b_k = \ddot x^*_k - \dot J_k \dot q`). The
recursion, its thresholds and its tolerances are stated once, in
:mod:`taskprio.hierarchy.reference`; these functions validate the levels, build a
:class:`~taskprio.hierarchy.problem.Problem` and resolve it on the chosen backend.
"""

from __future__ import annotations

from collections.abc import Sequence

from numpy.typing import ArrayLike

from taskprio.hierarchy.problem import Problem, validate_levels
from taskprio.hierarchy.reference import LOST_DIRECTION_TOL
from taskprio.hierarchy.results import AccelerationResult, VelocityResult
from taskprio.hierarchy.solve import resolve
from taskprio.inverses import InverseSpec

__all__ = [
    "LOST_DIRECTION_TOL",
    "InverseSpec",
    "resolve_acceleration",
    "resolve_velocity",
    "validate_levels",
]


def resolve_velocity(
    levels: Sequence[tuple[ArrayLike, ArrayLike]],
    *,
    method: str = "nakamura",
    inverse: InverseSpec | Sequence[InverseSpec] = "pinv",
    projector: str = "exact",
    weight: ArrayLike | None = None,
    backend: str = "auto",
) -> VelocityResult:
    r"""Joint velocity for strictly prioritized velocity tasks :math:`J_k \dot q = \dot x_k`.

    ``method="nakamura"`` (Nakamura 1987, any number of levels as Siciliano and Slotine
    1991): :math:`x_k = x_{k-1} + (J_k N_{k-1})^\# (b_k - J_k x_{k-1})`.
    ``method="chiaverini"`` (Chiaverini 1997, generalized):
    :math:`x = \sum_k N_{k-1} J_k^\# b_k`.

    Args:
        levels: sequence of ``(J_k, xdot_k)``, J_k of shape (m_k, n), m_k >= 1, highest
            priority first.
        method: ``"nakamura"`` or ``"chiaverini"``.
        inverse: ``"pinv"`` or an inverse policy (:mod:`taskprio.inverses`, or any object
            with the :class:`~taskprio.inverses.InversePolicy` filter), one for all levels or
            a sequence with one per level.
        projector: ``"exact"`` (orthogonal projector of the stacked Jacobian) or ``"damped"``
            (built from the damped inverse; leaks; Chiaverini only).
        weight: optional SPD metric (n, n) making every inverse the weighted one.
        backend: ``"auto"`` (the compiled engine where it can answer), ``"reference"`` or
            ``"compiled"``.

    Returns:
        :class:`VelocityResult` with ``qdot``, per-level diagnostics, ``backend`` and
        ``handed_over``.

    Raises:
        TaskprioError: empty stack, a level with zero rows, mismatched shapes, non-finite or
            overflowing entries, unknown method/projector/inverse/backend. Singular or
            conflicting levels never raise.
    """
    sol = resolve(
        Problem.from_levels(
            levels, method=method, inverse=inverse, projector=projector, weight=weight
        ),
        backend,
    )
    return VelocityResult(sol.x, sol.levels, sol.backend, sol.handed_over)


def resolve_acceleration(
    levels: Sequence[tuple[ArrayLike, ArrayLike]],
    *,
    method: str = "nakamura",
    inverse: InverseSpec | Sequence[InverseSpec] = "pinv",
    projector: str = "exact",
    weight: ArrayLike | None = None,
    backend: str = "auto",
) -> AccelerationResult:
    r"""Joint acceleration for prioritized tasks :math:`J_k \ddot q = a_k`.

    :math:`a_k = \ddot x^*_k - \dot J_k \dot q` is supplied by the tasks (reference
    acceleration with feedback, minus the drift). Same hierarchy and arguments as
    :func:`resolve_velocity`; with ``weight=M`` (the mass matrix) every inverse is
    M-weighted, which makes the null spaces dynamically consistent and
    :math:`\tau = M \ddot q + h` the torque-level hierarchy.
    """
    sol = resolve(
        Problem.from_levels(
            levels, method=method, inverse=inverse, projector=projector, weight=weight
        ),
        backend,
    )
    return AccelerationResult(sol.x, sol.levels, sol.backend, sol.handed_over)
