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

**Limits.** ``dt`` is at least :data:`MIN_DT` and at most the duration; a run takes at most
:data:`MAX_TICKS` ticks and its record at most :data:`MAX_RECORD_BYTES` (allocated once, at the
first tick). Both are checked before anything is simulated (the extras' share at the first
tick), for every caller alike: scenario files, the command line's overrides and the API.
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

__all__ = [
    "DEFAULT_MAX_ENERGY_CHANGE",
    "DEFAULT_MAX_SPEED",
    "MAX_RECORD_BYTES",
    "MAX_TICKS",
    "MIN_DT",
    "check_dt",
    "check_run_length",
    "simulate",
]

Array = NDArray[np.float64]

#: Default energy-change bound [J] beyond which a run counts as exploding: far above what
#: any arm or humanoid exchanges with a controller in a scenario (tens to thousands of J),
#: far below the 1e10+ J a numerically unstable integration reaches within a few steps.
DEFAULT_MAX_ENERGY_CHANGE = 1e7

#: Default bound [rad/s or m/s] on any generalized speed of the state: a kinematic plant has no
#: energy to watch, and a state past this bound (1000 turns per second) only overflows later.
DEFAULT_MAX_SPEED = 1e4

#: Smallest control period [s] of a run (1 MHz): below it a run is a typo, not a simulation.
MIN_DT = 1e-6
#: Most control ticks one run may take: one hour at 1 kHz.
MAX_TICKS = 3_600_001
#: Most memory [bytes] the record of one run may take (its per-tick arrays).
MAX_RECORD_BYTES = 2 * 2**30

#: Messages of the run-length errors (``str.format`` fields in braces).
DT_TOO_SMALL = "{name} = {dt!r} s is below the smallest control period, {floor:g} s"
DT_ABOVE_DURATION = "dt = {dt:g} s is larger than the duration, {duration:g} s"
RUN_TOO_LONG = (
    "a run of {ticks} control ticks (duration {duration:g} s / dt {dt:g} s) exceeds the limit "
    "of {limit} ticks; shorten the duration or raise dt"
)
RUN_TOO_LARGE = (
    "a run of {ticks} control ticks would record about {mb:.0f} MB, above the limit of "
    "{limit_mb:.0f} MB; shorten the duration or raise dt"
)


def check_dt(dt: float, name: str = "dt") -> float:
    """Return the control period ``dt`` [s] as a float if finite and >= :data:`MIN_DT`.

    Raises:
        TaskprioError: ``dt`` is not a real number, not finite, not > 0 or below the floor.
    """
    value = positive(dt, name)
    if value < MIN_DT:
        raise TaskprioError(DT_TOO_SMALL.format(name=name, dt=value, floor=MIN_DT))
    return value


def check_run_length(dt: float, duration: float) -> int:
    """The number of control ticks of a run, checked against :data:`MAX_TICKS`.

    Args:
        dt: control period [s], at least :data:`MIN_DT` and at most ``duration``.
        duration: simulated time [s] (> 0).

    Returns:
        ``round(duration / dt) + 1``, the ticks :func:`simulate` records.

    Raises:
        TaskprioError: a bad ``dt`` or ``duration`` (:data:`DT_TOO_SMALL`,
            :data:`DT_ABOVE_DURATION`) or too many ticks (:data:`RUN_TOO_LONG`).
    """
    dt = check_dt(dt)
    duration = positive(duration, "duration")
    if dt > duration:
        raise TaskprioError(DT_ABOVE_DURATION.format(dt=dt, duration=duration))
    ticks = round(duration / dt) + 1
    if ticks > MAX_TICKS:
        raise TaskprioError(
            RUN_TOO_LONG.format(ticks=ticks, duration=duration, dt=dt, limit=MAX_TICKS)
        )
    return ticks


def _check_record_size(ticks: int, floats_per_tick: int) -> None:
    size = 8 * ticks * floats_per_tick
    if size > MAX_RECORD_BYTES:
        raise TaskprioError(
            RUN_TOO_LARGE.format(ticks=ticks, mb=size / 2**20, limit_mb=MAX_RECORD_BYTES / 2**20)
        )


