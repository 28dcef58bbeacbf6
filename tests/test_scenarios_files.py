"""Scenario files: the built-in ones load and reproduce the case studies; broken and malicious
ones are rejected, located."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from taskprio.cli import main
from taskprio.report.writer import run_metrics
from taskprio.robot import Robot
from taskprio.scenarios.loader import (
    RunOptions,
    builtin_files,
    builtin_scenarios,
    file_scenario,
    find_scenario,
    load_scenario,
    parse_scenario,
    read_scenario,
)
from taskprio.scenarios.schema import ScenarioError
from taskprio.scenarios.studies import STUDIES
from taskprio.sim.trajectory import Trajectory

GOOD = """\
[scenario]
name = "t"

[robot]
name = "planar3"
q0 = [0.5977, 2.2644, -1.2913]

[simulation]
duration = 0.2
dt = 0.01

[[levels]]
  [[levels.tasks]]
  type = "position"
  frame = "ee"
  mask = [1, 1, 0]
  [levels.tasks.trajectory]
  type = "circle"
  radius = 0.1
  period = 2.0

[[levels]]
  [[levels.tasks]]
  type = "posture"
"""


def write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def line_of(text: str, needle: str) -> int:
    return next(i for i, ln in enumerate(text.splitlines(), 1) if needle in ln)


def test_builtin_files_are_shipped_and_load() -> None:
    files = builtin_files()
    assert len(files) >= 3
    for f in files:
        entry = file_scenario(f)
        assert entry.name == f.stem
        assert entry.description
        if not entry.study:
            spec, robot = load_scenario(f)
            assert spec.name == entry.name and robot.nq > 0


def test_every_builtin_scenario_is_a_file_and_every_study_has_one() -> None:
    scenarios = builtin_scenarios()
    assert all(Path(s.source).is_file() for s in scenarios.values())
    assert {s.study for s in scenarios.values()} - {""} == set(STUDIES)
    kinds = {(s.kind, s.level) for s in scenarios.values()}
    assert {("whole-body", "torque"), ("underwater", "torque"), ("fixed-base", "torque")} <= kinds


def _builtin(name: str) -> Path:
    return next(f for f in builtin_files() if f.stem == name)


def _comparable(traj: Trajectory, robot: Robot, extra: dict[str, Any]) -> dict[str, Any]:
    """The metrics of a run without the timings (which differ from one run to the next) and
    the labels the registry adds (robot, method, inverse, plant)."""
    m = run_metrics(traj, robot, scenario="x", wall_time_s=None, extra=extra)
    for key in ("controller_us", "robot", "method", "inverse", "plant"):
        m.pop(key)
    m["extra"] = {k: v for k, v in m["extra"].items() if "_us" not in k}
    return m


def _direct_planar() -> tuple[Trajectory, dict[str, Any]]:
    from taskprio.scenarios import kinematic_cases as kc

    return kc.planar_singularity("chiaverini", "variable_damping", duration=0.6, dt=0.005)


def _direct_nakamura() -> tuple[Trajectory, dict[str, Any]]:
    from taskprio.scenarios import torque_cases as tc

    return tc.nakamura_torque(0.3, law="singularity_robust", dt=2e-3)


def _direct_mismatch() -> tuple[Trajectory, dict[str, Any]]:
    from taskprio.underwater import scenarios as us
    from taskprio.underwater.mismatch import DEFAULT_MODEL_ERROR

    return us.vms_inspection(duration=0.3, model_error=DEFAULT_MODEL_ERROR)


def _direct_push() -> tuple[Trajectory, dict[str, Any]]:
    from taskprio.scenarios import wholebody_cases as wc

    return wc.push_recovery("g1", 0.1, push_time=0.02, push_duration=0.05)


#: (built-in file, options of the file run, edit of the file's text, the case called directly)
EQUAL = [
    (
        "planar-singularity",
        RunOptions(duration=0.6, method="chiaverini", inverse="variable_damping"),
        None,
        _direct_planar,
    ),
    (
        "nakamura-torque",
        RunOptions(duration=0.3, method="singularity_robust"),
        None,
        _direct_nakamura,
    ),
    ("underwater-vms-mismatch", RunOptions(duration=0.3), None, _direct_mismatch),
    (
        "g1-push",
        RunOptions(duration=0.1),
        ("time = 2.0 ", "time = 0.02 ", "duration = 0.1 ", "duration = 0.05 "),
        _direct_push,
    ),
]


@pytest.mark.parametrize(("name", "opts", "edit", "direct"), EQUAL, ids=[e[0] for e in EQUAL])
def test_a_case_file_reproduces_the_case_study_exactly(
    tmp_path: Path,
    name: str,
    opts: RunOptions,
    edit: tuple[str, ...] | None,
    direct: Callable[[], tuple[Trajectory, dict[str, Any]]],
) -> None:
    path = _builtin(name)
    if edit is not None:
        text = path.read_text(encoding="utf-8")
        for old, new in zip(edit[::2], edit[1::2]):
            assert old in text
            text = text.replace(old, new, 1)
        path = write(tmp_path, text)
    result = find_scenario(str(path)).run(opts)
    traj, extra = direct()
    assert len(result.trajectory) == len(traj) > 1
    assert result.trajectory.meta["scenario"] == name
    assert _comparable(result.trajectory, result.robot, result.extra) == _comparable(
        traj, result.robot, extra
    )
    # The figures are drawn from these arrays: equal arrays, equal figures.
    for name in ("t", "q", "v", "command", "level_error", "sigma_min", "damping"):
        assert np.array_equal(getattr(result.trajectory, name), getattr(traj, name), equal_nan=True)


def test_the_docs_list_every_field_of_every_study() -> None:
    text = (Path(__file__).parents[1] / "docs" / "scenarios.md").read_text(encoding="utf-8")
    for study in STUDIES.values():
        head = f"### `{study.name}` ({study.kind}, {study.level})"
        assert head in text
        section = text.split(head, 1)[1].split("\n#", 1)[0]
        for f in study.fields:
            assert f"| `{f.path}` |" in section, (study.name, f.path)


def test_a_file_setting_reaches_the_case(tmp_path: Path) -> None:
    text = _builtin("planar-singularity").read_text(encoding="utf-8")
    opts = RunOptions(duration=0.6, inverse="variable_damping")
    runs = []
    for eps in ("0.05", "0.3"):
        path = write(tmp_path, text.replace("eps = 0.05 ", f"eps = {eps} ", 1), f"e{eps}.toml")
        runs.append(find_scenario(str(path)).run(opts).trajectory)
    assert runs[0].meta["inverse_params"]["eps"] == 0.05
    assert runs[1].meta["inverse_params"]["eps"] == 0.3
    assert runs[0].damping.max() < runs[1].damping.max()


STUDY_BROKEN = [
    ("planar-singularity", "eps = 0.05 ", "eps = -1.0 ", "controller.eps", "must be > 0", "eps ="),
    (
        "planar-singularity",
        "dt = 0.005 ",
        "dtt = 0.005 ",
        "simulation.dtt",
        "fields of [simulation]",
        "dtt =",
    ),
    (
        "planar-singularity",
        'name = "planar3"',
        'name = "panda"',
        "robot.name",
        "allowed: planar3",
        'name = "panda"',
    ),
    (
        "planar-singularity",
        'study = "planar_singularity"',
        'study = "nope"',
        "scenario.study",
        "studies are:",
        "study =",
    ),
    (
        "nakamura-torque",
        'level = "torque"',
        'level = "velocity"',
        "controller.level",
        "runs at level 'torque'",
        "level =",
    ),
    (
        "underwater-vms",
        "velocity = [0.0, 0.3, 0.0]",
        "velocity = [0.0, 0.3]",
        "current.velocity",
        "3 numbers",
        "velocity =",
    ),
    (
        "underwater-vms-mismatch",
        "added_mass = 0.2 ",
        "added_mass = -1.5 ",
        "mismatch.added_mass",
        "fraction > -1",
        "added_mass =",
    ),
    (
        "underwater-snake",
        "[simulation]",
        "[push]\ntime = 1.0\n[simulation]",
        "push",
        "its tables are",
        "[push]",
    ),
    (
        "talos-push",
        "floating_base = true",
        "floating_base = false",
        "robot.floating_base",
        "floating base",
        "floating_base =",
    ),
    (
        "talos-push",
        "direction = [1.0, 0.0, 0.0]",
        'direction = "x"',
        "push.direction",
        "3 numbers",
        "direction =",
    ),
]


@pytest.mark.parametrize(
    ("name", "old", "new", "field", "words", "at"), STUDY_BROKEN, ids=[b[3] for b in STUDY_BROKEN]
)
def test_broken_case_files_name_the_field_and_line(
    tmp_path: Path, name: str, old: str, new: str, field: str, words: str, at: str
) -> None:
    text = _builtin(name).read_text(encoding="utf-8")
    assert old in text
    text = text.replace(old, new, 1)
    path = write(tmp_path, text)
    with pytest.raises(ScenarioError) as info:
        find_scenario(str(path))
    e = info.value
    assert e.field == field
    assert words in str(e)
    assert e.line == line_of(text, at)
    assert str(path) in str(e)


def test_a_case_file_is_not_a_task_file() -> None:
    with pytest.raises(ScenarioError, match="case-study file") as info:
        read_scenario(_builtin("talos-push"))
    assert info.value.field == "scenario.study"


def test_a_good_file_loads(tmp_path: Path) -> None:
    spec, robot = load_scenario(write(tmp_path, GOOD))
    assert [lv.name for lv in spec.levels] == ["position1", "posture2"]
    assert spec.levels[0].tasks[0].trajectory is not None
    assert robot.name == "planar3"


# Each case: (replace this, by this, field named in the error, words the message must have,
# the line holding this text).
BROKEN = [
    (
        "dt = 0.01",
        "dt = 0.01\nspeed = 3",
        "simulation.speed",
        "unknown field; fields of 'simulation' are: duration, dt, plant, seed",
        "speed = 3",
    ),
    (
        "duration = 0.2",
        'duration = "long"',
        "simulation.duration",
        "must be a number",
        "duration =",
    ),
    (
        "radius = 0.1",
        "radius = nan",
        "levels[0].tasks[0].trajectory.radius",
        "must be a finite number",
        "radius = nan",
    ),
    (
        "radius = 0.1",
        "radius = inf",
        "levels[0].tasks[0].trajectory.radius",
        "must be a finite number",
        "radius = inf",
    ),
    (
        'frame = "ee"',
        'frame = "hand"',
        "levels[0].tasks[0].frame",
        "frame 'hand' is not in robot 'planar3'; frames are:",
        'frame = "hand"',
    ),
    (
        'type = "position"',
        'type = "positoin"',
        "levels[0].tasks[0].type",
        "allowed values are: position, orientation, pose",
        'type = "positoin"',
    ),
    (
        'type = "circle"',
        'type = "spiral"',
        "levels[0].tasks[0].trajectory.type",
        "allowed values are: constant, linear, circle, figure_eight, waypoints",
        "spiral",
    ),
    (
        "mask = [1, 1, 0]",
        "mask = [1, 2, 0]",
        "levels[0].tasks[0].mask[1]",
        "must be 0, 1",
        "mask =",
    ),
    (
        'name = "planar3"',
        "name = \"__import__('os').system('true')\"",
        "robot.name",
        "is not a known robot; robots are:",
        "__import__",
    ),
    (
        "q0 = [0.5977, 2.2644, -1.2913]",
        "q0 = [0.1, 0.2]",
        "robot.q0",
        "must have nq = 3 entries",
        "q0 =",
    ),
    (
        "[simulation]",
        '[simulation]\nplant = "rigid_body"',
        "simulation.plant",
        "needs controller.level = 'acceleration'",
        "plant =",
    ),
]


@pytest.mark.parametrize(("old", "new", "field", "words", "at"), BROKEN, ids=[b[2] for b in BROKEN])
def test_broken_files_name_field_values_file_and_line(
    tmp_path: Path, old: str, new: str, field: str, words: str, at: str
) -> None:
    text = GOOD.replace(old, new, 1)
    path = write(tmp_path, text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    e = info.value
    assert e.field == field
    assert words in str(e)
    assert e.line == line_of(text, at)
    assert str(path) in str(e) and f"line {e.line}" in str(e)


def test_invalid_toml_gives_the_line(tmp_path: Path) -> None:
    text = GOOD.replace("dt = 0.01", "dt = = 0.01")
    with pytest.raises(ScenarioError, match="not valid TOML") as info:
        read_scenario(write(tmp_path, text))
    assert info.value.line == line_of(text, "dt = =")


def test_a_large_file_is_refused_before_parsing(tmp_path: Path) -> None:
    p = write(tmp_path, "a = [" + "[" * 5_000_000 + "]" * 5_000_000 + "]\n")
    with pytest.raises(ScenarioError, match="limited to 1000000 bytes"):
        read_scenario(p)


def test_deep_nesting_is_an_error_not_a_crash(tmp_path: Path) -> None:
    p = write(tmp_path, "a = " + "[" * 100_000 + "]" * 100_000 + "\n")
    with pytest.raises(ScenarioError):
        read_scenario(p)


def test_urdf_path_may_not_escape_the_scenario_folder(tmp_path: Path) -> None:
    (tmp_path / "outside.urdf").write_text("<robot name='x'/>")
    sub = tmp_path / "sc"
    sub.mkdir()
    text = GOOD.replace('name = "planar3"', 'urdf = "../outside.urdf"')
    with pytest.raises(ScenarioError, match="leaves the scenario's folder") as info:
        read_scenario(write(sub, text))
    assert info.value.field == "robot.urdf"
    assert info.value.line == line_of(text, "urdf =")


def test_urdf_path_is_relative_to_the_scenario_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from taskprio.robot import example_robot_path

    urdf, _ = example_robot_path("ur5")
    sub = tmp_path / "sc"
    sub.mkdir()
    (sub / "arm.urdf").write_text(urdf.read_text())
    text = GOOD.replace('name = "planar3"', 'urdf = "arm.urdf"')
    monkeypatch.chdir(tmp_path)  # the current folder must not matter
    spec = read_scenario(write(sub, text))
    assert Path(spec.robot["urdf"]) == (sub / "arm.urdf").resolve()


def test_strings_are_never_evaluated() -> None:
    text = GOOD.replace('name = "t"', 'name = "${HOME} $(touch /tmp/x) {{7*7}}"')
    spec = parse_scenario(text)
    assert spec.name == "${HOME} $(touch /tmp/x) {{7*7}}"


def test_cli_writes_nothing_for_an_invalid_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write(tmp_path, GOOD.replace('frame = "ee"', 'frame = "hand"'))
    out = tmp_path / "out"
    assert main(["run", str(path), "--out", str(out)]) == 1  # bad input
    assert not out.exists()
    err = capsys.readouterr().err
    assert "levels[0].tasks[0].frame" in err and "line" in err


MJCF_ARM = """
<mujoco model="arm2">
  <worldbody>
    <body name="upper">
      <joint name="shoulder" type="hinge" axis="0 0 1"/>
      <geom type="capsule" fromto="0 0 0 0.5 0 0" size="0.02" mass="1"/>
      <body name="fore" pos="0.5 0 0">
        <joint name="elbow" type="hinge" axis="0 0 1"/>
        <geom type="capsule" fromto="0 0 0 0.4 0 0" size="0.02" mass="1"/>
        <site name="tip" pos="0.4 0 0"/>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def test_an_mjcf_robot_beside_the_scenario_runs(tmp_path: Path) -> None:
    (tmp_path / "arm2.xml").write_text(MJCF_ARM)
    text = (
        GOOD.replace('name = "planar3"', 'mjcf = "arm2.xml"')
        .replace("q0 = [0.5977, 2.2644, -1.2913]", "q0 = [0.3, 0.9]")
        .replace('frame = "ee"', 'frame = "tip"')
    )
    result = find_scenario(str(write(tmp_path, text))).run(RunOptions())
    assert result.robot.nq == 2 and len(result.trajectory) > 1
    assert result.trajectory.level_error[-1, 0] < result.trajectory.level_error[0, 0] + 1e-9


