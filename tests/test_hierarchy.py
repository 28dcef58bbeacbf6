r"""Independent tests of the pure-numeric resolvers ``resolve_velocity`` / ``resolve_acceleration``.

Every expected value is computed here, never by the code under test:

- lexicographic (sequential) least squares on an orthonormal null-space basis
  (:func:`lexicographic`): at level k, :math:`y = (J_k Z)^+ (b_k - J_k x)`,
  :math:`x \mathrel{+}= Z y`, :math:`Z \leftarrow Z\,\mathrm{null}(J_k Z)`, with SVDs
  from :mod:`scipy.linalg`;
- closed forms: the notes' Eq. 15 (two levels), Eq. 16 (singularity-robust form), appendix A.2
  (minimum-W-norm solution), the damped-least-squares inverse
  :math:`J^T (J J^T + \lambda^2 I)^{-1}`;
- KKT systems for the weighted hierarchy.

Numerical rank in the references: a singular value counts as zero below
:data:`REF_RANK_TOL` :math:`\|J_k\|_F`, per level (a relative threshold on a projected Jacobian
made only of round-off would invert noise). The resolver uses its own threshold (1e-10); both
give the same verdict on generic data and on exactly degenerate data (zero, duplicated,
low-rank rows), which is all the tests feed them.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
import scipy.linalg as sla
from hypothesis import given, settings
from hypothesis import strategies as st

from taskprio.errors import TaskprioError
from taskprio.hierarchy import resolve_acceleration, resolve_velocity
from taskprio.inverses import Damped, LowIsotropic, Pinv, VariableDamping

#: Per-level relative threshold of the reference computations (see the module docstring).
REF_RANK_TOL = 1e-9

#: Hypothesis settings of the property tests: reproducible, modest, no deadline (shared CI box).
PROPERTY = settings(derandomize=True, max_examples=200, deadline=None)

METHODS = ("nakamura", "chiaverini")
#: Method x projector pairs the resolvers accept (nakamura refuses the damped projector).
VALID_COMBINATIONS = [("nakamura", "exact"), ("chiaverini", "exact"), ("chiaverini", "damped")]


# --------------------------------------------------------------------------------------------
# Independent reference computations
# --------------------------------------------------------------------------------------------


def _level_tol(J: np.ndarray) -> float:
    return REF_RANK_TOL * max(float(np.linalg.norm(J)), np.finfo(float).tiny)


def pinv_abs(A: np.ndarray, tol: float) -> np.ndarray:
    """Moore-Penrose inverse with an absolute singular-value threshold."""
    if A.size == 0:
        return np.zeros((A.shape[1], A.shape[0]))
    return sla.pinv(A, atol=tol, rtol=0.0)


def null_abs(A: np.ndarray, tol: float) -> np.ndarray:
    """Orthonormal basis of the null space of A, singular values <= tol counting as zero."""
    if A.shape[1] == 0:
        return np.zeros((0, 0))
    if A.size == 0:
        return np.eye(A.shape[1])
    smax = float(sla.svdvals(A)[0])
    if smax <= tol:
        return np.eye(A.shape[1])
    return sla.null_space(A, rcond=tol / smax)


def lexicographic(levels):
    """Sequential minimum-norm least squares; returns (x after each level, Z before each level)."""
    n = np.asarray(levels[0][0]).shape[1]
    x = np.zeros(n)
    Z = np.eye(n)
    xs, Zs = [], []
    for J, b in levels:
        J = np.asarray(J, float)
        tol = _level_tol(J)
        Zs.append(Z)
        A = J @ Z
        x = x + Z @ (pinv_abs(A, tol) @ (np.asarray(b, float) - J @ x))
        Z = Z @ null_abs(A, tol)
        xs.append(x.copy())
    return xs, Zs


def dls_closed_form(J: np.ndarray, lam: float) -> np.ndarray:
    r""":math:`J^T (J J^T + \lambda^2 I)^{-1}` (notes Eq. 20 in closed form)."""
    return J.T @ np.linalg.inv(J @ J.T + lam**2 * np.eye(J.shape[0]))


def vd_lambda_sq(sigma: float, eps: float, lambda_max: float) -> float:
    """Chiaverini's variable damping law (squared ratio; the notes' Eq. 21 with its slip fixed)."""
    return (1.0 - (sigma / eps) ** 2) * lambda_max**2 if sigma < eps else 0.0


def vd_gain_bound(eps: float, lambda_max: float) -> float:
    r"""Sharp bound of :math:`\|J^\circ b\| / \|b\|` for Chiaverini's variable damping.

    The filter is :math:`f(\sigma) = 1/\sigma` for :math:`\sigma \ge \epsilon` (at most
    :math:`1/\epsilon`) and, below, :math:`g(\sigma) = \sigma / (\lambda_{max}^2 + c \sigma^2)` with
    :math:`c = 1 - \lambda_{max}^2/\epsilon^2`. If :math:`\lambda_{max} \ge \epsilon/\sqrt 2`,
    g increases on :math:`[0, \epsilon]` and the bound is :math:`g(\epsilon) = 1/\epsilon`.
    Otherwise g peaks inside, at :math:`\sigma^* = \lambda_{max}/\sqrt c < \epsilon`, with
    :math:`g(\sigma^*) = 1/(2 \lambda_{max} \sqrt c) = \epsilon / (2 \lambda_{max}
    \sqrt{\epsilon^2 - \lambda_{max}^2})`, which is larger than both :math:`1/\epsilon` and
    :math:`1/(2\lambda_{max})`: "max(1/eps, 1/(2 lambda_max))" is not a bound then. The
    damping is set by the smallest singular value and applied to all; a larger
    :math:`\sigma_i` with :math:`\lambda(\sigma_m) \ge \sigma_i \ge \sigma_m`
    gets at most :math:`1/(2\lambda) \le 1/(2\sigma_m)` with the worst case at
    :math:`\lambda(\sigma_m) = \sigma_m`, which is below the bound above, so the bound holds for
    any number of directions.
    """
    if lambda_max >= eps / np.sqrt(2.0):
        return 1.0 / eps
    return eps / (2.0 * lambda_max * np.sqrt(eps**2 - lambda_max**2))


def vd_peak_sigma(eps: float, lambda_max: float) -> float:
    """Where the variable-damping gain peaks when lambda_max < eps / sqrt(2)."""
    return lambda_max * eps / np.sqrt(eps**2 - lambda_max**2)


def product_projector_recursion(levels):
    """Nakamura's recursion with the product of single-level projectors N_1 N_2 ... (wrong)."""
    n = levels[0][0].shape[1]
    x = np.zeros(n)
    P = np.eye(n)
    for J, b in levels:
        x = x + np.linalg.pinv(J @ P) @ (b - J @ x)
        P = P @ (np.eye(n) - np.linalg.pinv(J) @ J)
    return x


