r"""The hierarchical QP (taskprio.hierarchy.hqp) against independent computations.

The oracle is a cascade written directly from the definition (Escande, Mansard and Wieber
2014), in the full variables (x, w) with no null space and no pinning, solved by quadprog
(Goldfarb-Idnani) instead of daqp. Level k minimises :math:`\|w\|^2 + \delta\|x\|^2`
(:math:`\delta` = :data:`ORACLE_TIKHONOV` relative, since quadprog needs a positive definite
Hessian) subject to :math:`l_k \le J_k x - w \le u_k` and to every higher level's rows kept
within its optimal slack (widened by :data:`ORACLE_FEASIBILITY` for round-off). A last
quadprog QP gives the least-norm x
(least W-norm with a weight) on the final feasible set; that point is unique, so it is
compared with the solver's x.

The default run draws :data:`CI_PROBLEMS` seeded problems per generator family (well over
10^3 in all); tests/test_hqp_fuzz.py runs the same checks on 10^4 random ones (``-m fuzz``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
import quadprog
from numpy.typing import NDArray

from taskprio.errors import TaskprioError
from taskprio.hierarchy.hqp import (
    HQPResult,
    HQPWarmStart,
    Level,
    resolve_hqp,
    resolve_hqp_cascade,
    resolve_hqp_stacked,
)
from taskprio.hierarchy.velocity import resolve_velocity
from taskprio.inverses import Damped

Array = NDArray[np.float64]

#: Tikhonov weight on x in the oracle's level QPs, relative to the level's squared spectral
#: norm: quadprog needs a positive definite Hessian and x is flat in the slack objective. It
#: moves a level's optimal slack by about this much relative (the slack trades against
#: :math:`\delta\|x\|^2`), far below :data:`SLACK_AGREEMENT`; the Hessian is diagonal, so
#: quadprog's factor of it stays exact.
ORACLE_TIKHONOV = 1e-11

#: Widening of the higher levels' fixed bounds in the oracle (relative to each row's
#: scale), so that the round-off of the previous level's solution keeps them feasible.
ORACLE_FEASIBILITY = 1e-9

#: Agreement required on each level's optimal slack norm, relative to the row scale
#: (both solvers are exact up to round-off and the oracle's proximal convergence).
SLACK_AGREEMENT = 1e-5

#: Agreement required on the least :math:`x^T W x`, relative: the oracle's Tikhonov term and
#: widened bounds leave its x off by up to ~1e-5 relative where the final set is determined
#: by ill-conditioned rows (measured), while a wrongly pinned row costs far more.
NORM_AGREEMENT = 1e-4

#: A solver slack norm this much (relative to the row scale) below the oracle's proves the
#: oracle short of the optimum (its Tikhonov term trades slack for a smaller x when x is
#: large): the lower levels and the least norm are then compared on different sets, so the
#: comparison stops.
ORACLE_SHORT = 1e-8

#: Fraction of a family's problems that must be compared through every level (the rest are
#: the oracle's own misses, detected by the solver's better witness; measured: 96 % on the
#: ill-conditioned family, 99-100 % on the others).
ORACLE_COMPARED_MIN = 0.9

#: The backend of the active-set fast path.
FAST = "active-set"

#: Fraction of a family's problems the fast path must certify from a cold start (the rest go
#: to the cascade; measured 94-97 % per family, the equality stacks not counted).
COLD_FAST_MIN = 0.85

#: Seeded problems per family in the default run (6 families: >= 10^3 in all, about 40 s).
CI_PROBLEMS = 170


def _row_scale(J: Array, lo: Array, hi: Array, x: Array) -> Array:
    bound = np.maximum(
        np.where(np.isfinite(lo), np.abs(lo), 0.0), np.where(np.isfinite(hi), np.abs(hi), 0.0)
    )
    return np.linalg.norm(J, axis=1) * (1.0 + np.linalg.norm(x)) + bound + 1.0


def _violation(J: Array, lo: Array, hi: Array, x: Array) -> Array:
    v = J @ x
    return v - np.clip(v, lo, hi)


def _fixed_rows(
    fixed: list[tuple[Array, Array, Array, Array]], n: int, nw: int, widen: float = 1.0
) -> tuple[list[Array], list[float]]:
    """quadprog rows (c^T v >= d) keeping the solved levels within their optimal slack."""
    cols: list[Array] = []
    rhs: list[float] = []
    for J, lo, hi, s in fixed:
        tol = widen * ORACLE_FEASIBILITY * _row_scale(J, lo, hi, np.zeros(n))
        for i in range(J.shape[0]):
            row = np.concatenate([J[i], np.zeros(nw)])
            if np.isfinite(lo[i]):
                cols.append(row)
                rhs.append(lo[i] + min(s[i], 0.0) - tol[i])
            if np.isfinite(hi[i]):
                cols.append(-row)
                rhs.append(-(hi[i] + max(s[i], 0.0) + tol[i]))
    return cols, rhs


def _quadprog(G: Array, a: Array, C: Array, d: Array, meq: int) -> Array:
    """quadprog's minimiser of 1/2 v^T G v - a^T v s.t. C^T v >= d (first meq equalities)."""
    if C.shape[1] == 0:
        return np.asarray(quadprog.solve_qp(G, a)[0])
    return np.asarray(quadprog.solve_qp(G, a, C, d, meq)[0])