@pytest.mark.parametrize("given", ["../arm2.xml", "/etc/passwd.xml"])
def test_an_mjcf_path_is_confined_to_the_scenario_folder(tmp_path: Path, given: str) -> None:
    (tmp_path / "arm2.xml").write_text(MJCF_ARM)
    sub = tmp_path / "sc"
    sub.mkdir()
    text = GOOD.replace('name = "planar3"', f'mjcf = "{given}"')
    with pytest.raises(ScenarioError, match="leaves the scenario's folder") as info:
        read_scenario(write(sub, text))
    assert info.value.field == "robot.mjcf" and info.value.line == line_of(text, "mjcf =")


TORQUE = GOOD.replace("[simulation]", '[controller]\nlevel = "torque"\n\n[simulation]').replace(
    "dt = 0.01", 'dt = 0.002\nplant = "rigid_body"'
)


def test_a_torque_level_file_runs_on_the_rigid_body_plant(tmp_path: Path) -> None:
    result = find_scenario(str(write(tmp_path, TORQUE))).run(RunOptions())
    m = run_metrics(result.trajectory, result.robot, scenario="t", wall_time_s=None)
    assert m["command_kind"] == "torque" and m["plant"] == "rigid_body"
    assert m["peak_torque"] is not None and m["peak_torque"] > 0
    assert not m["partial"]


