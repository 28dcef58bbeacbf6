r"""The metrics of one run: a stable schema, the same keys for every scenario.

:func:`compute_metrics` reduces a :class:`~taskprio.sim.Trajectory` to the numbers the summary
table prints and ``metrics.json`` holds. The schema is documented in ``docs/metrics.md``;
:data:`SCHEMA` names its version, :data:`TOP_LEVEL_KEYS` and :data:`LEVEL_KEYS` its keys.
Non-finite values (an inactive level, a run without torques) are written as ``null``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from taskprio.sim.trajectory import Trajectory

#: Version tag of the metrics schema; changes only when a key changes meaning.
SCHEMA = "taskprio-metrics-1"

#: Keys of every ``metrics.json``, in order.
TOP_LEVEL_KEYS = (
    "schema",
    "scenario",
    "robot",
    "method",
    "inverse",
    "plant",
    "command_kind",
    "dt",
    "duration",
    "simulated_time",
    "ticks",
    "partial",
    "stop_reason",
    "levels",
    "peak_joint_speed",
    "peak_abs_joint_velocity",
    "min_sigma",
    "peak_damping",
    "peak_torque",
    "peak_torque_ratio",
    "controller_us",
    "wall_time_s",
    "extra",
)

#: Keys of each entry of ``levels``.
LEVEL_KEYS = ("name", "rms_error", "max_error", "final_error", "min_sigma", "peak_damping")

#: Keys of ``controller_us``.
TIMING_KEYS = ("mean", "median", "p99", "max")


def _num(x: float | np.floating[Any] | None) -> float | None:
    """A JSON-safe float: None for NaN, inf or missing."""
    if x is None:
        return None
    v = float(x)
    return v if math.isfinite(v) else None


def _nan_reduce(a: NDArray[np.float64], how: str) -> float | None:
    finite = a[np.isfinite(a)]
    if finite.size == 0:
        return None
    if how == "rms":
        return float(np.sqrt(np.mean(finite**2)))
    if how == "max":
        return float(np.max(finite))
    if how == "min":
        return float(np.min(finite))
    if how == "last":
        return float(finite[-1])
    raise ValueError(how)


def _json_safe(obj: Any) -> Any:
    """Convert numpy scalars and arrays, NaN and inf into plain JSON values."""
    if isinstance(obj, Mapping):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist())
    if isinstance(obj, bool | np.bool_):
        return bool(obj)
    if isinstance(obj, int | np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        return _num(obj)
    if obj is None or isinstance(obj, str):
        return obj
    return str(obj)


def compute_metrics(
    traj: Trajectory,
    *,
    scenario: str = "",
    duration: float | None = None,
    torque_limits: NDArray[np.float64] | None = None,
    wall_time_s: float | None = None,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    r"""Summarise a trajectory in the stable schema.

    Definitions (over the recorded ticks; NaN and infinite samples, e.g. an inactive level,
    are skipped; a statistic without any finite sample is None, ``null`` in JSON):

    - ``levels[k].rms_error`` :math:`\sqrt{\mathrm{mean}_t \|e_k(t)\|^2}`, ``max_error``,
      ``final_error`` (last finite sample) of the norm of level k's task error.
    - ``peak_joint_speed`` :math:`\max_t \|\dot q(t)\|_2` of the generalized velocity.
    - ``peak_abs_joint_velocity`` :math:`\max_{t,i} |\dot q_i(t)|`.
    - ``min_sigma`` / ``peak_damping``: over all levels and ticks.
    - ``simulated_time`` :math:`t_{T-1} - t_0` [s] (0 for one tick or none).
    - ``peak_torque`` :math:`\max_{t,i} |\tau_i|` (null without torques: a velocity command,
      or an acceleration command on a kinematic plant), ``peak_torque_ratio``
      :math:`\max_{t,i} |\tau_i| / \tau_{i,max}` (null without finite limits).

    Args:
        traj: the run.
        scenario: scenario name.
        duration: requested duration [s] (defaults to the simulated time).
        torque_limits: per-joint limits [N m] (shape nv; inf where none).
        wall_time_s: wall-clock time of the simulation [s].
        extra: scenario-specific numbers (kept under ``extra``).

    Returns:
        A dict with exactly :data:`TOP_LEVEL_KEYS`, JSON-serialisable without NaN.
    """
    meta = traj.meta
    n = len(traj)
    levels = []
    for k, name in enumerate(traj.level_names):
        err = traj.level_error[:, k]
        levels.append(
            {
                "name": name,
                "rms_error": _nan_reduce(err, "rms"),
                "max_error": _nan_reduce(err, "max"),
                "final_error": _nan_reduce(err, "last"),
                "min_sigma": _nan_reduce(traj.sigma_min[:, k], "min")
                if traj.sigma_min.ndim == 2
                else None,
                "peak_damping": _nan_reduce(traj.damping[:, k], "max")
                if traj.damping.ndim == 2
                else None,
            }
        )
    speed = np.linalg.norm(traj.v, axis=1) if n and traj.v.size else np.zeros(0)
    command_kind = str(meta.get("command_kind", "velocity"))
    # Torques exist for a torque command, or where a plant applied some (an acceleration
    # command on a kinematic plant applies none: null, as for a velocity command).
    dynamic = command_kind == "torque" or bool(np.any(traj.tau != 0.0))
    peak_torque = _nan_reduce(np.abs(traj.tau).ravel(), "max") if dynamic else None
    ratio = None
    if dynamic and torque_limits is not None and traj.tau.size:
        lim = np.asarray(torque_limits, dtype=float)
        if lim.shape == (traj.tau.shape[1],) and np.any(np.isfinite(lim) & (lim > 0)):
            ok = np.isfinite(lim) & (lim > 0)
            ratio = _nan_reduce((np.abs(traj.tau[:, ok]) / lim[ok]).ravel(), "max")
    us = traj.controller_us[np.isfinite(traj.controller_us)]
    timing = {
        "mean": _num(np.mean(us)) if us.size else None,
        "median": _num(np.median(us)) if us.size else None,
        "p99": _num(np.percentile(us, 99)) if us.size else None,
        "max": _num(np.max(us)) if us.size else None,
    }
    # From the first tick to the last: a complete run covers its duration (T = duration/dt + 1
    # ticks, the last one's command is not applied); one tick or none covers 0 s.
    simulated = float(traj.t[-1] - traj.t[0]) if n else 0.0
    out: dict[str, Any] = {
        "schema": SCHEMA,
        "scenario": scenario or str(meta.get("scenario", "")),
        "robot": str(meta.get("robot", "")),
        "method": str(meta.get("method", "")),
        "inverse": str(meta.get("inverse", "")),
        "plant": str(meta.get("plant", "")),
        "command_kind": command_kind,
        "dt": _num(traj.dt) if n > 1 else _num(meta.get("dt")),
        "duration": _num(duration if duration is not None else meta.get("duration", simulated)),
        "simulated_time": _num(simulated),
        "ticks": n,
        "partial": bool(traj.partial),
        "stop_reason": traj.stop_reason,
        "levels": levels,
        "peak_joint_speed": _nan_reduce(speed, "max"),
        "peak_abs_joint_velocity": _nan_reduce(np.abs(traj.v).ravel(), "max"),
        "min_sigma": _nan_reduce(traj.sigma_min.ravel(), "min"),
        "peak_damping": _nan_reduce(traj.damping.ravel(), "max"),
        "peak_torque": peak_torque,
        "peak_torque_ratio": ratio,
        "controller_us": timing,
        "wall_time_s": _num(wall_time_s),
        "extra": _json_safe(dict(extra or {})),
    }
    return out


def validate_metrics(obj: Mapping[str, Any]) -> None:
    """Check that ``obj`` follows the schema; raises ``ValueError`` naming the first problem."""
    missing = [k for k in TOP_LEVEL_KEYS if k not in obj]
    if missing:
        raise ValueError(f"metrics lack keys {missing}")
    unknown = [k for k in obj if k not in TOP_LEVEL_KEYS]
    if unknown:
        raise ValueError(f"metrics have unknown keys {unknown}")
    if obj["schema"] != SCHEMA:
        raise ValueError(f"metrics schema {obj['schema']!r}, expected {SCHEMA!r}")
    for i, lv in enumerate(obj["levels"]):
        if tuple(lv) != LEVEL_KEYS:
            raise ValueError(f"levels[{i}] keys {tuple(lv)}, expected {LEVEL_KEYS}")
    if tuple(obj["controller_us"]) != TIMING_KEYS:
        raise ValueError(
            f"controller_us keys {tuple(obj['controller_us'])}, expected {TIMING_KEYS}"
        )
