r"""Strict priorities on linear inequalities: the hierarchical QP (HQP).

A level k is a set of bounds :math:`l_k \le J_k x \le u_k`, :math:`J_k \in \mathbb{R}^{m_k
\times n}` (rows with :math:`l_{k,i} = u_{k,i}` are equalities, infinite bounds are allowed),
highest priority first. The semantics are the lexicographic ones of Escande, Mansard and Wieber
(2014, Eq. 9-10): with :math:`S_0 = \mathbb{R}^n`, level k solves

.. math:: w_k^* = \arg\min_{x \in S_{k-1},\, w} \|w\|^2
          \quad \text{s.t.} \quad l_k \le J_k x - w \le u_k,

and keeps :math:`S_k = \{x \in S_{k-1} : l_k + w_k^* \le J_k x \le u_k + w_k^*\}`: a lower
level may never trade a higher level's optimal slack for its own. :math:`w_k^*` is unique (the
least-norm point of a convex set); x is not, and the answer is the least-norm one,
:math:`x = \arg\min_{x \in S_L} x^T W x` (W = I without a weight).

**Fast path: a certified active set.** :func:`resolve_hqp` first guesses the active rows
(the previous call's, kept in an :class:`HQPWarmStart`), solves the equality hierarchy they
make with the engine's recursion and certifies the answer level by level by the KKT
conditions, changing the guess until it certifies (:mod:`taskprio.hierarchy.hqp_active`);
a warm control tick costs one recursion. What it cannot certify goes to the cascade below,
which :func:`resolve_hqp_cascade` runs alone (the reference of the tests).

**Fallback: a cascade of small QPs on a shrinking null space** (the structure of Kanoun et
al. 2011 and Escande et al. 2014, each level's QP solved by daqp). Every feasible set is kept as
:math:`x = x_0 + Z z` with Z an orthonormal basis of the null space of the *pinned* rows (the
equality rows of the levels above and the rows they violate by more than :data:`PIN_TOL`; a
row with :math:`w^*_{k,i} \neq 0` takes the value :math:`J_{k,i} x = u_{k,i} + w^*_{k,i}` (or
the lower one) at every point of :math:`S_k`, else a smaller slack would exist), plus the
*hard* rows (the other rows with a finite bound, widened by their slack; parallel rows merged),
which stay inequalities. Level k solves,
in :math:`(z, w_I)` with E its equality rows and I its inequality rows,

.. math:: \min \|J_E (x_0 + Z z) - b_E\|^2 + \|w_I\|^2 + \rho \|z\|^2
          \quad\text{s.t.}\quad l_I \le J_I (x_0 + Z z) - w_I \le u_I,\;
          l_H \le J_H (x_0 + Z z) \le u_H,

(:math:`\rho` = ``regularization``), by plain least squares (an SVD) when there is no
inequality row to respect, by daqp otherwise (its proximal mode handles the semidefinite
Hessian of a level without full rank; the result is then polished on its active set, see
:func:`_polish`; proxsuite takes over a QP daqp cannot finish). A last strictly convex QP,
:math:`\min \|x_0 + Z z\|^2` under the hard rows, picks the least-norm point. With a weight
:math:`W = L L^T` the cascade runs in :math:`y = L^T x` on :math:`J_k L^{-T}`. A stack of
equalities only never needs a QP: it goes to :func:`taskprio.hierarchy.resolve_velocity`
(``method="nakamura"``, exact projector; with :math:`\rho > 0` the damped inverse
``Damped(damping=sqrt(rho))``), which is the same lexicographic answer.

Tolerances: a row's slack counts as zero below :data:`SLACK_TOL` times the row's scale
:math:`\|J_{k,i}\|\|y\| + |\text{bound}| + 1`; a direction of a pinned block
:math:`J_P Z` is fixed when its singular value exceeds :data:`PINNED_DIRECTION_TOL` times the
block's Frobenius norm, as in the recursion; a least-squares step inverts only singular values
above :data:`INVERTED_DIRECTION_TOL`. The measured solver choice and the checks against an
independent quadprog cascade are in ``docs/hqp.md``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import daqp
import numpy as np
import proxsuite
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_matrix, as_spd
from taskprio.errors import TaskprioError
from taskprio.hierarchy.hqp_active import (
    BAD_INPUT,
    EQUALITY,
    INACTIVE,
    LOWER,
    SLACK_TOL,
    UPPER,
    ActiveSetWorkspace,
)
from taskprio.hierarchy.velocity import resolve_velocity
from taskprio.inverses import Damped

Array = NDArray[np.float64]
IndexArray = NDArray[np.intp]

#: Hierarchies the active-set fast path may solve per call before the problem goes to the
#: cascade: this many plus two per inequality row (each may join and leave once; a warm tick
#: needs one or two).
FAST_BASE_ITERATIONS = 8

#: Factor on that cap for a last attempt of the fast path when the cascade fails (daqp and
#: proxsuite both give up on some degenerate level QPs that an active set still certifies).
FAST_LAST_ATTEMPT = 10

#: Relative violation above which an inequality row is pinned (eliminated from the free
#: space) rather than kept as an inequality widened by its slack: far above the QP's
#: accuracy on ill-conditioned levels (~1e-8 relative), so round-off never turns a half-space
#: into a hyperplane and robs the lower levels of the interior.
PIN_TOL = 1e-6

#: daqp's primal feasibility tolerance. Its default (1e-6) would let a hard row be violated
#: by a visible amount; the active-set solution is exact up to round-off, so ask for that.
DAQP_PRIMAL_TOL = 1e-12

#: daqp's dual tolerance: a multiplier smaller than this counts as zero when deciding to drop
#: a constraint from the active set.
DAQP_DUAL_TOL = 1e-12

#: daqp's proximal setting: negative asks it to add a proximal term only when the Hessian is
#: singular (a level with fewer independent equality rows than free directions), and to
#: iterate that term away, so the optimum is the one of the unregularized level.
DAQP_AUTO_PROXIMAL = -1.0

#: Relative increase of a level's objective the active-set polish may cause and still be
#: taken: round-off of the objective itself (the polish is exact on the right active set and
#: only refuses a wrong one, whose objective is visibly larger).
POLISH_NO_WORSE = 1e-12

#: Largest move (relative to the step) the polish may make: it corrects the inexactness of
#: daqp's proximal iterations, a move of that order; a larger one means the active set read
#: off the QP solution was not the optimal one, and the QP solution is kept.
POLISH_MAX_MOVE = 1e-5

#: daqp's proximal weight when its automatic choice fails (it can cycle to the iteration
#: limit on a singular Hessian with a nearly active row): a fixed proximal term, iterated
#: away by the outer loop, which then converges in a few steps.
DAQP_FORCED_PROXIMAL = 1e-6

#: Last daqp attempt on a QP both proximal modes failed on: a definite Hessian, H + t I with t
#: this fraction of H's largest diagonal entry (no proximal loop). It moves the level's slack
#: by about that fraction of the row scale, below the tests' 1e-5; the polish then removes
#: most of it when the active set is right.
DAQP_LAST_TIKHONOV = 1e-8

#: Tolerance of daqp's outer proximal iterations (its default, 1e-6, would leave the equality
#: rows of a level with a singular Hessian off their optimum by about that much).
DAQP_PROXIMAL_TOL = 1e-10

#: daqp's iteration cap per level QP (active-set changes); far above the few dozen that a
#: robot's level needs, so reaching it means a degenerate problem, reported as an error.
DAQP_ITER_LIMIT = 10_000

#: proxsuite's absolute accuracy when it takes over a level QP that daqp's active set could
#: not finish (degenerate, linearly dependent active rows): its augmented Lagrangian does not
#: mind dependent rows, and at this accuracy the slack is exact to the test's 1e-9.
PROXSUITE_EPS_ABS = 1e-11

#: proxsuite's iteration cap in that role (a few dozen suffice when it converges at all).
PROXSUITE_MAX_ITER = 5_000

#: Widening of the kept inequality rows, relative to the row's scale: the solution of one
#: level meets them to daqp's primal tolerance only, and the next level starts there.
HARD_MARGIN = 1e-12

#: Two rows whose unit directions have a dot product above this are the same constraint
#: (position and velocity limits of one joint, a row repeated by two tasks): their bounds
#: are intersected into one row, since daqp's active set cannot hold parallel rows.
PARALLEL_ROWS = 1.0 - 1e-12

#: daqp exit flags meaning "optimal" (1) and "optimal, with a soft constraint relaxed" (2).
_DAQP_OK = (1, 2)

#: Relative size (to a block's Frobenius norm) below which a singular value of the pinned
#: rows restricted to the free space, :math:`J_P Z`, counts as zero: the same floor as the
#: recursion's ``LOST_DIRECTION_TOL`` (well above the projection's ~1e-16 round-off, far below
#: any physical direction), so that equality stacks lose the same directions in both.
PINNED_DIRECTION_TOL = 1e-10

#: Relative size (to the level's Frobenius norm) a singular value of a level's rows on the
#: free space, :math:`J_k Z`, must exceed to be inverted by the least-squares steps. Z is
#: orthogonal to the pinned rows only to ~1e-10 relative, so a level repeating pinned rows
#: shows spurious singular values of that size; inverting one would move the pinned rows by
#: the level's request times 1e10. Two orders above that round-off.
INVERTED_DIRECTION_TOL = 1e-8

#: daqp's constraint type code of an inequality row.
_INEQUALITY = 0


@dataclass(frozen=True, init=False)
class Level:
    r"""One priority level :math:`l \le J x \le u`.

    ``Level(J, b)`` is the equality :math:`J x = b`; ``Level(J, lower, upper)`` the bounds
    (``-inf``/``inf`` entries for one-sided rows). Inputs are checked by :func:`resolve_hqp`,
    which names the level and the row of any bad entry.

    Attributes:
        J: the level's matrix, shape (m, n).
        lower: lower bounds, shape (m,).
        upper: upper bounds, shape (m,).
    """

    J: ArrayLike
    lower: ArrayLike
    upper: ArrayLike

    def __init__(self, J: ArrayLike, lower: ArrayLike, upper: ArrayLike | None = None) -> None:
        object.__setattr__(self, "J", J)
        object.__setattr__(self, "lower", lower)
        object.__setattr__(self, "upper", lower if upper is None else upper)


@dataclass(frozen=True)
class HQPLevel:
    r"""What one level got.

    Attributes:
        slack: violation of each row, :math:`J x - \mathrm{clip}(J x, l, u)`, shape (m,):
            positive above the upper bound, negative below the lower one, exactly zero where
            the row is satisfied (to :data:`SLACK_TOL`); for an equality row :math:`J x - b`.
        active: indices of the rows at or beyond a bound (equality rows always), ascending.
    """

    slack: Array
    active: IndexArray

    @property
    def slack_norm(self) -> float:
        """Euclidean norm of :attr:`slack`."""
        return float(np.linalg.norm(self.slack))


@dataclass(frozen=True)
class HQPResult:
    """Solution of a hierarchical QP.

    Attributes:
        x: the least-norm (least W-norm) lexicographic optimum, shape (n,).
        levels: per level, its slack and active rows.
        backend: the path that solved it: ``"active-set"`` (the certified fast path of
            :mod:`taskprio.hierarchy.hqp_active`), ``"recursion"`` (equalities only, through
            :func:`taskprio.hierarchy.resolve_velocity`), ``"least-squares"`` (bounds none of
            which could bind: SVD least squares per level), ``"daqp"`` (a cascade of daqp
            QPs) or ``"daqp+proxsuite"`` (proxsuite took over a QP daqp's active set could not
            finish, see :data:`PROXSUITE_EPS_ABS`).
    """

    x: Array
    levels: tuple[HQPLevel, ...]
    backend: str


class _ActiveSetResult(HQPResult):
    """An :class:`HQPResult` of the fast path whose levels are built on first read.

    It holds fresh copies of the fast path's answer (x, every row's slack, the active rows
    per level); ``levels`` are views of them.
    """

    def __init__(self, x: Array, slack: Array, active: IndexArray, ws: ActiveSetWorkspace) -> None:
        d = self.__dict__
        d["x"] = x
        d["backend"] = "active-set"
        d["_parts"] = (slack, active, ws.offs.tolist(), ws.counts.tolist())

    @property
    def levels(self) -> tuple[HQPLevel, ...]:
        """Per level, its slack and active rows (built on first read)."""
        got: tuple[HQPLevel, ...] | None = self.__dict__.get("_levels")
        if got is None:
            slack, active, offs, counts = self.__dict__["_parts"]
            got = tuple(
                HQPLevel(slack[a:b], active[a : a + c])
                for a, b, c in zip(offs[:-1], offs[1:], counts)
            )
            self.__dict__["_levels"] = got
        return got


@dataclass
class HQPWarmStart:
    """Active sets and buffers of the previous solve, reused when the next has the same structure.

    Pass the same object to successive :func:`resolve_hqp` calls of a control loop. The
    active-set fast path (:mod:`taskprio.hierarchy.hqp_active`) keeps its buffers and the
    certified active set of the last call in ``active`` (for the same level sizes and columns),
    so an unchanged active set costs one engine recursion and its certificate; a level QP of
    the cascade whose size matches the previous call's starts daqp from that call's
    multipliers (``duals``).
    """

    duals: dict[int, Array] = field(default_factory=dict)
    active: ActiveSetWorkspace | None = None

    def rows(self, sizes: Sequence[int], n: int) -> tuple[Array, Array, Array]:
        """Stacked buffers (J (M, n), lower (M,), upper (M,)) for levels of ``sizes`` rows.

        Fill them in place and pass them to :func:`resolve_hqp_stacked` with this warm start:
        nothing is copied. They stay the same arrays while the structure does not change.
        """
        ws = _workspace_for(tuple(int(m) for m in sizes), int(n), self)
        return ws.A, ws.lo, ws.hi


def _check_rows_finite(J: ArrayLike, k: int) -> None:
    """Name the first row of a 2-D real J with a NaN or infinite entry.

    Other defects are left to the shape checks.
    """
    try:
        a = np.asarray(J, dtype=np.float64)
    except (TypeError, ValueError):
        return
    if a.ndim == 2:
        bad = np.flatnonzero(~np.all(np.isfinite(a), axis=1))
        if bad.size:
            raise TaskprioError(f"levels[{k}] J row {bad[0]} contains NaN or infinite entries")


def _validate(levels: Sequence[Level]) -> list[tuple[Array, Array, Array]]:
    """Arrays of each level, or a TaskprioError naming the level and row."""
    if isinstance(levels, np.ndarray) or len(levels) == 0:
        raise TaskprioError("levels must be a non-empty sequence of Level(J, lower, upper)")
    out: list[tuple[Array, Array, Array]] = []
    n: int | None = None
    for k, level in enumerate(levels):
        if not isinstance(level, Level):
            raise TaskprioError(f"levels[{k}] must be a Level(J, lower, upper)")
        _check_rows_finite(level.J, k)
        J = as_matrix(level.J, f"levels[{k}] J", cols=n)
        m, n = J.shape
        if n == 0 or m == 0:
            raise TaskprioError(f"levels[{k}] J has shape {J.shape}: it needs rows and columns")
        bounds = []
        for what, raw in (("lower", level.lower), ("upper", level.upper)):
            try:
                v = np.asarray(raw, dtype=np.float64).reshape(-1)
            except (TypeError, ValueError) as e:
                raise TaskprioError(f"levels[{k}] {what} must be a real vector: {e}") from e
            if v.shape != (m,):
                raise TaskprioError(f"levels[{k}] {what} has {v.size} entries, J has {m} rows")
            nan = np.flatnonzero(np.isnan(v))
            if nan.size:
                raise TaskprioError(f"levels[{k}] {what}[{nan[0]}] is NaN")
            bounds.append(v)
        lo, hi = bounds
        for bad, text in (
            (lo > hi, "lower > upper"),
            (lo == np.inf, "lower is +inf"),
            (hi == -np.inf, "upper is -inf"),
        ):
            rows = np.flatnonzero(bad)
            if rows.size:
                i = rows[0]
                raise TaskprioError(
                    f"levels[{k}] row {i}: {text} (lower = {lo[i]}, upper = {hi[i]})"
                )
        out.append((J, lo, hi))
    return out


def _slack(values: Array, lo: Array, hi: Array) -> Array:
    """Violation of each bound: positive above ``hi``, negative below ``lo``, else zero."""
    return values - np.clip(values, lo, hi)


def _row_scale(A: Array, y: Array, lo: Array, hi: Array) -> Array:
    r"""Per-row scale :math:`\|A_i\| \|y\| + |\text{finite bound}| + 1` for the slack test."""
    bound = np.maximum(np.where(np.isfinite(lo), np.abs(lo), 0.0), 0.0)
    bound = np.maximum(bound, np.where(np.isfinite(hi), np.abs(hi), 0.0))
    return np.linalg.norm(A, axis=1) * float(np.linalg.norm(y)) + bound + 1.0


def _least_squares(A: Array, r: Array, rho: float, floor: float) -> Array:
    r"""Least-norm minimiser of :math:`\|A z - r\|^2 + \rho\|z\|^2`.

    Singular values at or below ``floor`` count as zero (directions the level does not have).
    """
    u, s, vt = np.linalg.svd(A, full_matrices=False)
    keep = s > floor
    s, u, vt = s[keep], u[:, keep], vt[keep]
    return np.asarray(vt.T @ ((s / (s * s + rho)) * (u.T @ r)), dtype=np.float64)


def _daqp(
    H: Array,
    f: Array,
    C: Array,
    lo: Array,
    hi: Array,
    sense: NDArray[np.int32],
    key: int,
    warm: HQPWarmStart | None,
    what: str,
) -> tuple[Array, bool]:
    """One daqp solve (warm-started when ``warm`` holds a dual vector of the right size).

    Returns whether daqp solved it (else proxsuite did).
    """
    kwargs: dict[str, object] = {}
    if warm is not None:
        lam = warm.duals.get(key)
        if lam is not None and lam.shape == (C.shape[0],):
            # A multiplier may only claim a finite bound (positive: upper, negative: lower).
            kwargs["dual_start"] = np.where(
                ((lam > 0.0) & np.isfinite(hi)) | ((lam < 0.0) & np.isfinite(lo)), lam, 0.0
            )
    tikhonov = DAQP_LAST_TIKHONOV * max(float(np.max(np.abs(np.diag(H)))), 1.0)
    attempts = (
        (H, DAQP_AUTO_PROXIMAL),
        (H, DAQP_FORCED_PROXIMAL),
        (H + tikhonov * np.eye(H.shape[0]), 0.0),
    )
    for hessian, eps_prox in attempts:
        x, _, flag, info = daqp.solve(
            hessian,
            f,
            C,
            hi,
            lo,
            sense,
            primal_tol=DAQP_PRIMAL_TOL,
            dual_tol=DAQP_DUAL_TOL,
            eps_prox=eps_prox,
            eta_prox=DAQP_PROXIMAL_TOL,
            iter_limit=DAQP_ITER_LIMIT,
            **kwargs,
        )
        if flag in _DAQP_OK and np.all(np.isfinite(x)):
            break
    if flag not in _DAQP_OK or not np.all(np.isfinite(x)):
        if warm is not None:
            warm.duals.pop(key, None)
        return _proxsuite(H, f, C, lo, hi, what), False
    if warm is not None:
        warm.duals[key] = np.array(info["lam"], dtype=np.float64)
    return np.asarray(x, dtype=np.float64), True


def _proxsuite(H: Array, f: Array, C: Array, lo: Array, hi: Array, what: str) -> Array:
    """The same QP by proxsuite's dense solver (the fallback of :func:`_daqp`)."""
    qp = proxsuite.proxqp.dense.QP(H.shape[0], 0, C.shape[0])
    qp.settings.eps_abs = PROXSUITE_EPS_ABS
    qp.settings.eps_rel = 0.0
    qp.settings.max_iter = PROXSUITE_MAX_ITER
    qp.settings.verbose = False
    qp.init(H, f, None, None, C, lo, hi)
    qp.solve()
    if qp.results.info.status != proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED:
        raise TaskprioError(f"{what}: neither daqp nor proxsuite solved the level QP")
    return np.asarray(qp.results.x, dtype=np.float64)


