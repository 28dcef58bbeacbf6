r"""Strict task priorities at torque level: dynamically consistent hierarchies.

Levels are pairs :math:`(J_k, a_k)`, highest priority first, with
:math:`a_k = \ddot x^*_k - \dot J_k \dot q` the commanded task acceleration minus the drift.
The robot obeys :math:`M(q)\ddot q + h(q, \dot q) = \tau` with
:math:`h = C(q, \dot q)\dot q + g(q)` (Pinocchio's ``nonLinearEffects``).

The torque is the Sentis (2005) recursion, which generalizes Khatib et al. (2004)
from a task and a posture to n levels. With :math:`N_{0} = I` and
:math:`J_{k|p} = J_k N_{k-1}` the Jacobian of level k restricted to the motions the higher
levels leave free,

.. math::
    \Lambda_{k|p} &= (J_{k|p} M^{-1} J_{k|p}^T)^{-1}, \qquad
    \bar J_{k|p} = M^{-1} J_{k|p}^T \Lambda_{k|p}, \\
    F_k &= \Lambda_{k|p}\,\bigl(a_k - J_k \ddot q_{k-1}\bigr), \qquad
    \ddot q_{k} = \ddot q_{k-1} + \bar J_{k|p} (a_k - J_k \ddot q_{k-1}), \\
    N_k &= N_{k-1} - \bar J_{k|p} J_{k|p}, \\
    \tau &= h + \sum_k J_{k|p}^T F_k = M \ddot q_L + h,

where :math:`\ddot q_{k-1} = M^{-1} \sum_{j<k} J_{j|p}^T F_j` is the acceleration the higher
levels already produce, so :math:`J_k \ddot q_{k-1}` is the term Khatib et al. (2004) subtract
from :math:`F^*_p` (the acceleration of level k induced by the higher levels' control).
Compensating the whole of h is Khatib's :math:`\mu_{k|p} + p_{k|p}` for every level plus the
bias left in the last null space (:math:`N_L^T h`); with one level it is Khatib's (1987)
:math:`\Gamma = J^T(\Lambda F^* + \mu + p) + N^T \Gamma_0` with :math:`\Gamma_0 = h`.

When :math:`\Lambda_{k|p}` does not exist (:math:`J_{k|p}` loses rank: a kinematic or an
algorithmic singularity) its pseudo-inverse is used (Khatib et al. 2004):
:math:`F_k = (J_{k|p} M^{-1} J_{k|p}^T)^{+}(\cdot)`; the level then gets the
M-weighted least-squares acceleration, and the higher levels are still untouched.

**Computation.** The recursion is the one of :mod:`taskprio.hierarchy.reference`, run by
:func:`taskprio.hierarchy.resolve` on the compiled engine (or the reference, as ``backend``
says) with the weight M. With the Cholesky factor
:math:`M = L L^T` and :math:`z = L^T \ddot q`,
:math:`\Lambda_{k|p}^{-1} = B_k B_k^T` with :math:`B_k = J_k L^{-T} P_{k-1}`, and
:math:`P_k = L^T N_k L^{-T}` is an orthogonal projector. So the recursion is the Euclidean
one on :math:`B_k`: one SVD :math:`B_k = U \Sigma V^T` per level,
:math:`z \mathrel{+}= V f(\Sigma) U^T (a_k - J_k L^{-T} z)`,
:math:`P_k = P_{k-1} - V_r V_r^T` (the r directions with nonzero singular values), then
:math:`\ddot q = L^{-T} z` and :math:`\tau = M \ddot q + h`. :math:`M^{-1}` is never formed.
The singular values of :math:`B_k` are the square roots of the eigenvalues of
:math:`\Lambda_{k|p}^{-1}` ("in the :math:`M^{-1}` metric"), and the inverse policy acts on
them: :math:`f(\sigma) = 1/\sigma` (:class:`~taskprio.inverses.Pinv`) gives
:math:`\Lambda_{k|p}` or its pseudo-inverse, :math:`f(\sigma) = \sigma/(\sigma^2+\lambda^2)`
(:class:`~taskprio.inverses.Damped`, :class:`~taskprio.inverses.VariableDamping`,
:class:`~taskprio.inverses.LowIsotropic`) gives the damped
:math:`(\Lambda_{k|p}^{-1} + \lambda^2 I)^{-1}` of singularity-robust control. The null space
is always the exact (rank-based) one, so a damped level never disturbs the levels above it.

A singular value below :data:`~taskprio.hierarchy.reference.LOST_DIRECTION_TOL`
:math:`\|J_k L^{-T}\|_F` (raised by the round-off that ill-conditioned higher levels leave in
the projector, as in :mod:`taskprio.hierarchy.reference`) counts as zero: a direction already
fixed by the higher levels. The recursion itself is the velocity resolver's, run on
:math:`J_k L^{-T}`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_matrix, as_spd, as_vector
from taskprio.errors import TaskprioError
from taskprio.hierarchy.problem import Problem, Solution, validate_levels
from taskprio.hierarchy.results import TorqueResult
from taskprio.hierarchy.solve import resolve
from taskprio.inverses import InverseSpec

__all__ = ["resolve_torque", "torque_result"]

Array = NDArray[np.float64]


def resolve_torque(
    levels: Sequence[tuple[ArrayLike, ArrayLike]],
    *,
    mass_matrix: ArrayLike,
    bias: ArrayLike,
    inverse: InverseSpec | Sequence[InverseSpec] = "pinv",
    backend: str = "auto",
) -> TorqueResult:
    r"""Joint torques for strictly prioritized task accelerations (Khatib 2004, Sentis 2005).

    Every level whose restricted Jacobian :math:`J_k N_{k-1}` has full row rank gets
    :math:`J_k \ddot q = a_k` exactly under the model :math:`M \ddot q + h = \tau`; a
    rank-deficient level gets the M-weighted least-squares acceleration (the pseudo-inverse
    fallback); lower levels act only through dynamically consistent null spaces
    (:math:`J_j M^{-1} N_{k}^T = 0` for j <= k). See the module docstring for the recursion.

    Args:
        levels: sequence of ``(J_k, a_k)``: J_k (m_k, n) the task Jacobian, a_k (m_k,) the
            commanded task acceleration minus the drift, :math:`\ddot x^*_k - \dot J_k \dot q`,
            in the task's units (m/s^2, rad/s^2), highest priority first.
        mass_matrix: joint-space inertia M(q) (n, n), symmetric positive definite
            [kg m^2, kg].
        bias: h(q, qdot) = C(q, qdot) qdot + g(q) (n,) [N m, N].
        inverse: ``"pinv"`` (exact, with the pseudo-inverse fallback) or an inverse
            policy of :mod:`taskprio.inverses` applied to the singular values of
            :math:`J_{k|p} L^{-T}` (the inverse of :math:`\Lambda_{k|p}^{-1}` in the
            :math:`M^{-1}` metric); one for all levels or a sequence with one per level.
        backend: ``"auto"``, ``"reference"`` or ``"compiled"`` (as
            :func:`~taskprio.hierarchy.resolve_velocity`).

    Returns:
        :class:`~taskprio.hierarchy.TorqueResult`: ``tau`` (n,) [N m, N], ``qddot`` (n,) =
        :math:`M^{-1}(\tau - h)`, and per level the smallest singular value of
        :math:`J_{k|p} L^{-T}` (0.0 once a direction is lost), the damping applied, the rank,
        and the residual :math:`J_k \ddot q - a_k`.

    Raises:
        TaskprioError: empty stack, a level with zero rows, mismatched shapes, non-finite
            entries, a mass matrix that is not symmetric positive definite, an unknown inverse.
            Singular or conflicting levels never raise.
    """
    first = validate_levels(levels)
    n = first[0][0].shape[1]
    chol = as_spd(mass_matrix, "mass_matrix", size=n)  # names an asymmetric or indefinite M
    M = as_matrix(mass_matrix, "mass_matrix", cols=n)
    h = as_vector(bias, "bias", size=n)
    # M is validated (and factored) once, above, under its own name.
    problem = replace(Problem.from_levels(first, inverse=inverse), weight=M, chol=chol)
    return torque_result(resolve(problem, backend), chol, h)


def torque_result(solution: Solution, chol: Array, bias: Array) -> TorqueResult:
    r"""The torques of an M-weighted solve: :math:`\tau = M \ddot q + h = L L^T \ddot q + h`.

    Args:
        solution: :func:`~taskprio.hierarchy.resolve` of a problem whose weight is M.
        chol: the lower Cholesky factor L of M.
        bias: h (n,) [N m, N].

    Raises:
        TaskprioError: non-finite torques (a numerically degenerate mass matrix).
    """
    qddot = solution.x
    tau = chol @ (chol.T @ qddot) + bias
    if not np.all(np.isfinite(tau)):
        raise TaskprioError(
            "resolve_torque produced non-finite torques: ill-conditioned mass_matrix"
        )
    return TorqueResult(tau, qddot, solution.levels, solution.backend, solution.handed_over)