def min_wnorm(A: np.ndarray, c: np.ndarray, W: np.ndarray) -> np.ndarray:
    """argmin x^T W x s.t. A x = c (c consistent, A of any rank), by the KKT system."""
    n = W.shape[0]
    m = A.shape[0]
    K = np.block([[2.0 * W, A.T], [A, np.zeros((m, m))]])
    rhs = np.concatenate([np.zeros(n), c])
    sol = np.linalg.lstsq(K, rhs, rcond=None)[0]
    return sol[:n]


def random_spd(rng: np.random.Generator, n: int, cond: float = 30.0) -> np.ndarray:
    Q = np.linalg.qr(rng.standard_normal((n, n)))[0]
    return Q @ np.diag(np.geomspace(1.0, cond, n)) @ Q.T


def prefixes(levels, **kw):
    """x_k of the resolver for each prefix levels[:k+1] (the per-level increments' partial sums)."""
    out = []
    inverse = kw.pop("inverse", "pinv")
    for k in range(len(levels)):
        inv_k = list(inverse[: k + 1]) if isinstance(inverse, list) else inverse
        out.append(resolve_velocity(levels[: k + 1], inverse=inv_k, **kw).qdot)
    return out


def scale_of(x: np.ndarray) -> float:
    return 1.0 + float(np.linalg.norm(x))


# --------------------------------------------------------------------------------------------
# Random stacks (hypothesis draws the structure and a seed; numpy draws the numbers)
# --------------------------------------------------------------------------------------------

KINDS = ("random", "random", "lowrank", "zero", "zero_row", "duplicate", "partly_duplicate")


def _level(kind: str, m: int, n: int, rng: np.random.Generator, higher: list[np.ndarray]):
    if kind == "lowrank" and min(m, n) > 1:
        r = min(m, n) - 1
        return rng.standard_normal((m, r)) @ rng.standard_normal((r, n))
    if kind == "zero":
        return np.zeros((m, n))
    if kind == "zero_row":
        J = rng.standard_normal((m, n))
        J[rng.integers(m)] = 0.0
        return J
    if kind in ("duplicate", "partly_duplicate"):
        pool = np.vstack(higher) if higher else rng.standard_normal((1, n))
        J = rng.standard_normal((m, pool.shape[0])) @ pool  # rows in the higher row space
        if kind == "partly_duplicate":
            J[rng.integers(m)] = rng.standard_normal(n)
        return J
    return rng.standard_normal((m, n))


@st.composite
def stacks(draw, *, degenerate: bool = True, top_full_rank: bool = False, max_levels: int = 5):
    """A list of (J_k, b_k) with 1..max_levels levels on 2..7 joints, targets conflicting."""
    seed = draw(st.integers(0, 2**32 - 1))
    n = draw(st.integers(2, 7))
    count = draw(st.integers(1, max_levels))
    kinds = draw(
        st.lists(
            st.sampled_from(KINDS if degenerate else ("random",)), min_size=count, max_size=count
        )
    )
    rows = draw(st.lists(st.integers(1, n), min_size=count, max_size=count))
    if top_full_rank:
        kinds[0] = "random"
    rng = np.random.default_rng(seed)
    levels = []
    for kind, m in zip(kinds, rows):
        scale = 10.0 ** rng.uniform(-1.0, 1.0)
        J = scale * _level(kind, m, n, rng, [J for J, _ in levels])
        levels.append((J, scale * rng.standard_normal(m)))
    return levels


INVERSES_EXACT_PROJ = (
    pytest.param("pinv", id="pinv"),
    pytest.param(Damped(damping=0.1), id="damped"),
    pytest.param(VariableDamping(eps=0.3, lambda_max=0.2), id="vd"),
    pytest.param(LowIsotropic(eps=0.3, lambda_max=0.2, beta=0.01), id="lowiso"),
)


# --------------------------------------------------------------------------------------------
# 1. The top level is exact
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", METHODS)
@PROPERTY
@given(levels=stacks(top_full_rank=True))
def test_top_level_exact_whatever_the_lower_levels(method, levels):
    J1, b1 = levels[0]
    qdot = resolve_velocity(levels, method=method).qdot
    assert np.all(np.isfinite(qdot))
    # J1 is Gaussian with m1 <= n, hence full row rank: the top level is met exactly.
    np.testing.assert_allclose(J1 @ qdot, b1, atol=1e-9 * np.linalg.norm(J1) * scale_of(qdot))


def test_top_level_exact_against_five_conflicting_levels():
    rng = np.random.default_rng(1)
    n = 6
    J1, b1 = rng.standard_normal((3, n)), rng.standard_normal(3)
    # Every lower level asks for the opposite of the top one, with 100x the gain, plus a posture.
    levels = [(J1, b1)]
    levels += [(J1[[k]] * 100.0, -b1[[k]] * 1e4) for k in range(3)]
    levels.append((np.eye(n), 1e3 * rng.standard_normal(n)))
    for method in METHODS:
        qdot = resolve_velocity(levels, method=method).qdot
        np.testing.assert_allclose(J1 @ qdot, b1, atol=1e-10 * scale_of(qdot))


# --------------------------------------------------------------------------------------------
# 2. Lower levels never disturb higher ones (exact projectors)
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("inverse", INVERSES_EXACT_PROJ)
@pytest.mark.parametrize("method", METHODS)
@PROPERTY
@given(levels=stacks())
def test_lower_levels_do_not_disturb_higher_ones(method, inverse, levels):
    xs = prefixes(levels, method=method, inverse=inverse, projector="exact")
    steps = [xs[0]] + [xs[k] - xs[k - 1] for k in range(1, len(xs))]
    for k in range(1, len(levels)):
        for i in range(k):
            Ji = levels[i][0]
            bound = 1e-9 * max(np.linalg.norm(Ji), 1e-300) * scale_of(steps[k])
            assert np.linalg.norm(Ji @ steps[k]) <= bound, (i, k)


def test_prefixes_are_the_recursion_states():
    """The last prefix is the full solution (so prefixes are a valid way to get increments)."""
    rng = np.random.default_rng(2)
    levels = [(rng.standard_normal((m, 5)), rng.standard_normal(m)) for m in (2, 2, 3)]
    for method in METHODS:
        xs = prefixes(levels, method=method)
        np.testing.assert_array_equal(xs[-1], resolve_velocity(levels, method=method).qdot)


# --------------------------------------------------------------------------------------------
# 3. nakamura == lexicographic least squares; the product of projectors is not
# --------------------------------------------------------------------------------------------