class _Recorder:
    """Per-tick rows written into arrays allocated, for the whole run, at the first tick.

    The record's size is checked against :data:`MAX_RECORD_BYTES` when it is allocated; a tick
    counts once all its rows are written, so a Ctrl-C in the middle of one drops that tick.
    """

    def __init__(self, ticks: int, level_count: int) -> None:
        self.ticks = ticks
        self.level_count = level_count
        self.n = 0
        self.arrays: dict[str, Array] = {}
        self.extras: dict[str, Array] = {}

    def add(self, t: float, q: Array, v: Array, out: ControlOutput, tau: Array, us: float) -> None:
        values = (t, q, v, out.command, tau, out.level_error, out.sigma_min, out.damping, us)
        rows = {k: np.asarray(x, dtype=float) for k, x in zip(ARRAY_FIELDS, values)}
        extras = {k: np.asarray(x, dtype=float) for k, x in out.extras.items()}
        if self.n == 0:
            widths = sum(a.size for a in [*rows.values(), *extras.values()])
            _check_record_size(self.ticks, widths)
            self.arrays = {k: np.empty((self.ticks, *a.shape)) for k, a in rows.items()}
            self.extras = {k: np.empty((self.ticks, *a.shape)) for k, a in extras.items()}
        if set(extras) != set(self.extras):
            raise TaskprioError(
                f"controller extras changed keys: {sorted(extras)} vs {sorted(self.extras)}"
            )
        for store, new in ((self.arrays, rows), (self.extras, extras)):
            for k, a in new.items():
                if a.shape != store[k].shape[1:]:
                    raise TaskprioError(
                        f"controller output {k!r} changed shape at t = {t:.6g} s: "
                        f"{a.shape} vs {store[k].shape[1:]}"
                    )
        for store, new in ((self.arrays, rows), (self.extras, extras)):
            for k, a in new.items():
                store[k][self.n] = a
        self.n += 1

    def _rows(self, a: Array) -> Array:
        return a if self.n == len(a) else a[: self.n].copy()

    def trajectory(
        self, level_names: list[str], meta: dict[str, Any], partial: bool, stop_reason: str
    ) -> Trajectory:
        L = len(level_names)
        arrays: dict[str, Array] = {}
        for k in ARRAY_FIELDS:
            if k in self.arrays:
                arrays[k] = self._rows(self.arrays[k])
            elif k in ("level_error", "sigma_min", "damping"):
                arrays[k] = np.zeros((0, L))
            else:
                arrays[k] = np.zeros((0,))
        extras = {k: self._rows(a) for k, a in self.extras.items()} if self.n else {}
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
        dt: control period [s], at least :data:`MIN_DT` and at most ``duration``.
        duration: simulated time [s] (> 0); the run may take at most :data:`MAX_TICKS`
            ticks and :data:`MAX_RECORD_BYTES` of record.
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
        TaskprioError: bad arguments (a run too long or too large among them, checked before
            the first tick is simulated), or a command kind the plant cannot take.
    """
    ticks = check_run_length(dt, duration)
    dt, duration = float(dt), float(duration)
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
    names = list(controller.level_names)
    # The fields known before the first tick; the first tick adds the extras and checks again.
    _check_record_size(ticks, 2 + robot.nq + 3 * robot.nv + 3 * len(names))
    model = robot.model
    data = model.createData()
    steps = ticks - 1
    info: dict[str, Any] = {
        "robot": robot.name,
        "plant": getattr(the_plant, "name", type(the_plant).__name__),
        "dt": dt,
        "duration": steps * dt,
        "command_kind": kind,
        **(meta or {}),
    }
    rec = _Recorder(ticks, len(names))
    the_plant.reset(q, v)
    dynamic = pkind == "torque"
    e0 = the_plant.energy() if dynamic else math.nan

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
