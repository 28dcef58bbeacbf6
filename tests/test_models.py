r"""Built-in robot builders against closed forms.

Planar arms: forward kinematics and Jacobian from the sum of :math:`l_i` times the unit
vector at the cumulative angle; the 2-link mass matrix, Coriolis/centrifugal and gravity
terms of the textbook Lagrangian (uniform rods of radius 1 cm, so
:math:`I_{zz} = m (3 r^2 + L^2) / 12` about the centre); the n-link mass matrix from the
centre-of-mass Jacobians. The anthropomorphic arm: its geometry and where its Jacobian loses
rank.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import taskprio as tp
from taskprio.errors import TaskprioError, UnknownNameError
from taskprio.models import ANTHROPOMORPHIC_LENGTHS, anthropomorphic7, planar, snake

ROD_RADIUS = 0.01  # what planar() documents
G = 9.81


def rod_izz(m: float, length: float) -> float:
    return m * (3 * ROD_RADIUS**2 + length**2) / 12


def planar_fk(lengths: np.ndarray, q: np.ndarray) -> np.ndarray:
    theta = np.cumsum(q)
    return np.array([np.sum(lengths * np.cos(theta)), np.sum(lengths * np.sin(theta)), 0.0])


def planar_jacobian(lengths: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Rows x, y and the z rotation of the tip: column i sums over the links after joint i."""
    theta = np.cumsum(q)
    n = len(q)
    J = np.zeros((6, n))
    for i in range(n):
        J[0, i] = -np.sum(lengths[i:] * np.sin(theta[i:]))
        J[1, i] = np.sum(lengths[i:] * np.cos(theta[i:]))
        J[5, i] = 1.0
    return J


# ---------------------------------------------------------------------------- planar
@pytest.mark.parametrize("lengths", [[1.0], [0.5, 0.43, 0.35], [0.3, 0.2, 0.25, 0.4, 0.1]])
def test_planar_forward_kinematics_and_jacobian(lengths: list[float]) -> None:
    ls = np.array(lengths)
    robot = planar(ls)
    assert robot.nq == robot.nv == len(ls) and not robot.floating_base
    rng = np.random.default_rng(0)
    for _ in range(10):
        q = rng.uniform(-math.pi, math.pi, len(ls))
        robot.update(q)
        np.testing.assert_allclose(robot.frame_position("ee"), planar_fk(ls, q), atol=1e-12)
        theta = np.cumsum(q)
        for k in range(len(ls)):  # joint k+1 sits at the tip of link k
            np.testing.assert_allclose(
                robot.frame_position(f"joint{k + 1}"), planar_fk(ls[:k], q[:k]), atol=1e-12
            )
            c, s = math.cos(theta[k]), math.sin(theta[k])
            np.testing.assert_allclose(
                robot.frame_rotation(f"link{k + 1}"),
                np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]),
                atol=1e-12,
            )
        np.testing.assert_allclose(robot.frame_jacobian("ee"), planar_jacobian(ls, q), atol=1e-12)


