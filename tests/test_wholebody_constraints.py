"""Whole-body constraints as levels of the hierarchy: contact forces and torque limits.

Every check is independent of the solver under test: friction pyramids against the cone in
closed form, forces recomputed by Pinocchio's constrained forward dynamics from the torques,
violations measured by ``contact_report``, and the lexicographic optimum of each level
compared with a cascade of quadprog QPs written on other unknowns (accelerations, forces and
torques with the equations of motion as equality constraints).
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
import quadprog

from taskprio.control.wholebody import (
    MIN_NORMAL_FORCE,
    ForceConstraints,
    WholeBodyController,
    WholeBodyResult,
    contact_report,
    foot_contacts,
    force_constraints,
    force_weights,
    resolve_wholebody,
    support_jacobian,
)
from taskprio.errors import TaskprioError
from taskprio.robot import Robot
from taskprio.scenarios.wholebody_cases import humanoid
from taskprio.stack import Stack
from taskprio.tasks import ComTask, PostureTask

Array = np.ndarray
PELVIS = {"g1": "pelvis", "talos": "base_link"}
HANDS = {"g1": "left_rubber_hand", "talos": "gripper_left_base_link"}


def _standing(name: str, friction: float) -> tuple[Robot, list, Array, Array, Array]:
    robot, _, _, q0 = humanoid(name)
    contacts = foot_contacts(name, friction=friction)
    robot.update(q0)
    Js, drift = support_jacobian(robot, contacts)
    return robot, contacts, q0, Js, drift


def _demanding_levels(robot: Robot, name: str, rng: np.random.Generator) -> list:
    """CoM held (feasible), a hand pushed hard sideways, and a posture far from the state."""
    hand = HANDS[name]
    return [
        (robot.com_jacobian, -robot.com_drift),
        (
            robot.frame_jacobian(hand)[:3],
            np.array([0.0, 40.0, -20.0]) - robot.frame_drift(hand)[:3],
        ),
        (np.eye(robot.nv)[6:], 40.0 * rng.normal(size=robot.nv - 6)),
    ]


def _dynamics_kw(robot: Robot, Js: Array, drift: Array) -> dict:
    return {
        "mass_matrix": robot.mass_matrix,
        "bias": robot.nonlinear_effects,
        "support": Js,
        "support_acceleration": -drift,
    }


def _pinocchio_forces(robot: Robot, q: Array, tau: Array, Js: Array, drift: Array) -> tuple:
    """Accelerations and contact forces of the torques by Pinocchio's constrained dynamics."""
    data = robot.model.createData()
    qdd = np.array(pin.forwardDynamics(robot.model, data, q, np.zeros(robot.nv), tau, Js, drift))
    return qdd, np.array(data.lambda_c)


# ----------------------------------------------------------------------------- the cone
@pytest.mark.parametrize("facets", [3, 4, 8])
def test_friction_pyramid_is_inscribed_in_the_cone(facets: int, rng: np.random.Generator) -> None:
    """Forces inside the pyramid are inside the cone (contact_report finds nothing); the
    pyramid's edges lie on the cone, and just beyond a face's apothem the row is violated."""
    mu = 0.4
    robot, contacts, _, _, _ = _standing("talos", mu)
    fc = force_constraints(robot, contacts, min_normal_force=0.0, facets=facets)
    c = contacts[0]
    R = robot.frame_rotation(c.frame)
    n = c.normal
    t1 = R[:, 0] - (R[:, 0] @ n) * n
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(n, t1)

    def wrench(force: Array) -> Array:
        f = np.zeros(12)
        f[:3] = force
        f[6:9] = [0.0, 0.0, 100.0]  # the other foot: straight down, inside everything
        # The moment about the frame origin that puts the CoP at the sole centre.
        centre = R @ c.sole_centre
        f[3:6] = np.cross(centre, force)
        f[9:12] = np.cross(
            robot.frame_rotation(contacts[1].frame) @ contacts[1].sole_centre, f[6:9]
        )
        return f

    inside = 0
    for _ in range(400):
        fn = rng.uniform(1.0, 100.0)
        ft = rng.normal(size=2) * mu * fn
        f = wrench(fn * n + ft[0] * t1 + ft[1] * t2)
        if np.all(fc.matrix @ f <= fc.bound + 1e-12):
            inside += 1
            rep = contact_report(robot, contacts, f)
            assert rep.friction_violation.max() <= 1e-9
    assert inside > 50
    for j in range(facets):
        fn = 50.0
        edge = (2 * j + 1) * math.pi / facets  # a vertex of the inscribed polygon
        d = math.cos(edge) * t1 + math.sin(edge) * t2
        f = wrench(fn * n + mu * fn * d)
        slack = fc.matrix @ f - fc.bound
        assert slack.max() <= 1e-9 * fn  # on the cone and inside the pyramid
        assert np.count_nonzero(np.abs(slack) <= 1e-9 * fn) >= 2  # two faces meet there
        face = 2 * j * math.pi / facets
        d = math.cos(face) * t1 + math.sin(face) * t2
        beyond = wrench(fn * n + 1.001 * mu * math.cos(math.pi / facets) * fn * d)
        assert (fc.matrix @ beyond - fc.bound).max() > 0.0


