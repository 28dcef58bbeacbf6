r"""Fast path of the velocity/acceleration resolvers, equal to :mod:`taskprio.hierarchy.velocity`.

:func:`resolve_velocity_fast` and :func:`resolve_acceleration_fast` take the same arguments and
return the same result types as :func:`~taskprio.hierarchy.velocity.resolve_velocity` and
:func:`~taskprio.hierarchy.velocity.resolve_acceleration`; they compute the same recursion
(same per-level floor and trust thresholds, frozen directions between them, same spectral
filters, same diagnostics) with three changes of representation that make a control tick cheap:

1. **Rank-sized projectors.** The null-space projector is never an n x n matrix:

   .. math:: N_{k-1} = I - \sum_i w_i\, q_i q_i^T = I - Q^T \mathrm{diag}(w) Q,

   where the rows :math:`q_i` of Q are the right singular vectors removed by the higher
   levels (:math:`w_i = 1` for ``projector="exact"``, :math:`w_i = \sigma_i f(\sigma_i)` for
   ``"damped"``). Then :math:`J_k N_{k-1} = J_k - ((J_k Q^T) \mathrm{diag}(w)) Q` costs
   :math:`O(m_k r n)` instead of :math:`O(m_k n^2)`: the cost grows linearly in n for fixed
   task dimensions.

2. **A one-sided Jacobi SVD** (Hestenes 1958) of the small projected Jacobians, compiled
   with numba: rotations :math:`W \leftarrow G^T W` of the rows of :math:`W = J_k N_{k-1}`
   until they are pairwise orthogonal; then :math:`\sigma_i = \|w_i\|`, :math:`v_i = w_i /
   \sigma_i`, :math:`U = \prod G`. U itself is never formed: the kernel only needs
   :math:`U^T y` for the level's right-hand side y, and the same rotations applied to y give
   it (m entries rotated per pair instead of an m x m accumulation). The pairs are visited in
   round-robin order: each round rotates disjoint pairs, whose angle computations (a
   latency-bound chain of divisions and square roots) then overlap on the CPU. Unlike an
   eigen-decomposition of the Gram matrix :math:`J N J^T` (which squares the condition
   number, so a lost direction shows up as :math:`\sqrt{\epsilon}\,\sigma_1 \approx
   10^{-8}\sigma_1` and defeats the :math:`10^{-10}` threshold), it resolves small singular
   values to :math:`O(\epsilon\,\sigma_1)`, as LAPACK does. Columns that are zero in every
   row (the joints of other limbs in an unprojected humanoid foot task) are left out of the
   sweeps. Levels with min(m, n) above :data:`JACOBI_MAX_ROWS` use LAPACK's SVD inside the
   kernel. The inner loops (sweeps, projections, norms) are compiled with floating-point
   reassociation and contraction (:data:`_FASTMATH`), which vectorizes their dot products;
   NaN and inf keep their meaning. (A pivoted Householder-LQ preconditioning of wide levels,
   Jacobi on :math:`L^T` as Drmac and Veselic, and a Gram-eigenvector preconditioning of
   the sweeps were both measured slower at these sizes, 3 x 9 to 6 x 38.)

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

Equality. Every path is checked against the reference in ``tests/test_fast.py`` on random,
rank-deficient, conflicting and near-singular stacks and every method x inverse x projector
combination, to :data:`EQUALITY_RTOL` relative to the solution's scale (``1e-12`` on
well-conditioned stacks; a near-singular level amplifies round-off by its condition number in
both implementations alike). Three cases are not bit-for-bit comparable with any SVD and are
routed to the reference: a user-defined policy class,
:class:`~taskprio.inverses.LowIsotropic` damping a repeated smallest kept singular value (its
extra damping of "the smallest direction" then depends on the SVD routine's choice of basis;
a posture level is the common case), and a level that keeps a projected singular value below
``1e-3`` times its norm (its directions are then round-off dominated).

Entry points. :func:`resolve_velocity_stacked` takes all levels in one preallocated buffer
(no per-tick concatenation), for an assembler that writes rows in place. The compiled
recursion :func:`_kernel_ws` takes every buffer it needs (projector, SVD scratch and outputs,
filters, index arrays) as views of one float64 workspace of :func:`_workspace_size` entries,
so it allocates nothing per level; the compiled tick (:mod:`taskprio.compiled`) owns one
workspace, :func:`_kernel` allocates one per call.

Backends. With numba installed the kernel is compiled on first use (``cache=True``: the
compiled code is stored next to this module and reused by later processes, so a CLI run pays
the compilation once per install; :func:`warm_up` compiles ahead of the first control tick).
Without numba the same recursion runs as NumPy code with LAPACK SVDs (``backend="numpy"``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_spd
from taskprio.errors import TaskprioError
from taskprio.hierarchy import velocity as _ref
from taskprio.hierarchy.results import AccelerationResult, LevelDiagnostics, VelocityResult
from taskprio.inverses import (
    DEFAULT_RCOND,
    Damped,
    LowIsotropic,
    Pinv,
    VariableDamping,
    _SpectralPolicy,
)

__all__ = [
    "BACKEND",
    "EQUALITY_RTOL",
    "HAVE_NUMBA",
    "JACOBI_MAX_ROWS",
    "recursion_stacked",
    "resolve_acceleration_fast",
    "resolve_velocity_fast",
    "resolve_velocity_stacked",
    "solve_stacked",
    "warm_up",
]

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

try:  # numba is optional (the ``fast`` extra)
    import numba as _numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised where numba is absent
    _numba = None  # type: ignore[assignment]
    HAVE_NUMBA = False

#: Backend used by default: ``"numba"`` when numba imports, else ``"numpy"``.
BACKEND = "numba" if HAVE_NUMBA else "numpy"

#: Relative agreement with the reference resolver checked by the tests, as
#: ``|x_fast - x_ref| <= EQUALITY_RTOL * max(1, |x_ref|)`` (well-conditioned stacks).
EQUALITY_RTOL = 1e-12

#: Largest min(m, n) decomposed by the compiled Jacobi SVD; larger levels call LAPACK (the
#: Jacobi sweeps cost O(m^2 n) each, LAPACK's fixed overhead is paid back beyond this size).
JACOBI_MAX_ROWS = 12

#: A right singular vector of K = S_c N whose singular value tau is below this counts as one of
#: the "rest" directions (sigma = c): it changes sigma by at most c tau^2 / 2 = 5e-17 c.
_TAU_CUT = 1e-8

#: Off-diagonal tolerance of the Jacobi rotations, relative to the row norms.
_JACOBI_EPS = 1e-15
_JACOBI_MAX_SWEEPS = 60

_TINY = float(np.finfo(float).tiny)
_EPS = float(np.finfo(float).eps)
#: The exponent bits of a float64: all ones for inf and NaN.
_EXPONENT = 0x7FF0000000000000
_LOST = float(_ref.LOST_DIRECTION_TOL)
_NOISE_MARGIN = float(_ref.NOISE_MARGIN)
#: A level keeping a projected singular value below this times ||J_k||_F goes to the
#: reference: its directions are then defined only to ~eps / 1e-3 and no two SVD routines
#: agree on them (both answers are round-off dominated; the reference's is the one checked).
#: The answers of two routines differ by about eps / sigma^2, so 1e-3 keeps a stack and its
#: prefixes within ~1e-10 of each other whichever path each one takes (the fuzz tests compare
#: them); 1e-6 let them differ by 1e-4 on a 10^4-example run.
_ILL_CONDITIONED = 1e-3
#: Relative gap below which two singular values count as one repeated value (see _ambiguous).
_DEGENERATE_GAP = 1e-8

# Policy codes of the kernel: (code, p1, p2, p3).
_PINV, _DAMPED, _VARIABLE, _LOWISO = 0, 1, 2, 3


#: Floating-point relaxations of the inner-loop helpers: reassociation (vectorized dot
#: products), contraction to FMA, no signed zeros, reciprocals. Never "nnan"/"ninf": the
#: kernel relies on NaN and inf semantics.
_FASTMATH = frozenset({"contract", "reassoc", "nsz", "arcp"})


def _njit(func: Any, fastmath: bool = False) -> Any:
    if _numba is None:
        return func
    flags = set(_FASTMATH) if fastmath else False
    return _numba.njit(cache=True, nogil=True, fastmath=flags)(func)


# --------------------------------------------------------------------------- numerics kernels
def _jacobi_sweeps(
    w: Array, m: int, n: int, z: Array, p: int, nrm: Array, seat: IntArray, rot: Array
) -> None:
    """One-sided Jacobi on the rows of W = w[:m, :n], in place: rotations W <- G^T W until the
    rows are pairwise orthogonal; the rows of Z = z[:m, :p] get the same rotations.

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
    for _sweep in range(_JACOBI_MAX_SWEEPS):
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
                if gamma == 0.0 or abs(gamma) <= _JACOBI_EPS * math.sqrt(nrm[i] * nrm[j]):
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