def two_link_dynamics(
    m: tuple[float, float], length: tuple[float, float], q: np.ndarray, v: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """M, h = C v + g, g of a 2-R arm of uniform rods, gravity -G along y (Spong, ch. 7)."""
    (m1, m2), (l1, l2) = m, length
    c1, c2 = l1 / 2, l2 / 2
    i1, i2 = rod_izz(m1, l1), rod_izz(m2, l2)
    cq2, sq2 = math.cos(q[1]), math.sin(q[1])
    M = np.array(
        [
            [m1 * c1**2 + m2 * (l1**2 + c2**2 + 2 * l1 * c2 * cq2) + i1 + i2,
             m2 * (c2**2 + l1 * c2 * cq2) + i2],
            [m2 * (c2**2 + l1 * c2 * cq2) + i2, m2 * c2**2 + i2],
        ]
    )  # fmt: skip
    hh = -m2 * l1 * c2 * sq2
    coriolis = np.array([hh * (2 * v[0] * v[1] + v[1] ** 2), -hh * v[0] ** 2])
    a1, a12 = math.cos(q[0]), math.cos(q[0] + q[1])
    g = G * np.array([(m1 * c1 + m2 * l1) * a1 + m2 * c2 * a12, m2 * c2 * a12])
    return M, coriolis + g, g


def test_planar_two_link_dynamics_closed_form() -> None:
    masses, lengths = (2.0, 1.5), (0.8, 0.6)
    robot = planar(lengths, masses)
    assert robot.total_mass == pytest.approx(3.5)
    rng = np.random.default_rng(1)
    for _ in range(10):
        q, v = rng.uniform(-math.pi, math.pi, 2), rng.normal(size=2)
        robot.update(q, v)
        M, h, g = two_link_dynamics(masses, lengths, q, v)
        np.testing.assert_allclose(robot.mass_matrix, M, atol=1e-12)
        np.testing.assert_allclose(robot.nonlinear_effects, h, atol=1e-11)
        np.testing.assert_allclose(robot.gravity, g, atol=1e-11)


def test_planar_n_link_mass_matrix_from_com_jacobians() -> None:
    r"""M = sum_k m_k J_ck^T J_ck + I_k a_k a_k^T, a_k = (1, ..., 1, 0, ...) (k + 1 ones)."""
    ls, ms = np.array([0.5, 0.43, 0.35, 0.2]), np.array([30.0, 25.0, 20.0, 5.0])
    robot = planar(ls, ms)
    rng = np.random.default_rng(2)
    n = len(ls)
    for _ in range(5):
        q = rng.uniform(-math.pi, math.pi, n)
        robot.update(q)
        theta = np.cumsum(q)
        M = np.zeros((n, n))
        com_sum = np.zeros(3)
        for k in range(n):
            radii = np.append(ls[:k], ls[k] / 2)  # lever arms up to the centre of link k
            Jc = np.zeros((2, n))
            for i in range(k + 1):
                Jc[0, i] = -np.sum(radii[i:] * np.sin(theta[i : k + 1]))
                Jc[1, i] = np.sum(radii[i:] * np.cos(theta[i : k + 1]))
            a = (np.arange(n) <= k).astype(float)
            M += ms[k] * Jc.T @ Jc + rod_izz(ms[k], ls[k]) * np.outer(a, a)
            com_sum += ms[k] * planar_fk(radii, q[: k + 1])
        np.testing.assert_allclose(robot.mass_matrix, M, atol=1e-11)
        np.testing.assert_allclose(robot.com, com_sum / ms.sum(), atol=1e-12)


def test_planar_gravity_option_and_massless_arm() -> None:
    robot = planar([1.0, 1.0], [1.0, 1.0], gravity=(0.0, 0.0, -9.81))
    robot.update([0.3, -0.2])
    np.testing.assert_allclose(robot.gravity, 0.0, atol=1e-12)  # the plane is horizontal
    kinematic = planar([1.0, 1.0])
    with pytest.raises(TaskprioError, match="has no inertial parameters"):
        _ = kinematic.mass_matrix


@pytest.mark.parametrize(
    "lengths, masses, message",
    [
        ([], None, "lengths must be a non-empty list of positive lengths"),
        ([1.0, -0.5], None, "lengths must be a non-empty list of positive lengths"),
        ([1.0, np.nan], None, "lengths contains NaN or infinite entries"),
        ([1.0, 1.0], [1.0, 2.0, 3.0], "masses must have length 2, got 3"),
        ([1.0, 1.0], [1.0, 0.0], "masses must be positive"),
    ],
)
def test_planar_bad_input(lengths: list[float], masses: list[float] | None, message: str) -> None:
    with pytest.raises(TaskprioError) as info:
        planar(lengths, masses)
    assert str(info.value).startswith(message)


# ---------------------------------------------------------------------------- anthropomorphic
@pytest.fixture
def arm() -> tp.Robot:
    return anthropomorphic7()


def test_anthropomorphic_geometry(arm: tp.Robot) -> None:
    d0, d1, d2, d3 = ANTHROPOMORPHIC_LENGTHS
    assert (arm.nq, arm.nv) == (7, 7)
    expected = {f"joint{i}" for i in range(1, 8)} | {f"link{i}" for i in range(1, 8)}
    assert expected | {"ee", "elbow", "wrist"} <= set(arm.frame_names)
    arm.update(arm.neutral())  # stretched along z
    for frame, height in [("joint2", d0), ("elbow", d0 + d1), ("wrist", d0 + d1 + d2),
                          ("ee", d0 + d1 + d2 + d3)]:  # fmt: skip
        np.testing.assert_allclose(arm.frame_position(frame), [0, 0, height], atol=1e-12)
    assert arm.total_mass == pytest.approx(4 + 4 + 3 + 2.7 + 1.7 + 1.8 + 0.3)
    lo, hi = arm.position_limits
    wide, narrow = math.radians(170), math.radians(120)
    np.testing.assert_allclose(hi, [wide, narrow, wide, narrow, wide, narrow, wide])
    np.testing.assert_allclose(lo, -hi)


def test_anthropomorphic_spherical_shoulder_and_wrist(arm: tp.Robot) -> None:
    rng = np.random.default_rng(3)
    for _ in range(5):
        arm.update(arm.random_configuration(rng))
        # shoulder centre (joint2) moves with no joint; wrist centre with joints 1-4 only
        np.testing.assert_allclose(arm.frame_jacobian("joint2")[:3], 0.0, atol=1e-12)
        np.testing.assert_allclose(arm.frame_jacobian("wrist")[:3, 4:], 0.0, atol=1e-12)
        d = np.linalg.norm(arm.frame_position("wrist") - arm.frame_position("joint2"))
        assert d <= ANTHROPOMORPHIC_LENGTHS[1] + ANTHROPOMORPHIC_LENGTHS[2] + 1e-12


def singular_values(arm: tp.Robot, q: np.ndarray, frame: str, rows: slice) -> np.ndarray:
    arm.update(q)
    return np.linalg.svd(arm.frame_jacobian(frame)[rows], compute_uv=False)


@pytest.mark.parametrize("seed", range(5))
def test_anthropomorphic_singularities(arm: tp.Robot, seed: int) -> None:
    rng = np.random.default_rng(seed)
    q = arm.random_configuration(rng)
    q[[1, 3, 5]] = rng.uniform(0.3, 1.5, 3) * rng.choice([-1, 1], 3)  # away from 0
    full, pos = slice(0, 6), slice(0, 3)
    assert singular_values(arm, q, "ee", full)[-1] > 1e-3  # regular: rank 6
    stretched = q.copy()
    stretched[3] = 0.0
    s = singular_values(arm, stretched, "ee", full)
    assert s[-1] < 1e-12 < s[-2]  # elbow singularity: rank 5
    s = singular_values(arm, stretched, "wrist", pos)
    assert s[-1] < 1e-12 < s[-2]  # the wrist position Jacobian: rank 2
    # ... and the lost direction is the shoulder-wrist line
    arm.update(stretched)
    u = np.linalg.svd(arm.frame_jacobian("wrist")[:3])[0][:, -1]
    line = arm.frame_position("wrist") - arm.frame_position("joint2")
    assert abs(u @ line) / np.linalg.norm(line) == pytest.approx(1.0, abs=1e-9)
    for zeroed, rank in [([1], 6), ([5], 6), ([1, 5], 5)]:  # aligned axes 1-3 and 5-7
        qq = q.copy()
        qq[zeroed] = 0.0
        s = singular_values(arm, qq, "ee", full)
        assert int(np.sum(s > 1e-10)) == rank


# ---------------------------------------------------------------------------- snake
@pytest.mark.parametrize("n", [1, 4, 7])
def test_snake_fixed_and_floating(n: int) -> None:
    L = 0.2
    fixed = snake(n, link_length=L, link_mass=1.5)
    assert (fixed.nq, fixed.nv, fixed.floating_base) == (n, n, False)
    fixed.update(fixed.neutral())
    np.testing.assert_allclose(fixed.frame_position("ee"), [n * L, 0, 0], atol=1e-12)
    assert fixed.total_mass == pytest.approx(1.5 * n)
    J = fixed.frame_jacobian("ee")
    for i in range(n):  # yaw (z) and pitch (y) alternate
        axis = np.array([0.0, 0.0, 1.0]) if i % 2 == 0 else np.array([0.0, 1.0, 0.0])
        np.testing.assert_allclose(J[3:, i], axis, atol=1e-12)
    floating = snake(n, link_length=L, floating_base=True)
    assert (floating.nq, floating.nv, floating.floating_base) == (n + 7, n + 6, True)
    floating.update(floating.neutral())
    np.testing.assert_allclose(floating.frame_position("ee"), [(n + 1) * L, 0, 0], atol=1e-12)
    np.testing.assert_allclose(floating.frame_position("head"), 0.0, atol=1e-12)
    assert floating.total_mass == pytest.approx(n + 1.0)


@pytest.mark.parametrize("n", [0, -2, 1.5])
def test_snake_bad_n(n: float) -> None:
    with pytest.raises(TaskprioError, match="n must be a positive integer"):
        snake(n)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------- load
def test_load_by_name() -> None:
    planar3 = tp.models.load("planar3")
    assert planar3.nv == 3 and planar3.total_mass == pytest.approx(75.0)
    assert tp.models.load("anthropomorphic7").nv == 7
    assert tp.models.load("snake5").nv == 5
    assert tp.models.load("ur5").nv == 6
    with pytest.raises(UnknownNameError) as info:
        tp.models.load("planar9000x")
    assert {"planar3", "anthropomorphic7", "snake<n>", "panda", "talos"} <= set(info.value.valid)
    assert str(info.value).startswith("robot 'planar9000x' not found; robots are: ")