def test_bad_constraint_input_is_named() -> None:
    robot, contacts, _, Js, drift = _standing("g1", 0.5)
    with pytest.raises(TaskprioError, match="facets"):
        force_constraints(robot, contacts, facets=2)
    with pytest.raises(TaskprioError, match="facets"):
        force_constraints(robot, contacts, facets=4.0)  # type: ignore[arg-type]
    kw = _dynamics_kw(robot, Js, drift)
    levels = [(robot.com_jacobian, np.zeros(3))]
    with pytest.raises(TaskprioError, match="torque_limits"):
        resolve_wholebody(levels, torque_limits=-np.ones(robot.nv - 6), **kw)
    with pytest.raises(TaskprioError, match="torque_limits"):
        resolve_wholebody(levels, torque_limits=np.ones(robot.nv), **kw)
    bad = ForceConstraints(np.zeros((2, 5)), np.zeros(2))
    with pytest.raises(TaskprioError, match="force_constraints"):
        resolve_wholebody(levels, force_constraints=bad, **kw)
    with pytest.raises(TaskprioError, match="friction_facets"):
        WholeBodyController(robot, Stack([ComTask("com", robot.com)]), contacts, friction_facets=2)


# ----------------------------------------------------------------------------- binding
@pytest.mark.parametrize("name", ["g1", "talos"])
def test_binding_constraints_hold_through_pinocchio_dynamics(
    name: str, rng: np.random.Generator
) -> None:
    """Low friction, tight torque limits, demanding levels: without the constraint levels the
    forces leave the cones and the torques their limits; with them (on top of the hand and the
    posture, below the CoM) Pinocchio's constrained dynamics, fed the torques, gives back the
    solver's forces and accelerations, and those forces are in the cones, with the CoP in the
    soles, the normal forces above the minimum and every torque within its limit."""
    robot, contacts, q0, Js, drift = _standing(name, 0.2)
    kw = _dynamics_kw(robot, Js, drift)
    levels = _demanding_levels(robot, name, rng)
    free = resolve_wholebody(levels, force_weights=force_weights(contacts), **kw)
    limits = 0.5 * np.abs(free.tau[6:]).max() * np.ones(robot.nv - 6)
    fc = force_constraints(robot, contacts)
    assert contact_report(robot, contacts, free.contact_forces).friction_violation.max() > 1.0
    kept = resolve_wholebody(
        levels,
        force_constraints=fc,
        torque_limits=limits,
        relax_levels=2,
        force_weights=force_weights(contacts),
        **kw,
    )
    assert kept.backend.startswith("hqp:")
    assert np.all(kept.tau[:6] == 0.0)
    qdd, lam = _pinocchio_forces(robot, q0, kept.tau, Js, drift)
    scale = max(1.0, float(np.abs(lam).max()))
    np.testing.assert_allclose(lam, kept.contact_forces, atol=1e-6 * scale)
    np.testing.assert_allclose(qdd, kept.qddot, atol=1e-6 * max(1.0, float(np.abs(qdd).max())))
    rep = contact_report(robot, contacts, lam)
    assert rep.friction_violation.max() < 1e-6 * scale
    assert rep.unilateral_violation.max() == 0.0
    assert rep.cop_violation.max() < 1e-8
    assert np.all(rep.normal_force >= MIN_NORMAL_FORCE - 1e-6 * scale)
    assert np.all(np.abs(kept.tau[6:]) <= limits * (1.0 + 1e-9))
    assert kept.force_slack < 1e-6 * scale and kept.torque_slack < 1e-6 * limits[0]
    # The constraints did bind: some torque at its limit, some row of the cones at its bound.
    assert np.isclose(np.abs(kept.tau[6:]).max(), limits[0], rtol=1e-6)
    assert np.any(np.abs(fc.matrix @ lam - fc.bound) < 1e-6 * scale)
    # The CoM level above the constraints is met exactly.
    assert kept.levels[0].residual_norm < 1e-8 * max(1.0, float(np.abs(levels[0][1]).max()))


