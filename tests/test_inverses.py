r"""Generalized inverses against independent computations.

Every expected value comes from a formula evaluated here with numpy/scipy (normal equations,
explicit inverses, KKT systems, nullspace parametrizations, numpy's SVD), never from the
code under test. Tolerances scale with the condition number where round-off does.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given
from hypothesis import strategies as st

import taskprio as tp
from taskprio import inverses as inv
from taskprio.errors import TaskprioError

EPS = float(np.finfo(float).eps)


def norm(a: Any, ord: Any = None) -> float:
    """np.linalg.norm as a Python float."""
    return float(np.linalg.norm(a, ord))


SHAPES = [(1, 1), (1, 5), (3, 7), (6, 7), (6, 6), (7, 3), (9, 4), (2, 9)]


# ---------------------------------------------------------------------------- samplers
def random_matrix(rng: np.random.Generator, m: int, n: int) -> np.ndarray:
    return rng.normal(size=(m, n))


def low_rank(rng: np.random.Generator, m: int, n: int, r: int) -> np.ndarray:
    """Exact rank r (a product of thin factors)."""
    return rng.normal(size=(m, r)) @ rng.normal(size=(r, n))


def with_singular_values(rng: np.random.Generator, m: int, n: int, s: np.ndarray) -> np.ndarray:
    """U diag(s) V^T with random orthonormal U (m, k), V (n, k), k = len(s)."""
    k = len(s)
    u = np.linalg.qr(rng.normal(size=(m, k)))[0]
    v = np.linalg.qr(rng.normal(size=(n, k)))[0]
    return (u * s) @ v.T


def random_spd(rng: np.random.Generator, n: int, cond: float = 1e3) -> np.ndarray:
    q = np.linalg.qr(rng.normal(size=(n, n)))[0]
    return (q * np.geomspace(1.0, cond, n)) @ q.T


def assert_penrose(J: np.ndarray, X: np.ndarray, tol: float) -> None:
    """The four Penrose conditions, each relative to the size of its terms."""
    nj, nx = max(norm(J, 2), 1e-300), max(norm(X, 2), 1e-300)
    assert norm(J @ X @ J - J, 2) <= tol * nj
    assert norm(X @ J @ X - X, 2) <= tol * nx
    jx, xj = J @ X, X @ J
    assert norm(jx - jx.T, 2) <= tol * max(norm(jx, 2), 1.0)
    assert norm(xj - xj.T, 2) <= tol * max(norm(xj, 2), 1.0)


# ---------------------------------------------------------------------------- pinv
@given(
    m=st.integers(1, 9),
    n=st.integers(1, 9),
    deficiency=st.integers(0, 4),
    seed=st.integers(0, 2**32 - 1),
)
def test_pinv_penrose_random_and_rank_deficient(m: int, n: int, deficiency: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    r = max(min(m, n) - deficiency, 0)
    J = low_rank(rng, m, n, r) if r < min(m, n) else random_matrix(rng, m, n)
    X = inv.pinv(J)
    assert X.shape == (n, m)
    s = np.linalg.svd(J, compute_uv=False)
    kept = s[s > 1e-12 * s[0]] if s[0] > 0 else s[:0]
    cond = kept[0] / kept[-1] if kept.size else 1.0
    assert_penrose(J, X, 1e3 * EPS * cond)
    # numpy's pinv with the same relative cut-off
    np.testing.assert_allclose(X, np.linalg.pinv(J, rcond=1e-12), atol=1e3 * EPS * cond * cond)


@pytest.mark.parametrize("shape", [(3, 7), (7, 3), (6, 6)])
@pytest.mark.parametrize("smallest", [1e-4, 1e-8, 1e-11])
def test_pinv_penrose_near_singular(shape: tuple[int, int], smallest: float) -> None:
    """Singular values 1 .. smallest, all above rcond: inverted, errors grow like eps * cond."""
    rng = np.random.default_rng(1)
    m, n = shape
    s = np.geomspace(1.0, smallest, min(m, n))
    J = with_singular_values(rng, m, n, s)
    X = inv.pinv(J)
    assert_penrose(J, X, 1e3 * EPS / smallest)
    np.testing.assert_allclose(norm(X, 2), 1 / smallest, rtol=1e3 * EPS / smallest)


def test_pinv_drops_values_below_rcond() -> None:
    """sigma = 1e-13 < rcond = 1e-12: dropped, so the inverse is that of the truncated matrix."""
    rng = np.random.default_rng(2)
    s = np.array([2.0, 1.0, 1e-13])
    J = with_singular_values(rng, 3, 6, s)
    truncated = with_singular_values(np.random.default_rng(2), 3, 6, np.array([2.0, 1.0, 0.0]))
    X = inv.pinv(J)
    assert norm(X, 2) == pytest.approx(1.0, rel=1e-9)
    np.testing.assert_allclose(X, np.linalg.pinv(truncated, rcond=1e-10), atol=1e-12)
    assert_penrose(truncated, X, 1e-12)
    # a larger rcond drops more
    X2 = inv.pinv(J, rcond=0.6)
    np.testing.assert_allclose(norm(X2, 2), 0.5, rtol=1e-12)


@pytest.mark.parametrize("shape", [(0, 4), (4, 0), (0, 0)])
def test_pinv_empty(shape: tuple[int, int]) -> None:
    X = inv.pinv(np.zeros(shape))
    assert X.shape == shape[::-1]
    W = np.eye(shape[1])  # (0, 0) when J has no columns
    assert inv.weighted_pinv(np.zeros(shape), W).shape == shape[::-1]
    assert inv.dynamically_consistent(np.zeros(shape), W).shape == shape[::-1]
    assert inv.Pinv().compute(np.zeros(shape), W).rank == 0


def test_filters_accept_no_singular_values() -> None:
    """Resolvers call ``filter`` on what is left of a level, which may be nothing."""
    empty = np.zeros(0)
    cases = [
        (inv.Pinv(), 0.0),
        (inv.Damped(damping=0.2), 0.04),
        (inv.VariableDamping(eps=0.1, lambda_max=0.1), 0.0),
        (inv.LowIsotropic(eps=0.1, lambda_max=0.1, beta=0.1), 0.01),
    ]
    for policy, damping_sq in cases:
        f, lam2 = policy.filter(empty)
        assert f.shape == (0,)
        assert lam2 == pytest.approx(damping_sq)


@pytest.mark.parametrize("shape", [(3, 5), (5, 3)])
def test_zero_matrix_is_normal_input(shape: tuple[int, int]) -> None:
    """Singular input never raises: the zero matrix has the zero inverse for every policy."""
    J = np.zeros(shape)
    for X in (
        inv.pinv(J),
        inv.dls(J, damping=0.1),
        inv.dls(J, damping=0.0),
        inv.variable_damping(J, eps=0.1, lambda_max=0.1),
        inv.low_isotropic(J, eps=0.1, lambda_max=0.1, beta=0.0),
        inv.weighted_pinv(J, np.eye(shape[1])),
        inv.dynamically_consistent(J, np.eye(shape[1])),
    ):
        np.testing.assert_array_equal(X, np.zeros(shape[::-1]))


# ---------------------------------------------------------------------------- DLS
@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("rank_drop", [0, 1])
@pytest.mark.parametrize("damping", [1e-3, 0.1, 2.0])
def test_dls_three_forms_and_normal_equations(
    shape: tuple[int, int], rank_drop: int, damping: float
) -> None:
    rng = np.random.default_rng(3)
    m, n = shape
    r = min(m, n) - rank_drop
    J = low_rank(rng, m, n, r) if rank_drop else random_matrix(rng, m, n)
    X = inv.dls(J, damping=damping)
    lam2 = damping**2
    fat_form = J.T @ np.linalg.inv(J @ J.T + lam2 * np.eye(m))
    tall_form = np.linalg.solve(J.T @ J + lam2 * np.eye(n), J.T)
    u, s, vt = np.linalg.svd(J, full_matrices=False)
    svd_form = (vt.T * (s / (s**2 + lam2))) @ u.T
    scale = norm(svd_form, 2) + 1.0
    cond = (norm(J, 2) ** 2 + lam2) / lam2  # of the damped Gram matrices
    tol = 1e2 * EPS * cond * scale
    np.testing.assert_allclose(X, fat_form, atol=tol)
    np.testing.assert_allclose(X, tall_form, atol=tol)
    np.testing.assert_allclose(X, svd_form, atol=1e2 * EPS * scale)
    # normal equations (J^T J + lambda^2 I) x = J^T y for several right-hand sides
    y = rng.normal(size=(m, 3))
    x = X @ y
    residual = (J.T @ J + lam2 * np.eye(n)) @ x - J.T @ y
    assert norm(residual) <= 1e3 * EPS * cond * (norm(J.T @ y) + 1)


def test_dls_speed_bound_and_zero_damping() -> None:
    """||J* y|| <= ||y|| / (2 lambda), reached when a singular value equals lambda."""
    rng = np.random.default_rng(4)
    lam = 0.05
    J = with_singular_values(rng, 3, 7, np.array([1.0, 0.3, lam]))
    assert norm(inv.dls(J, damping=lam), 2) == pytest.approx(1 / (2 * lam), rel=1e-10)
    for _ in range(20):
        J = random_matrix(rng, 4, 6) * rng.uniform(0, 0.2)
        assert norm(inv.dls(J, damping=lam), 2) <= 1 / (2 * lam) * (1 + 1e-12)
    # zero damping on a full-rank matrix is the pseudo-inverse
    J = random_matrix(rng, 4, 6)
    np.testing.assert_allclose(inv.dls(J, damping=0.0), np.linalg.pinv(J), atol=1e-12)


# ---------------------------------------------------------------------------- variable damping
@pytest.mark.parametrize("eps, lambda_max", [(0.1, 0.05), (1.0, 2.0), (0.04, 0.04)])
def test_variable_damping_law(eps: float, lambda_max: float) -> None:
    lm2 = lambda_max**2
    f = inv.variable_damping_sq
    assert f(eps / 2, eps=eps, lambda_max=lambda_max) == pytest.approx(0.75 * lm2, rel=1e-15)
    assert f(0.0, eps=eps, lambda_max=lambda_max) == pytest.approx(lm2, rel=1e-15)
    assert f(eps, eps=eps, lambda_max=lambda_max) == 0.0
    assert f(3 * eps, eps=eps, lambda_max=lambda_max) == 0.0
    # continuous at eps and decreasing on [0, eps]
    assert f(eps * (1 - 1e-9), eps=eps, lambda_max=lambda_max) < 1e-8 * lm2
    grid = np.linspace(0.0, eps, 50)
    values = np.array([f(x, eps=eps, lambda_max=lambda_max) for x in grid])
    assert np.all(np.diff(values) < 0)
    np.testing.assert_allclose(values, (1 - (grid / eps) ** 2) * lm2, atol=1e-15 * lm2)


@pytest.mark.parametrize("shape", [(3, 7), (6, 7), (7, 4)])
@pytest.mark.parametrize("sigma_m", [0.0, 1e-6, 0.02, 0.05, 0.0999, 0.1, 0.5])
def test_variable_damping_is_dls_with_the_law(shape: tuple[int, int], sigma_m: float) -> None:
    eps, lambda_max = 0.1, 0.08
    rng = np.random.default_rng(5)
    m, n = shape
    k = min(m, n)
    s = np.concatenate([np.linspace(2.0, 0.6, k - 1), [sigma_m]])
    J = with_singular_values(rng, m, n, s)
    sigma_numpy = np.linalg.svd(J, compute_uv=False)[-1]
    lam2 = (1 - (sigma_numpy / eps) ** 2) * lambda_max**2 if sigma_numpy < eps else 0.0
    X = inv.variable_damping(J, eps=eps, lambda_max=lambda_max)
    if lam2 > 0:
        expected = (
            J.T @ np.linalg.inv(J @ J.T + lam2 * np.eye(m))
            if m <= n
            else np.linalg.solve(J.T @ J + lam2 * np.eye(n), J.T)
        )
    else:
        expected = np.linalg.pinv(J, rcond=1e-12)
    np.testing.assert_allclose(X, expected, atol=1e-9)
    d = inv.VariableDamping(eps=eps, lambda_max=lambda_max).compute(J)
    assert d.sigma_min == pytest.approx(sigma_numpy, abs=1e-14)
    assert d.damping_sq == pytest.approx(lam2, abs=1e-14)
    assert d.damping == pytest.approx(math.sqrt(lam2), abs=1e-7)


def speed_bound(eps: float, lambda_max: float) -> float:
    """Sup over sigma_m < eps, sigma_i >= sigma_m of sigma_i / (sigma_i^2 + lambda^2(sigma_m))."""
    if eps**2 <= 2 * lambda_max**2:
        return 1 / eps
    return eps / (2 * lambda_max * math.sqrt(eps**2 - lambda_max**2))


@pytest.mark.parametrize("eps, lambda_max", [(0.1, 0.01), (0.1, 0.05), (0.1, 0.1), (0.05, 0.2)])
def test_variable_damping_joint_speed_bound(eps: float, lambda_max: float) -> None:
    """||J° y|| <= B ||y|| for every sigma_m, with equality where the docstring says."""
    rng = np.random.default_rng(6)
    bound = speed_bound(eps, lambda_max)
    worst = 0.0
    for sigma_m in np.concatenate([np.linspace(0, 2 * eps, 401), rng.uniform(0, eps, 100)]):
        J = with_singular_values(rng, 3, 6, np.array([1.5, max(sigma_m, 0.3), sigma_m]))
        size = norm(inv.variable_damping(J, eps=eps, lambda_max=lambda_max), 2)
        assert size <= bound * (1 + 1e-9)
        worst = max(worst, size)
    assert worst == pytest.approx(bound, rel=1e-3)  # the bound is tight
    if eps**2 > 2 * lambda_max**2:
        at = eps * lambda_max / math.sqrt(eps**2 - lambda_max**2)
        J = with_singular_values(rng, 3, 6, np.array([1.5, 0.3, at]))
        size = norm(inv.variable_damping(J, eps=eps, lambda_max=lambda_max), 2)
        assert size == pytest.approx(bound, rel=1e-10)


@pytest.mark.parametrize("shape", [(3, 7), (6, 7), (7, 4), (5, 5)])
@pytest.mark.parametrize("sigma_m", [0.0, 1e-3, 0.05, 0.2])
@pytest.mark.parametrize("beta", [0.0, 0.01])
def test_low_isotropic_is_eq23(shape: tuple[int, int], sigma_m: float, beta: float) -> None:
    eps, lambda_max = 0.1, 0.08
    rng = np.random.default_rng(7)
    m, n = shape
    k = min(m, n)
    s = np.concatenate([np.linspace(2.0, 0.6, k - 1), [sigma_m]])
    J = with_singular_values(rng, m, n, s)
    u, sv, vt = np.linalg.svd(J, full_matrices=False)
    lam2 = (1 - (sv[-1] / eps) ** 2) * lambda_max**2 if sv[-1] < eps else 0.0
    expected = np.zeros((n, m))
    for i in range(k - 1):
        expected += sv[i] / (sv[i] ** 2 + beta**2) * np.outer(vt[i], u[:, i])
    den = sv[-1] ** 2 + beta**2 + lam2
    if den > 0:
        expected += sv[-1] / den * np.outer(vt[-1], u[:, -1])
    X = inv.low_isotropic(J, eps=eps, lambda_max=lambda_max, beta=beta)
    np.testing.assert_allclose(X, expected, atol=1e-10)
    d = inv.LowIsotropic(eps=eps, lambda_max=lambda_max, beta=beta).compute(J)
    assert d.damping_sq == pytest.approx(beta**2 + lam2, abs=1e-14)
    if beta > 0:  # every direction is damped: ||J◇|| <= 1 / (2 beta)
        assert norm(X, 2) <= 1 / (2 * beta) * (1 + 1e-12)


# ---------------------------------------------------------------------------- weighted
@pytest.mark.parametrize("shape", [(1, 4), (3, 7), (6, 7), (6, 6)])
def test_weighted_pinv_solves_the_kkt_system(shape: tuple[int, int]) -> None:
    """min x^T W x s.t. J x = y: [[2W, J^T], [J, 0]] [x; mu] = [0; y] (appendix A.2)."""
    rng = np.random.default_rng(8)
    m, n = shape
    for _ in range(5):
        J = random_matrix(rng, m, n)
        W = random_spd(rng, n)
        y = rng.normal(size=m)
        kkt = np.block([[2 * W, J.T], [J, np.zeros((m, m))]])
        x_kkt = np.linalg.solve(kkt, np.concatenate([np.zeros(n), y]))[:n]
        X = inv.weighted_pinv(J, W)
        assert X.shape == (n, m)
        np.testing.assert_allclose(X @ y, x_kkt, atol=1e-9 * norm(x_kkt))
        Wi = np.linalg.inv(W)
        np.testing.assert_allclose(X, Wi @ J.T @ np.linalg.inv(J @ Wi @ J.T), atol=1e-9)
        np.testing.assert_allclose(J @ X, np.eye(m), atol=1e-10)
        # optimality against feasible competitors: x + z with J z = 0 costs more
        Z = scipy.linalg.null_space(J)
        x = X @ y
        for _ in range(3 if Z.size else 0):
            z = Z @ rng.normal(size=Z.shape[1]) * 1e-2
            assert (x + z) @ W @ (x + z) > x @ W @ x


@pytest.mark.parametrize("shape, rank", [((4, 7), 2), ((6, 7), 5), ((7, 4), 3), ((5, 5), 1)])
def test_weighted_pinv_rank_deficient_is_weighted_min_norm_least_squares(
    shape: tuple[int, int], rank: int
) -> None:
    """x = argmin x^T W x over the least-squares solutions, by nullspace parametrization."""
    rng = np.random.default_rng(9)
    m, n = shape
    J = low_rank(rng, m, n, rank)
    W = random_spd(rng, n)
    X = inv.weighted_pinv(J, W)
    Z = scipy.linalg.null_space(J, rcond=1e-10)
    assert Z.shape[1] == n - rank
    for y in rng.normal(size=(4, m)):
        x_ls = np.linalg.lstsq(J, y, rcond=1e-10)[0]  # any least-squares solution
        z = -np.linalg.solve(Z.T @ W @ Z, Z.T @ W @ x_ls)
        expected = x_ls + Z @ z
        x = X @ y
        np.testing.assert_allclose(x, expected, atol=1e-8 * (1 + norm(expected)))
        # optimality conditions: J^T (J x - y) = 0 and W x orthogonal to null(J)
        np.testing.assert_allclose(J.T @ (J @ x - y), 0, atol=1e-9)
        np.testing.assert_allclose(Z.T @ W @ x, 0, atol=1e-9)


def test_weighted_pinv_identity_weight_and_full_column_rank() -> None:
    rng = np.random.default_rng(10)
    J = random_matrix(rng, 4, 6)
    np.testing.assert_allclose(inv.weighted_pinv(J, np.eye(6)), np.linalg.pinv(J), atol=1e-12)
    # the least-squares solution of a full-column-rank J is unique: the weight does not matter
    T = random_matrix(rng, 7, 3)
    np.testing.assert_allclose(
        inv.weighted_pinv(T, random_spd(rng, 3)), np.linalg.pinv(T), atol=1e-10
    )


# ---------------------------------------------------------------------------- Khatib
def assert_dynamic_consistency(J: np.ndarray, M: np.ndarray, Jbar: np.ndarray) -> None:
    n = M.shape[0]
    Mi = np.linalg.inv(M)
    N = np.eye(n) - Jbar @ J
    scale = norm(Mi, 2)
    np.testing.assert_allclose(N @ N, N, atol=1e-9)  # projector
    np.testing.assert_allclose(J @ N, 0, atol=1e-9 * norm(J))
    np.testing.assert_allclose(N @ Mi, (N @ Mi).T, atol=1e-9 * scale)  # N M^-1 = M^-1 N^T
    MN = M @ N
    np.testing.assert_allclose(MN, MN.T, atol=1e-9 * norm(M, 2))  # M N = N^T M
    # null-space torques N^T tau produce no task acceleration: J M^-1 N^T = 0
    np.testing.assert_allclose(J @ Mi @ N.T, 0, atol=1e-9 * scale * norm(J))


@pytest.mark.parametrize("shape", [(1, 7), (3, 7), (6, 7), (6, 9)])
def test_dynamically_consistent_full_row_rank(shape: tuple[int, int]) -> None:
    rng = np.random.default_rng(11)
    m, n = shape
    J = random_matrix(rng, m, n)
    M = random_spd(rng, n, cond=1e2)
    Jbar = inv.dynamically_consistent(J, M)
    Mi = np.linalg.inv(M)
    np.testing.assert_allclose(Jbar, Mi @ J.T @ np.linalg.inv(J @ Mi @ J.T), atol=1e-9)
    np.testing.assert_allclose(J @ Jbar, np.eye(m), atol=1e-10)
    assert_dynamic_consistency(J, M, Jbar)


@pytest.mark.parametrize("shape, rank", [((3, 7), 2), ((6, 7), 4), ((6, 6), 5)])
def test_dynamically_consistent_eq37_fallback(shape: tuple[int, int], rank: int) -> None:
    """J M^-1 J^T singular: Jbar = M^-1 J^T (J M^-1 J^T)^+."""
    rng = np.random.default_rng(12)
    m, n = shape
    J = low_rank(rng, m, n, rank)
    M = random_spd(rng, n, cond=1e2)
    Mi = np.linalg.inv(M)
    Jbar = inv.dynamically_consistent(J, M)
    expected = Mi @ J.T @ np.linalg.pinv(J @ Mi @ J.T, rcond=1e-10)
    np.testing.assert_allclose(Jbar, expected, atol=1e-8)
    assert_dynamic_consistency(J, M, Jbar)


def test_dynamically_consistent_on_a_robot_mass_matrix() -> None:
    arm = tp.models.anthropomorphic7()
    rng = np.random.default_rng(13)
    q = arm.random_configuration(rng)
    q[3] = 0.0  # elbow stretched: the 6 x 7 Jacobian has rank 5
    arm.update(q)
    for J in (arm.frame_jacobian("ee"), arm.frame_jacobian("ee")[:3]):
        assert_dynamic_consistency(
            J, arm.mass_matrix, inv.dynamically_consistent(J, arm.mass_matrix)
        )


# ---------------------------------------------------------------------------- diagnostics
@pytest.mark.parametrize("shape, rank", [((3, 7), 3), ((6, 7), 4), ((7, 3), 2), ((5, 5), 5)])
def test_policy_diagnostics_match_numpy_svd(shape: tuple[int, int], rank: int) -> None:
    rng = np.random.default_rng(14)
    m, n = shape
    J = low_rank(rng, m, n, rank) if rank < min(m, n) else random_matrix(rng, m, n)
    s = np.linalg.svd(J, compute_uv=False)
    policies = [
        inv.Pinv(),
        inv.Damped(damping=0.1),
        inv.VariableDamping(eps=0.1, lambda_max=0.1),
        inv.LowIsotropic(eps=0.1, lambda_max=0.1, beta=0.01),
    ]
    expected_damping_sq = [0.0, 0.01, (1 - (s[-1] / 0.1) ** 2) * 0.01, 1e-4]
    if s[-1] >= 0.1:
        expected_damping_sq[2] = 0.0
        expected_damping_sq[3] = 1e-4
    else:
        expected_damping_sq[3] = 1e-4 + (1 - (s[-1] / 0.1) ** 2) * 0.01
    for policy, damping_sq in zip(policies, expected_damping_sq):
        d = policy.compute(J)
        assert isinstance(d, inv.Inverse)
        assert d.sigma_min == pytest.approx(s[-1], abs=1e-12)
        np.testing.assert_allclose(d.s, s, atol=1e-12)
        assert d.rank == rank
        assert d.damping_sq == pytest.approx(damping_sq, abs=1e-14)
        assert d.damping == pytest.approx(math.sqrt(damping_sq), abs=1e-7)
        np.testing.assert_allclose((d.u * d.s) @ d.vt, J, atol=1e-12)
        assert d.matrix.shape == (n, m)
    np.testing.assert_allclose(
        inv.Pinv().compute(J).matrix, np.linalg.pinv(J, rcond=1e-12), atol=1e-10
    )


def test_pinv_rank_uses_the_policy_rcond() -> None:
    J = with_singular_values(np.random.default_rng(15), 3, 5, np.array([1.0, 1e-2, 1e-6]))
    assert inv.Pinv().compute(J).rank == 3
    assert inv.Pinv(rcond=1e-4).compute(J).rank == 2
    assert inv.Pinv(rcond=0.5).compute(J).rank == 1
    assert inv.Damped(damping=0.1).compute(J).rank == 3


def test_functions_equal_the_policies() -> None:
    """The documented shortcuts return the policies' matrices (same entry points)."""
    J = random_matrix(np.random.default_rng(16), 4, 6)
    pairs = [
        (inv.pinv(J), inv.Pinv().compute(J).matrix),
        (inv.dls(J, damping=0.2), inv.Damped(damping=0.2).compute(J).matrix),
        (
            inv.variable_damping(J, eps=5.0, lambda_max=0.3),
            inv.VariableDamping(eps=5.0, lambda_max=0.3).compute(J).matrix,
        ),
        (
            inv.low_isotropic(J, eps=5.0, lambda_max=0.3, beta=0.1),
            inv.LowIsotropic(eps=5.0, lambda_max=0.3, beta=0.1).compute(J).matrix,
        ),
    ]
    for a, b in pairs:
        np.testing.assert_array_equal(a, b)


