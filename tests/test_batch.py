"""Batched solves equal B calls of the single resolver, the backends asserted on both sides.

The batch runs the engine's recursion per problem inside a numba prange loop; every test
compares it with ``resolve_velocity`` / ``resolve_acceleration`` / ``resolve`` called once per
problem (the engine's direct call, or the reference for hand-overs), on random, singular,
ill-conditioned, set-based and Panda batches, and checks the boundary errors.
"""

from __future__ import annotations

import numpy as np
import pytest

from taskprio.batch import stack_velocity_batch
from taskprio.errors import TaskprioError
from taskprio.hierarchy import Problem, resolve, resolve_acceleration, resolve_velocity
from taskprio.hierarchy.batch import (
    BatchEntryError,
    resolve_acceleration_batch,
    resolve_velocity_batch,
    solve_batch,
)
from taskprio.inverses import Damped, LowIsotropic, Pinv, VariableDamping
from taskprio.jit import HAVE_NUMBA, numba
from taskprio.robot import Robot
from taskprio.stack import Stack
from taskprio.tasks import FrameTask, JointLimitTask, PositionTask, PostureTask

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="the batch kernel needs numba")

SIZES = (6, 3, 9)
N = 9
COMBINATIONS = [("nakamura", "exact"), ("chiaverini", "exact"), ("chiaverini", "damped")]
INVERSES = {
    "pinv": "pinv",
    "damped": Damped(damping=0.1),
    "variable": VariableDamping(eps=50.0, lambda_max=0.3),  # always active
    "low_isotropic": LowIsotropic(eps=50.0, lambda_max=0.3, beta=0.01),
}
TOL = 1e-12


def levels(J: np.ndarray, b: np.ndarray, sizes: tuple[int, ...]) -> list:
    offs = np.concatenate([[0], np.cumsum(sizes)])
    return [(J[offs[k] : offs[k + 1]], b[offs[k] : offs[k + 1]]) for k in range(len(sizes))]


