r"""The engine's certified LQ paths: the pieces against LAPACK, the loop against the reference.

:mod:`taskprio.hierarchy.engine.lq` holds the level kernels that the engine's one level loop
(:func:`taskprio.hierarchy.engine.kernel.recursion_paths`) takes where a level is of full
rank, well conditioned and inverted exactly: the LQ of :math:`J_k N` and, for a last level
with more rows than freedom left, the same on :math:`J_k Z` with Z an orthonormal basis of
range(N). Checked here:

* the pieces against NumPy/SciPy (LAPACK): the LQ against QR, sigma_min against the SVD and
  the certificate on a start vector without a component on the smallest direction, the
  Householder completion against SciPy's null space (the same projector);
* the recursion against ``backend="reference"`` (asserted) to 1e-12 on random,
  rank-deficient, ill-conditioned and singular stacks, with the path of every level asserted:
  the LQ path TAKEN on well-conditioned levels and NOT on near-singular ones, the basis path
  on a rank-deficient last level (the torque tick's posture on :math:`J L^{-T}`), the return
  to the SVDs under an LQ level when a lower level is ill-conditioned;
* the batch (one engine call per problem) against single calls.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla
from test_batch import mixed_batch

from taskprio.bench.scenarios import panda, talos_torque
from taskprio.hierarchy import resolve, resolve_velocity
from taskprio.hierarchy.batch import resolve_velocity_batch
from taskprio.hierarchy.engine.kernel import (
    BASIS_PATH,
    LQ_PATH,
    NO_FREEDOM,
    SELECTION_PATH,
    SVD_PATH,
    recursion_paths,
    workspace_size,
)
from taskprio.hierarchy.engine.lq import (
    KAPPA_MAX,
    householder_rows,
    lq_applies,
    lq_rows,
    reflect_back,
    reflect_rows,
    sigma_min_certified,
)
from taskprio.hierarchy.engine.policies import policy_row
from taskprio.hierarchy.reference import LOST_DIRECTION_TOL
from taskprio.hierarchy.solve import plan
from taskprio.inverses import Damped, Pinv, VariableDamping
from taskprio.jit import HAVE_NUMBA
from taskprio.stack import Stack

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="the engine's kernels need numba")

TOL = 1e-12
SIZES = (6, 3, 9)


def _engine(
    J: np.ndarray, b: np.ndarray, sizes: tuple[int, ...], policy: object = None
) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """(status, x, diag, paths) of the engine's loop on one Nakamura problem (exact projector)."""
    M, n = J.shape
    pols_in = (Pinv() if policy is None else policy,) * len(sizes)
    offs, pols = plan(pols_in, sizes)
    L = len(sizes)
    x, diag = np.zeros(n), np.zeros((L, 3))
    Q, wq = np.zeros((max(M, 1), n)), np.zeros(max(M, 1))
    paths = np.full(L, -1, dtype=np.int64)
    st = recursion_paths(
        J, b, offs, pols, np.zeros(L), 0, False, False, x, diag, Q, wq,
        np.empty(workspace_size(M, n)), paths,
    )  # fmt: skip
    return st, x, diag, paths


def _reference(J: np.ndarray, b: np.ndarray, sizes: tuple[int, ...], policy: object = None):
    offs = np.concatenate([[0], np.cumsum(sizes)])
    levels = [(J[offs[k] : offs[k + 1]], b[offs[k] : offs[k + 1]]) for k in range(len(sizes))]
    ref = resolve_velocity(
        levels, inverse=Pinv() if policy is None else policy, backend="reference"
    )
    assert ref.backend == "reference" and not ref.handed_over
    return ref


def _agree(got: tuple, ref: object, tol: float = TOL) -> None:
    st, x, diag, _ = got
    assert st >= 0
    scale = max(1.0, float(np.max(np.abs(ref.qdot))))
    assert np.max(np.abs(x - ref.qdot)) <= tol * scale
    assert diag[:, 2].astype(int).tolist() == [lv.rank for lv in ref.levels]
    for k, lv in enumerate(ref.levels):
        assert abs(diag[k, 0] - lv.sigma_min) <= tol * max(1.0, lv.sigma_min)
        assert abs(diag[k, 1] - lv.damping) <= tol


def _with_singular_values(rng: np.random.Generator, m: int, n: int, s: np.ndarray) -> np.ndarray:
    u = np.linalg.qr(rng.normal(size=(m, m)))[0]
    v = np.linalg.qr(rng.normal(size=(n, m)))[0]
    return (u * s) @ v.T


