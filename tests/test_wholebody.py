"""Whole-body control of floating-base humanoids on contacts (issue 7).

Independent computations: Pinocchio's constrained forward dynamics (``pin.forwardDynamics``
with the support Jacobian, ``pin.constraintDynamics`` with its own 6-D contact models), the
explicit Sentis/Khatib matrices formed with A^-1, and MuJoCo with real floor contacts.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from taskprio.control.wholebody import (
    MIN_NORMAL_FORCE,
    Contact,
    WholeBodyController,
    WholeBodyResult,
    contact_report,
    convex_hull,
    foot_contacts,
    force_constraints,
    force_weights,
    resolve_wholebody,
    support_consistent_dynamics,
    support_jacobian,
    support_margin,
)
from taskprio.errors import TaskprioError
from taskprio.robot import Robot
from taskprio.scenarios.wholebody_cases import humanoid, push_recovery, reach, squat
from taskprio.sim.mujoco_contact import ContactPlant
from taskprio.stack import Stack
from taskprio.tasks import ComTask, OrientationTask, PositionTask, PostureTask

HANDS = {"g1": "left_rubber_hand", "talos": "gripper_left_base_link"}
PELVIS = {"g1": "pelvis", "talos": "base_link"}


@pytest.fixture(scope="module")
def robots() -> dict[str, Robot]:
    return {n: Robot.from_example_robot_data(n) for n in ("g1", "talos")}


def _state_at_rest_feet(
    robot: Robot, contacts: list[Contact], rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """A random configuration and a random velocity with the contacts at rest (J_s v = 0)."""
    q = robot.random_configuration(rng)
    robot.update(q)
    Js, _ = support_jacobian(robot, contacts)
    v = rng.normal(size=robot.nv)
    v -= np.linalg.pinv(Js) @ (Js @ v)
    robot.update(q, v)
    return q, v


def _levels(
    robot: Robot, name: str, rng: np.random.Generator
) -> list[tuple[np.ndarray, np.ndarray]]:
    """CoM, hand position, pelvis orientation (feasible) and posture (not) with random targets."""
    hand, pelvis = HANDS[name], PELVIS[name]
    return [
        (robot.com_jacobian, rng.normal(size=3) - robot.com_drift),
        (
            np.vstack([robot.frame_jacobian(hand)[:3], robot.frame_jacobian(pelvis)[3:]]),
            rng.normal(size=6)
            - np.concatenate([robot.frame_drift(hand)[:3], robot.frame_drift(pelvis)[3:]]),
        ),
        (np.eye(robot.nv)[6:], rng.normal(size=robot.nv - 6)),
    ]


def _rel(x: np.ndarray, scale: float) -> float:
    return float(np.max(np.abs(x))) / max(scale, 1.0)


# ----------------------------------------------------------------------------- consistency
@pytest.mark.parametrize("name", ["g1", "talos"])
@pytest.mark.parametrize("distribute", [False, True])
def test_contact_consistency_through_pinocchio_forward_dynamics(
    robots: dict[str, Robot], name: str, distribute: bool, rng: np.random.Generator
) -> None:
    robot = robots[name]
    contacts = foot_contacts(name)
    for _ in range(3):
        q, v = _state_at_rest_feet(robot, contacts, rng)
        Js, drift = support_jacobian(robot, contacts)
        levels = _levels(robot, name, rng)
        res = resolve_wholebody(
            levels,
            mass_matrix=robot.mass_matrix,
            bias=robot.nonlinear_effects,
            support=Js,
            support_acceleration=-drift,
            force_weights=force_weights(contacts) if distribute else None,
        )
        assert np.all(res.tau[:6] == 0.0)  # underactuation: exactly zero, not approximately
        data = robot.model.createData()
        qdd = np.array(pin.forwardDynamics(robot.model, data, q, v, res.tau, Js, drift))
        scale = float(np.max(np.abs(qdd)))
        assert _rel(Js @ qdd + drift, scale) < 1e-8
        for J, a in levels[:2]:  # the feasible levels reach their accelerations
            assert _rel(J @ qdd - a, float(np.max(np.abs(a)))) < 1e-8
        assert _rel(qdd - res.qddot, scale) < 1e-8
        # Pinocchio's multipliers are the floor's forces in the same coordinates.
        lam = np.array(data.lambda_c)
        assert _rel(lam - res.contact_forces, float(np.max(np.abs(lam)))) < 1e-7
        # The posture level (29 or 32 rows on 23 or 26 free directions) cannot be met.
        assert res.levels[2].residual_norm > 1e-3
        assert res.torque_rank == robot.nv - 6 - (12 - 6)


def test_contact_consistency_through_pinocchio_constraint_dynamics(
    robots: dict[str, Robot], rng: np.random.Generator
) -> None:
    """Pinocchio builds its own 6-D contact Jacobians (LOCAL frames at the soles)."""
    robot = robots["g1"]
    model = robot.model
    contacts = foot_contacts("g1")
    q, v = _state_at_rest_feet(robot, contacts, rng)
    Js, drift = support_jacobian(robot, contacts)
    levels = _levels(robot, "g1", rng)
    res = resolve_wholebody(
        levels,
        mass_matrix=robot.mass_matrix,
        bias=robot.nonlinear_effects,
        support=Js,
        support_acceleration=-drift,
    )
    cms = []
    for c in contacts:
        frame = model.frames[robot.frame_id(c.frame)]
        cms.append(
            pin.RigidConstraintModel(
                pin.ContactType.CONTACT_6D, model, frame.parentJoint, frame.placement, pin.LOCAL
            )
        )
    models = pin.StdVec_RigidConstraintModel()
    for cm in cms:
        models.append(cm)
    datas = pin.StdVec_RigidConstraintData()
    for cm in cms:
        datas.append(cm.createData())
    data = model.createData()
    pin.initConstraintDynamics(model, data, models, datas)
    prox = pin.ProximalSettings(1e-14, 1e-12, 1)
    qdd = np.array(pin.constraintDynamics(model, data, q, v, res.tau, models, datas, prox))
    scale = float(np.max(np.abs(qdd)))
    assert _rel(Js @ qdd + drift, scale) < 1e-7
    for J, a in levels[:2]:
        assert _rel(J @ qdd - a, float(np.max(np.abs(a)))) < 1e-7


def test_point_contacts(robots: dict[str, Robot], rng: np.random.Generator) -> None:
    """One point per foot (rank-6 support, base not fully held) and four corners per foot
    (24 redundant rows with the rank of a flat foot: the same motion as the 6-D contacts)."""
    robot = robots["g1"]
    six = foot_contacts("g1")
    corners = foot_contacts("g1", kind="point")
    single = [Contact(c.name, c.frame, "point", c.sole_centre[None, :]) for c in six]
    q, v = _state_at_rest_feet(robot, six, rng)
    levels = _levels(robot, "g1", rng)

    def solve(cs: list[Contact]) -> tuple[np.ndarray, np.ndarray, WholeBodyResult]:
        Js, drift = support_jacobian(robot, cs)
        res = resolve_wholebody(
            levels,
            mass_matrix=robot.mass_matrix,
            bias=robot.nonlinear_effects,
            support=Js,
            support_acceleration=-drift,
        )
        return Js, drift, res

    Js1, d1, r1 = solve(single)
    # Two point forces cannot make a moment about the line through the points: one internal
    # (squeeze) force along it, so one torque direction moves nothing.
    assert Js1.shape[0] == 6 and r1.support_rank == 6 and r1.torque_rank == robot.nv - 6 - 1
    data = robot.model.createData()
    qdd = np.array(pin.forwardDynamics(robot.model, data, q, v, r1.tau, Js1, d1))
    assert _rel(Js1 @ qdd + d1, float(np.max(np.abs(qdd)))) < 1e-8
    for J, a in levels[:2]:
        assert _rel(J @ qdd - a, float(np.max(np.abs(a)))) < 1e-8
    _, _, r6 = solve(six)
    Js4, d4, r4 = solve(corners)
    assert Js4.shape[0] == 24 and r4.support_rank == 12
    np.testing.assert_allclose(r4.qddot, r6.qddot, atol=1e-7 * max(1.0, np.abs(r6.qddot).max()))
    np.testing.assert_allclose(Js4 @ r4.qddot, -d4, atol=1e-7)
    # The corner forces add up to the flat-foot wrench at the sole centre.
    robot.update(q, v)
    rep4 = contact_report(robot, corners, r4.contact_forces)
    rep6 = contact_report(robot, six, r6.contact_forces)
    np.testing.assert_allclose(rep4.wrench, rep6.wrench, atol=1e-6 * np.abs(rep6.wrench).max())


def test_equals_explicit_sentis_recursion(
    robots: dict[str, Robot], rng: np.random.Generator
) -> None:
    """The z-coordinate solver equals Sentis' Gamma = sum_k J*_{k|p}^T F_k formed with A^-1."""
    robot = robots["g1"]
    contacts = foot_contacts("g1")
    for _ in range(2):
        _state_at_rest_feet(robot, contacts, rng)
        Js, drift = support_jacobian(robot, contacts)
        A, h = robot.mass_matrix, robot.nonlinear_effects
        levels = _levels(robot, "g1", rng)
        res = resolve_wholebody(
            levels, mass_matrix=A, bias=h, support=Js, support_acceleration=-drift
        )
        sc = support_consistent_dynamics(A, h, Js, -drift)
        phi, sn, qdd0 = sc.phi, sc.sn_inverse, sc.free_acceleration
        na = robot.nv - 6
        gamma = np.zeros(na)
        Nstar = np.eye(na)
        for J, a in levels:
            Jstar = J @ sn
            Jkp = Jstar @ Nstar
            Lam = np.linalg.pinv(Jkp @ phi @ Jkp.T, rcond=1e-10, hermitian=True)
            gamma = gamma + Jkp.T @ Lam @ (a - J @ qdd0 - Jstar @ phi @ gamma)
            Nstar = Nstar - (phi @ Jkp.T @ Lam) @ Jkp
        np.testing.assert_allclose(res.tau[6:], gamma, atol=1e-6 * np.abs(gamma).max())