# ----------------------------------------------------------------------------- inactive
@pytest.mark.parametrize("name", ["g1", "talos"])
@pytest.mark.parametrize("distribute", [False, True])
def test_inactive_constraints_give_the_recursion(
    name: str, distribute: bool, rng: np.random.Generator
) -> None:
    """Wide cones, far torque limits: the constrained hierarchy returns the recursion's
    torques, accelerations and level residuals (the support-consistency properties hold)."""
    robot, contacts, q0, Js, drift = _standing(name, 50.0)
    kw = _dynamics_kw(robot, Js, drift)
    levels = [
        (robot.com_jacobian, 0.1 * rng.normal(size=3) - robot.com_drift),
        (np.eye(robot.nv)[6:], 0.5 * rng.normal(size=robot.nv - 6)),
    ]
    d = force_weights(contacts) if distribute else None
    free = resolve_wholebody(levels, force_weights=d, **kw)
    fc = force_constraints(robot, contacts, min_normal_force=0.0)
    # The contacts' CoP rows are what this posture could bind; make sure nothing does.
    assert np.all(fc.matrix @ free.contact_forces < fc.bound - 1e-3)
    kept = resolve_wholebody(
        levels,
        force_constraints=fc,
        torque_limits=1e3 * (1.0 + np.abs(free.tau[6:])),
        force_weights=d,
        **kw,
    )
    scale = float(np.abs(free.tau).max())
    np.testing.assert_allclose(kept.tau, free.tau, atol=1e-7 * scale)
    np.testing.assert_allclose(kept.qddot, free.qddot, atol=1e-7 * np.abs(free.qddot).max())
    for a, b in zip(kept.levels, free.levels):
        assert abs(a.residual_norm - b.residual_norm) <= 1e-7 * (1.0 + b.residual_norm)
        assert a.rank == b.rank
    qdd, _ = _pinocchio_forces(robot, q0, kept.tau, Js, drift)
    assert float(np.abs(Js @ qdd + drift).max()) < 1e-8 * max(1.0, float(np.abs(qdd).max()))


# ----------------------------------------------------------------------------- lexicographic
def _qp(P: Array, p: Array, E: Array, e: Array, G: Array, g: Array) -> Array:
    """min 1/2 x^T P x + p^T x s.t. E x = e, G x <= g, by quadprog (Goldfarb-Idnani)."""
    C = np.vstack([E, -G]).T
    b = np.concatenate([e, -g])
    return np.asarray(quadprog.solve_qp(P, -p, C, b, E.shape[0])[0])


