"""Identities of the articulated underwater model (reference page: underwater-model.md)."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from taskprio import Robot, TaskprioError
from taskprio import underwater as uw
from taskprio.underwater.plant import UnderwaterPlant

BUILDERS = {
    "remus100": uw.remus100,
    "bluerov2": uw.bluerov2_heavy,
    "vms": uw.bluerov2_manipulator,
    "snake": uw.eelume_snake,
}
ARTICULATED = ["vms", "snake"]


def _state(model: uw.UnderwaterModel, seed: int, speed: float = 0.5):
    rng = np.random.default_rng(seed)
    q = model.robot.random_configuration(rng)
    v = speed * rng.normal(size=model.nv)
    return rng, q, v


def _ideal(model: uw.UnderwaterModel, *, gravity: bool, buoyancy: bool) -> uw.UnderwaterModel:
    """Added mass only (no damping), optionally without weight and buoyancy."""
    links = [
        uw.LinkHydro(
            lk.frame,
            lk.added_mass,
            buoyancy=lk.buoyancy if buoyancy else 0.0,
            center_of_buoyancy=lk.center_of_buoyancy,
        )
        for lk in model.links
    ]
    pm = model.robot.model.copy()
    if not gravity:
        pm.gravity = pin.Motion.Zero()
    return uw.UnderwaterModel(Robot(pm), links, model.thrusters)


def _neutral_centred(model: uw.UnderwaterModel) -> uw.UnderwaterModel:
    """Every hydrodynamic link buoyant by exactly its body's weight, at its centre of mass."""
    pm = model.robot.model
    g = model.gravity_acceleration
    links = []
    for lk in model.links:
        frame = pm.frames[model.robot.frame_id(lk.frame)]
        body = frame.placement.actInv(pm.inertias[frame.parentJoint])
        links.append(
            uw.LinkHydro(
                lk.frame,
                lk.added_mass,
                lk.linear_damping,
                lk.quadratic_damping,
                body.mass * g,
                np.array(body.lever),
                lk.strips,
            )
        )
    return model.replace_links(links)


def test_remus_added_mass_from_lamb_factors():
    ma = uw.spheroid_added_mass(1.6, 0.19, rho=1026.0, roll_factor=0.3)
    expected = [0.8389, 29.4376, 29.4376, 0.0336, 3.4262, 3.4262]
    np.testing.assert_allclose(np.diag(ma), expected, atol=6e-5)
    model = uw.remus100()
    assert model.robot.total_mass == pytest.approx(31.03, abs=0.01)


@pytest.mark.parametrize("name", list(BUILDERS))
def test_vectorized_terms_match_the_per_link_loop(name):
    model = BUILDERS[name]().with_current(uw.Current([0.2, -0.3, 0.1]))
    for seed in range(3):
        _, q, v = _state(model, seed)
        fast, ref = model.terms(q, v, 0.7), model.terms_reference(q, v, 0.7)
        for key in ("mass_matrix", "coriolis", "damping", "restoring"):
            np.testing.assert_allclose(getattr(fast, key), getattr(ref, key), atol=1e-10)


@pytest.mark.parametrize("name", list(BUILDERS))
def test_model_equals_pinocchio_when_hydrodynamics_are_zero(name):
    model = BUILDERS[name]().without_hydrodynamics()
    pm, pd = model.robot.model, model.robot.model.createData()
    for seed in range(3):
        rng, q, v = _state(model, seed)
        tau = rng.normal(size=model.nv)
        terms = model.terms(q, v)
        crba = pin.crba(pm, pd, q)
        np.testing.assert_allclose(
            terms.mass_matrix, np.triu(crba) + np.triu(crba, 1).T, atol=1e-12
        )
        np.testing.assert_allclose(terms.bias, pin.nonLinearEffects(pm, pd, q, v), atol=1e-11)
        np.testing.assert_allclose(
            model.forward_dynamics(q, v, tau), pin.aba(pm, pd, q, v, tau), atol=1e-9
        )
        a = rng.normal(size=model.nv)
        np.testing.assert_allclose(
            model.inverse_dynamics(q, v, a), pin.rnea(pm, pd, q, v, a), atol=1e-10
        )


