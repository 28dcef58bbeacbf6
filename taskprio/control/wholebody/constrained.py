r"""Whole-body constraints as levels of the hierarchy (Sentis 2005; Escande et al. 2014).

**Unknowns.** Under the contacts every quantity of the whole-body problem is affine in the
actuated torques :math:`\Gamma \in \mathbb{R}^{n_a}` [N m] (the support-consistent dynamics of
:mod:`taskprio.control.wholebody`, Sentis and Khatib 2005):

.. math::
    z = L^T \ddot q = z_0 + C\,\Gamma, \qquad f = F\,\Gamma + f_0, \qquad
    A \ddot q + h = S^T \Gamma + J_s^T f, \quad J_s \ddot q = c_s,

so the equations of motion and the contacts hold by construction and never appear as rows.
The levels are solved in the coordinates :math:`u = (y, w)` of
:math:`\Gamma = T u`, :math:`T = [\,C^+ Z_0 \;\; N_c\,] = V_c \operatorname{diag}(\Sigma_c^{-1},
I)` (:math:`C = Z_0 \Sigma_c V_{c,r}^T`): y the accelerations the torques produce
(:math:`z - z_0 = Z_0 y`) and w the internal-force torques (:math:`N_c`, the null space of C,
which move nothing and change only f). T is invertible, so nothing is lost, and the least-norm
point of the hierarchy minimises :math:`\|z - z_0\|^2 + \|N_c^T \Gamma\|^2`, the minimum-norm
choice of the unconstrained recursion where the levels leave freedom.

**Levels** (highest first), each an :class:`~taskprio.hierarchy.Level` of
:func:`~taskprio.hierarchy.resolve_hqp`:

1. the strict task levels: :math:`B_k Z_0\, y = a_k - B_k z_0` with :math:`B_k = J_k L^{-T}`
   (task units: m/s^2, rad/s^2); a set-based row (outward sign s) is the one-sided bound
   :math:`s\,J_{k,i} \ddot q \le s\,a_{k,i}`, the inequality the activation of Moe et al.
   (2016) stands for;
2. the contact level, :math:`G F T u \le h_f - G f_0` [N, N m] (:func:`force_constraints`:
   unilateral normal forces :math:`n^T f \ge f_{min}`, the linearised friction cones with
   ``facets`` facets, the centre of pressure inside the sole);
3. the torque level, :math:`-\Gamma_{max} \le T u \le \Gamma_{max}` [N m] (joints with a
   finite limit);
4. the lowest ``relax_levels`` task levels, which the constraints may override;
5. with force weights D, the internal-force distribution :math:`D F T u = -D f_0` (equality,
   least squares), which spreads the forces where nothing above decides them.

The semantics are lexicographic (Escande, Mansard and Wieber 2014, Eq. 9-10): a level
minimises the squared norm of its slack among the solutions that keep every higher level's
optimal slack, so a constraint level never trades its feasibility for a task below it, and a
task above it is met as if the constraint were absent. Where no constraint binds, the task
levels get exactly what the recursion gives them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from taskprio.control.wholebody.forces import ForceConstraints
from taskprio.control.wholebody.support import SupportFactorization
from taskprio.errors import TaskprioError
from taskprio.hierarchy import (
    LOST_DIRECTION_TOL,
    HQPResult,
    HQPWarmStart,
    Level,
    LevelDiagnostics,
    resolve_hqp,
)

__all__ = [
    "DEGENERATE_RETRY_REGULARIZATION",
    "RETRY_MARK",
    "RETRY_REGULARIZATIONS",
    "ConstrainedSolution",
    "constraint_levels",
    "solve_constrained",
    "torque_basis",
]

Array = NDArray[np.float64]

#: Damping :math:`\rho` [units of :math:`\|J\|^2`] of the first retry when a level QP of the
#: exact cascade fails (``resolve_hqp`` raises: daqp reports infeasibility or cycles and
#: proxsuite reports infeasibility on a feasible QP). It happens on degenerate vertices: a
#: task level below the contact level is infeasible, its pinned rows fix the total contact
#: wrench, and more contact rows are active than the free space has directions (a strong
#: push or a fast reach with low friction). The damped hierarchy moves the slack of the
#: level above by about 1e-5 relative at 1e-8. Measured on a G1 push (9 failed ticks): 3 were
#: answered at 1e-8, 4 at 1e-6, 1 at 1e-4, hence the next damping factors when one fails.
DEGENERATE_RETRY_REGULARIZATION = 1e-8
RETRY_REGULARIZATIONS = (DEGENERATE_RETRY_REGULARIZATION, 1e-6, 1e-4)

#: What the backend of a retried solve contains (``"hqp:daqp+retry-regularized"``).
RETRY_MARK = "+retry-"


def torque_basis(fac: SupportFactorization) -> Array:
    r""":math:`T = [C^+ Z_0 \;\; N_c]` (n_a, n_a): the torques :math:`\Gamma = T u`.

    The first ``fac.torque_rank`` columns produce the accelerations :math:`Z_0 y` (unit
    steps of z), the others are the internal-force torques (orthonormal).
    """
    rc = fac.torque_rank
    return np.hstack([fac.vct[:rc].T / fac.sc[:rc], fac.vct[rc:].T])


def constraint_levels(
    fac: SupportFactorization,
    T: Array,
    constraints: ForceConstraints | None,
    torque_limits: Array | None,
) -> tuple[Level | None, Level | None]:
    r"""The contact level and the torque level in u (None where there is none).

    Args:
        fac: the factorization at this state.
        T: :func:`torque_basis` of it.
        constraints: :math:`G f \le h_f`, or None.
        torque_limits: :math:`\Gamma_{max}` (n_a,) [N m], ``inf`` where none, or None.
    """
    contact = None
    if constraints is not None and constraints.matrix.shape[0]:
        G = constraints.matrix
        rows = G @ (fac.force_map @ T)
        upper = constraints.bound - G @ fac.force_offset
        contact = Level(rows, np.full(upper.size, -np.inf), upper)
    torque = None
    if torque_limits is not None:
        finite = np.flatnonzero(np.isfinite(torque_limits))
        if finite.size:
            lim = torque_limits[finite]
            torque = Level(T[finite], -lim, lim)
    return contact, torque


@dataclass(frozen=True)
class ConstrainedSolution:
    r"""What :func:`solve_constrained` found.

    Attributes:
        z: :math:`L^T \ddot q` (n,).
        gamma: the actuated torques :math:`\Gamma` (n_a,) [N m].
        levels: per task level: the projected rank and smallest singular value of
            :math:`B_k Z_0` after the task levels above (as the recursion reports them) and
            the residual :math:`J_k \ddot q - a_k` over the rows kept.
        active: per task row, True for an equality row and for a set-based row at its bound.
        force_slack: the largest violation of a contact row [N or N m] by the answer (0
            when the forces can stay inside; round-off of about 1e-12 relative otherwise).
        torque_slack: the largest excess of a torque over its limit [N m].
        backend: ``resolve_hqp``'s backend (``"recursion"``, ``"least-squares"``,
            ``"daqp"``, ``"daqp+proxsuite"``).
    """

    z: Array
    gamma: Array
    levels: tuple[LevelDiagnostics, ...]
    active: NDArray[np.bool_]
    force_slack: float
    torque_slack: float
    backend: str


def _task_level(A: Array, b: Array, modes: NDArray[np.int8] | None) -> Level:
    """Rows ``A u = b``; set-based rows (mode s != 0) as ``s A u <= s b``."""
    if modes is None or not np.any(modes):
        return Level(A, b)
    lower = np.where(modes > 0, -np.inf, b)
    upper = np.where(modes < 0, np.inf, b)
    return Level(A, lower, upper)


def _resolve(
    order: Sequence[tuple[int | str, Level]], warm_start: HQPWarmStart | None
) -> tuple[HQPResult, str]:
    """``resolve_hqp`` of the levels, with the retries of a degenerate vertex.

    Exact first; then damped (:data:`RETRY_REGULARIZATIONS`, in turn); then exact without the
    lowest levels, one more at a time: the levels kept are still solved exactly, those left
    out get the least-norm choice among the optima of the others. The second value says
    which retry answered (empty for the exact solve).

    Raises:
        TaskprioError: bad input (never retried), or no retry answered.
    """
    levels = [lv for _, lv in order]
    try:
        return resolve_hqp(levels, warm_start=warm_start), ""
    except TaskprioError as e:
        if "solved the level QP" not in str(e):
            raise
        failure = e
    for rho in RETRY_REGULARIZATIONS:
        try:
            return resolve_hqp(levels, regularization=rho), f"{RETRY_MARK}regularized"
        except TaskprioError as e:
            failure = e
    for kept in range(len(levels) - 1, 0, -1):
        try:
            return resolve_hqp(levels[:kept]), f"{RETRY_MARK}without-lowest-{len(levels) - kept}"
        except TaskprioError as e:
            failure = e
    raise failure


def _diagnostics(
    blocks: Sequence[Array], norms: Sequence[float], residuals: Sequence[Array], n: int
) -> tuple[LevelDiagnostics, ...]:
    r"""Rank and smallest singular value of each block projected after the blocks above.

    As in the recursion: singular values above ``LOST_DIRECTION_TOL`` times the level's
    :math:`\|B_k\|_F` count, and sigma_min reads 0 once the level has lost a direction of the
    full space (rank below min(m_k, n)).
    """
    d = blocks[0].shape[1] if blocks else 0
    Y = np.eye(d)
    out = []
    for A, norm, r in zip(blocks, norms, residuals):
        m = A.shape[0]
        P = A @ Y
        if P.size == 0:
            out.append(LevelDiagnostics(0.0 if m else np.inf, 0.0, 0, r))
            continue
        _, s, vt = np.linalg.svd(P, full_matrices=True)
        rank = int(np.count_nonzero(s > LOST_DIRECTION_TOL * norm))
        sigma = float(s[rank - 1]) if rank and rank >= min(m, n) else 0.0
        out.append(LevelDiagnostics(sigma, 0.0, rank, r))
        Y = Y @ vt[rank:].T
    return tuple(out)


def solve_constrained(
    J: Array,
    target: Array,
    sizes: Sequence[int],
    fac: SupportFactorization,
    *,
    constraints: ForceConstraints | None,
    torque_limits: Array | None,
    relax_levels: int,
    force_weights: Array | None,
    modes: NDArray[np.int8] | None = None,
    warm_start: HQPWarmStart | None = None,
) -> ConstrainedSolution:
    r"""The task levels and the whole-body constraint levels, by one :func:`resolve_hqp`.

    Args:
        J: the stacked task rows (m, n) in :math:`\ddot q`.
        target: :math:`a` (m,), the commanded :math:`J \ddot q`.
        sizes: rows per task level, highest first.
        fac: :func:`~taskprio.control.wholebody.support.factorize_support` at this state.
        constraints: the contact-force rows, or None.
        torque_limits: :math:`\Gamma_{max}` (n_a,) [N m], or None.
        relax_levels: task levels (counted from the lowest) placed below the constraints.
        force_weights: diagonal of D for the distribution level, or None.
        modes: per task row, 0 or the outward sign of a set-based row.
        warm_start: kept between the ticks of a control loop.
    """
    T = torque_basis(fac)
    rc, n_a = fac.torque_rank, T.shape[1]
    Z0 = fac.uc
    B = J @ fac.linv.T
    rhs = target - B @ fac.z0
    n_strict = max(0, len(sizes) - relax_levels)
    offs = np.cumsum((0, *sizes))
    spans = [slice(int(offs[k]), int(offs[k + 1])) for k in range(len(sizes))]
    blocks = [B[r] @ Z0 for r in spans]
    contact, torque = constraint_levels(fac, T, constraints, torque_limits)
    # The hierarchy as (what, level): what is a task index, "contact", "torque" or "forces".
    order: list[tuple[int | str, Level]] = []
    for k, (A, r) in enumerate(zip(blocks, spans)):
        if k == n_strict:
            order += [("contact", contact)] if contact is not None else []
            order += [("torque", torque)] if torque is not None else []
        if A.shape[0]:
            Au = np.hstack([A, np.zeros((A.shape[0], n_a - rc))])
            order.append((k, _task_level(Au, rhs[r], None if modes is None else modes[r])))
    if n_strict == len(sizes):
        order += [("contact", contact)] if contact is not None else []
        order += [("torque", torque)] if torque is not None else []
    if force_weights is not None and fac.force_map.shape[0]:
        K = force_weights[:, None] * (fac.force_map @ T)
        order.append(("forces", Level(K, -force_weights * fac.force_offset)))
    if not order:  # nothing to decide: the least-norm torque, zero
        order.append(("forces", Level(np.zeros((1, n_a)), np.zeros(1))))
    res, retried = _resolve(order, warm_start)
    # The levels the answer covers (all of them unless the solver gave up below some).
    at = {what: i for i, (what, _) in enumerate(order[: len(res.levels)])}
    u = res.x
    z = fac.z0 + Z0 @ u[:rc]
    active = np.ones(int(offs[-1]), dtype=bool)
    residuals = []
    for k, r in enumerate(spans):
        res_k = B[r] @ z - target[r]
        if modes is not None and np.any(modes[r]):
            kept = modes[r] == 0
            if k in at:
                kept[res.levels[at[k]].active] = True
            active[r] = kept
            res_k = res_k[kept]
        residuals.append(res_k)
    norms = [float(np.linalg.norm(B[r])) for r in spans]

    gamma = T @ u
    # The violations measured on the answer (also for a level a retry left out).
    force_slack = torque_slack = 0.0
    if contact is not None and constraints is not None:
        f = fac.force_map @ gamma + fac.force_offset
        force_slack = float(np.max(constraints.matrix @ f - constraints.bound, initial=0.0))
    if torque is not None and torque_limits is not None:
        excess = np.abs(gamma) - torque_limits
        torque_slack = float(np.max(excess[np.isfinite(excess)], initial=0.0))
    return ConstrainedSolution(
        z,
        gamma,
        _diagnostics(blocks, norms, residuals, J.shape[1]),
        active,
        max(force_slack, 0.0),
        max(torque_slack, 0.0),
        res.backend + retried,
    )