@pytest.mark.parametrize(
    ("old", "new", "field", "words", "at"),
    [
        (
            'plant = "rigid_body"',
            'plant = "kinematic"',
            "simulation.plant",
            "dynamic plant",
            "plant =",
        ),
        (
            'level = "torque"',
            'level = "torque"\ncompensation = "none"',
            "controller.compensation",
            "full, gravity",
            "compensation =",
        ),
        (
            'level = "torque"',
            'level = "acceleration"\ntorque_limits = "model"',
            "controller.torque_limits",
            "torque' only",
            "torque_limits =",
        ),
    ],
)
def test_broken_torque_files_are_located(
    tmp_path: Path, old: str, new: str, field: str, words: str, at: str
) -> None:
    text = TORQUE.replace(old, new, 1)
    with pytest.raises(ScenarioError) as info:
        read_scenario(write(tmp_path, text))
    assert info.value.field == field and words in str(info.value)
    assert info.value.line == line_of(text, at)


# ----------------------------------------------------------------------------- one run, one folder
def test_run_to_folder_writes_one_run_with_located_overrides(tmp_path: Path) -> None:
    import json

    from taskprio.errors import TaskprioError
    from taskprio.scenarios import run_to_folder

    path = write(tmp_path, GOOD)
    out = tmp_path / "out"
    run = run_to_folder(path, out, overrides={"simulation.duration": 0.1})
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics == json.loads(json.dumps(run.metrics)) and not run.partial
    assert metrics["simulated_time"] == pytest.approx(0.1, abs=0.0101)
    # The same run as taskprio's loader gives it, file edited by hand.
    edited = write(tmp_path, GOOD.replace("duration = 0.2", "duration = 0.1"), "e.toml")
    direct = file_scenario(edited).run(RunOptions())
    assert np.array_equal(direct.trajectory.q, run.result.trajectory.q)
    # The folder's rules: an earlier run only with force; foreign files never.
    with pytest.raises(TaskprioError, match="earlier taskprio run"):
        run_to_folder(path, out)
    run_to_folder(path, out, overrides={"simulation.duration": 0.05}, force=True)
    (out / "mine.txt").write_text("x")
    with pytest.raises(TaskprioError, match="did not write"):
        run_to_folder(path, out, force=True)
    assert (out / "mine.txt").read_text() == "x"
    # An override is checked and located like a value of the file.
    with pytest.raises(ScenarioError) as info:
        run_to_folder(path, tmp_path / "bad", overrides={"simulation.dt": -1.0})
    line = next(i for i, ln in enumerate(GOOD.splitlines(), 1) if ln.startswith("dt ="))
    assert info.value.field == "simulation.dt" and info.value.line == line
    assert not (tmp_path / "bad").exists()
    with pytest.raises(TaskprioError, match="is not a table"):
        run_to_folder(path, tmp_path / "bad", overrides={"simulation.dt.x": 1.0})