#: Widening factors of the oracle's further attempts at a level whose widened fixed rows
#: quadprog finds inconsistent (its round-off on degenerate sets; rare). From that level on
#: the oracle solves a wider problem, whose optimum may be below the exact one, so the
#: comparison stops there (:func:`check_against_oracle`); when every attempt fails, the
#: oracle stops at that level.
ORACLE_RETRY_WIDEN = (100.0, 1e4)


@dataclass
class OracleAnswer:
    """The oracle's optimal slack norm per level, its least-norm x, and the first level it
    had to solve with widened fixed rows (None: none)."""

    norms: list[float]
    x_min: Array
    widened_from: int | None


def _oracle_widened(
    J: Array, lo: Array, hi: Array, fixed: list[tuple[Array, Array, Array, Array]], n: int
) -> tuple[Array | None, float]:
    """The level by the first widening of :data:`ORACLE_RETRY_WIDEN` quadprog accepts."""
    for widen in ORACLE_RETRY_WIDEN:
        try:
            return _oracle_level(J, lo, hi, fixed, n, widen), widen
        except ValueError:
            continue
    return None, ORACLE_RETRY_WIDEN[-1]


def oracle(levels: list[tuple[Array, Array, Array]], weight: Array | None = None) -> OracleAnswer:
    """Optimal slack norm of each level and the least-norm x, by a quadprog cascade."""
    n = levels[0][0].shape[1]
    fixed: list[tuple[Array, Array, Array, Array]] = []
    norms: list[float] = []
    widen, widened_from = 1.0, None
    for k, (J, lo, hi) in enumerate(levels):
        try:
            x: Array | None = _oracle_level(J, lo, hi, fixed, n, widen)
        except ValueError:  # quadprog: "constraints are inconsistent"
            widened_from = k if widened_from is None else widened_from
            x, widen = _oracle_widened(J, lo, hi, fixed, n)
        if x is None:
            return OracleAnswer(norms, np.full(n, np.nan), widened_from)
        s = _violation(J, lo, hi, x)
        norms.append(float(np.linalg.norm(s)))
        fixed.append((J, lo, hi, s))
    W = np.eye(n) if weight is None else weight
    for attempt in (widen, *ORACLE_RETRY_WIDEN):
        cols, rhs = _fixed_rows(fixed, n, 0, attempt)
        try:
            x_min = _quadprog(
                2.0 * W, np.zeros(n), np.array(cols).reshape(-1, n).T, np.array(rhs), 0
            )
        except ValueError:
            widened_from = len(levels) if widened_from is None else widened_from
            continue
        return OracleAnswer(norms, x_min, widened_from)
    return OracleAnswer(norms, np.full(n, np.nan), len(levels))