def test_support_consistent_identities(robots: dict[str, Robot], rng: np.random.Generator) -> None:
    robot = robots["talos"]
    contacts = foot_contacts("talos")
    _state_at_rest_feet(robot, contacts, rng)
    Js, drift = support_jacobian(robot, contacts)
    A = robot.mass_matrix
    sc = support_consistent_dynamics(A, robot.nonlinear_effects, Js, -drift)
    Ns, S, phi, sn = sc.null_space, sc.selection, sc.phi, sc.sn_inverse
    Ainv = np.linalg.inv(A)
    assert np.abs(Js @ Ainv @ Ns.T).max() < 1e-9  # torques through N_s^T move no contact
    assert np.abs(Ns @ Ns - Ns).max() < 1e-9
    SN = S @ Ns
    assert np.abs(SN @ sn @ SN - SN).max() < 1e-8 * np.abs(SN).max()  # a generalized inverse
    assert (
        np.abs(sn.T @ A @ sn - np.linalg.pinv(phi, rcond=1e-10)).max()
        < 1e-6 * np.abs(np.linalg.pinv(phi, rcond=1e-10)).max()
    )  # dynamically consistent: its inertia is Phi^+
    assert np.linalg.matrix_rank(phi, tol=1e-10 * np.abs(phi).max()) == robot.nv - 12


