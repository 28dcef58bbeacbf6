r"""The engine's compiled recursion: strict priorities on stacked linear levels, in one call.

It computes the recursion of :mod:`taskprio.hierarchy.reference` by its rules (per-level floor
and trust thresholds, directions frozen between them, the same spectral filters, the same
diagnostics) with three changes of representation that make a control tick cheap:

1. **Rank-sized projectors.** The null-space projector is never an n x n matrix:

   .. math:: N_{k-1} = I - \sum_i w_i\, q_i q_i^T = I - Q^T \mathrm{diag}(w) Q,

   where the rows :math:`q_i` of Q are the right singular vectors removed by the higher
   levels (:math:`w_i = 1` for ``projector="exact"``, :math:`w_i = \sigma_i f(\sigma_i)` for
   ``"damped"``). Then :math:`J_k N_{k-1} = J_k - ((J_k Q^T) \mathrm{diag}(w)) Q` costs
   :math:`O(m_k r n)` instead of :math:`O(m_k n^2)`.

2. **The one-sided Jacobi SVD** of :mod:`taskprio.hierarchy.engine.svd` for the small
   projected Jacobians.

3. **Selection levels** (every row :math:`c\,e_j^T` for distinct joints j and one c > 0:
   posture, joint tasks, identity) with an exact projector, when they are the last level and
   select more than half of the joints, need no decomposition of their own m x n matrix. With
   :math:`S` the selection, :math:`S_c` its complement (the unselected coordinates) and
   :math:`K = S_c N` (few rows), :math:`J N = c S N` has the right singular vectors

   .. math:: F_j \;(\text{rows of the SVD of } K,\ \sigma_j = c\,\|S F_j\|), \qquad
             \text{the rest of range}(N)\;(\sigma = c), \qquad \text{range}(Q)\;(\sigma = 0),

   because :math:`(JN)^T JN = c^2 (N - K^T K)` and :math:`S^T S + S_c^T S_c = I`. The value
   :math:`c\|S F_j\|` is computed directly, never as :math:`c\sqrt{1 - \tau_j^2}`, so lost
   directions come out at round-off level. The inverse applied to y is
   :math:`h_{rest}\, z + \sum_j (h_j - h_{rest}) F_j F_j^T z` with :math:`z = c N S^T y` and
   :math:`h = f(\sigma)/\sigma`. A posture level then costs :math:`O(n\,(r + n - m))`.

Set-based rows (Moe et al. 2016) are activated inside the same call by :func:`solve_ws`: a
row with mode +1 or -1 (its outward direction) joins its level only when the solution without
it would move its output outward past its target by more than :data:`ACTIVATION_TOL`; the
stack is solved again after each growth of the active set (at most once per candidate row).

The only hand-over to the reference is :func:`~taskprio.hierarchy.engine.policies.ambiguous`:
low-isotropic damping of a repeated smallest singular value, where "the smallest direction"
depends on the SVD routine's choice of basis.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from taskprio.hierarchy.engine.policies import LOW_ISOTROPIC, ambiguous, kept_filter
from taskprio.hierarchy.engine.svd import order_desc, svd_into, svd_scratch
from taskprio.hierarchy.reference import (
    ACTIVATION_TOL,
    LOST_DIRECTION_TOL,
    NOISE_MARGIN,
)
from taskprio.jit import njit

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Status of a call whose levels hold a NaN, an infinite entry or one above MAX_ENTRY.
NONFINITE = -1
#: Status of a call that the reference must answer (see the module docstring).
HAND_OVER = -2

#: A right singular vector of K = S_c N whose singular value tau is below this counts as one of
#: the "rest" directions (sigma = c): it changes sigma by at most c tau^2 / 2 = 5e-17 c.
TAU_CUT = 1e-8

TINY = float(np.finfo(float).tiny)
EPS = float(np.finfo(float).eps)
#: The exponent bits of a float64: all ones for inf and NaN.
EXPONENT = 0x7FF0000000000000
#: The exponent bits of 2^499, just above MAX_ENTRY (taskprio.hierarchy.problem): an entry
#: whose exponent field reaches them is too large (or not finite) for the decompositions.
TOO_LARGE = (1023 + 499) << 52


def frobenius(a: Array) -> float:
    """Frobenius norm of the matrix a (square root of the sum of its squared entries)."""
    acc = 0.0
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            acc += a[i, j] * a[i, j]
    return math.sqrt(acc)


def apply_n(y: Array, Q: Array, wq: Array, r: int, out: Array) -> None:
    """Write out = N y = y - Q^T diag(w) Q y over the first r rows of Q (out and y distinct)."""
    n = y.shape[0]
    for t in range(n):
        out[t] = y[t]
    for k in range(r):
        acc = 0.0
        for t in range(n):
            acc += Q[k, t] * y[t]
        g = wq[k] * acc
        for t in range(n):
            out[t] -= g * Q[k, t]


def project(Jk: Array, Q: Array, wq: Array, r: int, Jp: Array) -> None:
    """Jp = J_k N = J_k - ((J_k Q^T) diag(w)) Q over the first r rows of Q."""
    m, n = Jk.shape
    for i in range(m):
        for t in range(n):
            Jp[i, t] = Jk[i, t]
        for k in range(r):
            acc = 0.0
            for t in range(n):
                acc += Jk[i, t] * Q[k, t]
            g = wq[k] * acc
            for t in range(n):
                Jp[i, t] -= g * Q[k, t]


def complement_rows(Q: Array, comp: IntArray, r: int, K: Array) -> None:
    """K = S_c N = S_c - (Q[:r, comp])^T Q[:r] (exact projector), S_c selecting ``comp``."""
    nc, n = K.shape
    for i in range(nc):
        for t in range(n):
            K[i, t] = 0.0
        K[i, comp[i]] = 1.0
        for k in range(r):
            g = Q[k, comp[i]]
            for t in range(n):
                K[i, t] -= g * Q[k, t]


def level_residual(Jk: Array, bk: Array, x: Array, y: Array) -> None:
    """Write the level residual y = b_k - J_k x."""
    m, n = Jk.shape
    for i in range(m):
        acc = 0.0
        for t in range(n):
            acc += Jk[i, t] * x[t]
        y[i] = bk[i] - acc


def selection_scale(J: Array, cols: IntArray, mark: IntArray) -> float:
    """Return c if every row of J is c e_j^T (distinct j, common c > 0), else -1.0.

    Fills ``cols`` with the columns j; ``mark`` (n) flags the selected columns (exactly
    cols[:m] when it returns c > 0).
    """
    m, n = J.shape
    c = -1.0
    for j in range(n):
        mark[j] = 0
    for i in range(m):
        # Branch-free count and position of the nonzeros (the loop vectorizes).
        cnt = 0
        col = 0
        for j in range(n):
            nz = J[i, j] != 0.0
            cnt += nz
            col += j if nz else 0
        if cnt != 1 or mark[col]:
            return -1.0
        v = J[i, col]
        if c < 0.0:
            if v <= 0.0:
                return -1.0
            c = v
        elif v != c:
            return -1.0
        mark[col] = 1
        cols[i] = col
    return c


def all_finite(J: Array, b: Array) -> bool:
    """Whether every entry of J and b is finite and at most MAX_ENTRY (below 2^499).

    Tested as: its exponent field is below that of 2^499 (an integer reduction over the bit
    patterns, which vectorizes).
    """
    bad = 0
    for u in J.view(np.int64).flat:
        bad += int((u & EXPONENT) >= TOO_LARGE)
    for u in b.view(np.int64):
        bad += int((u & EXPONENT) >= TOO_LARGE)
    return bad == 0


def count_above(s: Array, k: int, tol: float) -> int:
    """How many of s[:k] exceed tol."""
    c = 0
    for i in range(k):
        if s[i] > tol:
            c += 1
    return c


def workspace_size(M: int, n: int) -> int:
    """Length of the float64 workspace of :func:`recursion_ws`.

    For levels of M rows in all on n columns; its int64 buffers are views of its tail.
    """
    Mq = max(M, 1)
    R, C, fsvd, isvd = svd_scratch(Mq, n)
    return 3 * Mq * n + 2 * R * C + 8 * Mq + 5 * n + fsvd + 4 * n + Mq + isvd


def recursion_ws(
    J: Array,
    b: Array,
    offs: IntArray,
    pols: Array,
    norms: Array,
    method: int,
    damped_projector: bool,
    lapack: bool,
    x: Array,
    diag: Array,
    Q: Array,
    wq: Array,
    ws: Array,
) -> int:
    """The prioritized recursion of the module docstring on levels ``J[offs[k]:offs[k+1]]``.

    Writes x (n,), diag (L, 3) = (sigma_min, lambda, rank) per level (a level without rows:
    (inf, 0, 0)) and the directions removed from the null space: the first r rows of Q (at
    least M x n) with their weights wq (M) (1 for the exact projector), N = I - Q^T diag(wq) Q.
    ``norms[k] > 0`` is the norm the thresholds of level k are relative to (a level given in
    the coordinates of a subspace keeps the scale of its full Jacobian); otherwise its
    Frobenius norm. Every other buffer is a view of ``ws`` (float64, at least
    :func:`workspace_size` (M, n) entries; overwritten): nothing is allocated per call or per
    level, except by the LAPACK SVD of a level above :data:`JACOBI_MAX_ROWS`.

    Returns r >= 0; :data:`NONFINITE` if J or b holds a non-finite entry or one of magnitude
    2^499 or more; :data:`HAND_OVER` if
    the call must go to the reference (:func:`ambiguous`). Nothing is meaningful unless r >= 0.
    """
    M, n = J.shape
    if ws.shape[0] < workspace_size(M, n):
        raise ValueError("kernel workspace too small")
    if not all_finite(J, b):
        return NONFINITE
    L = offs.shape[0] - 1
    Mq = max(M, 1)
    R, C, fsvd, isvd = svd_scratch(Mq, n)
    # The matrices, the float vectors, then the int64 ones (views of the tail). The matrices
    # are row slices of two reshaped blocks: a reshape costs a call, a slice nothing.
    mats = ws[: 3 * Mq * n].reshape(3 * Mq, n)
    Jbuf = mats[:Mq]  # J_k N, or K = S_c N of a selection level
    vt = mats[Mq : 2 * Mq]  # V^T of J_k N (of K: F in its rows)
    vtJ = mats[2 * Mq :]  # V^T of J_k (chiaverini)
    o = 3 * Mq * n
    svdm = ws[o : o + 2 * R * C].reshape(2 * R, C)
    Ws = svdm[:R]
    Zs = svdm[R:]
    o += 2 * R * C
    s = ws[o + Mq : o + 2 * Mq]
    f = ws[o + 2 * Mq : o + 3 * Mq]
    uty = ws[o + 3 * Mq : o + 4 * Mq]
    yk = ws[o + 4 * Mq : o + 5 * Mq]  # the level's residual b_k - J_k x
    sJ = ws[o + 5 * Mq : o + 6 * Mq]  # singular values of J_k (chiaverini), or of K
    fJ = ws[o + 6 * Mq : o + 7 * Mq]
    utb = ws[o + 7 * Mq : o + 8 * Mq]
    o += 8 * Mq
    v1 = ws[o : o + n]
    v2 = ws[o + n : o + 2 * n]
    dx = ws[o + 2 * n : o + 3 * n]
    sF = ws[o + 3 * n : o + 4 * n]
    hF = ws[o + 4 * n : o + 5 * n]
    o += 5 * n
    fs = ws[o : o + fsvd]
    o += fsvd
    ints = ws[o : o + 4 * n + Mq + isvd].view(np.int64)
    cols = ints[:n]
    mark = ints[n : 2 * n]
    comp = ints[2 * n : 3 * n]
    order = ints[3 * n : 4 * n]
    sid = ints[4 * n : 4 * n + Mq]
    iw = ints[4 * n + Mq :]
    r = 0
    noise = 0.0
    for t in range(n):
        x[t] = 0.0
    for k in range(L):
        Jk = J[offs[k] : offs[k + 1]]
        bk = b[offs[k] : offs[k + 1]]
        m = Jk.shape[0]
        pol = pols[k]
        if m == 0:
            diag[k, 0] = math.inf
            diag[k, 1] = 0.0
            diag[k, 2] = 0
            continue
        if r == n and method == 0 and not damped_projector:
            # No freedom left (e.g. a posture level under 6 + 3 rows on 9 joints): the level
            # has rank 0, no damping, and changes nothing.
            diag[k, 0] = 0.0
            diag[k, 1] = 0.0
            diag[k, 2] = 0
            continue
        c = -1.0
        if (
            k == L - 1
            and not damped_projector
            and int(pol[0]) != LOW_ISOTROPIC
            and 2 * m > n
            and m <= n
        ):
            c = selection_scale(Jk, cols, mark)
        if norms[k] > 0.0:
            norm = norms[k]
        elif c > 0.0:
            # The Frobenius sum over the m nonzeros (the zeros add nothing).
            acc = 0.0
            for _i in range(m):
                acc += c * c
            norm = max(math.sqrt(acc), TINY)
        else:
            norm = max(frobenius(Jk), TINY)
        floor = max(LOST_DIRECTION_TOL, noise) * norm
        tol = max(LOST_DIRECTION_TOL, noise / NOISE_MARGIN) * norm
        if c > 0.0:
            # ----- selection level: J = c S (see the module docstring); the last level -----
            nc = n - m
            p_i = 0
            for j in range(n):
                if not mark[j]:
                    comp[p_i] = j
                    p_i += 1
            # K = S_c N = S_c - (Q[:, comp])^T Q  (nc x n); F: the rows of its V^T with tau
            # above the cut, moved up in vt, with sF = c ||S F_j||.
            nF = 0
            if nc > 0:
                K = Jbuf[:nc]
                complement_rows(Q, comp, r, K)
                kt = svd_into(K, yk, False, lapack, sJ, vt, uty, Ws, Zs, fs, iw)
                for j in range(kt):
                    if sJ[j] > TAU_CUT:
                        acc = 0.0
                        for i in range(m):
                            acc += vt[j, cols[i]] * vt[j, cols[i]]
                        for t in range(n):
                            vt[nF, t] = vt[j, t]
                        sF[nF] = c * math.sqrt(acc)
                        nF += 1
            # The singular values of J N: c (n_rest "rest" directions, id -1), sF_j (id j),
            # 0 (range(Q), id -2); their first m in stable descending order (a merge).
            n_rest = max(n - r - nF, 0)
            order_desc(sF, nF, order)
            ia = 0
            ib = 0
            for i in range(m):
                if ia < n_rest and (ib == nF or sF[order[ib]] <= c):
                    s[i] = c
                    sid[i] = -1
                    ia += 1
                elif ib < nF:
                    s[i] = sF[order[ib]]
                    sid[i] = order[ib]
                    ib += 1
                else:
                    s[i] = 0.0
                    sid[i] = -2
            rank = count_above(s, m, floor)
            used = count_above(s, m, tol)
            lam2_p = kept_filter(s, used, pol, f)
            h_rest = 0.0
            for j in range(nF):
                hF[j] = 0.0
            for i in range(used):
                hi = f[i] / s[i]
                if sid[i] == -1:
                    h_rest = hi
                elif sid[i] >= 0:
                    hF[sid[i]] = hi
            if method == 0:
                lam2 = lam2_p
                if used > 0:
                    # dx = h_rest z + sum_j (h_j - h_rest) F_j F_j^T z, z = c N S^T (b - c S x).
                    for t in range(n):
                        v1[t] = 0.0
                    for i in range(m):
                        v1[cols[i]] = c * (bk[i] - c * x[cols[i]])
                    apply_n(v1, Q, wq, r, v2)
                    for t in range(n):
                        dx[t] = h_rest * v2[t]
                    for j in range(nF):
                        acc = 0.0
                        for t in range(n):
                            acc += vt[j, t] * v2[t]
                        g = (hF[j] - h_rest) * acc
                        for t in range(n):
                            dx[t] += g * vt[j, t]
                    for t in range(n):
                        x[t] += dx[t]
            else:
                for i in range(m):
                    sJ[i] = c
                rj = count_above(sJ, m, LOST_DIRECTION_TOL * norm)
                lam2 = kept_filter(sJ, rj, pol, fJ)
                if rj > 0:
                    for t in range(n):
                        v1[t] = 0.0
                    for i in range(m):
                        v1[cols[i]] = fJ[i] * bk[i]
                    apply_n(v1, Q, wq, r, v2)
                    for t in range(n):
                        x[t] += v2[t]
            diag[k, 0] = s[m - 1] if rank == m else 0.0
            diag[k, 1] = math.sqrt(lam2)
            diag[k, 2] = rank
            continue
        # ----- generic level -----
        Jp = Jbuf[:m]
        project(Jk, Q, wq, r, Jp)
        # The right-hand side rotated with the SVD: U^T (b_k - J_k x) (nakamura), or nothing.
        if method == 0:
            level_residual(Jk, bk, x, yk)
        kk = svd_into(Jp, yk, method == 0, lapack, s, vt, uty, Ws, Zs, fs, iw)
        rank = count_above(s, kk, floor)
        used = count_above(s, kk, tol)
        if ambiguous(s, used, pol):
            return HAND_OVER
        lam2_p = kept_filter(s, used, pol, f)
        if method == 0:
            lam2 = lam2_p
            for i in range(used):
                g = f[i] * uty[i]
                for t in range(n):
                    x[t] += g * vt[i, t]
        else:
            svd_into(Jk, bk, True, lapack, sJ, vtJ, utb, Ws, Zs, fs, iw)
            rj = count_above(sJ, kk, LOST_DIRECTION_TOL * norm)
            if ambiguous(sJ, rj, pol):
                return HAND_OVER
            lam2 = kept_filter(sJ, rj, pol, fJ)
            if rj > 0:
                for t in range(n):
                    v1[t] = 0.0
                for i in range(rj):
                    gi = fJ[i] * utb[i]
                    for t in range(n):
                        v1[t] += gi * vtJ[i, t]
                apply_n(v1, Q, wq, r, v2)
                for t in range(n):
                    x[t] += v2[t]
        diag[k, 0] = s[kk - 1] if rank == kk else 0.0
        diag[k, 1] = math.sqrt(lam2)
        diag[k, 2] = rank
        removed = used if damped_projector else rank
        if k == L - 1 or removed == 0:
            continue
        # Projector round-off of this level raises the lower levels' thresholds.
        noise += n * EPS * frobenius(Jp) / s[removed - 1]
        if damped_projector:
            for i in range(used):
                wi = s[i] * f[i]
                if wi != 0.0:
                    for t in range(n):
                        Q[r, t] = vt[i, t]
                    wq[r] = wi
                    r += 1
        else:
            for i in range(rank):
                for t in range(n):
                    Q[r, t] = vt[i, t]
                wq[r] = 1.0
                r += 1
    return r


def solve_ws(
    J: Array,
    b: Array,
    offs: IntArray,
    pols: Array,
    norms: Array,
    modes: IntArray,
    method: int,
    damped_projector: bool,
    x: Array,
    diag: Array,
    active: IntArray,
    Q: Array,
    wq: Array,
    ws: Array,
    Jc: Array,
    bc: Array,
    offc: IntArray,
) -> int:
    """:func:`recursion_ws` with the set-based rows activated (module docstring).

    ``modes[i]`` is 0 for an equality row, +1 or -1 for a set-based candidate (the sign of its
    outward direction), any other value for a row that is never kept. ``active[i]`` is set to
    1 for the rows the solution x keeps. Jc (M, n), bc (M) and offc (L + 1) are scratch for
    the active rows. Returns as :func:`recursion_ws`; diag then describes the active rows of
    each level.
    """
    M, n = J.shape
    L = offs.shape[0] - 1
    if not all_finite(J, b):
        return NONFINITE
    candidates = 0
    equalities = 0
    for i in range(M):
        active[i] = 1 if modes[i] == 0 else 0
        equalities += active[i]
        if modes[i] == 1 or modes[i] == -1:
            candidates += 1
    if equalities == M:
        for t in range(n):
            x[t] = 0.0
        return recursion_ws(
            J, b, offs, pols, norms, method, damped_projector, False, x, diag, Q, wq, ws
        )
    status = 0
    for _round in range(candidates + 1):
        row = 0
        offc[0] = 0
        for k in range(L):
            for i in range(offs[k], offs[k + 1]):
                if active[i]:
                    for t in range(n):
                        Jc[row, t] = J[i, t]
                    bc[row] = b[i]
                    row += 1
            offc[k + 1] = row
        for t in range(n):
            x[t] = 0.0
        status = recursion_ws(
            Jc[:row],
            bc[:row],
            offc,
            pols,
            norms,
            method,
            damped_projector,
            False,
            x,
            diag,
            Q,
            wq,
            ws,
        )
        if status < 0:
            return status
        grew = False
        for i in range(M):
            if active[i] or (modes[i] != 1 and modes[i] != -1):
                continue
            acc = 0.0
            for t in range(n):
                acc += J[i, t] * x[t]
            if modes[i] * (acc - b[i]) > ACTIVATION_TOL:
                active[i] = 1
                grew = True
        if not grew:
            break
    return status


frobenius = njit(frobenius, fastmath=True)
apply_n = njit(apply_n, fastmath=True)
project = njit(project, fastmath=True)
complement_rows = njit(complement_rows, fastmath=True)
level_residual = njit(level_residual, fastmath=True)
selection_scale = njit(selection_scale)
all_finite = njit(all_finite)
count_above = njit(count_above)
workspace_size = njit(workspace_size)
recursion_ws = njit(recursion_ws)
solve_ws = njit(solve_ws)