class _Hard:
    """The satisfied inequality rows of the levels solved so far (in y coordinates)."""

    def __init__(self, n: int) -> None:
        self.A = np.zeros((0, n))
        self.lo = np.zeros(0)
        self.hi = np.zeros(0)

    def contain(self, y: Array) -> None:
        """Widen the rows to hold y.

        A QP solution meets them to daqp's primal tolerance only, and the levels below (with this
        level's rows pinned) must start feasible.
        """
        if self.A.shape[0]:
            v = self.A @ y
            np.minimum(self.lo, v, out=self.lo)
            np.maximum(self.hi, v, out=self.hi)

    def add(self, A: Array, lo: Array, hi: Array) -> None:
        """Append rows l <= A y <= u, merging each into an existing parallel row."""
        for a, low, high in zip(A, lo, hi):
            size = float(np.linalg.norm(a))
            if size == 0.0:
                continue  # 0 <= 0 within the widened bounds: no constraint
            unit, low, high = a / size, low / size, high / size
            if self.A.shape[0]:
                cos = self.A @ unit
                same = np.flatnonzero(np.abs(cos) > PARALLEL_ROWS)
                if same.size:
                    i = int(same[0])
                    if cos[i] < 0.0:
                        low, high = -high, -low
                    self.lo[i] = max(self.lo[i], low)
                    self.hi[i] = min(self.hi[i], high)
                    if self.lo[i] > self.hi[i]:  # equal up to the margin: a fixed value
                        self.lo[i] = self.hi[i] = 0.5 * (self.lo[i] + self.hi[i])
                    continue
            self.A = np.vstack([self.A, unit])
            self.lo = np.append(self.lo, low)
            self.hi = np.append(self.hi, high)


