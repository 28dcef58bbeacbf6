"""The whole-body resolver against a straightforward implementation of its recursion.

The reference below follows the module docstring of :mod:`taskprio.control.wholebody` word
for word, with dense matrices and NumPy's SVDs and pseudo-inverses: :math:`W = J_s L^{-T}`,
the projector :math:`P_s = I - W^+ W`, :math:`C = P_s L^{-1} S^T`, :math:`P_0 = C C^+`, one
SVD of :math:`B_k P_{k-1}` per level with the dense projector update, :math:`\\Gamma = C^+(z -
z_0)`, the contact forces :math:`f = \\Lambda_s(c_s - J_s A^{-1}(S^T\\Gamma - h))` and the
internal-force least squares over an orthonormal basis of the null space of :math:`C`.
The solver must equal it to round-off on random problems: SPD mass matrices, full-rank,
redundant and absent (flight) supports, full-rank, rank-deficient and conflicting levels,
exact and damped inverses, with and without force weights.
"""

from __future__ import annotations

import numpy as np
import pytest

from taskprio.control.wholebody import (
    RANK_RCOND,
    WholeBodyController,
    WholeBodyResult,
    factorize_support,
    force_weights,
    resolve_wholebody,
    support_jacobian,
)
from taskprio.errors import TaskprioError
from taskprio.hierarchy.velocity import LOST_DIRECTION_TOL
from taskprio.inverses import Damped, InversePolicy, Pinv
from taskprio.scenarios.wholebody_cases import humanoid
from taskprio.stack import Stack
from taskprio.tasks import ComTask, JointLimitTask, PostureTask

Array = np.ndarray
REL = 1e-10


def reference(
    levels: list[tuple[Array, Array]],
    A: Array,
    h: Array,
    Js: Array,
    cs: Array,
    n_base: int,
    policies: list[InversePolicy],
    weights: Array | None,
) -> tuple[Array, Array, Array, list[tuple[float, float, int]], int, int]:
    """tau, qddot, f, per-level (sigma, damping, rank), rank of J_s, rank of C, and the scale
    of f (its largest entry before the distribution, which may bring f to zero)."""
    n = A.shape[0]
    L = np.linalg.cholesky(A)
    Li = np.linalg.inv(L)
    S = np.eye(n)[n_base:]
    if Js.shape[0]:
        W = Js @ Li.T
        Wp = np.linalg.pinv(W, rcond=RANK_RCOND)
        Ps = np.eye(n) - Wp @ W
        z0 = -Ps @ Li @ h + Wp @ cs
        rs = int(np.linalg.matrix_rank(W, tol=RANK_RCOND * np.linalg.norm(W, 2)))
    else:
        Ps, z0, rs = np.eye(n), -Li @ h, 0
    C = Ps @ Li @ S.T
    Cp = np.linalg.pinv(C, rcond=RANK_RCOND)
    rc = int(np.linalg.matrix_rank(C, tol=RANK_RCOND * np.linalg.norm(C, 2)))
    P = C @ Cp
    z = z0.copy()
    diags = []
    for (J, a), policy in zip(levels, policies):
        B = J @ Li.T
        tol = LOST_DIRECTION_TOL * np.linalg.norm(B)
        u, s, vt = np.linalg.svd(B @ P)
        r = int(np.count_nonzero(s > tol))
        lam2 = 0.0
        if r:
            f, lam2 = policy.filter(s[:r])
            z = z + vt[:r].T @ (f * (u[:, :r].T @ (a - B @ z)))
            P = P - vt[:r].T @ vt[:r]
        diags.append((float(s[-1]) if r == J.shape[0] else 0.0, float(np.sqrt(lam2)), r))
    gamma = Cp @ (z - z0)
    if Js.shape[0]:
        Ainv = np.linalg.inv(A)
        Lam = Wp.T @ Wp  # (J_s A^-1 J_s^T)^+ = (W W^T)^+

        def forces(g: Array) -> Array:
            return np.asarray(Lam @ (cs - Js @ Ainv @ (S.T @ g - h)))

        f = forces(gamma)
        f_scale = float(np.max(np.abs(f)))
        if weights is not None and rc < n - n_base:
            Nc = np.linalg.svd(C)[2][rc:].T
            K = -Lam @ Js @ Ainv @ S.T @ Nc
            y = np.linalg.lstsq(weights[:, None] * K, -(weights * f), rcond=RANK_RCOND)[0]
            gamma = gamma + Nc @ y
            f = forces(gamma)
            f_scale = max(f_scale, float(np.max(np.abs(f))))
    else:
        f, f_scale = np.zeros(0), 0.0
    tau = np.concatenate([np.zeros(n_base), gamma])
    return tau, Li.T @ z, f, diags, rs, rc, f_scale


