r"""The fast path of :func:`taskprio.hierarchy.resolve_hqp`: a certified hierarchical active set.

A guess of the active set (from the previous tick, or grown from the equality rows) turns the
HQP into an equality hierarchy: every equality row, and every inequality row that is *active*
(state +1: its target is its upper bound, -1: its lower bound) is a row of its level. The
engine's recursion (:func:`taskprio.hierarchy.engine.kernel.recursion_ws`, Nakamura's method
with the exact projector, Eq. 15 of Nakamura 1987) solves that hierarchy; no other
prioritized recursion is written here. The answer y is then **certified** against the
lexicographic definition (Escande, Mansard and Wieber 2014, Eq. 9-10), level by level, by the
Karush-Kuhn-Tucker conditions of each level's convex problem, which are sufficient:

1. **Primal.** Every inactive row holds its bounds; every active row's residual
   :math:`r_i = J_i y - \text{target}_i` is zero or on its violated side (an upper-active row
   with :math:`r_i < 0` would pay a slack it need not pay). The first level that fails
   changes one row, its largest violation relative to the row's norm (a violated row joins,
   a row inside its bound leaves; rows changed together compete in the level's least squares
   and can leave together, a cycle), and the hierarchy is solved again.
2. **Dual.** Level k minimises the differentiable convex :math:`f_k(y) = \|w_k(y)\|^2`,
   :math:`w_k = J_k y - \mathrm{clip}(J_k y, l_k, u_k)`, :math:`\nabla f_k = 2 J_k^T w_k`, on
   :math:`S_{k-1}`. At y its active constraints are the rows of the levels above that are
   equalities, or pinned (:math:`w \neq 0`: the value is the same on all of
   :math:`S_{k-1}`), both with multipliers of free sign (set F), and the inequality rows at a
   bound with zero slack (set S), whose multipliers must push inward. So y is optimal for
   level k iff

   .. math:: J_k^T w_k + F^T \nu_F + S^T \nu_S = 0, \quad \nu_{S,i} \ge 0 \text{ (upper)},
             \ \nu_{S,i} \le 0 \text{ (lower)}.

   With P the projector onto the complement of span(F) (an orthonormal basis built by
   modified Gram-Schmidt, twice), :math:`\nu_S` is the least-squares solution of
   :math:`P S^T \nu_S = -P J_k^T w_k`; the residual must vanish (the recursion's own
   least-squares optimality) and the signs hold. At a degenerate vertex (rows of S dependent
   after the projection, or more of them than free directions) the multipliers are not
   unique and a basic solution may have a wrong sign where another has none: there they are
   the non-negative least-squares solution (NNLS, Lawson and Hanson 1974, ch. 23) of the
   sign-adjusted system. The last problem, the least norm
   :math:`\min \tfrac12\|y\|^2` on :math:`S_L`, is checked the same way with gradient y.
   A wrong sign releases the worst such row and the hierarchy is solved again.

A certified y is the lexicographic optimum of :func:`~taskprio.hierarchy.resolve_hqp`; a
guess that does not certify within the iteration cap (degenerate active sets whose
multipliers are not unique, cycling) is reported as such and the caller falls back to the
exact cascade of QPs. Per solve: the engine's recursion on the active rows, O(M n) for the
primal check and, only when S is not empty, :math:`O(n^2 (|F| + |S|))` for the dual one; nothing is
allocated (every buffer is a view of the workspace of :class:`ActiveSetWorkspace`).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from taskprio.hierarchy.engine.kernel import recursion_ws, workspace_size
from taskprio.hierarchy.engine.policies import PINV
from taskprio.inverses import DEFAULT_RCOND
from taskprio.jit import njit

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Relative size below which a row's slack (its violation) counts as zero, relative to the
#: row scale :math:`\|J_i\|\|y\| + |\text{bound}| + 1`: well above the recursion's round-off on
#: these small problems, far below any violation a robot would notice.
SLACK_TOL = 1e-9

#: A multiplier of a row in S pointing outward by more than this (relative to the gradient
#: it balances, :math:`|\nu_i| \|J_i\| / \|g\|`) means the row should leave the active set.
DUAL_TOL = 1e-8

#: Largest stationarity residual (relative to the gradient's scale) a certified y may have:
#: the recursion is exact on its active set up to the directions it freezes between its
#: floor and trust thresholds (relative 1e-10 to 1e-9), far below this.
STATIONARITY_TOL = 1e-7

#: A row whose part orthogonal to the basis is below this fraction of its norm adds no
#: direction (its multiplier is taken as zero): the recursion's ``LOST_DIRECTION_TOL``.
DEPENDENT_TOL = 1e-10

#: Row states: inactive, active at the upper bound, at the lower bound, an equality row.
INACTIVE, UPPER, LOWER, EQUALITY = 0, 1, -1, 2

#: Return codes below zero: the engine's (non-finite entries, hand-over), a bad entry or
#: bound, no certificate within the iteration cap, a stationarity residual too large.
NONFINITE, HAND_OVER, BAD_INPUT, NOT_CERTIFIED, NOT_STATIONARY = -1, -2, -3, -4, -5


def float_size(M: int, n: int, L: int) -> int:
    """Length of the float64 workspace of :func:`solve_active` (M rows, n columns, L levels)."""
    Mq = max(M, 1)
    return 4 * Mq * n + n * n + Mq * Mq + 10 * Mq + 3 * n + 8 * L + workspace_size(M, n)


def int_size(M: int, L: int) -> int:
    """Length of the int64 workspace of :func:`solve_active`."""
    return 3 * max(M, 1) + L + 1


def _dot(a: Array, b: Array) -> float:
    acc = 0.0
    for t in range(a.shape[0]):
        acc += a[t] * b[t]
    return acc


def _remove_span(U: Array, p: int, v: Array) -> None:
    """Remove from v its projection on the first p (orthonormal) rows of U, twice (Gram-Schmidt)."""
    for _ in range(2):
        for j in range(p):
            c = _dot(U[j], v)
            for t in range(v.shape[0]):
                v[t] -= c * U[j, t]


def _row_tol(rown: float, ynorm: float, bound: float) -> float:
    return SLACK_TOL * (rown * ynorm + bound + 1.0)


def _check_input(A: Array, lo: Array, hi: Array) -> bool:
    """No NaN or infinite entry in A, no NaN bound, lower <= upper, lower < inf < ... ."""
    M, n = A.shape
    for i in range(M):
        for t in range(n):
            if not math.isfinite(A[i, t]):
                return False
        low, high = lo[i], hi[i]
        if math.isnan(low) or math.isnan(high) or low > high:
            return False
        if low == math.inf or high == -math.inf:
            return False
    return True


def _subset_least_squares(
    C: Array,
    sc: int,
    use: IntArray,
    d: Array,
    z: Array,
    W: Array,
    R: Array,
    keep: IntArray,
    v: Array,
    colnorm: Array,
) -> None:
    r"""Write z, the least-squares solution of :math:`\sum_{j \in use} z_j C_j = d` (others 0).

    Gram-Schmidt (twice) on the used rows of C in order, :math:`C_j = \sum_l R_{lj} W_l`;
    a row adding no direction (:data:`DEPENDENT_TOL`) gets :math:`z_j = 0`. R is left zero.
    """
    n = C.shape[1]
    q = 0
    for j in range(sc):
        z[j] = 0.0
        keep[j] = -1
        if not use[j]:
            continue
        for t in range(n):
            v[t] = C[j, t]
        for _ in range(2):
            for l_ in range(q):
                c = _dot(W[l_], v)
                R[l_, j] += c
                for t in range(n):
                    v[t] -= c * W[l_, t]
        size = math.sqrt(_dot(v, v))
        if size > DEPENDENT_TOL * colnorm[j]:
            for t in range(n):
                W[q, t] = v[t] / size
            R[q, j] = size
            keep[j] = q
            q += 1
    for j in range(sc - 1, -1, -1):
        if keep[j] < 0:
            continue
        l_ = keep[j]
        acc = _dot(W[l_], d)
        for jj in range(j + 1, sc):
            if keep[jj] >= 0:
                acc -= R[l_, jj] * z[jj]
        z[j] = acc / R[l_, j]
    for j in range(sc):
        for l_ in range(q):
            R[l_, j] = 0.0


def _nnls(
    C: Array,
    sc: int,
    d: Array,
    mu: Array,
    z: Array,
    use: IntArray,
    W: Array,
    R: Array,
    keep: IntArray,
    v: Array,
    colnorm: Array,
) -> float:
    r"""Lawson and Hanson's NNLS: :math:`\min \|\sum_j \mu_j C_j - d\|`, :math:`\mu \ge 0`.

    Over the first ``sc`` rows of C (Lawson and Hanson 1974, ch. 23); returns the residual.
    """
    n = C.shape[1]
    dn = math.sqrt(_dot(d, d))
    for j in range(sc):
        mu[j] = 0.0
        use[j] = 0
    for _outer in range(3 * sc + 3):
        for t in range(n):
            v[t] = d[t]
        for j in range(sc):
            if mu[j] != 0.0:
                for t in range(n):
                    v[t] -= mu[j] * C[j, t]
        best, best_w = -1, 1e-12 * dn
        for j in range(sc):
            if not use[j]:
                wj = _dot(C[j], v) / colnorm[j]
                if wj > best_w:
                    best, best_w = j, wj
        if best < 0:
            break
        use[best] = 1
        for _inner in range(sc + 1):
            _subset_least_squares(C, sc, use, d, z, W, R, keep, v, colnorm)
            alpha = 2.0
            for j in range(sc):
                if use[j] and z[j] <= 0.0:
                    step = mu[j] - z[j]
                    alpha = min(alpha, mu[j] / step) if step > 0.0 else 0.0
            if alpha >= 1.0:
                for j in range(sc):
                    mu[j] = z[j] if use[j] else 0.0
                break
            for j in range(sc):
                if use[j]:
                    mu[j] += alpha * (z[j] - mu[j])
                    if mu[j] <= 0.0:
                        mu[j] = 0.0
                        use[j] = 0
    for t in range(n):
        v[t] = d[t]
    for j in range(sc):
        for t in range(n):
            v[t] -= mu[j] * C[j, t]
    return math.sqrt(_dot(v, v))


def _dual_check(
    A: Array,
    offs: IntArray,
    state: IntArray,
    y: Array,
    res: Array,
    rown: Array,
    tol_rows: Array,
    U: Array,
    CS: Array,
    PS: Array,
    Rs: Array,
    g: Array,
    d: Array,
    v: Array,
    mu: Array,
    z: Array,
    colnorm: Array,
    srows: IntArray,
    keep: IntArray,
    use: IntArray,
) -> int:
    """The dual part of the certificate (module docstring, 2).

    Returns -1 when every level and the least-norm problem certify, the index of the row of S
    to release, or -2 when the stationarity residual is too large.
    """
    n = A.shape[1]
    L = offs.shape[0] - 1
    p = 0  # rows of the orthonormal basis U of span(F)
    sc = 0  # rows of S collected
    for k in range(L + 1):
        if k > 0:
            for i in range(offs[k - 1], offs[k]):
                if state[i] == INACTIVE:
                    continue
                if state[i] != EQUALITY and abs(res[i]) <= tol_rows[i]:
                    srows[sc] = i
                    sc += 1
                    continue
                if p < n:
                    for t in range(n):
                        v[t] = A[i, t]
                    _remove_span(U, p, v)
                    size = math.sqrt(_dot(v, v))
                    if size > DEPENDENT_TOL * rown[i]:
                        for t in range(n):
                            U[p, t] = v[t] / size
                        p += 1
        if sc == 0 or p == n:
            continue  # no sign-constrained row, or F spans everything (nu_S = 0 works)
        scale = 0.0
        if k < L:
            for t in range(n):
                g[t] = 0.0
            for i in range(offs[k], offs[k + 1]):
                # Rows at their bound to round-off have no slack (w = 0): only the others pull.
                if state[i] != INACTIVE and abs(res[i]) > tol_rows[i]:
                    scale += abs(res[i]) * rown[i]
                    for t in range(n):
                        g[t] += A[i, t] * res[i]
        else:
            for t in range(n):
                g[t] = y[t]
            scale = math.sqrt(_dot(y, y))
        if scale == 0.0:
            continue  # a satisfied level (f_k = 0), or y = 0: optimal
        # d = -P g; the columns C_j = sign_j P a_j of the rows of S (mu_j = sign_j nu_j >= 0).
        _remove_span(U, p, g)
        for t in range(n):
            d[t] = -g[t]
        for j in range(sc):
            i = srows[j]
            for t in range(n):
                CS[j, t] = state[i] * A[i, t]
            _remove_span(U, p, CS[j])
            colnorm[j] = rown[i]
            use[j] = 1
        _subset_least_squares(CS, sc, use, d, z, PS, Rs, keep, v, colnorm)
        for t in range(n):
            v[t] = d[t]
        unique = True
        for j in range(sc):
            if keep[j] < 0:
                unique = False
            for t in range(n):
                v[t] -= z[j] * CS[j, t]
        if math.sqrt(_dot(v, v)) > STATIONARITY_TOL * scale:
            return -2
        worst, worst_by = -1, DUAL_TOL
        for j in range(sc):
            outward = -z[j] * rown[srows[j]] / scale
            if outward > worst_by:
                worst, worst_by = srows[j], outward
        if worst < 0:
            continue
        # A degenerate vertex (dependent rows of S): the multipliers are not unique, and
        # another choice may have the right signs.
        if not unique or sc > n - p:
            resid = _nnls(CS, sc, d, mu, z, use, PS, Rs, keep, v, colnorm)
            if resid <= STATIONARITY_TOL * scale:
                continue
        return worst
    return -1


def solve_active(
    A: Array,
    lo: Array,
    hi: Array,
    offs: IntArray,
    state: IntArray,
    max_iter: int,
    y: Array,
    slack: Array,
    active: IntArray,
    counts: IntArray,
    fw: Array,
    iw: IntArray,
) -> int:
    r"""The certified active-set solve of the module docstring.

    Args:
        A: the stacked rows of the levels (M, n).
        lo: lower bounds (M,).
        hi: upper bounds (M,); level k is :math:`lo_k \le A_k y \le hi_k`.
        offs: level k is rows ``offs[k]:offs[k+1]`` (L + 1 entries).
        state: per row, the guess (INACTIVE, UPPER, LOWER; equality rows are set to
            EQUALITY here); left as the certified active set.
        max_iter: most hierarchies solved before giving up.
        y: the answer (n,).
        slack: each row's violation at y, zero below :data:`SLACK_TOL` (M,).
        active: level k's rows at or beyond a bound and its equality rows, as indices within
            the level, ascending, in ``active[offs[k] : offs[k] + counts[k]]`` (M,).
        counts: the number of such rows per level (L,).
        fw: float workspace of :func:`float_size` entries.
        iw: int workspace of :func:`int_size` entries.

    Returns:
        The number of hierarchies solved (>= 1) when y is certified, else a negative code
        (:data:`NONFINITE`, :data:`HAND_OVER`, :data:`BAD_INPUT`, :data:`NOT_CERTIFIED`,
        :data:`NOT_STATIONARY`); nothing but ``state`` is meaningful then.
    """
    M, n = A.shape
    L = offs.shape[0] - 1
    if not _check_input(A, lo, hi):
        return BAD_INPUT
    Mq = max(M, 1)
    o = 0
    Jc = fw[o : o + Mq * n].reshape(Mq, n)
    o += Mq * n
    Q = fw[o : o + Mq * n].reshape(Mq, n)
    o += Mq * n
    PS = fw[o : o + Mq * n].reshape(Mq, n)
    o += Mq * n
    CS = fw[o : o + Mq * n].reshape(Mq, n)
    o += Mq * n
    U = fw[o : o + n * n].reshape(n, n)
    o += n * n
    Rs = fw[o : o + Mq * Mq].reshape(Mq, Mq)
    o += Mq * Mq
    bc = fw[o : o + Mq]
    wq = fw[o + Mq : o + 2 * Mq]
    rown = fw[o + 2 * Mq : o + 3 * Mq]
    bound = fw[o + 3 * Mq : o + 4 * Mq]
    res = fw[o + 4 * Mq : o + 5 * Mq]
    vals = fw[o + 5 * Mq : o + 6 * Mq]
    mu = fw[o + 7 * Mq : o + 8 * Mq]
    z = fw[o + 8 * Mq : o + 9 * Mq]
    colnorm = fw[o + 9 * Mq : o + 10 * Mq]
    o += 10 * Mq
    g = fw[o : o + n]
    v = fw[o + n : o + 2 * n]
    d = fw[o + 2 * n : o + 3 * n]
    o += 3 * n
    diag = fw[o : o + 3 * L].reshape(L, 3)
    norms = fw[o + 3 * L : o + 4 * L]
    pols = fw[o + 4 * L : o + 8 * L].reshape(L, 4)
    o += 8 * L
    ws = fw[o:]
    srows = iw[:Mq]
    keep = iw[Mq : 2 * Mq]
    use = iw[2 * Mq : 3 * Mq]
    offc = iw[3 * Mq : 3 * Mq + L + 1]
    for k in range(L):
        norms[k] = 0.0
        pols[k, 0] = PINV
        pols[k, 1] = DEFAULT_RCOND
        pols[k, 2] = 0.0
        pols[k, 3] = 0.0
    for i in range(M):
        rown[i] = math.sqrt(_dot(A[i], A[i]))
        b = 0.0
        if math.isfinite(lo[i]):
            b = abs(lo[i])
        if math.isfinite(hi[i]) and abs(hi[i]) > b:
            b = abs(hi[i])
        bound[i] = b
        s = state[i]
        if lo[i] == hi[i]:
            state[i] = EQUALITY
        elif rown[i] == 0.0:
            state[i] = INACTIVE  # a zero row: its value is 0 whatever y, nothing to activate
        elif (s == UPPER and math.isfinite(hi[i])) or (s == LOWER and math.isfinite(lo[i])):
            state[i] = s
        else:
            state[i] = INACTIVE
    for it in range(max_iter):
        row = 0
        offc[0] = 0
        for k in range(L):
            for i in range(offs[k], offs[k + 1]):
                if state[i] != INACTIVE:
                    for t in range(n):
                        Jc[row, t] = A[i, t]
                    bc[row] = hi[i] if state[i] == UPPER else lo[i]
                    row += 1
            offc[k + 1] = row
        for t in range(n):
            y[t] = 0.0
        status = recursion_ws(
            Jc[:row], bc[:row], offc, pols, norms, 0, False, False, y, diag, Q, wq, ws
        )
        if status < 0:
            return status
        ynorm = math.sqrt(_dot(y, y))
        for i in range(M):
            vals[i] = _dot(A[i], y)
        # The first level whose active set is wrong changes one row: the largest violation
        # (a violated inactive row joins, an active row inside its bound leaves), relative to
        # the row's norm. One row at a time: rows added together compete in the level's least
        # squares and can leave it together, a cycle.
        pick, pick_state, pick_by = -1, INACTIVE, 0.0
        for k in range(L):
            for i in range(offs[k], offs[k + 1]):
                s = state[i]
                if s == EQUALITY or rown[i] == 0.0:
                    continue
                tol = _row_tol(rown[i], ynorm, bound[i])
                val = vals[i]
                want, by = s, 0.0
                if val > hi[i] + tol:
                    want, by = UPPER, val - hi[i]
                elif val < lo[i] - tol:
                    want, by = LOWER, lo[i] - val
                elif s == UPPER and val < hi[i] - tol:
                    want, by = INACTIVE, hi[i] - val
                elif s == LOWER and val > lo[i] + tol:
                    want, by = INACTIVE, val - lo[i]
                if want != s and by > pick_by * rown[i]:
                    pick, pick_state, pick_by = i, want, by / rown[i]
            if pick >= 0:
                break
        if pick >= 0:
            state[pick] = pick_state
            continue
        for i in range(M):
            s = state[i]
            if s == INACTIVE:
                res[i] = 0.0
            else:
                res[i] = vals[i] - (hi[i] if s == UPPER else lo[i])
            slack[i] = _row_tol(rown[i], ynorm, bound[i])  # the row tolerances, for now
        release = _dual_check(
            A, offs, state, y, res, rown, slack, U, CS, PS, Rs, g, d, v, mu, z, colnorm, srows,
            keep, use,
        )  # fmt: skip
        if release < -1:
            return NOT_STATIONARY
        if release >= 0:
            state[release] = INACTIVE
            continue
        for k in range(L):
            c = 0
            for i in range(offs[k], offs[k + 1]):
                tol = slack[i]
                val = vals[i]
                s = val - min(max(val, lo[i]), hi[i])
                if abs(s) <= tol:
                    s = 0.0
                slack[i] = s
                if abs(val - lo[i]) <= tol or abs(val - hi[i]) <= tol or s != 0.0 or lo[i] == hi[i]:
                    active[offs[k] + c] = i - offs[k]
                    c += 1
            counts[k] = c
        return it + 1
    return NOT_CERTIFIED


class ActiveSetWorkspace:
    """Buffers of :func:`solve_active` for one structure (level sizes, columns), and its state.

    Kept by :class:`taskprio.hierarchy.HQPWarmStart` between the calls of a control loop, so
    that a tick copies its rows into preallocated arrays and starts from the previous tick's
    certified active set. It holds ``sizes`` (rows per level) and ``n`` (columns); the stacked
    levels ``A`` (M, n), ``lo`` and ``hi`` (M,) and their offsets ``offs`` (L + 1,); ``state``,
    the active set of the last call per row (INACTIVE, UPPER, LOWER, EQUALITY); the outputs
    ``y``, ``slack``, ``active`` and ``counts`` of :func:`solve_active`; and its float and int
    workspaces ``fw`` and ``iw``.
    """

    def __init__(self, sizes: tuple[int, ...], n: int) -> None:
        M, L = sum(sizes), len(sizes)
        self.sizes = sizes
        self.n = n
        self.A = np.zeros((M, n))
        self.lo = np.zeros(M)
        self.hi = np.zeros(M)
        self.offs = np.zeros(L + 1, dtype=np.int64)
        self.offs[1:] = np.cumsum(sizes)
        self.state = np.zeros(M, dtype=np.int64)
        self.y = np.zeros(n)
        self.slack = np.zeros(M)
        self.active = np.zeros(M, dtype=np.int64)
        self.counts = np.zeros(L, dtype=np.int64)
        self.fw = np.zeros(float_size(M, n, L))
        self.iw = np.zeros(int_size(M, L), dtype=np.int64)

    def solve(self, A: Array, max_iter: int) -> int:
        """:func:`solve_active` on ``A`` (the stacked rows, or their weighted form)."""
        return int(
            solve_active(
                A,
                self.lo,
                self.hi,
                self.offs,
                self.state,
                max_iter,
                self.y,
                self.slack,
                self.active,
                self.counts,
                self.fw,
                self.iw,
            )
        )


_dot = njit(_dot, fastmath=True)
_remove_span = njit(_remove_span, fastmath=True)
_row_tol = njit(_row_tol)
_check_input = njit(_check_input)
_subset_least_squares = njit(_subset_least_squares)
_nnls = njit(_nnls)
_dual_check = njit(_dual_check)
solve_active = njit(solve_active)