def test_policy_from_name() -> None:
    assert inv.policy_from_name("pinv") == inv.Pinv()
    assert inv.policy_from_name("dls", damping=0.1) == inv.Damped(damping=0.1)
    assert inv.policy_from_name("low_isotropic", eps=0.1, lambda_max=0.2, beta=0.01) == (
        inv.LowIsotropic(eps=0.1, lambda_max=0.2, beta=0.01)
    )
    with pytest.raises(TaskprioError, match="inverse 'svd' unknown; inverses are: pinv, dls"):
        inv.policy_from_name("svd")
    with pytest.raises(TaskprioError, match="inverse 'dls': bad parameters"):
        inv.policy_from_name("dls", eps=0.1)


# ---------------------------------------------------------------------------- bad input
BAD_MATRICES = [
    (np.array([[1.0, np.nan]]), "J contains NaN or infinite entries"),
    (np.array([[1.0, np.inf]]), "J contains NaN or infinite entries"),
    (np.ones(3), "J must be 2-D, got shape (3,)"),
    (np.ones((2, 2, 2)), "J must be 2-D, got shape (2, 2, 2)"),
    (np.ones((2, 2)) * 1j, "J must be a real matrix, got complex entries"),
    ([["a", "b"]], "J must be a real matrix"),
    ([[1.0, 2.0], [3.0]], "J must be a real matrix"),  # ragged
]