def test_internal_forces_change_forces_not_motion(
    robots: dict[str, Robot], rng: np.random.Generator
) -> None:
    robot = robots["g1"]
    contacts = foot_contacts("g1")
    _state_at_rest_feet(robot, contacts, rng)
    Js, drift = support_jacobian(robot, contacts)
    levels = _levels(robot, "g1", rng)
    kw = {
        "mass_matrix": robot.mass_matrix,
        "bias": robot.nonlinear_effects,
        "support": Js,
        "support_acceleration": -drift,
    }
    plain = resolve_wholebody(levels, **kw)  # type: ignore[arg-type]
    w = force_weights(contacts)
    spread = resolve_wholebody(levels, force_weights=w, **kw)  # type: ignore[arg-type]
    np.testing.assert_allclose(spread.qddot, plain.qddot, atol=1e-8 * np.abs(plain.qddot).max())
    assert np.linalg.norm(w * spread.contact_forces) < np.linalg.norm(w * plain.contact_forces)
    assert np.abs(spread.tau - plain.tau).max() > 1e-6


# ----------------------------------------------------------------------------- reports
def test_contact_report_checks(robots: dict[str, Robot]) -> None:
    robot, _, contacts, q0 = humanoid("g1")
    robot.update(q0)
    c = contacts[0]
    fz = 100.0
    ok = np.zeros(12)
    ok[2] = ok[8] = fz
    rep = contact_report(robot, contacts, ok)
    # A pure normal force at the frame origin (behind the sole centre): CoP inside.
    assert not rep.violated
    np.testing.assert_allclose(rep.normal_force, [fz, fz])
    bad = ok.copy()
    bad[8] = -5.0  # pulls the right foot
    bad[0] = 0.9 * fz  # tangential beyond mu = 0.8
    bad[4] = 0.5 * fz  # moment about y: CoP 0.5 m away
    rep = contact_report(robot, contacts, bad)
    assert rep.violated
    assert rep.unilateral_violation[1] == pytest.approx(5.0)
    assert rep.friction_violation[0] == pytest.approx(0.9 * fz - c.friction * fz)
    assert rep.cop_violation[0] > 0.3
    square = convex_hull(np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5]], dtype=float))
    assert len(square) == 4
    assert support_margin([0.5, 0.5], square) == pytest.approx(0.5)
    assert support_margin([2.0, 0.5], square) == pytest.approx(-1.0)