@PROPERTY
@given(levels=stacks())
def test_nakamura_equals_lexicographic_least_squares(levels):
    """Feasible and infeasible, generic and degenerate stacks: same x and same per-level x_k."""
    xs_ref, _ = lexicographic(levels)
    xs = prefixes(levels, method="nakamura")
    for x, x_ref in zip(xs, xs_ref):
        np.testing.assert_allclose(x, x_ref, atol=1e-8 * scale_of(x_ref))


@PROPERTY
@given(levels=stacks())
def test_nakamura_residuals_are_lexicographically_optimal(levels):
    """Each level's residual is orthogonal to every motion the higher levels leave free."""
    x = resolve_velocity(levels).qdot
    _, Zs = lexicographic(levels)
    for (J, b), Z in zip(levels, Zs):
        grad = Z.T @ J.T @ (J @ x - b)  # gradient of 1/2 ||J x - b||^2 in the free directions
        assert np.linalg.norm(grad) <= 1e-8 * np.linalg.norm(J) * scale_of(x) * scale_of(b)


def test_two_levels_match_eq_15_closed_form():
    rng = np.random.default_rng(3)
    for m1, m2, n in [(2, 2, 5), (3, 3, 4), (2, 4, 4), (1, 1, 3)]:  # feasible and infeasible
        J1, J2 = rng.standard_normal((m1, n)), rng.standard_normal((m2, n))
        b1, b2 = rng.standard_normal(m1), rng.standard_normal(m2)
        J1p = np.linalg.pinv(J1)
        N1 = np.eye(n) - J1p @ J1
        # rcond: J2 N1 has round-off singular values when level 2 has more rows than DOF left.
        expected = J1p @ b1 + np.linalg.pinv(J2 @ N1, rcond=1e-9) @ (b2 - J2 @ J1p @ b1)
        got = resolve_velocity([(J1, b1), (J2, b2)], method="nakamura").qdot
        np.testing.assert_allclose(got, expected, atol=1e-10 * scale_of(expected))


NON_ORTHOGONAL = [
    (np.array([[1.0, 0.0, 0.0]]), np.array([1.0])),
    (np.array([[1.0, 1.0, 0.0]]) / np.sqrt(2.0), np.array([2.0])),
    (np.array([[0.0, 1.0, 0.0]]), np.array([5.0])),
]


def test_product_of_single_level_projectors_differs():
    r"""Three non-orthogonal levels on 3 joints: the stacked projector of [J1; J2] is
    :math:`e_3 e_3^T`, so level 3 (:math:`\dot q_2`) has no freedom left and must not move;
    :math:`N_1 N_2` is not a projector, :math:`J_3 N_1 N_2 = [-1/2, 1/2, 0] \ne 0`, and the
    product recursion lets level 3 undo levels 1 and 2."""
    levels = NON_ORTHOGONAL
    got = resolve_velocity(levels, method="nakamura").qdot
    ref = lexicographic(levels)[0][-1]
    wrong = product_projector_recursion(levels)

    np.testing.assert_allclose(got, ref, atol=1e-12)
    # Levels 1 and 2 are met exactly by the stacked-projector recursion ...
    np.testing.assert_allclose(got, [1.0, 2.0 * np.sqrt(2.0) - 1.0, 0.0], atol=1e-12)
    # ... while the product of projectors drifts from the solution and breaks level 1.
    assert np.linalg.norm(wrong - got) > 0.5
    J1, b1 = levels[0]
    assert abs((J1 @ wrong - b1).item()) > 0.5


def test_product_of_projectors_is_harmless_on_orthogonal_levels():
    """Control case: with orthogonal levels N_1 N_2 is the stacked projector, no difference."""
    rng = np.random.default_rng(4)
    Q = np.linalg.qr(rng.standard_normal((6, 6)))[0]
    levels = [
        (rng.standard_normal((2, 2)) @ Q[:, a:b].T, rng.standard_normal(2))
        for a, b in [(0, 2), (2, 4), (4, 6)]
    ]
    got = resolve_velocity(levels, method="nakamura").qdot
    np.testing.assert_allclose(got, product_projector_recursion(levels), atol=1e-10)


# --------------------------------------------------------------------------------------------
# 4. Algorithmic singularity: nakamura + pinv blows up, chiaverini and variable damping do not
# --------------------------------------------------------------------------------------------


def singular_pair(angle: float, rng_seed: int = 5):
    r"""Two levels on 5 joints whose rows align as angle -> 0.

    :math:`J_2 = \cos a\, u^T + \sin a\, w^T` with u in the row space of J_1 and w orthogonal to
    it, so :math:`\sigma(J_2 N_1) = \sin a`. The targets conflict in the limit:
    :math:`b_2 = u^T x_1 + 1` with :math:`x_1 = J_1^+ b_1`, so :math:`r_2 = b_2 - J_2 x_1 \to 1`.
    """
    rng = np.random.default_rng(rng_seed)
    J1 = rng.standard_normal((2, 5))
    b1 = rng.standard_normal(2)
    Q = np.linalg.qr(J1.T, mode="complete")[0]  # Q[:, :2] spans row(J1), Q[:, 2:] its complement
    u, w = Q[:, 0], Q[:, 2]
    x1 = np.linalg.pinv(J1) @ b1
    J2 = (np.cos(angle) * u + np.sin(angle) * w)[None, :]
    b2 = np.array([u @ x1 + 1.0])
    return [(J1, b1), (J2, b2)], x1, w


SIGMAS = np.geomspace(1e-1, 1e-7, 13)