def _quadprog_cascade(
    robot: Robot,
    Js: Array,
    cs: Array,
    strict: list,
    fc: ForceConstraints,
    limits: Array,
    relaxed: list,
) -> list[float]:
    r"""Optimal slack norms, level by level, in the unknowns x = (qddot, f, Gamma, w).

    Equations of motion :math:`A \ddot q - J_s^T f - S^T \Gamma = -h`, contacts
    :math:`J_s \ddot q = c_s`. Each level minimises its squared slack w with every level above
    held at its optimum (equality levels at their optimal values, the inequality levels
    widened by their optimal slack), plus a 1e-9 Tikhonov term for a definite Hessian.
    """
    n, m = robot.nv, Js.shape[0]
    na = n - 6
    N = n + m + na
    A, h = robot.mass_matrix, robot.nonlinear_effects
    S = np.eye(n)[6:]
    E = np.vstack([np.hstack([A, -Js.T, -S.T]), np.hstack([Js, np.zeros((m, m + na))])])
    e = np.concatenate([-h, cs])
    pin_rows, pin_vals = [], []
    ineq_G, ineq_g = [np.zeros((0, N))], [np.zeros(0)]
    force_rows = np.hstack(
        [np.zeros((fc.matrix.shape[0], n)), fc.matrix, np.zeros((fc.matrix.shape[0], na))]
    )
    torque_rows = np.hstack([np.zeros((2 * na, n + m)), np.vstack([np.eye(na), -np.eye(na)])])
    torque_bound = np.concatenate([limits, limits])
    order = [("eq", J, a) for J, a in strict]
    order += [("ineq", force_rows, fc.bound), ("ineq", torque_rows, torque_bound)]
    order += [("eq", J, a) for J, a in relaxed]
    norms = []
    for kind, R, r in order:
        k = R.shape[0]
        Rx = R if R.shape[1] == N else np.hstack([R, np.zeros((k, N - R.shape[1]))])
        P = 1e-9 * np.eye(N + k)
        P[N:, N:] = 2.0 * np.eye(k)
        Ex = np.hstack([E, np.zeros((E.shape[0], k))])
        Eall = [Ex]
        eall = [e]
        for Pr, pv in zip(pin_rows, pin_vals):
            Eall.append(np.hstack([Pr, np.zeros((Pr.shape[0], k))]))
            eall.append(pv)
        Gall = [np.hstack([g, np.zeros((g.shape[0], k))]) for g in ineq_G]
        gall = list(ineq_g)
        if kind == "eq":  # R x - w = r
            Eall.append(np.hstack([Rx, -np.eye(k)]))
            eall.append(r)
        else:  # R x - w <= r, w >= 0
            Gall.append(np.hstack([Rx, -np.eye(k)]))
            gall.append(r)
            Gall.append(np.hstack([np.zeros((k, N)), -np.eye(k)]))
            gall.append(np.zeros(k))
        x = _qp(
            P,
            np.zeros(N + k),
            np.vstack(Eall),
            np.concatenate(eall),
            np.vstack(Gall),
            np.concatenate(gall),
        )
        w = x[N:]
        norms.append(float(np.linalg.norm(w)))
        if kind == "eq":
            pin_rows.append(Rx)
            pin_vals.append(Rx @ x[:N])
        else:
            ineq_G.append(Rx)
            ineq_g.append(r + np.maximum(w, 0.0) + 1e-9)
    return norms


def _hqp_norms(res: WholeBodyResult, robot: Robot, fc: ForceConstraints, limits: Array) -> list:
    f, g = res.contact_forces, res.tau[6:]
    contact = np.maximum(fc.matrix @ f - fc.bound, 0.0)
    torque = np.maximum(np.abs(g) - limits, 0.0)
    norms = [d.residual_norm for d in res.levels]
    return [norms[0], float(np.linalg.norm(contact)), float(np.linalg.norm(torque)), *norms[1:]]


@pytest.mark.parametrize("name", ["g1", "talos"])
@pytest.mark.parametrize("friction", [0.2, 0.6])
def test_levels_are_lexicographically_optimal_against_quadprog(
    name: str, friction: float, rng: np.random.Generator
) -> None:
    """The CoM above the constraints, hand and posture below: each level's optimal slack norm
    equals that of an independent quadprog cascade on (qddot, f, Gamma) with the equations of
    motion as constraints, binding or not."""
    robot, contacts, _, Js, drift = _standing(name, friction)
    kw = _dynamics_kw(robot, Js, drift)
    levels = _demanding_levels(robot, name, rng)
    free = resolve_wholebody(levels, **kw)
    limits = 0.6 * np.abs(free.tau[6:]).max() * np.ones(robot.nv - 6)
    fc = force_constraints(robot, contacts)
    res = resolve_wholebody(
        levels, force_constraints=fc, torque_limits=limits, relax_levels=2, **kw
    )
    want = _quadprog_cascade(robot, Js, -drift, levels[:1], fc, limits, levels[1:])
    got = _hqp_norms(res, robot, fc, limits)
    scale = max(want) + 1.0
    np.testing.assert_allclose(got, want, atol=1e-5 * scale, rtol=1e-5)
    assert want[3] > free.levels[1].residual_norm  # the hand gave way to the constraints