# ----------------------------------------------------------------------------- switching
def test_switching_a_task_changes_torque_continuously() -> None:
    robot, spec, contacts, q0 = humanoid("g1")
    robot.update(q0)
    com = ComTask("com", robot.com, kp=40.0)
    trunk = OrientationTask("trunk", spec.pelvis, robot.frame_rotation(spec.pelvis), kp=40.0)
    hand = PositionTask(
        "hand",
        spec.left_hand,
        robot.frame_position(spec.left_hand) + np.array([0.2, 0, 0.1]),
        kp=50.0,
    )
    posture = PostureTask("posture", q0[7:], kp=30.0)
    stack = Stack([[com, trunk], [hand], [posture]])
    v0 = np.zeros(robot.nv)
    ramp = 0.2
    ctrl = WholeBodyController(robot, stack, contacts, inactive=["hand"])
    ctrl.switch("hand", True, start=0.1, duration=ramp)
    ts = np.linspace(0.0, 0.4, 201)
    taus = np.array([ctrl(float(t), q0, v0).command for t in ts])
    assert np.all(taus[:, :6] == 0.0)
    jump = np.abs(taus[-1] - taus[0]).max()
    assert jump > 1.0  # the task does change the torque
    rate = np.abs(np.diff(taus, axis=0)).max(axis=0) / (ts[1] - ts[0])
    # Smoothstep: the largest rate is 3/2 of the mean rate over the ramp.
    assert rate.max() <= 1.5 * jump / ramp * 1.02
    assert ctrl.activation("hand", 0.0) == 0.0 and ctrl.activation("hand", 0.4) == 1.0
    # Switches scheduled ahead keep their order; a later switch replaces those after it.
    sched = WholeBodyController(robot, stack, contacts, inactive=["hand"])
    sched.switch("hand", True, start=1.0, duration=1.0)
    sched.switch("hand", False, start=5.0, duration=1.0)
    assert [sched.activation("hand", t) for t in (0.5, 1.5, 3.0, 5.5, 7.0)] == [
        0.0,
        0.5,
        1.0,
        0.5,
        0.0,
    ]
    sched.switch("hand", False, start=1.5, duration=0.5)  # interrupts the ramp at 0.5
    assert sched.activation("hand", 1.5) == 0.5 and sched.activation("hand", 1.75) == 0.25
    assert sched.activation("hand", 3.0) == 0.0
    # Switching off again returns the torque continuously to the one without the task.
    ctrl.switch("hand", False, start=0.5, duration=ramp)
    ts2 = np.linspace(0.4, 0.8, 201)
    taus2 = np.array([ctrl(float(t), q0, v0).command for t in ts2])
    np.testing.assert_allclose(taus2[-1], taus[0], atol=1e-9 * np.abs(taus).max())
    assert (np.abs(np.diff(taus2, axis=0)).max() / (ts2[1] - ts2[0])) <= 1.5 * jump / ramp * 1.02
    # An abrupt switch (no ramp) jumps by the whole difference in one tick.
    abrupt = WholeBodyController(robot, stack, contacts, inactive=["hand"])
    abrupt.switch("hand", True, start=0.1, duration=0.0)
    t_a = abrupt(0.098, q0, v0).command
    t_b = abrupt(0.1, q0, v0).command
    assert np.abs(t_b - t_a).max() == pytest.approx(jump, rel=1e-6)


