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
    contact_report,
    convex_hull,
    factorize_support,
    force_weights,
    resolve_wholebody,
    support_jacobian,
    support_margin,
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
    """The controller's tick (joint limits activated inside the engine) equals
    resolve_wholebody on the rows it kept."""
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
        limits = stack.task("joint_limits")
        kept = limits.active  # type: ignore[attr-defined]  # the rows the engine activated
        problem = stack.build(robot, acceleration=True)  # every candidate row
        candidates = limits.active  # type: ignore[attr-defined]
        levels = [problem.level(k) for k in range(len(problem.sizes))]
        J0, b0 = levels[0]
        levels[0] = (J0[kept[candidates]], b0[kept[candidates]])
        Js, drift = support_jacobian(robot, contacts)
        ref = resolve_wholebody(
            [lv for lv in levels if lv[0].shape[0]],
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
        assert [d.rank for d in res.levels if d.residual.size] == [d.rank for d in ref.levels]
        clipped = np.clip(ref.tau, -ctrl.torque_limits, ctrl.torque_limits)
        np.testing.assert_allclose(out.command, clipped, rtol=0, atol=REL * scale)


# ----------------------------------------------------------------------------- geometry
def _margin_reference(p: Array, poly: Array) -> float:
    """Signed distance to a convex CCW polygon: min over the edges' lines inside; outside,
    the largest distance to an edge segment the point is outside of."""
    e = np.roll(poly, -1, axis=0) - poly
    rel = p - poly
    d = (e[:, 0] * rel[:, 1] - e[:, 1] * rel[:, 0]) / np.linalg.norm(e, axis=1)
    if d.min() >= 0:
        return float(d.min())
    s = np.clip(np.sum(rel * e, axis=1) / np.sum(e * e, axis=1), 0.0, 1.0)
    gap = np.linalg.norm(rel - s[:, None] * e, axis=1)
    return -float(np.max(np.where(d < 0, gap, 0.0)))


def test_hull_and_margin_against_references(rng: np.random.Generator) -> None:
    from scipy.spatial import ConvexHull

    for k in (3, 5, 8, 20):
        pts = rng.normal(size=(k, 2))
        hull = convex_hull(pts)
        ref = pts[ConvexHull(pts).vertices]  # counter-clockwise
        start = int(np.flatnonzero(np.all(ref == hull[0], axis=1))[0])
        np.testing.assert_array_equal(hull, np.roll(ref, -start, axis=0))
        for p in rng.normal(scale=1.5, size=(20, 2)):
            assert support_margin(p, hull) == pytest.approx(_margin_reference(p, hull), abs=1e-14)
    # Duplicates and collinear points.
    square = convex_hull([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0], [1, 1], [0.5, 0.5]])
    np.testing.assert_array_equal(square, [[0, 0], [1, 0], [1, 1], [0, 1]])
    assert convex_hull([[1.0, 2.0], [1.0, 2.0]]).shape == (1, 2)
    assert convex_hull(np.zeros((0, 2))).shape == (0, 2)
    assert support_margin([0.0, 0.0], square[:2]) == -np.inf


def test_flat_foot_report_against_numpy(rng: np.random.Generator) -> None:
    robot, _, contacts, q0 = humanoid("talos")
    q = q0.copy()
    q[7:] += 0.1 * rng.normal(size=q.size - 7)
    robot.update(q)
    for _ in range(5):
        # Some forces leave the friction cone, some CoPs the sole.
        scale, mean = [150, 150, 100, 30, 30, 30], [0, 0, 300, 0, 0, 0]
        f = rng.normal(size=12) * np.tile(scale, 2) + np.tile(mean, 2)
        rep = contact_report(robot, contacts, f)
        for i, c in enumerate(contacts):
            T = robot.data.oMf[robot.frame_id(c.frame)]
            R, o = np.asarray(T.rotation), np.asarray(T.translation)
            centre = o + R @ c.points.mean(axis=0)
            F, M = f[6 * i : 6 * i + 3], f[6 * i + 3 : 6 * i + 6]
            Mc = M + np.cross(o - centre, F)
            fn = float(c.normal @ F)
            ft = float(np.linalg.norm(F - fn * c.normal))
            cop = (R.T @ (centre + np.cross(c.normal, Mc) / fn - o))[:2]
            np.testing.assert_allclose(rep.wrench[i], np.concatenate([F, Mc]), rtol=1e-13)
            assert rep.normal_force[i] == pytest.approx(fn, rel=1e-13)
            assert rep.friction_violation[i] == pytest.approx(
                max(0.0, ft - c.friction * fn), rel=1e-12, abs=1e-12
            )
            np.testing.assert_allclose(rep.cop[i], cop, rtol=1e-12, atol=1e-14)
            want = max(0.0, -_margin_reference(cop, c.sole_polygon))
            assert rep.cop_violation[i] == pytest.approx(want, abs=1e-14)


def test_svd_fallback_and_not_spd(
    rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    """When LAPACK's gesdd reports no convergence the solver takes NumPy's SVD (same
    result); a mass matrix that is not SPD is an error."""
    import taskprio.control.wholebody.support as wb

    n = 20
    A, h = _spd(rng, n), rng.normal(size=n)
    Js, cs = rng.normal(size=(12, n)), rng.normal(size=12)
    mats = _levels(rng, n, "full")
    kw = {"mass_matrix": A, "bias": h, "support": Js, "support_acceleration": cs}
    ref = reference(mats, A, h, Js, cs, 6, [Pinv()] * 3, None)
    gesdd = wb._gesdd

    def failing(a: Array, full_matrices: int) -> tuple[Array, Array, Array, int]:
        u, s, vt, _ = gesdd(a, full_matrices=full_matrices)
        return u, s, vt, 1

    monkeypatch.setattr(wb, "_gesdd", failing)
    _check(resolve_wholebody(mats, **kw), ref)  # type: ignore[arg-type]
    monkeypatch.undo()
    with pytest.raises(TaskprioError, match="positive definite"):
        resolve_wholebody(mats, **{**kw, "mass_matrix": A - 2.0 * np.eye(n)})  # type: ignore[arg-type]


def test_controller_names_a_non_finite_task_row() -> None:
    """A NaN in a task's target or Jacobian stops the controller's tick with a TaskprioError
    that names the level, as resolve_wholebody does."""
    from taskprio.control.wholebody import WholeBodyController
    from taskprio.errors import TaskprioError
    from taskprio.scenarios.wholebody_cases import humanoid
    from taskprio.stack import Stack
    from taskprio.tasks import ComTask, PostureTask
    from taskprio.tasks.base import Task

    robot, _, contacts, q0 = humanoid("g1")
    robot.update(q0)
    com = ComTask("com", robot.com.copy())
    posture = PostureTask("posture", q0)
    v0 = np.zeros(robot.nv)
    ctl = WholeBodyController(robot, Stack([com, posture]), contacts)
    ctl(0.0, q0, v0)
    com.target[0] = np.nan
    with pytest.raises(TaskprioError, match=r"levels\[0\] target contains NaN"):
        ctl(0.002, q0, v0)

    class NanJacobian(Task):
        def _set_value(self, target: object) -> None:
            pass

        def compute(self, robot: object) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            J = np.zeros((1, robot.nv))  # type: ignore[attr-defined]
            J[0, 7] = np.nan
            return np.zeros(1), J, np.zeros(1)

    bad = WholeBodyController(robot, Stack([NanJacobian("bad"), posture]), contacts)
    with pytest.raises(TaskprioError, match=r"levels\[0\] J contains NaN"):
        bad(0.0, q0, v0)