def test_nakamura_pinv_blows_up_as_one_over_sigma():
    for sigma in SIGMAS:
        a = np.arcsin(sigma)
        levels, x1, w = singular_pair(a)
        res = resolve_velocity(levels, method="nakamura", inverse="pinv")
        r2 = float(levels[1][1][0] - levels[1][0][0] @ x1)
        # Closed form: (J2 N1)^+ = w / sin(a), so qdot = x1 + (r2 / sigma) w.
        np.testing.assert_allclose(res.qdot, x1 + (r2 / sigma) * w, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(res.levels[1].sigma_min, sigma, rtol=1e-6)
        assert np.linalg.norm(res.qdot) * sigma == pytest.approx(abs(r2), rel=1e-3, abs=sigma)
    # 1/sigma growth: a million times larger at sigma = 1e-7 than at 1e-1.
    speeds = [
        np.linalg.norm(resolve_velocity(singular_pair(np.arcsin(s))[0]).qdot)
        for s in SIGMAS[[0, -1]]
    ]
    assert speeds[1] / speeds[0] > 0.5e6


def test_chiaverini_pinv_stays_bounded_through_the_singularity():
    angles = np.concatenate([np.arcsin(SIGMAS), [0.0], -np.arcsin(SIGMAS)])
    for a in angles:
        levels, _, _ = singular_pair(a)
        (J1, b1), (J2, b2) = levels
        qdot = resolve_velocity(levels, method="chiaverini", inverse="pinv").qdot
        # Eq. 16: ||J1^+ b1 + N1 J2^+ b2|| <= ||b1|| / sigma_min(J1) + ||b2|| / sigma_min(J2).
        bound = np.linalg.norm(b1) / sla.svdvals(J1)[-1] + np.linalg.norm(b2) / sla.svdvals(J2)[-1]
        assert np.all(np.isfinite(qdot))
        assert np.linalg.norm(qdot) <= bound * (1 + 1e-12)
        J1p = np.linalg.pinv(J1)
        expected = J1p @ b1 + (np.eye(5) - J1p @ J1) @ np.linalg.pinv(J2) @ b2
        np.testing.assert_allclose(qdot, expected, atol=1e-10)


@pytest.mark.parametrize(("eps", "lambda_max"), [(0.1, 0.05), (0.1, 0.2), (0.05, 0.01)])
def test_nakamura_variable_damping_stays_bounded_by_the_derived_bound(eps, lambda_max):
    policy = VariableDamping(eps=eps, lambda_max=lambda_max)
    B = vd_gain_bound(eps, lambda_max)
    sig = np.concatenate([SIGMAS, [vd_peak_sigma(eps, lambda_max)] if lambda_max < eps else []])
    angles = np.concatenate([np.arcsin(sig), [0.0], -np.arcsin(sig)])
    gains = []
    for a in angles:
        levels, x1, _ = singular_pair(a)
        res = resolve_velocity(levels, method="nakamura", inverse=policy)
        # Level 1 is well conditioned (sigma_min(J1) > eps): exact, so x_1 is the pinv one.
        assert sla.svdvals(levels[0][0])[-1] > eps
        step = res.qdot - x1
        r2 = float(levels[1][1][0] - levels[1][0][0] @ x1)
        assert np.all(np.isfinite(res.qdot))
        assert np.linalg.norm(step) <= B * abs(r2) * (1 + 1e-9)
        gains.append(np.linalg.norm(step) / abs(r2))
        # Closed form of the damped step along w.
        s = abs(np.sin(a))
        lam2 = vd_lambda_sq(s, eps, lambda_max)
        assert np.linalg.norm(step) == pytest.approx(
            abs(r2) * s / (s * s + lam2), rel=1e-6, abs=1e-12
        )
    # The bound is sharp: attained near sigma* (or at sigma = eps when lambda_max >= eps/sqrt2).
    if lambda_max < eps / np.sqrt(2):
        assert max(gains) == pytest.approx(B, rel=1e-6)
        assert max(gains) > max(1 / eps, 1 / (2 * lambda_max)) * 1.01


@pytest.mark.parametrize(("eps", "lambda_max"), [(1.0, 0.5), (0.1, 0.03), (0.2, 0.14)])
def test_variable_damping_max_inv_eps_inv_2lambda_is_not_a_bound(eps, lambda_max):
    r"""``max(1/eps, 1/(2 lambda_max))`` (a first VariableDamping docstring) is not a bound when
    :math:`\lambda_{max} < \epsilon/\sqrt 2`: at :math:`\sigma^*` the gain is
    :math:`\epsilon/(2\lambda_{max}\sqrt{\epsilon^2-\lambda_{max}^2})` (e.g. 1.1547 for eps=1,
    lambda_max=0.5, against 1.0)."""
    s_star = vd_peak_sigma(eps, lambda_max)
    J = np.array([[1.0, 0.0, 0.0], [0.0, s_star, 0.0]])
    qdot = resolve_velocity(
        [(J, np.array([0.0, 1.0]))], inverse=VariableDamping(eps=eps, lambda_max=lambda_max)
    ).qdot
    gain = float(np.linalg.norm(qdot))
    assert gain == pytest.approx(vd_gain_bound(eps, lambda_max), rel=1e-9)
    assert gain > max(1.0 / eps, 1.0 / (2.0 * lambda_max))


@pytest.mark.parametrize(("eps", "lambda_max"), [(0.1, 0.05), (0.1, 0.2), (1.0, 0.5)])
@PROPERTY
@given(
    seed=st.integers(0, 2**32 - 1),
    m=st.integers(1, 5),
    n=st.integers(1, 6),
    log_s=st.lists(st.floats(-8, 1), min_size=5, max_size=5),
)
def test_variable_damping_gain_bound_any_spectrum(eps, lambda_max, seed, m, n, log_s):
    """||J° b|| <= B(eps, lambda_max) ||b|| for any J (several small singular values too)."""
    rng = np.random.default_rng(seed)
    k = min(m, n)
    U = np.linalg.qr(rng.standard_normal((m, m)))[0][:, :k]
    V = np.linalg.qr(rng.standard_normal((n, n)))[0][:, :k]
    J = U @ np.diag(10.0 ** np.asarray(log_s[:k])) @ V.T
    b = rng.standard_normal(m)
    qdot = resolve_velocity([(J, b)], inverse=VariableDamping(eps=eps, lambda_max=lambda_max)).qdot
    assert np.linalg.norm(qdot) <= vd_gain_bound(eps, lambda_max) * np.linalg.norm(b) * (1 + 1e-9)


# --------------------------------------------------------------------------------------------
# 5. Orthogonal levels: the two methods agree
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("inverse", INVERSES_EXACT_PROJ)
@PROPERTY
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 8), data=st.data())
def test_orthogonal_levels_methods_agree(inverse, seed, n, data):
    rng = np.random.default_rng(seed)
    Q = np.linalg.qr(rng.standard_normal((n, n)))[0]
    cuts = sorted(data.draw(st.lists(st.integers(1, n - 1), max_size=4, unique=True)))
    blocks = [Q[:, a:b] for a, b in zip([0, *cuts], [*cuts, n])]
    levels = []
    for B in blocks:
        m = data.draw(st.integers(1, B.shape[1] + 1))  # may exceed the block: infeasible level
        levels.append((rng.standard_normal((m, B.shape[1])) @ B.T, rng.standard_normal(m)))
    xn = resolve_velocity(levels, method="nakamura", inverse=inverse).qdot
    xc = resolve_velocity(levels, method="chiaverini", inverse=inverse).qdot
    np.testing.assert_allclose(xn, xc, atol=1e-8 * scale_of(xc))
    if inverse == "pinv":  # and both are the sum of the levels' own solutions
        expected = sum(np.linalg.pinv(J) @ b for J, b in levels)
        np.testing.assert_allclose(xn, expected, atol=1e-8 * scale_of(expected))


def test_non_orthogonal_levels_methods_differ():
    """Control case: the agreement above is not trivial."""
    xn = resolve_velocity(NON_ORTHOGONAL[:2], method="nakamura").qdot
    xc = resolve_velocity(NON_ORTHOGONAL[:2], method="chiaverini").qdot
    assert np.linalg.norm(xn - xc) > 0.1


