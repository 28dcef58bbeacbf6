r"""The reference recursion: strict task priorities on linear equations, in NumPy.

The one readable implementation of the prioritized recursion, next to the papers' equations;
the compiled engine (:mod:`taskprio.hierarchy.engine`) follows its rules and is checked
against it.

Levels are pairs :math:`(J_k, b_k)`, :math:`J_k \in \mathbb{R}^{m_k \times n}`, highest priority
first; the unknown x is :math:`\dot q` (velocity level, :math:`b_k = \dot x^*_k`) or
:math:`\ddot q` (acceleration level, :math:`b_k = \ddot x^*_k - \dot J_k \dot q`). With
:math:`N_0 = I`:

``method="nakamura"`` (Nakamura 1987, generalized to any number of levels by
Siciliano and Slotine 1991):

.. math:: x_k = x_{k-1} + (J_k N_{k-1})^\# (b_k - J_k x_{k-1})

``method="chiaverini"`` (singularity-robust, Chiaverini 1997, generalized as in the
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
from numpy.typing import NDArray

from taskprio.inverses import InversePolicy

Array = NDArray[np.float64]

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

#: Tolerance, in the row's units (rad/s, rad/s^2 for a joint limit), by which a set-based row's
#: output may pass its target outward before the row is activated (round-off of the solve).
ACTIVATION_TOL = 1e-9

METHODS = ("nakamura", "chiaverini")
PROJECTORS = ("exact", "damped")


def thresholds(norm: float, noise: float) -> tuple[float, float]:
    """(floor, trust) of a level.

    Below floor a direction is round-off (lost); between the two it is the level's but too
    close to the projector's round-off to invert (frozen).
    """
    return (
        max(LOST_DIRECTION_TOL, noise) * norm,
        max(LOST_DIRECTION_TOL, noise / NOISE_MARGIN) * norm,
    )


def _apply(u: Array, vt: Array, f: Array, r: Array) -> Array:
    """V f(S) U^T r on the kept directions."""
    return vt.T @ (f * (u.T @ r))


def recursion(
    mats: Sequence[tuple[Array, Array]],
    method: str,
    policies: Sequence[InversePolicy],
    projector: str,
    norms: Sequence[float] | None = None,
) -> tuple[Array, list[tuple[float, float, int]], Array]:
    r"""The prioritized recursion of the module docstring on unweighted levels.

    Args:
        mats: (J_k, b_k) per level, J_k (m_k, n); a level with m_k = 0 is skipped (its
            diagnostics read (inf, 0, 0)).
        method: ``"nakamura"`` or ``"chiaverini"``.
        policies: one inverse policy per level.
        projector: ``"exact"`` or ``"damped"``.
        norms: per level, the norm the thresholds are relative to (> 0), for levels given in
            the coordinates of a subspace; None or a value <= 0: the level's Frobenius norm.

    Returns:
        x (n,), (sigma_min, lambda, rank) per level, and the directions the levels above the
        last removed from the null space, as orthonormal rows Q (r, n) (exact projector; with
        the damped one the directions each level inverted, not orthonormal in general). The
        last level's are left out, as the engine does not form them: append a level without
        rows to get them.

    The null space left by the levels above is kept as an orthonormal basis Z
    (:math:`N_{k-1} = Z Z^T`, so it stays a projector whatever the round-off); per level the
    SVD of :math:`J_k Z = U S W^T` gives the level's directions :math:`W^T Z^T`. A singular value
    below the level's floor is round-off (lost to the higher levels); between floor and trust
    (:func:`thresholds`) the direction is the level's but is not inverted (frozen: the lower
    levels may not use it either); above trust it is inverted by the policy. The damping law
    reads only the inverted directions. The damped projector of the Chiaverini form is kept
    as a matrix, since it is not a projector, and removes only what the level inverts.
    """
    n = mats[0][0].shape[1]
    eps = np.finfo(float).eps
    x = np.zeros(n)
    Z = np.eye(n)
    N = np.eye(n) if projector == "damped" else None
    removed_rows: list[Array] = []
    noise = 0.0
    diags: list[tuple[float, float, int]] = []
    for k, ((J, b), policy) in enumerate(zip(mats, policies)):
        m = J.shape[0]
        if m == 0:
            diags.append((np.inf, 0.0, 0))
            continue
        given = 0.0 if norms is None else float(norms[k])
        norm = given if given > 0.0 else max(float(np.linalg.norm(J)), np.finfo(float).tiny)
        floor, trust = thresholds(norm, noise)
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
                x = x + _apply(U, V, f, b - J @ x)
        else:
            uj, sj, vtj = np.linalg.svd(J, full_matrices=False)
            rj = int(np.count_nonzero(sj > LOST_DIRECTION_TOL * norm))
            if rj:
                fj, lam2 = policy.filter(sj[:rj])
                y = _apply(uj[:, :rj], vtj[:rj], fj, b)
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
                if k < len(mats) - 1:
                    removed_rows.append(rows[:rank])
                Z = Z @ wt[rank:].T
            else:
                # N - (J N)^# J N with the level's inverse: directions it does not invert are
                # not removed (the damped projector leaks by construction; see above).
                N = N - (V.T * (S * f)) @ V
                if k < len(mats) - 1:
                    removed_rows.append(V[(S * f) != 0.0])
        sigma = float(s[-1]) if rank == min(m, n) else 0.0
        diags.append((sigma, float(np.sqrt(lam2)), rank))
    Q = np.vstack(removed_rows) if removed_rows else np.zeros((0, n))
    return x, diags, Q


def solve_set_based(
    mats: Sequence[tuple[Array, Array]],
    modes: Sequence[NDArray[np.int8]],
    method: str,
    policies: Sequence[InversePolicy],
    projector: str,
    norms: Sequence[float] | None = None,
) -> tuple[Array, list[tuple[float, float, int]], Array, list[NDArray[np.bool_]]]:
    """:func:`recursion` with set-based rows (Moe et al. 2016).

    ``modes[k][i]`` is 0 for an equality row of level k, +1 or -1 for a set-based candidate
    (the sign of its outward direction), any other value for a row never kept. A candidate
    joins its level only when the solution without it moves its output outward past its
    target by more than :data:`ACTIVATION_TOL`,
    and the stack is solved again after each growth of the active set (at most once per
    candidate). Returns what :func:`recursion` returns for the active rows, and the active
    mask per level.
    """
    active = [np.asarray(md) == 0 for md in modes]
    candidates = sum(int(np.count_nonzero(np.abs(np.asarray(md)) == 1)) for md in modes)
    while True:
        kept = [(J[a], b[a]) for (J, b), a in zip(mats, active)]
        x, diags, Q = recursion(kept, method, policies, projector, norms)
        grew = False
        for (J, b), md, a in zip(mats, modes, active):
            sign = np.asarray(md)
            test = (~a) & (np.abs(sign) == 1) & (sign * (J @ x - b) > ACTIVATION_TOL)
            if test.any():
                a |= test
                grew = True
        candidates -= 1
        if not grew or candidates < 0:
            return x, diags, Q, active