@pytest.mark.parametrize("name", [*ARTICULATED, "bluerov2"])
def test_mdot_minus_2c_is_skew_symmetric(name):
    model = BUILDERS[name]()
    h = 1e-6
    for seed in range(3):
        _, q, v = _state(model, seed)
        pm = model.robot.model
        mdot = (
            model.mass_matrix(pin.integrate(pm, q, h * v))
            - model.mass_matrix(pin.integrate(pm, q, -h * v))
        ) / (2 * h)
        cmat = model.coriolis_matrix(q, v)
        s = mdot - 2.0 * cmat
        scale = np.abs(mdot).max() + np.abs(cmat).max()
        assert np.abs(s + s.T).max() < 1e-6 * scale
        # the matrix is a factorization of the Coriolis vector of the model
        np.testing.assert_allclose(cmat @ v, model.terms(q, v).coriolis, atol=1e-9 * scale)


@pytest.mark.parametrize("name", ARTICULATED)
def test_energy_is_conserved_without_damping_restoring_input(name):
    model = _ideal(BUILDERS[name](), gravity=False, buoyancy=False)
    _, q, v = _state(model, 1)
    plant = UnderwaterPlant(model, max_step=0.002)
    plant.reset(q, v)
    e0 = plant.energy()
    energies = []
    for _ in range(250):  # 0.5 s at 2 ms
        plant.step(np.zeros(model.nv), 0.002)
        energies.append(plant.energy())
    drift = np.abs(np.array(energies) - e0).max() / e0
    assert drift < 1e-9, drift


@pytest.mark.parametrize("name", ARTICULATED)
def test_kinetic_plus_potential_is_conserved_with_restoring(name):
    model = _ideal(BUILDERS[name](), gravity=True, buoyancy=True)
    _, q, v = _state(model, 2)
    plant = UnderwaterPlant(model, max_step=0.002)
    plant.reset(q, v)
    e0, k0 = plant.energy(), model.kinetic_energy(q, v)
    energies = []
    for _ in range(250):
        plant.step(np.zeros(model.nv), 0.002)
        energies.append(plant.energy())
    assert np.abs(np.array(energies) - e0).max() < 1e-8 * k0


@pytest.mark.parametrize("name", list(BUILDERS))
def test_energy_rate_equals_input_power_minus_dissipation(name):
    """dE/dt = zeta^T tau - zeta^T D zeta at random states (still water), by central
    differences along the flow."""
    model = BUILDERS[name]()
    pm = model.robot.model
    h = 1e-6
    for seed in range(3):
        rng, q, v = _state(model, seed)
        tau = 5.0 * rng.normal(size=model.nv)
        a = model.forward_dynamics(q, v, tau)
        e_plus = model.energy(pin.integrate(pm, q, h * v), v + h * a)
        e_minus = model.energy(pin.integrate(pm, q, -h * v), v - h * a)
        rate = (e_plus - e_minus) / (2 * h)
        dissipation = model.dissipation(q, v)
        assert dissipation >= 0.0
        expected = float(v @ tau) - dissipation
        assert rate == pytest.approx(expected, abs=1e-5 * (abs(v @ tau) + dissipation + 1.0))


@pytest.mark.parametrize("name", ARTICULATED)
def test_energy_balance_over_a_simulation(name):
    model = BUILDERS[name]()
    rng, q, v = _state(model, 4)
    tau = np.zeros(model.nv)
    tau[6:] = 2.0 * rng.normal(size=model.nv - 6)
    plant = UnderwaterPlant(model, max_step=0.001)
    plant.reset(q, v)
    e0 = plant.energy()
    power = [float(v @ tau) - model.dissipation(q, v)]
    dt = 0.001
    for _ in range(300):
        qk, vk = plant.step(tau, dt)
        power.append(float(vk @ tau) - model.dissipation(qk, vk))
    p = np.array(power)
    work = dt * (p.sum() - 0.5 * (p[0] + p[-1]))  # trapezoid
    change = plant.energy() - e0
    assert change == pytest.approx(work, rel=1e-4, abs=1e-6)