def _level_step(
    k: int,
    A: Array,
    lo: Array,
    hi: Array,
    y0: Array,
    Z: Array,
    hard: _Hard,
    rho: float,
    warm: HQPWarmStart | None,
) -> tuple[Array, str | None]:
    """Optimal step z of level k in the null space Z; the QP solver used, if any."""
    r = Z.shape[1]
    eq = lo == hi
    ineq = ~eq & (np.isfinite(lo) | np.isfinite(hi))
    floor = INVERTED_DIRECTION_TOL * max(float(np.linalg.norm(A)), np.finfo(float).tiny)
    AZ = A @ Z
    c = A @ y0
    AE, rE = AZ[eq], lo[eq] - c[eq]
    if not ineq.any():
        # Equality rows only: the unconstrained least-squares step is the optimum whenever it
        # keeps the hard rows (convex problem), which is the common case.
        z = _least_squares(AE, rE, rho, floor)
        hz = hard.A @ (y0 + Z @ z)
        if np.all(hz >= hard.lo) and np.all(hz <= hard.hi):
            return z, None
    p = int(np.count_nonzero(ineq))
    H = np.zeros((r + p, r + p))
    H[:r, :r] = 2.0 * (AE.T @ AE + rho * np.eye(r))
    H[r:, r:] = 2.0 * np.eye(p)
    f = np.zeros(r + p)
    f[:r] = -2.0 * AE.T @ rE
    nh = hard.A.shape[0]
    C = np.zeros((p + nh, r + p))
    C[:p, :r] = AZ[ineq]
    C[:p, r:] = -np.eye(p)
    C[p:, :r] = hard.A @ Z
    hc = hard.A @ y0
    clo = np.concatenate([lo[ineq] - c[ineq], hard.lo - hc])
    chi = np.concatenate([hi[ineq] - c[ineq], hard.hi - hc])
    sense = np.full(p + nh, _INEQUALITY, dtype=np.int32)
    sol, by_daqp = _daqp(H, f, C, clo, chi, sense, k, warm, f"levels[{k}]")
    z = _polish(sol[:r], AZ, c, lo, hi, eq, ineq, Z, y0, hard, rho, floor)
    return z, "daqp" if by_daqp else "proxsuite"