@PROPERTY
@given(levels=stacks())
def test_chiaverini_matches_eq_16_generalized(levels):
    r""":math:`x = \sum_k N_{k-1} J_k^+ b_k`, N from the reference null-space bases."""
    _, Zs = lexicographic(levels)
    expected = sum(Z @ Z.T @ pinv_abs(J, _level_tol(J)) @ b for (J, b), Z in zip(levels, Zs))
    got = resolve_velocity(levels, method="chiaverini").qdot
    np.testing.assert_allclose(got, expected, atol=1e-8 * scale_of(expected))


def test_chiaverini_damped_matches_closed_form():
    rng = np.random.default_rng(6)
    lam = 0.3
    levels = [(rng.standard_normal((m, 6)), rng.standard_normal(m)) for m in (2, 3, 6)]
    _, Zs = lexicographic(levels)
    expected = sum(Z @ Z.T @ dls_closed_form(J, lam) @ b for (J, b), Z in zip(levels, Zs))
    got = resolve_velocity(levels, method="chiaverini", inverse=Damped(damping=lam)).qdot
    np.testing.assert_allclose(got, expected, atol=1e-10)


# --------------------------------------------------------------------------------------------
# 6. projector="damped": how much it leaks
# --------------------------------------------------------------------------------------------


def test_damped_projector_leak_matches_docstring_formula():
    r"""Chiaverini form with a posture level (:math:`J_2 = I`, pinv): the lower contribution is
    :math:`N_1 y`, :math:`y = b_2`, and it leaks into level 1 by exactly
    :math:`U \mathrm{diag}(\sigma_i\lambda^2/(\sigma_i^2+\lambda^2)) V^T y`, at most
    :math:`(\lambda/2)\|y\|`, attained when :math:`\sigma = \lambda`."""
    rng = np.random.default_rng(7)
    n, lam = 5, 0.2
    U = np.linalg.qr(rng.standard_normal((2, 2)))[0]
    V = np.linalg.qr(rng.standard_normal((n, n)))[0][:, :2]
    sig = np.array([1.5, lam])  # the second direction sits at the worst case sigma = lambda
    J1 = U @ np.diag(sig) @ V.T
    b1 = rng.standard_normal(2)
    inv = [Damped(damping=lam), Pinv()]
    for y in [rng.standard_normal(n), V[:, 1]]:
        x2 = resolve_velocity(
            [(J1, b1), (np.eye(n), y)], method="chiaverini", inverse=inv, projector="damped"
        ).qdot
        x1 = resolve_velocity([(J1, b1)], inverse=[Damped(damping=lam)]).qdot
        np.testing.assert_allclose(x1, dls_closed_form(J1, lam) @ b1, atol=1e-12)
        leak = J1 @ (x2 - x1)
        np.testing.assert_allclose(
            leak, U @ np.diag(sig * lam**2 / (sig**2 + lam**2)) @ V.T @ y, atol=1e-12
        )
        assert np.linalg.norm(leak) <= lam / 2 * np.linalg.norm(y) * (1 + 1e-12)
    assert np.linalg.norm(leak) == pytest.approx(lam / 2, rel=1e-9)  # y = v_2: the bound is tight


def _posture_case(lam: float, lower: str = "pinv"):
    rng = np.random.default_rng(8)
    n = 4
    J1, b1 = rng.standard_normal((2, n)), rng.standard_normal(2)
    y = rng.standard_normal(n)
    low = Pinv() if lower == "pinv" else Damped(damping=lam)
    return [(J1, b1), (np.eye(n), y)], [Damped(damping=lam), low]


@pytest.mark.parametrize("lam", [0.3, 0.1, 1e-2, 1e-3])
@pytest.mark.parametrize("method", ["chiaverini"])
def test_damped_projector_leak_bounded_by_lambda_over_two(method, lam):
    r"""The docstring's promise read as a property of the resolver: level 2 (a posture, pinv,
    asking for :math:`y` on its own) moves level 1 by at most
    :math:`(\lambda/2)\|y\|` with :math:`y = J_2^+ (b_2 - J_2 x_1)` its unprojected request.
    With the chiaverini form :math:`y = J_2^+ b_2` is exactly the docstring's y."""
    levels, inv = _posture_case(lam)
    (J1, _), (J2, b2) = levels
    x1 = resolve_velocity(levels[:1], method=method, inverse=inv[:1]).qdot
    x2 = resolve_velocity(levels, method=method, inverse=inv, projector="damped").qdot
    y = b2 if method == "chiaverini" else b2 - J2 @ x1
    leak = np.linalg.norm(J1 @ (x2 - x1))
    assert leak <= lam / 2 * np.linalg.norm(y) * (1 + 1e-9), (leak, lam / 2 * np.linalg.norm(y))


def test_nakamura_rejects_the_damped_projector():
    """In Nakamura's recursion a damped projector keeps directions of order lambda^2 that the
    next inverse amplifies (level 1 moved by 5.6e3 at lambda = 0.1 in the posture case):
    the combination is refused with the documented message."""
    levels, inv = _posture_case(0.1)
    for resolve in (resolve_velocity, resolve_acceleration):
        with pytest.raises(TaskprioError, match="projector 'damped' is defined for method"):
            resolve(levels, method="nakamura", inverse=inv, projector="damped")


@pytest.mark.parametrize("lower", ["pinv", "damped"])
@pytest.mark.parametrize("method", ["chiaverini"])
def test_damped_projector_tends_to_exact_as_damping_vanishes(method, lower):
    """Damping lambda -> 0 must give back the exact hierarchy (continuity in lambda); the lower
    level inverted with pinv or with the same damping."""
    for lam in [1e-1, 1e-2, 1e-3, 1e-4]:
        levels, inv = _posture_case(lam, lower)
        xd = resolve_velocity(levels, method=method, inverse=inv, projector="damped").qdot
        xe = resolve_velocity(levels, method=method, inverse=inv, projector="exact").qdot
        assert np.linalg.norm(xd - xe) <= 10.0 * lam * scale_of(xe), (lam, xd, xe)


# --------------------------------------------------------------------------------------------
# 7. Weighted hierarchy (acceleration level, W e.g. the mass matrix)
# --------------------------------------------------------------------------------------------


