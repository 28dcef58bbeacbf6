r"""The schema of scenario files (TOML) and its validation.

A scenario file describes one experiment: the robot, the priority levels of tasks with their
targets and trajectories, the controller (method, inverse, gains) and the simulation (plant,
duration, period). :func:`validate` checks a parsed document against the schema *before*
anything is built or run and returns a typed :class:`ScenarioSpec`; every error is a
:class:`ScenarioError` that names the field (``levels[0].tasks[1].frame``), what is allowed,
the file and the line.

Layout (every table and key; ``?`` marks optional keys)::

    [scenario]    name, description?
    [robot]       name | urdf | mjcf (exactly one), floating_base? (URDF; a built-in name
                  has its own), q0? | pose? (a table joint name -> angle [rad], the other
                  joints neutral)
    [controller]  level? ("velocity" | "acceleration" | "torque"), method?, inverse?,
                  projector?, eps?, lambda_max?, damping?, beta?, velocity_limit?,
                  torque_limits? ("model" | "none"; torque level), compensation?
                  ("full" | "gravity"; torque level); with [[contacts]]:
                  keep_forces_inside?, relax_levels?, contact_damping?, distribute_forces?
    [simulation]  duration, dt?, plant?, seed?, timestep? (MuJoCo step [s], with [[contacts]])
    [[levels]]    name?, tasks (one [[levels.tasks]] table per task)
    [[levels.tasks]]      type, name?, frame?, joint?, target?, target_rpy?, mask?, axes?,
                          kp?, kd?, band?, criterion?, gain?, trajectory?, lower?, upper?,
                          schedule?, limits?, pairs?, d_safe?, d_influence?
    [levels.tasks.trajectory]  type, and per type: value | start?, end, duration, t0? |
                          center?, radius, period, normal? | center?, size, period, normal? |
                          points, times
    [[contacts]]  name?, frame, kind? ("6d" | "point"), friction?, and the sole: rectangle
                  = {half_length, half_width, offset?} | points = [[x, y, z], ...] (frame
                  coordinates [m]); a file with contacts is a whole-body file
    [[pushes]]    time, duration, force ([N], world axes), body (a link of the robot)
    [[obstacles]] name, shape ("sphere" | "box" | "capsule"), size, position, rpy? |
                  quaternion? ([x, y, z, w])
    [sweep]       the parameter sweep of ``taskprio sweep`` (:mod:`taskprio.sweep.spec`),
                  ignored by ``taskprio run``

**Bounds instead of a target.** A position, orientation, pose, CoM or joint task given
``lower`` and/or ``upper`` keeps its output :math:`y = x \ominus x_d` inside them
(:class:`taskprio.tasks.Bounded`; the target, the origin by default, is where y is measured
from; ``gain`` [1/s] is the approach rate); a number bounds every row, an array one per row
(``inf``/``-inf`` for an open side). **Limit tasks** (bounds at any level):
``joint_position_limits`` (gain in (0, 1]), ``joint_velocity_limits`` (limits? [rad/s]),
``joint_acceleration_limits`` (limits [rad/s^2]), ``torque_limits`` (limits? [N m];
acceleration or torque level) and ``collision_avoidance`` (pairs of bodies or obstacles,
d_safe, d_influence [m], gain [m/s]).

**Activation schedules** (whole-body files): ``schedule = {on = t0, off = t1, ramp = r}``
(off before t0, ramped on at t0 and off at t1) or ``schedule = {times = [...], weights =
[...], ramp = r}`` (off before the first time, ramped to each weight, 0 or 1, at its time).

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
    "joint_position_limits",
    "joint_velocity_limits",
    "joint_acceleration_limits",
    "torque_limits",
    "collision_avoidance",
)
#: Task types that are bounds only (limit tasks).
LIMIT_TYPES = TASK_TYPES[8:]
#: Task types that take ``lower``/``upper`` instead of a target, and their rows (before a mask).
BOUNDED_ROWS = {"position": 3, "orientation": 3, "pose": 6, "com": 3, "joint": 1}
#: Task types a whole-body file may switch on and off with a ``schedule``.
SCHEDULED_TYPES = ("position", "orientation", "pose", "posture", "joint", "com")
CONTACT_KINDS = ("6d", "point")
#: The [controller] keys of a whole-body file.
WHOLEBODY_CONTROLLER = (
    "keep_forces_inside",
    "relax_levels",
    "contact_damping",
    "distribute_forces",
)
OBSTACLE_SHAPES = {"sphere": 1, "box": 3, "capsule": 2}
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
#: Default ramp of a task's activation schedule [s] (as WholeBodyController.switch).
DEFAULT_RAMP = 0.5
#: Control period and MuJoCo step of a whole-body file [s] (as the whole-body case studies).
WHOLEBODY_DT = 2e-3
WHOLEBODY_TIMESTEP = 1e-3
#: How far a quaternion's norm may be from 1.
QUATERNION_TOL = 1e-6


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
class ContactSpec:
    """A contact of a whole-body file: frame, kind, sole points (frame coordinates [m])."""

    name: str
    frame: str
    kind: str
    points: list[list[float]]
    friction: float | None
    path: str


@dataclass(frozen=True)
class PushSpec:
    """An external force [N] (world axes) on a body from ``time`` for ``duration`` [s]."""

    body: str
    force: list[float]
    time: float
    duration: float
    path: str


@dataclass(frozen=True)
class ObstacleSpec:
    """A static obstacle: shape, size [m], position [m] and rotation (3 x 3) in the world."""

    name: str
    shape: str
    size: list[float]
    position: list[float]
    rotation: list[list[float]]
    path: str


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
        pose: joint name -> angle [rad] of the initial configuration (``[robot] pose``).
        contacts: the contacts of a whole-body file (empty otherwise).
        pushes: the pushes of a whole-body file.
        obstacles: the obstacles collision-avoidance tasks may name.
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
    pose: dict[str, float] = field(default_factory=dict)
    contacts: list[ContactSpec] = field(default_factory=list)
    pushes: list[PushSpec] = field(default_factory=list)
    obstacles: list[ObstacleSpec] = field(default_factory=list)

    @property
    def wholebody(self) -> bool:
        """Whether this is a whole-body file (it has contacts)."""
        return bool(self.contacts)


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


_BOUND_FIELDS = ("lower", "upper", "gain")
_TASK_FIELDS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "position": (
        ("frame",),
        ("target", "mask", "axes", "kp", "kd", "trajectory", *_BOUND_FIELDS, "schedule"),
    ),
    "orientation": (
        ("frame",),
        ("target_rpy", "mask", "axes", "kp", "kd", *_BOUND_FIELDS, "schedule"),
    ),
    "pose": (
        ("frame",),
        (
            "target",
            "target_rpy",
            "mask",
            "axes",
            "kp",
            "kd",
            "trajectory",
            *_BOUND_FIELDS,
            "schedule",
        ),
    ),
    "posture": ((), ("target", "kp", "kd", "schedule")),
    "joint": (("joint",), ("target", "kp", "kd", "trajectory", *_BOUND_FIELDS, "schedule")),
    "com": ((), ("target", "mask", "kp", "kd", "trajectory", *_BOUND_FIELDS, "schedule")),
    "joint_limits": ((), ("band", "kp", "kd")),
    "criterion": (("criterion",), ("gain", "frame")),
    "joint_position_limits": ((), ("gain",)),
    "joint_velocity_limits": ((), ("limits",)),
    "joint_acceleration_limits": (("limits",), ()),
    "torque_limits": ((), ("limits",)),
    "collision_avoidance": (("pairs", "d_safe", "d_influence", "gain"), ()),
}

#: Dimension of the target a trajectory drives, per task type.
_TRAJ_DIM = {"position": 3, "pose": 3, "com": 3, "joint": 1}


def _limits(ctx: _Ctx, value: Any, path: str) -> float | list[float]:
    """A limit per joint: one number > 0 for every joint, or an array (``inf``: no limit)."""
    if isinstance(value, list):
        if not value:
            raise ctx.error(path, "must not be empty")
        return [_limits_entry(ctx, x, f"{path}[{i}]") for i, x in enumerate(value)]
    return _limits_entry(ctx, value, path)


def _limits_entry(ctx: _Ctx, value: Any, path: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ctx.error(path, f"must be a number > 0 (inf: no limit), got {value!r}")
    v = float(value)
    if not v > 0:
        raise ctx.error(path, f"must be > 0 (inf: no limit), got {value!r}")
    return v


def _bound(ctx: _Ctx, value: Any, path: str, rows: int) -> list[float]:
    """``lower`` or ``upper``: a number for every row or one per row (``inf`` allowed)."""
    entries = value if isinstance(value, list) else [value] * rows
    if isinstance(value, list) and len(value) != rows:
        raise ctx.error(path, f"must be a number or an array of {rows} numbers (one per row)")
    out = []
    for i, x in enumerate(entries):
        where = f"{path}[{i}]" if isinstance(value, list) else path
        if isinstance(x, bool) or not isinstance(x, int | float) or math.isnan(x):
            raise ctx.error(where, f"must be a number (inf or -inf: open), got {x!r}")
        out.append(float(x))
    return out


def _pairs(ctx: _Ctx, value: Any, path: str) -> list[list[str]]:
    if not isinstance(value, list) or not value:
        raise ctx.error(path, 'must be a non-empty array of pairs ["body", "other body"]')
    out = []
    for i, pair in enumerate(value):
        if not isinstance(pair, list) or len(pair) != 2:
            raise ctx.error(f"{path}[{i}]", 'must be a pair ["body", "other body"]')
        out.append([_string(ctx, x, f"{path}[{i}][{j}]") for j, x in enumerate(pair)])
    return out


def _schedule(ctx: _Ctx, value: Any, path: str) -> dict[str, Any]:
    """An activation schedule: ``{"events": [[t, weight], ...], "ramp": r}``, times rising."""
    sc = _table(ctx, value, path, ("on", "off", "ramp", "times", "weights"))
    ramp = _number(ctx, sc.get("ramp", DEFAULT_RAMP), f"{path}.ramp", non_negative=True)
    if "times" in sc or "weights" in sc:
        for key in ("on", "off"):
            if key in sc:
                raise ctx.error(f"{path}.{key}", "give either on/off or times/weights")
        for key in ("times", "weights"):
            if key not in sc:
                raise ctx.error(f"{path}.{key}", "is required with times/weights")
        times = _vector(ctx, sc["times"], f"{path}.times")
        weights = _vector(ctx, sc["weights"], f"{path}.weights", len(times))
        for i, w in enumerate(weights):
            if w not in (0.0, 1.0):
                raise ctx.error(f"{path}.weights[{i}]", f"must be 0 (off) or 1 (on), got {w:g}")
        events = [[t, w] for t, w in zip(times, weights)]
    else:
        if "on" not in sc:
            raise ctx.error(f"{path}.on", "is required (the time the task is switched on)")
        events = [[_number(ctx, sc["on"], f"{path}.on", non_negative=True), 1.0]]
        if "off" in sc:
            events.append([_number(ctx, sc["off"], f"{path}.off", non_negative=True), 0.0])
    times_path = f"{path}.times" if "times" in sc else f"{path}.off"
    if any(t < 0 for t, _ in events):
        raise ctx.error(times_path, "times must be >= 0")
    if any(b[0] < a[0] + ramp for a, b in itertools.pairwise(events)):
        raise ctx.error(times_path, f"must rise by at least the ramp ({ramp:g} s) each")
    return {"events": events, "ramp": ramp}


def _task(ctx: _Ctx, obj: Any, path: str, index: int) -> TaskSpec:
    all_fields = sorted({"type", "name", *(f for r, o in _TASK_FIELDS.values() for f in r + o)})
    base = _table(ctx, obj, path, all_fields, ("type",))
    kind = _string(ctx, base["type"], f"{path}.type", TASK_TYPES)
    required, optional = _TASK_FIELDS[kind]
    _table(ctx, base, path, ("type", "name", *required, *optional), required)
    name = _string(ctx, base["name"], f"{path}.name") if "name" in base else f"{kind}{index}"
    settings: dict[str, Any] = {}
    bounded = "lower" in base or "upper" in base
    for key in (*required, *optional):
        if key not in base or key in ("trajectory", "lower", "upper"):
            continue
        p = f"{path}.{key}"
        v = base[key]
        if key in ("frame", "joint"):
            settings[key] = _string(ctx, v, p)
        elif key == "axes":
            settings[key] = _string(ctx, v, p, AXES)
        elif key == "criterion":
            settings[key] = _string(ctx, v, p, CRITERIA)
        elif key == "gain" and kind == "joint_position_limits":
            settings[key] = _number(ctx, v, p, positive=True, maximum=1.0)
        elif key == "gain" and kind != "criterion":
            settings[key] = _number(ctx, v, p, positive=True)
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
        elif key == "limits":
            settings[key] = _limits(ctx, v, p)
        elif key == "pairs":
            settings[key] = _pairs(ctx, v, p)
        elif key in ("d_safe", "d_influence"):
            settings[key] = _number(ctx, v, p, non_negative=True, positive=key == "d_influence")
        elif key == "schedule":
            settings[key] = _schedule(ctx, v, p)
    if kind == "collision_avoidance" and settings["d_influence"] <= settings["d_safe"]:
        raise ctx.error(f"{path}.d_influence", "must be larger than d_safe")
    if bounded:
        for key in ("trajectory", "kp", "kd"):
            if key in base:
                raise ctx.error(
                    f"{path}.{key}",
                    "a task with lower/upper bounds has no target motion or gains (its "
                    "approach rate is 'gain' [1/s])",
                )
        mask = settings.get("mask")
        rows = sum(mask) if mask else BOUNDED_ROWS[kind]
        for key in ("lower", "upper"):
            if key in base:
                settings[key] = _bound(ctx, base[key], f"{path}.{key}", rows)
        lo, hi = settings.get("lower"), settings.get("upper")
        if lo is not None and hi is not None:
            for i, (a, b) in enumerate(zip(lo, hi)):
                if a > b:
                    where = f"{path}.upper" + (f"[{i}]" if isinstance(base["upper"], list) else "")
                    raise ctx.error(where, f"lower ({a:g}) is above upper ({b:g}) in row {i}")
    elif "gain" in base and kind in BOUNDED_ROWS:
        raise ctx.error(f"{path}.gain", "is the approach rate of a bound: give lower or upper")
    traj = None
    if "trajectory" in base:
        traj = _trajectory(ctx, base["trajectory"], f"{path}.trajectory", _TRAJ_DIM[kind])
    return TaskSpec(kind, name, settings, traj, path)


def _contact(ctx: _Ctx, obj: Any, path: str, index: int) -> ContactSpec:
    ct = _table(
        ctx, obj, path, ("name", "frame", "kind", "friction", "rectangle", "points"), ("frame",)
    )
    frame = _string(ctx, ct["frame"], f"{path}.frame")
    name = _string(ctx, ct["name"], f"{path}.name") if "name" in ct else f"contact{index}"
    kind = _string(ctx, ct.get("kind", "6d"), f"{path}.kind", CONTACT_KINDS)
    friction = (
        _number(ctx, ct["friction"], f"{path}.friction", positive=True)
        if "friction" in ct
        else None
    )
    if ("rectangle" in ct) == ("points" in ct):
        raise ctx.error(
            path,
            "give the sole as exactly one of rectangle = {half_length, half_width, offset} "
            "or points = [[x, y, z], ...] (frame coordinates [m])",
        )
    if "points" in ct:
        points = [
            _vector(ctx, row, f"{path}.points[{i}]", 3)
            for i, row in enumerate(_list(ctx, ct["points"], f"{path}.points"))
        ]
    else:
        rp = f"{path}.rectangle"
        rect = _table(
            ctx,
            ct["rectangle"],
            rp,
            ("half_length", "half_width", "offset"),
            ("half_length", "half_width"),
        )
        hl = _number(ctx, rect["half_length"], f"{rp}.half_length", positive=True)
        hw = _number(ctx, rect["half_width"], f"{rp}.half_width", positive=True)
        x, y, z = _vector(ctx, rect.get("offset", [0.0, 0.0, 0.0]), f"{rp}.offset", 3)
        # The corners in the order of taskprio.control.wholebody.FOOT_CONTACTS: front left,
        # front right, back right, back left.
        points = [
            [x + hl, y + hw, z],
            [x + hl, y - hw, z],
            [x - hl, y - hw, z],
            [x - hl, y + hw, z],
        ]
    return ContactSpec(name, frame, kind, points, friction, path)


def _list(ctx: _Ctx, value: Any, path: str) -> list[Any]:
    if not isinstance(value, list) or not value:
        raise ctx.error(path, "must be a non-empty array")
    return value


def _push(ctx: _Ctx, obj: Any, path: str) -> PushSpec:
    pt = _table(ctx, obj, path, ("time", "duration", "force", "body"), ("time", "force", "body"))
    return PushSpec(
        _string(ctx, pt["body"], f"{path}.body"),
        _vector(ctx, pt["force"], f"{path}.force", 3),
        _number(ctx, pt["time"], f"{path}.time", non_negative=True),
        _number(ctx, pt.get("duration", 0.1), f"{path}.duration", positive=True),
        path,
    )


def _obstacle(ctx: _Ctx, obj: Any, path: str) -> ObstacleSpec:
    ot = _table(
        ctx,
        obj,
        path,
        ("name", "shape", "size", "position", "rpy", "quaternion"),
        ("name", "shape", "size", "position"),
    )
    name = _string(ctx, ot["name"], f"{path}.name")
    shape = _string(ctx, ot["shape"], f"{path}.shape", tuple(OBSTACLE_SHAPES))
    size = _vector(ctx, ot["size"], f"{path}.size", OBSTACLE_SHAPES[shape])
    for i, x in enumerate(size):
        if x <= 0:
            raise ctx.error(f"{path}.size[{i}]", f"must be > 0, got {x:g}")
    position = _vector(ctx, ot["position"], f"{path}.position", 3)
    if "rpy" in ot and "quaternion" in ot:
        raise ctx.error(f"{path}.quaternion", "give the rotation as rpy or as quaternion, not both")
    if "quaternion" in ot:
        qx, qy, qz, qw = _vector(ctx, ot["quaternion"], f"{path}.quaternion", 4)
        norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        if abs(norm - 1.0) > QUATERNION_TOL:
            raise ctx.error(
                f"{path}.quaternion", f"must be a unit quaternion [x, y, z, w], norm {norm:.9g}"
            )
        rotation = _quaternion_matrix(qx, qy, qz, qw)
    else:
        roll, pitch, yaw = _vector(ctx, ot.get("rpy", [0.0, 0.0, 0.0]), f"{path}.rpy", 3)
        rotation = _rpy_matrix(roll, pitch, yaw)
    return ObstacleSpec(name, shape, size, position, rotation, path)


def _quaternion_matrix(x: float, y: float, z: float, w: float) -> list[list[float]]:
    """The rotation matrix of the unit quaternion w + x i + y j + z k."""
    return [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]


def _rpy_matrix(roll: float, pitch: float, yaw: float) -> list[list[float]]:
    """R = Rz(yaw) Ry(pitch) Rx(roll) (the URDF convention, as ``pin.rpy.rpyToMatrix``)."""
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]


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
        (
            "scenario",
            "robot",
            "controller",
            "simulation",
            "levels",
            "contacts",
            "pushes",
            "obstacles",
            "sweep",
        ),
        ("scenario", "robot", "simulation", "levels"),
    )
    sc = _table(ctx, top["scenario"], "scenario", ("name", "description"), ("name",))
    name = _string(ctx, sc["name"], "scenario.name")
    description = (
        _string(ctx, sc["description"], "scenario.description") if "description" in sc else ""
    )

    rb = _table(ctx, top["robot"], "robot", ("name", "urdf", "mjcf", "floating_base", "q0", "pose"))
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
    pose: dict[str, float] = {}
    if "pose" in rb:
        if q0 is not None:
            raise ctx.error("robot.pose", "give the initial configuration as q0 or pose, not both")
        table = _table(
            ctx,
            rb["pose"],
            "robot.pose",
            list(rb["pose"]) if isinstance(rb["pose"], Mapping) else (),
        )
        pose = {str(k): _number(ctx, v, f"robot.pose.{k}") for k, v in table.items()}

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
            *WHOLEBODY_CONTROLLER,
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

    contacts = [
        _contact(ctx, c, f"contacts[{i}]", i + 1)
        for i, c in enumerate(_array_of_tables(ctx, top, "contacts"))
    ]
    for key in WHOLEBODY_CONTROLLER:
        if key in ct:
            if not contacts:
                raise ctx.error(f"controller.{key}", "applies to whole-body files ([[contacts]])")
            p = f"controller.{key}"
            if key in ("keep_forces_inside", "distribute_forces"):
                controller[key] = _bool(ctx, ct[key], p)
            elif key == "relax_levels":
                n = ct[key]
                if isinstance(n, bool) or not isinstance(n, int) or n < 0:
                    raise ctx.error(p, f"must be an integer >= 0, got {n!r}")
                controller[key] = n
            else:
                controller[key] = _number(ctx, ct[key], p, non_negative=True)
    sm = _table(
        ctx,
        top["simulation"],
        "simulation",
        ("duration", "dt", "plant", "seed", "timestep"),
        ("duration",),
    )
    simulation: dict[str, Any] = {
        "duration": _number(
            ctx, sm["duration"], "simulation.duration", positive=True, maximum=MAX_DURATION
        ),
        "dt": _number(
            ctx,
            sm.get("dt", WHOLEBODY_DT if contacts else DEFAULT_DT),
            "simulation.dt",
            positive=True,
            maximum=1.0,
        ),
        "plant": _string(
            ctx, sm.get("plant", "mujoco" if contacts else "kinematic"), "simulation.plant", PLANTS
        ),
        "seed": 0,
    }
    if "seed" in sm:
        s = sm["seed"]
        if isinstance(s, bool) or not isinstance(s, int) or s < 0:
            raise ctx.error("simulation.seed", f"must be an integer >= 0, got {s!r}")
        simulation["seed"] = s
    if "timestep" in sm:
        if not contacts:
            raise ctx.error("simulation.timestep", "applies to whole-body files ([[contacts]])")
        simulation["timestep"] = _number(
            ctx, sm["timestep"], "simulation.timestep", positive=True, maximum=simulation["dt"]
        )
    elif contacts:
        simulation["timestep"] = min(WHOLEBODY_TIMESTEP, simulation["dt"])
    if contacts:
        _check_wholebody(ctx, robot, controller, simulation, sm, ct)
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
    pushes = [
        _push(ctx, x, f"pushes[{i}]") for i, x in enumerate(_array_of_tables(ctx, top, "pushes"))
    ]
    if pushes and not contacts:
        raise ctx.error("pushes", "pushes act on a whole-body file's robot: add its [[contacts]]")
    obstacles = [
        _obstacle(ctx, x, f"obstacles[{i}]")
        for i, x in enumerate(_array_of_tables(ctx, top, "obstacles"))
    ]
    _check_tasks(ctx, levels, controller, obstacles, bool(contacts))
    return ScenarioSpec(
        name,
        description,
        robot,
        q0,
        controller,
        simulation,
        levels,
        source=file,
        raw=dict(doc),
        pose=pose,
        contacts=contacts,
        pushes=pushes,
        obstacles=obstacles,
    )


def _array_of_tables(ctx: _Ctx, top: Mapping[str, Any], key: str) -> list[Any]:
    value = top.get(key, [])
    if not isinstance(value, list):
        raise ctx.error(key, f"must be an array of [[{key}]] tables")
    return value


def _check_wholebody(
    ctx: _Ctx,
    robot: Mapping[str, Any],
    controller: Mapping[str, Any],
    simulation: Mapping[str, Any],
    sm: Mapping[str, Any],
    ct: Mapping[str, Any],
) -> None:
    """A whole-body file: a floating base, torque level, the MuJoCo plant with the floor."""
    for key in ("velocity_limit", "torque_limits", "compensation"):
        if key in ct:
            raise ctx.error(
                f"controller.{key}",
                "does not apply to a whole-body file (the whole-body controller clips to the "
                "robot's torque limits and compensates the full dynamics)",
            )
    if robot.get("floating_base") is False or "mjcf" in robot:
        raise ctx.error(
            "robot.floating_base",
            "a file with [[contacts]] needs a floating-base robot (a URDF or built-in name)",
        )
    if controller["level"] != "torque":
        raise ctx.error(
            "controller.level", "a whole-body file ([[contacts]]) is controlled at level 'torque'"
        )
    if "plant" in sm and simulation["plant"] != "mujoco":
        raise ctx.error(
            "simulation.plant", "a whole-body file runs on 'mujoco' (the robot on a floor)"
        )


def _check_tasks(
    ctx: _Ctx,
    levels: Sequence[LevelSpec],
    controller: Mapping[str, Any],
    obstacles: Sequence[ObstacleSpec],
    wholebody: bool,
) -> None:
    """What needs the whole file: schedules, bounds beside set-based tasks, obstacle names."""
    names = [o.name for o in obstacles]
    for i, n in enumerate(names):
        if n in names[:i]:
            raise ctx.error(f"obstacles[{i}].name", f"obstacle name {n!r} is used twice")
    tasks = [t for lv in levels for t in lv.tasks]
    bounds = [
        t for t in tasks if t.type in LIMIT_TYPES or "lower" in t.settings or "upper" in t.settings
    ]
    for t in tasks:
        if "schedule" in t.settings and not wholebody:
            raise ctx.error(
                f"{t.path}.schedule",
                "activation schedules apply to whole-body files ([[contacts]])",
            )
        if t.type == "torque_limits" and controller["level"] == "velocity":
            raise ctx.error(
                f"{t.path}.type",
                "torque limits bound the acceleration: controller.level 'acceleration' or 'torque'",
            )
    if bounds and wholebody:
        raise ctx.error(
            f"{bounds[0].path}.type",
            "a whole-body file's levels hold tasks with targets; its contact forces are the "
            "controller's (controller.keep_forces_inside)",
        )
    if bounds:
        for t in tasks:
            if t.type == "joint_limits":
                raise ctx.error(
                    f"{t.path}.type",
                    "the set-based joint_limits task cannot stand beside bounds "
                    f"({bounds[0].path}): use joint_position_limits",
                )
        if controller["method"] != "nakamura" or controller["projector"] != "exact":
            raise ctx.error(
                "controller.method",
                "a file with bounds is solved as a strict hierarchy with inequalities "
                "(method 'nakamura', projector 'exact')",
            )
    if obstacles and not any(t.type == "collision_avoidance" for t in tasks):
        raise ctx.error("obstacles", "no collision_avoidance task names these obstacles")