# ----------------------------------------------------------------------------- random inputs
@pytest.mark.parametrize("support_kind", ["two_feet", "redundant"])
@pytest.mark.parametrize("conditioning", ["random", "ill"])
def test_random_inputs_constraint_levels_are_optimal(
    support_kind: str, conditioning: str, rng: np.random.Generator
) -> None:
    """Random SPD inertia (condition 1e3 or 1e9), a random or rank-deficient support, random
    force rows G f <= h (feasible or not) and torque limits, both levels on top: the forces and
    accelerations of the torques (recomputed from the KKT system of the constrained dynamics)
    are the solver's, and each level's slack is the least one (quadprog over Gamma on the
    explicit support-consistent dynamics, the level above held at its optimum)."""
    n, na = 20, 14
    Q = np.linalg.qr(rng.normal(size=(n, n)))[0]
    top = 3.0 if conditioning == "random" else 9.0
    A = Q @ np.diag(np.logspace(-top / 2, top / 2, n)) @ Q.T
    A = 0.5 * (A + A.T)
    # The explicit reference below forms A^-1 and J_s A^-1 J_s^T: it loses ~ kappa eps.
    tol = 1e-6 if conditioning == "random" else 1e-3
    h = rng.normal(size=n)
    if support_kind == "two_feet":
        Js = rng.normal(size=(12, n))
    else:
        Js = rng.normal(size=(24, 12)) @ rng.normal(size=(12, n))
    cs = Js @ rng.normal(size=n)
    m = Js.shape[0]
    G = rng.normal(size=(10, m))
    bound = np.abs(rng.normal(size=10))
    fc = ForceConstraints(G, bound)
    limits = np.full(na, 0.5)
    levels = [
        (rng.normal(size=(3, n)), rng.normal(size=3)),
        (np.eye(n)[6:], 5 * rng.normal(size=na)),
    ]
    kw = {"mass_matrix": A, "bias": h, "support": Js, "support_acceleration": cs}
    res = resolve_wholebody(
        levels, force_constraints=fc, torque_limits=limits, relax_levels=2, **kw
    )
    tau = res.tau
    assert np.all(tau[:6] == 0.0)
    # The accelerations and forces of these torques from the KKT system (for a redundant
    # support f is not unique: compare J_s^T f, the generalized force it exerts).
    K = np.block([[A, -Js.T], [Js, np.zeros((m, m))]])
    sol = np.linalg.lstsq(K, np.concatenate([tau - h, cs]), rcond=1e-13)[0]
    qdd, f = sol[:n], sol[n:]
    np.testing.assert_allclose(qdd, res.qddot, atol=1e-6 * max(1.0, np.abs(qdd).max()))
    gen = Js.T @ f
    np.testing.assert_allclose(
        Js.T @ res.contact_forces, gen, atol=1e-6 * max(1.0, np.abs(gen).max())
    )
    # Independently: f = F Gamma + f0 from the explicit support-consistent dynamics.
    Ai = np.linalg.inv(A)
    # Lambda_s = (J_s A^-1 J_s^T)^+ on the rank of J_s (known: 12), not on a threshold.
    ev, U = np.linalg.eigh(Js @ Ai @ Js.T)
    top_ev, top_u = ev[-12:], U[:, -12:]
    Lam = (top_u / top_ev) @ top_u.T
    S = np.eye(n)[6:]
    F, f0 = -Lam @ Js @ Ai @ S.T, Lam @ (cs + Js @ Ai @ h)
    np.testing.assert_allclose(
        F @ tau[6:] + f0, res.contact_forces, atol=tol * max(1.0, np.abs(f0).max())
    )
    # Contact level: the least violation of G f <= h over every torque.
    nw = 10
    P = np.zeros((na + nw, na + nw))
    P[:na, :na] = 1e-9 * np.eye(na)
    P[na:, na:] = 2.0 * np.eye(nw)
    Gq = np.vstack([np.hstack([G @ F, -np.eye(nw)]), np.hstack([np.zeros((nw, na)), -np.eye(nw)])])
    x = _qp(
        P,
        np.zeros(na + nw),
        np.zeros((0, na + nw)),
        np.zeros(0),
        Gq,
        np.concatenate([bound - G @ f0, np.zeros(nw)]),
    )
    w = x[na:]
    got = np.maximum(G @ res.contact_forces - bound, 0.0)
    assert abs(np.linalg.norm(got) - np.linalg.norm(w)) <= tol * (1.0 + np.linalg.norm(w))
    # Torque level: the least excess over the limits, the contact rows widened by their slack.
    P = np.zeros((2 * na, 2 * na))
    P[:na, :na] = 1e-9 * np.eye(na)
    P[na:, na:] = 2.0 * np.eye(na)
    I = np.eye(na)
    Gt = np.vstack(
        [
            np.hstack([G @ F, np.zeros((nw, na))]),
            np.hstack([I, -I]),
            np.hstack([-I, -I]),
            np.hstack([np.zeros((na, na)), -I]),
        ]
    )
    gt = np.concatenate([bound - G @ f0 + np.maximum(w, 0.0) + 1e-9, limits, limits, np.zeros(na)])
    x = _qp(P, np.zeros(2 * na), np.zeros((0, 2 * na)), np.zeros(0), Gt, gt)
    excess = np.maximum(np.abs(tau[6:]) - limits, 0.0)
    least = float(np.linalg.norm(x[na:]))
    assert abs(float(np.linalg.norm(excess)) - least) <= 10 * tol * (1.0 + least)


