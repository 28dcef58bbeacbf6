r"""A faster path of the engine's recursion for well-conditioned levels, for the batch.

:func:`fast_recursion` answers a problem exactly as the engine's
:func:`~taskprio.hierarchy.engine.kernel.recursion_ws` does (Nakamura's recursion, exact
projector, policies :class:`~taskprio.inverses.Pinv` and
:class:`~taskprio.inverses.VariableDamping` outside its singular region), but replaces the
Jacobi SVD of a level by an LQ factorisation when the level's conditioning allows it; it
returns :data:`FALLBACK` as soon as a level does not qualify, and the caller then runs the
engine on the whole problem. There is no second recursion: the level order, thresholds,
diagnostics and projector updates are the engine's, and the cases below give the engine's
numbers to round-off.

**Generic level** (:math:`m \le n` rows). With :math:`J_p = J_k N_{k-1}` (the engine's
:func:`~taskprio.hierarchy.engine.kernel.project`), Gram-Schmidt applied twice to its rows
("twice is enough": orthonormal to round-off while :math:`\epsilon\kappa \ll 1`) gives
:math:`J_p = L\,Q_h`, L lower triangular (m x m), :math:`Q_h` orthonormal rows spanning the
row space of :math:`J_p`. When every singular value is kept (full rank, all above the trust
threshold, the policy the exact inverse):

.. math:: J_p^+ y = Q_h^T L^{-1} y, \qquad N_k = N_{k-1} - Q_h^T Q_h

(any orthonormal basis of the row space gives the same projector; the engine stores the
right singular vectors). Both are backward stable, as the SVD route is. The smallest singular
value :math:`\sigma_m = \sigma_{min}(L)`, needed for the thresholds, the diagnostics, the
damping law and the projector round-off, is computed by inverse iteration on
:math:`G = L L^T = J_p J_p^T` (two triangular solves per step) and refined as
:math:`\sigma = \|L^T u\|` for the converged unit vector u, never as :math:`\sqrt{\mu}` of an
eigenvalue of G (that would square the condition number). The level takes this path only if

1. the iteration converged (its relative change at round-off within :data:`MAX_ITERATIONS`
   steps), and the Cholesky factorisation of :math:`G - \sigma^2 (1 - \text{CERTIFICATE}) I`
   succeeds, which proves that no singular value lies below :math:`\sigma\sqrt{1 -
   \text{CERTIFICATE}}`, so u belongs to the smallest one (G is formed with an error below
   :math:`n\epsilon\|J_p\|_F^2`, a tenth of the certificate's margin by 2.);
2. :math:`\kappa_F = \|J_p\|_F / \sigma \le` :data:`KAPPA_MAX`: the LQ route and the Jacobi SVD
   then both give :math:`\sigma_{min}` and :math:`J_p^+ y` to :math:`n\epsilon\kappa_F \le
   2\cdot 10^{-13}` relative, and the vector error of u enters :math:`\sigma` squared
   (:math:`\delta^2\kappa^2`, below :math:`10^{-20}`), so the diagnostics and the solution agree
   with the engine's to 1e-12;
3. :math:`\sigma` exceeds, by the relative margin :data:`DECISION_MARGIN`, every threshold a
   decision of the engine compares it with (the trust threshold, ``rcond`` times
   :math:`\|J_p\|_F \ge \sigma_{max}`, and the singular region :math:`\epsilon` of variable
   damping), so that each decision is the engine's although the two values of
   :math:`\sigma` differ in the last digits.

**Posture level** (the last level, every joint one row :math:`c\,e_j^T`, m = n): the engine's
selection level with no unselected joint, whose projected Jacobian :math:`c\,N` has the
singular values c (n - r times) and 0: the update is :math:`h\,N\,c\,(b - c\,x)` with
:math:`h = f(c)/c`, no decomposition.

Anything else (a tall level, a rank-deficient, frozen, damped or ill-conditioned level, other
methods, projectors or policies, a selection of fewer joints, non-finite entries) falls back
to the engine.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from taskprio.hierarchy.engine.kernel import (
    EPS,
    TINY,
    all_finite,
    apply_n,
    frobenius,
    level_residual,
    project,
    recursion_ws,
    selection_scale,
)
from taskprio.hierarchy.engine.policies import PINV, VARIABLE, kept_filter
from taskprio.hierarchy.reference import LOST_DIRECTION_TOL, NOISE_MARGIN
from taskprio.inverses import DEFAULT_RCOND
from taskprio.jit import CACHE, HAVE_NUMBA, numba

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Status of :func:`fast_recursion` for a problem it leaves to the engine.
FALLBACK = -3
#: Largest ||J_p||_F / sigma_min of a level on the LQ path (reason: module docstring, 2.).
KAPPA_MAX = 100.0
#: Relative margin of the certificate of the smallest singular value (module docstring, 1.).
CERTIFICATE = 1e-8
#: Relative margin by which sigma_min must clear every threshold it is compared with.
DECISION_MARGIN = 1e-9
#: Inverse iterations before a level is left to the engine (a small gap between the two
#: smallest singular values converges slowly).
MAX_ITERATIONS = 60


def lq_rows(A: Array, m: int, L: Array, Qh: Array) -> bool:
    """A[:m] = L Qh by Gram-Schmidt applied twice: L (m x m) lower, Qh[:m] orthonormal rows.

    Returns False when a row has no component at all left off the previous rows (a zero
    row); a nearly dependent row gives a diagonal entry at round-off level instead, which the
    conditioning test of :func:`fast_recursion` rejects.
    """
    n = A.shape[1]
    for i in range(m):
        for j in range(m):
            L[i, j] = 0.0
        for t in range(n):
            Qh[i, t] = A[i, t]
        for _pass in range(2):
            for j in range(i):
                acc = 0.0
                for t in range(n):
                    acc += Qh[j, t] * Qh[i, t]
                L[i, j] += acc
                for t in range(n):
                    Qh[i, t] -= acc * Qh[j, t]
        acc = 0.0
        for t in range(n):
            acc += Qh[i, t] * Qh[i, t]
        d = math.sqrt(acc)
        if not d > 0.0:
            return False
        L[i, i] = d
        for t in range(n):
            Qh[i, t] /= d
    return True


def forward(L: Array, m: int, y: Array, out: Array) -> None:
    """out[:m] = L^{-1} y (L lower triangular with a positive diagonal)."""
    for i in range(m):
        acc = y[i]
        for j in range(i):
            acc -= L[i, j] * out[j]
        out[i] = acc / L[i, i]


def backward_t(L: Array, m: int, y: Array, out: Array) -> None:
    """out[:m] = L^{-T} y."""
    for i in range(m - 1, -1, -1):
        acc = y[i]
        for j in range(i + 1, m):
            acc -= L[j, i] * out[j]
        out[i] = acc / L[i, i]


def sigma_min_certified(L: Array, m: int, u: Array, w: Array, G: Array) -> float:
    """sigma_min(L) by inverse iteration on L L^T, refined and certified; -1.0 if not.

    See the module docstring (1.); u, w (m) and G (m x m) are scratch.
    """
    for i in range(m):
        u[i] = 1.0 / (i + 1.0)  # an unstructured start (the certificate catches a bad one)
    prev = math.inf
    sigma = -1.0
    for _it in range(MAX_ITERATIONS):
        forward(L, m, u, w)
        backward_t(L, m, w, u)
        acc = 0.0
        for i in range(m):
            acc += u[i] * u[i]
        inv = 1.0 / math.sqrt(acc)
        for i in range(m):
            u[i] *= inv
        acc = 0.0
        for j in range(m):  # ||L^T u||
            t = 0.0
            for i in range(j, m):
                t += L[i, j] * u[i]
            acc += t * t
        sigma = math.sqrt(acc)
        if abs(prev - sigma) <= 4.0 * m * EPS * sigma:
            break
        prev = sigma
    else:
        return -1.0
    # Certificate: G - sigma^2 (1 - CERTIFICATE) I positive definite (Cholesky in place).
    shift = sigma * sigma * (1.0 - CERTIFICATE)
    for i in range(m):
        for j in range(i + 1):
            acc = 0.0
            for t in range(j + 1):
                acc += L[i, t] * L[j, t]
            G[i, j] = acc - (shift if i == j else 0.0)
    for j in range(m):
        d = G[j, j]
        for t in range(j):
            d -= G[j, t] * G[j, t]
        if not d > 0.0:
            return -1.0
        d = math.sqrt(d)
        G[j, j] = d
        for i in range(j + 1, m):
            acc = G[i, j]
            for t in range(j):
                acc -= G[i, t] * G[j, t]
            G[i, j] = acc / d
    return sigma


def fast_workspace_size(M: int, n: int) -> int:
    """Length of the float64 workspace of :func:`fast_recursion` (M rows on n columns)."""
    Mq = max(M, 1)
    return 2 * Mq * n + 2 * Mq * Mq + 6 * Mq + 2 * n


def fast_recursion(
    J: Array,
    b: Array,
    offs: IntArray,
    pols: Array,
    x: Array,
    diag: Array,
    Q: Array,
    wq: Array,
    fws: Array,
    iws: IntArray,
) -> int:
    """The engine's recursion (Nakamura, exact projector) by the module docstring's paths.

    Writes x (n), diag (L, 3) and the removed directions Q, wq as
    :func:`~taskprio.hierarchy.engine.kernel.recursion_ws` does, and returns the count r of
    removed directions, or :data:`FALLBACK` (nothing meaningful then). ``fws`` has
    :func:`fast_workspace_size` entries, ``iws`` at least 2 n.
    """
    M, n = J.shape
    if not all_finite(J, b):
        return FALLBACK  # the engine names the bad entry (NONFINITE)
    L_levels = offs.shape[0] - 1
    Mq = max(M, 1)
    Jp = fws[: Mq * n].reshape(Mq, n)
    Qh = fws[Mq * n : 2 * Mq * n].reshape(Mq, n)
    o = 2 * Mq * n
    Lm = fws[o : o + Mq * Mq].reshape(Mq, Mq)
    G = fws[o + Mq * Mq : o + 2 * Mq * Mq].reshape(Mq, Mq)
    o += 2 * Mq * Mq
    y = fws[o : o + Mq]
    z = fws[o + Mq : o + 2 * Mq]
    u = fws[o + 2 * Mq : o + 3 * Mq]
    w = fws[o + 3 * Mq : o + 4 * Mq]
    s = fws[o + 4 * Mq : o + 5 * Mq]
    f = fws[o + 5 * Mq : o + 6 * Mq]
    o += 6 * Mq
    v1 = fws[o : o + n]
    v2 = fws[o + n : o + 2 * n]
    cols = iws[:n]
    mark = iws[n : 2 * n]
    r = 0
    noise = 0.0
    for t in range(n):
        x[t] = 0.0
    for k in range(L_levels):
        Jk = J[offs[k] : offs[k + 1]]
        bk = b[offs[k] : offs[k + 1]]
        m = Jk.shape[0]
        pol = pols[k]
        code = int(pol[0])
        if m == 0 or m > n or (code != PINV and code != VARIABLE):
            return FALLBACK
        if r == n:  # no freedom left: the engine's rank-0 level
            diag[k, 0] = 0.0
            diag[k, 1] = 0.0
            diag[k, 2] = 0
            continue
        c = selection_scale(Jk, cols, mark) if k == L_levels - 1 and 2 * m > n else -1.0
        if c > 0.0:
            if m != n:
                return FALLBACK
            # ----- posture level: J N = c N, singular values c (n - r of them) and 0 -----
            acc = 0.0
            for _i in range(m):
                acc += c * c
            norm = max(math.sqrt(acc), TINY)
            floor = max(LOST_DIRECTION_TOL, noise) * norm
            tol = max(LOST_DIRECTION_TOL, noise / NOISE_MARGIN) * norm
            n_rest = n - r
            for i in range(m):
                s[i] = c if i < n_rest else 0.0
            rank = n_rest if c > floor else 0
            used = n_rest if c > tol else 0
            lam2 = kept_filter(s, used, pol, f)
            if used > 0:
                h = f[used - 1] / s[used - 1]
                for t in range(n):
                    v1[t] = 0.0
                for i in range(m):
                    v1[cols[i]] = c * (bk[i] - c * x[cols[i]])
                apply_n(v1, Q, wq, r, v2)
                for t in range(n):
                    x[t] += h * v2[t]
            diag[k, 0] = s[m - 1] if rank == m else 0.0
            diag[k, 1] = math.sqrt(lam2)
            diag[k, 2] = rank
            continue
        # ----- generic level on the LQ path -----
        project(Jk, Q, wq, r, Jp)
        if not lq_rows(Jp, m, Lm, Qh):
            return FALLBACK
        sigma = sigma_min_certified(Lm, m, u, w, G)
        if sigma <= 0.0:
            return FALLBACK
        fro = frobenius(Jp[:m])
        norm = max(frobenius(Jk), TINY)
        tol = max(LOST_DIRECTION_TOL, noise / NOISE_MARGIN) * norm
        clear = sigma * (1.0 - DECISION_MARGIN)
        if fro > KAPPA_MAX * sigma or not clear > tol:
            return FALLBACK
        if code == PINV:
            if not clear > pol[1] * fro:
                return FALLBACK
        elif not (clear > pol[1] and clear > DEFAULT_RCOND * fro):
            return FALLBACK  # inside the singular region of variable damping: damped
        level_residual(Jk, bk, x, y)
        forward(Lm, m, y, z)
        for i in range(m):
            g = z[i]
            for t in range(n):
                x[t] += g * Qh[i, t]
        diag[k, 0] = sigma
        diag[k, 1] = 0.0
        diag[k, 2] = m
        if k == L_levels - 1:
            continue
        noise += n * EPS * fro / sigma
        for i in range(m):
            for t in range(n):
                Q[r, t] = Qh[i, t]
            wq[r] = 1.0
            r += 1
    return r


def fast_batch_kernel(
    J: Array,
    b: Array,
    offs: IntArray,
    pols: Array,
    x: Array,
    diag: Array,
    status: IntArray,
    fast: IntArray,
    ws: Array,
    Q: Array,
    wq: Array,
    fws: Array,
    iws: IntArray,
) -> None:
    """:func:`fast_recursion` on every problem, the engine's recursion where it falls back.

    As :func:`taskprio.hierarchy.batch.batch_kernel` without set-based rows (Nakamura, exact
    projector, thresholds on each level's own norm); ``fast[i]`` is set to 1 where problem i
    took the fast path. The scratch ws (the engine's), Q, wq, fws, iws has one slice per chunk.
    """
    B = J.shape[0]
    chunks = ws.shape[0]
    step = (B + chunks - 1) // chunks
    norms = np.zeros(offs.shape[0] - 1)
    for c in numba.prange(chunks):
        for i in range(c * step, min(B, (c + 1) * step)):
            st = fast_recursion(J[i], b[i], offs, pols, x[i], diag[i], Q[c], wq[c], fws[c], iws[c])
            fast[i] = st != FALLBACK
            if st == FALLBACK:
                st = recursion_ws(
                    J[i],
                    b[i],
                    offs,
                    pols,
                    norms,
                    0,
                    False,
                    False,
                    x[i],
                    diag[i],
                    Q[c],
                    wq[c],
                    ws[c],
                )
            status[i] = st


if HAVE_NUMBA:
    # Compiled with numba's own decorator (not taskprio.jit.njit): numba keys the cache on
    # this file, and the folder on the engine's digest, so both stay fresh; editing this
    # module does not invalidate the engine's cache.
    _jit = numba.jit(nopython=True, nogil=True, cache=CACHE)
    lq_rows = _jit(lq_rows)
    forward = _jit(forward)
    backward_t = _jit(backward_t)
    sigma_min_certified = _jit(sigma_min_certified)
    fast_workspace_size = _jit(fast_workspace_size)
    fast_recursion = _jit(fast_recursion)
    fast_batch_kernel = numba.jit(nopython=True, nogil=True, parallel=True, cache=CACHE)(
        fast_batch_kernel
    )