def _oracle_level(
    J: Array,
    lo: Array,
    hi: Array,
    fixed: list[tuple[Array, Array, Array, Array]],
    n: int,
    widen: float,
) -> Array:
    """One level of the oracle: min ||w||^2 + delta ||x||^2 within the fixed rows."""
    m = J.shape[0]
    eq = np.flatnonzero(lo == hi)
    cols, rhs = [], []
    for i in eq:  # J_i x - w_i = b_i: quadprog's leading equality block
        cols.append(np.concatenate([J[i], -np.eye(m)[i]]))
        rhs.append(lo[i])
    for i in np.flatnonzero(lo != hi):
        row = np.concatenate([J[i], -np.eye(m)[i]])
        if np.isfinite(lo[i]):
            cols.append(row)
            rhs.append(lo[i])
        if np.isfinite(hi[i]):
            cols.append(-row)
            rhs.append(-hi[i])
    fc, fr = _fixed_rows(fixed, n, m, widen)
    C = np.array(cols + fc).reshape(-1, n + m).T
    d = np.array(rhs + fr)
    delta = ORACLE_TIKHONOV * float(np.linalg.norm(J, 2)) ** 2
    G = 2.0 * np.diag(np.concatenate([np.full(n, delta), np.ones(m)]))
    return _quadprog(G, np.zeros(n + m), C, d, eq.size)[:n]


# --------------------------------------------------------------------------- generators
FAMILIES = ("feasible", "infeasible", "ill-conditioned", "redundant", "conflicting", "weighted")


@dataclass
class Problem:
    levels: list[tuple[Array, Array, Array]]
    weight: Array | None

    def hqp_levels(self) -> list[Level]:
        return [Level(J, lo, hi) for J, lo, hi in self.levels]


def _matrix(rng: np.random.Generator, m: int, n: int, family: str) -> Array:
    J = rng.normal(size=(m, n))
    if rng.random() < 0.3 and m > 1:  # rank-deficient
        r = int(rng.integers(1, min(m, n) + 1))
        J = rng.normal(size=(m, r)) @ rng.normal(size=(r, n))
    if family == "ill-conditioned":
        u, _, vt = np.linalg.svd(J, full_matrices=False)
        s = 10.0 ** rng.uniform(-2, 0, size=u.shape[1])
        J = (u * s) @ vt * 10.0 ** rng.uniform(-2, 2)
    return J


def _bounds(rng: np.random.Generator, values: Array, family: str) -> tuple[Array, Array]:
    """Bounds around ``values`` (J x_f of a common point) of mixed kinds."""
    m = values.size
    kind = rng.integers(0, 5, size=m)  # 0 eq, 1 box, 2 lower, 3 upper, 4 free
    shift = 0.0 if family == "feasible" else rng.normal(scale=1.0, size=m)
    centre = values + shift
    width = rng.uniform(0.0, 1.0, size=m)
    lo = np.where(kind == 2, centre - width, centre - width * (kind == 1))
    hi = np.where(kind == 3, centre + width, centre + width * (kind == 1))
    lo = np.where((kind == 3) | (kind == 4), -np.inf, lo)
    hi = np.where((kind == 2) | (kind == 4), np.inf, hi)
    eq = kind == 0
    lo[eq] = hi[eq] = centre[eq]
    return lo, hi


