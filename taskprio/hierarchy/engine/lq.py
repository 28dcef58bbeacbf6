r"""The engine's certified LQ paths: levels solved without a singular value decomposition.

The recursion of :mod:`taskprio.hierarchy.engine.kernel` takes these paths level by level
where a level's conditioning and inverse policy allow it; everywhere else it decomposes the
level by its SVD. The level order, thresholds, diagnostics and projector updates stay the
engine's rules (:mod:`taskprio.hierarchy.reference`); the paths give the SVD's numbers to
round-off, for the reasons below.

**LQ path** (a level of :math:`m \le n` rows, Nakamura's method, exact projector). With
:math:`J_p = J_k N_{k-1}`, Gram-Schmidt applied twice to its rows (:func:`lq_rows`; "twice is
enough": orthonormal to round-off while :math:`\epsilon\kappa \ll 1`) gives
:math:`J_p = L\,Q_h`, L lower triangular (m x m), :math:`Q_h` orthonormal rows spanning the
row space of :math:`J_p`. When every singular value is kept (full rank, all above the trust
threshold, the policy the exact inverse):

.. math:: J_p^+ y = Q_h^T L^{-1} y, \qquad N_k = N_{k-1} - Q_h^T Q_h

(any orthonormal basis of the row space gives the same projector; the SVD path stores the
right singular vectors). Both are backward stable, as the SVD route is. The smallest singular
value :math:`\sigma_m = \sigma_{min}(L)`, needed for the thresholds, the diagnostics, the
damping law and the projector round-off, is computed by inverse iteration on
:math:`G = L L^T = J_p J_p^T` (:func:`sigma_min_certified`: two triangular products with
:math:`L^{-1}` per step) and refined as
:math:`\sigma = \|L^T u\|` for the converged unit vector u, never as the square root of an
eigenvalue of G (that would square the condition number). The level
takes this path only if (:func:`lq_applies`)

1. the iteration converged (its relative change at round-off within :data:`MAX_ITERATIONS`
   steps), and the Cholesky factorisation of :math:`G - \sigma^2 (1 - \text{CERTIFICATE}) I`
   succeeds, which proves that no singular value lies below :math:`\sigma\sqrt{1 -
   \text{CERTIFICATE}}`, so u belongs to the smallest one (G is formed with an error below
   :math:`n\epsilon\|J_p\|_F^2`, a tenth of the certificate's margin by 2.);
2. :math:`\kappa_F = \|J_p\|_F / \sigma \le` :data:`KAPPA_MAX`: the LQ route and the Jacobi SVD
   then both give :math:`\sigma_{min}` and :math:`J_p^+ y` to :math:`n\epsilon\kappa_F \le
   2\cdot 10^{-13}` relative, and the vector error of u enters :math:`\sigma` squared
   (:math:`\delta^2\kappa^2`, below :math:`10^{-20}`), so the diagnostics and the solution agree
   with the SVD path's to 1e-12;
3. :math:`\sigma` exceeds, by the relative margin :data:`DECISION_MARGIN`, every threshold a
   decision of the engine compares it with (the trust threshold, ``rcond`` times
   :math:`\|J_p\|_F \ge \sigma_{max}`, and the singular region :math:`\epsilon` of variable
   damping), so that each decision is the SVD path's although the two values of
   :math:`\sigma` differ in the last digits.

**Basis path** (the last level, more rows than the freedom left: :math:`m > n - r`, where r
directions :math:`Q` (r x n, orthonormal rows) were removed by the higher levels). Then
:math:`J_k N_{k-1}` has rank at most :math:`p = n - r < m` and no LQ of its rows; but with Z
(n x p) an orthonormal basis of :math:`\mathrm{range}(N_{k-1})`,

.. math:: J_k N_{k-1} = (J_k Z) Z^T, \qquad (J_k N_{k-1})^+ = Z\,(J_k Z)^+,

and the singular values of :math:`J_k N_{k-1}` are those of the tall m x p matrix
:math:`J_k Z` and r zeros. Z is the last p columns of the Householder completion
:math:`H = H_1 \cdots H_r` of :math:`Q^T = H [R; 0]` (:func:`householder_rows`; Golub and Van
Loan, Algorithm 5.2.1); the rows of :math:`J_k H` are the rows of :math:`J_k` reflected r
times (:func:`reflect_rows`), an :math:`O(m n r)` product. The LQ path's factorisation of the
p x m matrix :math:`W = (J_k Z)^T = L Q_h` (rows of W orthonormalised, so :math:`J_k Z =
Q_h^T L^T`) and its certified :math:`\sigma_{min}(L)` then give, under the same three
conditions, the level's update

.. math:: x \mathrel{+}= Z\, L^{-T} Q_h (b_k - J_k x),

with rank p and the smallest kept singular value :math:`\sigma_{min}(L)`. The r zeros are
below the floor of the SVD path, which counts rank p as well. This replaces an SVD of the
m x n level (LAPACK beyond the Jacobi size: a 32-row posture on 32 joints in the torque tick)
by a QR of m x p and r reflections.

**Below an LQ level** the projector is the SVD path's up to round-off in another basis,
:math:`\delta N` of order :math:`n\epsilon\kappa_F`, which a lower level k amplifies as
:math:`J_k\,\delta N` by :math:`\|J_k\|_F / \sigma` for each direction it inverts (its own
norm: the error enters through the unprojected rows). The engine's loop therefore solves the
levels from the first LQ one on again by their SVDs when a level below it would invert a
direction with :math:`\|J_k\|_F / \sigma >` :data:`KAPPA_MAX` (a kept singular value of the
projection small against the level's scale: a near-singular configuration of that level).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from taskprio.hierarchy.engine.policies import PINV, VARIABLE
from taskprio.inverses import DEFAULT_RCOND
from taskprio.jit import njit

Array = NDArray[np.float64]

#: Largest ||J_p||_F / sigma_min of a level on the LQ path (reason: module docstring, 2.).
KAPPA_MAX = 100.0
#: Relative margin of the certificate of the smallest singular value (module docstring, 1.).
CERTIFICATE = 1e-8
#: Relative margin by which sigma_min must clear every threshold it is compared with.
DECISION_MARGIN = 1e-9
#: Inverse iterations before a level is left to the SVD path (a small gap between the two
#: smallest singular values converges slowly).
MAX_ITERATIONS = 60
EPS = float(np.finfo(float).eps)


def lq_rows(A: Array, m: int, L: Array, Qh: Array) -> bool:
    """A[:m] = L Qh by Gram-Schmidt applied twice: L (m x m) lower, Qh[:m] orthonormal rows.

    Returns False when a row has no component at all left off the previous rows (a zero
    row); a nearly dependent row gives a diagonal entry at round-off level instead, which the
    conditioning test (:func:`lq_applies`) rejects.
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
        inv = 1.0 / d
        for t in range(n):
            Qh[i, t] *= inv
    return True