def test_run_to_folder_takes_a_document_and_refuses_overrides_without_a_file(
    tmp_path: Path,
) -> None:
    import tomllib

    from taskprio.errors import TaskprioError
    from taskprio.scenarios import run_to_folder, scenario_for
    from taskprio.scenarios.loader import Scenario

    doc = tomllib.loads(GOOD)
    run = run_to_folder(doc, tmp_path / "doc", overrides={"simulation.duration": 0.05})
    assert run.metrics["simulated_time"] == pytest.approx(0.05, abs=0.0101)
    assert doc["simulation"]["duration"] == 0.2  # the caller's document is not edited
    entry = Scenario("code-case", "", "planar3", lambda o: file_scenario("x").run(o))
    with pytest.raises(TaskprioError, match="defined in code"):
        scenario_for(entry, overrides={"simulation.duration": 1.0})


# ----------------------------------------------------------------------------- whole body
def _talos_file() -> str:
    from taskprio.scenarios.wholebody_cases import HUMANOIDS

    pose = "\n".join(f"{j} = {a!r}" for j, a in HUMANOIDS["talos"].pose.items())
    return f"""\
[scenario]
name = "talos-file"

[robot]
name = "talos"
floating_base = true
[robot.pose]
{pose}

[controller]
level = "torque"

[simulation]
duration = 0.2
dt = 0.002

[[contacts]]
name = "left_foot"
frame = "left_sole_link"
rectangle = {{ half_length = 0.105, half_width = 0.069, offset = [-0.005, 0.0, 0.0] }}

[[contacts]]
name = "right_foot"
frame = "right_sole_link"
rectangle = {{ half_length = 0.105, half_width = 0.069, offset = [-0.005, 0.0, 0.0] }}

[[pushes]]
time = 0.1
duration = 0.05
force = [60.0, 20.0, 0.0]
body = "base_link"

[[levels]]
  [[levels.tasks]]
  type = "joint_limits"
  name = "joint_limits"
[[levels]]
  [[levels.tasks]]
  type = "com"
  name = "com"
  kp = 40.0
  [[levels.tasks]]
  type = "orientation"
  name = "pelvis"
  frame = "base_link"
  kp = 40.0
[[levels]]
  [[levels.tasks]]
  type = "position"
  name = "hand"
  frame = "gripper_left_base_link"
  target = [0.4, 0.3, 0.9]
  kp = 50.0
  schedule = {{ on = 0.04, off = 0.12, ramp = 0.04 }}
[[levels]]
  [[levels.tasks]]
  type = "posture"
  name = "posture"
  kp = 30.0
"""


def _without_timing(m: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in m.items() if k not in ("controller_us", "wall_time_s")}


