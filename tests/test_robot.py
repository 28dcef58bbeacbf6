r"""The robot model layer against finite differences on the manifold and independent formulas.

Kinematics: every frame's Jacobian in the three reference frames and the drift
:math:`\dot J v` (= d/dt (J v) at :math:`\ddot q = 0`) are checked against central differences
along ``pin.integrate`` (see ``helpers.py``), on fixed-base arms (Panda, the anthropomorphic
arm, Kinova with unbounded joints) and floating-base humanoids (Talos, Pinocchio's sample
humanoid). Dynamics: against Pinocchio algorithms on fresh data that the wrapper does not use
(RNEA columns for M, potential and kinetic energies), and the centre of mass against the
mass-weighted sum of the bodies' centres.
"""

from __future__ import annotations

import socket
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from helpers import (
    REFERENCE_FRAMES,
    manifold_directional,
    manifold_jacobian,
    manifold_second_derivative,
    pose_jacobian,
    pose_velocity,
)

import taskprio as tp
from taskprio.errors import TaskprioError, UnknownNameError
from taskprio.robot import EXAMPLE_ROBOTS, QUATERNION_NORM_TOL, FrameName, Robot


def sample_humanoid() -> Robot:
    return Robot(pin.buildSampleModelHumanoid(), name="sample_humanoid")


ROBOTS: dict[str, Callable[[], Robot]] = {
    "panda": lambda: Robot.from_example_robot_data("panda"),
    "anthropomorphic7": tp.models.anthropomorphic7,
    "kinova": lambda: Robot.from_example_robot_data("kinova"),  # unbounded (cos, sin) joints
    "talos": lambda: Robot.from_example_robot_data("talos"),
    "sample_humanoid": sample_humanoid,
}
FLOATING = {"talos", "sample_humanoid"}


@pytest.fixture(params=list(ROBOTS))
def robot(request: pytest.FixtureRequest) -> Robot:
    return ROBOTS[request.param]()