# ----------------------------------------------------------------------------- controller
def test_controller_keeps_forces_and_torques_within_limits() -> None:
    """One tick of the controller with the contact and torque levels on top of a posture that
    asks for too much: no violation reported, no joint clipped, the base torque exactly 0."""
    robot, _, _, q0 = humanoid("talos")
    contacts = foot_contacts("talos", friction=0.2)
    robot.update(q0)
    posture = PostureTask("posture", q0[7:] + 0.4, kp=400.0)
    com = ComTask("com", robot.com.copy())
    limits = np.full(robot.nv, 60.0)  # the base entries are not used
    stack = Stack([[com], [posture]])
    ctl = WholeBodyController(
        robot,
        stack,
        contacts,
        keep_forces_inside=True,
        limit_torques=True,
        torque_limits=limits,
        relax_levels=2,
        friction_facets=6,
    )
    out = ctl(0.0, q0, np.zeros(robot.nv))
    ex = out.extras
    assert ex["saturated"][0] == 0.0
    assert np.all(np.abs(out.command[6:]) <= 60.0 * (1.0 + 1e-9))
    assert ex["friction_violation"].max() < 1e-6 and ex["cop_violation"].max() < 1e-8
    assert np.all(out.command[:6] == 0.0)
    free = WholeBodyController(robot, stack, contacts, torque_limits=limits)(
        0.0, q0, np.zeros(robot.nv)
    )
    assert free.extras["saturated"][0] > 0  # the same stack without the levels clips


# ----------------------------------------------------------------------------- retries
def _failing_above(count: int, regularized_fails: bool):  # type: ignore[no-untyped-def]
    """resolve_hqp that fails like a degenerate level QP for more than ``count`` levels."""
    import taskprio.control.wholebody.constrained as constrained

    real = constrained.resolve_hqp

    def fake(levels, *, regularization=0.0, warm_start=None):  # type: ignore[no-untyped-def]
        if len(levels) > count and (regularization == 0.0 or regularized_fails):
            raise TaskprioError("levels[2]: neither daqp nor proxsuite solved the level QP")
        return real(levels, regularization=regularization, warm_start=warm_start)

    return fake