def test_weighted_feasible_matches_appendix_a2():
    r"""Feasible stack: the strict hierarchy is the minimum-W-norm solution of the whole stack,
    :math:`x = W^{-1} S^T (S W^{-1} S^T)^{-1} b` (appendix A.2), and each increment solves
    :math:`\min \Delta^T W \Delta` s.t. :math:`J_i \Delta = 0\ (i<k)`,
    :math:`J_k \Delta = b_k - J_k x_{k-1}` (KKT)."""
    rng = np.random.default_rng(9)
    n = 7
    W = random_spd(rng, n)
    levels = [(rng.standard_normal((m, n)), rng.standard_normal(m)) for m in (2, 3, 2)]
    S = np.vstack([J for J, _ in levels])
    bs = np.concatenate([b for _, b in levels])
    Wi = np.linalg.inv(W)
    expected = Wi @ S.T @ np.linalg.solve(S @ Wi @ S.T, bs)
    got = resolve_acceleration(levels, method="nakamura", weight=W).qddot
    np.testing.assert_allclose(got, expected, atol=1e-10 * scale_of(expected))
    x_prev = np.zeros(n)
    for k in range(len(levels)):
        xk = resolve_acceleration(levels[: k + 1], weight=W).qddot
        A = np.vstack([J for J, _ in levels[: k + 1]])
        c = np.concatenate(
            [np.zeros(A.shape[0] - levels[k][0].shape[0]), levels[k][1] - levels[k][0] @ x_prev]
        )
        np.testing.assert_allclose(xk - x_prev, min_wnorm(A, c, W), atol=1e-10)
        x_prev = xk


@PROPERTY
@given(levels=stacks(), wseed=st.integers(0, 2**32 - 1))
def test_weighted_is_min_wnorm_among_lexicographic_solutions(levels, wseed):
    """Any stack: the same task values as the unweighted hierarchy (they do not depend on the
    metric) and, among the x achieving them, the smallest x^T W x (KKT); increments W-orthogonal
    and free of the higher levels."""
    n = levels[0][0].shape[1]
    W = random_spd(np.random.default_rng(wseed), n)
    x_ref = lexicographic(levels)[0][-1]
    targets = [J @ x_ref for J, _ in levels]
    S = np.vstack([J for J, _ in levels])
    expected = min_wnorm(S, np.concatenate(targets), W)
    res = resolve_acceleration(levels, weight=W)
    tol = 1e-7 * scale_of(expected)
    np.testing.assert_allclose(res.qddot, expected, atol=tol)
    for (J, _), t in zip(levels, targets):
        np.testing.assert_allclose(J @ res.qddot, t, atol=tol * max(1.0, np.linalg.norm(J)))
    xs = [resolve_acceleration(levels[: k + 1], weight=W).qddot for k in range(len(levels))]
    steps = [xs[0]] + [xs[k] - xs[k - 1] for k in range(1, len(xs))]
    for k in range(len(steps)):
        for i in range(k):
            # J_i-free motion below level i, and W-orthogonal increments.
            Ji = levels[i][0]
            assert np.linalg.norm(Ji @ steps[k]) <= 1e-8 * (np.linalg.norm(Ji) + 1) * scale_of(
                steps[k]
            )
            wn = np.sqrt(steps[i] @ W @ steps[i] * (steps[k] @ W @ steps[k]))
            assert abs(steps[i] @ W @ steps[k]) <= 1e-8 * (wn + 1e-300) + 1e-12


def test_weighted_null_space_motion_is_w_orthogonal_to_w_inverse_jt():
    r"""Dynamic consistency: the level-2 increment is W-orthogonal to :math:`W^{-1} J_1^T` (the
    range the level-1 step lives in) and lies in :math:`W^{-1}[J_1; J_2]^T`."""
    rng = np.random.default_rng(10)
    n = 6
    W = random_spd(rng, n, cond=100.0)
    levels = [
        (rng.standard_normal((2, n)), rng.standard_normal(2)),
        (rng.standard_normal((3, n)), rng.standard_normal(3)),
    ]
    x1 = resolve_acceleration(levels[:1], weight=W).qddot
    step = resolve_acceleration(levels, weight=W).qddot - x1
    J1, J2 = levels[0][0], levels[1][0]
    np.testing.assert_allclose((np.linalg.solve(W, J1.T)).T @ W @ step, 0.0, atol=1e-10)
    S = np.vstack([J1, J2])
    coef = np.linalg.lstsq(np.linalg.solve(W, S.T), step, rcond=None)[0]
    np.testing.assert_allclose(np.linalg.solve(W, S.T) @ coef, step, atol=1e-10)
    # And x1 is W^{-1} J1^T (J1 W^{-1} J1^T)^{-1} b1.
    Wi = np.linalg.inv(W)
    np.testing.assert_allclose(
        x1, Wi @ J1.T @ np.linalg.solve(J1 @ Wi @ J1.T, levels[0][1]), atol=1e-10
    )