# --------------------------------------------------------------------------- the pieces
def test_lq_rows_against_numpy_qr() -> None:
    rng = np.random.default_rng(23)
    for m, n in [(1, 4), (3, 9), (6, 9), (6, 6), (7, 12), (17, 32)]:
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
    for m in (1, 3, 6, 17):
        scratch = (np.empty(m), np.empty(m), np.empty((m, m)))
        certified = 0
        for kappa in (1.0, 3.0, 30.0, KAPPA_MAX, 1e4):
            for _ in range(10):
                U = np.linalg.qr(rng.normal(size=(m, m)))[0]
                s = np.geomspace(1.0, 1.0 / kappa, m)
                L = np.linalg.cholesky((U * s**2) @ U.T)  # singular values s
                got = sigma_min_certified(L, m, *scratch)
                want = np.linalg.svd(L, compute_uv=False)[-1]
                assert got == -1.0 or abs(got - want) <= 1e-12 * want
                certified += got > 0.0
        assert certified >= 30  # the well-separated spectra converge
    # The start vector orthogonal to the smallest direction: inverse iteration heads for the
    # second smallest value; the certificate must refuse it (or round-off finds the smallest).
    m = 6
    u0 = 1.0 / np.arange(1.0, m + 1.0)
    U = np.linalg.qr(np.column_stack([u0, rng.normal(size=(m, m - 1))]))[0]
    assert np.max(np.abs(U[:, 1:].T @ u0)) < 1e-12  # every column but the first is orthogonal
    s = np.array([2.0, 0.9, 1.8, 1.5, 1.2, 1.0])  # the smallest on a column orthogonal to u0
    L = np.linalg.cholesky((U * s**2) @ U.T)
    got = sigma_min_certified(L, m, np.empty(m), np.empty(m), np.empty((m, m)))
    assert got == -1.0 or abs(got - 0.9) <= 1e-12


def test_lq_applies_decisions() -> None:
    rng = np.random.default_rng(25)
    A = rng.normal(size=(6, 9))
    s = np.linalg.svd(A, compute_uv=False)
    fro = float(np.linalg.norm(A))
    tol = LOST_DIRECTION_TOL * fro
    assert lq_applies(s[-1], fro, tol, policy_row(Pinv()))
    assert not lq_applies(-1.0, fro, tol, policy_row(Pinv()))  # not certified
    assert not lq_applies(fro / (2 * KAPPA_MAX), fro, tol, policy_row(Pinv()))  # kappa
    assert not lq_applies(s[-1], fro, s[-1], policy_row(Pinv()))  # at the trust threshold
    assert not lq_applies(s[-1], fro, tol, policy_row(Pinv(rcond=s[-1] / fro)))
    assert not lq_applies(s[-1], fro, tol, policy_row(Damped(damping=0.01)))
    assert lq_applies(s[-1], fro, tol, policy_row(VariableDamping(eps=s[-1] / 2, lambda_max=0.1)))
    near = VariableDamping(eps=s[-1], lambda_max=0.1)  # at the edge of the singular region
    assert not lq_applies(s[-1], fro, tol, policy_row(near))


@pytest.mark.parametrize("r", [0, 1, 6, 15, 31])
def test_householder_completion_against_scipy_null_space(r: int) -> None:
    """Z = H[:, r:] spans the complement of the rows of Q: Z Z^T = I - Q^T Q = P_null(Q)."""
    rng = np.random.default_rng(26 + r)
    n, m = 32, 20
    Q = np.linalg.qr(rng.normal(size=(n, r)))[0].T if r else np.zeros((0, n))
    V, beta = np.zeros((max(r, 1), n)), np.zeros(n)
    householder_rows(np.ascontiguousarray(Q) if r else np.zeros((1, n)), r, V, beta)
    A = rng.normal(size=(m, n))
    C = np.zeros((m, n))
    reflect_rows(A, m, V, beta, r, C)
    # A H is A rotated (H orthogonal) ...
    assert np.max(np.abs(C @ C.T - A @ A.T)) <= 1e-13 * np.abs(A @ A.T).max()
    # ... and its last n - r columns are A Z: A Z Z^T A^T = A P A^T, P from SciPy.
    Z = sla.null_space(Q) if r else np.eye(n)
    P = Z @ Z.T
    AZ = C[:, r:]
    assert np.max(np.abs(AZ @ AZ.T - A @ P @ A.T)) <= 1e-13 * np.abs(A @ A.T).max()
    # H [0; d] = Z d: in range(N), and of the norm of d.
    d = rng.normal(size=n - r)
    e = np.concatenate([np.zeros(r), d])
    reflect_back(V, beta, r, e)
    assert np.max(np.abs(P @ e - e)) <= 1e-13 * np.abs(d).max()
    assert abs(np.linalg.norm(e) - np.linalg.norm(d)) <= 1e-13 * np.linalg.norm(d)
    # and A Z d = (A H) [0; d]: the same Z in both.
    assert np.max(np.abs(A @ e - AZ @ d)) <= 1e-12 * np.abs(A).max() * np.abs(d).sum()


