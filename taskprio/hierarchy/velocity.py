r"""Strict task priorities on linear equations: velocity and acceleration level.

Levels are pairs :math:`(J_k, b_k)`, :math:`J_k \in \mathbb{R}^{m_k \times n}`, highest priority
first; the unknown x is :math:`\dot q` (velocity level, :math:`b_k = \dot x^*_k`) or
:math:`\ddot q` (acceleration level, :math:`b_k = \ddot x^*_k - \dot J_k \dot q`). With
:math:`N_0 = I`:

``method="nakamura"`` (Nakamura 1987 Eq. 15, generalized to any number of levels by
Siciliano and Slotine 1991):

.. math:: x_k = x_{k-1} + (J_k N_{k-1})^\# (b_k - J_k x_{k-1})

``method="chiaverini"`` (singularity-robust, Chiaverini 1997 Eq. 16 generalized as in the
singularity-robust multiple task-priority literature):

.. math:: x = \sum_k N_{k-1} J_k^\# b_k

:math:`N_{k-1}` is the projector onto the null space of the *stacked* Jacobian
:math:`[J_1; \dots; J_{k-1}]`, built level by level from the row space of the projected
Jacobian, :math:`N_k = N_{k-1} - V_k V_k^T` (``V_k``: right singular vectors of
:math:`J_k N_{k-1}` with nonzero singular values), never as a product of single-level
projectors. A singular value of :math:`J_k N_{k-1}` below
:data:`LOST_DIRECTION_TOL` :math:`\|J_k\|_F` counts as zero: that direction of level k is
already fixed by the higher levels (an algorithmic singularity) and is neither inverted nor
removed from the null space again. The threshold is per level, so levels of very different
scales (metres, radians, weighted rows) do not disturb each other. An ill-conditioned higher
level j leaves round-off of about :math:`n\epsilon\kappa_j` in the projector,
:math:`\kappa_j = \|J_j N_{j-1}\|_F / \sigma_{j,min}` over its kept directions; the threshold
of the lower levels rises to that accumulated round-off divided by :data:`NOISE_MARGIN`.

Tolerance of the priorities. With exact projectors a lower level changes :math:`J_i x` of a
higher level i only by round-off: at most about
:math:`(n\epsilon\sum_j\kappa_j + \eta)\,\|J_i\|_F\,\|\Delta x\|`, :math:`\eta` =
:data:`NOISE_MARGIN`, plus the round-off of forming :math:`J_i x` itself.

``projector="damped"`` (with ``method="chiaverini"`` only) builds instead
:math:`N_k = N_{k-1} - (J_k N_{k-1})^\# J_k N_{k-1}` with the level's (damped) inverse,
i.e. :math:`N_k = N_{k-1} - V_k \mathrm{diag}(\sigma_i f(\sigma_i)) V_k^T`. It is smoother
through singularities but not a projector: a lower-level contribution :math:`N_k y` then
leaks into level k (when the higher projector is exact) by
:math:`J_k N_k y = U_k \mathrm{diag}(\sigma_i \lambda^2 / (\sigma_i^2 + \lambda^2)) V_k^T y`,
at most :math:`(\lambda/2) \|y\|`. With ``"exact"`` (the default) lower levels never disturb
higher ones. Nakamura's recursion rejects the damped projector: :math:`J_{k+1} N_k` would
keep directions of level k with singular values of order :math:`\lambda^2`, which the next
level's inverse amplifies by up to :math:`1/\lambda^2`.

A weight W (SPD, e.g. the mass matrix) makes every inverse the W-weighted one: with
:math:`W = L L^T` the hierarchy is solved in :math:`z = L^T x` on :math:`J_k L^{-T}` and mapped
back, so each level minimises :math:`x^T W x` among the solutions left by the higher levels
and the null spaces are W-orthogonal (dynamically consistent for W = M).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_matrix, as_spd, as_vector
from taskprio.errors import TaskprioError
from taskprio.hierarchy.results import AccelerationResult, LevelDiagnostics, VelocityResult
from taskprio.inverses import Pinv, _SpectralPolicy

Array = NDArray[np.float64]
#: Names accepted by ``method`` and ``projector`` (checked at run time).
Method = str
Projector = str
InverseSpec = str | _SpectralPolicy

#: Relative size (to the level's Frobenius norm) below which a singular value of a projected
#: Jacobian counts as zero when the higher levels are well conditioned: well above the ~1e-16
#: round-off of the projection, far below any physically meaningful direction.
LOST_DIRECTION_TOL = 1e-10

#: Largest ratio of projector round-off to a trusted singular value. An ill-conditioned higher
#: level j leaves round-off of about :math:`n \epsilon \kappa_j` in the projector
#: (:math:`\kappa_j = \|J_j N_{j-1}\|_F / \sigma_{min,kept}`), which shows up as spurious
#: singular values of that size in the lower levels; a direction is trusted only when its
#: singular value exceeds the accumulated round-off by 1 / NOISE_MARGIN, so inverting it moves
#: the higher levels by at most NOISE_MARGIN times the lower level's request.
NOISE_MARGIN = 1e-6

METHODS = ("nakamura", "chiaverini")
PROJECTORS = ("exact", "damped")


def _policies(inverse: InverseSpec | Sequence[InverseSpec], count: int) -> list[_SpectralPolicy]:
    """Normalise the ``inverse`` argument to one policy per level."""

    def one(spec: object) -> _SpectralPolicy:
        if isinstance(spec, _SpectralPolicy):
            return spec
        if spec == "pinv":
            return Pinv()
        raise TaskprioError(
            f"inverse {spec!r} not understood: use 'pinv' or a policy from taskprio.inverses "
            "(Pinv(), Damped(damping=...), VariableDamping(eps=..., lambda_max=...), "
            "LowIsotropic(eps=..., lambda_max=..., beta=...))"
        )

    if isinstance(inverse, str | _SpectralPolicy):
        return [one(inverse)] * count
    specs = list(inverse)
    if len(specs) != count:
        raise TaskprioError(f"inverse has {len(specs)} entries for {count} levels")
    return [one(s) for s in specs]


def validate_levels(
    levels: Sequence[tuple[ArrayLike, ArrayLike]], name: str = "levels"
) -> list[tuple[Array, Array]]:
    """Check a sequence of (J_k, b_k): non-empty, each J_k 2-D with >= 1 row, same columns."""
    if isinstance(levels, np.ndarray) or len(levels) == 0:
        raise TaskprioError(f"{name} must be a non-empty sequence of (J, b) pairs")
    out: list[tuple[Array, Array]] = []
    n: int | None = None
    for k, level in enumerate(levels):
        try:
            J_raw, b_raw = level
        except (TypeError, ValueError) as e:
            raise TaskprioError(f"{name}[{k}] must be a pair (J, b)") from e
        J = as_matrix(J_raw, f"{name}[{k}] J", cols=n)
        if J.shape[1] == 0:
            raise TaskprioError(f"{name}[{k}] J has zero columns")
        if J.shape[0] == 0:
            raise TaskprioError(f"{name}[{k}] has zero rows: drop inactive levels before resolving")
        n = J.shape[1]
        b = as_vector(b_raw, f"{name}[{k}] target", size=J.shape[0])
        out.append((J, b))
    return out


def _apply(u: Array, s: Array, vt: Array, f: Array, r: Array) -> Array:
    """V f(S) U^T r on the kept directions."""
    return vt.T @ (f * (u.T @ r))


def _thresholds(norm: float, noise: float) -> tuple[float, float]:
    """(floor, trust) of a level: below floor a direction is round-off (lost), between the two
    it is the level's but too close to the projector's round-off to invert (frozen)."""
    return (
        max(LOST_DIRECTION_TOL, noise) * norm,
        max(LOST_DIRECTION_TOL, noise / NOISE_MARGIN) * norm,
    )


def _recursion(
    mats: list[tuple[Array, Array]],
    method: str,
    policies: list[_SpectralPolicy],
    projector: str,
) -> tuple[Array, list[tuple[float, float, int]]]:
    r"""The prioritized recursion on unweighted matrices; returns x and (sigma, lambda, rank).

    The null space left by the levels above is kept as an orthonormal basis Z
    (:math:`N_{k-1} = Z Z^T`, so it stays a projector whatever the round-off); per level the
    SVD of :math:`J_k Z = U S W^T` gives the level's directions :math:`W^T Z^T`. A singular value
    below the level's floor is round-off (lost to the higher levels); between floor and trust
    (:func:`_thresholds`) the direction is the level's but is not inverted (frozen: the lower
    levels may not use it either); above trust it is inverted by the policy. The damping law
    reads only the inverted directions. The damped projector of the Chiaverini form is kept
    as a matrix, since it is not a projector, and removes only what the level inverts.
    """
    n = mats[0][0].shape[1]
    eps = np.finfo(float).eps
    x = np.zeros(n)
    Z = np.eye(n)
    N = np.eye(n) if projector == "damped" else None
    noise = 0.0
    diags: list[tuple[float, float, int]] = []
    for (J, b), policy in zip(mats, policies):
        m = J.shape[0]
        norm = max(float(np.linalg.norm(J)), np.finfo(float).tiny)
        floor, trust = _thresholds(norm, noise)
        if N is None:
            Jz = J @ Z
            if Jz.shape[1]:
                u, s, wt = np.linalg.svd(Jz, full_matrices=True)
            else:
                u, s, wt = np.zeros((m, 0)), np.zeros(0), np.zeros((0, 0))
            rows = wt @ Z.T  # the level's right singular directions in x coordinates
        else:
            u, s, rows = np.linalg.svd(J @ N, full_matrices=False)
        rank = int(np.count_nonzero(s > floor))
        used = int(np.count_nonzero(s > trust))
        U, S, V = u[:, :used], s[:used], rows[:used]
        f, lam2 = policy.filter(S) if used else (S, 0.0)
        if method == "nakamura":
            if used:
                x = x + _apply(U, S, V, f, b - J @ x)
        else:
            uj, sj, vtj = np.linalg.svd(J, full_matrices=False)
            rj = int(np.count_nonzero(sj > LOST_DIRECTION_TOL * norm))
            if rj:
                fj, lam2 = policy.filter(sj[:rj])
                y = _apply(uj[:, :rj], sj[:rj], vtj[:rj], fj, b)
                x = x + (Z @ (Z.T @ y) if N is None else N @ y)
            else:
                lam2 = 0.0
        # Round-off the projector update leaves: set by the smallest direction it removes
        # (every direction of the level for the exact projector, the inverted ones for the
        # damped one).
        removed = rank if N is None else used
        if removed:
            noise += n * eps * float(np.linalg.norm(s)) / float(s[removed - 1])
        if rank:
            if N is None:
                Z = Z @ wt[rank:].T
            else:
                # N - (J N)^# J N with the level's inverse: directions it does not invert are
                # not removed (the damped projector leaks by construction; see above).
                N = N - (V.T * (S * f)) @ V
        sigma = float(s[-1]) if rank == min(m, n) else 0.0
        diags.append((sigma, float(np.sqrt(lam2)), rank))
    return x, diags


def _resolve(
    levels: Sequence[tuple[ArrayLike, ArrayLike]],
    method: str,
    inverse: InverseSpec | Sequence[InverseSpec],
    projector: str,
    weight: ArrayLike | None,
) -> tuple[Array, tuple[LevelDiagnostics, ...]]:
    if method not in METHODS:
        raise TaskprioError(f"method {method!r} unknown; methods are: {', '.join(METHODS)}")
    if projector not in PROJECTORS:
        raise TaskprioError(
            f"projector {projector!r} unknown; projectors are: {', '.join(PROJECTORS)}"
        )
    if method == "nakamura" and projector == "damped":
        raise TaskprioError(
            "projector 'damped' is defined for method 'chiaverini' only: in the nakamura "
            "recursion a damped projector leaves directions of order lambda^2 that the next "
            "level's inverse amplifies; use projector 'exact'"
        )
    mats = validate_levels(levels)
    policies = _policies(inverse, len(mats))
    n = mats[0][0].shape[1]
    if weight is None:
        x, diags = _recursion(mats, method, policies, projector)
    else:
        L = as_spd(weight, "weight", size=n)
        # J L^{-T}: solve L Y = J^T for Y = L^{-1} J^T.
        zmats = [(np.asarray(np.linalg.solve(L, J.T).T, dtype=float), b) for J, b in mats]
        z, diags = _recursion(zmats, method, policies, projector)
        x = np.asarray(np.linalg.solve(L.T, z), dtype=float)
    levels_out = tuple(
        LevelDiagnostics(sigma, lam, rank, J @ x - b)
        for (J, b), (sigma, lam, rank) in zip(mats, diags)
    )
    return x, levels_out


def resolve_velocity(
    levels: Sequence[tuple[ArrayLike, ArrayLike]],
    *,
    method: Method = "nakamura",
    inverse: InverseSpec | Sequence[InverseSpec] = "pinv",
    projector: Projector = "exact",
    weight: ArrayLike | None = None,
) -> VelocityResult:
    r"""Joint velocity for strictly prioritized velocity tasks :math:`J_k \dot q = \dot x_k`.

    Args:
        levels: sequence of ``(J_k, xdot_k)``, J_k of shape (m_k, n), m_k >= 1, highest
            priority first.
        method: ``"nakamura"`` (recursion on the projected Jacobians) or ``"chiaverini"``
            (singularity-robust sum of projected task solutions); see the module docstring.
        inverse: ``"pinv"`` or an inverse policy of :mod:`taskprio.inverses`, one for all
            levels or a sequence with one per level.
        projector: ``"exact"`` (orthogonal projector of the stacked Jacobian) or ``"damped"``
            (built from the damped inverse; leaks, see the module docstring).
        weight: optional SPD metric (n, n) making every inverse the weighted one.

    Returns:
        :class:`VelocityResult` with ``qdot`` and per-level diagnostics.

    Raises:
        TaskprioError: empty stack, a level with zero rows, mismatched shapes, non-finite
            entries, unknown method/projector/inverse. Singular or conflicting levels never
            raise.
    """
    x, diags = _resolve(levels, method, inverse, projector, weight)
    return VelocityResult(x, diags)


def resolve_acceleration(
    levels: Sequence[tuple[ArrayLike, ArrayLike]],
    *,
    method: Method = "nakamura",
    inverse: InverseSpec | Sequence[InverseSpec] = "pinv",
    projector: Projector = "exact",
    weight: ArrayLike | None = None,
) -> AccelerationResult:
    r"""Joint acceleration for prioritized tasks :math:`J_k \ddot q = a_k`.

    :math:`a_k = \ddot x^*_k - \dot J_k \dot q` is supplied by the tasks (reference
    acceleration with feedback, minus the drift). Same hierarchy and arguments as
    :func:`resolve_velocity`; with ``weight=M`` (the mass matrix) every inverse is
    M-weighted, which makes the null spaces dynamically consistent and
    :math:`\tau = M \ddot q + h` the torque-level hierarchy.
    """
    x, diags = _resolve(levels, method, inverse, projector, weight)
    return AccelerationResult(x, diags)