def _spd(rng: np.random.Generator, n: int) -> Array:
    Q = np.linalg.qr(rng.normal(size=(n, n)))[0]
    return np.asarray(Q @ np.diag(np.logspace(-2, 1, n)) @ Q.T)


def _low_rank(rng: np.random.Generator, m: int, n: int, r: int) -> Array:
    return np.asarray(rng.normal(size=(m, r)) @ rng.normal(size=(r, n)))


def _support(rng: np.random.Generator, kind: str, n: int) -> Array:
    if kind == "flight":
        return np.zeros((0, n))
    if kind == "two_feet":
        return rng.normal(size=(12, n))
    if kind == "redundant":  # 4 corner points per foot: 24 rows of rank 12
        return _low_rank(rng, 24, n, 12)
    if kind == "one_point":  # fewer constraints than the base
        return rng.normal(size=(3, n))
    raise AssertionError(kind)


def _levels(rng: np.random.Generator, n: int, kind: str) -> list[tuple[Array, Array]]:
    if kind == "full":
        Js = [rng.normal(size=(m, n)) for m in (3, 6, n - 6)]
    elif kind == "rank_deficient":
        Js = [_low_rank(rng, 4, n, 2), rng.normal(size=(5, n)), _low_rank(rng, n - 6, n, 9)]
    elif kind == "conflicting":  # the second level repeats rows of the first, and more
        J1 = rng.normal(size=(4, n))
        J2 = np.vstack([J1[:2], J1[2] + J1[3], rng.normal(size=(3, n))])
        Js = [J1, J2, rng.normal(size=(2 * n, n))]
    else:
        raise AssertionError(kind)
    return [(J, rng.normal(size=J.shape[0])) for J in Js]


def _check(res: WholeBodyResult, ref: tuple, tol: float = REL) -> None:
    tau, qdd, f, diags, rs, rc, f_scale = ref
    assert res.support_rank == rs and res.torque_rank == rc
    for got, want, scale in (
        (res.tau, tau, float(np.max(np.abs(tau), initial=0.0))),
        (res.qddot, qdd, float(np.max(np.abs(qdd)))),
        (res.contact_forces, f, f_scale),
    ):
        assert got.shape == want.shape
        assert float(np.max(np.abs(got - want), initial=0.0)) <= tol * scale
    assert len(res.levels) == len(diags)
    for d, (sigma, lam, rank) in zip(res.levels, diags):
        assert d.rank == rank
        assert d.sigma_min == pytest.approx(sigma, rel=tol, abs=0.0)
        assert d.damping == pytest.approx(lam, rel=tol, abs=0.0)


@pytest.mark.parametrize("support", ["two_feet", "redundant", "one_point", "flight"])
@pytest.mark.parametrize("levels", ["full", "rank_deficient", "conflicting"])
@pytest.mark.parametrize("weighted", [False, True])
@pytest.mark.parametrize("inverse", ["pinv", "mixed"])
def test_equals_dense_reference(
    support: str, levels: str, weighted: bool, inverse: str, rng: np.random.Generator
) -> None:
    for n, n_base in ((20, 6), (38, 6), (14, 0)):
        A, h = _spd(rng, n), rng.normal(size=n)
        Js = _support(rng, support, n)
        cs = rng.normal(size=Js.shape[0])
        mats = _levels(rng, n, levels)
        policies: list[InversePolicy] = (
            [Pinv()] * len(mats) if inverse == "pinv" else [Damped(0.05), Pinv(), Damped(0.3)]
        )
        w = rng.uniform(0.05, 10.0, size=Js.shape[0]) if weighted else None
        ref = reference(mats, A, h, Js, cs, n_base, policies, w)
        kw = {
            "mass_matrix": A,
            "bias": h,
            "support": Js,
            "support_acceleration": cs,
            "n_base": n_base,
            "inverse": None if inverse == "pinv" else policies,
            "force_weights": w,
        }
        res = resolve_wholebody(mats, **kw)  # type: ignore[arg-type]
        assert np.all(res.tau[:n_base] == 0.0)
        _check(res, ref)
        # The same with a factorization shared between solves.
        fac = factorize_support(A, h, Js, cs, n_base=n_base)
        _check(resolve_wholebody(mats, factorization=fac, **kw), ref)  # type: ignore[arg-type]
        # No levels: the torque only keeps the contacts.
        ref0 = reference([], A, h, Js, cs, n_base, [], w)
        _check(resolve_wholebody([], **{**kw, "inverse": None}), ref0)  # type: ignore[arg-type]