@pytest.mark.parametrize("regularized_fails", [False, True])
def test_a_failed_level_qp_is_retried_and_said(
    regularized_fails: bool, rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    """When the exact cascade fails, the damped one answers (backend '+retry-regularized',
    slacks within 1e-5 of the exact ones); when that fails too, the hierarchy without its
    lowest levels (the levels kept exact, the posture left to the least-norm choice)."""
    import taskprio.control.wholebody.constrained as constrained

    robot, contacts, _, Js, drift = _standing("talos", 0.2)
    kw = _dynamics_kw(robot, Js, drift)
    levels = _demanding_levels(robot, "talos", rng)
    fc = force_constraints(robot, contacts)
    args = {"force_constraints": fc, "relax_levels": 2, **kw}
    exact = resolve_wholebody(levels, **args)
    # Hierarchy: CoM, contact, hand, posture (4 levels): the posture is the one to drop.
    monkeypatch.setattr(constrained, "resolve_hqp", _failing_above(3, regularized_fails))
    got = resolve_wholebody(levels, **args)
    if not regularized_fails:
        assert got.backend.endswith("+retry-regularized")
        for a, b in zip(got.levels, exact.levels):
            assert abs(a.residual_norm - b.residual_norm) <= 1e-5 * (1.0 + b.residual_norm)
    else:
        assert got.backend.endswith("+retry-without-lowest-1")
        for a, b in zip(got.levels[:2], exact.levels[:2]):
            assert abs(a.residual_norm - b.residual_norm) <= 1e-9 * (1.0 + b.residual_norm)
        assert got.levels[2].residual_norm >= exact.levels[2].residual_norm - 1e-9
    rep = contact_report(robot, contacts, got.contact_forces)
    assert rep.friction_violation.max() < 1e-6 * float(np.abs(got.contact_forces).max())
    monkeypatch.setattr(constrained, "resolve_hqp", _failing_above(0, True))
    with pytest.raises(TaskprioError, match="level QP"):
        resolve_wholebody(levels, **args)


# ----------------------------------------------------------------------------- study
def test_talos_friction_reach_study_keeps_forces_in_the_cones() -> None:
    """The registered study runs from its file; its forces stay in the cones and its torques
    within the limits (a short run)."""
    from taskprio.scenarios.contact_cases import talos_friction_reach
    from taskprio.scenarios.studies import STUDIES

    assert "talos_friction_reach" in STUDIES
    traj, m = talos_friction_reach(duration=0.06)
    assert m["friction_ratio_max"] <= 1.0 + 1e-6
    assert m["torque_ratio_max"] <= 1.0 + 1e-9
    assert m["normal_force_min"] >= MIN_NORMAL_FORCE - 1e-6
    assert m["saturated_ticks"] == 0 and m["base_torque_max"] == 0.0
    assert traj.extras["friction_ratio"].shape == (len(traj.t), 2)
    with pytest.raises(TaskprioError, match="torque_scale"):
        talos_friction_reach(duration=0.01, torque_scale=1.5)


def test_set_based_joint_limits_are_one_sided_bounds_of_the_hierarchy() -> None:
    """A knee inside its safety band with a posture driving it outward: with the constraint
    levels the set-based rows are the bounds s J qddot <= s a (Moe et al. 2016's activation as
    the inequality it stands for), kept exactly, and the rows at their bound are reported
    active to the stack."""
    from taskprio.tasks import JointLimitTask

    robot, _, _, q0 = humanoid("talos")
    contacts = foot_contacts("talos", friction=0.8)
    q = q0.copy()
    j = robot.joint_q_index("leg_left_4_joint")
    upper = robot.model.upperPositionLimit[j]
    q[j] = upper - 0.02  # inside the 0.05 rad band
    robot.update(q)
    target = q[7:].copy()
    target[j - 7] = upper + 0.5
    limits = JointLimitTask("joint_limits", robot, band=0.05)
    stack = Stack([[limits], [ComTask("com", robot.com.copy())], [PostureTask("posture", target)]])
    ctl = WholeBodyController(robot, stack, contacts, keep_forces_inside=True, relax_levels=2)
    ctl(0.0, q, np.zeros(robot.nv))
    res = ctl.last_result
    assert res is not None and res.backend.startswith("hqp:")
    robot.update(q, np.zeros(robot.nv))
    problem = stack.build(robot, acceleration=True)
    assert problem.modes is not None
    rows = np.flatnonzero(problem.modes)
    assert rows.size
    s = problem.modes[rows].astype(float)
    value = problem.J[rows] @ res.qddot
    assert np.all(s * (value - problem.b[rows]) <= 1e-8 * (1.0 + np.abs(problem.b[rows])))
    # The knee's row binds (the posture pushes it outward): its acceleration is at the bound.
    v_col = robot.model.joints[robot.model.getJointId("leg_left_4_joint")].idx_v
    knee = [r for r in rows if problem.J[r, v_col] != 0.0]
    assert knee and np.isclose(problem.J[knee[0]] @ res.qddot, problem.b[knee[0]], atol=1e-8)