def _polish(
    z: Array,
    AZ: Array,
    c: Array,
    lo: Array,
    hi: Array,
    eq: NDArray[np.bool_],
    ineq: NDArray[np.bool_],
    Z: Array,
    y0: Array,
    hard: _Hard,
    rho: float,
    floor: float,
) -> Array:
    r"""Refine a level's QP solution on its active set, to round-off.

    With a singular Hessian daqp's proximal iterations stop near, not at, the optimum. On the
    active set of the QP solution the level is an equality-constrained least-squares problem:
    the target rows are the equality rows and the violated inequality rows (at the bound they
    violate), the constraints the hard rows at a bound. It is solved exactly in the null space
    of the active hard rows; the result replaces z when it keeps every row of the QP feasible,
    does not raise the objective and moves z by little (:data:`POLISH_MAX_MOVE`), else z is
    kept.
    """
    y = y0 + Z @ z
    values = c + AZ @ z
    s = _slack(values, lo, hi)
    scale = _row_scale(AZ, z, lo, hi)
    violated = ineq & (np.abs(s) > SLACK_TOL * scale)
    target_rows = eq | violated
    target = np.where(eq, lo, np.where(s > 0.0, hi, lo))[target_rows] - c[target_rows]
    T = AZ[target_rows]
    hv = hard.A @ y
    at_bound = (np.abs(hv - hard.lo) <= SLACK_TOL * (1.0 + np.abs(hard.lo))) | (
        np.abs(hv - hard.hi) <= SLACK_TOL * (1.0 + np.abs(hard.hi))
    )
    Ca = hard.A[at_bound] @ Z
    ca = np.where(np.abs(hv - hard.lo) <= np.abs(hv - hard.hi), hard.lo, hard.hi)[at_bound]
    ca = ca - hard.A[at_bound] @ y0
    # z = z_c + N t: z_c the least-norm point on the active rows, N their null space.
    if Ca.shape[0]:
        u, sv, vt = np.linalg.svd(Ca, full_matrices=True)
        # Relative to the rows themselves (unit rows): rows that vanish on the free space
        # (J_H Z ~ round-off) constrain nothing and must not be inverted.
        rank = int(np.count_nonzero(sv > INVERTED_DIRECTION_TOL * np.sqrt(Ca.shape[0])))
        z_c = vt[:rank].T @ ((u[:, :rank].T @ ca) / sv[:rank])
        N = vt[rank:].T
    else:
        z_c, N = np.zeros(Z.shape[1]), np.eye(Z.shape[1])
    t = _least_squares(T @ N, target - T @ z_c, rho, floor) if N.shape[1] else np.zeros(0)
    cand = z_c + N @ t
    cv = c + AZ @ cand
    ch = hard.A @ (y0 + Z @ cand)
    tol_rows = SLACK_TOL * _row_scale(AZ, cand, lo, hi)
    # The hard rows already carry their margin: the candidate must meet them exactly, or the
    # levels below could find no feasible point once this level's rows are pinned.
    feasible = (
        np.all(ch >= hard.lo)
        and np.all(ch <= hard.hi)
        and np.all(np.abs(_slack(cv, lo, hi)[ineq & ~violated]) <= tol_rows[ineq & ~violated])
    )
    before = float(np.sum(_slack(values, lo, hi) ** 2) + rho * z @ z)
    after = float(np.sum(_slack(cv, lo, hi) ** 2) + rho * cand @ cand)
    close = float(np.linalg.norm(cand - z)) <= POLISH_MAX_MOVE * (1.0 + float(np.linalg.norm(z)))
    if feasible and close and after <= before * (1.0 + POLISH_NO_WORSE):
        return np.asarray(cand, dtype=np.float64)
    return z