def cholesky_shifted(L: Array, m: int, mu: float, C: Array) -> bool:
    """C = chol(L L^T - mu I) (lower, in C[:m, :m]); False when it is not positive definite.

    Its success proves that no singular value of L lies below sqrt(mu) (up to the rounding of
    L L^T, module docstring, 1.).
    """
    for i in range(m):
        for j in range(i + 1):
            acc = 0.0
            for t in range(j + 1):
                acc += L[i, t] * L[j, t]
            C[i, j] = acc - (mu if i == j else 0.0)
    for j in range(m):
        d = C[j, j]
        for t in range(j):
            d -= C[j, t] * C[j, t]
        if not d > 0.0:
            return False
        d = math.sqrt(d)
        C[j, j] = d
        inv = 1.0 / d
        for i in range(j + 1, m):
            acc = C[i, j]
            for t in range(j):
                acc -= C[i, t] * C[j, t]
            C[i, j] = acc * inv
    return True


def sigma_min_certified(L: Array, m: int, u: Array, w: Array, G: Array) -> float:
    """sigma_min(L) by inverse iteration on L L^T, refined and certified; -1.0 if not.

    See the module docstring (1.); u, w (m) and G (m x m) are scratch. u is left as the
    converged direction. The iteration has converged when the Rayleigh quotients
    rho = u^T (L L^T)^{-1} u of two consecutive steps agree to round-off. (The cap
    :data:`MAX_ITERATIONS` keeps that test sound: a relative gap g between the two smallest
    values of L L^T lets it pass with an error of about m eps / g in sigma, but only after the
    steps reduced the other direction to (1 - g)^{2 k}, which 60 steps reach for g >= 0.3
    only, where m eps / g < 1e-14; the certificate bounds the rest.)
    """
    # X = L^{-1} (lower triangular) in G: the iteration u <- X^T X u then costs two
    # triangular products, whose rows are independent sums (no chain of divisions as in
    # two triangular solves; X is accurate for the kappa <= KAPPA_MAX accepted, and sigma
    # itself is refined from L below).
    for j in range(m):
        for i in range(m):
            G[i, j] = 0.0
        G[j, j] = 1.0 / L[j, j]
        for i in range(j + 1, m):
            acc = 0.0
            for t in range(j, i):
                acc += L[i, t] * G[t, j]
            G[i, j] = -acc / L[i, i]
    # Start on the coordinate with the largest diagonal entry of (L L^T)^{-1} = X^T X (the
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
    converged = False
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
            converged = True
            break
        prev = rho
    if not converged:
        return -1.0
    acc = 0.0
    for j in range(m):  # sigma = ||L^T u||, from L itself
        v = 0.0
        for i in range(j, m):
            v += L[i, j] * u[i]
        acc += v * v
    sigma = math.sqrt(acc)
    # Certificate: L L^T - sigma^2 (1 - CERTIFICATE) I positive definite.
    if not cholesky_shifted(L, m, sigma * sigma * (1.0 - CERTIFICATE), G):
        return -1.0
    return sigma


