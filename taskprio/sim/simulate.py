r"""Closed-loop simulation: a controller against a plant, recorded as a :class:`Trajectory`.

Every control period :math:`\Delta t` the controller gets the measured (t, q, v) from the
plant, and its command is held over the period:

- a joint-velocity command goes to a kinematic plant;
- a joint-acceleration command goes to a kinematic plant in acceleration mode, or to a
  dynamic plant as the inverse-dynamics torque of the controller's model,
  :math:`\tau = M(q)\ddot q + h(q, v)` (Pinocchio's RNEA);
- a torque command goes to a dynamic plant (rigid body or MuJoCo).

The trajectory has :math:`T = \mathrm{round}(\text{duration}/\Delta t) + 1` samples, t = 0 to
duration: the controller is also called at the final state, so the last row's errors are
those of the final state (its command is recorded but not applied).

**Stops.** A non-finite command or state, a generalized speed above ``max_speed``, or an
energy that changes by more than ``max_energy_change`` from its initial value (dynamic
plants), raises
:class:`~taskprio.errors.SimulationDiverged` carrying the time, the reason and the partial
trajectory (``partial=True``, ``stop_reason="diverged: ..."``). Ctrl-C (``KeyboardInterrupt``)
returns the partial trajectory with ``partial=True, stop_reason="interrupted"``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_vector, positive
from taskprio.errors import SimulationDiverged, TaskprioError
from taskprio.robot import Robot
from taskprio.sim.base import Controller, ControlOutput, Plant
from taskprio.sim.plants import make_plant
from taskprio.sim.trajectory import ARRAY_FIELDS, Trajectory

__all__ = ["DEFAULT_MAX_ENERGY_CHANGE", "DEFAULT_MAX_SPEED", "simulate"]

Array = NDArray[np.float64]

#: Default energy-change bound [J] beyond which a run counts as exploding: far above what
#: any arm or humanoid exchanges with a controller in a scenario (tens to thousands of J),
#: far below the 1e10+ J a numerically unstable integration reaches within a few steps.
DEFAULT_MAX_ENERGY_CHANGE = 1e7

#: Default bound [rad/s or m/s] on any generalized speed of the state: a kinematic plant has no
#: energy to watch, and a state past this bound (1000 turns per second) only overflows later.
DEFAULT_MAX_SPEED = 1e4


class _Recorder:
    """Growing per-tick buffers turned into a :class:`Trajectory`."""

    def __init__(self) -> None:
        self.rows: dict[str, list[Array]] = {k: [] for k in ARRAY_FIELDS}
        self.extras: dict[str, list[Array]] = {}

    def add(self, t: float, q: Array, v: Array, out: ControlOutput, tau: Array, us: float) -> None:
        r = self.rows
        r["t"].append(np.asarray(t))
        r["q"].append(q.copy())
        r["v"].append(v.copy())
        r["command"].append(np.array(out.command, dtype=float))
        r["tau"].append(np.array(tau, dtype=float))
        r["level_error"].append(np.array(out.level_error, dtype=float))
        r["sigma_min"].append(np.array(out.sigma_min, dtype=float))
        r["damping"].append(np.array(out.damping, dtype=float))
        r["controller_us"].append(np.asarray(us))
        if not self.extras and len(r["t"]) == 1:
            self.extras = {k: [] for k in out.extras}
        if set(out.extras) != set(self.extras):
            raise TaskprioError(
                f"controller extras changed keys: {sorted(out.extras)} vs {sorted(self.extras)}"
            )
        for k, val in out.extras.items():
            self.extras[k].append(np.array(val, dtype=float))

    def trajectory(
        self, level_names: list[str], meta: dict[str, Any], partial: bool, stop_reason: str
    ) -> Trajectory:
        # Complete ticks only: a Ctrl-C can land between two appends of one tick.
        n = min(len(rows) for rows in [*self.rows.values(), *self.extras.values()])
        L = len(level_names)
        arrays: dict[str, Array] = {}
        for k, rows in self.rows.items():
            if n:
                arrays[k] = np.stack(rows[:n])
            elif k in ("level_error", "sigma_min", "damping"):
                arrays[k] = np.zeros((0, L))
            else:
                arrays[k] = np.zeros((0,))
        extras = {k: np.stack(v[:n]) for k, v in self.extras.items() if n > 0}
        return Trajectory(
            **arrays,
            level_names=list(level_names),
            extras=extras,
            meta=meta,
            partial=partial,
            stop_reason=stop_reason,
        )


def simulate(
    robot: Robot,
    controller: Controller,
    q0: ArrayLike,
    v0: ArrayLike | None = None,
    *,
    dt: float,
    duration: float,
    plant: Plant | str = "rigid_body",
    progress: Callable[[float, float], None] | None = None,
    max_energy_change: float = DEFAULT_MAX_ENERGY_CHANGE,
    max_speed: float = DEFAULT_MAX_SPEED,
    meta: dict[str, Any] | None = None,
) -> Trajectory:
    r"""Run ``controller`` against ``plant`` from (q0, v0) for ``duration`` seconds.

    Args:
        robot: the controller's model; it also converts acceleration commands to torque.
        controller: a :class:`~taskprio.sim.base.Controller` (``command_kind`` says what it
            returns).
        q0: initial configuration (nq,).
        v0: initial velocity (nv,), zero if None.
        dt: control period [s] (> 0).
        duration: simulated time [s] (>= 0).
        plant: a plant object, or ``"kinematic"``, ``"rigid_body"`` (default) or
            ``"mujoco"`` built with default options.
        progress: called as ``progress(t, duration)`` after every tick (for a progress bar).
        max_speed: bound on :math:`\max_i |v_i|` of the state beyond which the run is
            declared diverged.
        max_energy_change: bound [J] on :math:`|E(t) - E(0)|` beyond which the run is
            declared diverged (dynamic plants only).
        meta: extra entries for ``Trajectory.meta``.

    Returns:
        The :class:`Trajectory`; ``partial=True, stop_reason="interrupted"`` after Ctrl-C.

    Raises:
        SimulationDiverged: non-finite command or state, or an energy blow-up; carries the
            time, the reason and the partial trajectory.
        TaskprioError: bad arguments, or a command kind the plant cannot take.
    """
    dt = positive(dt, "dt")
    duration = positive(duration, "duration", allow_zero=True)
    max_energy_change = positive(max_energy_change, "max_energy_change")
    max_speed = positive(max_speed, "max_speed")
    q = robot.check_configuration(q0, "q0").copy()
    v = np.zeros(robot.nv) if v0 is None else as_vector(v0, "v0", size=robot.nv).copy()
    the_plant: Plant = make_plant(robot, plant) if isinstance(plant, str) else plant  # type: ignore[assignment]
    kind = controller.command_kind
    pkind = the_plant.input_kind
    convert = False
    if kind != pkind:
        if kind == "acceleration" and pkind == "torque":
            convert = True
        else:
            raise TaskprioError(
                f"a {kind} command cannot drive a {pkind} plant; combinations are: velocity -> "
                "kinematic, acceleration -> kinematic(input_kind='acceleration') or dynamic, "
                "torque -> dynamic"
            )
    model = robot.model
    data = model.createData()
    steps = round(duration / dt)
    info: dict[str, Any] = {
        "robot": robot.name,
        "plant": getattr(the_plant, "name", type(the_plant).__name__),
        "dt": dt,
        "duration": steps * dt,
        "command_kind": kind,
        **(meta or {}),
    }
    rec = _Recorder()
    the_plant.reset(q, v)
    dynamic = pkind == "torque"
    e0 = the_plant.energy() if dynamic else math.nan
    names = list(controller.level_names)

    def diverged(t: float, reason: str) -> SimulationDiverged:
        traj = rec.trajectory(names, info, True, f"diverged: {reason}")
        return SimulationDiverged(t, reason, traj)

    try:
        for i in range(steps + 1):
            t = i * dt
            start = time.perf_counter()
            out = controller(t, q, v)
            us = (time.perf_counter() - start) * 1e6
            cmd = np.asarray(out.command, dtype=float)
            if cmd.shape != (robot.nv,):
                raise TaskprioError(
                    f"controller command must have shape ({robot.nv},), got {cmd.shape}"
                )
            if convert:
                tau = np.asarray(pin.rnea(model, data, q, v, cmd))
            elif dynamic:
                tau = cmd
            else:
                tau = np.zeros(robot.nv)
            rec.add(t, q, v, out, tau, us)
            if not (np.all(np.isfinite(cmd)) and np.all(np.isfinite(tau))):
                raise diverged(t, "the controller returned a non-finite command")
            if i == steps:
                break
            q, v = the_plant.step(tau if dynamic else cmd, dt)
            t_next = (i + 1) * dt
            if not (np.all(np.isfinite(q)) and np.all(np.isfinite(v))):
                raise diverged(t_next, "non-finite state")
            if dynamic:
                e = the_plant.energy()
                if not math.isfinite(e) or abs(e - e0) > max_energy_change:
                    raise diverged(
                        t_next,
                        f"energy changed from {e0:.6g} J to {e:.6g} J "
                        f"(bound {max_energy_change:.3g} J)",
                    )
            if np.max(np.abs(v), initial=0.0) > max_speed:
                raise diverged(
                    t_next,
                    f"a generalized speed exceeds {max_speed:.3g} (max |v| = "
                    f"{np.max(np.abs(v)):.3g})",
                )
            if progress is not None:
                progress(t_next, steps * dt)
    except KeyboardInterrupt:
        return rec.trajectory(names, info, True, "interrupted")
    return rec.trajectory(names, info, False, "")