def test_a_wholebody_file_runs_as_the_python_construction(tmp_path: Path) -> None:
    """Talos on its feet, pushed, a hand task switched on and off: file == Python, tick by tick."""
    from taskprio.control.wholebody import WholeBodyController, foot_contacts
    from taskprio.scenarios.wholebody_cases import HUMANOIDS
    from taskprio.sim import simulate
    from taskprio.sim.mujoco_contact import ContactPlant
    from taskprio.stack import Stack
    from taskprio.tasks import ComTask, JointLimitTask, OrientationTask, PositionTask, PostureTask

    text = _talos_file()
    entry = file_scenario(write(tmp_path, text))
    got = entry.run(RunOptions())
    assert entry.level == "torque" and not got.trajectory.partial

    rb = Robot.from_example_robot_data("talos")
    q0 = rb.neutral()
    for joint, angle in HUMANOIDS["talos"].pose.items():
        q0[rb.joint_q_index(joint)] = angle
    contacts = foot_contacts("talos")
    rb.update(q0)
    q0[2] -= min(float(c.world_points(rb)[:, 2].min()) for c in contacts)
    rb.update(q0)
    stack = Stack(
        [
            [JointLimitTask("joint_limits", rb, band=0.05)],
            [
                ComTask("com", np.array(rb.com), kp=40.0),
                OrientationTask("pelvis", "base_link", rb.frame_rotation("base_link"), kp=40.0),
            ],
            [PositionTask("hand", "gripper_left_base_link", [0.4, 0.3, 0.9], kp=50.0)],
            [PostureTask("posture", q0[7:], kp=30.0)],
        ]
    )
    ctrl = WholeBodyController(rb, stack, contacts, inactive=["hand"])
    ctrl.switch("hand", True, start=0.04, duration=0.04)
    ctrl.switch("hand", False, start=0.12, duration=0.04)
    plant = ContactPlant(rb, contacts, timestep=1e-3)
    plant.apply_force("base_link", [60.0, 20.0, 0.0], 0.1, 0.05)
    traj = simulate(rb, ctrl, q0, dt=0.002, duration=0.2, plant=plant, meta=got.trajectory.meta)

    mine = got.trajectory
    np.testing.assert_allclose(mine.q, traj.q, rtol=0, atol=1e-9)
    np.testing.assert_allclose(mine.tau, traj.tau, rtol=0, atol=1e-6)
    activation = mine.extras["activation"][:, 3]  # the hand: off, ramped on, ramped off
    assert activation[0] == 0.0 and activation.max() == 1.0 and activation[-1] == 0.0
    a = run_metrics(mine, got.robot, scenario="t", wall_time_s=None)
    b = run_metrics(traj, rb, scenario="t", wall_time_s=None)
    assert _without_timing(a).keys() == _without_timing(b).keys()
    for key, value in _without_timing(a).items():
        if isinstance(value, float):
            assert value == pytest.approx(b[key], rel=1e-6, abs=1e-9), key
    # The push moved the robot: the file's push reached the plant.
    assert np.abs(mine.v[-1, :3]).max() > 1e-3


@pytest.mark.parametrize(
    ("edit", "field", "needle"),
    [
        (('name = "talos"', 'name = "talos"\nq0 = [0.0]'), "robot.pose", "q0 or pose"),
        (('level = "torque"', 'level = "acceleration"'), "controller.level", "torque"),
        (
            ('level = "torque"', 'level = "torque"\ncompensation = "full"'),
            "controller.compensation",
            "whole-body",
        ),
        (('frame = "left_sole_link"', 'frame = "left_shoe"'), "contacts[0].frame", "left_shoe"),
        (('body = "base_link"', 'body = "nobody"'), "pushes[0].body", "nobody"),
        (("off = 0.12", "off = 0.05"), "levels[2].tasks[0].schedule.off", "ramp"),
        (
            ('left_sole_link"\n', 'left_sole_link"\npoints = [[0.0, 0.0, 0.0]]\n'),
            "contacts[0]",
            "exactly one",
        ),
        (("force = [60.0, 20.0, 0.0]", "force = [60.0, 20.0]"), "pushes[0].force", "3 entries"),
        (("leg_left_1_joint = ", "leg_left_9_joint = "), "robot.pose.leg_left_9_joint", "joint"),
    ],
)
def test_broken_wholebody_files_are_located(
    tmp_path: Path, edit: tuple[str, str], field: str, needle: str
) -> None:
    text = _talos_file().replace(*edit, 1)
    assert text != _talos_file()
    path = write(tmp_path, text)
    with pytest.raises(ScenarioError) as info:
        find_scenario(str(path)).run(RunOptions(duration=0.002))
    assert info.value.field == field and needle in info.value.problem
    assert info.value.line is not None and info.value.file == str(path)


# ----------------------------------------------------------------------------- bounds
PANDA_BOUNDS = """\
[scenario]
name = "panda-bounds"

[robot]
name = "panda"
q0 = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8, 0.02, 0.02]

[simulation]
duration = 1.0
dt = 0.01

[[levels]]
  [[levels.tasks]]
  type = "joint_position_limits"
  gain = 0.5
  [[levels.tasks]]
  type = "joint_velocity_limits"
  limits = 1.0
[[levels]]
  [[levels.tasks]]
  type = "position"
  name = "box"
  frame = "panda_hand_tcp"
  mask = [0, 0, 1]
  upper = 0.5
  gain = 5.0
[[levels]]
  [[levels.tasks]]
  type = "position"
  name = "reach"
  frame = "panda_hand_tcp"
  target = [0.5, 0.1, 0.7]
  kp = 4.0
[[levels]]
  [[levels.tasks]]
  type = "posture"
  kp = 1.0
"""

PANDA_BALL = """\
[scenario]
name = "panda-ball"

[robot]
name = "panda"
q0 = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8, 0.02, 0.02]

[simulation]
duration = 1.5
dt = 0.005

[[obstacles]]
name = "ball"
shape = "sphere"
size = [0.05]
position = [0.47, 0.0, 0.7]

[[obstacles]]
name = "plate"
shape = "box"
size = [0.3, 0.3, 0.02]
position = [0.3, -0.5, 0.2]
quaternion = [0.0, 0.0, 0.3826834323650898, 0.9238795325112867]

[[levels]]
  [[levels.tasks]]
  type = "collision_avoidance"
  pairs = [["panda_hand", "ball"], ["panda_link7", "plate"]]
  d_safe = 0.03
  d_influence = 0.15
  gain = 0.3
  [[levels.tasks]]
  type = "joint_velocity_limits"
  limits = 0.5
[[levels]]
  [[levels.tasks]]
  type = "position"
  name = "reach"
  frame = "panda_hand_tcp"
  [levels.tasks.trajectory]
  type = "linear"
  end = [0.47, 0.0, 0.95]
  duration = 1.2
[[levels]]
  [[levels.tasks]]
  type = "posture"
  kp = 1.0
"""


