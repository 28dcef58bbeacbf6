"""The fast resolvers equal the reference recursion of taskprio.hierarchy.velocity.

Every backend (the compiled numba kernel, the NumPy path) against
``resolve_velocity`` / ``resolve_acceleration`` on random, rank-deficient, conflicting,
near-singular, identity-terminated and selection-terminated stacks, for every method x inverse x
projector combination, with and without a weight.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable

import numpy as np
import pytest

from taskprio.errors import TaskprioError
from taskprio.hierarchy import resolve_acceleration, resolve_velocity
from taskprio.hierarchy.fast import (
    EQUALITY_RTOL,
    HAVE_NUMBA,
    resolve_acceleration_fast,
    resolve_velocity_fast,
    resolve_velocity_stacked,
)
from taskprio.inverses import Damped, LowIsotropic, Pinv, VariableDamping

Levels = list[tuple[np.ndarray, np.ndarray]]

BACKENDS = ["numpy", *(["numba"] if HAVE_NUMBA else [])]
#: The method x projector pairs the resolvers accept (nakamura refuses the damped projector;
#: test_rejected_combination checks that both paths refuse it alike).
COMBINATIONS = [("nakamura", "exact"), ("chiaverini", "exact"), ("chiaverini", "damped")]
INVERSES = {
    "pinv": "pinv",
    "pinv_rcond": Pinv(rcond=1e-3),
    "damped": Damped(damping=0.1),
    # eps above every singular value: the variable damping is always active.
    "variable": VariableDamping(eps=50.0, lambda_max=0.3),
    "variable_off": VariableDamping(eps=1e-9, lambda_max=0.3),
    "low_isotropic": LowIsotropic(eps=50.0, lambda_max=0.3, beta=0.01),
}

#: Near-singular stacks amplify round-off by their condition number (~1e4 here) in both
#: implementations; the agreement is then cond * EQUALITY_RTOL.
NEAR_SINGULAR_RTOL = 1e4 * EQUALITY_RTOL


def _random(rng: np.random.Generator, n: int, sizes: list[int]) -> Levels:
    return [(rng.normal(size=(m, n)), rng.normal(size=m)) for m in sizes]


def _rank_deficient(rng: np.random.Generator, n: int) -> Levels:
    a = rng.normal(size=(2, n))
    J1 = rng.normal(size=(5, 2)) @ a  # 5 rows of rank 2
    J2 = np.vstack([a[0], rng.normal(size=(2, n))])  # one row already fixed by level 1
    return [(J1, rng.normal(size=5)), (J2, rng.normal(size=3)), (np.eye(n), rng.normal(size=n))]


def _conflicting(rng: np.random.Generator, n: int) -> Levels:
    J1 = rng.normal(size=(4, n))
    J2 = rng.normal(size=(3, 4)) @ J1  # entirely in the row space of level 1
    J3 = rng.normal(size=(2, n))
    return [(J1, rng.normal(size=4)), (J2, rng.normal(size=3)), (J3, rng.normal(size=2))]


def _near_singular(rng: np.random.Generator, n: int) -> Levels:
    u, _, vt = np.linalg.svd(rng.normal(size=(6, n)), full_matrices=False)
    J1 = (u * np.array([3.0, 2.0, 1.0, 0.5, 0.2, 1e-4])) @ vt
    J2 = rng.normal(size=(3, n))
    return [(J1, rng.normal(size=6)), (J2, rng.normal(size=3)), (2.0 * np.eye(n), np.ones(n))]


def _floating_base(rng: np.random.Generator, n: int) -> Levels:
    """Two 6-D feet, a CoM and a posture on the joints only (a selection of n - 6 rows)."""
    S = np.zeros((n - 6, n))
    S[:, 6:] = np.eye(n - 6)
    return [
        *_random(rng, n, [6, 6, 3]),
        (0.5 * S, rng.normal(size=n - 6)),
    ]


def _base_free(rng: np.random.Generator, n: int) -> Levels:
    """A hand task on the joints only: the posture (joints) loses no direction, the base is free."""
    J1 = np.zeros((6, n))
    J1[:, 6:] = rng.normal(size=(6, n - 6))
    S = np.zeros((n - 6, n))
    S[:, 6:] = np.eye(n - 6)
    return [(J1, rng.normal(size=6)), (S, rng.normal(size=n - 6))]


def _lost_posture(rng: np.random.Generator, n: int) -> Levels:
    """Higher levels fix pure joint directions: the selection level loses exactly those."""
    J1 = np.zeros((3, n))
    J1[0, 7] = 1.0
    J1[1, 8] = 2.0
    J1[2, 6:] = rng.normal(size=n - 6)
    S = np.zeros((n - 6, n))
    S[:, 6:] = np.eye(n - 6)
    return [(J1, rng.normal(size=3)), (S, rng.normal(size=n - 6))]


STACKS: dict[str, Callable[[np.random.Generator], Levels]] = {
    "random": lambda rng: _random(rng, 9, [6, 3, 9]),
    "random_wide": lambda rng: _random(rng, 30, [6, 6, 3, 10]),
    "large_level": lambda rng: _random(rng, 30, [6, 16, 4]),
    "tall_level": lambda rng: _random(rng, 5, [2, 8]),
    "identity_last": lambda rng: [*_random(rng, 9, [6, 3]), (np.eye(9), rng.normal(size=9))],
    "identity_only": lambda rng: [(np.eye(7), rng.normal(size=7))],
    "rank_deficient": lambda rng: _rank_deficient(rng, 9),
    "conflicting": lambda rng: _conflicting(rng, 9),
    "floating_base": lambda rng: _floating_base(rng, 20),
    "base_free": lambda rng: _base_free(rng, 14),
    "lost_posture": lambda rng: _lost_posture(rng, 14),
    "zero_level": lambda rng: [(np.zeros((3, 6)), np.ones(3)), (np.eye(6), np.ones(6))],
}


def test_rejected_combination() -> None:
    levels = _random(np.random.default_rng(0), 5, [2, 5])
    kw = {"method": "nakamura", "projector": "damped"}
    with pytest.raises(TaskprioError) as ref:
        resolve_velocity(levels, **kw)
    with pytest.raises(TaskprioError) as got:
        resolve_velocity_fast(levels, **kw)
    assert str(got.value) == str(ref.value)


def _assert_same(ref: object, got: object, rtol: float, x_attr: str) -> None:
    x_ref = getattr(ref, x_attr)
    x = getattr(got, x_attr)
    scale = max(1.0, float(np.max(np.abs(x_ref))))
    np.testing.assert_allclose(x, x_ref, rtol=0.0, atol=rtol * scale)
    assert len(got.levels) == len(ref.levels)  # type: ignore[attr-defined]
    for a, b in zip(ref.levels, got.levels):  # type: ignore[attr-defined]
        assert b.rank == a.rank
        np.testing.assert_allclose(b.sigma_min, a.sigma_min, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(b.damping, a.damping, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(b.residual, a.residual, rtol=0.0, atol=rtol * scale * 100)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize(("method", "projector"), COMBINATIONS)
@pytest.mark.parametrize("inverse", list(INVERSES))
@pytest.mark.parametrize("stack", list(STACKS))
def test_velocity_equals_reference(
    stack: str, inverse: str, method: str, projector: str, backend: str
) -> None:
    rng = np.random.default_rng(sorted(STACKS).index(stack))
    levels = STACKS[stack](rng)
    kw = {"method": method, "inverse": INVERSES[inverse], "projector": projector}
    ref = resolve_velocity(levels, **kw)
    got = resolve_velocity_fast(levels, backend=backend, **kw)
    _assert_same(ref, got, EQUALITY_RTOL, "qdot")


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize(("method", "projector"), COMBINATIONS)
@pytest.mark.parametrize("inverse", ["pinv", "damped", "variable"])
def test_near_singular_within_documented_tolerance(
    inverse: str, method: str, projector: str, backend: str
) -> None:
    levels = _near_singular(np.random.default_rng(3), 9)
    kw = {"method": method, "inverse": INVERSES[inverse], "projector": projector}
    _assert_same(
        resolve_velocity(levels, **kw),
        resolve_velocity_fast(levels, backend=backend, **kw),
        NEAR_SINGULAR_RTOL,
        "qdot",
    )


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize(("method", "projector"), COMBINATIONS)
def test_weighted_acceleration_equals_reference(method: str, projector: str, backend: str) -> None:
    rng = np.random.default_rng(7)
    n = 9
    levels = [*_random(rng, n, [6, 3]), (np.eye(n), rng.normal(size=n))]
    a = rng.normal(size=(n, n))
    W = a @ a.T + n * np.eye(n)
    kw = {"method": method, "projector": projector, "weight": W}
    _assert_same(
        resolve_acceleration(levels, **kw),
        resolve_acceleration_fast(levels, backend=backend, **kw),
        EQUALITY_RTOL,
        "qddot",
    )


@pytest.mark.parametrize("backend", BACKENDS)
def test_per_level_inverses(backend: str) -> None:
    rng = np.random.default_rng(11)
    levels = _floating_base(rng, 16)
    inv = [Damped(damping=0.05), "pinv", VariableDamping(eps=50.0, lambda_max=0.2), "pinv"]
    _assert_same(
        resolve_velocity(levels, inverse=inv),
        resolve_velocity_fast(levels, inverse=inv, backend=backend),
        EQUALITY_RTOL,
        "qdot",
    )


def test_many_random_stacks() -> None:
    rng = np.random.default_rng(0)
    for _ in range(200):
        n = int(rng.integers(3, 16))
        sizes = [int(rng.integers(1, n + 1)) for _ in range(int(rng.integers(1, 5)))]
        levels = _random(rng, n, sizes)
        for method, projector in COMBINATIONS:
            kw = {"method": method, "projector": projector}
            _assert_same(
                resolve_velocity(levels, **kw),
                resolve_velocity_fast(levels, **kw),
                EQUALITY_RTOL,
                "qdot",
            )


def test_user_policy_goes_to_the_reference() -> None:
    class Halved(Pinv):
        def filter(self, s: np.ndarray) -> tuple[np.ndarray, float]:
            f, lam2 = super().filter(s)
            return 0.5 * f, lam2

    levels = _random(np.random.default_rng(5), 7, [3, 7])
    ref = resolve_velocity(levels, inverse=Halved())
    got = resolve_velocity_fast(levels, inverse=Halved())
    np.testing.assert_array_equal(got.qdot, ref.qdot)


def test_accepts_lists_like_the_reference() -> None:
    J = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
    got = resolve_velocity_fast([(J, [1, 2])])
    np.testing.assert_allclose(got.qdot, [1.0, 2.0, 0.0], atol=1e-15)


@pytest.mark.parametrize("backend", BACKENDS)
def test_errors_as_the_reference(backend: str) -> None:
    J = np.eye(3)
    with pytest.raises(TaskprioError, match="non-empty"):
        resolve_velocity_fast([], backend=backend)
    with pytest.raises(TaskprioError, match="NaN"):
        resolve_velocity_fast([(J, np.array([1.0, np.nan, 0.0]))], backend=backend)
    with pytest.raises(TaskprioError, match="NaN"):
        resolve_velocity_fast([(np.full((3, 3), np.inf), np.zeros(3))], backend=backend)
    with pytest.raises(TaskprioError, match="methods are"):
        resolve_velocity_fast([(J, np.zeros(3))], method="x", backend=backend)
    with pytest.raises(TaskprioError, match="projectors are"):
        resolve_velocity_fast([(J, np.zeros(3))], projector="x", backend=backend)
    with pytest.raises(TaskprioError, match="zero columns"):
        resolve_velocity_fast([(np.zeros((2, 0)), np.zeros(2))], backend=backend)
    with pytest.raises(TaskprioError, match="zero rows"):
        resolve_velocity_fast([(np.zeros((0, 3)), np.zeros(0))], backend=backend)


def test_unknown_backend() -> None:
    with pytest.raises(TaskprioError, match="backends are"):
        resolve_velocity_fast([(np.eye(2), np.zeros(2))], backend="gpu")


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("stack", ["random", "floating_base", "lost_posture", "rank_deficient"])
def test_stacked_entry_equals_reference(stack: str, backend: str) -> None:
    levels = STACKS[stack](np.random.default_rng(21))
    J = np.concatenate([lv[0] for lv in levels])
    b = np.concatenate([lv[1] for lv in levels])
    sizes = tuple(lv[0].shape[0] for lv in levels)
    for method, projector in (("nakamura", "exact"), ("chiaverini", "damped")):
        kw = {"method": method, "projector": projector}
        _assert_same(
            resolve_velocity(levels, **kw),
            resolve_velocity_stacked(J, b, sizes, backend=backend, **kw),
            EQUALITY_RTOL,
            "qdot",
        )


def test_stacked_entry_rejects_mismatched_sizes() -> None:
    with pytest.raises(TaskprioError, match="sizes"):
        resolve_velocity_stacked(np.eye(3), np.zeros(3), (2,))
    with pytest.raises(TaskprioError, match="sizes"):
        resolve_velocity_stacked(np.eye(3), np.zeros(3), (3, 0))
    with pytest.raises(TaskprioError, match="NaN"):
        resolve_velocity_stacked(np.eye(3), np.array([0.0, np.nan, 0.0]), (3,))


def test_without_numba_falls_back_to_numpy() -> None:
    code = (
        "import sys; sys.modules['numba'] = None\n"
        "import numpy as np\n"
        "from taskprio.hierarchy import fast, resolve_velocity\n"
        "assert not fast.HAVE_NUMBA and fast.BACKEND == 'numpy'\n"
        "rng = np.random.default_rng(0)\n"
        "lv = [(rng.normal(size=(6, 9)), rng.normal(size=6)), (np.eye(9), rng.normal(size=9))]\n"
        "d = np.abs(fast.resolve_velocity_fast(lv).qdot - resolve_velocity(lv).qdot).max()\n"
        "assert d < 1e-12, d\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def _spd(rng: np.random.Generator, n: int) -> np.ndarray:
    a = rng.normal(size=(n, n))
    return a @ a.T + n * np.eye(n)


@pytest.mark.parametrize("stack", sorted(STACKS))
@pytest.mark.parametrize("inverse", ["pinv", "damped", "variable", "low_isotropic"])
def test_torque_fast_recursion_equals_reference(
    stack: str, inverse: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """resolve_torque's compiled recursion on J L^-T equals the reference recursion."""
    from taskprio.hierarchy import torque as torque_module

    rng = np.random.default_rng(31)
    levels = STACKS[stack](rng)
    n = levels[0][0].shape[1]
    M, h = _spd(rng, n), rng.normal(size=n)
    kw = {"mass_matrix": M, "bias": h, "inverse": INVERSES[inverse]}
    fast_res = torque_module.resolve_torque(levels, **kw)
    calls: list[int] = []
    real = torque_module.recursion_stacked
    monkeypatch.setattr(torque_module, "recursion_stacked", lambda *a: calls.append(1) or real(*a))
    torque_module.resolve_torque(levels, **kw)
    assert calls  # the fast recursion is the one resolve_torque runs
    monkeypatch.setattr(torque_module, "recursion_stacked", lambda *a: None)
    ref = torque_module.resolve_torque(levels, **kw)
    scale = max(1.0, float(np.max(np.abs(ref.tau))))
    assert np.max(np.abs(fast_res.tau - ref.tau)) <= EQUALITY_RTOL * scale
    qscale = max(1.0, float(np.max(np.abs(ref.qddot))))
    assert np.max(np.abs(fast_res.qddot - ref.qddot)) <= EQUALITY_RTOL * qscale
    for a, b in zip(fast_res.levels, ref.levels):
        assert a.rank == b.rank
        assert abs(a.sigma_min - b.sigma_min) <= EQUALITY_RTOL * max(1.0, b.sigma_min)
        assert abs(a.damping - b.damping) <= EQUALITY_RTOL * max(1.0, b.damping)