def test_controller_rejects_fixed_base_and_unknown_names() -> None:
    fixed = Robot.from_example_robot_data("g1", floating_base=False)
    stack = Stack([[PostureTask("posture", fixed.neutral())]])
    with pytest.raises(TaskprioError, match="fixed base"):
        WholeBodyController(fixed, stack, [])
    with pytest.raises(TaskprioError, match="humanoid 'atlas' not found"):
        foot_contacts("atlas")
    robot, _, contacts, q0 = humanoid("g1")
    ctrl = WholeBodyController(robot, Stack([[PostureTask("posture", q0[7:])]]), contacts)
    with pytest.raises(TaskprioError, match="task 'hand' not found"):
        ctrl.switch("hand", True, start=0.0)
    with pytest.raises(TaskprioError, match="kind 'line' unknown"):
        Contact("c", "pelvis", "line")  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- MuJoCo plant
def test_contact_plant_free_flyer_conventions(rng: np.random.Generator) -> None:
    """State round trip and one free-fall step against Pinocchio's ABA (no floor contact)."""
    robot, _, contacts, q0 = humanoid("g1")
    plant = ContactPlant(robot, contacts, integrator="euler")
    q = q0.copy()
    q[2] += 2.0
    quat = rng.normal(size=4)
    q[3:7] = quat / np.linalg.norm(quat)
    v = 0.3 * rng.normal(size=robot.nv)
    plant.reset(q, v)
    q1, v1 = plant.state
    np.testing.assert_allclose(q1, q, atol=1e-12)
    np.testing.assert_allclose(v1, v, atol=1e-12)
    tau = np.zeros(robot.nv)
    tau[6:] = rng.normal(size=robot.nv - 6)
    h = 1e-5
    q2, v2 = plant.step(tau, h)
    a = np.array(pin.aba(robot.model, robot.model.createData(), q, v, tau))
    # MuJoCo's linear base velocity is in the world frame: its body-frame image rotates with
    # the base over the step, an O(h |omega| |v|) term.
    np.testing.assert_allclose((v2 - v) / h, a, atol=1e-2 * max(1.0, np.abs(a).max()))
    # Semi-implicit Euler: the configuration moves with the new velocity.
    np.testing.assert_allclose(robot.difference(q, q2) / h, v2, atol=1e-3)


def test_mujoco_push_is_recovered_g1() -> None:
    traj, m = push_recovery("g1", 1.6, push_time=0.5)
    assert not traj.partial
    assert m["base_torque_max"] == 0.0
    assert m["pelvis_height_min"] > 0.95 * m["pelvis_height_start"]
    assert m["foot_slip_max"] < 0.005
    assert m["foot_lift_max"] < 0.005
    assert m["recovered"] and m["recovery_time"] < 0.8
    assert 0.002 < m["com_deviation_after_push"] < 0.03  # the push did move the CoM
    assert m["unilateral_violation_max"] == 0.0
    assert m["saturated_ticks"] == 0


def test_mujoco_reach_keeps_com_over_feet_g1() -> None:
    traj, m = reach("g1", 1.8, switch_on=0.2, switch_off=10.0, ramp=0.5)
    # The hand task is off before the switch, then on: the activation series says so.
    names = ["joint_limits", "com", "pelvis_orientation", "left_hand", "posture"]
    act = traj.extras["activation"][:, names.index("left_hand")]
    assert act[0] == 0.0 and act[-1] == 1.0
    assert m["hand_target_x_beyond_toes"] > 0.1  # the target is out of the support polygon
    assert m["support_margin_min"] > 0.03  # the CoM stays well inside it
    assert m["pelvis_height_min"] > 0.95 * m["pelvis_height_start"]
    assert m["foot_slip_max"] < 0.005
    assert m["hand_error_min"] < 0.03
    assert m["violation_ticks"] == 0