def test_limit_and_bound_tasks_of_a_file_are_the_python_ones_and_hold(tmp_path: Path) -> None:
    from taskprio import models
    from taskprio.tasks import Bounded, JointPositionLimits, JointVelocityLimits, PositionTask

    spec, robot = load_scenario(write(tmp_path, PANDA_BOUNDS))
    result = file_scenario(write(tmp_path, PANDA_BOUNDS)).run(RunOptions())
    traj = result.trajectory
    assert not traj.partial and len(traj) == 101
    # The file's tasks are those built by hand, row for row, at random configurations.
    from taskprio.scenarios.build import build_stack

    built = build_stack(spec, robot, spec.controller, spec.simulation)[2]
    hand = models.load("panda")
    by_hand = [
        JointPositionLimits(hand, gain=0.5),
        JointVelocityLimits(hand, limits=1.0),
        Bounded(
            PositionTask("box", "panda_hand_tcp", [0.0, 0.0, 0.0], mask=(0, 0, 1)),
            upper=0.5,
            gain=5.0,
        ),
    ]
    lo, hi = robot.position_limits
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = lo + rng.random(robot.nq) * (hi - lo)
        v = rng.normal(size=robot.nv)
        robot.update(q, v)
        hand.update(q, v)
        for mine, theirs in zip([*built[0], built[1][0]], by_hand):
            for a, b in zip(mine.bounds(robot, dt=0.01), theirs.bounds(hand, dt=0.01)):
                np.testing.assert_array_equal(a, b)
    # Closed loop: the limits and the box are never left; the reach stops at the box.
    assert np.all(traj.q >= lo - 1e-9) and np.all(traj.q <= hi + 1e-9)
    assert np.abs(traj.v).max() <= 1.0 + 1e-9
    z = []
    for q in traj.q:
        hand.update(q)
        z.append(hand.frame_position("panda_hand_tcp")[2])
    assert max(z) <= 0.5 + 1e-6 and z[-1] > 0.49


def test_collision_avoidance_of_a_file_keeps_the_safety_distance(tmp_path: Path) -> None:
    import pinocchio as pin

    from taskprio import models
    from taskprio.tasks import CollisionAvoidance, Obstacle

    path = write(tmp_path, PANDA_BALL)
    spec, _ = load_scenario(path)
    plate = next(o for o in spec.obstacles if o.name == "plate")
    quat = pin.Quaternion(0.9238795325112867, 0.0, 0.0, 0.3826834323650898)  # w, x, y, z
    np.testing.assert_allclose(plate.rotation, quat.toRotationMatrix(), atol=1e-15)
    traj = file_scenario(path).run(RunOptions()).trajectory
    assert not traj.partial
    # The distance, measured by coal on a damper built by hand, never below d_safe.
    robot = models.load("panda")
    ball = Obstacle("ball", "sphere", (0.05,), np.array([0.47, 0.0, 0.7]))
    measure = CollisionAvoidance([("panda_hand", "ball")], 0.03, 0.15, 0.3, obstacles=[ball])
    distances = []
    for q in traj.q:
        robot.update(q)
        measure.bounds(robot, dt=0.005)
        distances.append(min(s.distance for s in measure.states))
    assert min(distances) >= 0.03 - 1e-3
    assert distances[0] > 0.1 and min(distances) < 0.06  # the reach did press towards it


def test_obstacle_rpy_is_pinocchio_s(tmp_path: Path) -> None:
    import pinocchio as pin

    text = PANDA_BALL.replace(
        "quaternion = [0.0, 0.0, 0.3826834323650898, 0.9238795325112867]", "rpy = [0.3, -1.1, 2.0]"
    )
    spec, _ = load_scenario(write(tmp_path, text))
    plate = next(o for o in spec.obstacles if o.name == "plate")
    np.testing.assert_allclose(plate.rotation, pin.rpy.rpyToMatrix(0.3, -1.1, 2.0), atol=1e-15)


@pytest.mark.parametrize(
    ("text", "edit", "field", "needle"),
    [
        (
            PANDA_BOUNDS,
            ('type = "joint_velocity_limits"', 'type = "joint_speed_limits"'),
            "levels[0].tasks[1].type",
            "joint_velocity_limits",
        ),
        (
            PANDA_BOUNDS,
            ("upper = 0.5", "upper = 0.5\n  lower = 0.7"),
            "levels[1].tasks[0].upper",
            "above upper",
        ),
        (
            PANDA_BOUNDS,
            ('frame = "panda_hand_tcp"', 'frame = "panda_paw"'),
            "levels[1].tasks[0].frame",
            "panda_paw",
        ),
        (
            PANDA_BOUNDS,
            ("upper = 0.5", "upper = [0.5, 0.6]"),
            "levels[1].tasks[0].upper",
            "1 numbers",
        ),
        (
            PANDA_BOUNDS,
            ("  gain = 5.0\n", "  gain = 5.0\n  kp = 1.0\n"),
            "levels[1].tasks[0].kp",
            "no target motion",
        ),
        (
            PANDA_BOUNDS,
            ("limits = 1.0", "limits = [1.0, 1.0]"),
            "levels[0].tasks[1].limits",
            "limits",
        ),
        (
            PANDA_BOUNDS,
            ('type = "joint_velocity_limits"\n  limits = 1.0', 'type = "torque_limits"'),
            "levels[0].tasks[1].type",
            "torque limits bound",
        ),
        (
            PANDA_BOUNDS,
            ('type = "joint_velocity_limits"\n  limits = 1.0', 'type = "joint_limits"'),
            "levels[0].tasks[1].type",
            "set-based",
        ),
        (PANDA_BOUNDS, ("gain = 0.5", "gain = 1.5"), "levels[0].tasks[0].gain", "<= 1"),
        (
            PANDA_BALL,
            ('["panda_link7", "plate"]', '["panda_link7", "plank"]'),
            "levels[0].tasks[0].pairs[1]",
            "plank",
        ),
        (
            PANDA_BALL,
            ("d_influence = 0.15", "d_influence = 0.02"),
            "levels[0].tasks[0].d_influence",
            "larger than d_safe",
        ),
        (PANDA_BALL, ("0.9238795325112867]", "0.9]"), "obstacles[1].quaternion", "unit"),
        (PANDA_BALL, ('shape = "box"', 'shape = "cone"'), "obstacles[1].shape", "capsule"),
        (
            PANDA_BALL,
            ("size = [0.3, 0.3, 0.02]", "size = [0.3, 0.3]"),
            "obstacles[1].size",
            "3 entries",
        ),
    ],
)
def test_broken_bound_files_are_located(
    tmp_path: Path, text: str, edit: tuple[str, str], field: str, needle: str
) -> None:
    edited = text.replace(*edit, 1)
    assert edited != text
    path = write(tmp_path, edited)
    with pytest.raises(ScenarioError) as info:
        find_scenario(str(path))
    assert info.value.field == field, info.value
    assert needle in info.value.problem and info.value.line is not None


