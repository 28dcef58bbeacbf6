r"""Singular value decompositions of the engine's small projected Jacobians.

A one-sided Jacobi SVD (Hestenes 1958) compiled with numba: rotations :math:`W \leftarrow
G^T W` of the rows of :math:`W = J_k N_{k-1}` until they are pairwise orthogonal; then
:math:`\sigma_i = \|w_i\|`, :math:`v_i = w_i / \sigma_i`, :math:`U = \prod G`. U itself is
never formed: the recursion only needs :math:`U^T y` for the level's right-hand side y, and the
same rotations applied to y give it (m entries rotated per pair instead of an m x m
accumulation). The pairs are visited in round-robin order: each round rotates disjoint pairs,
whose angle computations (a latency-bound chain of divisions and square roots) then overlap on
the CPU. Unlike an eigen-decomposition of the Gram matrix :math:`J N J^T` (which squares the
condition number, so a lost direction shows up as :math:`\sqrt{\epsilon}\,\sigma_1 \approx
10^{-8}\sigma_1` and defeats the :math:`10^{-10}` threshold of the recursion), it resolves small
singular values to :math:`O(\epsilon\,\sigma_1)`, as LAPACK does. Columns that are zero in every
row (the joints of other limbs in an unprojected humanoid foot task) are left out of the
sweeps. Levels with min(m, n) above :data:`JACOBI_MAX_ROWS` use LAPACK's SVD. (A pivoted
Householder-LQ preconditioning of wide levels, Jacobi on :math:`L^T` as Drmac and Veselic, and
a Gram-eigenvector preconditioning of the sweeps were measured slower at these sizes, 3 x 9 to
6 x 38.)
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from taskprio.jit import njit

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Largest min(m, n) decomposed by the compiled Jacobi SVD; larger levels call LAPACK (the
#: Jacobi sweeps cost O(m^2 n) each, LAPACK's fixed overhead is paid back beyond this size).
JACOBI_MAX_ROWS = 12

#: Off-diagonal tolerance of the Jacobi rotations, relative to the row norms.
JACOBI_EPS = 1e-15
#: Sweeps after which the rotations stop (quadratic convergence needs far fewer).
JACOBI_MAX_SWEEPS = 60


def jacobi_sweeps(
    w: Array, m: int, n: int, z: Array, p: int, nrm: Array, seat: IntArray, rot: Array
) -> None:
    """One-sided Jacobi on the rows of W = w[:m, :n], in place.

    Rotations W <- G^T W until the rows are pairwise orthogonal; the rows of Z = z[:m, :p] get
    the same rotations.

    Scratch: nrm (m), seat (m + 1), rot (3 (m + 1) // 2).
    """
    # Round-robin ordering (circle method): each sweep is mm - 1 rounds of mm / 2 disjoint
    # pairs (seat m is a bye when m is odd). The pairs of a round are independent, so their
    # dot products and rotation angles (a latency-bound chain of divisions and square roots)
    # overlap on the CPU instead of queueing as in the row-cyclic order.
    mm = m + (m & 1)
    half = mm // 2
    for i in range(mm):
        seat[i] = i
    for _sweep in range(JACOBI_MAX_SWEEPS):
        # Squared row norms, recomputed every sweep and updated by the rotations within it
        # (as LAPACK's dgesvj): one dot product per pair instead of three.
        for i in range(m):
            acc = 0.0
            for t in range(n):
                acc += w[i, t] * w[i, t]
            nrm[i] = acc
        rotated = False
        for _round in range(mm - 1):
            for q in range(half):
                i = seat[q]
                j = seat[mm - 1 - q]
                gamma = 0.0
                if i < m and j < m:
                    for t in range(n):
                        gamma += w[i, t] * w[j, t]
                rot[q] = gamma
            for q in range(half):
                i = min(seat[q], seat[mm - 1 - q])
                j = max(seat[q], seat[mm - 1 - q])
                gamma = rot[q]
                rot[2 * half + q] = 0.0
                if gamma == 0.0 or abs(gamma) <= JACOBI_EPS * math.sqrt(nrm[i] * nrm[j]):
                    continue
                rotated = True
                alpha = nrm[i]
                beta = nrm[j]
                zeta = (beta - alpha) / (2.0 * gamma)
                tt = math.copysign(1.0, zeta) / (abs(zeta) + math.sqrt(1.0 + zeta * zeta))
                cs = 1.0 / math.sqrt(1.0 + tt * tt)
                rot[half + q] = cs
                rot[2 * half + q] = cs * tt
                # The rotation zeroes gamma: alpha -> alpha - t gamma, beta -> beta + t gamma.
                nrm[i] = max(alpha - tt * gamma, 0.0)
                nrm[j] = max(beta + tt * gamma, 0.0)
            for q in range(half):
                sn = rot[2 * half + q]
                if sn == 0.0:
                    continue
                cs = rot[half + q]
                i = min(seat[q], seat[mm - 1 - q])
                j = max(seat[q], seat[mm - 1 - q])
                for t in range(n):
                    wi = w[i, t]
                    wj = w[j, t]
                    w[i, t] = cs * wi - sn * wj
                    w[j, t] = sn * wi + cs * wj
                for t in range(p):
                    zi = z[i, t]
                    zj = z[j, t]
                    z[i, t] = cs * zi - sn * zj
                    z[j, t] = sn * zi + cs * zj
            # Next round: seat 0 stays, the others move one place round the circle.
            last = seat[mm - 1]
            for q in range(mm - 1, 1, -1):
                seat[q] = seat[q - 1]
            seat[1] = last
        if not rotated:
            break


def row_norms(w: Array, m: int, n: int, out: Array) -> None:
    """out[i] = ||w[i, :n]||, i < m."""
    for i in range(m):
        acc = 0.0
        for t in range(n):
            acc += w[i, t] * w[i, t]
        out[i] = math.sqrt(acc)


def order_desc(s: Array, k: int, order: IntArray) -> None:
    """order[:k] = the stable descending order of s[:k], as ``argsort(-s, kind="mergesort")``.

    An insertion sort: k is small (a Jacobi level's rows, a selection level's F directions).
    """
    for i in range(k):
        v = s[i]
        j = i
        while j > 0 and s[order[j - 1]] < v:
            order[j] = order[j - 1]
            j -= 1
        order[j] = i


def svd_scratch(M: int, n: int) -> tuple[int, int, int, int]:
    """Scratch of :func:`svd_into` for at most M rows and n columns.

    Rows and columns of its two matrices (W, Z), then the lengths of its float and int vectors.
    """
    r = min(M, n)
    return r, max(M, n), 2 * r + 3 * ((r + 1) // 2), n + 2 * r + 1


def svd_into(
    a: Array,
    y: Array,
    with_y: bool,
    lapack: bool,
    s: Array,
    vt: Array,
    uty: Array,
    w: Array,
    z: Array,
    fs: Array,
    iw: IntArray,
) -> int:
    """Thin SVD a = U diag(s) V^T of a (m x n); returns k = min(m, n).

    Writes s[:k] (descending) and vt[:k] (k x n), and with ``with_y`` uty[:k] = U^T y for
    y[:m].

    Scratch: the matrices w, z and the vectors fs, iw of :func:`svd_scratch`. The compiled
    Jacobi SVD (:func:`jacobi_sweeps`) below :data:`JACOBI_MAX_ROWS`, LAPACK above or when
    ``lapack``.
    """
    m, n = a.shape
    k = min(m, n)
    if lapack or k > JACOBI_MAX_ROWS:
        u, sl, vtl = np.linalg.svd(a, full_matrices=False)
        s[:k] = sl
        vt[:k] = vtl
        if with_y:
            uty[:k] = np.ascontiguousarray(u.T) @ y[:m]
        return k
    nrm = fs[:k]
    rot = fs[k:]
    norms = fs[k + 3 * ((k + 1) // 2) :]
    used = iw[:n]
    order = iw[n : n + k]
    seat = iw[n + k :]
    if m <= n:
        # Columns that are zero (joints a task does not involve: the other limbs of a
        # humanoid) take no part in the rotations: sweep over the others only.
        nu = 0
        for t in range(n):
            for i in range(m):
                if a[i, t] != 0.0:
                    used[nu] = t
                    nu += 1
                    break
        if not m <= nu < n:
            nu = n
            for t in range(n):
                used[t] = t
        for i in range(m):
            for t in range(nu):
                w[i, t] = a[i, used[t]]
            if with_y:
                z[i, 0] = y[i]
        jacobi_sweeps(w, m, nu, z, 1 if with_y else 0, nrm, seat, rot)
        row_norms(w, m, nu, norms)
    else:
        # Tall: the rows of a^T = U2 diag(s) V2^T, rotated with the identity, give V^T = U2^T.
        for i in range(n):
            for t in range(m):
                w[i, t] = a[t, i]
            for t in range(n):
                z[i, t] = 1.0 if i == t else 0.0
        jacobi_sweeps(w, n, m, z, n, nrm, seat, rot)
        row_norms(w, n, m, norms)
    order_desc(norms, k, order)
    for i in range(k):
        src = order[i]
        si = norms[src]
        s[i] = si
        inv = 1.0 / si if si > 0.0 else 0.0
        if m > n:
            for t in range(n):
                vt[i, t] = z[src, t]
            if with_y:
                acc = 0.0
                for t in range(m):
                    acc += (w[src, t] * inv) * y[t]
                uty[i] = acc
            continue
        if with_y:
            uty[i] = z[src, 0]
        for t in range(n):
            vt[i, t] = 0.0
        for t in range(nu):
            vt[i, used[t]] = w[src, t] * inv
    return k


jacobi_sweeps = njit(jacobi_sweeps, fastmath=True)
row_norms = njit(row_norms, fastmath=True)
order_desc = njit(order_desc)
svd_scratch = njit(svd_scratch)
svd_into = njit(svd_into)