def test_mujoco_squat_tracks_com_height_g1() -> None:
    traj, m = squat("g1", 1.5, depth=0.05, period=3.0)
    assert m["com_height_error_max"] < 0.005
    assert traj.extras["com"][:, 2].min() < traj.extras["com"][0, 2] - 0.04  # it did squat
    assert m["foot_slip_max"] < 0.005


# ----------------------------------------------------------------------------- force level
@pytest.mark.parametrize("name", ["g1", "talos"])
def test_force_level_keeps_forces_inside_and_higher_levels_exact(
    robots: dict[str, Robot], name: str, rng: np.random.Generator
) -> None:
    """Low friction and a demanding posture: the forces leave the cone without the level."""
    robot, spec, _, q0 = humanoid(name)
    contacts = foot_contacts(name, friction=0.3)
    robot.update(q0)
    Js, drift = support_jacobian(robot, contacts)
    levels = [
        (robot.com_jacobian, -robot.com_drift),
        (robot.frame_jacobian(spec.pelvis)[3:], -robot.frame_drift(spec.pelvis)[3:]),
        (np.eye(robot.nv)[6:], 30.0 * rng.normal(size=robot.nv - 6)),
    ]
    kw = {
        "mass_matrix": robot.mass_matrix,
        "bias": robot.nonlinear_effects,
        "support": Js,
        "support_acceleration": -drift,
        "force_weights": force_weights(contacts),
    }
    free = resolve_wholebody(levels, **kw)  # type: ignore[arg-type]
    fc = force_constraints(robot, contacts)
    kept = resolve_wholebody(levels, force_constraints=fc, **kw)  # type: ignore[arg-type]
    assert contact_report(robot, contacts, free.contact_forces).friction_violation.max() > 5.0
    rep = contact_report(robot, contacts, kept.contact_forces)
    assert max(rep.friction_violation.max(), rep.unilateral_violation.max()) < 1e-5
    assert rep.cop_violation.max() < 1e-8
    assert kept.force_slack < 1e-5
    assert np.all(rep.normal_force >= MIN_NORMAL_FORCE - 1e-5)
    for d in kept.levels[:2]:  # the strict levels still reach their accelerations
        assert d.residual_norm < 1e-9
    assert kept.levels[2].residual_norm >= free.levels[2].residual_norm - 1e-9  # posture gave
    assert np.all(kept.tau[:6] == 0.0)
    # Through Pinocchio's constrained dynamics: the contacts hold, the forces are those.
    data = robot.model.createData()
    v = np.zeros(robot.nv)
    qdd = np.array(pin.forwardDynamics(robot.model, data, q0, v, kept.tau, Js, drift))
    assert _rel(Js @ qdd + drift, float(np.abs(qdd).max())) < 1e-8
    np.testing.assert_allclose(np.array(data.lambda_c), kept.contact_forces, atol=1e-6)
    # Forces that satisfy the constraints are exactly those the report finds no fault with.
    assert np.all(fc.matrix @ kept.contact_forces <= fc.bound + 1e-5)


def test_mujoco_force_level_keeps_a_lateral_push_inside_the_cone_g1() -> None:
    """mu = 0.15 in the controller, 1.5 N/kg lateral push: the cone is left without the
    level, and kept with it (balance and posture relaxed together)."""
    kw = {"push_time": 0.3, "direction": (0.0, 1.0, 0.0), "friction": 0.15}
    _, free = push_recovery("g1", 0.8, **kw)  # type: ignore[arg-type]
    traj, kept = push_recovery("g1", 0.8, keep_forces_inside=True, relax_levels=2, **kw)  # type: ignore[arg-type]
    assert free["friction_violation_max"] > 5.0
    assert kept["friction_violation_max"] < 1e-3
    assert kept["unilateral_violation_max"] == 0.0 and kept["cop_violation_max"] < 1e-6
    assert traj.extras["force_slack"].max() < 1e-3
    assert kept["pelvis_height_min"] > 0.95 * kept["pelvis_height_start"]
    assert kept["foot_slip_max"] < 0.005