def _row_norms(w: Array, m: int, n: int, out: Array) -> None:
    """out[i] = ||w[i, :n]||, i < m."""
    for i in range(m):
        acc = 0.0
        for t in range(n):
            acc += w[i, t] * w[i, t]
        out[i] = math.sqrt(acc)


def _order_desc(s: Array, k: int, order: IntArray) -> None:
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


def _svd_scratch(M: int, n: int) -> tuple[int, int, int, int]:
    """Scratch of :func:`_svd_into` for at most M rows and n columns: rows and columns of its
    two matrices (W, Z), then the lengths of its float and int vectors."""
    r = min(M, n)
    return r, max(M, n), 2 * r + 3 * ((r + 1) // 2), n + 2 * r + 1


def _svd_into(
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
    """Thin SVD a = U diag(s) V^T of a (m x n): writes s[:k] (descending) and vt[:k] (k x n),
    k = min(m, n), and with ``with_y`` uty[:k] = U^T y for y[:m]; returns k.

    Scratch: the matrices w, z and the vectors fs, iw of :func:`_svd_scratch`. The compiled
    Jacobi SVD (:func:`_jacobi_sweeps`) below :data:`JACOBI_MAX_ROWS`, LAPACK above or when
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
        _jacobi_sweeps(w, m, nu, z, 1 if with_y else 0, nrm, seat, rot)
        _row_norms(w, m, nu, norms)
    else:
        # Tall: the rows of a^T = U2 diag(s) V2^T, rotated with the identity, give V^T = U2^T.
        for i in range(n):
            for t in range(m):
                w[i, t] = a[t, i]
            for t in range(n):
                z[i, t] = 1.0 if i == t else 0.0
        _jacobi_sweeps(w, n, m, z, n, nrm, seat, rot)
        _row_norms(w, n, m, norms)
    _order_desc(norms, k, order)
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


def _vd_sq(sigma_min: float, eps: float, lambda_max: float) -> float:
    if sigma_min >= eps:
        return 0.0
    r = sigma_min / eps
    return (1.0 - r * r) * lambda_max * lambda_max


def _pinv_filter(s: Array, k: int, rcond: float, f: Array) -> None:
    for i in range(k):
        f[i] = 0.0
    if s[0] > 0.0:
        cut = rcond * s[0]
        for i in range(k):
            if s[i] > cut:
                f[i] = 1.0 / s[i]


def _damped_filter(s: Array, k: int, lam2: float, extra_last: float, f: Array) -> None:
    for i in range(k):
        den = s[i] * s[i] + lam2
        if i == k - 1:
            den += extra_last
        f[i] = s[i] / den if den > 0.0 else 0.0


def _filter(s: Array, k: int, pol: Array, f: Array) -> float:
    """f[:k] = the spectral filter f(s[:k]) of a policy row (code, p1, p2, p3), k >= 1;
    returns lambda^2."""
    code = int(pol[0])
    if code == _PINV:
        _pinv_filter(s, k, pol[1], f)
        return 0.0
    if code == _DAMPED:
        lam2 = pol[1] * pol[1]
        _damped_filter(s, k, lam2, 0.0, f)
        return lam2
    lam2 = _vd_sq(s[k - 1], pol[1], pol[2])
    if code == _VARIABLE:
        if lam2 == 0.0:
            _pinv_filter(s, k, DEFAULT_RCOND, f)
            return 0.0
        _damped_filter(s, k, lam2, 0.0, f)
        return lam2
    b2 = pol[3] * pol[3]
    _damped_filter(s, k, b2, lam2, f)
    return b2 + lam2


def _frobenius(a: Array) -> float:
    acc = 0.0
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            acc += a[i, j] * a[i, j]
    return math.sqrt(acc)


def _apply_n(y: Array, Q: Array, wq: Array, r: int, out: Array) -> None:
    """out = N y = y - Q^T diag(w) Q y over the first r rows of Q (out and y distinct)."""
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


def _project(Jk: Array, Q: Array, wq: Array, r: int, Jp: Array) -> None:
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


def _complement_rows(Q: Array, comp: IntArray, r: int, K: Array) -> None:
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


def _residual(Jk: Array, bk: Array, x: Array, y: Array) -> None:
    """y = b_k - J_k x."""
    m, n = Jk.shape
    for i in range(m):
        acc = 0.0
        for t in range(n):
            acc += Jk[i, t] * x[t]
        y[i] = bk[i] - acc


def _selection_scale(J: Array, cols: IntArray, mark: IntArray) -> float:
    """c if every row of J is c e_j^T (distinct j, common c > 0), else -1.0; fills ``cols``.

    ``mark`` (n) flags the selected columns (exactly cols[:m] when it returns c > 0).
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


def _all_finite(J: Array, b: Array) -> bool:
    """Whether every entry of J and b is finite: its exponent bits are not all ones (an
    integer reduction over the bit patterns, which vectorizes)."""
    bad = 0
    for u in J.view(np.int64).flat:
        bad += (u & _EXPONENT) == _EXPONENT
    for u in b.view(np.int64):
        bad += (u & _EXPONENT) == _EXPONENT
    return bad == 0


def _count_above(s: Array, k: int, tol: float) -> int:
    """How many of s[:k] exceed tol."""
    c = 0
    for i in range(k):
        if s[i] > tol:
            c += 1
    return c


def _ambiguous(s: Array, rank: int, pol: Array) -> bool:
    """LowIsotropic's extra damping of "the smallest direction" on a repeated smallest kept value.

    Which vector of a repeated singular value is "the smallest direction" is arbitrary (it
    depends on the SVD routine's choice of basis), so no two implementations agree there;
    such calls go to the reference, so that the fast path always returns its answer.
    """
    if int(pol[0]) != _LOWISO or rank < 2:
        return False
    if _vd_sq(s[rank - 1], pol[1], pol[2]) == 0.0:
        return False
    return s[rank - 2] - s[rank - 1] <= _DEGENERATE_GAP * s[rank - 2]


def _kept_filter(s: Array, rank: int, pol: Array, f: Array) -> float:
    """f[:rank] and lambda^2 of the policy on the kept singular values s[:rank] (as the
    reference)."""
    if rank == 0:
        return 0.0
    return _filter(s, rank, pol, f)


def _workspace_size(M: int, n: int) -> int:
    """Length of the float64 workspace of :func:`_kernel_ws` for levels of M rows in all on n
    columns (its int64 buffers are views of its tail)."""
    Mq = max(M, 1)
    R, C, fsvd, isvd = _svd_scratch(Mq, n)
    return 4 * Mq * n + 2 * R * C + 8 * Mq + 5 * n + fsvd + 4 * n + Mq + isvd


def _kernel_ws(
    J: Array,
    b: Array,
    offs: IntArray,
    pols: Array,
    method: int,
    damped_projector: bool,
    lapack: bool,
    x: Array,
    diag: Array,
    ws: Array,
) -> int:
    """The prioritized recursion; writes x (n,) and diag (L, 3) = (sigma_min, lambda, rank).

    Every buffer is a view of ``ws`` (float64, at least :func:`_workspace_size` (M, n)
    entries; its contents are overwritten): nothing is allocated per call or per level, except
    by the LAPACK SVD of a level above :data:`JACOBI_MAX_ROWS`.

    Returns 0; 1 if J or b holds a non-finite entry; 2 if the call must go to the reference
    (:func:`_ambiguous`). Nothing is meaningful unless it returns 0.
    """
    M, n = J.shape
    if ws.shape[0] < _workspace_size(M, n):
        raise ValueError("kernel workspace too small")
    if not _all_finite(J, b):
        return 1
    L = offs.shape[0] - 1
    Mq = max(M, 1)
    R, C, fsvd, isvd = _svd_scratch(Mq, n)
    # The matrices, the float vectors, then the int64 ones (views of the tail). The matrices
    # are row slices of two reshaped blocks: a reshape costs a call, a slice nothing.
    mats = ws[: 4 * Mq * n].reshape(4 * Mq, n)
    Q = mats[:Mq]
    Jbuf = mats[Mq : 2 * Mq]  # J_k N, or K = S_c N of a selection level
    vt = mats[2 * Mq : 3 * Mq]  # V^T of J_k N (of K: F in its rows)
    vtJ = mats[3 * Mq :]  # V^T of J_k (chiaverini)
    o = 4 * Mq * n
    svdm = ws[o : o + 2 * R * C].reshape(2 * R, C)
    Ws = svdm[:R]
    Zs = svdm[R:]
    o += 2 * R * C
    wq = ws[o : o + Mq]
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
        if r == n and method == 0 and not damped_projector:
            # No freedom left (e.g. a posture level under 6 + 3 rows on 9 joints): the level
            # has rank 0, no damping, and changes nothing.
            diag[k, 0] = 0.0
            diag[k, 1] = 0.0
            diag[k, 2] = 0
            continue
        c = -1.0
        if k == L - 1 and not damped_projector and int(pol[0]) != _LOWISO and 2 * m > n and m <= n:
            c = _selection_scale(Jk, cols, mark)
        if c > 0.0:
            # The Frobenius sum over the m nonzeros (the zeros add nothing).
            acc = 0.0
            for _i in range(m):
                acc += c * c
            norm = max(math.sqrt(acc), _TINY)
        else:
            norm = max(_frobenius(Jk), _TINY)
        floor = max(_LOST, noise) * norm
        tol = max(_LOST, noise / _NOISE_MARGIN) * norm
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
                _complement_rows(Q, comp, r, K)
                kt = _svd_into(K, yk, False, lapack, sJ, vt, uty, Ws, Zs, fs, iw)
                for j in range(kt):
                    if sJ[j] > _TAU_CUT:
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
            _order_desc(sF, nF, order)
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
            rank = _count_above(s, m, floor)
            used = _count_above(s, m, tol)
            lam2_p = _kept_filter(s, used, pol, f)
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
                    _apply_n(v1, Q, wq, r, v2)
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
                rj = _count_above(sJ, m, _LOST * norm)
                lam2 = _kept_filter(sJ, rj, pol, fJ)
                if rj > 0:
                    for t in range(n):
                        v1[t] = 0.0
                    for i in range(m):
                        v1[cols[i]] = fJ[i] * bk[i]
                    _apply_n(v1, Q, wq, r, v2)
                    for t in range(n):
                        x[t] += v2[t]
            diag[k, 0] = s[m - 1] if rank == m else 0.0
            diag[k, 1] = math.sqrt(lam2)
            diag[k, 2] = rank
            continue
        # ----- generic level -----
        Jp = Jbuf[:m]
        _project(Jk, Q, wq, r, Jp)
        # The right-hand side rotated with the SVD: U^T (b_k - J_k x) (nakamura), or nothing.
        if method == 0:
            _residual(Jk, bk, x, yk)
        kk = _svd_into(Jp, yk, method == 0, lapack, s, vt, uty, Ws, Zs, fs, iw)
        rank = _count_above(s, kk, floor)
        used = _count_above(s, kk, tol)
        if _ambiguous(s, used, pol) or (rank > 0 and s[rank - 1] < _ILL_CONDITIONED * norm):
            return 2
        lam2_p = _kept_filter(s, used, pol, f)
        if method == 0:
            lam2 = lam2_p
            for i in range(used):
                g = f[i] * uty[i]
                for t in range(n):
                    x[t] += g * vt[i, t]
        else:
            _svd_into(Jk, bk, True, lapack, sJ, vtJ, utb, Ws, Zs, fs, iw)
            rj = _count_above(sJ, kk, _LOST * norm)
            if _ambiguous(sJ, rj, pol):
                return 2
            lam2 = _kept_filter(sJ, rj, pol, fJ)
            if rj > 0:
                for t in range(n):
                    v1[t] = 0.0
                for i in range(rj):
                    gi = fJ[i] * utb[i]
                    for t in range(n):
                        v1[t] += gi * vtJ[i, t]
                _apply_n(v1, Q, wq, r, v2)
                for t in range(n):
                    x[t] += v2[t]
        diag[k, 0] = s[kk - 1] if rank == kk else 0.0
        diag[k, 1] = math.sqrt(lam2)
        diag[k, 2] = rank
        removed = used if damped_projector else rank
        if k == L - 1 or removed == 0:
            continue
        # Projector round-off of this level raises the lower levels' thresholds.
        noise += n * _EPS * _frobenius(Jp) / s[removed - 1]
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
    return 0


def _kernel(
    J: Array,
    b: Array,
    offs: IntArray,
    pols: Array,
    method: int,
    damped_projector: bool,
    lapack: bool,
    x: Array,
    diag: Array,
) -> int:
    """:func:`_kernel_ws` with a workspace of its own (allocated per call)."""
    ws = np.empty(_workspace_size(J.shape[0], J.shape[1]))
    return _kernel_ws(J, b, offs, pols, method, damped_projector, lapack, x, diag, ws)


_jacobi_sweeps = _njit(_jacobi_sweeps, fastmath=True)
_row_norms = _njit(_row_norms, fastmath=True)
_order_desc = _njit(_order_desc)
_svd_scratch = _njit(_svd_scratch)
_svd_into = _njit(_svd_into)
_vd_sq = _njit(_vd_sq)
_pinv_filter = _njit(_pinv_filter)
_damped_filter = _njit(_damped_filter)
_filter = _njit(_filter)
_frobenius = _njit(_frobenius, fastmath=True)
_apply_n = _njit(_apply_n, fastmath=True)
_project = _njit(_project, fastmath=True)
_complement_rows = _njit(_complement_rows, fastmath=True)
_residual = _njit(_residual, fastmath=True)
_selection_scale = _njit(_selection_scale)
_all_finite = _njit(_all_finite)
_count_above = _njit(_count_above)
_ambiguous = _njit(_ambiguous)
_kept_filter = _njit(_kept_filter)
_workspace_size = _njit(_workspace_size)
_kernel_ws = _njit(_kernel_ws)
_kernel_numba = _njit(_kernel)


# --------------------------------------------------------------------------- NumPy backend
def _numpy_recursion(
    J: Array,
    b: Array,
    offs: NDArray[np.int64],
    pols: Array,
    method: int,
    damped_projector: bool,
    x: Array,
    diag: Array,
) -> int:
    """The recursion with NumPy/LAPACK SVDs and the rank-sized projector (no numba)."""
    if not (np.isfinite(J).all() and np.isfinite(b).all()):
        return 1
    n = J.shape[1]
    L = offs.shape[0] - 1
    Q = np.zeros((0, n))
    wq = np.zeros(0)
    noise = 0.0
    x[:] = 0.0
    for k in range(L):
        Jk = J[offs[k] : offs[k + 1]]
        bk = b[offs[k] : offs[k + 1]]
        pol = pols[k]
        norm = max(float(np.linalg.norm(Jk)), _TINY)
        floor = max(_LOST, noise) * norm
        tol = max(_LOST, noise / _NOISE_MARGIN) * norm
        Jp = Jk - ((Jk @ Q.T) * wq) @ Q if Q.shape[0] else Jk
        u, s, vt = np.linalg.svd(Jp, full_matrices=False)
        rank = int(np.count_nonzero(s > floor))
        used = int(np.count_nonzero(s > tol))
        if _ambiguous(s, used, pol) or (rank > 0 and s[rank - 1] < _ILL_CONDITIONED * norm):
            return 2
        S, V = s[:used], vt[:used]
        f, lam2 = _np_filter(S, pol) if used else (S, 0.0)
        if method == 0:
            if used:
                x += V.T @ (f * (u[:, :used].T @ (bk - Jk @ x)))
        else:
            uJ, sJ, vtJ = np.linalg.svd(Jk, full_matrices=False)
            rj = int(np.count_nonzero(sJ > _LOST * norm))
            if _ambiguous(sJ, rj, pol):
                return 2
            lam2 = 0.0
            if rj:
                fJ, lam2 = _np_filter(sJ[:rj], pol)
                y = vtJ[:rj].T @ (fJ * (uJ[:, :rj].T @ bk))
                x += y - Q.T @ (wq * (Q @ y)) if Q.shape[0] else y
        diag[k] = (s[-1] if rank == s.size else 0.0, math.sqrt(lam2), rank)
        removed = used if damped_projector else rank
        if removed:
            noise += n * _EPS * float(np.linalg.norm(Jp)) / float(s[removed - 1])
            if damped_projector:
                Q = np.vstack([Q, V])
                wq = np.concatenate([wq, S * f])
            else:
                Q = np.vstack([Q, vt[:rank]])
                wq = np.concatenate([wq, np.ones(rank)])
    return 0


def _np_filter(s: Array, pol: Array) -> tuple[Array, float]:
    """The policy's filter on kept (positive) singular values, as :func:`_filter`."""
    code = int(pol[0])
    if code == _PINV:
        return np.where(s > pol[1] * s[0], 1.0 / s, 0.0), 0.0
    if code == _DAMPED:
        lam2 = float(pol[1]) ** 2
        return _np_damped(s, lam2, 0.0), lam2
    lam2 = _vd_sq_py(float(s[-1]), float(pol[1]), float(pol[2]))
    if code == _VARIABLE:
        if lam2 == 0.0:
            return np.where(s > DEFAULT_RCOND * s[0], 1.0 / s, 0.0), 0.0
        return _np_damped(s, lam2, 0.0), lam2
    b2 = float(pol[3]) ** 2
    return _np_damped(s, b2, lam2), b2 + lam2


def _vd_sq_py(sigma_min: float, eps: float, lambda_max: float) -> float:
    if sigma_min >= eps:
        return 0.0
    r = sigma_min / eps
    return (1.0 - r * r) * lambda_max * lambda_max


def _np_damped(s: Array, lam2: float, extra_last: float) -> Array:
    den = s * s + lam2
    den[-1] += extra_last
    return np.where(den > 0.0, s / np.where(den > 0.0, den, 1.0), 0.0)


# --------------------------------------------------------------------------- front end
#: Whether :func:`warm_up` has run in this process.
_WARM = False
_POLICY_ROWS: dict[Any, Array] = {}
#: Per (inverse, level sizes): row offsets, policy rows and level slices, reused every tick.
_PLANS: dict[Any, tuple[NDArray[np.int64], Array, list[slice]]] = {}
_MAX_PLANS = 256


def _policy_row(p: _SpectralPolicy) -> Array | None:
    """Kernel encoding of a built-in policy, None for a user-defined one (cached)."""
    try:
        return _POLICY_ROWS[p]
    except (KeyError, TypeError):
        pass
    t = type(p)
    if t is Pinv:
        row = np.array([_PINV, p.rcond, 0.0, 0.0])  # type: ignore[attr-defined]
    elif t is Damped:
        row = np.array([_DAMPED, p.damping, 0.0, 0.0])  # type: ignore[attr-defined]
    elif t is VariableDamping:
        row = np.array([_VARIABLE, p.eps, p.lambda_max, 0.0])  # type: ignore[attr-defined]
    elif t is LowIsotropic:
        row = np.array([_LOWISO, p.eps, p.lambda_max, p.beta])  # type: ignore[attr-defined]
    else:
        return None
    try:
        _POLICY_ROWS[p] = row
    except TypeError:  # unhashable policy: no caching
        pass
    return row


def _as_levels(levels: Sequence[tuple[ArrayLike, ArrayLike]]) -> list[tuple[Array, Array]]:
    """Fast acceptance of well-formed float64 levels; anything else goes through validation.

    Finiteness is checked by the kernel (an error is raised through the reference then).
    """
    if isinstance(levels, np.ndarray) or len(levels) == 0:
        return _ref.validate_levels(levels)
    out: list[tuple[Array, Array]] = []
    n = -1
    for level in levels:
        if not (isinstance(level, tuple) and len(level) == 2):
            return _ref.validate_levels(levels)
        J, b = level
        if not (
            isinstance(J, np.ndarray)
            and isinstance(b, np.ndarray)
            and J.dtype == np.float64
            and b.dtype == np.float64
            and J.ndim == 2
            and b.ndim == 1
            and J.shape[0] >= 1
            and J.shape[1] >= 1
            and b.shape[0] == J.shape[0]
            and (n < 0 or J.shape[1] == n)
        ):
            return _ref.validate_levels(levels)
        n = J.shape[1]
        out.append((J, b))
    return out


def _check_options(method: str, projector: str, backend: str | None) -> str | None:
    """The backend to use, or None when the reference must handle (and reject) the call."""
    if method not in _ref.METHODS:
        raise TaskprioError(f"method {method!r} unknown; methods are: {', '.join(_ref.METHODS)}")
    if projector not in _ref.PROJECTORS:
        raise TaskprioError(
            f"projector {projector!r} unknown; projectors are: {', '.join(_ref.PROJECTORS)}"
        )
    if method == "nakamura" and projector == "damped":
        return None  # the reference rejects this combination, with its own message
    backend = BACKEND if backend is None else backend
    if backend not in ("numba", "numpy"):
        raise TaskprioError(f"backend {backend!r} unknown; backends are: numba, numpy")
    if backend == "numba" and not HAVE_NUMBA:
        raise TaskprioError("backend 'numba' needs numba: pip install taskprio[fast]")
    return backend


def _plan(
    inverse: _ref.InverseSpec | Sequence[_ref.InverseSpec], sizes: tuple[int, ...]
) -> tuple[NDArray[np.int64], Array, list[slice]] | None:
    """Row offsets, kernel policy rows and level slices (cached), None for a user policy."""
    key = (inverse, sizes) if isinstance(inverse, str | _SpectralPolicy) else None
    plan = _PLANS.get(key) if key is not None else None
    if plan is not None:
        return plan
    policies = _ref._policies(inverse, len(sizes))
    rows: list[Array] = []
    for p in policies:
        row = _policy_row(p)
        if row is None:
            return None
        rows.append(row)
    offs = np.zeros(len(sizes) + 1, dtype=np.int64)
    offs[1:] = np.cumsum(sizes)
    plan = (offs, np.array(rows), [slice(offs[k], offs[k + 1]) for k in range(len(sizes))])
    if key is not None and len(_PLANS) < _MAX_PLANS:
        _PLANS[key] = plan
    return plan


def _run(
    J: Array,
    b: Array,
    offs: NDArray[np.int64],
    pols: Array,
    m_code: int,
    damped: bool,
    backend: str,
) -> tuple[int, Array, Array]:
    """The recursion on stacked, C-contiguous float64 levels: (status, x, diag)."""
    x = np.empty(J.shape[1])
    diag = np.empty((offs.shape[0] - 1, 3))
    if backend == "numpy":
        status = _numpy_recursion(J, b, offs, pols, m_code, damped, x, diag)
    else:
        status = _kernel_numba(J, b, offs, pols, m_code, damped, False, x, diag)
    return status, x, diag


def solve_stacked(
    J: Array,
    b: Array,
    sizes: tuple[int, ...],
    method: str,
    inverse: _ref.InverseSpec | Sequence[_ref.InverseSpec],
    projector: str,
    weight: ArrayLike | None = None,
) -> tuple[Array, tuple[LevelDiagnostics, ...]]:
    """(x, diagnostics) of the recursion on levels stacked in one float64 buffer.

    The unchecked entry of :func:`resolve_velocity_stacked` for an assembler that owns
    consistent buffers (the Stack): J (M, n), b (M,), sizes >= 1 summing to M. Cases the
    fast path does not take (a user policy, an ambiguous LowIsotropic call, options the
    reference rejects) go to the reference.
    """
    be = _check_options(method, projector, None)
    plan = None if be is None else _plan(inverse, sizes)
    if be is None or plan is None:
        offs = np.zeros(len(sizes) + 1, dtype=np.int64)
        offs[1:] = np.cumsum(sizes)
        levels = [(J[offs[k] : offs[k + 1]], b[offs[k] : offs[k + 1]]) for k in range(len(sizes))]
        return _ref._resolve(levels, method, inverse, projector, weight)
    return _solve_stacked(J, b, plan, method, inverse, projector, weight, be)


def recursion_stacked(
    A: Array,
    a: Array,
    sizes: tuple[int, ...],
    inverse: _ref.InverseSpec | Sequence[_ref.InverseSpec],
) -> tuple[Array, list[tuple[float, float, int]]] | None:
    """Nakamura's recursion with exact projectors on stacked finite levels (A, a).

    Returns (z, [(sigma_min, lambda, rank)] per level) equal to
    :func:`taskprio.hierarchy.velocity._recursion`, or None when the call must go to the
    reference (a user policy, an ambiguous LowIsotropic call, non-finite entries).
    """
    plan = _plan(inverse, sizes)
    if plan is None:
        return None
    if not A.flags.c_contiguous:
        A = np.ascontiguousarray(A)
    if not a.flags.c_contiguous:
        a = np.ascontiguousarray(a)
    status, z, diag = _run(A, a, plan[0], plan[1], 0, False, BACKEND)
    if status != 0:
        return None
    return z, [(float(d[0]), float(d[1]), int(d[2])) for d in diag.tolist()]


def _solve_stacked(
    J_all: Array,
    b_all: Array,
    plan: tuple[NDArray[np.int64], Array, list[slice]],
    method: str,
    inverse: _ref.InverseSpec | Sequence[_ref.InverseSpec],
    projector: str,
    weight: ArrayLike | None,
    backend: str,
) -> tuple[Array, tuple[LevelDiagnostics, ...]]:
    offs, pols, slices = plan
    if not J_all.flags.c_contiguous:
        J_all = np.ascontiguousarray(J_all)
    if not b_all.flags.c_contiguous:
        b_all = np.ascontiguousarray(b_all)
    n = J_all.shape[1]
    Jz = J_all
    chol: Array | None = None
    if weight is not None:
        chol = as_spd(weight, "weight", size=n)
        Jz = np.ascontiguousarray(np.linalg.solve(chol, J_all.T).T)
    m_code = 0 if method == "nakamura" else 1
    status, x, diag = _run(Jz, b_all, offs, pols, m_code, projector == "damped", backend)
    if status == 2:
        levels = [(J_all[sl], b_all[sl]) for sl in slices]
        return _ref._resolve(levels, method, inverse, projector, weight)
    if status != 0:
        _ref.validate_levels([(J_all[sl], b_all[sl]) for sl in slices])  # raises, naming it
        raise TaskprioError("levels contain NaN or infinite entries")  # pragma: no cover
    if chol is not None:
        x = np.asarray(np.linalg.solve(chol.T, x), dtype=float)
    res = J_all @ x - b_all
    d = diag.tolist()
    out = tuple(LevelDiagnostics(dk[0], dk[1], int(dk[2]), res[sl]) for dk, sl in zip(d, slices))
    return x, out


def _resolve_fast(
    levels: Sequence[tuple[ArrayLike, ArrayLike]],
    method: str,
    inverse: _ref.InverseSpec | Sequence[_ref.InverseSpec],
    projector: str,
    weight: ArrayLike | None,
    backend: str | None,
) -> tuple[Array, tuple[LevelDiagnostics, ...]] | None:
    """(x, diagnostics), or None when the case must go to the reference implementation."""
    be = _check_options(method, projector, backend)
    if be is None:
        return None
    mats = _as_levels(levels)
    plan = _plan(inverse, tuple(m[0].shape[0] for m in mats))
    if plan is None:
        return None
    if len(mats) == 1:
        J_all, b_all = mats[0]
    else:
        J_all = np.concatenate([m[0] for m in mats])
        b_all = np.concatenate([m[1] for m in mats])
    return _solve_stacked(J_all, b_all, plan, method, inverse, projector, weight, be)


def resolve_velocity_stacked(
    J: Array,
    b: Array,
    sizes: tuple[int, ...],
    *,
    method: _ref.Method = "nakamura",
    inverse: _ref.InverseSpec | Sequence[_ref.InverseSpec] = "pinv",
    projector: _ref.Projector = "exact",
    weight: ArrayLike | None = None,
    backend: str | None = None,
) -> VelocityResult:
    r""":func:`resolve_velocity_fast` on levels already stacked in one buffer.

    For an assembler that writes every level's rows into preallocated arrays (no per-tick
    concatenation): level k is ``J[o_k:o_k + sizes[k]]``, ``b[o_k:o_k + sizes[k]]`` with
    :math:`o_k = \sum_{i<k} 	ext{sizes}_i`. The diagnostics' residuals are views of one
    array.

    Args:
        J: float64 array (M, n), M = sum(sizes).
        b: float64 array (M,).
        sizes: rows per level (each >= 1), highest priority first.
        method, inverse, projector, weight, backend: as :func:`resolve_velocity_fast`.

    Raises:
        TaskprioError: as :func:`resolve_velocity_fast`, and when J, b and sizes disagree.
    """
    if not (
        isinstance(J, np.ndarray)
        and isinstance(b, np.ndarray)
        and J.dtype == np.float64
        and b.dtype == np.float64
        and J.ndim == 2
        and b.ndim == 1
        and J.shape[0] == b.shape[0] == sum(sizes)
        and J.shape[1] >= 1
        and len(sizes) > 0
        and min(sizes) >= 1
    ):
        raise TaskprioError(
            "resolve_velocity_stacked needs float64 J (M, n), b (M,) and sizes of >= 1 rows "
            f"summing to M; got J {getattr(J, 'shape', None)}, b {getattr(b, 'shape', None)}, "
            f"sizes {sizes}"
        )
    be = _check_options(method, projector, backend)
    plan = None if be is None else _plan(inverse, tuple(sizes))
    if be is None or plan is None:
        offs = np.concatenate([[0], np.cumsum(sizes)])
        levels = [(J[offs[k] : offs[k + 1]], b[offs[k] : offs[k + 1]]) for k in range(len(sizes))]
        return VelocityResult(*_ref._resolve(levels, method, inverse, projector, weight))
    return VelocityResult(*_solve_stacked(J, b, plan, method, inverse, projector, weight, be))


def _resolve(
    levels: Sequence[tuple[ArrayLike, ArrayLike]],
    method: str,
    inverse: _ref.InverseSpec | Sequence[_ref.InverseSpec],
    projector: str,
    weight: ArrayLike | None,
    backend: str | None,
) -> tuple[Array, tuple[LevelDiagnostics, ...]]:
    got = _resolve_fast(levels, method, inverse, projector, weight, backend)
    if got is None:
        return _ref._resolve(levels, method, inverse, projector, weight)
    return got


def resolve_velocity_fast(
    levels: Sequence[tuple[ArrayLike, ArrayLike]],
    *,
    method: _ref.Method = "nakamura",
    inverse: _ref.InverseSpec | Sequence[_ref.InverseSpec] = "pinv",
    projector: _ref.Projector = "exact",
    weight: ArrayLike | None = None,
    backend: str | None = None,
) -> VelocityResult:
    r"""Same as :func:`taskprio.hierarchy.resolve_velocity`, on the fast path.

    .. math:: x_k = x_{k-1} + (J_k N_{k-1})^\# (b_k - J_k x_{k-1}) \quad \text{(nakamura)},
              \qquad x = \sum_k N_{k-1} J_k^\# b_k \quad \text{(chiaverini)}

    Args:
        levels: sequence of ``(J_k, xdot_k)``, J_k of shape (m_k, n), highest priority first.
        method: ``"nakamura"`` or ``"chiaverini"``.
        inverse: ``"pinv"`` or a policy of :mod:`taskprio.inverses`, or one per level.
        projector: ``"exact"`` or ``"damped"``.
        weight: optional SPD metric (n, n).
        backend: ``"numba"`` (default when installed) or ``"numpy"`` (no compiled code).

    Returns:
        :class:`VelocityResult`, equal to the reference to :data:`EQUALITY_RTOL`.

    Raises:
        TaskprioError: as the reference (empty stack, shapes, non-finite entries, unknown
            names); ``backend="numba"`` without numba.
    """
    x, diags = _resolve(levels, method, inverse, projector, weight, backend)
    return VelocityResult(x, diags)


def resolve_acceleration_fast(
    levels: Sequence[tuple[ArrayLike, ArrayLike]],
    *,
    method: _ref.Method = "nakamura",
    inverse: _ref.InverseSpec | Sequence[_ref.InverseSpec] = "pinv",
    projector: _ref.Projector = "exact",
    weight: ArrayLike | None = None,
    backend: str | None = None,
) -> AccelerationResult:
    r"""Same as :func:`taskprio.hierarchy.resolve_acceleration`, on the fast path.

    Levels :math:`(J_k, a_k)` with :math:`a_k = \ddot x^*_k - \dot J_k \dot q`; ``weight=M``
    gives the dynamically consistent hierarchy. Arguments as :func:`resolve_velocity_fast`.
    """
    x, diags = _resolve(levels, method, inverse, projector, weight, backend)
    return AccelerationResult(x, diags)


def warm_up() -> None:
    """Compile (or load from the numba cache) every kernel specialisation used by a tick.

    Call it before the first control tick of a real-time loop; a no-op without numba.
    """
    global _WARM
    if not HAVE_NUMBA or _WARM:
        return
    _WARM = True
    rng = np.random.default_rng(0)
    n = 9
    levels = [
        (rng.normal(size=(6, n)), rng.normal(size=6)),
        (rng.normal(size=(3, n)), rng.normal(size=3)),
        (np.eye(n), rng.normal(size=n)),
    ]
    for method, projector in (
        ("nakamura", "exact"),
        ("chiaverini", "exact"),
        ("chiaverini", "damped"),
    ):
        resolve_velocity_fast(levels, method=method, projector=projector)