def test_level_without_freedom_left(rng: np.random.Generator) -> None:
    """Levels below one that takes every torque direction get rank 0 and sigma 0."""
    n = 20
    A, h = _spd(rng, n), rng.normal(size=n)
    Js = rng.normal(size=(12, n))
    cs = rng.normal(size=12)
    mats = [(rng.normal(size=(n, n)), rng.normal(size=n)), (rng.normal(size=(3, n)), np.ones(3))]
    ref = reference(mats, A, h, Js, cs, 6, [Pinv(), Pinv()], None)
    res = resolve_wholebody(mats, mass_matrix=A, bias=h, support=Js, support_acceleration=cs)
    _check(res, ref)
    assert res.levels[1].rank == 0 and res.levels[1].sigma_min == 0.0


def test_rejects_bad_levels(rng: np.random.Generator) -> None:
    n = 10
    kw = {
        "mass_matrix": _spd(rng, n),
        "bias": np.zeros(n),
        "support": np.zeros((0, n)),
        "support_acceleration": np.zeros(0),
    }
    with pytest.raises(TaskprioError, match="zero rows"):
        resolve_wholebody([(np.zeros((0, n)), np.zeros(0))], **kw)  # type: ignore[arg-type]
    with pytest.raises(TaskprioError, match="rows"):
        resolve_wholebody([(np.ones((2, n)), np.zeros(3))], **kw)  # type: ignore[arg-type]
    with pytest.raises(TaskprioError, match="finite"):
        resolve_wholebody([(np.full((2, n), np.nan), np.zeros(2))], **kw)  # type: ignore[arg-type]


@pytest.mark.parametrize("name", ["g1", "talos"])
def test_controller_tick_equals_public_resolver(name: str, rng: np.random.Generator) -> None:
    """The controller's internal path (no re-validation, results finished only for the last
    joint-limit activation) equals resolve_wholebody on the final assembly of the tick."""
    robot, _, contacts, q0 = humanoid(name)
    stack = Stack(
        [
            [JointLimitTask("joint_limits", robot)],
            [ComTask("com", robot.com + np.array([0.02, 0.0, -0.03]), kp=40.0)],
            [PostureTask("posture", q0[7:], kp=30.0)],
        ]
    )
    ctrl = WholeBodyController(robot, stack, contacts)
    for _ in range(3):
        q = q0.copy()
        q[7:] += 0.05 * rng.normal(size=q.size - 7)
        v = 0.3 * rng.normal(size=robot.nv)
        out = ctrl(0.0, q, v)
        res = ctrl.last_result
        assert res is not None
        asm = stack.assemble(robot, acceleration=True)
        Js, drift = support_jacobian(robot, contacts)
        ref = resolve_wholebody(
            asm.mats,
            mass_matrix=robot.mass_matrix,
            bias=robot.nonlinear_effects,
            support=Js,
            support_acceleration=-drift - ctrl.contact_damping * (Js @ robot.v),
            force_weights=force_weights(contacts),
        )
        scale = float(np.abs(ref.tau).max())
        np.testing.assert_allclose(res.tau, ref.tau, rtol=0, atol=REL * scale)
        np.testing.assert_allclose(
            res.qddot, ref.qddot, rtol=0, atol=1e-9 * np.abs(ref.qddot).max()
        )
        assert [d.rank for d in res.levels] == [d.rank for d in ref.levels]
        clipped = np.clip(ref.tau, -ctrl.torque_limits, ctrl.torque_limits)
        np.testing.assert_allclose(out.command, clipped, rtol=0, atol=REL * scale)
