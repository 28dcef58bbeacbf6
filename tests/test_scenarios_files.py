"""Scenario files: the built-in ones load; broken and malicious ones are rejected, located."""

from __future__ import annotations

from pathlib import Path

import pytest

from taskprio.cli import main
from taskprio.scenarios.loader import builtin_files, load_scenario, parse_scenario, read_scenario
from taskprio.scenarios.schema import ScenarioError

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
        spec, robot = load_scenario(f)
        assert spec.name == f.stem
        assert spec.description
        assert robot.nq > 0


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
    assert main(["run", str(path), "--out", str(out)]) == 2
    assert not out.exists()
    err = capsys.readouterr().err
    assert "levels[0].tasks[0].frame" in err and "line" in err
