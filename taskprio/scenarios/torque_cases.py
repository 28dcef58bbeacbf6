r"""Torque-level case studies: operational-space tracking, and the Nakamura replication.

1. :func:`panda_figure_eight`: the Franka Panda tracks an end-effector figure-eight (a Gerono
   lemniscate in the y-z plane, orientation held) with operational-space control and a
   null-space posture (:class:`taskprio.control.osc.OperationalSpaceController`), on the
   rigid-body plant (Pinocchio ABA, RK4) or the MuJoCo plant (the URDF loaded into MuJoCo).
2. :func:`nakamura_torque`: the acceleration-level replication of Nakamura et al. (1987) at
   torque level. A planar 3-R arm in a vertical plane (links 0.50/0.43/0.35 m, uniform rods of
   30/25/20 kg, gravity 9.81 m/s^2 along -y) starts at rest at q = (0.5977, 2.2644, -1.2913)
   (end effector at (0, 0.75) m pointing along +y). Level 1: the end-effector position along
   the path of :class:`NakamuraPath`, Kp = 50, Kd = 10; level 2: the end-effector orientation
   :math:`\pi/2`, Kp = 100, Kd = 20; computed torque through the model. Near (1.0, 0.75) the
   wrist would have to be 1.08 m from the base, beyond the 0.93 m links 1-2 reach: level 2
   becomes infeasible and :math:`J_2 N_1` loses rank (an algorithmic singularity). The torque
   laws compared (``law``):

   - ``"nakamura"``: :math:`\ddot q = J_1^+ a_1 + (J_2 N_1)^+(a_2 - J_2 J_1^+ a_1)`,
     :math:`N_1 = I - J_1^+ J_1` (Nakamura 1987 at acceleration level, exact
     pseudo-inverses), then :math:`\tau = M \ddot q + h`;
   - ``"singularity_robust"``: :math:`\ddot q = J_1^\# a_1 + N_1 J_2^\# a_2` (Chiaverini 1997
     at acceleration level, variable damping), then :math:`\tau = M\ddot q + h`;
   - ``"dynamically_consistent"``: :func:`taskprio.hierarchy.torque.resolve_torque`, exact
     (Khatib et al. 2004 / Sentis 2005, pseudo-inverse fallback only once the rank is lost);
   - ``"dynamically_consistent_damped"``: the same with Chiaverini's variable damping on
     level 2 (the inverse of :math:`\Lambda_{2|1}^{-1}` damped).

   :func:`nakamura_comparison` runs all four and returns their metrics side by side.

Each case returns ``(Trajectory, metrics)``; metrics are plain floats (SI units).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from taskprio.control.osc import OperationalSpaceController, constant_orientation_reference
from taskprio.errors import SimulationDiverged, TaskprioError
from taskprio.inverses import Pinv, VariableDamping
from taskprio.models import planar
from taskprio.robot import Robot
from taskprio.sim import Trajectory, simulate
from taskprio.sim.base import CommandKind, ControlOutput
from taskprio.sim.plants import RigidBodyPlant
from taskprio.stack import Stack
from taskprio.tasks import OrientationTask, PositionTask
from taskprio.trajectories import FigureEight, cosine_blend

__all__ = [
    "LAWS",
    "NakamuraPath",
    "nakamura_comparison",
    "nakamura_torque",
    "panda_figure_eight",
]

Array = NDArray[np.float64]

# --------------------------------------------------------------------------- Panda
#: Panda start: the "ready" pose of Franka's examples, fingers half open [rad, m].
PANDA_Q0 = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785, 0.02, 0.02])
PANDA_FRAME = "panda_hand_tcp"
#: Figure-eight: half-width [m] and period [s]; the lemniscate lies in the y-z plane.
FIGURE_EIGHT_SIZE = 0.15
FIGURE_EIGHT_PERIOD = 4.0
#: OSC gains: pose [1/s^2] (critically damped) and posture.
PANDA_KP = 400.0
PANDA_POSTURE_KP = 25.0
#: Tracking statistics skip the first second: the figure-eight starts at its centre with
#: full speed while the robot starts at rest.
SETTLE_TIME = 1.0


def _tracking_metrics(traj: Trajectory, settle: float) -> dict[str, float]:
    err = np.linalg.norm(traj.extras["frame_position"] - traj.extras["frame_target"], axis=1)
    late = traj.t >= min(settle, traj.t[-1])
    return {
        "position_error_max": float(err.max()),
        "position_error_rms_settled": float(np.sqrt(np.mean(err[late] ** 2))),
        "position_error_max_settled": float(err[late].max()),
        "pose_error_max_settled": float(traj.level_error[late, 0].max()),
        "torque_peak": float(np.abs(traj.tau).max()),
        "saturated_ticks": float(np.count_nonzero(traj.extras["saturated"].any(axis=1))),
        "controller_us_median": float(np.median(traj.controller_us)),
    }


def panda_figure_eight(
    duration: float = 8.0,
    *,
    plant: str = "rigid_body",
    dt: float = 1e-3,
    robot: Robot | None = None,
) -> tuple[Trajectory, dict[str, float]]:
    r"""The Panda tracking an end-effector figure-eight with OSC and a null-space posture.

    The hand TCP follows :math:`c + a\sin\omega t\,e_1 + (a/2)\sin 2\omega t\,e_2` (a = 0.15 m,
    period 4 s, in the y-z plane through the start position c), orientation held at the
    start; level 2 holds the start posture. Torque limits: the URDF's effort limits
    (saturation reported in ``extras["saturated"]``).

    Args:
        duration: simulated time [s].
        plant: ``"rigid_body"`` (Pinocchio ABA, RK4) or ``"mujoco"``.
        dt: control period [s] (the torque is held over it).
        robot: a Panda already loaded (loaded from example-robot-data if None).

    Returns:
        The trajectory (extras ``frame_position``, ``frame_target`` [m], ``tau_desired``,
        ``saturated``) and metrics: position error max over the run and max/RMS after
        :data:`SETTLE_TIME` [m], pose-level error [m, rad], peak torque [N m], saturated
        ticks, median controller time [us].
    """
    if plant not in ("rigid_body", "mujoco"):
        raise TaskprioError(f"plant {plant!r} unknown; plants are: rigid_body, mujoco")
    panda = robot if robot is not None else Robot.from_example_robot_data("panda")
    panda.update(PANDA_Q0)
    centre = panda.frame_position(PANDA_FRAME)
    rotation = panda.frame_rotation(PANDA_FRAME)
    path = FigureEight(centre, FIGURE_EIGHT_SIZE, FIGURE_EIGHT_PERIOD, normal=(1.0, 0.0, 0.0))
    controller = OperationalSpaceController(
        panda,
        PANDA_FRAME,
        constant_orientation_reference(path, rotation),
        posture=PANDA_Q0,
        kp=PANDA_KP,
        posture_kp=PANDA_POSTURE_KP,
    )
    if plant == "mujoco":
        from taskprio.sim.mujoco_plant import MujocoPlant

        the_plant: Any = MujocoPlant(panda)
    else:
        the_plant = RigidBodyPlant(panda)
    traj = simulate(
        panda,
        controller,
        PANDA_Q0,
        np.zeros(panda.nv),
        dt=dt,
        duration=duration,
        plant=the_plant,
        meta={"scenario": "panda_figure_eight"},
    )
    return traj, _tracking_metrics(traj, SETTLE_TIME)


# --------------------------------------------------------------------------- Nakamura
NAKAMURA_LENGTHS = (0.50, 0.43, 0.35)
NAKAMURA_MASSES = (30.0, 25.0, 20.0)
NAKAMURA_Q0 = np.array([0.5977, 2.2644, -1.2913])
NAKAMURA_WAYPOINTS = np.array([[0.0, 0.75], [1.0, 0.75], [0.5, -0.15]])
NAKAMURA_DURATION = 20.0
#: The time constant [s] of the sigmoid switching between the two path segments (the switch
#: is at half the duration).
SWITCH_WIDTH = 0.1
#: Gains: level 1 (position) and level 2 (orientation).
KP1, KD1 = 50.0, 10.0
KP2, KD2 = 100.0, 20.0
#: Variable damping of the singularity-robust laws: region eps and lambda_max, in the units
#: of the singular values they act on (rad per rad for the orientation row of J_2 N_1;
#: sqrt of inverse inertia, 1/sqrt(kg m^2), for the Lambda_{2|1}^{-1} of resolve_torque).
SR_EPS, SR_LAMBDA = 0.1, 0.1
DC_EPS, DC_LAMBDA = 0.3, 0.3

LAWS = ("nakamura", "singularity_robust", "dynamically_consistent", "dynamically_consistent_damped")


class NakamuraPath:
    r"""The level-1 path: (0, 0.75) -> (1.0, 0.75) -> (0.5, -0.15) m in 20 s.

    Two cosine-law segments, :math:`P_1(t) = A + (B - A)\,s(t/10)` on [0, 10] s and
    :math:`P_2(t) = B + (C - B)\,s((t-10)/10)` on [10, 20] s (each held outside its interval,
    :math:`s(u) = (1 - \cos \pi u)/2`), joined by a sigmoid switch
    :math:`w(t) = 1/(1 + e^{-(t - 10)/\tau})`, :math:`\tau` = :data:`SWITCH_WIDTH`:

    .. math:: p(t) = (1 - w) P_1 + w P_2,

    differentiated exactly (:math:`\dot p`, :math:`\ddot p` include the :math:`\dot w`,
    :math:`\ddot w` terms). Returns 3-vectors (z = 0) for a world-axes position task.
    """

    def __init__(self, duration: float = NAKAMURA_DURATION) -> None:
        self.half = duration / 2.0
        self.points = np.hstack([NAKAMURA_WAYPOINTS, np.zeros((3, 1))])

    def __call__(self, t: float) -> tuple[Array, Array, Array]:
        """Return (position [m], velocity [m/s], acceleration [m/s^2]) at t [s], world axes."""
        A, B, C = self.points
        s1, ds1, dds1 = cosine_blend(t, self.half)
        s2, ds2, dds2 = cosine_blend(t - self.half, self.half)
        p1, v1, a1 = A + (B - A) * s1, (B - A) * ds1, (B - A) * dds1
        p2, v2, a2 = B + (C - B) * s2, (C - B) * ds2, (C - B) * dds2
        x = (t - self.half) / SWITCH_WIDTH
        w = 0.5 * (1.0 + math.tanh(0.5 * x))  # the logistic sigmoid, overflow-free
        dw = w * (1.0 - w) / SWITCH_WIDTH
        ddw = dw * (1.0 - 2.0 * w) / SWITCH_WIDTH
        d = p2 - p1
        p = p1 + w * d
        v = v1 + w * (v2 - v1) + dw * d
        a = a1 + w * (a2 - a1) + 2.0 * dw * (v2 - v1) + ddw * d
        return p, v, a


class _NakamuraController:
    """Level 1 EE position (x, y), level 2 EE orientation (z), resolved by one of LAWS."""

    command_kind: CommandKind = "torque"

    def __init__(self, robot: Robot, law: str, path: NakamuraPath) -> None:
        self.robot = robot
        self.law = law
        self.position = PositionTask(
            "ee_position", "ee", path(0.0)[0], mask=(1, 1, 0), kp=KP1, kd=KD1
        )
        self.position.follow(path)
        target = pin.utils.rotate("z", math.pi / 2)
        self.orientation = OrientationTask(
            "ee_orientation", "ee", target, mask=(0, 0, 1), kp=KP2, kd=KD2
        )
        if law == "nakamura":
            stack = Stack([self.position, self.orientation])
        elif law == "singularity_robust":
            sr = VariableDamping(eps=SR_EPS, lambda_max=SR_LAMBDA)
            stack = Stack([self.position, self.orientation], method="chiaverini", inverse=[sr, sr])
        elif law == "dynamically_consistent":
            stack = Stack([self.position, self.orientation])
        else:
            dc = VariableDamping(eps=DC_EPS, lambda_max=DC_LAMBDA)
            stack = Stack([self.position, self.orientation], inverse=[Pinv(), dc])
        self.stack = stack
        self.level_names = stack.level_names

    def __call__(self, t: float, q: Array, v: Array) -> ControlOutput:
        robot = self.robot
        robot.update(q, v)
        self.stack.update_references(t)
        if self.law in ("nakamura", "singularity_robust"):
            res = self.stack.acceleration(robot)
            tau = robot.mass_matrix @ res.qddot + robot.nonlinear_effects
            errors = res.error_norms
            diags = res.levels
        else:
            tres = self.stack.torque(robot)
            tau, errors, diags = tres.tau, tres.error_norms, tres.levels
        return ControlOutput(
            command=tau,
            level_error=errors,
            sigma_min=np.array([d.sigma_min for d in diags]),
            damping=np.array([d.damping for d in diags]),
            extras={
                "path_actual": robot.frame_position("ee")[:2],
                "path_desired": self.position.target[:2].copy(),
            },
        )


def _nakamura_metrics(traj: Trajectory, diverged: str) -> dict[str, float]:
    tau, v, t = traj.tau, traj.v, traj.t
    dt = traj.dt if len(t) > 1 else 0.0
    power = np.abs(tau * v).sum(axis=1)
    # Level 1 error near the singular region (8-12 s), where the laws differ.
    near = (t >= 8.0) & (t <= 12.0)
    e1 = traj.level_error[:, 0]
    return {
        "torque_peak": float(np.abs(tau).max()) if len(t) else math.nan,
        "top_error_max": float(e1.max()) if len(t) else math.nan,
        "top_error_rms": float(np.sqrt(np.mean(e1**2))) if len(t) else math.nan,
        "top_error_max_near_singularity": float(e1[near].max()) if near.any() else math.nan,
        "second_error_max": float(traj.level_error[:, 1].max()) if len(t) else math.nan,
        "second_error_final": float(traj.level_error[-1, 1]) if len(t) else math.nan,
        "energy_abs_work": float(np.sum(power[:-1]) * dt),
        "effort_integral": float(np.sum((tau[:-1] ** 2).sum(axis=1)) * dt),
        "sigma2_min": float(np.nanmin(traj.sigma_min[:, 1])) if len(t) else math.nan,
        "completed": float(not traj.partial),
        "diverged_at": float(traj.t[-1]) if diverged else math.nan,
    }


def nakamura_torque(
    duration: float = NAKAMURA_DURATION,
    *,
    law: str = "nakamura",
    dt: float = 2e-3,
) -> tuple[Trajectory, dict[str, float]]:
    r"""The Nakamura (1987) planar case at torque level, with one of :data:`LAWS`.

    The path keeps its 20 s timing (segments switch at 10 s); ``duration`` only cuts the run
    short. The plant is the rigid-body plant (RK4) on the same model, so the torque law is
    exact computed torque.

    Args:
        duration: simulated time [s] (<= 20 s is the path; beyond it the target holds).
        law: the torque law (see the module docstring).
        dt: control period [s].

    Returns:
        The trajectory (extras ``path_actual``, ``path_desired`` (2,) [m]) and metrics: peak
        torque [N m], level-1 error max/RMS and max in 8-12 s [m], level-2 error max and final
        [rad], :math:`\int \sum_i |\tau_i \dot q_i| dt` [J], :math:`\int \|\tau\|^2 dt`
        [N^2 m^2 s], the smallest level-2 singular value, ``completed`` (1.0 or 0.0) and
        ``diverged_at`` [s] (NaN unless the run diverged).
    """
    if law not in LAWS:
        raise TaskprioError(f"law {law!r} unknown; laws are: {', '.join(LAWS)}")
    robot = planar(NAKAMURA_LENGTHS, NAKAMURA_MASSES, name="planar3")
    controller = _NakamuraController(robot, law, NakamuraPath())
    diverged = ""
    try:
        traj = simulate(
            robot,
            controller,
            NAKAMURA_Q0,
            np.zeros(3),
            dt=dt,
            duration=duration,
            plant=RigidBodyPlant(robot),
            meta={"scenario": "nakamura_torque", "law": law},
        )
    except SimulationDiverged as e:
        diverged = e.reason
        traj = e.trajectory  # type: ignore[assignment]
    return traj, _nakamura_metrics(traj, diverged)


def nakamura_comparison(
    duration: float = NAKAMURA_DURATION, *, dt: float = 2e-3
) -> tuple[Trajectory, dict[str, Any]]:
    """Run :func:`nakamura_torque` with every law.

    Returns:
        The trajectory of the ``"nakamura"`` law and ``{law: metrics}`` for all laws.
    """
    metrics: dict[str, Any] = {}
    first: Trajectory | None = None
    for law in LAWS:
        traj, m = nakamura_torque(duration, law=law, dt=dt)
        metrics[law] = m
        if first is None:
            first = traj
    if first is None:  # pragma: no cover - LAWS is not empty
        raise TaskprioError("no torque law to compare")
    return first, metrics
