r"""Scenario files and the registry of built-in scenarios.

Scenarios share one registry (:func:`builtin_scenarios`):

- **scenario files** (TOML, see :mod:`taskprio.scenarios.schema`): the ``*.toml`` files shipped
  in this package, or any file given by path. :func:`read_scenario` parses (``tomllib`` only:
  files are data, nothing in them is evaluated) and validates; :func:`load_scenario` also
  loads the robot and checks every frame and joint name, so a bad file fails before anything
  runs or is written; :func:`run_spec` builds the Stack, the controller and the plant and
  simulates.
- **case-study files**: a file whose ``[scenario]`` names a ``study`` runs one of the papers'
  experiments (:mod:`taskprio.scenarios.studies`) with its settings; every built-in case
  study is shipped this way.
- **case studies in code**: Python functions returning a :class:`RunResult`, added with
  :func:`register_case` under a name, a one-line description, a robot and a run function.

:func:`scenario_from_document` builds an entry from a parsed (possibly edited) file: what a
sweep's runs do. Every entry runs through the same :class:`RunOptions` (duration, dt,
method, inverse, plant, seed overrides and a progress callback) and returns a
:class:`RunResult`.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from taskprio.errors import SimulationDiverged, TaskprioError, UnknownNameError
from taskprio.robot import Robot
from taskprio.scenarios.schema import (
    INVERSES,
    MAX_FILE_BYTES,
    METHODS,
    PLANTS,
    ScenarioError,
    ScenarioSpec,
    TaskSpec,
    validate,
)
from taskprio.sim.base import ControlOutput
from taskprio.sim.trajectory import Trajectory

Array = NDArray[np.float64]

__all__ = [
    "RunOptions",
    "RunResult",
    "Scenario",
    "builtin_scenarios",
    "find_scenario",
    "load_scenario",
    "read_scenario",
    "register_case",
    "run_spec",
]


# ----------------------------------------------------------------------------- options
@dataclass(frozen=True)
class RunOptions:
    """Overrides of a scenario's settings (None keeps the scenario's own value).

    Attributes:
        duration: simulated time [s].
        dt: control period [s].
        method: ``nakamura`` or ``chiaverini`` (or the case study's own choices).
        inverse: ``pinv``, ``dls``, ``variable_damping`` or ``low_isotropic``.
        plant: ``kinematic``, ``rigid_body`` or ``mujoco``.
        seed: seed of the scenario's random draws.
        progress: called as ``progress(t, duration)`` after simulated ticks, when the
            scenario supports it.
    """

    duration: float | None = None
    dt: float | None = None
    method: str | None = None
    inverse: str | None = None
    plant: str | None = None
    seed: int | None = None
    progress: Callable[[float, float], None] | None = None


@dataclass
class RunResult:
    """What a scenario run gives the CLI and the report.

    Attributes:
        trajectory: the recorded run (``partial`` if it was interrupted or diverged).
        robot: the robot (model and visual geometry) for figures and the 3-D replay.
        extra: the scenario's own metrics (kept under ``extra`` in ``metrics.json``).
        settings: the settings shown in the report.
    """

    trajectory: Trajectory
    robot: Robot
    extra: dict[str, Any] = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)


RunFunction = Callable[[RunOptions], RunResult]


@dataclass(frozen=True)
class Scenario:
    """An entry of the registry.

    Attributes:
        name: the name ``taskprio run`` takes.
        description: one line for ``taskprio list``.
        robot: the robot's name.
        run: the function that runs it.
        options: which :class:`RunOptions` fields it honours.
        choices: allowed values of the choice options it honours (by option name).
        source: the scenario file, for file scenarios.
        kind: the kind of experiment: ``fixed-base``, ``whole-body`` or ``underwater``.
        level: the control level: ``velocity``, ``acceleration`` or ``torque``.
        study: the case study a case-study file runs (:mod:`taskprio.scenarios.studies`).
    """

    name: str
    description: str
    robot: str
    run: RunFunction
    options: frozenset[str] = frozenset({"duration", "dt"})
    choices: Mapping[str, Sequence[str]] = field(default_factory=dict)
    source: str = ""
    kind: str = "fixed-base"
    level: str = "velocity"
    study: str = ""

    def check_options(self, opts: RunOptions) -> None:
        """Raise a :class:`TaskprioError` for an option this scenario does not take."""
        for key in ("duration", "dt", "method", "inverse", "plant", "seed"):
            value = getattr(opts, key)
            if value is None:
                continue
            if key not in self.options:
                takes = ", ".join(f"--{o}" for o in sorted(self.options)) or "none"
                raise TaskprioError(
                    f"scenario {self.name!r} does not take --{key}; it takes: {takes}"
                )
            allowed = self.choices.get(key)
            if allowed is not None and value not in allowed:
                raise TaskprioError(
                    f"scenario {self.name!r}: --{key} {value!r} is not allowed; "
                    f"allowed values are: {', '.join(allowed)}"
                )
        for key in ("duration", "dt"):
            value = getattr(opts, key)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise TaskprioError(f"--{key} must be a finite number > 0, got {value!r}")


_CASES: dict[str, Scenario] = {}


def register_case(
    name: str,
    description: str,
    robot: str,
    run: RunFunction,
    *,
    options: Sequence[str] = ("duration", "dt"),
    choices: Mapping[str, Sequence[str]] | None = None,
) -> Scenario:
    """Add a case study to the registry (a later registration of a name replaces it).

    Args:
        name: the name ``taskprio run`` takes (lowercase, digits and dashes).
        description: one line.
        robot: the robot's name.
        run: ``run(options) -> RunResult``.
        options: the :class:`RunOptions` fields it honours.
        choices: allowed values of its choice options.
    """
    if not re.fullmatch(r"[a-z0-9][a-z0-9-]*", name):
        raise TaskprioError(f"scenario name {name!r} must be lowercase letters, digits, dashes")
    entry = Scenario(name, description, robot, run, frozenset(options), dict(choices or {}))
    _CASES[name] = entry
    return entry


# ----------------------------------------------------------------------------- reading
def line_locator(text: str) -> Callable[[str], int | None]:
    """Map a field path (``levels[0].tasks[1].frame``) to its line in a TOML text."""
    header = re.compile(r"^\s*(\[\[?)\s*([A-Za-z0-9_.\-\s\"']+?)\s*\]\]?\s*(#.*)?$")
    key_re = re.compile(r"^\s*([A-Za-z0-9_\-]+)\s*=")
    lines: dict[str, int] = {}
    counts: dict[str, int] = {}
    current = ""
    for n, raw in enumerate(text.splitlines(), start=1):
        m = header.match(raw)
        if m:
            parts = [p.strip().strip("\"'") for p in m.group(2).split(".")]
            dotted = ".".join(parts)
            if m.group(1) == "[[":
                counts[dotted] = counts.get(dotted, -1) + 1
                for k in list(counts):
                    if k.startswith(dotted + "."):
                        del counts[k]
            path = ""
            for i in range(len(parts)):
                prefix = ".".join(parts[: i + 1])
                path = f"{path}.{parts[i]}" if path else parts[i]
                if prefix in counts:
                    path += f"[{counts[prefix]}]"
            current = path
            lines.setdefault(current, n)
            continue
        key = key_re.match(raw)
        if key:
            lines.setdefault(f"{current}.{key.group(1)}" if current else key.group(1), n)

    def locate(path: str) -> int | None:
        p = path
        while p:
            if p in lines:
                return lines[p]
            cut = max(p.rfind("."), p.rfind("["))
            p = p[:cut] if cut > 0 else ""
        return None

    return locate


def read_text(path: str | Path) -> str:
    """The text of a scenario file.

    Raises:
        ScenarioError: unreadable, larger than :data:`MAX_FILE_BYTES`, or not UTF-8.
    """
    p = Path(path)
    name = str(p)
    try:
        size = p.stat().st_size
        if size > MAX_FILE_BYTES:
            raise ScenarioError(
                "",
                f"file is {size} bytes; scenario files are limited to {MAX_FILE_BYTES} bytes",
                file=name,
            )
        return p.read_bytes().decode("utf-8")
    except UnicodeDecodeError as e:
        raise ScenarioError("", f"not UTF-8 text: {e}", file=name) from e
    except OSError as e:
        raise ScenarioError("", f"cannot read the scenario file: {e.strerror}", file=name) from e


def read_scenario(path: str | Path) -> ScenarioSpec:
    """Read and validate a scenario file (no robot loaded yet).

    Raises:
        ScenarioError: unreadable, too large, not TOML, or not following the schema; the
            message names the file, the line and the field.
    """
    p = Path(path)
    return parse_scenario(read_text(p), file=str(p), base_dir=p.resolve().parent)


def parse_scenario(
    text: str, *, file: str = "<scenario>", base_dir: Path | None = None
) -> ScenarioSpec:
    """Parse and validate scenario TOML text; ``base_dir`` anchors a relative URDF path."""
    doc, locate = parse_document(text, file=file)
    head = doc.get("scenario")
    if isinstance(head, Mapping) and "study" in head:
        raise ScenarioError(
            "scenario.study",
            "this is a case-study file, which has no task levels; read it with file_scenario "
            "(or run it: taskprio run FILE)",
            file=file,
            line=locate("scenario.study"),
        )
    spec = validate(doc, file=file, locate=locate)
    _resolve_robot(spec, base_dir, file, locate)
    return replace(spec, raw={**spec.raw, "_locate": locate})


#: Suffixes of the robot files a scenario may name, by [robot] key.
ROBOT_FILE_SUFFIXES = {"urdf": (".urdf",), "mjcf": (".xml", ".mjcf")}


def _resolve_robot_file(
    key: str, given: str, base_dir: Path | None, file: str, locate: Callable[[str], int | None]
) -> Path:
    """A robot file's path, relative to the scenario's folder and confined to it."""
    path = f"robot.{key}"
    line = locate(path)
    base = (base_dir or Path.cwd()).resolve()
    target = (base / given).resolve()
    if not target.is_relative_to(base):
        raise ScenarioError(
            path,
            f"{given!r} leaves the scenario's folder; put the robot file in the scenario's "
            "folder (or below it) and give its path relative to the scenario",
            file=file,
            line=line,
        )
    if target.suffix.lower() not in ROBOT_FILE_SUFFIXES[key]:
        suffixes = " or ".join(ROBOT_FILE_SUFFIXES[key])
        raise ScenarioError(path, f"{given!r} is not a {suffixes} file", file=file, line=line)
    if not target.is_file():
        raise ScenarioError(path, f"{given!r} does not exist", file=file, line=line)
    return target


def _resolve_robot(
    spec: ScenarioSpec,
    base_dir: Path | None,
    file: str,
    locate: Callable[[str], int | None] | None,
) -> None:
    """Replace a URDF or MJCF path of ``spec.robot`` by the resolved file."""
    for key in ROBOT_FILE_SUFFIXES:
        if key in spec.robot:
            spec.robot[key] = str(
                _resolve_robot_file(
                    key, spec.robot[key], base_dir, file, locate or (lambda _: None)
                )
            )


def field_error(spec: ScenarioSpec, path: str, problem: str) -> ScenarioError:
    """A :class:`ScenarioError` at field ``path`` of ``spec``'s file, with its line."""
    locate = spec.raw.get("_locate")
    return ScenarioError(
        path, problem, file=spec.source, line=locate(path) if callable(locate) else None
    )


def load_robot(spec: ScenarioSpec) -> Robot:
    """The scenario's robot; an unknown name is a :class:`ScenarioError` listing the names."""
    from taskprio import models

    if "name" in spec.robot:
        try:
            robot = models.load(spec.robot["name"])
        except UnknownNameError as e:
            raise field_error(
                spec,
                "robot.name",
                f"{e.name!r} is not a known robot; robots are: {', '.join(e.valid)}",
            ) from e
        if "floating_base" in spec.robot and spec.robot["floating_base"] != robot.floating_base:
            raise field_error(spec, "robot.floating_base", "can only be set for a URDF robot")
        return robot
    key = "urdf" if "urdf" in spec.robot else "mjcf"
    try:
        if key == "mjcf":
            return Robot.from_mjcf(spec.robot["mjcf"])
        return Robot.from_urdf(
            spec.robot["urdf"],
            floating_base=bool(spec.robot.get("floating_base", False)),
            package_dirs=[str(Path(spec.robot["urdf"]).parent)],
        )
    except TaskprioError as e:
        raise field_error(spec, f"robot.{key}", str(e)) from e


def load_scenario(source: str | Path) -> tuple[ScenarioSpec, Robot]:
    """Read a scenario file, load its robot and check every name against it.

    Nothing is simulated or written. Raises :class:`ScenarioError` on the first problem.
    """
    spec = read_scenario(source)
    robot = load_robot(spec)
    check_against_robot(spec, robot)
    return spec, robot


def check_against_robot(spec: ScenarioSpec, robot: Robot) -> None:
    """Check frames, joints and vector sizes of a scenario against its robot."""
    if spec.q0 is not None:
        if len(spec.q0) != robot.nq:
            raise field_error(
                spec, "robot.q0", f"must have nq = {robot.nq} entries, got {len(spec.q0)}"
            )
        try:
            robot.check_configuration(spec.q0)
        except TaskprioError as e:
            raise field_error(spec, "robot.q0", str(e)) from e
    frames = robot.frame_names
    for level in spec.levels:
        for task in level.tasks:
            frame = task.settings.get("frame")
            if frame is not None and frame not in frames:
                shown = ", ".join(sorted(frames)[:40])
                raise field_error(
                    spec,
                    f"{task.path}.frame",
                    f"frame {frame!r} is not in robot {robot.name!r}; frames are: {shown}",
                )
            joint = task.settings.get("joint")
            if joint is not None and joint not in robot.joint_names:
                raise field_error(
                    spec,
                    f"{task.path}.joint",
                    f"joint {joint!r} is not in robot "
                    f"{robot.name!r}; joints are: "
                    f"{', '.join(robot.joint_names)}",
                )
            target = task.settings.get("target")
            if (
                task.type == "posture"
                and target is not None
                and len(target) not in (robot.nq, robot.nq - (7 if robot.floating_base else 0))
            ):
                raise field_error(spec, f"{task.path}.target", f"must have nq = {robot.nq} entries")
            if (
                task.type == "criterion"
                and task.settings.get("criterion") == "manipulability"
                and "frame" not in task.settings
            ):
                raise field_error(
                    spec, f"{task.path}.frame", "the manipulability criterion needs a frame"
                )
    _check_wholebody(spec, robot)
    _check_bounds(spec, robot)


def _check_wholebody(spec: ScenarioSpec, robot: Robot) -> None:
    """The pose's joints, the contacts' frames and the pushed bodies of a file."""
    for joint in spec.pose:
        if joint not in robot.joint_names:
            raise field_error(
                spec,
                f"robot.pose.{joint}",
                f"joint {joint!r} is not in robot {robot.name!r}; joints are: "
                f"{', '.join(robot.joint_names)}",
            )
    if spec.contacts and not robot.floating_base:
        raise field_error(
            spec, "robot", f"robot {robot.name!r} has a fixed base; contacts need a floating one"
        )
    frames = robot.frame_names
    named = [(f"{c.path}.frame", c.frame) for c in spec.contacts]
    named += [(f"{p.path}.body", p.body) for p in spec.pushes]
    for path, frame in named:
        if frame not in frames:
            shown = ", ".join(sorted(frames)[:40])
            raise field_error(
                spec, path, f"{frame!r} is not a frame of robot {robot.name!r}; frames are: {shown}"
            )


def _check_bounds(spec: ScenarioSpec, robot: Robot) -> None:
    """Build every limit task now (joint counts, pairs), so a bad one fails before running."""
    from taskprio.scenarios.build import build_obstacles, build_task
    from taskprio.scenarios.schema import LIMIT_TYPES

    obstacles = build_obstacles(spec)
    q0 = robot.neutral() if spec.q0 is None else np.asarray(spec.q0, dtype=float)
    for level in spec.levels:
        for task in level.tasks:
            if task.type not in LIMIT_TYPES:
                continue
            if task.type == "collision_avoidance":
                for i, pair in enumerate(task.settings["pairs"]):
                    one = TaskSpec(
                        task.type, task.name, {**task.settings, "pairs": [pair]}, None, task.path
                    )
                    try:
                        build_task(one, robot, q0, obstacles).geometry(robot)
                    except TaskprioError as e:
                        raise field_error(spec, f"{task.path}.pairs[{i}]", str(e)) from e
                continue
            try:
                build_task(task, robot, q0, obstacles)
            except TaskprioError as e:
                key = "limits" if "limits" in task.settings else "type"
                raise field_error(spec, f"{task.path}.{key}", str(e)) from e


# ----------------------------------------------------------------------------- building
class _Named:
    """A controller with the scenario's level names that records the tool path."""

    def __init__(
        self, inner: Any, level_names: list[str], tool: tuple[str, Any] | None, robot: Robot
    ) -> None:
        self.inner = inner
        self.command_kind = inner.command_kind
        self.level_names = level_names
        self.tool = tool
        self.robot = robot

    def __call__(self, t: float, q: Array, v: Array) -> ControlOutput:
        out: ControlOutput = self.inner(t, q, v)
        if self.tool is not None:
            frame, task = self.tool
            out.extras["path_actual"] = self.robot.frame_position(frame)
            target = getattr(task, "target_position", None)
            if target is None:
                target = task.target
            out.extras["path_desired"] = np.array(target, dtype=float)
        return out


def run_spec(spec: ScenarioSpec, robot: Robot, opts: RunOptions | None = None) -> RunResult:
    """Build the Stack, controller and plant of a validated scenario and simulate it."""
    from taskprio.control.clik import CLIK, AccelerationController
    from taskprio.control.osc import TorqueStackController
    from taskprio.scenarios.build import build_stack
    from taskprio.sim.plants import KinematicPlant, make_plant

    o = opts or RunOptions()
    ctrl = dict(spec.controller)
    sim = dict(spec.simulation)
    for key in ("method", "inverse"):
        if getattr(o, key) is not None:
            ctrl[key] = getattr(o, key)
    for key in ("duration", "dt", "plant", "seed"):
        if getattr(o, key) is not None:
            sim[key] = getattr(o, key)
    if ctrl["level"] == "velocity" and sim["plant"] != "kinematic":
        raise field_error(
            spec,
            "simulation.plant",
            f"plant {sim['plant']!r} needs an acceleration-level controller (controller.level)",
        )
    if spec.wholebody:
        from taskprio.scenarios.floating import run_wholebody

        return run_wholebody(spec, robot, ctrl, sim, o)
    stack, q0, built = build_stack(spec, robot, ctrl, sim)
    inner: Any
    if ctrl["level"] == "velocity":
        inner = CLIK(robot, stack, velocity_limit=ctrl.get("velocity_limit"))
        plant: Any = KinematicPlant(robot)
    elif ctrl["level"] == "torque":
        if sim["plant"] == "kinematic":
            raise field_error(spec, "simulation.plant", "a torque command needs a dynamic plant")
        inner = TorqueStackController(
            robot,
            stack,
            torque_limits=None if ctrl.get("torque_limits") == "none" else "model",
            compensation=ctrl.get("compensation", "full"),
        )
        plant = make_plant(robot.copy(), sim["plant"])
    else:
        inner = AccelerationController(robot, stack)
        plant = (
            KinematicPlant(robot, input_kind="acceleration")
            if sim["plant"] == "kinematic"
            else make_plant(robot.copy(), sim["plant"])
        )
    tool = None
    for level, specs in zip(built, spec.levels):
        for task, ts in zip(level, specs.tasks):
            bounded = "lower" in ts.settings or "upper" in ts.settings
            if tool is None and ts.type in ("position", "pose") and not bounded:
                tool = (ts.settings["frame"], task)
    controller = _Named(inner, [lv.name for lv in spec.levels], tool, robot)
    params = (
        {"eps": ctrl["eps"], "lambda_max": ctrl["lambda_max"]}
        if ctrl["inverse"] in ("variable_damping", "low_isotropic")
        else {}
    )
    if ctrl["inverse"] == "dls":
        params = {"damping": ctrl["damping"]}
    meta = {
        "scenario": spec.name,
        "robot": robot.name,
        "method": ctrl["method"],
        "inverse": ctrl["inverse"],
        "inverse_params": params,
        "plant": sim["plant"],
        "joint_names": robot.joint_names,
        "seed": sim["seed"],
    }
    traj = simulate_run(robot, controller, q0, sim, plant=plant, progress=o.progress, meta=meta)
    return RunResult(traj, robot, {}, run_settings(spec, ctrl, sim))


def simulate_run(
    robot: Robot,
    controller: Any,
    q0: Array,
    simulation: Mapping[str, Any],
    *,
    plant: Any,
    progress: Callable[[float, float], None] | None,
    meta: dict[str, Any],
) -> Trajectory:
    """:func:`taskprio.sim.simulate` at the file's dt and duration; a divergence's ticks kept.

    A run that diverges returns its partial trajectory (``partial``, ``stop_reason``
    ``diverged: ...``); one that diverges before its first tick raises.
    """
    from taskprio.sim import simulate

    try:
        return simulate(
            robot,
            controller,
            q0,
            dt=simulation["dt"],
            duration=simulation["duration"],
            plant=plant,
            progress=progress,
            meta=meta,
        )
    except SimulationDiverged as e:
        if not isinstance(e.trajectory, Trajectory) or len(e.trajectory) == 0:
            raise
        return e.trajectory


def run_settings(
    spec: ScenarioSpec, controller: Mapping[str, Any], simulation: Mapping[str, Any]
) -> dict[str, Any]:
    """The settings a run's report lists: the file's tables and the effective values."""
    settings = {k: v for k, v in spec.raw.items() if not k.startswith("_")}
    settings["effective"] = {"controller": dict(controller), "simulation": dict(simulation)}
    return settings


# ----------------------------------------------------------------------------- registry
def parse_document(text: str, *, file: str) -> tuple[dict[str, Any], Callable[[str], int | None]]:
    """The parsed TOML of a scenario file's text and its line locator (nothing validated).

    Raises:
        ScenarioError: not valid TOML (with the line), or nested too deep.
    """
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        m = re.search(r"line (\d+)", str(e))
        raise ScenarioError(
            "", f"not valid TOML: {e}", file=file, line=int(m.group(1)) if m else None
        ) from e
    except RecursionError as e:
        raise ScenarioError("", "nesting too deep", file=file) from e
    return doc, line_locator(text)


def scenario_from_document(
    doc: Mapping[str, Any],
    *,
    file: str,
    base_dir: Path,
    locate: Callable[[str], int | None] | None = None,
) -> Scenario:
    """The registry entry of a parsed scenario document, validated (robot not loaded yet).

    The document is validated now; running the entry loads the robot, checks every name
    against it and simulates. A sweep builds its runs this way from the edited document.

    Args:
        doc: the parsed file (``tomllib`` output), possibly edited.
        file: the file name shown in errors and listed as the entry's source.
        base_dir: the folder a robot file (URDF, MJCF) is looked for in.
        locate: ``locate(field_path) -> line or None``.

    Raises:
        ScenarioError: the first field that does not follow the schema.
    """
    head = doc.get("scenario")
    if isinstance(head, Mapping) and "study" in head:
        return _study_scenario(doc, file=file, locate=locate)
    spec = validate(doc, file=file, locate=locate)
    _resolve_robot(spec, base_dir, file, locate)
    spec = replace(spec, raw={**spec.raw, "_locate": locate})

    def run(opts: RunOptions) -> RunResult:
        robot = load_robot(spec)
        check_against_robot(spec, robot)
        return run_spec(spec, robot, opts)

    robot = spec.robot.get("name") or Path(spec.robot.get("urdf") or spec.robot["mjcf"]).stem
    return Scenario(
        spec.name,
        spec.description,
        robot,
        run,
        frozenset({"duration", "dt", "method", "inverse", "plant", "seed"}),
        {"method": METHODS, "inverse": INVERSES, "plant": PLANTS},
        file,
        kind="whole-body" if spec.wholebody else "fixed-base",
        level=spec.controller["level"],
    )


def _study_scenario(
    doc: Mapping[str, Any], *, file: str, locate: Callable[[str], int | None] | None
) -> Scenario:
    """The registry entry of a case-study file (:mod:`taskprio.scenarios.studies`)."""
    from taskprio.scenarios.studies import StudyRun, validate_study

    head = doc["scenario"]

    def error(path: str, problem: str) -> ScenarioError:
        return ScenarioError(path, problem, file=file, line=locate(path) if locate else None)

    name = head.get("name")
    if not isinstance(name, str) or not re.fullmatch(r"[a-z0-9][a-z0-9-]*", name):
        raise error("scenario.name", f"must be lowercase letters, digits and dashes, got {name!r}")
    description = head.get("description", "")
    if not isinstance(description, str):
        raise error("scenario.description", f"must be a string, got {description!r}")
    checked = validate_study(doc, file=file, locate=locate)
    study = checked.study

    def run(opts: RunOptions) -> RunResult:
        values = dict(checked.values)
        for option, path in study.options.items():
            if getattr(opts, option) is not None:
                values[path] = getattr(opts, option)
        traj, extra = study.run(StudyRun(study, checked.robot, values), opts.progress)
        robot = study.model(checked.robot, values)
        traj.meta["scenario"] = name
        traj.meta.setdefault("joint_names", robot.joint_names)
        settings = {k: v for k, v in doc.items() if k != "sweep"}
        settings["effective"] = values
        return RunResult(traj, robot, extra, settings)

    return Scenario(
        name,
        description,
        checked.robot,
        run,
        frozenset(study.options),
        study.choices(),
        file,
        kind=study.kind,
        level=study.level,
        study=study.name,
    )


def file_scenario(path: str | Path) -> Scenario:
    """The registry entry of a scenario file (read and validated; robot not loaded yet).

    Raises:
        ScenarioError: unreadable, too large, not TOML, or not following the schema.
    """
    p = Path(path)
    doc, locate = parse_document(read_text(p), file=str(p))
    return scenario_from_document(doc, file=str(p), base_dir=p.resolve().parent, locate=locate)


def builtin_files() -> list[Path]:
    """The scenario files shipped in the package, sorted by name."""
    root = resources.files("taskprio.scenarios")
    return sorted(Path(str(p)) for p in root.iterdir() if str(p).endswith(".toml"))


def builtin_scenarios() -> dict[str, Scenario]:
    """Every built-in scenario: the shipped files and the case studies registered in code."""
    out: dict[str, Scenario] = {}
    for f in builtin_files():
        s = file_scenario(f)
        out[s.name] = s
    out.update(_CASES)
    return dict(sorted(out.items()))


def find_scenario(name_or_file: str) -> Scenario:
    """A built-in scenario by name, or a scenario file by path (``*.toml``).

    Raises:
        ScenarioError: an invalid file.
        UnknownNameError: neither a built-in name nor an existing file.
    """
    p = Path(name_or_file)
    if name_or_file.endswith(".toml") or p.is_file():
        if not p.is_file():
            raise ScenarioError("", "file does not exist", file=name_or_file)
        entry = file_scenario(p)
        if not entry.study:
            load_scenario(p)  # check every name against the robot before anything runs
        return entry
    scenarios = builtin_scenarios()
    if name_or_file not in scenarios:
        raise UnknownNameError("scenario", name_or_file, scenarios)
    return scenarios[name_or_file]