def _shrink(Z: Array, P: Array) -> Array:
    """Orthonormal basis of the part of span(Z) that the pinned rows P leave free."""
    if P.shape[0] == 0 or Z.shape[1] == 0:
        return Z
    _, s, vt = np.linalg.svd(P @ Z, full_matrices=True)
    floor = PINNED_DIRECTION_TOL * max(float(np.linalg.norm(P)), np.finfo(float).tiny)
    rank = int(np.count_nonzero(s > floor))
    return np.asarray(Z @ vt[rank:].T, dtype=np.float64)


def _report(A: Array, lo: Array, hi: Array, y: Array) -> HQPLevel:
    """Slack (snapped to zero below the tolerance) and active rows of one level."""
    values = A @ y
    tol = SLACK_TOL * _row_scale(A, y, lo, hi)
    slack = _slack(values, lo, hi)
    slack[np.abs(slack) <= tol] = 0.0
    at_bound = (np.abs(values - lo) <= tol) | (np.abs(values - hi) <= tol) | (slack != 0.0)
    return HQPLevel(slack, np.flatnonzero(at_bound | (lo == hi)))


def _cascade(
    mats: list[tuple[Array, Array, Array]], rho: float, warm: HQPWarmStart | None
) -> tuple[Array, set[str]]:
    """The cascade in y coordinates (unit metric); returns y and the QP solvers it used."""
    n = mats[0][0].shape[1]
    y = np.zeros(n)
    Z = np.eye(n)
    hard = _Hard(n)
    solvers: set[str] = set()
    for k, (A, lo, hi) in enumerate(mats):
        if Z.shape[1]:
            z, solver = _level_step(k, A, lo, hi, y, Z, hard, rho, warm)
            if solver is not None:
                solvers.add(solver)
            y = y + Z @ z
            hard.contain(y)
        values = A @ y
        s = _slack(values, lo, hi)
        # Rows violated by clearly more than the QP's accuracy take one value on all of S_k
        # and are eliminated; a small violation stays a (widened) inequality, which is the
        # same set if it is real and does not shrink S_k if it is the solver's round-off.
        violated = np.abs(s) > PIN_TOL * _row_scale(A, y, lo, hi)
        pinned = (lo == hi) | violated
        Z = _shrink(Z, A[pinned])
        keep = ~pinned & (np.isfinite(lo) | np.isfinite(hi))
        # Satisfied rows stay inequalities, widened by their (round-off sized) slack and a
        # margin so that the current point stays feasible for the levels below.
        margin = HARD_MARGIN * _row_scale(A[keep], y, lo[keep], hi[keep])
        hard.add(
            A[keep],
            lo[keep] + np.minimum(s[keep], 0.0) - margin,
            hi[keep] + np.maximum(s[keep], 0.0) + margin,
        )
    r = Z.shape[1]
    if r == 0:
        return y, solvers
    if hard.A.shape[0] == 0:
        return y - Z @ (Z.T @ y), solvers
    hc = hard.A @ y
    sense = np.full(hard.A.shape[0], _INEQUALITY, dtype=np.int32)
    z, by_daqp = _daqp(
        2.0 * np.eye(r),
        2.0 * (Z.T @ y),
        hard.A @ Z,
        hard.lo - hc,
        hard.hi - hc,
        sense,
        len(mats),
        warm,
        "least-norm step",
    )
    solvers.add("daqp" if by_daqp else "proxsuite")
    return y + Z @ z, solvers


