"""The batch's LQ path against the engine's recursion and against LAPACK.

:func:`taskprio.hierarchy.batch_lq.fast_recursion` must give what the engine's
``recursion_ws`` gives (x, diagnostics, and the same projector) to 1e-12 wherever it does not
fall back, and fall back on every level it cannot answer exactly; its pieces are checked
against NumPy's QR and SVD (LAPACK). The batch resolvers route Nakamura stacks with an exact
projector through it (``tests/test_batch.py`` compares them with single engine calls).
"""

from __future__ import annotations

import numpy as np
import pytest
from test_batch import mixed_batch

from taskprio.bench.scenarios import panda
from taskprio.hierarchy import resolve_velocity
from taskprio.hierarchy.batch import resolve_velocity_batch
from taskprio.hierarchy.batch_lq import (
    FALLBACK,
    KAPPA_MAX,
    fast_int_size,
    fast_recursion,
    fast_workspace_size,
    lq_applies,
    lq_rows,
    sigma_min_certified,
)
from taskprio.hierarchy.engine.kernel import recursion_ws, workspace_size
from taskprio.hierarchy.engine.policies import policy_row
from taskprio.hierarchy.reference import LOST_DIRECTION_TOL
from taskprio.hierarchy.solve import plan
from taskprio.inverses import Damped, LowIsotropic, Pinv, VariableDamping
from taskprio.jit import HAVE_NUMBA

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="the batch kernels need numba")

SIZES = (6, 3, 9)
TOL = 1e-12


def _both(J: np.ndarray, b: np.ndarray, sizes: tuple[int, ...], policy: object) -> tuple:
    """(status, x, diag, N) of the fast path and of the engine on one problem."""
    M, n = J.shape
    offs, pols = plan((policy,) * len(sizes), sizes)
    out = []
    for fast in (True, False):
        x, diag = np.zeros(n), np.zeros((len(sizes), 3))
        Q, wq = np.zeros((M, n)), np.zeros(M)
        if fast:
            st = fast_recursion(
                J,
                b,
                offs,
                pols,
                x,
                diag,
                Q,
                wq,
                np.empty(fast_workspace_size(M, n)),
                np.empty(fast_int_size(M, n), dtype=np.int64),
            )
        else:
            st = recursion_ws(
                J,
                b,
                offs,
                pols,
                np.zeros(len(sizes)),
                0,
                False,
                False,
                x,
                diag,
                Q,
                wq,
                np.empty(workspace_size(M, n)),
            )
        r = max(st, 0)
        out.append((st, x, diag, np.eye(n) - Q[:r].T @ (wq[:r, None] * Q[:r])))
    return out[0], out[1]


def _agree(fast: tuple, engine: tuple) -> None:
    st, x, diag, N = fast
    st_e, x_e, diag_e, N_e = engine
    assert st == st_e >= 0
    assert np.max(np.abs(x - x_e)) <= TOL * max(1.0, float(np.max(np.abs(x_e))))
    assert np.array_equal(diag[:, 2], diag_e[:, 2])  # ranks
    assert np.allclose(diag[:, 0], diag_e[:, 0], rtol=TOL, atol=0.0)  # sigma_min
    assert np.allclose(diag[:, 1], diag_e[:, 1], rtol=TOL, atol=TOL)  # damping
    assert np.max(np.abs(N - N_e)) <= TOL  # the same projector, another basis


def _lq_level(A: np.ndarray, policy: object) -> bool:
    """Whether an unprojected level A takes the LQ path (first level: no noise)."""
    m = A.shape[0]
    L, Qh = np.zeros((m, m)), np.zeros(A.shape)
    if not lq_rows(A, m, L, Qh):
        return False
    sigma = sigma_min_certified(L, m, np.empty(m), np.empty(m), np.empty((m, m)))
    tol = LOST_DIRECTION_TOL * np.linalg.norm(A)
    return bool(lq_applies(sigma, float(np.linalg.norm(A)), tol, policy_row(policy)))


@pytest.mark.parametrize(
    "policy",
    [Pinv(), VariableDamping(eps=1e-3, lambda_max=0.1), Damped(damping=0.05)],
    ids=["pinv", "variable", "damped"],
)
def test_fast_path_equals_the_engine(policy: object) -> None:
    """Random, rank-deficient, frozen and ill-conditioned levels, posture or not."""
    rng = np.random.default_rng(21)
    J, b = mixed_batch(rng, 200)
    J[1::2, :6] *= 10.0 ** rng.uniform(-2, 2, size=(100, 1, 1))  # the level scales differ
    lq = back = 0
    for i in range(200):
        fast, engine = _both(J[i], b[i], SIZES, policy)
        if fast[0] == FALLBACK:  # an ill-conditioned level under an LQ level: the engine's
            back += 1
            assert engine[0] >= 0 and _lq_level(J[i, :6], policy)
            continue
        _agree(fast, engine)
        lq += _lq_level(J[i, :6], policy)
    assert back < 20
    if isinstance(policy, Damped):
        assert lq == 0  # damped levels keep the SVD
    else:
        assert lq > 20  # the well-conditioned random first levels take the LQ path