# --------------------------------------------------------------------------- the loop
@pytest.mark.parametrize(
    "policy",
    [Pinv(), VariableDamping(eps=1e-3, lambda_max=0.1), Damped(damping=0.05)],
    ids=["pinv", "variable", "damped"],
)
def test_engine_loop_equals_the_reference_with_the_paths_asserted(policy: object) -> None:
    """Random, rank-deficient, conflicting and ill-conditioned levels, posture or not.

    The well-conditioned first levels take the LQ path, the rank-deficient and
    ill-conditioned ones (kappa up to 3e7) do not; damped levels never do.
    """
    rng = np.random.default_rng(21)
    B = 120
    J, b = mixed_batch(rng, B)
    J[1::2, :6] *= 10.0 ** rng.uniform(-2, 2, size=(B // 2, 1, 1))  # the level scales differ
    taken = 0
    for i in range(B):
        got = _engine(J[i], b[i], SIZES, policy)
        ref = _reference(J[i], b[i], SIZES, policy)
        s1 = np.linalg.svd(J[i, :6], compute_uv=False)
        kappa = np.linalg.norm(J[i, :6]) / s1[-1] if s1[-1] > 0 else np.inf
        # An ill-conditioned level differs from the reference by n eps kappa (both are
        # backward stable; tests/test_engine.py bounds it): never on the LQ path.
        tol = TOL if kappa < 1e3 else 40 * np.finfo(float).eps * kappa
        _agree(got, ref, tol)
        paths = got[3]
        if paths[0] == LQ_PATH:
            taken += 1
            assert kappa <= KAPPA_MAX and not isinstance(policy, Damped)
        if i % 4 in (1, 3) or kappa > KAPPA_MAX:
            assert paths[0] == SVD_PATH  # rank 2, or near-singular: never the LQ path
        assert paths[2] in (SELECTION_PATH, NO_FREEDOM) if i < B // 2 else True
    if isinstance(policy, Damped):
        assert taken == 0
    else:
        assert taken > B // 4


def test_lq_levels_and_their_projector() -> None:
    """Three well-conditioned wide levels: on the LQ path (the projector from its bases) but
    where the inverse iteration meets two close smallest singular values (then the SVD)."""
    rng = np.random.default_rng(27)
    n, sizes = 12, (3, 4, 2)
    taken = 0
    for _ in range(20):
        J = rng.normal(size=(sum(sizes), n))
        b = rng.normal(size=sum(sizes))
        got = _engine(J, b, sizes)
        taken += got[3].tolist() == [LQ_PATH] * 3
        _agree(got, _reference(J, b, sizes))
        # Priority: the first level exactly solved (it is of full rank), by lstsq.
        assert np.max(np.abs(J[:3] @ got[1] - b[:3])) <= 1e-12 * np.abs(b).max()
    assert taken >= 12


def test_near_singular_levels_take_the_svd() -> None:
    rng = np.random.default_rng(28)
    n = 9
    for smallest in (1e-3, 1e-6, 1e-11, 0.0):
        J1 = _with_singular_values(rng, 6, n, np.array([3.0, 2.0, 1.0, 1.0, 0.5, smallest]))
        J = np.vstack([J1, rng.normal(size=(3, n))])
        b = rng.normal(size=9)
        got = _engine(J, b, (6, 3))
        assert got[3][0] == SVD_PATH
        kappa = np.linalg.norm(J1) / max(smallest, 1e-300)
        tol = max(TOL, 40 * np.finfo(float).eps * min(kappa, 1e10))
        _agree(got, _reference(J, b, (6, 3)), tol)


def test_an_ill_conditioned_level_under_an_lq_level_returns_to_the_svds() -> None:
    """Level 2 of full rank but kappa above KAPPA_MAX (kept) under an LQ level 1: the levels
    from the first LQ one on are solved again by their SVDs (paths SVD, SVD)."""
    rng = np.random.default_rng(29)
    n = 9
    for smallest in (1e-3, 1e-5):
        J1 = rng.normal(size=(3, n))
        J2 = _with_singular_values(rng, 3, n, np.array([2.0, 1.0, smallest]))
        J2 = J2 - (J2 @ np.linalg.pinv(J1)) @ J1  # in the null space of level 1: kappa stays
        J = np.vstack([J1, J2])
        b = rng.normal(size=6)
        got = _engine(J, b, (3, 3))
        assert got[3].tolist() == [SVD_PATH, SVD_PATH]
        _agree(got, _reference(J, b, (3, 3)), 40 * np.finfo(float).eps / smallest)
        alone = _engine(J1, b[:3], (3,))
        assert alone[3].tolist() == [LQ_PATH]  # level 1 alone is an LQ level


@pytest.mark.parametrize("m", [12, 20, 40])
def test_basis_path_on_a_rank_deficient_last_level(m: int) -> None:
    """A dense last level with more rows than freedom left (m > n - r): the basis path."""
    rng = np.random.default_rng(30 + m)
    n, sizes = 20, (6, 4, m)
    counts = {BASIS_PATH: 0, SVD_PATH: 0}
    for trial in range(12):
        J = rng.normal(size=(sum(sizes), n))
        if trial % 3 == 2:  # a last level of rank 3 in the null space: not of full rank
            J[10:] = rng.normal(size=(m, 3)) @ rng.normal(size=(3, n))
        b = rng.normal(size=sum(sizes))
        got = _engine(J, b, sizes)
        _agree(got, _reference(J, b, sizes))
        counts[int(got[3][2])] += 1
        if trial % 3 == 2:
            assert got[3][2] == SVD_PATH
        # The defining property: x minimizes |J_3 x - b_3| over x + null([J_1; J_2]) (lstsq).
        Z = sla.null_space(J[:10])
        x_hi = got[1] - Z @ (Z.T @ got[1])
        y = np.linalg.lstsq(J[10:] @ Z, b[10:] - J[10:] @ x_hi, rcond=None)[0]
        if trial % 3 != 2:
            assert np.max(np.abs(x_hi + Z @ y - got[1])) <= 1e-10 * max(1, np.abs(got[1]).max())
    assert counts[BASIS_PATH] >= 4  # of the 8 of full rank (close smallest values: the SVD)


def test_torque_tick_posture_takes_the_basis_path() -> None:
    """Talos fixed base at torque level: the posture on A = J L^-T (32 x 32, rank 17 or less
    in the null space of the feet and hand) is solved on the basis path, as the reference."""
    sc = talos_torque()
    robot = sc.robot
    stack = Stack(sc.task_levels())
    rng = np.random.default_rng(31)
    basis = 0
    for trial in range(4):
        q = sc.q0 + (0.2 * rng.normal(size=sc.q0.shape) if trial else 0.0)
        robot.update(q, sc.v0)
        problem = stack.build(robot, acceleration=True, weight=robot.mass_matrix)
        got, ref = resolve(problem, "compiled"), resolve(problem, "reference")
        assert got.backend == "compiled" and ref.backend == "reference"
        assert np.max(np.abs(got.x - ref.x)) <= TOL * max(1.0, np.abs(ref.x).max())
        for a, r in zip(got.levels, ref.levels, strict=True):
            assert a.rank == r.rank
            assert abs(a.sigma_min - r.sigma_min) <= TOL * max(1.0, r.sigma_min)
        A = sla.solve_triangular(np.linalg.cholesky(robot.mass_matrix), problem.J.T, lower=True).T
        st, _, _, paths = _engine(np.ascontiguousarray(A), problem.b.copy(), problem.sizes)
        assert st >= 0
        basis += paths[-1] == BASIS_PATH
    assert basis >= 3


# --------------------------------------------------------------------------- the batch
def test_batch_on_the_engine_loop_equals_single_calls() -> None:
    scenario = panda(True)
    robot, stack = scenario.robot, scenario.stack()
    rng = np.random.default_rng(32)
    problems = []
    for _ in range(64):
        robot.update(robot.random_configuration(rng))
        problems.append(stack.build(robot))
    J = np.stack([p.J for p in problems])
    b = np.stack([p.b for p in problems])
    res = resolve_velocity_batch(J, b, problems[0].sizes, inverse=stack.policies())
    assert res.backend == "compiled" and not res.handed_over.any()
    lq = 0
    for i, p in enumerate(problems):
        ref = resolve_velocity([p.level(k) for k in range(3)], inverse=stack.policies(),
                               backend="reference")  # fmt: skip
        assert ref.backend == "reference"
        assert np.max(np.abs(res.qdot[i] - ref.qdot)) <= 1e-10 * max(1.0, np.abs(ref.qdot).max())
        assert res.rank[i].tolist() == [lv.rank for lv in ref.levels]
        lq += _engine(p.J, p.b, p.sizes)[3][0] == LQ_PATH
    assert lq > 16  # the pose level of most configurations