def resolve_hqp(
    levels: Sequence[Level],
    *,
    weight: ArrayLike | None = None,
    regularization: float = 0.0,
    warm_start: HQPWarmStart | None = None,
) -> HQPResult:
    r"""Lexicographic solution of prioritized bounds :math:`l_k \le J_k x \le u_k`.

    Args:
        levels: sequence of :class:`Level`, highest priority first, all with n columns.
        weight: optional SPD metric W (n, n): the answer is the least :math:`x^T W x` among
            the lexicographic optima (W = M gives the dynamically consistent choice).
        regularization: :math:`\rho \ge 0` [units of :math:`\|J\|^2`], adds
            :math:`\rho\|\Delta y\|^2` to every level's objective (a damped hierarchy, smooth
            through singularities, no longer strictly lexicographic); 0 is exact.
        warm_start: an :class:`HQPWarmStart` kept between calls of a control loop: the fast
            path's buffers and last active set, the cascade's multipliers.

    Returns:
        :class:`HQPResult`: ``x``, per level ``slack`` and ``active``, ``backend``
        (``"active-set"`` when the fast path of :mod:`taskprio.hierarchy.hqp_active`
        certified the answer; with ``regularization > 0`` or when it does not certify, the
        cascade's, see :func:`resolve_hqp_cascade`).

    Raises:
        TaskprioError: empty stack, a level with no rows, mismatched shapes, NaN, a row with
            lower > upper (the message names the level and the row), a bad weight or
            regularization, or a level QP that daqp cannot solve. Infeasible levels never
            raise: their slack says how far they are.
    """
    ws = _workspace(_as_arrays(levels), warm_start)
    return _solve(ws, levels, weight, regularization, warm_start, True)