def test_fast_path_falls_back_where_it_must() -> None:
    rng = np.random.default_rng(22)
    J, b = mixed_batch(rng, 4)
    pol = LowIsotropic(eps=0.5, lambda_max=0.1, beta=0.01)
    assert _both(J[0], b[0], SIZES, pol)[0][0] == FALLBACK
    few = np.vstack([J[0, :8], np.eye(9)[1:]])  # a posture of 8 of the 9 joints
    assert _both(few, b[0, :16], (6, 2, 8), Pinv())[0][0] == FALLBACK
    offs, pols = plan((Pinv(),) * 3, SIZES)
    with pytest.raises(ValueError, match="workspace too small"):
        fast_recursion(
            J[0], b[0], offs, pols, np.zeros(9), np.zeros((3, 3)), np.zeros((18, 9)),
            np.zeros(18), np.empty(fast_workspace_size(18, 9) - 1),
            np.empty(fast_int_size(18, 9), dtype=np.int64),
        )  # fmt: skip
    bad = J[0].copy()
    bad[3, 3] = 1e200  # the engine refuses it (NONFINITE), the fast path leaves it
    fast, engine = _both(bad, b[0], SIZES, Pinv())
    assert fast[0] == FALLBACK and engine[0] < 0
    u, _, vt = np.linalg.svd(J[0, :6], full_matrices=False)
    ill = (u * np.array([1.0, 1.0, 1.0, 1.0, 1.0, 0.5 / KAPPA_MAX])) @ vt
    assert not _lq_level(ill, Pinv()) and _lq_level(J[0, :6], Pinv())  # kappa above the max
    near = VariableDamping(eps=float(np.linalg.svd(J[0, :6], compute_uv=False)[-1]), lambda_max=0.1)
    assert not _lq_level(J[0, :6], near)  # sigma_min at the edge of the singular region


def test_lq_rows_against_numpy_qr() -> None:
    rng = np.random.default_rng(23)
    for m, n in [(1, 4), (3, 9), (6, 9), (6, 6), (7, 12)]:
        A = rng.normal(size=(m, n)) * 10.0 ** rng.uniform(-3, 3, size=(m, 1))
        L, Qh = np.zeros((m, m)), np.zeros((m, n))
        assert lq_rows(A, m, L, Qh)
        assert np.max(np.abs(L @ Qh - A)) <= 1e-14 * np.max(np.abs(A))
        assert np.max(np.abs(Qh @ Qh.T - np.eye(m))) <= 1e-14
        assert np.array_equal(L, np.tril(L)) and (np.diag(L) > 0).all()
        R = np.linalg.qr(A.T, mode="r")  # LAPACK: A^T = Q R, so L = R^T up to signs
        assert np.allclose(np.abs(L), np.abs(R.T), rtol=1e-12, atol=1e-14 * np.abs(A).max())
    dependent = np.vstack([A[:2], A[0] + A[1]])
    L = np.zeros((3, 3))
    assert lq_rows(dependent, 3, L, np.zeros((3, A.shape[1])))
    assert L[2, 2] <= 1e-13 * np.abs(L).max()  # round-off: the conditioning test rejects it
    zero = np.vstack([A[:2], np.zeros(A.shape[1])])
    assert not lq_rows(zero, 3, L, np.zeros((3, A.shape[1])))


def test_sigma_min_against_lapack_and_the_certificate() -> None:
    rng = np.random.default_rng(24)
    m = 6
    scratch = (np.empty(m), np.empty(m), np.empty((m, m)))
    for kappa in (1.0, 3.0, 30.0, KAPPA_MAX, 1e4):
        for _ in range(20):
            U = np.linalg.qr(rng.normal(size=(m, m)))[0]
            s = np.geomspace(1.0, 1.0 / kappa, m)
            L = np.linalg.cholesky((U * s**2) @ U.T)  # singular values s
            got = sigma_min_certified(L, m, *scratch)
            want = np.linalg.svd(L, compute_uv=False)[-1]
            assert got == -1.0 or abs(got - want) <= 1e-12 * want
    # The start vector orthogonal to the smallest direction: inverse iteration heads for the
    # second smallest value; the certificate must refuse it (or round-off finds the smallest).
    u0 = 1.0 / np.arange(1.0, m + 1.0)
    U = np.linalg.qr(np.column_stack([u0, rng.normal(size=(m, m - 1))]))[0]
    assert np.max(np.abs(U[:, 1:].T @ u0)) < 1e-12  # every column but the first is orthogonal
    s = np.array([2.0, 0.9, 1.8, 1.5, 1.2, 1.0])  # the smallest on a column orthogonal to u0
    L = np.linalg.cholesky((U * s**2) @ U.T)
    got = sigma_min_certified(L, m, *scratch)
    assert got == -1.0 or abs(got - 0.9) <= 1e-12


def test_batch_through_the_fast_path_equals_single_calls() -> None:
    scenario = panda(True)
    robot, stack = scenario.robot, scenario.stack()
    rng = np.random.default_rng(25)
    problems = []
    for _ in range(64):
        robot.update(robot.random_configuration(rng))
        problems.append(stack.build(robot))
    J = np.stack([p.J for p in problems])
    b = np.stack([p.b for p in problems])
    res = resolve_velocity_batch(J, b, problems[0].sizes, inverse=stack.policies())
    assert res.backend == "compiled" and not res.handed_over.any()
    for i, p in enumerate(problems):
        one = resolve_velocity([p.level(k) for k in range(3)], inverse=stack.policies())
        assert one.backend == "compiled"
        assert np.max(np.abs(res.qdot[i] - one.qdot)) <= TOL * max(1.0, np.abs(one.qdot).max())
        assert res.rank[i].tolist() == [lv.rank for lv in one.levels]
        for k, lv in enumerate(one.levels):
            assert abs(res.sigma_min[i, k] - lv.sigma_min) <= TOL * max(1.0, lv.sigma_min)