@pytest.mark.parametrize("resolver", ["velocity", "acceleration", "torque"])
def test_the_weight_is_factored_once_per_solve(monkeypatch, resolver):
    """One Cholesky factorisation of W (or M) per weighted solve, whichever LAPACK entry.

    The validation of the weight factors it; the solve then reuses that factor. The answer
    is still the W-weighted one: ``x^T W x`` minimal among the solutions of the stack,
    checked against the KKT system of the two levels (full row rank, so exact).
    """
    import taskprio._validation as validation
    import taskprio.hierarchy.solve as solve_module
    from taskprio.hierarchy import resolve_torque

    calls = []
    numpy_cholesky = np.linalg.cholesky
    scipy_potrf = solve_module.dpotrf

    def counted_numpy(a):
        calls.append("numpy")
        return numpy_cholesky(a)

    def counted_scipy(*args, **kwargs):
        calls.append("scipy")
        return scipy_potrf(*args, **kwargs)

    monkeypatch.setattr(validation.np.linalg, "cholesky", counted_numpy)
    monkeypatch.setattr(solve_module, "dpotrf", counted_scipy)
    rng = np.random.default_rng(12)
    n = 6
    W = random_spd(rng, n, cond=1e3)
    levels = [(rng.standard_normal((2, n)), rng.standard_normal(2)) for _ in range(2)]
    if resolver == "velocity":
        x = resolve_velocity(levels, weight=W).qdot
    elif resolver == "acceleration":
        x = resolve_acceleration(levels, weight=W).qddot
    else:
        x = resolve_torque(levels, mass_matrix=W, bias=np.zeros(n)).qddot
    assert len(calls) == 1, calls
    # min x^T W x subject to both levels (4 independent rows on 6 unknowns): KKT.
    S = np.vstack([J for J, _ in levels])
    b = np.concatenate([b for _, b in levels])
    kkt = np.block([[W, S.T], [S, np.zeros((4, 4))]])
    expected = np.linalg.solve(kkt, np.concatenate([np.zeros(n), b]))[:n]
    np.testing.assert_allclose(x, expected, rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize(("method", "projector"), VALID_COMBINATIONS)
def test_identity_weight_is_unweighted_and_acceleration_is_velocity(method, projector):
    rng = np.random.default_rng(11)
    levels = [(rng.standard_normal((m, 5)), rng.standard_normal(m)) for m in (2, 2, 3)]
    inv = VariableDamping(eps=0.5, lambda_max=0.3)
    kw = {"method": method, "inverse": inv, "projector": projector}
    plain = resolve_velocity(levels, **kw)
    np.testing.assert_allclose(
        resolve_velocity(levels, weight=np.eye(5), **kw).qdot, plain.qdot, atol=1e-13
    )
    acc = resolve_acceleration(levels, **kw)
    np.testing.assert_array_equal(acc.qddot, plain.qdot)
    for a, v in zip(acc.levels, plain.levels):
        np.testing.assert_array_equal(a.residual, v.residual)
        assert (a.sigma_min, a.damping) == (v.sigma_min, v.damping)


# --------------------------------------------------------------------------------------------
# 8. Per-level diagnostics
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", METHODS)
@PROPERTY
@given(levels=stacks())
def test_diagnostics_sigma_rank_damping_residual(method, levels):
    eps, lam_max = 0.5, 0.3
    res = resolve_velocity(
        levels, method=method, inverse=VariableDamping(eps=eps, lambda_max=lam_max)
    )
    _, Zs = lexicographic(levels)
    assert len(res.levels) == len(levels)
    for (J, b), Z, d in zip(levels, Zs, res.levels):
        tol = _level_tol(J)
        s = sla.svdvals(J @ Z @ Z.T)  # min(m_k, n) singular values of J_k N_{k-1}
        assert d.sigma_min == pytest.approx(s[-1], abs=tol)
        assert d.rank == int(np.count_nonzero(s > tol))
        s_law = s[-1] if method == "nakamura" else sla.svdvals(J)[-1]
        expected_lambda = np.sqrt(vd_lambda_sq(float(s_law), eps, lam_max))
        if abs(s_law - eps) > 1e-6 and s_law > tol:  # away from the law's kink and from zero
            assert d.damping == pytest.approx(expected_lambda, rel=1e-6, abs=1e-9)
        np.testing.assert_allclose(d.residual, J @ res.qdot - b, atol=1e-12 * scale_of(b))
        assert d.residual_norm == pytest.approx(np.linalg.norm(J @ res.qdot - b), abs=1e-12)


def test_diagnostics_lost_level_and_weighted_sigma():
    rng = np.random.default_rng(12)
    n = 5
    J1 = rng.standard_normal((3, n))
    levels = [
        (J1, rng.standard_normal(3)),
        (J1[:2] * 2.0, rng.standard_normal(2)),  # fully in the row space of level 1
        (rng.standard_normal((3, n)), rng.standard_normal(3)),
    ]  # 3 rows, 2 DOF left
    res = resolve_velocity(levels, inverse=VariableDamping(eps=0.1, lambda_max=0.2))
    assert res.levels[1].sigma_min == 0.0 and res.levels[1].rank == 0
    # Nothing of level 2 is inverted, so nothing is damped (the law at sigma_m = 0 would say 0.2).
    assert res.levels[1].damping == 0.0
    assert res.levels[2].sigma_min == 0.0 and res.levels[2].rank == 2
    # The lost direction is not the level's: the damping law reads the smallest singular value
    # of the two directions left (computed here on an explicit null-space basis).
    Z = sla.null_space(np.vstack([J1, J1[:2]]))
    kept = sla.svdvals(levels[2][0] @ Z)[-1]
    expected = 0.2**2 * (1 - (kept / 0.1) ** 2) if kept < 0.1 else 0.0
    assert res.levels[2].damping == pytest.approx(np.sqrt(expected))
    # Weighted: singular values of J_k W^{-1/2} projected on the null space of the higher
    # levels in the same metric (any square root of W gives the same values).
    W = random_spd(rng, n, cond=50.0)
    Wmh = np.real(sla.inv(sla.sqrtm(W)))
    wl = [(rng.standard_normal((2, n)), rng.standard_normal(2)) for _ in range(2)]
    res_w = resolve_acceleration(wl, weight=W)
    A1, A2 = wl[0][0] @ Wmh, wl[1][0] @ Wmh
    Z = sla.null_space(A1)
    assert res_w.levels[0].sigma_min == pytest.approx(sla.svdvals(A1)[-1], rel=1e-8)
    assert res_w.levels[1].sigma_min == pytest.approx(sla.svdvals(A2 @ Z)[-1], rel=1e-8)


# --------------------------------------------------------------------------------------------
# 9. Scale robustness
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("scales", [(1e-3, 1e3, 1.0), (1e3, 1e-3, 1e3), (1e-3, 1e3, 1e3)])
@pytest.mark.parametrize("method", METHODS)
def test_levels_of_very_different_scales(method, scales):
    """Scaling a level by c does not change its least-squares minimisers: same solution, top
    level exact relative to its own scale."""
    rng = np.random.default_rng(13)
    n = 7
    base = [(rng.standard_normal((m, n)), rng.standard_normal(m)) for m in (3, 2, 4)]
    scaled = [(c * J, c * b) for c, (J, b) in zip(scales, base)]
    x0 = resolve_velocity(base, method=method).qdot
    x = resolve_velocity(scaled, method=method).qdot
    np.testing.assert_allclose(x, x0, atol=1e-9 * scale_of(x0))
    J1, b1 = scaled[0]
    assert np.linalg.norm(J1 @ x - b1) <= 1e-10 * scales[0] * scale_of(x)
    if method == "nakamura":
        np.testing.assert_allclose(x, lexicographic(scaled)[0][-1], atol=1e-9 * scale_of(x0))


def test_rows_of_very_different_scales_within_the_top_level():
    rng = np.random.default_rng(14)
    n = 6
    J1 = rng.standard_normal((2, n)) * np.array([[1e-3], [1e3]])
    b1 = rng.standard_normal(2) * np.array([1e-3, 1e3])
    levels = [
        (J1, b1),
        (1e3 * rng.standard_normal((3, n)), 1e6 * rng.standard_normal(3)),
        (np.eye(n), rng.standard_normal(n)),
    ]
    for method in METHODS:
        x = resolve_velocity(levels, method=method).qdot
        np.testing.assert_allclose(J1 @ x, b1, rtol=1e-8)  # cond(J1) ~ 1e6


# --------------------------------------------------------------------------------------------
# 10. Bad input: clear errors; singular or infeasible input: never raises, never NaN
# --------------------------------------------------------------------------------------------

GOOD = (np.ones((2, 3)), np.zeros(2))

BAD_INPUT = [
    pytest.param([], {}, "levels must be a non-empty sequence of (J, b) pairs", id="empty"),
    pytest.param(
        np.zeros((1, 2, 3)), {}, "levels must be a non-empty sequence of (J, b) pairs", id="ndarray"
    ),
    pytest.param(
        [GOOD, (np.zeros((0, 3)), np.zeros(0))],
        {},
        "levels[1] has zero rows: drop inactive levels before resolving",
        id="zero-rows",
    ),
    pytest.param(
        [GOOD, (np.ones((2, 4)), np.zeros(2))],
        {},
        "levels[1] J must have 3 columns, got shape (2, 4)",
        id="columns",
    ),
    pytest.param(
        [(np.ones(3), np.zeros(1))], {}, "levels[0] J must be 2-D, got shape (3,)", id="1d-J"
    ),
    pytest.param(
        [(np.array([[1.0, np.nan, 0.0]]), [0.0])],
        {},
        "levels[0] J contains NaN or infinite entries",
        id="nan-J",
    ),
    pytest.param(
        [GOOD, (np.ones((1, 3)), [np.inf])],
        {},
        "levels[1] target contains NaN or infinite entries",
        id="inf-b",
    ),
    pytest.param(
        [(np.ones((2, 3)), np.zeros(3))],
        {},
        "levels[0] target must have length 2, got 3",
        id="target-length",
    ),
    pytest.param([GOOD, (np.ones((2, 3)),)], {}, "levels[1] must be a pair (J, b)", id="not-pair"),
    pytest.param(
        [GOOD],
        {"method": "siciliano"},
        "method 'siciliano' unknown; methods are: nakamura, chiaverini",
        id="method",
    ),
    pytest.param(
        [GOOD],
        {"projector": "approx"},
        "projector 'approx' unknown; projectors are: exact, damped",
        id="projector",
    ),
    pytest.param(
        [GOOD], {"inverse": "dls"}, "inverse 'dls' not understood: use 'pinv'", id="inverse"
    ),
    pytest.param(
        [GOOD, GOOD],
        {"inverse": ["pinv"]},
        "inverse has 1 entries for 2 levels",
        id="inverse-count",
    ),
    pytest.param(
        [GOOD],
        {"inverse": ["pinv", Pinv()]},
        "inverse has 2 entries for 1 levels",
        id="inverse-count-2",
    ),
    pytest.param([GOOD], {"weight": np.eye(4)}, "weight must have 3 columns", id="weight-shape"),
    pytest.param(
        [GOOD], {"weight": -np.eye(3)}, "weight must be positive definite", id="weight-not-pd"
    ),
    pytest.param(
        [GOOD], {"weight": np.triu(np.ones((3, 3)))}, "weight must be symmetric", id="weight-asym"
    ),
]


@pytest.mark.parametrize("resolve", [resolve_velocity, resolve_acceleration])
@pytest.mark.parametrize(("levels", "kwargs", "message"), BAD_INPUT)
def test_bad_input_raises_a_clear_error(resolve, levels, kwargs, message):
    with pytest.raises(TaskprioError, match=re.escape(message)):
        resolve(levels, **kwargs)
    with pytest.raises(ValueError):  # TaskprioError is a ValueError
        resolve(levels, **kwargs)


ALL_INVERSES = (
    "pinv",
    Pinv(),
    Damped(damping=0.0),
    Damped(damping=0.05),
    VariableDamping(eps=0.1, lambda_max=0.2),
    LowIsotropic(eps=0.1, lambda_max=0.2, beta=0.0),
    LowIsotropic(eps=0.1, lambda_max=0.2, beta=0.01),
)

DEGENERATE_STACKS = {
    "all-zero": [(np.zeros((2, 4)), np.ones(2)), (np.zeros((3, 4)), np.ones(3))],
    "duplicated-rows-conflicting": [
        (np.array([[1.0, 0, 0, 0], [1.0, 0, 0, 0]]), np.array([1.0, 3.0])),
        (np.array([[1.0, 0, 0, 0]]), np.array([-5.0])),
    ],
    "rank-0-rows": [
        (np.array([[0.0, 0, 0, 0], [0, 1.0, 0, 0]]), np.array([2.0, 1.0])),
        (np.zeros((1, 4)), np.array([7.0])),
        (np.eye(4), np.ones(4)),
    ],
    "over-determined": [(np.ones((6, 4)), np.arange(6.0)), (np.eye(4), np.ones(4))],
    "tiny": [(1e-300 * np.ones((1, 4)), np.ones(1)), (np.eye(4), np.ones(4))],
}


@pytest.mark.parametrize("name", list(DEGENERATE_STACKS))
def test_singular_stacks_never_raise_nor_nan(name):
    levels = DEGENERATE_STACKS[name]
    W = random_spd(np.random.default_rng(15), 4)
    for method, projector in VALID_COMBINATIONS:
        for inverse in ALL_INVERSES:
            for weight in (None, W):
                for resolve in (resolve_velocity, resolve_acceleration):
                    res = resolve(
                        levels, method=method, inverse=inverse, projector=projector, weight=weight
                    )
                    x = res.qdot if resolve is resolve_velocity else res.qddot
                    assert np.all(np.isfinite(x))
                    for d in res.levels:
                        assert np.isfinite(d.sigma_min) and np.isfinite(d.damping)
                        assert np.all(np.isfinite(d.residual))


def test_degenerate_stacks_exact_values():
    # All-zero Jacobians: nothing to do.
    res = resolve_velocity(DEGENERATE_STACKS["all-zero"])
    np.testing.assert_array_equal(res.qdot, 0.0)
    assert [d.sigma_min for d in res.levels] == [0.0, 0.0]
    # Duplicated rows asking 1 and 3: least squares gives 2; the lower level cannot move it.
    res = resolve_velocity(DEGENERATE_STACKS["duplicated-rows-conflicting"])
    np.testing.assert_allclose(res.qdot, [2.0, 0.0, 0.0, 0.0], atol=1e-14)
    np.testing.assert_allclose(res.levels[0].residual, [1.0, -1.0], atol=1e-14)
    # A zero row in the top level does not block the other row; the posture fills the rest.
    res = resolve_velocity(DEGENERATE_STACKS["rank-0-rows"])
    np.testing.assert_allclose(res.qdot, [1.0, 1.0, 1.0, 1.0], atol=1e-14)


@PROPERTY
@given(
    levels=stacks(),
    combination=st.sampled_from(VALID_COMBINATIONS),
    inverse=st.sampled_from(ALL_INVERSES),
    weighted=st.booleans(),
)
def test_random_degenerate_stacks_never_nan(levels, combination, inverse, weighted):
    method, projector = combination
    n = levels[0][0].shape[1]
    W = random_spd(np.random.default_rng(n), n) if weighted else None
    res = resolve_acceleration(
        levels, method=method, inverse=inverse, projector=projector, weight=W
    )
    assert np.all(np.isfinite(res.qddot))
    for (J, b), d in zip(levels, res.levels):
        assert np.isfinite(d.sigma_min) and np.isfinite(d.damping) and d.sigma_min >= 0.0
        np.testing.assert_allclose(
            d.residual, J @ res.qddot - b, atol=1e-12 * scale_of(J @ res.qddot) * scale_of(b)
        )