# ----------------------------------------------------------------------------- underwater
def _fossen_file(
    duration: float = 1.0,
    *,
    study: str = "vehicle_dive",
    name: str = "bluerov2_heavy",
    level: str = "torque",
    weight: bool = True,
) -> str:
    """The BlueROV2 Heavy written out by its coefficients (Wu 2018), as a user would.

    ``weight=False`` leaves the weight out (its default, mass x 9.81 N).
    """
    from taskprio.underwater import vehicles as V

    thrusters = "\n".join(
        f"[[thrusters]]\nname = {t.name!r}\nposition = {t.position.tolist()!r}\n"
        f"direction = {t.direction.tolist()!r}\nmin_thrust = {t.min_thrust!r}\n"
        f"max_thrust = {t.max_thrust!r}\n"
        for t in V.bluerov2_heavy().thrusters
    ).replace("'", '"')
    neg = [-x for x in V.BLUEROV2_ADDED], [-x for x in V.BLUEROV2_LINEAR]
    return f"""\
[scenario]
name = "my-rov"
study = "{study}"

[vehicle]
name = "{name}"
mass = {V.BLUEROV2_MASS!r}
inertia = {list(V.BLUEROV2_INERTIA)!r}
r_g = {list(V.BLUEROV2_RG)!r}
M_A = {neg[0]!r}
D_linear = {neg[1]!r}
D_quadratic = {[-x for x in V.BLUEROV2_QUADRATIC]!r}
{f"weight = {V.BLUEROV2_WEIGHT!r}" if weight else ""}
buoyancy = {V.BLUEROV2_BUOYANCY!r}
r_b = [0.0, 0.0, 0.0]
ellipsoid = {list(V.BLUEROV2_SHAPE.semi_axes)!r}

{thrusters}
[controller]
level = "{level}"

[simulation]
duration = {duration!r}

[current]
velocity = [0.1, -0.05, 0.0]
"""


VMS_STUDIES = [("vms_inspection", "torque"), ("vms_inspection_kinematic", "velocity")]


def _vms_file(study: str, level: str, duration: float = 0.3) -> str:
    """The built-in vehicle-manipulator's hull by its coefficients (weight m x 9.81 N)."""
    return _fossen_file(
        duration, study=study, name="bluerov2_manipulator", level=level, weight=False
    )


