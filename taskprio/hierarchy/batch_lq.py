r"""A faster path of the engine's recursion for well-conditioned levels, for the batch.

:func:`fast_recursion` answers a Nakamura problem with an exact projector as the engine's
:func:`~taskprio.hierarchy.engine.kernel.recursion_ws` does, level by level with the engine's
own kernels (:func:`~taskprio.hierarchy.engine.kernel.project`,
:func:`~taskprio.hierarchy.engine.svd.svd_into`, the policy filters), but replaces the Jacobi
SVD of a generic level by an LQ factorisation where the level's conditioning and policy allow
it (full rank, well conditioned, :class:`~taskprio.inverses.Pinv` or
:class:`~taskprio.inverses.VariableDamping` outside its singular region), and writes a full
posture level without any decomposition. The level order, thresholds, diagnostics and
projector updates are the engine's rules (:mod:`taskprio.hierarchy.reference`); the LQ path
gives the engine's numbers to round-off (below).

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

A generic level outside these conditions (tall, rank-deficient, with frozen directions,
damped, ill-conditioned) takes the engine's SVD path, written as the engine writes it. Below
an LQ level the projector is the engine's up to round-off in another basis, which a lower
level amplifies by its own conditioning: a lower level that inverts a direction with
:math:`\|J_p\|_F / \sigma >` :data:`KAPPA_MAX` sends the problem back to the engine (so every
level that inverts anything on a projector from the LQ path is one of condition at most
:data:`KAPPA_MAX`, and the answers agree to :math:`n\epsilon\,` :data:`KAPPA_MAX` per level).
Only a singular value of a lower level lying within that round-off of a threshold could be
decided otherwise than by the engine. A
problem with low-isotropic damping, an empty level, a selection of fewer joints than the
robot has, or a non-finite entry gets :data:`FALLBACK`: the caller runs the engine's
``recursion_ws`` on it.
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
    count_above,
    frobenius,
    level_residual,
    project,
    recursion_ws,
    selection_scale,
)
from taskprio.hierarchy.engine.policies import LOW_ISOTROPIC, PINV, VARIABLE, kept_filter
from taskprio.hierarchy.engine.svd import svd_into, svd_scratch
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


def sigma_min_certified(L: Array, m: int, u: Array, w: Array, G: Array) -> float:
    """sigma_min(L) by inverse iteration on L L^T, refined and certified; -1.0 if not.

    See the module docstring (1.); u, w (m) and G (m x m) are scratch. u is left as the
    converged direction.
    """
    # X = L^{-1} (lower triangular) in G: the iteration u <- X^T X u then costs two
    # triangular products, no division (X is accurate for the kappa <= KAPPA_MAX accepted;
    # sigma itself is refined from L below).
    for j in range(m):
        for i in range(m):
            G[i, j] = 0.0
        G[j, j] = 1.0 / L[j, j]
        for i in range(j + 1, m):
            acc = 0.0
            for t in range(j, i):
                acc += L[i, t] * G[t, j]
            G[i, j] = -acc / L[i, i]
    # Start on the coordinate with the largest diagonal entry of G^{-1} = X^T X (the
    # certificate catches a start without a component on the smallest direction).
    best = -1.0
    jb = 0
    for j in range(m):
        acc = 0.0
        for i in range(j, m):
            acc += G[i, j] * G[i, j]
        if acc > best:
            best = acc
            jb = j
    for i in range(m):
        u[i] = 1.0 if i == jb else 0.0
    prev = 0.0
    for _it in range(MAX_ITERATIONS):
        rho = 0.0  # the Rayleigh quotient u^T X^T X u = ||X u||^2 -> 1 / sigma_min^2
        for i in range(m):
            acc = 0.0
            for t in range(i + 1):
                acc += G[i, t] * u[t]
            w[i] = acc
            rho += acc * acc
        acc = 0.0
        for t in range(m):
            v = 0.0
            for i in range(t, m):
                v += G[i, t] * w[i]
            u[t] = v
            acc += v * v
        inv = 1.0 / math.sqrt(acc)
        for i in range(m):
            u[i] *= inv
        if abs(rho - prev) <= 4.0 * m * EPS * rho:
            break
        prev = rho
    else:
        return -1.0
    acc = 0.0
    for j in range(m):  # sigma = ||L^T u||, from L itself
        v = 0.0
        for i in range(j, m):
            v += L[i, j] * u[i]
        acc += v * v
    sigma = math.sqrt(acc)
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
    R, C, fsvd, _ = svd_scratch(Mq, n)
    return 3 * Mq * n + 2 * Mq * Mq + 7 * Mq + 2 * n + 2 * R * C + fsvd


def fast_int_size(M: int, n: int) -> int:
    """Length of the int64 workspace of :func:`fast_recursion`."""
    return 2 * n + svd_scratch(max(M, 1), n)[3]


def lq_applies(sigma: float, fro: float, tol: float, pol: Array) -> bool:
    """Whether a level whose certified sigma_min is ``sigma`` takes the LQ path (docstring)."""
    clear = sigma * (1.0 - DECISION_MARGIN)
    if not sigma > 0.0 or fro > KAPPA_MAX * sigma or not clear > tol:
        return False
    code = int(pol[0])
    if code == PINV:
        return clear > pol[1] * fro
    # Variable damping outside its singular region is the exact inverse (DEFAULT_RCOND).
    return code == VARIABLE and clear > pol[1] and clear > DEFAULT_RCOND * fro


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
    removed directions, or :data:`FALLBACK` (nothing meaningful then). ``fws`` and ``iws``
    have :func:`fast_workspace_size` and :func:`fast_int_size` entries.
    """
    M, n = J.shape
    if fws.shape[0] < fast_workspace_size(M, n) or iws.shape[0] < fast_int_size(M, n):
        raise ValueError("fast_recursion workspace too small")
    if not all_finite(J, b):
        return FALLBACK  # the engine names the bad entry (NONFINITE)
    L_levels = offs.shape[0] - 1
    Mq = max(M, 1)
    R, C, fsvd, _ = svd_scratch(Mq, n)
    Jp = fws[: Mq * n].reshape(Mq, n)
    Qh = fws[Mq * n : 2 * Mq * n].reshape(Mq, n)
    vt = fws[2 * Mq * n : 3 * Mq * n].reshape(Mq, n)
    o = 3 * Mq * n
    Lm = fws[o : o + Mq * Mq].reshape(Mq, Mq)
    G = fws[o + Mq * Mq : o + 2 * Mq * Mq].reshape(Mq, Mq)
    o += 2 * Mq * Mq
    y = fws[o : o + Mq]
    z = fws[o + Mq : o + 2 * Mq]
    u = fws[o + 2 * Mq : o + 3 * Mq]
    w = fws[o + 3 * Mq : o + 4 * Mq]
    s = fws[o + 4 * Mq : o + 5 * Mq]
    f = fws[o + 5 * Mq : o + 6 * Mq]
    uty = fws[o + 6 * Mq : o + 7 * Mq]
    o += 7 * Mq
    v1 = fws[o : o + n]
    v2 = fws[o + n : o + 2 * n]
    o += 2 * n
    svdm = fws[o : o + 2 * R * C].reshape(2 * R, C)
    fs = fws[o + 2 * R * C : o + 2 * R * C + fsvd]
    cols = iws[:n]
    mark = iws[n : 2 * n]
    iw = iws[2 * n :]
    r = 0
    noise = 0.0
    lq_seen = False
    for t in range(n):
        x[t] = 0.0
    for k in range(L_levels):
        Jk = J[offs[k] : offs[k + 1]]
        bk = b[offs[k] : offs[k + 1]]
        m = Jk.shape[0]
        pol = pols[k]
        if m == 0 or int(pol[0]) == LOW_ISOTROPIC:
            return FALLBACK
        if r == n:  # no freedom left: the engine's rank-0 level
            diag[k, 0] = 0.0
            diag[k, 1] = 0.0
            diag[k, 2] = 0
            continue
        c = -1.0
        if k == L_levels - 1 and 2 * m > n and m <= n:
            c = selection_scale(Jk, cols, mark)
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
        # ----- generic level: LQ where it applies, else the engine's SVD of J_k N -----
        project(Jk, Q, wq, r, Jp)
        level_residual(Jk, bk, x, y)
        norm = max(frobenius(Jk), TINY)
        floor = max(LOST_DIRECTION_TOL, noise) * norm
        tol = max(LOST_DIRECTION_TOL, noise / NOISE_MARGIN) * norm
        fro = frobenius(Jp[:m])
        sigma = -1.0
        if m <= n and lq_rows(Jp, m, Lm, Qh):
            # sigma_min(L) <= min |L_ii|: a level that fails the conditioning test on the
            # diagonal alone (a lost direction) goes to the SVD without the iteration.
            dmin = Lm[0, 0]
            for i in range(1, m):
                dmin = min(dmin, Lm[i, i])
            if fro <= KAPPA_MAX * dmin:
                sigma = sigma_min_certified(Lm, m, u, w, G)
        if lq_applies(sigma, fro, tol, pol):  # the LQ path of the module docstring
            forward(Lm, m, y, z)
            for i in range(m):
                g = z[i]
                for t in range(n):
                    x[t] += g * Qh[i, t]
            rank = m
            smallest = sigma
            basis = Qh
            lq_seen = True
            diag[k, 0] = sigma
            diag[k, 1] = 0.0
        else:
            kk = svd_into(Jp[:m], y, True, False, s, vt, uty, svdm[:R], svdm[R:], fs, iw)
            rank = count_above(s, kk, floor)
            used = count_above(s, kk, tol)
            if lq_seen and used > 0 and fro > KAPPA_MAX * s[used - 1]:
                # The projector of an LQ level differs from the engine's by round-off, which
                # this level's inverse would amplify beyond 1e-12: the engine answers.
                return FALLBACK
            lam2 = kept_filter(s, used, pol, f)
            for i in range(used):
                g = f[i] * uty[i]
                for t in range(n):
                    x[t] += g * vt[i, t]
            smallest = s[rank - 1] if rank > 0 else 0.0
            basis = vt
            diag[k, 0] = s[kk - 1] if rank == kk else 0.0
            diag[k, 1] = math.sqrt(lam2)
        diag[k, 2] = rank
        if k == L_levels - 1 or rank == 0:
            continue
        # The removed directions and the round-off they leave, as the engine.
        noise += n * EPS * fro / smallest
        for i in range(rank):
            for t in range(n):
                Q[r, t] = basis[i, t]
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
    sigma_min_certified = _jit(sigma_min_certified)
    fast_workspace_size = _jit(fast_workspace_size)
    fast_int_size = _jit(fast_int_size)
    lq_applies = _jit(lq_applies)
    fast_recursion = _jit(fast_recursion)
    fast_batch_kernel = numba.jit(nopython=True, nogil=True, parallel=True, cache=CACHE)(
        fast_batch_kernel
    )