def lq_applies(sigma: float, fro: float, tol: float, pol: Array) -> bool:
    """Whether a level whose certified sigma_min is ``sigma`` takes the LQ path (docstring).

    ``fro`` is the Frobenius norm of the projected level, ``tol`` its trust threshold, ``pol``
    its policy row (:func:`taskprio.hierarchy.engine.policies.policy_row`); ``sigma`` -1.0
    (not certified) never applies.
    """
    clear = sigma * (1.0 - DECISION_MARGIN)
    if not sigma > 0.0 or fro > KAPPA_MAX * sigma or not clear > tol:
        return False
    code = int(pol[0])
    if code == PINV:
        return clear > pol[1] * fro
    # Variable damping outside its singular region is the exact inverse (DEFAULT_RCOND).
    return code == VARIABLE and clear > pol[1] and clear > DEFAULT_RCOND * fro


def lq_sigma(
    A: Array, m: int, fro: float, L: Array, Qh: Array, u: Array, w: Array, G: Array
) -> float:
    """A[:m] = L Qh (:func:`lq_rows`) and the certified sigma_min(L), or -1.0.

    -1.0 as well, without the iteration, when the smallest diagonal entry of L (an upper
    bound of sigma_min) already fails the bound KAPPA_MAX on ||A||_F / sigma = ``fro`` /
    sigma (a lost or nearly lost direction).
    """
    if not lq_rows(A, m, L, Qh):
        return -1.0
    dmin = L[0, 0]
    for i in range(1, m):
        dmin = min(dmin, L[i, i])
    if fro > KAPPA_MAX * dmin:
        return -1.0
    return sigma_min_certified(L, m, u, w, G)