@pytest.mark.parametrize("name", [*ARTICULATED, "bluerov2"])
def test_neutral_centred_buoyancy_gives_zero_restoring_and_rest_stays_rest(name):
    model = _neutral_centred(BUILDERS[name]())
    rng = np.random.default_rng(0)
    for _ in range(3):
        q = model.robot.random_configuration(rng)
        assert np.abs(model.restoring(q)).max() < 1e-10
    plant = UnderwaterPlant(model)
    plant.reset(q, np.zeros(model.nv))
    for _ in range(20):
        _, v = plant.step(np.zeros(model.nv), 0.01)
    assert np.abs(v).max() < 1e-12
    assert np.abs(model.robot.difference(q, plant.q)).max() < 1e-12


def test_terminal_heave_speed_matches_closed_form():
    model = uw.bluerov2_heavy()
    hull = model.link("hull")
    d_l, d_q = hull.linear_damping[2, 2], hull.quadratic_damping[2, 2]
    force = abs(uw.vehicles.BLUEROV2_BUOYANCY - uw.vehicles.BLUEROV2_WEIGHT)
    w_t = (-d_l + math.sqrt(d_l**2 + 4 * d_q * force)) / (2 * d_q)
    plant = UnderwaterPlant(model, max_step=0.05)
    plant.reset(model.robot.neutral(), np.zeros(6))
    for _ in range(400):  # 40 s, about 27 time constants of the linearized heave
        _, v = plant.step(np.zeros(6), 0.1)
    # positively buoyant: rises, w < 0 in NED
    assert v[2] == pytest.approx(-w_t, rel=1e-6)
    assert np.abs(v[[0, 1, 3, 4, 5]]).max() < 1e-9


# ---------------------------------------------------------------- single hull vs Fossen
def _S(a):
    return np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])


def _quat_to_rot(x, y, z, w):
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _coriolis(M, nu):
    """Fossen (2011) Eq. 6.43: C(nu) from a 6x6 inertia, skew-symmetric parametrization."""
    a = M[:3, :3] @ nu[:3] + M[:3, 3:] @ nu[3:]
    b = M[3:, :3] @ nu[:3] + M[3:, 3:] @ nu[3:]
    return np.block([[np.zeros((3, 3)), -_S(a)], [-_S(a), -_S(b)]])


def _fossen_nudot(p, quat, nu, tau, v_c):
    """Fossen's equations written out: M_RB nudot + C_RB(nu) nu + M_A nudot_r
    + C_A(nu_r) nu_r + D(nu_r) nu_r + g(eta) = tau, constant irrotational current."""
    R = _quat_to_rot(*quat)
    nu_c = np.concatenate([R.T @ v_c, np.zeros(3)])
    nu_r = nu - nu_c
    nudot_c = np.concatenate([-_S(nu[3:]) @ R.T @ v_c, np.zeros(3)])
    f_g = R.T @ np.array([0, 0, p["W"]])
    f_b = -R.T @ np.array([0, 0, p["B"]])
    g = -np.concatenate([f_g + f_b, np.cross(p["r_g"], f_g) + np.cross(p["r_b"], f_b)])
    damp = p["DL"] @ nu_r + p["DQ"] @ (np.abs(nu_r) * nu_r)
    rhs = (
        tau
        - _coriolis(p["MRB"], nu) @ nu
        - _coriolis(p["MA"], nu_r) @ nu_r
        - damp
        - g
        + p["MA"] @ nudot_c
    )
    return np.linalg.solve(p["MRB"] + p["MA"], rhs)


def _random_hull(rng):
    m = rng.uniform(5, 50)
    r_g = rng.uniform(-0.05, 0.05, 3)
    a = rng.normal(size=(3, 3))
    I_g = a @ a.T + np.eye(3)
    MRB = np.block([[m * np.eye(3), -m * _S(r_g)], [m * _S(r_g), I_g - m * _S(r_g) @ _S(r_g)]])
    b = rng.normal(size=(6, 6))
    return {
        "MRB": MRB,
        "MA": b @ b.T,
        "DL": np.diag(rng.uniform(0, 10, 6)),
        "DQ": np.diag(rng.uniform(0, 30, 6)),
        "W": m * 9.81,
        "B": m * 9.81 * rng.uniform(0.95, 1.05),
        "r_g": r_g,
        "r_b": rng.uniform(-0.05, 0.05, 3),
    }