def make_problem(seed: int, family: str) -> Problem:
    """A random HQP of one family, reproducible from its seed."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 10))
    count = int(rng.integers(1, 5))
    x_f = rng.normal(size=n)
    levels: list[tuple[Array, Array, Array]] = []
    for k in range(count):
        m = int(rng.integers(1, n + 3))
        J = _matrix(rng, m, n, family)
        lo, hi = _bounds(rng, J @ x_f, family)
        if family == "redundant" and levels:  # repeat higher rows, same or looser bounds
            Jh, loh, hih = levels[int(rng.integers(0, k))]
            pick = rng.integers(0, Jh.shape[0], size=int(rng.integers(1, Jh.shape[0] + 1)))
            loose = rng.uniform(0.0, 0.5, size=pick.size) * (rng.random(pick.size) < 0.5)
            J = np.vstack([J, Jh[pick]])
            lo = np.concatenate([lo, loh[pick] - loose])
            hi = np.concatenate([hi, hih[pick] + loose])
        if family == "conflicting" and levels:  # the same rows asking for other values
            Jh, _, _ = levels[int(rng.integers(0, k))]
            target = rng.normal(size=Jh.shape[0]) * 2.0
            J, lo, hi = Jh.copy(), target - 0.1, target + 0.1
        levels.append((J, lo, hi))
    weight = None
    if family == "weighted":
        B = rng.normal(size=(n, n))
        weight = B @ B.T + 0.1 * np.eye(n)
    return Problem(levels, weight)


def check_against_oracle(problem: Problem, *results: HQPResult) -> bool:
    """The solver's optimal slack norms and least-norm x equal the oracle's.

    ``results`` are the solver's answers to compare (default: one cold ``resolve_hqp``).
    Level by level, from the top: the solver's slack norm may never exceed the oracle's (it
    would have traded a level's optimum away). If it is clearly *smaller* while every higher
    level matched, the solver's x is a witness that the oracle missed the optimum of that
    level (:data:`ORACLE_SHORT`); the comparison stops there and False is returned. It stops
    too at the first level the oracle solved with widened fixed rows
    (:data:`ORACLE_RETRY_WIDEN`). True when every level and the least norm were compared.
    """
    if not results:
        results = (resolve_hqp(problem.hqp_levels(), weight=problem.weight),)
    want = oracle(problem.levels, problem.weight)
    return all(_compare(problem, res, want) for res in results)


def _compare(problem: Problem, res: HQPResult, want: OracleAnswer) -> bool:
    stop = len(problem.levels) + 1 if want.widened_from is None else want.widened_from
    x_scale = want.x_min if np.all(np.isfinite(want.x_min)) else res.x
    for k, ((J, lo, hi), level) in enumerate(zip(problem.levels, res.levels)):
        scale = float(np.max(_row_scale(J, lo, hi, x_scale)))
        # The reported slack is the real violation of the returned x (zeros snapped).
        actual = _violation(J, lo, hi, res.x)
        np.testing.assert_allclose(level.slack, actual, atol=1e-8 * scale, err_msg=f"level {k}")
        np.testing.assert_array_equal(
            level.active, _at_bound(J, lo, hi, res.x), err_msg=f"level {k} active rows"
        )
        if k >= stop:
            return False
        best = want.norms[k]
        if level.slack_norm > best + SLACK_AGREEMENT * scale:
            # A second opinion: quadprog on this level with the levels above fixed at the
            # solver's slacks (no worse than the oracle's, checked above). The oracle's own
            # are off by its round-off (~1e-10), which on a thin wedge of S_k buys a lower level
            # far more than the tolerance: a trade the definition forbids.
            fixed = [
                (Jh, loh, hih, lv.slack)
                for (Jh, loh, hih), lv in zip(problem.levels[:k], res.levels[:k])
            ]
            n = J.shape[1]
            try:
                x: Array | None = _oracle_level(J, lo, hi, fixed, n, 1.0)
            except ValueError:
                x, _ = _oracle_widened(J, lo, hi, fixed, n)
            if x is None:
                return False  # quadprog refuses every widening: nothing to compare with
            second = float(np.linalg.norm(_violation(J, lo, hi, x)))
            assert level.slack_norm <= second + SLACK_AGREEMENT * scale, (
                f"level {k}: slack norm {level.slack_norm!r}, oracle {best!r}, second opinion "
                f"{second!r} ({res.backend})"
            )
            return False  # the oracle's lower levels stand on another set
        if level.slack_norm < best - ORACLE_SHORT * scale:
            return False
    if stop <= len(problem.levels):
        return False
    W = np.eye(want.x_min.size) if problem.weight is None else problem.weight
    got, best_norm = float(res.x @ W @ res.x), float(want.x_min @ W @ want.x_min)
    assert got <= best_norm * (1.0 + NORM_AGREEMENT) + NORM_AGREEMENT, (
        f"x^T W x = {got}, oracle {best_norm} ({res.backend})"
    )
    return True


def _at_bound(J: Array, lo: Array, hi: Array, x: Array) -> Array:
    """Rows at or beyond a bound at x (to 1e-9 of the row scale), and the equality rows."""
    v = J @ x
    tol = 1e-9 * (
        np.linalg.norm(J, axis=1) * np.linalg.norm(x)
        + np.maximum(
            np.where(np.isfinite(lo), np.abs(lo), 0.0), np.where(np.isfinite(hi), np.abs(hi), 0.0)
        )
        + 1.0
    )
    s = _violation(J, lo, hi, x)
    at = (np.abs(v - lo) <= tol) | (np.abs(v - hi) <= tol) | (np.abs(s) > tol) | (lo == hi)
    return np.flatnonzero(at)


def solve_cold_and_warm(problem: Problem) -> tuple[HQPResult, HQPResult]:
    """A cold solve with a new warm start, then the same problem again from its active set.

    The second answer comes from the active-set fast path (asserted): started from the
    certified (or the cascade's) active set, it certifies the lexicographic optimum.
    """
    ws = HQPWarmStart()
    cold = resolve_hqp(problem.hqp_levels(), weight=problem.weight, warm_start=ws)
    warm = resolve_hqp(problem.hqp_levels(), weight=problem.weight, warm_start=ws)
    if cold.backend != "recursion":  # equality stacks never reach a QP
        assert warm.backend == FAST, f"warm solve by {warm.backend}, cold by {cold.backend}"
    return cold, warm


@pytest.mark.parametrize("family", FAMILIES)
def test_matches_independent_cascade(family: str) -> None:
    """Cold and warm answers against the oracle; the warm one by the fast path (asserted)."""
    compared = fast = 0
    for seed in range(CI_PROBLEMS):
        problem = make_problem(seed, family)
        cold, warm = solve_cold_and_warm(problem)
        compared += check_against_oracle(problem, cold, warm)
        fast += cold.backend == FAST
    # The oracle may miss an optimum now and then; it must stay the exception.
    assert compared >= ORACLE_COMPARED_MIN * CI_PROBLEMS
    # Cold, the fast path certifies most problems by itself (measured: 94-97 %).
    assert fast >= COLD_FAST_MIN * CI_PROBLEMS


def test_default_run_draws_over_a_thousand_problems() -> None:
    assert len(FAMILIES) * CI_PROBLEMS >= 1000


# --------------------------------------------------------------------------- equalities
def _equality_stack(rng: np.random.Generator, n: int, kind: str) -> list[tuple[Array, Array]]:
    levels = []
    for _ in range(int(rng.integers(1, 5))):
        m = int(rng.integers(1, n + 1))
        J = rng.normal(size=(m, n))
        if kind == "singular" and m > 1:
            J[-1] = J[0] * 2.0  # a repeated direction with another target
        levels.append((J, rng.normal(size=m)))
    if kind == "conflicting":
        levels.append((levels[0][0].copy(), rng.normal(size=levels[0][0].shape[0])))
    return levels


@pytest.mark.parametrize("kind", ["regular", "singular", "conflicting"])
@pytest.mark.parametrize("weighted", [False, True])
def test_equalities_give_the_nakamura_recursion(kind: str, weighted: bool) -> None:
    """Equality stacks: the recursion's x to 1e-9, through both paths of the solver.

    A top level of bounds that never bind (|x_i| <= 10^3) keeps the stack from the
    delegation to the recursion: the fast path (the engine on the active rows, certified)
    and the cascade of QPs are compared, each with its backend asserted.
    """
    rng = np.random.default_rng(7)
    for _ in range(40):
        n = int(rng.integers(2, 10))
        stack = _equality_stack(rng, n, kind)
        W = None
        if weighted:
            B = rng.normal(size=(n, n))
            W = B @ B.T + 0.5 * np.eye(n)
        want = resolve_velocity(stack, method="nakamura", weight=W).qdot
        eq_only = resolve_hqp([Level(J, b) for J, b in stack], weight=W)
        assert eq_only.backend == "recursion"
        np.testing.assert_allclose(eq_only.x, want, atol=1e-9)
        loose = Level(np.eye(n), -1e3 * np.ones(n), 1e3 * np.ones(n))
        cascade = resolve_hqp([loose, *[Level(J, b) for J, b in stack]], weight=W)
        assert cascade.backend == FAST
        np.testing.assert_allclose(cascade.x, want, atol=1e-9)
        for (J, b), level in zip(stack, cascade.levels[1:]):
            np.testing.assert_allclose(level.slack, J @ want - b, atol=1e-9)
        # The same through the cascade of QPs (the fast path's fallback).
        cascade = resolve_hqp_cascade([loose, *[Level(J, b) for J, b in stack]], weight=W)
        assert cascade.backend not in (FAST, "recursion")
        np.testing.assert_allclose(cascade.x, want, atol=1e-9)
        for (J, b), level in zip(stack, cascade.levels[1:]):
            np.testing.assert_allclose(level.slack, J @ want - b, atol=1e-9)


def test_regularization_is_the_damped_recursion_for_equalities() -> None:
    rng = np.random.default_rng(3)
    for _ in range(30):
        n = int(rng.integers(2, 10))
        stack = _equality_stack(rng, n, "singular")
        rho = float(10.0 ** rng.uniform(-4, 0))
        want = resolve_velocity(
            stack, method="nakamura", inverse=Damped(damping=float(np.sqrt(rho)))
        ).qdot
        loose = Level(np.eye(n), -1e3 * np.ones(n), 1e3 * np.ones(n))
        got = resolve_hqp([loose, *[Level(J, b) for J, b in stack]], regularization=rho)
        np.testing.assert_allclose(got.x, want, atol=1e-9)


# --------------------------------------------------------------------------- closed forms
def test_box_then_target_is_the_clipped_target() -> None:
    """Level 1: |x_i| <= 1; level 2: x = t. The answer is clip(t, -1, 1) in closed form."""
    rng = np.random.default_rng(5)
    for _ in range(50):
        n = int(rng.integers(1, 8))
        t = rng.normal(scale=2.0, size=n)
        res = resolve_hqp([Level(np.eye(n), -np.ones(n), np.ones(n)), Level(np.eye(n), t)])
        np.testing.assert_allclose(res.x, np.clip(t, -1.0, 1.0), atol=1e-12)
        np.testing.assert_allclose(res.levels[1].slack, np.clip(t, -1, 1) - t, atol=1e-12)
        assert np.array_equal(res.levels[0].active, np.flatnonzero(np.abs(t) >= 1.0))
        assert res.levels[0].slack_norm == 0.0


def test_infeasible_top_level_takes_the_least_squares_violation() -> None:
    """x_1 >= 1 and x_1 <= -1 on one level: the least-squares compromise x_1 = 0, slack -+1;
    a lower level asking x_1 = 5 cannot move it."""
    J = np.array([[1.0, 0.0], [1.0, 0.0]])
    res = resolve_hqp([Level(J, [1.0, -np.inf], [np.inf, -1.0]), Level(np.eye(2), [5.0, 2.0])])
    np.testing.assert_allclose(res.x, [0.0, 2.0], atol=1e-12)
    np.testing.assert_allclose(res.levels[0].slack, [-1.0, 1.0], atol=1e-12)
    np.testing.assert_array_equal(res.levels[0].active, [0, 1])


def test_least_norm_among_optima() -> None:
    """One row x_1 + x_2 >= 2 on R^3: least-norm optimum (1, 1, 0)."""
    res = resolve_hqp([Level(np.array([[1.0, 1.0, 0.0]]), [2.0], [np.inf])])
    np.testing.assert_allclose(res.x, [1.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_array_equal(res.levels[0].active, [0])


def test_unbounded_rows_never_bind() -> None:
    res = resolve_hqp(
        [Level(np.eye(2), [-np.inf, -np.inf], [np.inf, np.inf]), Level(np.eye(2), [3.0, 4.0])]
    )
    np.testing.assert_allclose(res.x, [3.0, 4.0], atol=1e-12)
    assert res.levels[0].active.size == 0


def test_warm_start_gives_the_same_answer() -> None:
    ws = HQPWarmStart()
    for seed in range(50):
        problem = make_problem(seed, "infeasible")
        cold = resolve_hqp_cascade(problem.hqp_levels())
        for _ in range(2):  # the second call starts from the first one's active sets
            warm = resolve_hqp(problem.hqp_levels(), warm_start=ws)
            for a, b in zip(cold.levels, warm.levels):
                # The cascade's daqp runs stop their proximal loops near the optimum.
                assert abs(a.slack_norm - b.slack_norm) <= 1e-7 * (1.0 + a.slack_norm)
            np.testing.assert_allclose(warm.x, cold.x, atol=1e-7)


def test_warm_active_set_is_certified_in_one_solve() -> None:
    """A control loop's second tick on the same rows: one engine recursion, certified."""
    ws = HQPWarmStart()
    for seed in range(30):
        problem = make_problem(seed, "feasible")
        first = resolve_hqp(problem.hqp_levels(), warm_start=ws)
        if first.backend == "recursion" or ws.active is None:
            continue
        again = ws.active.solve(ws.active.A, 1)
        assert again == 1
        np.testing.assert_allclose(ws.active.y, first.x, atol=1e-12)


def test_degenerate_vertex_certifies() -> None:
    """More rows at a bound than directions: a vertex, its multipliers not unique.

    x_1 <= 1, 2 x_1 + x_2 <= 3 and x_2 <= 1 on top, then x = (1.2, 3): the answer (1, 1) has
    three active rows on R^2. The basic multipliers on the first two rows have a wrong sign
    (-3.8 on x_1 <= 1); the non-negative ones (0.2 on x_1 <= 1, 2 on x_2 <= 1) certify it
    (NNLS). Closed form and oracle.
    """
    J0 = np.array([[1.0, 0.0], [2.0, 1.0], [0.0, 1.0]])
    lo0, hi0 = np.full(3, -np.inf), np.array([1.0, 3.0, 1.0])
    J1, b1 = np.eye(2), np.array([1.2, 3.0])
    res = resolve_hqp([Level(J0, lo0, hi0), Level(J1, b1)])
    assert res.backend == FAST
    np.testing.assert_allclose(res.x, [1.0, 1.0], atol=1e-12)
    np.testing.assert_array_equal(res.levels[0].active, [0, 1, 2])
    np.testing.assert_allclose(res.levels[1].slack, [-0.2, -2.0], atol=1e-12)
    assert check_against_oracle(Problem([(J0, lo0, hi0), (J1, b1, b1)], None), res)


# --------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("levels", "message"),
    [
        ([], "non-empty"),
        ([Level(np.eye(2), [0.0, 1.0], [1.0, 0.5])], r"levels\[0\] row 1: lower > upper"),
        (
            [Level(np.eye(2), [0.0, 0.0]), Level(np.eye(2), [0.0, np.nan], [1.0, 1.0])],
            r"levels\[1\] lower\[1\] is NaN",
        ),
        ([Level(np.eye(2), [0.0, 0.0]), Level(np.eye(3), np.zeros(3))], r"levels\[1\] J"),
        ([Level(np.eye(2), [0.0, 0.0, 0.0])], r"levels\[0\] lower has 3 entries"),
        ([Level(np.eye(2), [0.0, 0.0], [1.0])], r"levels\[0\] upper has 1 entries"),
        ([Level([[1.0, 0.0], [1.0, np.nan]], [0.0, 0.0])], r"levels\[0\] J row 1 contains NaN"),
        ([Level(np.eye(2), [np.inf, 0.0], [np.inf, 1.0])], r"levels\[0\] row 0: lower is \+inf"),
        ([(np.eye(2), np.zeros(2))], r"levels\[0\] must be a Level"),
        ([Level(np.zeros((0, 2)), np.zeros(0))], r"levels\[0\] J has shape"),
    ],
)
def test_bad_input_names_level_and_row(levels: list[Level], message: str) -> None:
    with pytest.raises(TaskprioError, match=message):
        resolve_hqp(levels)


def test_bad_weight_and_regularization() -> None:
    lv = [Level(np.eye(2), [0.0, 1.0], [1.0, 2.0])]
    with pytest.raises(TaskprioError, match="weight"):
        resolve_hqp(lv, weight=-np.eye(2))
    with pytest.raises(TaskprioError, match="regularization"):
        resolve_hqp(lv, regularization=-1.0)


def test_stacked_rows_give_the_same_answer() -> None:
    """resolve_hqp_stacked on one buffer (the warm start's, filled in place) = resolve_hqp."""
    ws = HQPWarmStart()
    for seed in range(40):
        problem = make_problem(seed, "infeasible")
        want = resolve_hqp(problem.hqp_levels())
        sizes = [J.shape[0] for J, _, _ in problem.levels]
        J, lo, hi = ws.rows(sizes, problem.levels[0][0].shape[1])
        J[:] = np.vstack([J for J, _, _ in problem.levels])
        lo[:] = np.concatenate([lo for _, lo, _ in problem.levels])
        hi[:] = np.concatenate([hi for _, _, hi in problem.levels])
        got = resolve_hqp_stacked(J, lo, hi, sizes, warm_start=ws)
        assert got.backend == want.backend or "recursion" not in (got.backend, want.backend)
        np.testing.assert_allclose(got.x, want.x, atol=1e-9)
        for a, b in zip(got.levels, want.levels):
            np.testing.assert_allclose(a.slack, b.slack, atol=1e-9)
            np.testing.assert_array_equal(a.active, b.active)


def test_stacked_rows_bad_input() -> None:
    with pytest.raises(TaskprioError, match=r"levels\[1\] row 0: lower > upper"):
        resolve_hqp_stacked(np.eye(3), np.array([0.0, 2.0, 0.0]), np.array([1.0, 1.0, 1.0]), [1, 2])
    with pytest.raises(TaskprioError, match="do not stack"):
        resolve_hqp_stacked(np.eye(3), np.zeros(3), np.ones(3), [1, 1])