@pytest.mark.parametrize("J, message", BAD_MATRICES)
def test_bad_matrix_raises_a_value_error_naming_j(J: Any, message: str) -> None:
    calls = [
        lambda: inv.pinv(J),
        lambda: inv.dls(J, damping=0.1),
        lambda: inv.variable_damping(J, eps=0.1, lambda_max=0.1),
        lambda: inv.low_isotropic(J, eps=0.1, lambda_max=0.1, beta=0.01),
        lambda: inv.weighted_pinv(J, np.eye(2)),
        lambda: inv.dynamically_consistent(J, np.eye(2)),
        lambda: inv.Pinv().compute(J),
    ]
    for call in calls:
        with pytest.raises(TaskprioError) as info:
            call()
        assert str(info.value).startswith(message)
        assert isinstance(info.value, ValueError)


@pytest.mark.parametrize(
    "W, message",
    [
        (np.diag([1.0, -1.0, 1.0]), "must be positive definite"),
        (np.zeros((3, 3)), "must be positive definite"),
        (np.array([[1.0, 0.5, 0], [0, 1, 0], [0, 0, 1]]), "must be symmetric"),
        (np.eye(2), "must have 3 columns, got shape (2, 2)"),
        (np.ones((4, 3)), "must be 3 x 3, got shape (4, 3)"),
        (np.diag([1.0, np.nan, 1.0]), "contains NaN or infinite entries"),
    ],
)
def test_bad_weight_names_the_argument(W: np.ndarray, message: str) -> None:
    J = np.ones((2, 3))
    for name, call in [
        ("W", lambda: inv.weighted_pinv(J, W)),
        ("M", lambda: inv.dynamically_consistent(J, W)),
        ("weight", lambda: inv.Pinv().compute(J, W)),
    ]:
        with pytest.raises(TaskprioError) as info:
            call()
        assert str(info.value) == f"{name} {message}"


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: inv.Damped(damping=-0.1), "damping must be finite and >= 0, got -0.1"),
        (lambda: inv.dls(np.eye(2), damping=-1.0), "damping must be finite and >= 0, got -1.0"),
        (lambda: inv.Damped(damping=float("nan")), "damping must be finite and >= 0, got nan"),
        (lambda: inv.Damped(damping="big"), "damping must be a real number, got 'big'"),  # type: ignore[arg-type]
        (lambda: inv.VariableDamping(eps=0.0, lambda_max=0.1), "eps must be finite and > 0"),
        (lambda: inv.VariableDamping(eps=0.1, lambda_max=-1), "lambda_max must be finite and > 0"),
        (
            lambda: inv.LowIsotropic(eps=0.1, lambda_max=0.1, beta=-0.1),
            "beta must be finite and >= 0",
        ),
        (
            lambda: inv.LowIsotropic(eps=np.inf, lambda_max=0.1, beta=0.1),
            "eps must be finite and > 0",
        ),
        (lambda: inv.Pinv(rcond=-1e-3), "rcond must be in [0, 1), got -0.001"),
        (lambda: inv.pinv(np.eye(2), rcond=1.0), "rcond must be in [0, 1), got 1.0"),
        (lambda: inv.weighted_pinv(np.eye(2), np.eye(2), rcond=float("nan")), "rcond must be"),
    ],
)
def test_bad_parameters_name_the_argument(make: object, message: str) -> None:
    with pytest.raises(TaskprioError) as info:
        make()  # type: ignore[operator]
    assert str(info.value).startswith(message)


def test_integer_and_list_input_is_accepted() -> None:
    """ArrayLike input is normalised first (no isinstance(x, float) checks)."""
    np.testing.assert_allclose(inv.pinv([[2, 0], [0, 4]]), [[0.5, 0], [0, 0.25]])
    np.testing.assert_allclose(inv.dls([[1, 0]], damping=1), [[0.5], [0.0]])
    numpy_scalar: Any = np.float32(0.5)
    assert inv.Damped(damping=numpy_scalar).compute([[1.0]]).damping == pytest.approx(0.5)


def test_input_is_not_modified() -> None:
    rng = np.random.default_rng(17)
    J, W = random_matrix(rng, 3, 5), random_spd(rng, 5)
    J0, W0 = J.copy(), W.copy()
    inv.weighted_pinv(J, W)
    inv.low_isotropic(J, eps=10.0, lambda_max=0.1, beta=0.1)
    np.testing.assert_array_equal(J, J0)
    np.testing.assert_array_equal(W, W0)
