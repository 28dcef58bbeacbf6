r"""Case study: a vehicle-manipulator reach with the thruster limits as a level of the hierarchy.

:func:`vms_thruster_limits`: the BlueROV2 vehicle-manipulator
(:func:`~taskprio.underwater.vehicles.bluerov2_manipulator`, the per-link model of
Schmidt-Didlauskies, Sorensen and Pettersen 2018 on Fossen's vehicle with the 4-DoF arm)
hovers at 5 m and reaches with its end effector for a point ``reach`` [m] (NED world) away
from the tip, beyond the arm's own reach, so the vehicle must move. The hierarchy at torque
level (highest first):

1. the thrust of every thruster within :math:`[u_{min}, u_{max}]` [N]
   (:class:`~taskprio.underwater.thrust_limits.ThrustLimits`: one linear inequality per
   thruster on :math:`\dot v`, through the allocation map and the thruster configuration
   matrix; derived in :mod:`taskprio.underwater.thrust_limits`);
2. roll and pitch level (2 rows);
3. the end-effector position (3 rows);
4. heading and the arm posture.

Solved by :func:`taskprio.hierarchy.resolve_hqp` with the weight M (with added mass). The
limits are those of the plant's thrusters (the true
:class:`~taskprio.underwater.plant.UnderwaterPlant` allocates with the same limits and
weights). With ``thrust_limits=False`` the same stack runs without level 1, on the
recursion: the thrusts it asks for leave the limits, the plant's allocator saturates and
the wrench it applies is not the one the tasks were resolved for. ``compare=True`` runs
both and keeps the run without the level beside (``extras["free_commanded_thrust"]``).

Metrics (SI): ``thrust_excess_max`` [N], the largest distance of a planned thrust
:math:`u = P S \tau` (before the allocator) outside its limits over the ticks and
thrusters (0 inside), ``thrust_ratio_max`` [1], the largest :math:`u_j / u_{max,j}` or
:math:`u_j / u_{min,j}` (<= 1 inside), ``saturation_time_s`` (the plant's allocator
saturated), ``roll_pitch_max_rad`` (after the first tick), ``ee_error_final_m``,
``ee_error_min_m``, ``roll_pitch_residual_max``, ``ee_residual_max`` and
``heading_arm_posture_residual_max`` (the largest norm of each task level's residual
:math:`J_k \dot v - a_k` over the ticks [rad/s^2, m/s^2]: 0 where the level is kept),
``controller_us_median``; with ``compare`` the other run's under the prefix ``free_``
(without the level) or ``bounded_`` (with it).

Measured with the defaults (10 s): with the level the planned thrusts leave their limits by
5.2e-11 N at most, the allocator never saturates, a thruster is at a limit for the first
0.18 s, roll/pitch and the reach keep their targets at every tick (residual 0) while
heading and posture give way, roll and pitch stay within 7.2 mrad; without it the
thrusters are asked for up to 1.64 times their limits (29 N beyond), the allocator
saturates for 0.18 s and roll or pitch reaches 30.6 mrad. Both bring the tip within 2 um.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from taskprio.errors import TaskprioError
from taskprio.sim.trajectory import Trajectory
from taskprio.stack import BoundTask
from taskprio.tasks import PositionTask, PostureTask
from taskprio.tasks.base import Task
from taskprio.underwater.allocation import ThrustAllocator
from taskprio.underwater.current import Current
from taskprio.underwater.model import UnderwaterModel
from taskprio.underwater.plant import UnderwaterPlant
from taskprio.underwater.scenarios import (
    CONTROL_DT,
    PLANT_STEP,
    VEHICLE_PRIORITIES,
    VMS_ARM0,
    run,
)
from taskprio.underwater.tasks import AttitudeTask, HeadingTask, euler_zyx
from taskprio.underwater.thrust_limits import ThrustLimitedController, ThrustLimits
from taskprio.underwater.vehicles import BLUEROV2_THRUST_LIMITS, bluerov2_manipulator

__all__ = [
    "REACH",
    "REACH_GAINS",
    "START_DEPTH",
    "ReachSetup",
    "reach_setup",
    "thrust_excess",
    "thrust_ratio",
    "vms_thruster_limits",
]

Array = NDArray[np.float64]

#: The end-effector target from the tip's start [m], NED world: ahead, to starboard, down.
REACH = (1.5, 0.8, 0.5)
#: Gains [1/s^2] of the end effector, roll/pitch, heading and arm posture (critically
#: damped, k_d = 2 sqrt(k_p)): the reach's gain asks for more thrust at the start than the
#: thrusters have.
REACH_GAINS = (4.0, 9.0, 1.0, 1.0)
#: Depth of the vehicle at the start [m].
START_DEPTH = 5.0


def thrust_excess(thrust: Array, lower: Array, upper: Array) -> Array:
    """Distance [N] of each thrust outside its limits (0 inside), same shape as ``thrust``."""
    return np.asarray(np.maximum(np.maximum(thrust - upper, lower - thrust), 0.0), dtype=float)


def thrust_ratio(thrust: Array, lower: Array, upper: Array) -> Array:
    r"""Each thrust over the limit on its side, :math:`u/u_{max}` or :math:`u/u_{min}` [1].

    <= 1 inside the limits (limits of either sign of 0 excluded: a zero limit gives inf for
    a thrust beyond it, 0 for one at it).
    """
    side = np.where(thrust >= 0.0, upper, lower)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(side != 0.0, thrust / side, np.where(thrust == 0.0, 0.0, np.inf))
    return np.asarray(out, dtype=float)


@dataclass(frozen=True)
class ReachSetup:
    """The reach of :func:`vms_thruster_limits` before it runs.

    Attributes:
        model: the vehicle-manipulator (the controller's model and the true plant's).
        controller: the torque-level controller (with or without the thrust level).
        allocator: the allocator of the plant (the thrust limits, the allocation weights).
        q0: the start configuration (nq,), at rest.
        target: the end-effector target [m] (NED world).
    """

    model: UnderwaterModel
    controller: ThrustLimitedController
    allocator: ThrustAllocator
    q0: Array
    target: Array


def reach_setup(
    thrust_limits: bool = True,
    *,
    thrust_min: float = BLUEROV2_THRUST_LIMITS[0],
    thrust_max: float = BLUEROV2_THRUST_LIMITS[1],
    reach: Sequence[float] = REACH,
    current: Sequence[float] = (0.0, 0.0, 0.0),
) -> ReachSetup:
    """The vehicle, the controller (thrust level on top, or none) and the start of the reach.

    Args: as :func:`vms_thruster_limits`.
    """
    true = bluerov2_manipulator(current=Current(np.asarray(current, float)))
    robot = true.robot
    q0 = robot.neutral()
    q0[2] = START_DEPTH
    q0[7:] = VMS_ARM0
    robot.update(q0)
    target = robot.frame_position("ee") + np.asarray(reach, float)
    k_ee, k_att, k_hdg, k_post = REACH_GAINS
    levels: list[list[Task | BoundTask]] = [
        [AttitudeTask("roll_pitch", "base", kp=k_att)],
        [PositionTask("ee", "ee", target, kp=k_ee)],
        [
            HeadingTask("heading", "base", 0.0, kp=k_hdg),
            PostureTask("arm_posture", np.asarray(VMS_ARM0), kp=k_post),
        ],
    ]
    limits = ThrustLimits(true, lower=thrust_min, upper=thrust_max)
    allocator = ThrustAllocator(limits.lower, limits.upper, priorities=VEHICLE_PRIORITIES)
    controller = ThrustLimitedController(
        true,
        levels,
        thrust_limits=limits,
        dt=CONTROL_DT,
        bound_level=0 if thrust_limits else None,
        allocator=allocator,
    )
    return ReachSetup(true, controller, allocator, q0, target)


def _one_run(
    thrust_limits: bool,
    lower: float,
    upper: float,
    reach: Sequence[float],
    current: Sequence[float],
    duration: float,
) -> tuple[Trajectory, dict[str, float]]:
    """One reach with (or without) the thrust level; its trajectory and metrics."""
    setup = reach_setup(
        thrust_limits, thrust_min=lower, thrust_max=upper, reach=reach, current=current
    )
    true, target = setup.model, setup.target
    limits = setup.controller.thrust_limits
    plant = UnderwaterPlant(
        true, actuation="thrusters", allocator=setup.allocator, max_step=PLANT_STEP
    )
    traj = run(
        setup.controller,
        plant,
        setup.q0,
        np.zeros(true.nv),
        duration=duration,
        record={
            "path_actual": lambda r: r.frame_position("ee"),
            "path_desired": lambda r: target,
            "roll_pitch": lambda r: euler_zyx(r.frame_rotation("base"))[:2],
        },
        meta={
            "scenario": "vms_thruster_limits",
            "thrust_limits": thrust_limits,
            "thrust_min": limits.lower.tolist(),
            "thrust_max": limits.upper.tolist(),
            "ee_target": target.tolist(),
            "current": list(map(float, current)),
            "plant": "underwater",
        },
    )
    planned = traj.extras["commanded_thrust"]
    ee_err = np.linalg.norm(traj.extras["path_actual"] - target, axis=1)
    sat = traj.extras.get("saturated")
    metrics = {
        "thrust_excess_max": float(thrust_excess(planned, limits.lower, limits.upper).max()),
        "thrust_ratio_max": float(thrust_ratio(planned, limits.lower, limits.upper).max()),
        "saturation_time_s": float(np.sum(sat) * CONTROL_DT) if sat is not None else 0.0,
        "roll_pitch_max_rad": float(np.abs(traj.extras["roll_pitch"][1:]).max(initial=0.0)),
        "ee_error_final_m": float(ee_err[-1]),
        "ee_error_min_m": float(ee_err.min()),
        "controller_us_median": float(np.median(traj.controller_us)),
        "completed": float(not traj.partial),
    }
    residual = traj.extras["level_residual"]
    for k, name in enumerate(traj.level_names):
        if name != "thrust_limits":
            metrics[f"{name.replace('+', '_')}_residual_max"] = float(residual[:, k].max())
    return traj, metrics


def vms_thruster_limits(
    *,
    duration: float = 10.0,
    thrust_limits: bool = True,
    thrust_min: float = BLUEROV2_THRUST_LIMITS[0],
    thrust_max: float = BLUEROV2_THRUST_LIMITS[1],
    reach: Sequence[float] = REACH,
    current: Sequence[float] = (0.0, 0.0, 0.0),
    compare: bool = True,
) -> tuple[Trajectory, dict[str, Any]]:
    r"""The vehicle-manipulator reach with the thruster limits on top (module docstring).

    Args:
        duration: simulated time [s] (control at 100 Hz, RK4 plant at 5 ms).
        thrust_limits: the thrust level on top (False: the stack without it).
        thrust_min: :math:`u_{min}` of every thruster [N] (the plant's too).
        thrust_max: :math:`u_{max}` of every thruster [N] (the plant's too).
        reach: the end-effector target from the tip's start [m] (NED world).
        current: constant current [m/s] (NED world, known to the controller).
        compare: also run the other variant and keep its planned thrusts and metrics.

    Returns:
        The trajectory (its extras: ``commanded_thrust`` (T, p) planned, ``thrust`` applied,
        and with ``compare`` ``free_commanded_thrust`` or ``bounded_commanded_thrust``) and
        the metrics of the module docstring.

    Raises:
        TaskprioError: a NaN limit or ``thrust_min > thrust_max``.
    """
    lo, hi = float(thrust_min), float(thrust_max)
    if not (np.isfinite(lo) and np.isfinite(hi)) or lo > hi:
        raise TaskprioError(
            f"thrust limits must be finite with thrust_min <= thrust_max, got [{lo}, {hi}] N"
        )
    traj, metrics = _one_run(thrust_limits, lo, hi, reach, current, duration)
    out: dict[str, Any] = dict(metrics)
    if compare:
        other, other_metrics = _one_run(not thrust_limits, lo, hi, reach, current, duration)
        prefix = "free" if thrust_limits else "bounded"
        n = min(len(traj), len(other))
        series = np.full_like(traj.extras["commanded_thrust"], np.nan)
        series[:n] = other.extras["commanded_thrust"][:n]
        traj.extras[f"{prefix}_commanded_thrust"] = series
        out.update({f"{prefix}_{k}": v for k, v in other_metrics.items()})
    return traj, out