def householder_rows(Q: Array, r: int, V: Array, beta: Array) -> None:
    r"""Householder vectors of :math:`Q^T = H_1 \cdots H_r [R; 0]` (Q: r orthonormal rows).

    Writes :math:`v_j` into V[j] (zero before entry j) and :math:`\beta_j = 2 / v_j^T v_j`,
    :math:`H_j = I - \beta_j v_j v_j^T`; the last n - r columns of :math:`H = H_1 \cdots H_r`
    are an orthonormal basis of the complement of the rows of Q. V[:r] first holds the rows
    of Q, reflected in place (column j of :math:`Q^T` is row j of V).
    """
    n = Q.shape[1]
    for j in range(r):
        for t in range(n):
            V[j, t] = Q[j, t]
    for j in range(r):
        acc = 0.0
        for t in range(j, n):
            acc += V[j, t] * V[j, t]
        nrm = math.sqrt(acc)
        alpha = -nrm if V[j, j] >= 0.0 else nrm  # no cancellation in v_j[j] = x_j - alpha
        for t in range(j):
            V[j, t] = 0.0
        V[j, j] -= alpha
        # v_j^T v_j = ||x||^2 - x_j^2 + (x_j - alpha)^2 = 2 (||x||^2 - alpha x_j), x_j = Q[j, j]
        # reflected: the two terms have the same sign (no cancellation).
        vv = 2.0 * (acc - alpha * (V[j, j] + alpha))
        beta[j] = 2.0 / vv if vv > 0.0 else 0.0
        # Reflect the remaining columns of Q^T (rows of V) by H_j alone.
        for i in range(j + 1, r):
            reflect(V[j:], beta[j:], 1, V[i], False)


def reflect(V: Array, beta: Array, r: int, e: Array, backwards: bool) -> None:
    """Reflect e in place by H_1, ..., H_r in turn (H_r, ..., H_1 when ``backwards``).

    A row a becomes a H_1 ... H_r (in turn from H_1), a column vector H_1 ... H_r e
    (``backwards``: H_r first); the loops run over all entries (v_j is zero before j): a loop
    from j does not vectorize, and costs 5x more.
    """
    n = e.shape[0]
    for q in range(r):
        j = r - 1 - q if backwards else q
        acc = 0.0
        for t in range(n):
            acc += V[j, t] * e[t]
        g = beta[j] * acc
        for t in range(n):
            e[t] -= g * V[j, t]


def reflect_rows(A: Array, m: int, V: Array, beta: Array, r: int, C: Array) -> None:
    """C[:m] = A[:m] H_1 ... H_r (the reflections of :func:`householder_rows`)."""
    n = A.shape[1]
    for i in range(m):
        for t in range(n):
            C[i, t] = A[i, t]
        reflect(V, beta, r, C[i], False)


def reflect_back(V: Array, beta: Array, r: int, e: Array) -> None:
    """Reflect e in place: e <- H_1 ... H_r e (H_r applied first)."""
    reflect(V, beta, r, e, True)


def back_transpose(L: Array, m: int, y: Array, out: Array) -> None:
    """out[:m] = L^{-T} y (L lower triangular with a positive diagonal; back substitution)."""
    for i in range(m - 1, -1, -1):
        acc = y[i]
        for j in range(i + 1, m):
            acc -= L[j, i] * out[j]
        out[i] = acc / L[i, i]


def forward(L: Array, m: int, y: Array, out: Array) -> None:
    """out[:m] = L^{-1} y (L lower triangular with a positive diagonal)."""
    for i in range(m):
        acc = y[i]
        for j in range(i):
            acc -= L[i, j] * out[j]
        out[i] = acc / L[i, i]


# fastmath (reassociation, FMA) only in the dot-product loops: it changes sums at round-off.
lq_rows = njit(lq_rows, fastmath=True)
cholesky_shifted = njit(cholesky_shifted)
sigma_min_certified = njit(sigma_min_certified)
lq_applies = njit(lq_applies)
lq_sigma = njit(lq_sigma)
reflect = njit(reflect, fastmath=True)
householder_rows = njit(householder_rows, fastmath=True)
reflect_rows = njit(reflect_rows, fastmath=True)
reflect_back = njit(reflect_back, fastmath=True)
back_transpose = njit(back_transpose)
forward = njit(forward)
