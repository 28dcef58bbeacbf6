"""Model mismatch: perturbed true parameters and MuJoCo's fluid model as the true plant."""

from __future__ import annotations

import numpy as np
import pytest

from taskprio import TaskprioError
from taskprio import underwater as uw
from taskprio.underwater import scenarios
from taskprio.underwater.mismatch import DEFAULT_MODEL_ERROR, ModelError, perturbed


def test_perturbed_scales_the_hydrodynamic_parameters_and_moves_the_hull_buoyancy():
    model = uw.bluerov2_manipulator()
    err = ModelError(added_mass=0.2, damping=-0.2, buoyancy=0.1, center_of_buoyancy=(0, 0, -0.05))
    true = perturbed(model, err)
    assert true.robot is model.robot and true.thrusters == model.thrusters
    for i, (a, b) in enumerate(zip(model.links, true.links)):
        np.testing.assert_allclose(b.added_mass, 1.2 * a.added_mass)
        np.testing.assert_allclose(b.linear_damping, 0.8 * a.linear_damping)
        np.testing.assert_allclose(b.quadratic_damping, 0.8 * a.quadratic_damping)
        assert b.buoyancy == pytest.approx(1.1 * a.buoyancy)
        shift = np.array([0.0, 0.0, -0.05]) if i == 0 else np.zeros(3)
        np.testing.assert_allclose(b.center_of_buoyancy, a.center_of_buoyancy + shift)
        if a.strips is not None:
            assert b.strips is not None
            assert b.strips.normal_coefficient == pytest.approx(0.8 * a.strips.normal_coefficient)
    # at a random state the perturbed damping is 0.8 times the nominal one
    rng = np.random.default_rng(0)
    q, v = model.robot.random_configuration(rng), rng.normal(size=model.nv)
    np.testing.assert_allclose(true.terms(q, v).damping, 0.8 * model.terms(q, v).damping)
    assert perturbed(model, None) is model


@pytest.mark.parametrize("bad", [dict(added_mass=-1.0), dict(damping=np.nan)])
def test_model_error_rejects_fractions_that_would_flip_a_sign(bad):
    with pytest.raises(TaskprioError, match="finite fraction > -1"):
        ModelError(**bad)


def test_vms_under_current_exact_beats_perturbed_beats_no_hydrodynamics():
    """The model matters: with the exact model the end effector is held (sub-millimetre);
    with +20 % added mass, -20 % damping and the hull's CB 5 cm higher the error grows but
    stays centimetric; with the hydrodynamics removed it is larger again."""
    _, exact = scenarios.vms_inspection(duration=5.0)
    _, pert = scenarios.vms_inspection(duration=5.0, model_error=DEFAULT_MODEL_ERROR)
    _, dry = scenarios.vms_inspection(duration=5.0, controller_hydrodynamics=False)
    assert exact["ee_position_error_m"] < 2e-3
    assert exact["roll_pitch_max_rad"] < 1e-2
    assert 5.0 * exact["ee_position_error_m"] < pert["ee_position_error_m"] < 0.1
    assert dry["ee_position_error_m"] > 3.0 * pert["ee_position_error_m"]
    assert pert["completed"] == 1.0


def test_vms_and_dive_run_on_mujocos_fluid_plant():
    traj, vms = scenarios.vms_inspection(duration=3.0, plant="mujoco")
    assert traj.meta["plant"] == "mujoco" and vms["completed"] == 1.0
    # MuJoCo's ellipsoid drag and Munk moment are not the controller's Fossen table:
    # the end effector moves off target, but stays within the arm's reach
    assert 1e-3 < vms["ee_position_error_m"] < 0.3
    _, dive = scenarios.vehicle_dive(duration=6.0, plant="mujoco")
    _, dive_exact = scenarios.vehicle_dive(duration=6.0)
    assert dive["completed"] == 1.0 and dive["roll_pitch_max_rad"] < 0.05
    # more drag in MuJoCo's model: the dive is slower than the controller expects
    assert dive["depth_error_m"] > dive_exact["depth_error_m"]


def test_case_options_are_validated():
    with pytest.raises(TaskprioError, match="plants are: underwater, mujoco"):
        scenarios.vehicle_dive(duration=0.1, plant="rigid")
    with pytest.raises(TaskprioError, match="model_error applies to plant='underwater' only"):
        scenarios.vehicle_dive(duration=0.1, plant="mujoco", model_error=DEFAULT_MODEL_ERROR)