def test_a_vehicle_by_its_coefficients_equals_the_python_one_and_dives(tmp_path: Path) -> None:
    from taskprio.scenarios.studies import validate_study
    from taskprio.scenarios.vehicle_files import fossen_from_values
    from taskprio.underwater.current import Current
    from taskprio.underwater.scenarios import vehicle_dive
    from taskprio.underwater.vehicles import bluerov2_heavy

    path = write(tmp_path, _fossen_file())
    import tomllib

    run = validate_study(tomllib.loads(path.read_text()), file=str(path), locate=None)
    water = Current([0.1, -0.05, 0.0])
    mine, theirs = (
        fossen_from_values(run.values["vehicle.fossen"], water),
        bluerov2_heavy(current=water),
    )
    rng = np.random.default_rng(5)
    for _ in range(3):
        q = mine.robot.neutral()
        q[:3] = rng.normal(size=3)
        q[3:7] = rng.normal(size=4)
        q[3:7] /= np.linalg.norm(q[3:7])
        v = rng.normal(size=6)
        mine.robot.update(q, v)
        theirs.robot.update(q, v)
        np.testing.assert_array_equal(mine.robot.mass_matrix, theirs.robot.mass_matrix)
        np.testing.assert_array_equal(mine.robot.nonlinear_effects, theirs.robot.nonlinear_effects)
        np.testing.assert_allclose(mine.thruster_matrix(q), theirs.thruster_matrix(q), atol=1e-15)
    for a, b in zip(mine.links, theirs.links, strict=True):
        for name in ("added_mass", "linear_damping", "quadratic_damping", "center_of_buoyancy"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert a.buoyancy == b.buoyancy and a.shape == b.shape
    assert [(t.min_thrust, t.max_thrust) for t in mine.thrusters] == [
        (t.min_thrust, t.max_thrust) for t in theirs.thrusters
    ]
    # It runs, as the built-in dive does with the same current.
    got = file_scenario(path).run(RunOptions())
    traj, _ = vehicle_dive(duration=1.0, current=(0.1, -0.05, 0.0))
    assert not got.trajectory.partial and len(got.trajectory) == len(traj)
    np.testing.assert_allclose(got.trajectory.q, traj.q, rtol=0, atol=1e-12)
    assert got.trajectory.q[-1, 2] > got.trajectory.q[0, 2]  # it dives (NED: z down)


@pytest.mark.parametrize(
    ("edit", "field", "needle"),
    [
        (("mass = ", "M_RB = [1.0]\nmass = "), "vehicle.M_RB", "M_RB (6 x 6) or as mass"),
        (("r_b = [0.0, 0.0, 0.0]", "r_b = [0.0, 0.0]"), "vehicle.r_b", "3 numbers"),
        (("buoyancy = ", "buoyancy = -"), "vehicle.buoyancy", ">= 0"),
        (("M_A = [", "M_A = [-100.0, "), "vehicle.M_A", "6 numbers"),
        (("M_A = [", "M_A = [-100.0, 0.0, 0.0, 0.0, 0.0, 0.0] # ["), "vehicle", "added_mass"),
        (("min_thrust = -40.0", "min_thrust = 60.0"), "thrusters[0].max_thrust", ">= min_thrust"),
        (
            ('[[thrusters]]\nname = "T1"', '[[thrusters]]\ncolour = "red"\nname = "T1"'),
            "thrusters[0].colour",
            "fields of a thruster",
        ),
        (("ellipsoid = ", "hull = "), "vehicle.hull", "fields of [vehicle] are"),
        (("D_linear = [", "D_linear = [1.0, "), "vehicle.D_linear", "6 numbers"),
        (("D_quadratic = [", "D_quadratic = [nan, "), "vehicle.D_quadratic", "finite"),
        (("inertia = [0.16", "inertia = [-0.16"), "vehicle.inertia", "positive definite"),
        (
            (
                "inertia = [0.16, 0.16, 0.16]",
                "inertia = [[0.16, 0.01, 0], [0, 0.16, 0], [0, 0, 0.16]]",
            ),
            "vehicle.inertia",
            "symmetric",
        ),
        (("r_g = [0.0, 0.0, 0.02]", "r_g = [0.0, 0.02]"), "vehicle.r_g", "3 numbers"),
    ],
)
@pytest.mark.parametrize("study", ["vehicle_dive", "vms_inspection", "vms_inspection_kinematic"])
def test_broken_vehicle_files_are_located(
    tmp_path: Path, study: str, edit: tuple[str, str], field: str, needle: str
) -> None:
    good = _fossen_file() if study == "vehicle_dive" else _vms_file(study, dict(VMS_STUDIES)[study])
    text = good.replace(*edit, 1)
    assert text != good
    path = write(tmp_path, text)
    with pytest.raises(ScenarioError) as info:
        file_scenario(path)
    assert info.value.field == field, info.value
    assert needle in info.value.problem and info.value.line is not None


@pytest.mark.parametrize(("study", "level"), VMS_STUDIES)
def test_a_vms_hull_by_its_coefficients_is_the_built_in_vehicle_manipulator(
    tmp_path: Path, study: str, level: str
) -> None:
    import tomllib

    from taskprio.scenarios.studies import validate_study
    from taskprio.scenarios.vehicle_files import fossen_from_values
    from taskprio.underwater import scenarios as us
    from taskprio.underwater.current import Current
    from taskprio.underwater.vehicles import bluerov2_manipulator, mount_arm

    path = write(tmp_path, _vms_file(study, level))
    run = validate_study(tomllib.loads(path.read_text()), file=str(path), locate=None)
    water = Current([0.1, -0.05, 0.0])
    mine = mount_arm(fossen_from_values(run.values["vehicle.fossen"], water))
    theirs = bluerov2_manipulator(current=water)
    assert (mine.nq, mine.nv, mine.n_thrusters) == (theirs.nq, theirs.nv, theirs.n_thrusters)
    assert mine.robot.model.gravity == theirs.robot.model.gravity
    rng = np.random.default_rng(11)
    for scale in (1.0, 3.0):  # near rest and fast, arm folded anywhere in its range
        q = theirs.robot.neutral()
        q[:3] = rng.normal(size=3)
        q[3:7] = rng.normal(size=4)
        q[3:7] /= np.linalg.norm(q[3:7])
        q[7:] = rng.uniform(-2.9, 2.9, size=4)
        v = scale * rng.normal(size=theirs.nv)
        a = rng.normal(size=theirs.nv)
        for fn, args in (
            ("mass_matrix", (q,)),
            ("bias", (q, v)),
            ("restoring", (q,)),
            ("coriolis_matrix", (q, v)),
            ("thruster_matrix", (q,)),
            ("inverse_dynamics", (q, v, a)),
        ):
            np.testing.assert_allclose(
                getattr(mine, fn)(*args), getattr(theirs, fn)(*args), rtol=0, atol=1e-12
            )
    for x, y in zip(mine.links, theirs.links, strict=True):
        assert x.frame == y.frame and x.buoyancy == pytest.approx(y.buoyancy, abs=1e-12)
        for key in ("added_mass", "linear_damping", "quadratic_damping", "center_of_buoyancy"):
            np.testing.assert_allclose(getattr(x, key), getattr(y, key), rtol=0, atol=1e-12)
    # The file's run is the built-in case's, tick by tick.
    got = file_scenario(path).run(RunOptions())
    case = getattr(us, study)
    traj, _ = case(duration=0.3, current=(0.1, -0.05, 0.0))
    assert not got.trajectory.partial and len(got.trajectory) == len(traj) > 10
    np.testing.assert_allclose(got.trajectory.q, traj.q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got.trajectory.tau, traj.tau, rtol=0, atol=1e-12)
    assert np.ptp(traj.q[:, 7:]) > 0  # the arm moved: the comparison is not of rest states


def test_a_vms_vehicle_must_carry_the_arm() -> None:
    from taskprio.errors import TaskprioError
    from taskprio.underwater.scenarios import vms_inspection
    from taskprio.underwater.vehicles import bluerov2_heavy, bluerov2_manipulator, mount_arm

    with pytest.raises(TaskprioError, match="single hull"):
        mount_arm(bluerov2_manipulator())
    with pytest.raises(TaskprioError, match="4-DoF arm"):
        vms_inspection(duration=0.1, vehicle=lambda water: bluerov2_heavy(current=water))
