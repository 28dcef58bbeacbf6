"""The underwater plant against MuJoCo's fluid model on steady states, and plant basics."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from taskprio import TaskprioError
from taskprio import underwater as uw
from taskprio.underwater.mujoco_plant import MujocoFluidPlant, ellipsoid_axis_drag, mjcf_from_model
from taskprio.underwater.plant import UnderwaterPlant

RHO = 1025.0
SEMI = (0.3, 0.1, 0.1)


def _twin(mass_ratio: float) -> uw.UnderwaterModel:
    """A spheroid whose taskprio drag is MuJoCo's along the principal axes."""
    hull = uw.spheroid_hull("base", length=2 * SEMI[0], diameter=2 * SEMI[1], rho=RHO)
    dq = np.diag([ellipsoid_axis_drag(SEMI, k, rho=RHO) for k in range(3)] + [0.0] * 3)
    displaced = hull.buoyancy / 9.81
    m = mass_ratio * displaced
    inertia = np.diag([0.4 * m * 0.01, 0.2 * m * 0.1, 0.2 * m * 0.1])
    return uw.fossen_vehicle(
        M_RB=pin.Inertia(m, np.zeros(3), inertia).matrix(),
        M_A=hull.added_mass,
        D_linear=np.zeros((6, 6)),
        D_quadratic=dq,
        weight=m * 9.81,
        buoyancy=hull.buoyancy,
        r_g=np.zeros(3),
        r_b=np.zeros(3),
        shape=hull.shape,
        name="spheroid",
    )


def _run(plant, model, command, seconds, dt=0.02):
    plant.reset(model.robot.neutral(), np.zeros(model.nv))
    for _ in range(round(seconds / dt)):
        _, v = plant.step(command, dt)
    return v


@pytest.mark.parametrize("mass_ratio", [1.2, 0.8])
def test_terminal_sinking_speed_agrees_with_mujoco_fluid_model(mass_ratio):
    model = _twin(mass_ratio)
    hull = model.link("hull")
    force = model.robot.total_mass * 9.81 - hull.buoyancy  # > 0 sinks (z down)
    w_t = math.copysign(math.sqrt(abs(force) / hull.quadratic_damping[2, 2]), force)
    ours = _run(UnderwaterPlant(model, max_step=0.02), model, np.zeros(6), 10.0)
    theirs = _run(MujocoFluidPlant(model, rho=RHO, timestep=0.005), model, np.zeros(6), 10.0)
    assert ours[2] == pytest.approx(w_t, rel=1e-4)
    assert theirs[2] == pytest.approx(w_t, rel=2e-3)
    assert theirs[2] == pytest.approx(ours[2], rel=2e-3)


def test_steady_sway_under_constant_force_agrees_with_mujoco():
    """Broadside motion (sway) is the stable attitude of a spheroid under the Munk moment;
    along its axis it turns broadside in MuJoCo within seconds (found by this test)."""
    model = _twin(1.0)
    d = model.link("hull").quadratic_damping[1, 1]
    cmd = np.array([0.0, 20.0, 0, 0, 0, 0])
    ours = _run(UnderwaterPlant(model, max_step=0.02), model, cmd, 10.0)
    theirs = _run(MujocoFluidPlant(model, rho=RHO, timestep=0.005), model, cmd, 10.0)
    v_t = math.sqrt(20.0 / d)
    assert ours[1] == pytest.approx(v_t, rel=1e-4)
    assert theirs[1] == pytest.approx(v_t, rel=2e-3)


def test_mjcf_of_the_articulated_robots_compiles_and_matches_the_kinematics():
    import mujoco

    for builder in (uw.bluerov2_manipulator, uw.eelume_snake):
        model = builder()
        plant = MujocoFluidPlant(model)
        rng = np.random.default_rng(0)
        q = model.robot.random_configuration(rng)
        v = rng.normal(size=model.nv)
        plant.reset(q, v)
        q2, v2 = plant.state()
        np.testing.assert_allclose(q2, q, atol=1e-12)
        np.testing.assert_allclose(v2, v, atol=1e-12)
        assert plant.mj_model.nv == model.nv
        assert plant.mj_model.ngeom == sum(lk.shape is not None for lk in model.links)
        # the tip frame of the last body matches Pinocchio's placement
        model.robot.update(q)
        name = model.robot.model.names[model.robot.model.njoints - 1]
        bid = mujoco.mj_name2id(plant.mj_model, mujoco.mjtObj.mjOBJ_BODY, name)
        jid = model.robot.model.njoints - 1
        np.testing.assert_allclose(
            plant.mj_data.xpos[bid], model.robot.data.oMi[jid].translation, atol=1e-9
        )
        assert "fluidshape" in mjcf_from_model(model)


def test_mujoco_plant_applies_thrusters_like_the_model():
    """Zero fluid speed: the first step's acceleration is M_RB^-1 (B u - g) in both."""
    model = uw.bluerov2_heavy()
    plant = MujocoFluidPlant(model, actuation="thrusters")
    ours = UnderwaterPlant(model.without_hydrodynamics(), actuation="thrusters")
    wrench = np.array([10.0, -5.0, 8.0, 0.5, -0.3, 1.0])
    plant.reset(model.robot.neutral(), np.zeros(6))
    ours.reset(model.robot.neutral(), np.zeros(6))
    _, v_mj = plant.step(wrench, 0.002)
    # our dry twin has no buoyancy: add it as a generalized force
    buoy = model.restoring(model.robot.neutral()) - model.without_hydrodynamics().restoring(
        model.robot.neutral()
    )
    ours_plant = UnderwaterPlant(model.without_hydrodynamics())
    ours_plant.reset(model.robot.neutral(), np.zeros(6))
    _, v_ours = ours_plant.step(
        plant.model.thruster_matrix(model.robot.neutral()) @ plant.last_thrust - buoy, 0.002
    )
    np.testing.assert_allclose(v_mj, v_ours, atol=1e-3 * np.abs(v_ours).max())


def test_plant_validates_its_inputs():
    model = uw.bluerov2_heavy()
    with pytest.raises(TaskprioError, match="actuations are"):
        UnderwaterPlant(model, actuation="magic")  # type: ignore[arg-type]
    plant = UnderwaterPlant(model)
    with pytest.raises(TaskprioError):
        plant.step(np.zeros(5), 0.01)
    with pytest.raises(TaskprioError):
        UnderwaterPlant(uw.remus100().without_hydrodynamics(), actuation="thrusters").step(
            np.zeros(6), -1.0
        )