def mixed_batch(
    rng: np.random.Generator, B: int, smallest: float = 1e-7
) -> tuple[np.ndarray, np.ndarray]:
    """Random, rank-deficient, conflicting and ill-conditioned problems of rows (6, 3, 9).

    The last level is a posture (the identity) in the first half, random in the second;
    every fourth problem's level 1 has singular values down to ``smallest``.
    """
    J = rng.normal(size=(B, sum(SIZES), N))
    b = rng.normal(size=(B, sum(SIZES)))
    J[: B // 2, 9:] = np.eye(N)  # a posture level (a selection level of the engine)
    for i in range(B):
        kind = i % 4
        if kind == 1:  # level 1 of rank 2, one row of level 2 fixed by level 1
            a = rng.normal(size=(2, N))
            J[i, :6] = rng.normal(size=(6, 2)) @ a
            J[i, 6] = a[0]
        elif kind == 2:  # level 2 entirely in the row space of level 1
            J[i, 6:9] = rng.normal(size=(3, 6)) @ J[i, :6]
        elif kind == 3:  # level 1 ill-conditioned (kappa ~ 3 / smallest)
            u, _, vt = np.linalg.svd(J[i, :6], full_matrices=False)
            J[i, :6] = (u * np.array([3.0, 2.0, 1.0, 0.5, 1e-3, smallest])) @ vt
    return J, b


def _close(a: np.ndarray, b: np.ndarray, tol: float = TOL) -> bool:
    scale = max(1.0, float(np.max(np.abs(b))))
    return bool(np.max(np.abs(a - b)) <= tol * scale)


@pytest.mark.parametrize("combo", COMBINATIONS, ids=lambda c: "-".join(c))
@pytest.mark.parametrize("inverse", list(INVERSES))
def test_velocity_batch_equals_single_engine(combo: tuple[str, str], inverse: str) -> None:
    method, projector = combo
    rng = np.random.default_rng(1)
    J, b = mixed_batch(rng, 24)
    res = resolve_velocity_batch(
        J, b, SIZES, method=method, inverse=INVERSES[inverse], projector=projector
    )
    assert res.backend == "compiled"
    assert res.qdot.shape == (24, N) and res.rank.shape == (24, 3) and res.rank.dtype == np.int64
    for i in range(24):
        one = resolve_velocity(
            levels(J[i], b[i], SIZES),
            method=method,
            inverse=INVERSES[inverse],
            projector=projector,
            backend="compiled",
        )
        # LowIsotropic hands the posture's repeated singular value over to the reference.
        assert one.handed_over == res.handed_over[i]
        assert one.backend == ("reference" if one.handed_over else "compiled")
        assert _close(res.qdot[i], one.qdot), i
        for k, level in enumerate(one.levels):
            assert res.rank[i, k] == level.rank
            assert abs(res.sigma_min[i, k] - level.sigma_min) <= TOL * max(1.0, level.sigma_min)
            assert abs(res.damping[i, k] - level.damping) <= TOL
    assert not res.handed_over[12:].any()  # the random last levels: all in the kernel


def test_batch_agrees_with_the_reference_recursion() -> None:
    """The batch (engine) against the single reference: different code on both sides."""
    rng = np.random.default_rng(2)
    J, b = mixed_batch(rng, 8)
    J, b = J[::4], b[::4]  # the random, well-conditioned problems
    res = resolve_velocity_batch(J, b, SIZES, inverse=Damped(damping=0.05))
    assert res.backend == "compiled"
    for i in range(J.shape[0]):
        ref = resolve_velocity(
            levels(J[i], b[i], SIZES), inverse=Damped(damping=0.05), backend="reference"
        )
        assert ref.backend == "reference"
        assert _close(res.qdot[i], ref.qdot, 1e-10)
    on_ref = resolve_velocity_batch(J, b, SIZES, inverse=Damped(damping=0.05), backend="reference")
    assert on_ref.backend == "reference" and not on_ref.handed_over.any()
    assert _close(on_ref.qdot, res.qdot, 1e-10)


def test_acceleration_batch_equals_single() -> None:
    rng = np.random.default_rng(3)
    J, b = mixed_batch(rng, 8)
    res = resolve_acceleration_batch(J, b, SIZES, method="chiaverini", inverse="pinv")
    assert res.backend == "compiled" and res.qddot.shape == (8, N)
    for i in range(8):
        one = resolve_acceleration(
            levels(J[i], b[i], SIZES), method="chiaverini", backend="compiled"
        )
        assert one.backend == "compiled"
        assert _close(res.qddot[i], one.qddot)


def test_hand_overs_are_answered_by_the_reference() -> None:
    """LowIsotropic on a repeated smallest singular value: those problems only."""
    rng = np.random.default_rng(4)
    pol = LowIsotropic(eps=0.5, lambda_max=0.2, beta=0.01)
    sizes = (2, 3)
    J = rng.normal(size=(6, 5, 7))
    b = rng.normal(size=(6, 5))
    J[::2, :2] = 0.0
    J[::2, 0, 0] = J[::2, 1, 1] = 0.01  # two equal singular values below eps
    res = resolve_velocity_batch(J, b, sizes, inverse=pol)
    assert res.backend == "compiled"
    assert res.handed_over.tolist() == [True, False] * 3
    for i in range(6):
        one = resolve_velocity(levels(J[i], b[i], sizes), inverse=pol)
        assert one.handed_over == res.handed_over[i]
        assert one.backend == ("reference" if one.handed_over else "compiled")
        assert _close(res.qdot[i], one.qdot)
        assert res.rank[i].tolist() == [lv.rank for lv in one.levels]


class _Tikhonov:
    """A user inverse policy (no kernel row): the engine hands every problem over."""

    def filter(self, s: np.ndarray) -> tuple[np.ndarray, float]:
        return s / (s * s + 0.01), 0.01


def test_user_policy_hands_every_problem_over() -> None:
    rng = np.random.default_rng(5)
    J, b = mixed_batch(rng, 4)
    res = resolve_velocity_batch(J, b, SIZES, inverse=_Tikhonov())
    assert res.backend == "reference" and res.handed_over.all()
    for i in range(4):
        one = resolve_velocity(levels(J[i], b[i], SIZES), inverse=_Tikhonov())
        assert one.handed_over and one.backend == "reference"
        assert _close(res.qdot[i], one.qdot)


def test_set_based_rows_are_activated_per_problem() -> None:
    rng = np.random.default_rng(6)
    B, n = 12, 7
    sizes = (3, 6, 7)
    J = rng.normal(size=(B, 16, n))
    J[:, :3] = 0.0
    for j in range(3):
        J[:, j, j] = 1.0  # three guarded joints on top
    J[:, 9:] = np.eye(n)
    b = rng.normal(size=(B, 16))
    b[:, :3] = 0.0
    modes = np.zeros((B, 16), dtype=np.int8)
    modes[:, :3] = rng.choice([-1, 1], size=(B, 3))
    modes[::3] = 0  # some problems without candidates
    pols = (Pinv(),) * 3
    sol = solve_batch(J, b, sizes, pols, modes=modes)
    assert sol.backend == "compiled"
    kept = 0
    for i in range(B):
        problem = Problem(J[i], b[i], sizes, policies=pols, modes=modes[i])
        one = resolve(problem, "compiled")
        assert one.backend == "compiled"
        assert np.array_equal(sol.active[i], one.active)
        assert _close(sol.x[i], one.x)
        assert sol.rank[i].tolist() == [lv.rank for lv in one.levels]
        kept += int(one.active[:3].sum())
    assert 0 < kept < 3 * B  # some candidates joined, some did not


def test_thread_count_does_not_change_the_answer() -> None:
    rng = np.random.default_rng(7)
    J, b = mixed_batch(rng, 64)
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = resolve_velocity_batch(J, b, SIZES)
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        many = resolve_velocity_batch(J, b, SIZES)
    finally:
        numba.set_num_threads(before)
    assert np.array_equal(one.qdot, many.qdot) and np.array_equal(one.rank, many.rank)


def test_bad_batches_name_the_argument_and_index() -> None:
    rng = np.random.default_rng(8)
    J, b = mixed_batch(rng, 5)
    with pytest.raises(TaskprioError, match=r"J must have shape \(B, M, n\)"):
        resolve_velocity_batch(J[0], b, SIZES)
    with pytest.raises(TaskprioError, match=r"b must have shape \(B, M\) = \(5, 18\)"):
        resolve_velocity_batch(J, b[:, :17], SIZES)
    with pytest.raises(TaskprioError, match=r"sizes sum to 17"):
        resolve_velocity_batch(J, b, (6, 3, 8))
    with pytest.raises(TaskprioError, match=r"sizes\[1\] is 0"):
        resolve_velocity_batch(J, b, (9, 0, 9))
    with pytest.raises(TaskprioError, match=r"sizes\[2\] must be an integer"):
        resolve_velocity_batch(J, b, (6, 3, 9.0))
    with pytest.raises(TaskprioError, match="complex"):
        resolve_velocity_batch(J + 0j, b, SIZES)
    with pytest.raises(TaskprioError, match="method"):
        resolve_velocity_batch(J, b, SIZES, method="newton")
    with pytest.raises(TaskprioError, match="backend"):
        resolve_velocity_batch(J, b, SIZES, backend="gpu")
    bad = J.copy()
    bad[3, 2, 5] = np.nan
    bad[4, 0, 0] = np.inf
    for backend in ("compiled", "reference"):
        with pytest.raises(BatchEntryError, match=r"J\[3\] has a NaN .* row 2, column 5"):
            resolve_velocity_batch(bad, b, SIZES, backend=backend)
    worse = b.copy()
    worse[1, 7] = np.inf
    with pytest.raises(TaskprioError, match=r"b\[1\] has a NaN or infinite entry at row 7"):
        resolve_acceleration_batch(J, worse, SIZES)
    big = J.copy()
    big[2, 1, 1] = 1e200
    with pytest.raises(TaskprioError, match=r"J\[2\] has an entry of magnitude 1e\+200"):
        resolve_velocity_batch(big, b, SIZES)


def _panda_stack(robot: Robot, q: np.ndarray, limits: bool) -> Stack:
    robot.update(q)
    target = robot.frame_transform("panda_hand")
    target.translation[0] += 0.10
    levels: list = [
        FrameTask("hand", "panda_hand", target, kp=5.0),
        PositionTask("elbow", "panda_link4", robot.frame_position("panda_link4")),
        PostureTask("posture", q, kp=1.0),
    ]
    if limits:
        levels.insert(0, JointLimitTask("limits", robot, band=0.3))
    return Stack(levels, inverse=VariableDamping(eps=0.04, lambda_max=0.04))


@pytest.mark.parametrize("limits", [False, True], ids=["three-levels", "joint-limits"])
def test_stack_velocity_batch_equals_stack_velocity(panda: Robot, limits: bool) -> None:
    rng = np.random.default_rng(9)
    q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8, 0.02, 0.02])
    stack = _panda_stack(panda, q0, limits)
    Q = np.array([panda.random_configuration(rng) for _ in range(16)])
    panda.update(q0)
    before = stack["limits"].active if limits else None
    res = stack_velocity_batch(stack, panda, Q)
    assert np.array_equal(panda.q, q0)  # the robot's state is restored, and the tasks'
    if limits:
        assert np.array_equal(stack["limits"].active, before)
    assert res.backend == "compiled" and not res.handed_over.any()
    assert res.fill == ("python" if limits else "batched")
    assert res.qdot.shape == (16, panda.nv) and res.sigma_min.shape == (16, len(stack))
    assert res.fill_seconds > 0.0 and res.solve_seconds > 0.0
    if limits:
        assert res.structures > 1  # joints inside their bands differ between configurations
    for i, q in enumerate(Q):
        panda.update(q)
        one = stack.velocity(panda)
        assert one.backend == "compiled" and not one.handed_over
        assert _close(res.qdot[i], one.qdot), i
        assert res.rank[i].tolist() == [lv.rank for lv in one.levels]


def test_stack_velocity_batch_checks_q(panda: Robot) -> None:
    stack = _panda_stack(panda, panda.neutral(), False)
    with pytest.raises(TaskprioError, match=r"Q must be a real array of shape \(B, nq\)"):
        stack_velocity_batch(stack, panda, np.zeros((3, panda.nq - 1)))
    with pytest.raises(TaskprioError, match=r"B >= 1"):
        stack_velocity_batch(stack, panda, np.zeros((0, panda.nq)))
    Q = np.zeros((3, panda.nq))
    Q[1, 2] = np.nan
    with pytest.raises(TaskprioError, match=r"Q\[1\]"):
        stack_velocity_batch(stack, panda, Q)