def state(robot: Robot, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return robot.random_configuration(rng), rng.normal(size=robot.nv)


def all_placements(robot: Robot) -> Callable[[np.ndarray], list[pin.SE3]]:
    def placements(q: np.ndarray) -> list[pin.SE3]:
        robot.update(q)
        return [robot.frame_transform(name) for name in robot.frame_names]

    return placements


# ---------------------------------------------------------------------------- kinematics
def test_fixture_bases(robot: Robot) -> None:
    assert robot.floating_base == (robot.name in FLOATING)
    assert robot.nq == robot.nv + (1 if robot.floating_base else 0) + (
        3 if robot.name == "kinova" else 0
    )


@pytest.mark.parametrize("frame", REFERENCE_FRAMES)
def test_frame_jacobians_match_finite_differences(robot: Robot, frame: FrameName) -> None:
    q, _ = state(robot)
    robot.update(q)
    analytic = np.stack([robot.frame_jacobian(name, frame) for name in robot.frame_names])
    numeric = pose_jacobian(all_placements(robot), robot, q, frame=frame)
    assert analytic.shape == (len(robot.frame_names), 6, robot.nv)
    np.testing.assert_allclose(analytic, numeric, atol=2e-6)


@pytest.mark.parametrize("frame", REFERENCE_FRAMES)
def test_frame_velocity_matches_finite_differences(robot: Robot, frame: FrameName) -> None:
    q, v = state(robot, 1)
    robot.update(q, v)
    analytic = np.stack([robot.frame_velocity(name, frame) for name in robot.frame_names])
    numeric = pose_velocity(all_placements(robot), robot, q, v, frame=frame)
    np.testing.assert_allclose(analytic, numeric, atol=1e-5)


@pytest.mark.parametrize("frame", REFERENCE_FRAMES)
def test_frame_drift_is_time_derivative_of_jacobian_times_v(robot: Robot, frame: FrameName) -> None:
    r"""frame_drift = d/dt (J(q(t)) v) along q(t) = q \oplus t v (constant v: qddot = 0)."""
    q, v = state(robot, 2)
    robot.update(q, v)
    analytic = np.stack([robot.frame_drift(name, frame) for name in robot.frame_names])

    def jv(qq: np.ndarray) -> np.ndarray:
        robot.update(qq)
        return np.stack([robot.frame_jacobian(name, frame) @ v for name in robot.frame_names])

    numeric = manifold_directional(jv, robot, q, v)
    scale = 1.0 + np.abs(numeric).max()
    np.testing.assert_allclose(analytic, numeric, atol=1e-5 * scale)


def test_drift_linear_part_is_the_acceleration_of_the_origin(robot: Robot) -> None:
    """In local_world_aligned the linear drift is d^2 p / dt^2 at qddot = 0."""
    q, v = state(robot, 3)
    robot.update(q, v)
    analytic = np.stack([robot.frame_drift(name)[:3] for name in robot.frame_names])

    def positions(qq: np.ndarray) -> np.ndarray:
        robot.update(qq)
        return np.stack([robot.frame_position(name) for name in robot.frame_names])

    numeric = manifold_second_derivative(positions, robot, q, v)
    np.testing.assert_allclose(analytic, numeric, atol=1e-4 * (1 + np.abs(numeric).max()))


def test_frame_jacobian_zero_velocity_has_zero_drift(robot: Robot) -> None:
    q, _ = state(robot, 4)
    robot.update(q)
    for name in robot.frame_names[:: max(1, len(robot.frame_names) // 10)]:
        for frame in REFERENCE_FRAMES:
            np.testing.assert_array_equal(robot.frame_drift(name, frame), np.zeros(6))


def test_frame_placement_accessors_agree(robot: Robot) -> None:
    q, _ = state(robot, 5)
    robot.update(q)
    for name in robot.frame_names:
        T = robot.frame_transform(name)
        np.testing.assert_array_equal(robot.frame_position(name), T.translation)
        np.testing.assert_array_equal(robot.frame_rotation(name), T.rotation)
        R = robot.frame_rotation(name)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)


# ---------------------------------------------------------------------------- centre of mass
def com_from_bodies(model: pin.Model, q: np.ndarray) -> np.ndarray:
    """Sum of m_i c_i over the bodies (placements from a fresh forward kinematics) / total mass."""
    data = model.createData()
    pin.forwardKinematics(model, data, q)
    total = np.zeros(3)
    mass = 0.0
    for i in range(1, model.njoints):
        inertia = model.inertias[i]
        total += inertia.mass * data.oMi[i].act(inertia.lever)
        mass += inertia.mass
    return total / mass


def test_com_and_its_jacobian_and_drift(robot: Robot) -> None:
    q, v = state(robot, 6)
    robot.update(q, v)
    com, jac, drift = robot.com.copy(), robot.com_jacobian.copy(), robot.com_drift.copy()
    np.testing.assert_allclose(com, com_from_bodies(robot.model, q), atol=1e-12)
    data = robot.model.createData()
    np.testing.assert_allclose(com, pin.centerOfMass(robot.model, data, q), atol=1e-12)

    def com_at(qq: np.ndarray) -> np.ndarray:
        robot.update(qq)
        return robot.com.copy()

    def jcom_v(qq: np.ndarray) -> np.ndarray:
        robot.update(qq)
        return robot.com_jacobian @ v

    np.testing.assert_allclose(jac, manifold_jacobian(com_at, robot, q), atol=1e-7)
    np.testing.assert_allclose(drift, manifold_directional(jcom_v, robot, q, v), atol=1e-6)
    np.testing.assert_allclose(drift, manifold_second_derivative(com_at, robot, q, v), atol=1e-4)
    # bodies welded to the world (inertias[0]) do not move and are not counted
    moving = sum(i.mass for i in list(robot.model.inertias)[1:])
    assert robot.total_mass == pytest.approx(moving, rel=1e-12)


# ---------------------------------------------------------------------------- dynamics
def test_mass_matrix(robot: Robot) -> None:
    q, v = state(robot, 7)
    robot.update(q, v)
    M = robot.mass_matrix
    np.testing.assert_array_equal(M, M.T)
    assert np.linalg.eigvalsh(M).min() > 0
    data = robot.model.createData()
    crba = pin.crba(robot.model, data, q)
    np.testing.assert_allclose(M, np.triu(crba) + np.triu(crba, 1).T, atol=1e-12)
    # column i of M is RNEA(q, 0, e_i) - RNEA(q, 0, 0): no CRBA involved
    zero = np.zeros(robot.nv)
    g = pin.rnea(robot.model, data, q, zero, zero).copy()
    columns = np.stack([pin.rnea(robot.model, data, q, zero, e) - g for e in np.eye(robot.nv)], 1)
    np.testing.assert_allclose(M, columns, atol=1e-10)
    kinetic = pin.computeKineticEnergy(robot.model, data, q, v)
    assert 0.5 * v @ M @ v == pytest.approx(kinetic, rel=1e-10)


def test_mass_matrix_from_an_upper_triangular_crba(
    robot: Robot, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A Pinocchio whose crba fills only the upper triangle (3.x) gives the same symmetric M."""
    q, v = state(robot, 8)
    robot.update(q, v)
    full = robot.mass_matrix.copy()
    crba = pin.crba

    def upper_only(model: pin.Model, data: pin.Data, qq: np.ndarray) -> np.ndarray:
        return np.triu(np.array(crba(model, data, qq)))

    monkeypatch.setattr(robot, "_crba_symmetric", False)
    monkeypatch.setattr("taskprio.robot.pin.crba", upper_only)
    robot.update(q, v)
    np.testing.assert_array_equal(robot.mass_matrix, full)


def test_nonlinear_effects_and_gravity(robot: Robot) -> None:
    q, v = state(robot, 8)
    robot.update(q, v)
    data = robot.model.createData()
    zero = np.zeros(robot.nv)
    np.testing.assert_allclose(
        robot.nonlinear_effects, pin.rnea(robot.model, data, q, v, zero), atol=1e-10
    )
    np.testing.assert_allclose(
        robot.gravity, pin.rnea(robot.model, data, q, zero, zero), atol=1e-10
    )

    # gravity is the gradient of the potential energy on the manifold
    def potential(qq: np.ndarray) -> float:
        return float(pin.computePotentialEnergy(robot.model, robot.model.createData(), qq))

    np.testing.assert_allclose(robot.gravity, manifold_jacobian(potential, robot, q), atol=1e-6)


def test_dynamics_do_not_disturb_kinematics_and_are_cached() -> None:
    """Reading M, h, g and the CoM leaves placements, Jacobians and drifts as they were."""
    robot = ROBOTS["talos"]()
    q, v = state(robot, 9)
    robot.update(q, v)
    names = robot.frame_names
    before = [
        (robot.frame_jacobian(n, f), robot.frame_drift(n, f), robot.frame_velocity(n, f))
        for n in names
        for f in REFERENCE_FRAMES
    ]
    M, h, g, c = robot.mass_matrix, robot.nonlinear_effects, robot.gravity, robot.com
    assert robot.mass_matrix is M and robot.nonlinear_effects is h and robot.gravity is g
    assert robot.com is c and robot.com_jacobian is robot.com_jacobian
    after = [
        (robot.frame_jacobian(n, f), robot.frame_drift(n, f), robot.frame_velocity(n, f))
        for n in names
        for f in REFERENCE_FRAMES
    ]
    for a, b in zip(before, after):
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)
    # com read after the other dynamics equals a fresh robot's
    fresh = ROBOTS["talos"]()
    fresh.update(q, v)
    np.testing.assert_array_equal(fresh.com_drift, robot.com_drift)
    # a new update invalidates the cache
    robot.update(robot.neutral())
    assert robot.mass_matrix is not M
    assert not np.allclose(robot.com, c)


def test_cached_state_is_read_only_and_not_aliased() -> None:
    robot = tp.models.anthropomorphic7()
    q, v = state(robot, 10)
    robot.update(q, v)
    q_in, v_in = q.copy(), v.copy()
    q[:] = 0.0  # the caller's arrays are copied, not stored
    v[:] = 0.0
    np.testing.assert_array_equal(robot.q, q_in)
    np.testing.assert_array_equal(robot.v, v_in)
    for value in (
        robot.q,
        robot.v,
        robot.mass_matrix,
        robot.nonlinear_effects,
        robot.gravity,
        robot.com,
        robot.com_jacobian,
        robot.com_drift,
    ):
        with pytest.raises(ValueError, match="read-only"):
            value[0] = 1.0
    # results that are not cached are the caller's to modify
    J = robot.frame_jacobian("ee")
    J[0, 0] = 123.0
    assert robot.frame_jacobian("ee")[0, 0] != 123.0


def test_massless_robot_refuses_dynamics() -> None:
    robot = tp.models.planar([1.0, 1.0])
    robot.update([0.1, 0.2], [0.3, 0.4])
    for attr in ("mass_matrix", "nonlinear_effects", "gravity", "com"):
        with pytest.raises(TaskprioError, match="has no inertial parameters"):
            getattr(robot, attr)


# ---------------------------------------------------------------------------- bad input
def bad_updates(robot: Robot) -> Iterator[tuple[object, object, str]]:
    q, v = state(robot, 11)
    nq, nv = robot.nq, robot.nv
    nan_q = q.copy()
    nan_q[-1] = np.nan
    yield nan_q, None, "q contains NaN or infinite entries"
    yield q[:-1], None, f"q must have length {nq}, got {nq - 1}"
    yield np.append(q, 0.0), None, f"q must have length {nq}, got {nq + 1}"
    yield q.reshape(1, -1), None, "q must be 1-D, got shape"
    yield [q[:2].tolist(), 1.0], None, "q must be a real vector"  # ragged
    yield q.astype(complex), None, "q must be a real vector, got complex entries"
    yield q, v[:-1], f"v must have length {nv}, got {nv - 1}"
    yield q, np.full(nv, np.inf), "v contains NaN or infinite entries"
    if robot.floating_base:
        bad = q.copy()
        bad[3:7] *= 1.01
        yield bad, None, "q[3:7] is the base quaternion and must have unit norm, got 1.01"
    if robot.name == "kinova":
        bad = q.copy()
        bad[0:2] = (1.0, 1.0)
        yield (
            bad,
            None,
            ("q[0:2] is the (cos, sin) pair of joint 'j2s6s200_joint_1' and must have unit norm"),
        )


def test_bad_update_raises_and_changes_nothing(robot: Robot) -> None:
    q0, v0 = state(robot, 12)
    robot.update(q0, v0)
    M0 = robot.mass_matrix
    com0 = robot.com
    names = robot.frame_names
    T0 = [robot.frame_transform(n) for n in names]
    D0 = [robot.frame_drift(n) for n in names]
    for q, v, message in bad_updates(robot):
        with pytest.raises(TaskprioError) as info:
            robot.update(q, v)  # type: ignore[arg-type]
        assert str(info.value).startswith(message), str(info.value)
        np.testing.assert_array_equal(robot.q, q0)
        np.testing.assert_array_equal(robot.v, v0)
        assert robot.mass_matrix is M0 and robot.com is com0
        for n, T, D in zip(names, T0, D0):
            assert robot.frame_transform(n).isApprox(T, 0.0)
            np.testing.assert_array_equal(robot.frame_drift(n), D)


def test_quaternion_tolerance() -> None:
    robot = sample_humanoid()
    q = robot.neutral()
    q[3:7] = [0.0, 0.0, 0.0, 1.0 + 0.5 * QUATERNION_NORM_TOL]
    robot.update(q)  # within tolerance
    q[6] = 1.0 + 2 * QUATERNION_NORM_TOL
    with pytest.raises(TaskprioError, match=r"q\[3:7\] is the base quaternion"):
        robot.update(q)


def test_unknown_names_list_the_valid_ones() -> None:
    robot = tp.models.anthropomorphic7()
    with pytest.raises(UnknownNameError) as info:
        robot.frame_jacobian("hand")
    assert info.value.kind == "frame" and info.value.name == "hand"
    assert info.value.valid == sorted(robot.frame_names)
    assert str(info.value).startswith("frame 'hand' not found; frames are: ee, elbow, joint1,")
    with pytest.raises(UnknownNameError) as info:
        robot.joint_id("joint8")
    assert str(info.value) == (
        "joint 'joint8' not found; joints are: "
        "joint1, joint2, joint3, joint4, joint5, joint6, joint7"
    )
    with pytest.raises(UnknownNameError) as info:
        robot.frame_drift("ee", "body")  # type: ignore[arg-type]
    assert str(info.value) == (
        "reference frame 'body' not found; reference frames are: local, local_world_aligned, world"
    )
    with pytest.raises(UnknownNameError) as info:
        Robot.from_example_robot_data("pr2")
    assert info.value.valid == sorted(EXAMPLE_ROBOTS)
    assert str(info.value) == "robot 'pr2' not found; robots are: " + ", ".join(
        sorted(EXAMPLE_ROBOTS)
    )
    # the talos frame list is long: the message still lists frames and says how many
    talos = ROBOTS["talos"]()
    with pytest.raises(UnknownNameError, match=rf"\({len(talos.frame_names)} in all\)"):
        talos.frame_id("hand")


# ---------------------------------------------------------------------------- loading
@pytest.fixture
def no_network(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args: object, **kwargs: object) -> None:
        raise OSError("network access in an offline test")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)


@pytest.mark.usefixtures("no_network")
@pytest.mark.parametrize("name", list(EXAMPLE_ROBOTS))
def test_every_example_robot_loads_offline(name: str) -> None:
    robot = Robot.from_example_robot_data(name)
    assert robot.name == name
    assert robot.urdf_path is not None and robot.urdf_path.is_file()
    assert robot.floating_base == EXAMPLE_ROBOTS[name].floating_base
    assert robot.nv >= 6 and robot.nq >= robot.nv
    q, v = state(robot, 13)
    robot.update(q, v)
    assert np.linalg.eigvalsh(robot.mass_matrix).min() > 0
    assert np.all(np.isfinite(robot.nonlinear_effects))
    assert robot.total_mass > 0
    assert tp.models.load(name).nq == robot.nq
    fixed = Robot.from_example_robot_data(name, floating_base=False)
    assert not fixed.floating_base


def urdf_joint_limits(path: str) -> dict[str, dict[str, float]]:
    """<limit> attributes of the URDF's non-fixed joints, parsed with ElementTree."""
    out = {}
    for joint in ET.parse(path).getroot().iter("joint"):
        limit = joint.find("limit")
        if joint.get("type") in ("revolute", "prismatic") and limit is not None:
            out[joint.get("name", "")] = {k: float(v) for k, v in limit.attrib.items()}
    return out


@pytest.mark.parametrize("name", ["panda", "ur5", "talos"])
def test_limits_match_the_urdf(name: str) -> None:
    robot = Robot.from_example_robot_data(name)
    limits = urdf_joint_limits(str(robot.urdf_path))
    lo, hi = robot.position_limits
    for joint in robot.joint_names:
        iq, iv = robot.joint_q_index(joint), robot.joint_v_index(joint)
        lim = limits[joint]
        assert lo[iq] == pytest.approx(lim["lower"]) and hi[iq] == pytest.approx(lim["upper"])
        assert robot.velocity_limits[iv] == pytest.approx(lim["velocity"])
        assert robot.torque_limits[iv] == pytest.approx(lim["effort"])
    if robot.floating_base:
        assert np.all(np.isinf(lo[:7])) and np.all(np.isinf(hi[:7]))
        assert np.all(np.isinf(robot.velocity_limits[:6]))
        assert np.all(np.isinf(robot.torque_limits[:6]))


def test_unbounded_joints_have_infinite_position_limits() -> None:
    robot = ROBOTS["kinova"]()
    lo, hi = robot.position_limits
    for block in (slice(0, 2), slice(4, 6), slice(7, 9)):
        assert np.all(lo[block] == -np.inf) and np.all(hi[block] == np.inf)
    assert np.all(np.isfinite(lo[[2, 3, 6]]))


def test_random_configuration_and_integration(robot: Robot) -> None:
    rng = np.random.default_rng(14)
    lo, hi = robot.position_limits
    for _ in range(10):
        q = robot.random_configuration(rng)
        robot.check_configuration(q)  # unit quaternions and (cos, sin) pairs
        assert np.all(q >= lo) and np.all(q <= hi)
        v = rng.normal(size=robot.nv)
        q1 = robot.integrate(q, v, 0.01)
        robot.check_configuration(q1)
        np.testing.assert_allclose(robot.difference(q, q1), 0.01 * v, atol=1e-10)
    a = robot.random_configuration(np.random.default_rng(3))
    b = robot.random_configuration(np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    with pytest.raises(TaskprioError, match=f"v must have length {robot.nv}"):
        robot.integrate(robot.neutral(), np.zeros(robot.nv + 1))


def test_neutral_configuration() -> None:
    robot = ROBOTS["talos"]()
    q = robot.neutral()
    np.testing.assert_array_equal(q[:7], [0, 0, 0, 0, 0, 0, 1])
    q[0] = 5.0  # a copy
    assert robot.neutral()[0] == 0.0


def test_copy_has_its_own_state() -> None:
    robot = tp.models.anthropomorphic7()
    other = robot.copy()
    q, v = state(robot, 15)
    robot.update(q, v)
    np.testing.assert_array_equal(other.q, other.neutral())
    other.update(q, v)
    np.testing.assert_array_equal(other.mass_matrix, robot.mass_matrix)


MJCF_ARM = """
<mujoco model="arm2">
  <worldbody>
    <body name="upper" pos="0 0 0">
      <joint name="shoulder" type="hinge" axis="0 0 1"/>
      <geom type="capsule" fromto="0 0 0 0.5 0 0" size="0.02" mass="1"/>
      <body name="fore" pos="0.5 0 0">
        <joint name="elbow" type="hinge" axis="0 0 1"/>
        <geom type="capsule" fromto="0 0 0 0.4 0 0" size="0.02" mass="1"/>
        <site name="tip" pos="0.4 0 0"/>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def test_from_mjcf_fixed_and_floating(tmp_path: Path) -> None:
    path = tmp_path / "arm2.xml"
    path.write_text(MJCF_ARM)
    robot = Robot.from_mjcf(path)
    assert (robot.nq, robot.nv, robot.floating_base, robot.name) == (2, 2, False, "arm2")
    robot.update([0.3, 0.4])
    fore = robot.frame_position("fore")
    np.testing.assert_allclose(fore, [0.5 * np.cos(0.3), 0.5 * np.sin(0.3), 0.0], atol=1e-12)
    floating = tmp_path / "float.xml"
    floating.write_text(
        MJCF_ARM.replace("<worldbody>", '<worldbody><body name="base"><freejoint/>').replace(
            "</worldbody>", "</body></worldbody>"
        )
    )
    robot = Robot.from_mjcf(floating)
    assert (robot.nq, robot.nv, robot.floating_base) == (9, 8, True)
    q = robot.neutral()
    q[:3] = [1.0, 2.0, 3.0]
    robot.update(q)
    np.testing.assert_allclose(robot.frame_position("fore"), [1.5, 2.0, 3.0], atol=1e-12)


def test_load_errors(tmp_path: Path) -> None:
    missing = tmp_path / "missing.urdf"
    with pytest.raises(TaskprioError, match=r"URDF file .* does not exist"):
        Robot.from_urdf(missing)
    with pytest.raises(TaskprioError, match=r"MJCF file .* does not exist"):
        Robot.from_mjcf(missing)
    garbage = tmp_path / "garbage.urdf"
    garbage.write_text("<robot name='x'><link name='a'/><joint name='j' type='revolute'>")
    with pytest.raises(TaskprioError, match="cannot parse URDF"):
        Robot.from_urdf(garbage)


def test_single_dof_robot_keeps_matrix_shapes() -> None:
    """Pinocchio returns 6 x 1 and 3 x 1 Jacobians as vectors; the wrapper must not."""
    robot = tp.models.planar([1.0], [2.0])
    robot.update([0.3], [0.2])
    assert robot.frame_jacobian("ee").shape == (6, 1)
    for frame in REFERENCE_FRAMES:
        assert robot.frame_jacobian("ee", frame).shape == (6, 1)
        assert robot.frame_drift("ee", frame).shape == (6,)
    assert robot.com_jacobian.shape == (3, 1)
    assert robot.mass_matrix.shape == (1, 1)
    assert robot.nonlinear_effects.shape == robot.gravity.shape == (1,)
    # uniform rod about its end: I = m (3 r^2 + L^2) / 12 + m (L/2)^2 (radius r = 1 cm)
    assert robot.mass_matrix[0, 0] == pytest.approx(2.0 * (3e-4 + 1.0) / 12 + 2.0 * 0.25)