@pytest.mark.parametrize("with_current", [False, True])
@pytest.mark.parametrize("seed", range(4))
def test_single_hull_matches_fossen_equations(seed, with_current):
    rng = np.random.default_rng(seed)
    p = _random_hull(rng)
    v_c = rng.uniform(-0.5, 0.5, 3) if with_current else np.zeros(3)
    model = uw.fossen_vehicle(
        M_RB=p["MRB"],
        M_A=p["MA"],
        D_linear=p["DL"],
        D_quadratic=p["DQ"],
        weight=p["W"],
        buoyancy=p["B"],
        r_g=p["r_g"],
        r_b=p["r_b"],
        current=uw.Current(v_c),
    )
    for _ in range(5):
        q = model.robot.random_configuration(rng)
        nu = rng.normal(size=6)
        tau = 10.0 * rng.normal(size=6)
        expected = _fossen_nudot(p, q[3:7], nu, tau, v_c)
        np.testing.assert_allclose(model.forward_dynamics(q, nu, tau), expected, atol=1e-9)


def test_bluerov2_thruster_matrix_reproduces_the_table():
    model = uw.bluerov2_heavy()
    rng = np.random.default_rng(0)
    b = model.thruster_matrix(model.robot.random_configuration(rng))
    np.testing.assert_allclose(
        b,
        uw.vehicles.BLUEROV2_THRUSTER_MATRIX
        / np.linalg.norm(uw.vehicles.BLUEROV2_THRUSTER_MATRIX[:3], axis=0),
        atol=1e-12,
    )


@pytest.mark.parametrize("name", ARTICULATED)
def test_thruster_map_equals_pinocchio_external_forces(name):
    """B(q) u = -rnea(q, 0, 0, fext) + g(q) with each thrust as an external force."""
    model = BUILDERS[name]()
    pm = model.robot.model
    pd = pm.createData()
    rng, q, _ = _state(model, 3)
    u = rng.normal(size=model.n_thrusters)
    pin.framesForwardKinematics(pm, pd, q)
    fext = [pin.Force.Zero() for _ in range(pm.njoints)]
    for t, uj in zip(model.thrusters, u):
        frame = pm.frames[model.robot.frame_id(t.frame)]
        fext[frame.parentJoint] += frame.placement.act(pin.Force(t.wrench * uj))
    zero = np.zeros(model.nv)
    expected = pin.computeGeneralizedGravity(pm, pd, q) - pin.rnea(pm, pd, q, zero, zero, fext)
    np.testing.assert_allclose(model.thruster_matrix(q) @ u, expected, atol=1e-10)


def test_fossen_vehicle_rejects_inconsistent_centre_of_gravity():
    mrb = pin.Inertia(10.0, np.zeros(3), np.eye(3)).matrix()
    with pytest.raises(TaskprioError, match="centre of gravity"):
        uw.fossen_vehicle(
            M_RB=mrb,
            M_A=np.eye(6),
            D_linear=np.eye(6),
            D_quadratic=np.eye(6),
            weight=98.1,
            buoyancy=98.1,
            r_g=[0, 0, 0.02],
            r_b=[0, 0, 0],
        )


def test_added_mass_must_be_positive_semidefinite():
    with pytest.raises(TaskprioError, match="positive semidefinite"):
        uw.LinkHydro.from_sname("base", added_mass=(5.5, 0, 0, 0, 0, 0))


def test_cylinder_added_mass_is_the_strip_integral():
    """Strip theory by quadrature vs the closed form of cylinder_link (offset link)."""
    r, L, s0, rho = 0.1, 0.6, 0.2, 1025.0
    link = uw.cylinder_link("x", radius=r, length=L, start=s0, rho=rho, surge_added_mass=False)
    s = np.linspace(s0, s0 + L, 20001)
    ma = rho * math.pi * r * r
    num = np.zeros((6, 6))
    for x in (s[:-1] + s[1:]) / 2:
        h = np.zeros((2, 6))  # [v + r x, w - q x] from [u v w p q r]
        h[0, 1], h[0, 5] = 1.0, x
        h[1, 2], h[1, 4] = 1.0, -x
        num += ma * (s[1] - s[0]) * h.T @ h
    np.testing.assert_allclose(link.added_mass, num, atol=1e-6)