def test_stack_tick_equals_the_reference_resolver() -> None:
    """The Stack's preallocated assembly + fast resolver give the reference's answer."""
    import taskprio as tp
    from taskprio.hierarchy import velocity as ref
    from taskprio.stack import Stack
    from taskprio.tasks import ComTask, FrameTask, JointTask, PositionTask, PostureTask

    robot = tp.Robot.from_example_robot_data("g1")
    rng = np.random.default_rng(4)
    q = robot.random_configuration(rng)
    v = rng.normal(size=robot.nv)
    robot.update(q, v)
    hand = robot.frame_names[-1]
    stack = Stack(
        [
            FrameTask("foot", "left_ankle_roll_link", robot.frame_transform(hand), kp=2.0),
            [
                PositionTask("hand", hand, [0.2, 0.1, 0.9], mask=[1, 0, 1], weight=2.0),
                JointTask("j", robot.joint_names[3], 0.3),
            ],
            ComTask("com", [0.0, 0.0, 0.7]),
            PostureTask("posture", robot.neutral(), kp=0.5),
        ]
    )
    for accel in (False, True):
        res = stack.acceleration(robot) if accel else stack.velocity(robot)
        asm = stack._assemble_lists(robot, stack._levels, accel)
        expect = ref._resolve(asm.mats, "nakamura", "pinv", "exact", None)
        got = res.qddot if accel else res.qdot  # type: ignore[attr-defined]
        assert np.max(np.abs(got - expect[0])) <= EQUALITY_RTOL * max(1.0, np.abs(expect[0]).max())
        for e, e_ref in zip(res.errors, asm.errors):
            np.testing.assert_allclose(e, e_ref, rtol=0, atol=1e-15)