def resolve_hqp_cascade(
    levels: Sequence[Level],
    *,
    weight: ArrayLike | None = None,
    regularization: float = 0.0,
    warm_start: HQPWarmStart | None = None,
) -> HQPResult:
    """:func:`resolve_hqp` by the cascade of QPs alone (the module docstring), never the fast path.

    The reference the fast path is tested against, and its fallback; same arguments, result
    and errors as :func:`resolve_hqp` (``backend`` ``"recursion"``, ``"least-squares"``,
    ``"daqp"`` or ``"daqp+proxsuite"``).
    """
    ws = _workspace(_as_arrays(levels), warm_start)
    return _solve(ws, levels, weight, regularization, warm_start, False)


def resolve_hqp_stacked(
    J: Array,
    lower: Array,
    upper: Array,
    sizes: Sequence[int],
    *,
    weight: ArrayLike | None = None,
    warm_start: HQPWarmStart | None = None,
) -> HQPResult:
    """:func:`resolve_hqp` on levels already stacked: level k is ``sizes[k]`` rows of J.

    For a control loop that writes its rows into one buffer: with the arrays of
    :meth:`HQPWarmStart.rows` (filled in place) nothing is copied, no :class:`Level` is built,
    and an unchanged active set costs one engine recursion and its certificate.

    Args:
        J: (M, n) float64, the rows of every level, highest priority first.
        lower: (M,) float64 lower bounds.
        upper: (M,) float64 upper bounds.
        sizes: rows per level (positive, summing to M).
        weight: as for :func:`resolve_hqp`.
        warm_start: as for :func:`resolve_hqp`.

    Returns:
        As :func:`resolve_hqp` (without regularization).

    Raises:
        TaskprioError: as :func:`resolve_hqp`, naming the level and row.
    """
    warm = None if warm_start is None else warm_start.active
    if (
        warm is not None
        and J is warm.A
        and lower is warm.lo
        and upper is warm.hi
        and weight is None
        and (sizes is warm.sizes or tuple(sizes) == warm.sizes)
    ):
        # The buffers of HQPWarmStart.rows for these sizes, filled in place: nothing to check
        # or copy (their values are checked by the fast path's kernel).
        return _solve(warm, None, None, 0.0, warm_start, True)
    sizes = tuple(int(m) for m in sizes)
    if not (
        isinstance(J, np.ndarray)
        and isinstance(lower, np.ndarray)
        and isinstance(upper, np.ndarray)
        and J.ndim == 2
        and sizes
        and min(sizes) > 0
        and sum(sizes) == J.shape[0]
        and lower.shape == upper.shape == (J.shape[0],)
    ):
        offs = np.concatenate([[0], np.cumsum(sizes)]).astype(int).tolist()
        levels = [
            Level(np.asarray(J)[a:b], np.asarray(lower)[a:b], np.asarray(upper)[a:b])
            for a, b in itertools.pairwise(offs)
        ]
        _validate(levels)  # names what is wrong
        raise TaskprioError(
            f"J {np.shape(J)}, lower {np.shape(lower)}, upper {np.shape(upper)} do not stack "
            f"levels of sizes {sizes}"
        )
    ws = _workspace_for(sizes, J.shape[1], warm_start)
    for dst, src in ((ws.A, J), (ws.lo, lower), (ws.hi, upper)):
        if dst is not src:
            dst[...] = src
    return _solve(ws, None, weight, 0.0, warm_start, True)


