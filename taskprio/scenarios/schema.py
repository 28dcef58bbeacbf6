r"""The schema of scenario files (TOML) and its validation.

A scenario file describes one experiment: the robot, the priority levels of tasks with their
targets and trajectories, the controller (method, inverse, gains) and the simulation (plant,
duration, period). :func:`validate` checks a parsed document against the schema *before*
anything is built or run and returns a typed :class:`ScenarioSpec`; every error is a
:class:`ScenarioError` that names the field (``levels[0].tasks[1].frame``), what is allowed,
the file and the line.

Layout (every table and key; ``?`` marks optional keys)::

    [scenario]    name, description?
    [robot]       name | urdf | mjcf (exactly one), floating_base? (URDF), q0?
    [controller]  level? ("velocity" | "acceleration" | "torque"), method?, inverse?,
                  projector?, eps?, lambda_max?, damping?, beta?, velocity_limit?,
                  torque_limits? ("model" | "none"; torque level), compensation?
                  ("full" | "gravity"; torque level)
    [simulation]  duration, dt?, plant?, seed?
    [[levels]]    name?, tasks (one [[levels.tasks]] table per task)
    [[levels.tasks]]      type, name?, frame?, joint?, target?, target_rpy?, mask?, axes?,
                          kp?, kd?, band?, criterion?, gain?, trajectory?
    [levels.tasks.trajectory]  type, and per type: value | start?, end, duration, t0? |
                          center?, radius, period, normal? | center?, size, period, normal? |
                          points, times
    [sweep]       the parameter sweep of ``taskprio sweep`` (:mod:`taskprio.sweep.spec`),
                  ignored by ``taskprio run``

Scenario files are data: nothing in them is evaluated, imported or executed.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from taskprio.errors import TaskprioError

#: Values allowed for the choice fields.
METHODS = ("nakamura", "chiaverini")
INVERSES = ("pinv", "dls", "variable_damping", "low_isotropic")
PROJECTORS = ("exact", "damped")
LEVELS = ("velocity", "acceleration", "torque")
TORQUE_LIMITS = ("model", "none")
COMPENSATIONS = ("full", "gravity")
PLANTS = ("kinematic", "rigid_body", "mujoco")
TASK_TYPES = (
    "position",
    "orientation",
    "pose",
    "posture",
    "joint",
    "com",
    "joint_limits",
    "criterion",
)
TRAJECTORY_TYPES = ("constant", "linear", "circle", "figure_eight", "waypoints")
AXES = ("world", "local")
CRITERIA = ("manipulability", "joint_limits")
#: The keys of [robot] that name the robot: a built-in name, a URDF file, an MJCF file.
ROBOT_SOURCES = ("name", "urdf", "mjcf")

#: Defaults of the controller and simulation tables.
DEFAULT_DT = 0.005
DEFAULT_EPS = 0.04
DEFAULT_LAMBDA_MAX = 0.04
DEFAULT_DAMPING = 0.02
DEFAULT_BETA = 0.002

#: Longest simulated time a scenario may ask for [s] (a typo guard: 1 h at the default dt
#: is 720 000 ticks).
MAX_DURATION = 3600.0
#: Largest scenario file read [bytes].
MAX_FILE_BYTES = 1_000_000


class ScenarioError(TaskprioError):
    """A scenario file that does not follow the schema.

    Attributes:
        field: dotted path of the offending field (``levels[0].tasks[1].frame``), or "".
        file: the scenario file, if known.
        line: 1-based line of the field in the file, if known.
        problem: what is wrong, with the allowed values.
    """

    def __init__(self, field: str, problem: str, *, file: str = "", line: int | None = None):
        self.field = field
        self.problem = problem
        self.file = file
        self.line = line
        where = file or "<scenario>"
        if line is not None:
            where += f", line {line}"
        name = f"field '{field}': " if field else ""
        super().__init__(f"{where}: {name}{problem}")


# ----------------------------------------------------------------------------- the spec
@dataclass(frozen=True)
class TrajectorySpec:
    """A reference trajectory of a task target (see :mod:`taskprio.trajectories`)."""

    type: str
    params: dict[str, Any]
    path: str


@dataclass(frozen=True)
class TaskSpec:
    """One task: its type, name and the keyword settings of that type."""

    type: str
    name: str
    settings: dict[str, Any]
    trajectory: TrajectorySpec | None
    path: str


@dataclass(frozen=True)
class LevelSpec:
    """One priority level: a name and its tasks (rows stacked)."""

    name: str
    tasks: list[TaskSpec]


@dataclass(frozen=True)
class ScenarioSpec:
    """A validated scenario.

    Attributes:
        name: scenario name.
        description: one line.
        robot: ``{"name": ...}``, ``{"urdf": path, "floating_base": bool}`` or
            ``{"mjcf": path}`` (the paths resolved by the loader, inside the file's folder).
        q0: initial configuration, or None for the neutral one.
        controller: level, method, inverse, projector and the inverse parameters.
        simulation: duration [s], dt [s], plant, seed.
        levels: highest priority first.
        source: the file it came from ("" if built from a dict).
        raw: the parsed document (for the report's settings section).
    """

    name: str
    description: str
    robot: dict[str, Any]
    q0: list[float] | None
    controller: dict[str, Any]
    simulation: dict[str, Any]
    levels: list[LevelSpec]
    source: str = ""
    raw: dict[str, Any] = field(default_factory=dict)


# ----------------------------------------------------------------------------- checks
class _Ctx:
    """Where errors point: the file and a function mapping a field path to its line."""

    def __init__(self, file: str, locate: Any) -> None:
        self.file = file
        self.locate = locate

    def error(self, path: str, problem: str) -> ScenarioError:
        line = self.locate(path) if self.locate is not None else None
        return ScenarioError(path, problem, file=self.file, line=line)


def _join(prefix: str, key: str | int) -> str:
    if isinstance(key, int):
        return f"{prefix}[{key}]"
    return f"{prefix}.{key}" if prefix else key


def _table(
    ctx: _Ctx, obj: Any, path: str, allowed: Sequence[str], required: Sequence[str] = ()
) -> dict[str, Any]:
    if not isinstance(obj, Mapping):
        raise ctx.error(path, f"must be a table, got {type(obj).__name__}")
    for k in obj:
        if k not in allowed:
            raise ctx.error(
                _join(path, k),
                f"unknown field; fields of '{path or 'the file'}' are: {', '.join(allowed)}",
            )
    for k in required:
        if k not in obj:
            raise ctx.error(_join(path, k), "is required")
    return dict(obj)


def _number(
    ctx: _Ctx,
    value: Any,
    path: str,
    *,
    positive: bool = False,
    non_negative: bool = False,
    maximum: float | None = None,
) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ctx.error(path, f"must be a number, got {type(value).__name__} {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ctx.error(path, f"must be a finite number, got {value!r}")
    if positive and v <= 0:
        raise ctx.error(path, f"must be > 0, got {value!r}")
    if non_negative and v < 0:
        raise ctx.error(path, f"must be >= 0, got {value!r}")
    if maximum is not None and v > maximum:
        raise ctx.error(path, f"must be <= {maximum:g}, got {value!r}")
    return v


def _vector(ctx: _Ctx, value: Any, path: str, size: int | None = None) -> list[float]:
    if not isinstance(value, list):
        raise ctx.error(path, f"must be an array of numbers, got {type(value).__name__}")
    if size is not None and len(value) != size:
        raise ctx.error(path, f"must have {size} entries, got {len(value)}")
    if not value:
        raise ctx.error(path, "must not be empty")
    return [_number(ctx, x, f"{path}[{i}]") for i, x in enumerate(value)]


def _matrix(ctx: _Ctx, value: Any, path: str, cols: int) -> list[list[float]]:
    if not isinstance(value, list) or len(value) < 2:
        raise ctx.error(path, f"must be an array of at least two points of {cols} numbers")
    return [_vector(ctx, row, f"{path}[{i}]", cols) for i, row in enumerate(value)]


def _string(ctx: _Ctx, value: Any, path: str, choices: Sequence[str] | None = None) -> str:
    if not isinstance(value, str):
        raise ctx.error(path, f"must be a string, got {type(value).__name__} {value!r}")
    if choices is not None and value not in choices:
        raise ctx.error(path, f"{value!r} is not allowed; allowed values are: {', '.join(choices)}")
    if choices is None and (not value.strip() or len(value) > 200):
        raise ctx.error(path, "must be a non-empty string of at most 200 characters")
    return value


def _bool(ctx: _Ctx, value: Any, path: str) -> bool:
    if not isinstance(value, bool):
        raise ctx.error(path, f"must be true or false, got {value!r}")
    return value


def _mask(ctx: _Ctx, value: Any, path: str, size: int) -> list[int]:
    if not isinstance(value, list) or len(value) != size:
        raise ctx.error(path, f"must be an array of {size} entries 0 or 1")
    out = []
    for i, x in enumerate(value):
        if isinstance(x, bool):
            out.append(int(x))
        elif isinstance(x, int) and x in (0, 1):
            out.append(x)
        else:
            raise ctx.error(f"{path}[{i}]", f"must be 0, 1, true or false, got {x!r}")
    if not any(out):
        raise ctx.error(path, "selects no axis")
    return out


_TRAJ_FIELDS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    # type: (required, optional)
    "constant": (("value",), ()),
    "linear": (("end", "duration"), ("start", "t0")),
    "circle": (("radius", "period"), ("center", "normal")),
    "figure_eight": (("size", "period"), ("center", "normal")),
    "waypoints": (("points", "times"), ()),
}


def _trajectory(ctx: _Ctx, obj: Any, path: str, dim: int) -> TrajectorySpec:
    base = _table(
        ctx,
        obj,
        path,
        (
            "type",
            "value",
            "start",
            "end",
            "duration",
            "t0",
            "center",
            "radius",
            "period",
            "normal",
            "size",
            "points",
            "times",
        ),
        ("type",),
    )
    kind = _string(ctx, base["type"], f"{path}.type", TRAJECTORY_TYPES)
    required, optional = _TRAJ_FIELDS[kind]
    _table(ctx, base, path, ("type", *required, *optional), required)
    params: dict[str, Any] = {}
    for key in (*required, *optional):
        if key not in base:
            continue
        p = f"{path}.{key}"
        if key in ("value", "start", "end", "center"):
            params[key] = _vector(ctx, base[key], p, dim)
        elif key == "normal":
            params[key] = _vector(ctx, base[key], p, 3)
        elif key in ("duration", "radius", "period", "size"):
            params[key] = _number(ctx, base[key], p, positive=True)
        elif key == "t0":
            params[key] = _number(ctx, base[key], p, non_negative=True)
        elif key == "points":
            params[key] = _matrix(ctx, base[key], p, dim)
        elif key == "times":
            params[key] = _vector(ctx, base[key], p)
    if kind == "waypoints":
        times = params["times"]
        if len(times) != len(params["points"]):
            raise ctx.error(
                f"{path}.times",
                f"must have one time per point ({len(params['points'])}), got {len(times)}",
            )
        if any(b <= a for a, b in itertools.pairwise(times)):
            raise ctx.error(f"{path}.times", "must be strictly increasing")
    if kind in ("circle", "figure_eight") and dim != 3:
        raise ctx.error(f"{path}.type", f"{kind} needs a 3-D target (position, pose or com)")
    return TrajectorySpec(kind, params, path)


_TASK_FIELDS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "position": (("frame",), ("target", "mask", "axes", "kp", "kd", "trajectory")),
    "orientation": (("frame",), ("target_rpy", "mask", "axes", "kp", "kd")),
    "pose": (("frame",), ("target", "target_rpy", "mask", "axes", "kp", "kd", "trajectory")),
    "posture": ((), ("target", "kp", "kd")),
    "joint": (("joint",), ("target", "kp", "kd", "trajectory")),
    "com": ((), ("target", "mask", "kp", "kd", "trajectory")),
    "joint_limits": ((), ("band", "kp", "kd")),
    "criterion": (("criterion",), ("gain", "frame")),
}

#: Dimension of the target a trajectory drives, per task type.
_TRAJ_DIM = {"position": 3, "pose": 3, "com": 3, "joint": 1}


def _task(ctx: _Ctx, obj: Any, path: str, index: int) -> TaskSpec:
    all_fields = sorted({"type", "name", *(f for r, o in _TASK_FIELDS.values() for f in r + o)})
    base = _table(ctx, obj, path, all_fields, ("type",))
    kind = _string(ctx, base["type"], f"{path}.type", TASK_TYPES)
    required, optional = _TASK_FIELDS[kind]
    _table(ctx, base, path, ("type", "name", *required, *optional), required)
    name = _string(ctx, base["name"], f"{path}.name") if "name" in base else f"{kind}{index}"
    settings: dict[str, Any] = {}
    for key in (*required, *optional):
        if key not in base or key == "trajectory":
            continue
        p = f"{path}.{key}"
        v = base[key]
        if key in ("frame", "joint"):
            settings[key] = _string(ctx, v, p)
        elif key == "axes":
            settings[key] = _string(ctx, v, p, AXES)
        elif key == "criterion":
            settings[key] = _string(ctx, v, p, CRITERIA)
        elif key in ("kp", "kd", "gain", "band"):
            settings[key] = _number(ctx, v, p, non_negative=key != "band", positive=key == "band")
        elif key == "mask":
            settings[key] = _mask(ctx, v, p, 6 if kind == "pose" else 3)
        elif key == "target_rpy":
            settings[key] = _vector(ctx, v, p, 3)
        elif key == "target":
            if kind == "joint":
                settings[key] = _number(ctx, v, p)
            elif kind == "posture":
                settings[key] = _vector(ctx, v, p)
            else:
                settings[key] = _vector(ctx, v, p, 3)
    traj = None
    if "trajectory" in base:
        traj = _trajectory(ctx, base["trajectory"], f"{path}.trajectory", _TRAJ_DIM[kind])
    return TaskSpec(kind, name, settings, traj, path)


def validate(doc: Mapping[str, Any], *, file: str = "", locate: Any = None) -> ScenarioSpec:
    """Check a parsed scenario document and return its :class:`ScenarioSpec`.

    Checks here need no robot: structure, types, finiteness, choices. Frame and joint names
    and the sizes of ``q0`` and posture targets are checked by
    :func:`taskprio.scenarios.loader.load_scenario` once the robot is loaded.

    Args:
        doc: the document (``tomllib.loads`` output).
        file: the file name shown in errors.
        locate: ``locate(field_path) -> line or None``, for the line in errors.

    Raises:
        ScenarioError: the first field that does not follow the schema.
    """
    ctx = _Ctx(file, locate)
    top = _table(
        ctx,
        doc,
        "",
        ("scenario", "robot", "controller", "simulation", "levels", "sweep"),
        ("scenario", "robot", "simulation", "levels"),
    )
    sc = _table(ctx, top["scenario"], "scenario", ("name", "description"), ("name",))
    name = _string(ctx, sc["name"], "scenario.name")
    description = (
        _string(ctx, sc["description"], "scenario.description") if "description" in sc else ""
    )

    rb = _table(ctx, top["robot"], "robot", ("name", "urdf", "mjcf", "floating_base", "q0"))
    given = [k for k in ROBOT_SOURCES if k in rb]
    if len(given) != 1:
        raise ctx.error(
            "robot",
            "give exactly one of 'name' (a built-in or example-robot-data robot), 'urdf' or "
            "'mjcf' (a robot file in this file's folder, the path relative to it)",
        )
    robot: dict[str, Any] = {given[0]: _string(ctx, rb[given[0]], f"robot.{given[0]}")}
    if "mjcf" in rb and "floating_base" in rb:
        raise ctx.error("robot.floating_base", "an MJCF robot's base is set in the MJCF file")
    if "floating_base" in rb:
        robot["floating_base"] = _bool(ctx, rb["floating_base"], "robot.floating_base")
    q0 = _vector(ctx, rb["q0"], "robot.q0") if "q0" in rb else None

    ct = _table(
        ctx,
        top.get("controller", {}),
        "controller",
        (
            "level",
            "method",
            "inverse",
            "projector",
            "eps",
            "lambda_max",
            "damping",
            "beta",
            "velocity_limit",
            "torque_limits",
            "compensation",
        ),
    )
    controller: dict[str, Any] = {
        "level": _string(ctx, ct.get("level", "velocity"), "controller.level", LEVELS),
        "method": _string(ctx, ct.get("method", "nakamura"), "controller.method", METHODS),
        "inverse": _string(ctx, ct.get("inverse", "pinv"), "controller.inverse", INVERSES),
        "projector": _string(ctx, ct.get("projector", "exact"), "controller.projector", PROJECTORS),
        "eps": _number(ctx, ct.get("eps", DEFAULT_EPS), "controller.eps", positive=True),
        "lambda_max": _number(
            ctx, ct.get("lambda_max", DEFAULT_LAMBDA_MAX), "controller.lambda_max", positive=True
        ),
        "damping": _number(
            ctx, ct.get("damping", DEFAULT_DAMPING), "controller.damping", non_negative=True
        ),
        "beta": _number(ctx, ct.get("beta", DEFAULT_BETA), "controller.beta", non_negative=True),
    }
    for key, allowed in (("torque_limits", TORQUE_LIMITS), ("compensation", COMPENSATIONS)):
        if key in ct:
            if controller["level"] != "torque":
                raise ctx.error(f"controller.{key}", "applies to controller.level = 'torque' only")
            controller[key] = _string(ctx, ct[key], f"controller.{key}", allowed)
    if "velocity_limit" in ct:
        controller["velocity_limit"] = _number(
            ctx, ct["velocity_limit"], "controller.velocity_limit", positive=True
        )

    sm = _table(
        ctx, top["simulation"], "simulation", ("duration", "dt", "plant", "seed"), ("duration",)
    )
    simulation: dict[str, Any] = {
        "duration": _number(
            ctx, sm["duration"], "simulation.duration", positive=True, maximum=MAX_DURATION
        ),
        "dt": _number(ctx, sm.get("dt", DEFAULT_DT), "simulation.dt", positive=True, maximum=1.0),
        "plant": _string(ctx, sm.get("plant", "kinematic"), "simulation.plant", PLANTS),
        "seed": 0,
    }
    if "seed" in sm:
        s = sm["seed"]
        if isinstance(s, bool) or not isinstance(s, int) or s < 0:
            raise ctx.error("simulation.seed", f"must be an integer >= 0, got {s!r}")
        simulation["seed"] = s
    if simulation["dt"] > simulation["duration"]:
        raise ctx.error("simulation.dt", "must not exceed simulation.duration")
    if controller["level"] == "torque" and simulation["plant"] == "kinematic":
        raise ctx.error(
            "simulation.plant",
            "a torque command needs a dynamic plant: 'rigid_body' or 'mujoco'",
        )
    if controller["level"] == "velocity" and simulation["plant"] != "kinematic":
        raise ctx.error(
            "simulation.plant",
            f"{simulation['plant']!r} needs "
            "controller.level = 'acceleration'; a velocity "
            "command drives the 'kinematic' plant only",
        )

    lv = top["levels"]
    if not isinstance(lv, list) or not lv:
        raise ctx.error("levels", "must be a non-empty array of [[levels]] tables")
    levels: list[LevelSpec] = []
    names: set[str] = set()
    for i, level in enumerate(lv):
        p = f"levels[{i}]"
        lt = _table(ctx, level, p, ("name", "tasks"), ("tasks",))
        tasks_raw = lt["tasks"]
        if not isinstance(tasks_raw, list) or not tasks_raw:
            raise ctx.error(f"{p}.tasks", "must be a non-empty array of [[levels.tasks]] tables")
        tasks = [
            _task(ctx, t, f"{p}.tasks[{j}]", len(names) + j + 1) for j, t in enumerate(tasks_raw)
        ]
        for t in tasks:
            if t.name in names:
                raise ctx.error(f"{t.path}.name", f"task name {t.name!r} is used twice")
            names.add(t.name)
        lname = (
            _string(ctx, lt["name"], f"{p}.name")
            if "name" in lt
            else "+".join(t.name for t in tasks)
        )
        levels.append(LevelSpec(lname, tasks))
    return ScenarioSpec(
        name, description, robot, q0, controller, simulation, levels, source=file, raw=dict(doc)
    )
