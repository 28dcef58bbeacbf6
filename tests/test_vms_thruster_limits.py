"""The vehicle-manipulator case with the thruster limits as a level of the hierarchy.

The thrust rows against an independent thruster map (the BlueROV2's published thruster
configuration matrix, and finite differences of the forward dynamics in the thrusts), the
bounds at every tick of a closed-loop reach and their violation without the level, the
scenario file and its located errors.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
import proxsuite
import pytest

from taskprio.errors import TaskprioError
from taskprio.report.figures import figures_for, thrusts
from taskprio.robot import Robot
from taskprio.scenarios.loader import RunOptions, builtin_scenarios, file_scenario
from taskprio.scenarios.schema import ScenarioError
from taskprio.scenarios.vms_cases import reach_setup, thrust_excess, vms_thruster_limits
from taskprio.tasks import PositionTask
from taskprio.underwater.allocation import ThrustAllocator
from taskprio.underwater.model import UnderwaterModel
from taskprio.underwater.thrust_limits import ThrustLimitedController, ThrustLimits
from taskprio.underwater.vehicles import BLUEROV2_THRUSTER_MATRIX, bluerov2_manipulator

FILE = Path(__file__).parents[1] / "taskprio" / "scenarios" / "vms-thruster-limits.toml"
#: The bound holds to this [N] at every tick (limits of 40-50 N).
BOUND_TOL = 1e-9


def _closed_form_b0(columns: list[int]) -> np.ndarray:
    """B_0 from the published matrix: [e_j; r_j x e_j] per unit thrust (e_j normalised)."""
    t = BLUEROV2_THRUSTER_MATRIX[:, columns]
    return t / np.linalg.norm(t[:3], axis=0)


def _fd_b(model: UnderwaterModel, q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """B(q) by central differences of the forward dynamics in each thrust, times M."""
    p, h = model.n_thrusters, 1e-3
    mass = model.terms_reference(q, v).mass_matrix
    tau = np.zeros(model.nv)
    cols = []
    for j in range(p):
        du = np.zeros(p)
        du[j] = h
        ap = model.forward_dynamics(q, v, tau, thrust=du)
        am = model.forward_dynamics(q, v, tau, thrust=-du)
        cols.append(mass @ (ap - am) / (2 * h))
    return np.column_stack(cols)


def _state(model: UnderwaterModel, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    q = np.asarray(pin.randomConfiguration(model.robot.model), dtype=float)
    q[:3] = rng.normal(size=3)
    return q, rng.normal(size=model.nv)


def _min_norm(b0: np.ndarray, weights: np.ndarray, tau0: np.ndarray) -> np.ndarray:
    """The least W-norm u with the least ||B_0 u - tau_0||, by lstsq on B_0 W^{-1/2}."""
    s = 1.0 / np.sqrt(weights)
    z = np.linalg.lstsq(b0 * s, tau0, rcond=1e-10)[0]
    return np.asarray(s * z)


def _four_horizontal() -> UnderwaterModel:
    """The BlueROV2 manipulator with its four horizontal thrusters only: B_0 of rank 3."""
    full = bluerov2_manipulator()
    return UnderwaterModel(
        full.robot, full.links, full.thrusters[:4], current=full.current, name="four"
    )


@pytest.mark.parametrize(
    ("vehicle", "weights"),
    [
        ("heavy", None),  # B_0 of rank 6, equal weights
        ("heavy", np.logspace(-4, 4, 8)),  # ill-conditioned W (condition 1e8)
        ("four", np.array([1.0, 2.0, 3.0, 4.0])),  # singular: B_0 of rank 3, 3 wrench rows lost
    ],
)
def test_thrust_rows_are_the_allocation_of_the_thruster_map(
    vehicle: str, weights: np.ndarray | None
) -> None:
    model = bluerov2_manipulator() if vehicle == "heavy" else _four_horizontal()
    columns = list(range(model.n_thrusters))
    w = np.ones(len(columns)) if weights is None else weights
    limits = ThrustLimits(model, lower=-30.0, upper=35.0, weights=weights)
    robot = Robot(model.robot.model)
    rng = np.random.default_rng(3)
    for _ in range(4):
        q, v = _state(model, rng)
        # the thruster map, independently: the published matrix and the dynamics' own path
        b0 = _closed_form_b0(columns)
        assert np.allclose(_fd_b(model, q, v)[:6], b0, atol=1e-8)
        assert np.allclose(_fd_b(model, q, v)[6:], 0.0, atol=1e-8)  # thrusters on the hull
        terms = model.terms_reference(q, v, 0.0)
        robot.update(q, v)
        limits.update(robot, terms.mass_matrix, terms.bias)
        A, lo, hi = limits.bounds(robot, dt=0.01)
        rank = np.linalg.matrix_rank(b0)
        assert A.shape == (len(columns) + 6 - rank, model.nv)
        # the rows' defining property on random accelerations: A x + c is the least-norm
        # allocation of the base wrench tau_0 = S (M x + b)
        for _ in range(3):
            x = rng.normal(size=model.nv) * 10.0
            tau0 = (terms.mass_matrix @ x + terms.bias)[:6]
            u = _min_norm(b0, w, tau0)
            p = len(columns)
            scale = max(1.0, float(np.abs(u).max()))
            assert np.allclose(A[:p] @ x - lo[:p], u + 30.0, atol=1e-9 * scale)
            assert np.allclose(A[:p] @ x - hi[:p], u - 35.0, atol=1e-9 * scale)
            # the equality rows vanish exactly when the wrench is produced by the thrusts
            lost = A[p:] @ x - lo[p:]
            assert np.array_equal(lo[p:], hi[p:])
            miss = b0 @ u - tau0
            assert np.isclose(np.linalg.norm(lost), np.linalg.norm(miss), atol=1e-9 * scale)
        assert np.allclose(limits.thrusts(q, terms.mass_matrix @ x + terms.bias), u, atol=1e-9)


def test_the_bounds_hold_at_every_tick_and_the_run_without_them_exceeds_them() -> None:
    traj, m = vms_thruster_limits(duration=0.6, compare=True)
    lo, hi = np.asarray(traj.meta["thrust_min"]), np.asarray(traj.meta["thrust_max"])
    planned = traj.extras["commanded_thrust"]
    assert planned.shape == (len(traj), 8)
    assert np.all(planned >= lo - BOUND_TOL) and np.all(planned <= hi + BOUND_TOL)
    # the level binds: some thruster sits at its limit
    at_limit = np.abs(planned - hi) < 1e-6
    assert at_limit.any() or (np.abs(planned - lo) < 1e-6).any()
    # the thrusts the hierarchy planned are the thrusts the plant applied (no saturation)
    assert m["saturation_time_s"] == 0.0
    assert np.allclose(traj.extras["thrust"], planned, atol=BOUND_TOL)
    # the same reach without the level asks for far more than the thrusters have
    free = traj.extras["free_commanded_thrust"]
    assert thrust_excess(free, lo, hi).max() > 10.0
    assert m["free_thrust_excess_max"] > 10.0 and m["free_saturation_time_s"] > 0.0
    assert m["thrust_excess_max"] <= BOUND_TOL
    # the tasks below the thrusts are kept where they can be: roll/pitch and the reach, while
    # the lowest level (heading and posture) gives way when a thruster is at its limit
    names = traj.level_names
    assert names == ["thrust_limits", "roll_pitch", "ee", "heading+arm_posture"]
    residual = traj.extras["level_residual"]
    binding = at_limit.any(axis=1) | (np.abs(planned - lo) < 1e-6).any(axis=1)
    assert residual[:, 1:3].max() < 1e-7
    assert residual[binding, 3].min() > 1e-2
    assert m["roll_pitch_max_rad"] < m["free_roll_pitch_max_rad"]


def _cascade(
    levels: list[tuple[np.ndarray, np.ndarray]], A: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> list[float]:
    """Optimal residual norm of each equality level under lo <= A x <= hi, by proxsuite.

    Level k: min ||J_k x - a_k||^2 over the box with J_i x fixed at the optimum of each
    level i above (the minimisers of a least-squares level share J_i x).
    """
    n = A.shape[1]
    C, d = np.zeros((0, n)), np.zeros(0)
    out = []
    for J, a in levels:
        qp = proxsuite.proxqp.dense.QP(n, C.shape[0], A.shape[0])
        qp.settings.eps_abs = 1e-11
        qp.init(J.T @ J, -J.T @ a, C if C.size else None, d if d.size else None, A, lo, hi)
        qp.solve()
        assert qp.results.info.status == proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
        x = qp.results.x
        out.append(float(np.linalg.norm(J @ x - a)))
        C, d = np.vstack([C, J]), np.concatenate([d, J @ x])
    return out


def test_the_levels_below_the_thrusts_get_the_optimum_of_an_independent_cascade() -> None:
    setup = reach_setup()
    ctrl = setup.controller
    rng = np.random.default_rng(5)
    for k in range(4):
        v = np.zeros(setup.model.nv) if k == 0 else rng.normal(size=setup.model.nv) * 0.3
        out = ctrl(0.0, setup.q0, v)
        robot = ctrl.robot
        terms = setup.model.terms(robot.q, robot.v, 0.0)
        problem = ctrl.stack.build(robot, acceleration=True, weight=terms.mass_matrix)
        A, lo, hi = ctrl.thrust_limits.bounds(robot, dt=ctrl.dt)
        offs = np.r_[0, np.cumsum(problem.sizes)]
        levels = [
            (problem.J[offs[i] : offs[i + 1]], problem.b[offs[i] : offs[i + 1]])
            for i in range(1, 4)
        ]
        expected = _cascade(levels, A, lo, hi)
        got = out.extras["level_residual"]
        assert got[0] == 0.0  # the thrust level is feasible
        assert np.allclose(got[1:], expected, rtol=1e-6, atol=1e-8), (got, expected)
        planned = out.extras["commanded_thrust"]
        limits = ctrl.thrust_limits
        assert np.all(planned >= limits.lower - BOUND_TOL)
        assert np.all(planned <= limits.upper + BOUND_TOL)
        if k == 0:  # the start binds: the lowest level gives way, the others are kept
            assert expected[-1] > 1.0 and max(expected[:2]) < 1e-8


def test_the_figure_shows_the_thrusts_against_their_limits_and_the_run_without() -> None:
    traj, _ = vms_thruster_limits(duration=0.1, compare=True)
    fig = thrusts(traj)
    assert fig is not None and len(fig.axes) == 2
    assert "fig_thrusts.png" in figures_for(traj)
    lines = [ln for ln in fig.axes[0].get_lines() if ln.get_linestyle() == "--"]
    assert sorted(float(ln.get_ydata()[0]) for ln in lines) == [-40.0, 50.0]
    del traj.extras["free_commanded_thrust"]
    fig = thrusts(traj)
    assert fig is not None and len(fig.axes) == 1
    # limits of their own per thruster: a dashed pair each; one number: every thruster
    traj.meta["thrust_min"] = [-40.0 - j for j in range(8)]
    fig = thrusts(traj)
    assert fig is not None
    assert len([ln for ln in fig.axes[0].get_lines() if ln.get_linestyle() == "--"]) == 16
    traj.meta["thrust_min"] = -30.0
    fig = thrusts(traj)
    assert fig is not None
    assert min(float(ln.get_ydata()[0]) for ln in fig.axes[0].get_lines()[8:]) == -30.0
    traj.meta["thrust_min"] = [-40.0, -40.0]
    with pytest.raises(TaskprioError, match="2 entries for 8 thrusters"):
        thrusts(traj)
    del traj.extras["commanded_thrust"]
    assert thrusts(traj) is None


def test_the_scenario_file_is_listed_and_runs_the_case(tmp_path: Path) -> None:
    entry = builtin_scenarios()["vms-thruster-limits"]
    assert (entry.study, entry.kind, entry.level) == ("vms_thruster_limits", "underwater", "torque")
    text = FILE.read_text(encoding="utf-8").replace("unbounded = true", "unbounded = false")
    text = text.replace("min = -40.0", "min = -35.0")
    path = tmp_path / "t.toml"
    path.write_text(text, encoding="utf-8")
    got = file_scenario(path).run(RunOptions(duration=0.15))
    traj, metrics = vms_thruster_limits(duration=0.15, thrust_min=-35.0, compare=False)
    assert got.trajectory.meta["thrust_min"] == [-35.0] * 8
    assert np.array_equal(got.trajectory.q, traj.q)
    assert np.array_equal(
        got.trajectory.extras["commanded_thrust"], traj.extras["commanded_thrust"]
    )
    assert got.extra["thrust_excess_max"] == metrics["thrust_excess_max"]
    assert "free_commanded_thrust" not in got.trajectory.extras


@pytest.mark.parametrize(
    ("edit", "field", "needle"),
    [
        (("min = -40.0", "min = 60.0"), "thrust.min", "<= thrust.max"),
        (("max = 50.0", "max = nan"), "thrust.max", "finite"),
        (("min = -40.0", "min = nan"), "thrust.min", "finite"),
        (("max = 50.0", 'max = "fifty"'), "thrust.max", "finite"),
        (("max = 50.0", "max = 50.0\nspin = 1"), "thrust.spin", "fields of [thrust]"),
        (("offset = [1.5, 0.8, 0.5]", "offset = [1.5, 0.8]"), "reach.offset", "3 numbers"),
    ],
)
def test_broken_files_are_located(
    tmp_path: Path, edit: tuple[str, str], field: str, needle: str
) -> None:
    good = FILE.read_text(encoding="utf-8")
    text = good.replace(*edit, 1)
    assert text != good
    path = tmp_path / "bad.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ScenarioError) as info:
        file_scenario(path)
    assert info.value.field == field, info.value
    assert needle in info.value.problem
    key = field.split(".")[1]
    line = next(i for i, ln in enumerate(text.splitlines(), 1) if ln.startswith(f"{key} ="))
    assert info.value.line == line


def test_bad_thrust_limits_and_controllers_are_refused() -> None:
    model = bluerov2_manipulator()
    with pytest.raises(TaskprioError, match=r"lower\[2\] is NaN"):
        ThrustLimits(model, lower=[-40.0, -40.0, np.nan, -40.0, -40.0, -40.0, -40.0, -40.0])
    with pytest.raises(TaskprioError, match=r"thruster 0 has lower = 10\.0 above upper = 5\.0"):
        ThrustLimits(model, lower=10.0, upper=5.0)
    with pytest.raises(TaskprioError, match="8 numbers"):
        ThrustLimits(model, upper=[1.0, 2.0])
    with pytest.raises(TaskprioError, match="weights must be finite and > 0"):
        ThrustLimits(model, weights=np.r_[np.ones(7), 0.0])
    limits = ThrustLimits(model)
    robot = Robot(model.robot.model)
    robot.update(robot.neutral(), np.zeros(model.nv))
    with pytest.raises(TaskprioError, match="call update"):
        limits.bounds(robot, dt=0.01)
    with pytest.raises(TaskprioError, match="floating base with thrusters"):
        ThrustLimits(UnderwaterModel(model.robot, model.links, (), name="no thrusters"))
    task = PositionTask("ee", "ee", np.zeros(3))
    with pytest.raises(TaskprioError, match="allocator's weights differ"):
        ThrustLimitedController(
            model,
            [[task]],
            thrust_limits=limits,
            dt=0.01,
            allocator=ThrustAllocator(limits.lower, limits.upper, weights=np.full(8, 2.0)),
        )
    with pytest.raises(TaskprioError, match="ThrustLimits on the controller's model"):
        ThrustLimitedController(bluerov2_manipulator(), [[task]], thrust_limits=limits, dt=0.01)
    with pytest.raises(TaskprioError, match=r"bound_level must be in 0\.\.1, got 2"):
        ThrustLimitedController(model, [[task]], thrust_limits=limits, dt=0.01, bound_level=2)
    with pytest.raises(TaskprioError, match="non-empty list of non-empty task lists"):
        ThrustLimitedController(model, [[]], thrust_limits=limits, dt=0.01)
    with pytest.raises(TaskprioError, match="dt"):
        ThrustLimitedController(model, [[task]], thrust_limits=limits, dt=0.0)
    with pytest.raises(TaskprioError, match="thrust_min <= thrust_max"):
        vms_thruster_limits(duration=0.01, thrust_min=1.0, thrust_max=0.0)