def _solve(
    ws: ActiveSetWorkspace,
    levels: Sequence[Level] | None,
    weight: ArrayLike | None,
    regularization: float,
    warm_start: HQPWarmStart | None,
    fast: bool,
) -> HQPResult:
    """:func:`resolve_hqp` (``fast``: try the active-set path first) or the cascade alone.

    The rows are in ``ws``; ``levels`` (when given) are what the caller passed, for the
    messages of :func:`_validate`.
    """
    n = ws.n
    rho = 0.0 if regularization == 0.0 else float(regularization)
    if not math.isfinite(rho) or rho < 0.0:
        raise TaskprioError(f"regularization must be finite and >= 0, got {regularization!r}")
    L = None if weight is None else as_spd(weight, "weight", size=n)
    bounded = int(np.count_nonzero(ws.lo != ws.hi))
    if not bounded:
        mats = _level_views(ws, levels)  # validated: the recursion's messages name no rows
        inverse = Damped(damping=float(np.sqrt(rho))) if rho > 0.0 else "pinv"
        x = resolve_velocity(
            [(J, lo) for J, lo, _ in mats], method="nakamura", inverse=inverse, weight=weight
        ).qdot
        return HQPResult(x, tuple(_report(J, lo, hi, x) for J, lo, hi in mats), "recursion")
    A = ws.A if L is None else np.ascontiguousarray(_right_solve(ws.A, L))
    code = -1
    cap = FAST_BASE_ITERATIONS + 2 * bounded
    if fast and rho == 0.0:
        code = ws.solve(A, cap)
        if code == BAD_INPUT:
            _level_views(ws, levels)  # names the level and the row
    if code <= 0:
        scaled = [(A[a:b], lo, hi) for (a, b), (_, lo, hi) in zip(_bounds(ws), _views(ws))]
        try:
            y, solvers = _cascade(scaled, rho, warm_start)
        except TaskprioError:
            if not (fast and rho == 0.0):
                raise
            ws.state[:] = INACTIVE
            code = ws.solve(A, FAST_LAST_ATTEMPT * cap)
            if code <= 0:
                raise
        else:
            backend = "+".join(sorted(solvers)) or "least-squares"
            _guess_state(ws, A, y)
    if code > 0 and L is None:
        # Fresh copies: the workspace is overwritten by the next call.
        return _ActiveSetResult(ws.y.copy(), ws.slack.copy(), ws.active.copy(), ws)
    if code > 0:
        y = ws.y.copy()
        backend = "active-set"
    x = y if L is None else np.asarray(np.linalg.solve(L.T, y), dtype=np.float64)
    # Slack and active rows are reported on the original matrices, at x.
    return HQPResult(x, tuple(_report(J, lo, hi, x) for J, lo, hi in _views(ws)), backend)


def _level_views(
    ws: ActiveSetWorkspace, levels: Sequence[Level] | None
) -> list[tuple[Array, Array, Array]]:
    """The levels of ``ws`` as views, validated (a TaskprioError names a bad level and row)."""
    mats = _views(ws)
    _validate([Level(*m) for m in mats] if levels is None else levels)
    return mats


def _bounds(ws: ActiveSetWorkspace) -> list[tuple[int, int]]:
    """(first row, end row) of each level of ``ws``."""
    return list(itertools.pairwise(ws.offs.tolist()))


def _views(ws: ActiveSetWorkspace) -> list[tuple[Array, Array, Array]]:
    """Each level of ``ws`` as views (J, lower, upper) of its buffers."""
    return [(ws.A[a:b], ws.lo[a:b], ws.hi[a:b]) for a, b in _bounds(ws)]


def _as_arrays(levels: Sequence[Level]) -> list[tuple[Array, Array, Array]]:
    """Each level's (J, lower, upper) as float64 arrays.

    Levels given as float64 arrays of the right shapes are taken as they are (their values are
    checked by the fast path's kernel, and :func:`_validate` names a bad one); anything else
    goes through :func:`_validate`.
    """
    if not isinstance(levels, list | tuple) or not levels:
        return _validate(levels)
    out: list[tuple[Array, Array, Array]] = []
    n = -1
    for level in levels:
        if type(level) is not Level:
            return _validate(levels)
        J, lo, hi = level.J, level.lower, level.upper
        if type(J) is not np.ndarray or type(lo) is not np.ndarray or type(hi) is not np.ndarray:
            return _validate(levels)
        if J.dtype is not _F64 or lo.dtype is not _F64 or hi.dtype is not _F64:
            return _validate(levels)
        shape = J.shape
        if len(shape) != 2 or not shape[0] or not shape[1] or (n >= 0 and shape[1] != n):
            return _validate(levels)
        if lo.shape != shape[:1] or hi.shape != shape[:1]:
            return _validate(levels)
        n = shape[1]
        out.append((J, lo, hi))
    return out


#: The float64 dtype (a singleton: compared by identity, the cheap test of the fast path).
_F64 = np.dtype(np.float64)


def _workspace_for(sizes: tuple[int, ...], n: int, warm: HQPWarmStart | None) -> ActiveSetWorkspace:
    """The fast path's buffers for this structure: the warm start's when it matches."""
    ws = None if warm is None else warm.active
    if ws is None or ws.sizes != sizes or ws.n != n:
        ws = ActiveSetWorkspace(sizes, n)
        if warm is not None:
            warm.active = ws
    return ws


def _workspace(
    mats: list[tuple[Array, Array, Array]], warm: HQPWarmStart | None
) -> ActiveSetWorkspace:
    """The fast path's buffers with the levels' rows copied in."""
    ws = _workspace_for(tuple(J.shape[0] for J, _, _ in mats), mats[0][0].shape[1], warm)
    np.concatenate([J for J, _, _ in mats], out=ws.A)
    np.concatenate([lo for _, lo, _ in mats], out=ws.lo)
    np.concatenate([hi for _, _, hi in mats], out=ws.hi)
    return ws


def _guess_state(ws: ActiveSetWorkspace, A: Array, y: Array) -> None:
    """The active set of the cascade's answer y, as the fast path's start for the next call."""
    values = A @ y
    tol = SLACK_TOL * _row_scale(A, y, ws.lo, ws.hi)
    upper = values >= ws.hi - tol
    lower = values <= ws.lo + tol
    ws.state[:] = np.where(
        ws.lo == ws.hi, EQUALITY, np.where(upper, UPPER, np.where(lower, LOWER, INACTIVE))
    )


def _right_solve(J: Array, L: Array) -> Array:
    r""":math:`J L^{-T}` as :math:`(L^{-1} J^T)^T`, by a dense solve.

    On these sizes NumPy's LU costs less than SciPy's triangular solver's call overhead.
    """
    return np.asarray(np.linalg.solve(L, J.T).T, dtype=np.float64)
