"""Reliability of the command line and the output folders (issue #18): folders taskprio owns,
atomic commits under a lock, output checks before simulating, run-length limits on overrides,
SIGINT/SIGTERM, exit codes, user text printed literally."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from taskprio import cli
from taskprio.errors import TaskprioError
from taskprio.report import _io, writer
from taskprio.report.writer import RunOutput, safe_component
from taskprio.scenarios import loader
from taskprio.scenarios.loader import builtin_scenarios
from taskprio.sim.simulate import (
    DT_ABOVE_DURATION,
    DT_TOO_SMALL,
    MAX_TICKS,
    MIN_DT,
    RUN_TOO_LONG,
)
from taskprio.sim.trajectory import Trajectory

PLANAR = Path(builtin_scenarios()["planar3-circle"].source)
#: Short runs: 0.3 s of the planar circle at its 10 ms period is 31 ticks.
SHORT = ["--duration", "0.3"]


def run(*args: str, out: Path | None = None) -> int:
    """``taskprio run planar3-circle ARGS [--out OUT]`` in this process."""
    extra = ["--out", str(out)] if out is not None else []
    return cli.main(["run", str(args[0]) if args else "planar3-circle", *args[1:], *extra])


def subprocess_cli(*args: str, cwd: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "taskprio.cli", *args],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        text=True,
    )


def earlier_run(folder: Path) -> str:
    """Commit a small taskprio run (one file) into ``folder``; returns its run id."""
    with RunOutput(folder, force=True) as output:
        _io.write_json_atomic(output.path("metrics.json"), {"old": 1})
        output.commit()
    return output.run_id


def leftovers(parent: Path) -> list[str]:
    """Staging folders and lock files beside the outputs in ``parent``."""
    return sorted(p.name for p in parent.iterdir() if ".taskprio-" in p.name)


def _no_simulation(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make the scenario's run fail the test: nothing may be simulated."""

    def boom(*a: Any, **k: Any) -> Any:
        raise AssertionError("simulated although the output folder is unusable")

    real = loader.find_scenario
    monkeypatch.setattr(loader, "find_scenario", lambda name: replace(real(name), run=boom))


# ----------------------------------------------------------------------------- item 1
@pytest.mark.parametrize(
    ("name", "component"),
    [
        ("../../victim", "victim"),
        ("/tmp/abs", "tmp-abs"),
        ("..", "run"),
        ("", "run"),
        ("a\\b/c", "a-b-c"),
        (".hidden", "hidden"),
        ("-rf", "rf"),
        ("x" * 300, "x" * _io.MAX_COMPONENT_CHARS),
    ],
)
def test_names_become_one_safe_path_component(name: str, component: str) -> None:
    assert safe_component(name) == component


def test_a_scenario_name_cannot_leave_the_output_root(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    text = PLANAR.read_text(encoding="utf-8")
    assert 'name = "planar3-circle"' in text
    work = tmp_path / "a" / "b"
    work.mkdir(parents=True)
    (work / "evil.toml").write_text(text.replace('name = "planar3-circle"', 'name = "../../v"'))
    for folder in (tmp_path / "v", work / "taskprio-out" / "v"):
        folder.mkdir(parents=True)
        (folder / "report.html").write_text("mine")
    _no_simulation(monkeypatch)
    monkeypatch.chdir(work)
    # The folder the name picks is taskprio-out/v: refused there (it holds a foreign file).
    assert cli.main(["run", "evil.toml", *SHORT]) == cli.EXIT_BAD_INPUT
    err = " ".join(capsys.readouterr().err.split())
    assert f"output folder {work / 'taskprio-out' / 'v'} holds files" in err
    assert (tmp_path / "v" / "report.html").read_text() == "mine"


# ----------------------------------------------------------------------------- item 2
def test_a_folder_with_foreign_files_is_refused_and_left_alone(tmp_path: Path) -> None:
    s = tmp_path / "s"
    s.mkdir()
    (s / "report.html").write_text("mine")
    (s / "fig_thesis.png").write_text("x")
    proc = subprocess_cli("run", "planar3-circle", *SHORT, "--out", "s", "--force", cwd=tmp_path)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == cli.EXIT_BAD_INPUT, err
    assert "holds files taskprio did not write (fig_thesis.png, report.html)" in err
    assert sorted(p.name for p in s.iterdir()) == ["fig_thesis.png", "report.html"]
    assert (s / "report.html").read_text() == "mine"
    assert leftovers(tmp_path) == []


def test_an_earlier_run_is_replaced_only_with_force(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "x[/] [draft] :smile:"  # also: user text is printed as it is (item 7)
    first = earlier_run(out)
    with pytest.raises(TaskprioError) as info:
        RunOutput(out)
    assert str(info.value) == _io.EARLIER_RUN.format(path=out)
    assert run("planar3-circle", *SHORT, out=out) == cli.EXIT_BAD_INPUT
    assert _io.EARLIER_RUN.format(path=out) in " ".join(capsys.readouterr().err.split())
    assert json.loads((out / _io.MANIFEST_NAME).read_text())["run_id"] == first
    assert run("planar3-circle", *SHORT, "--force", out=out) == 0
    assert f"report: {out / 'report.html'}" in capsys.readouterr().out
    manifest = json.loads((out / _io.MANIFEST_NAME).read_text())
    assert manifest["run_id"] != first and "report.html" in manifest["files"]
    assert json.loads((out / "metrics.json").read_text())["scenario"] == "planar3-circle"
    assert leftovers(tmp_path) == []


def test_force_never_replaces_a_run_folder_with_a_foreign_file(tmp_path: Path) -> None:
    out = tmp_path / "out"
    earlier_run(out)
    (out / "notes.txt").write_text("mine")
    assert run("planar3-circle", *SHORT, "--force", out=out) == cli.EXIT_BAD_INPUT
    assert (out / "notes.txt").read_text() == "mine" and (out / "metrics.json").is_file()


# ----------------------------------------------------------------------------- item 3
def test_a_second_run_into_a_locked_folder_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    with RunOutput(out):
        with pytest.raises(TaskprioError) as info:
            RunOutput(out)
        assert str(info.value) == _io.LOCKED.format(path=out)
        assert run("planar3-circle", *SHORT, out=out) == cli.EXIT_BAD_INPUT
        assert "another taskprio run is writing into" in capsys.readouterr().err
    assert not out.exists() and leftovers(tmp_path) == []


def _staged(out: Path, force: bool = True) -> RunOutput:
    staged = RunOutput(out, force=force)
    _io.write_json_atomic(staged.path("metrics.json"), {"new": 1})
    return staged


def test_a_commit_killed_before_the_swap_keeps_the_previous_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "out"
    first = earlier_run(out)
    before = sorted(p.name for p in out.iterdir())

    def killed(a: Path, b: Path) -> bool:
        raise KeyboardInterrupt

    monkeypatch.setattr(_io, "_exchange", killed)
    staged = _staged(out)
    with pytest.raises(KeyboardInterrupt):
        staged.commit()
    staged.abort()
    assert sorted(p.name for p in out.iterdir()) == before
    assert json.loads((out / _io.MANIFEST_NAME).read_text())["run_id"] == first
    assert leftovers(tmp_path) == []


def test_a_commit_killed_after_the_swap_has_the_new_run_whole(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "out"
    earlier_run(out)

    def killed(folder: Path) -> list[str]:
        raise KeyboardInterrupt

    monkeypatch.setattr(_io, "_remove_run", killed)
    staged = _staged(out)
    with pytest.raises(KeyboardInterrupt):
        staged.commit()
    assert sorted(p.name for p in out.iterdir()) == [_io.MANIFEST_NAME, "metrics.json"]
    assert json.loads((out / "metrics.json").read_text()) == {"new": 1}


def test_without_an_atomic_exchange_a_killed_commit_is_recovered(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "out"
    first = earlier_run(out)
    monkeypatch.setattr(_io, "_exchange", lambda a, b: False)
    renames: list[tuple[Any, Any]] = []
    real_rename = os.rename

    def rename(a: Any, b: Any) -> None:
        renames.append((a, b))
        if len(renames) == 2:  # killed between moving the old run aside and the new one in
            raise KeyboardInterrupt
        real_rename(a, b)

    monkeypatch.setattr(_io.os, "rename", rename)
    staged = _staged(out)
    with pytest.raises(KeyboardInterrupt):
        staged.commit()
    monkeypatch.setattr(_io.os, "rename", real_rename)
    staged.abort()
    assert not out.exists()
    with RunOutput(out, force=True):  # the next run puts the earlier one back first
        assert json.loads((out / _io.MANIFEST_NAME).read_text())["run_id"] == first
    staged = _staged(out)
    staged.commit()
    assert json.loads((out / "metrics.json").read_text()) == {"new": 1}
    assert leftovers(tmp_path) == []


# ----------------------------------------------------------------------------- item 6
@pytest.mark.parametrize(
    ("setup", "message"),
    [
        (lambda p: (p / "f").touch(), _io.NOT_A_FOLDER.format(path="{p}/f")),
        (lambda p: (p / "f").touch(), "cannot write the output folder {p}/f/x: Not a directory"),
    ],
    ids=["exists as a file", "parent is a file"],
)
def test_output_problems_are_found_before_simulating(
    setup: Any,
    message: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    _no_simulation(monkeypatch)
    setup(tmp_path)
    target = "f" if "exists" in message else "f/x"
    assert run("planar3-circle", *SHORT, out=tmp_path / target) == cli.EXIT_BAD_INPUT
    assert message.format(p=tmp_path) in capsys.readouterr().err


def test_no_space_is_found_before_simulating(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    _no_simulation(monkeypatch)
    monkeypatch.setattr(_io.shutil, "disk_usage", lambda p: SimpleNamespace(free=10))
    assert run("planar3-circle", *SHORT, out=tmp_path / "out") == cli.EXIT_BAD_INPUT
    assert "not enough disk space for the output" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_the_whole_run_size_is_checked_at_its_first_tick(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(cli, "OUTPUT_BYTES_PER_TICK", 10**15)
    asked: list[int] = []
    real = RunOutput.check_space

    def check_space(self: RunOutput, estimated_bytes: int) -> None:
        asked.append(estimated_bytes)
        real(self, estimated_bytes)

    monkeypatch.setattr(RunOutput, "check_space", check_space)
    start = time.monotonic()
    assert run("planar3-circle", "--duration", "600", out=tmp_path / "out") == 1
    assert "not enough disk space" in capsys.readouterr().err
    # Once when the folder is opened, once at the first tick for all 60 001 ticks.
    assert asked == [0, 60_001 * 10**15]
    assert time.monotonic() - start < 30.0  # far less than simulating 600 s
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_folder_is_found_before_simulating(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    _no_simulation(monkeypatch)
    (tmp_path / "ro").mkdir(mode=0o555)
    assert run("planar3-circle", *SHORT, out=tmp_path / "ro" / "x") == cli.EXIT_BAD_INPUT
    assert "cannot write the output folder" in capsys.readouterr().err


def test_a_disk_full_while_writing_keeps_the_earlier_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    first = earlier_run(out)

    def full(self: Trajectory, path: Any) -> Path:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Trajectory, "save", full)
    assert run("planar3-circle", *SHORT, "--force", out=out) == cli.EXIT_BAD_INPUT
    err = " ".join(capsys.readouterr().err.split())
    assert cli.WRITE_FAILED.format(path=out, reason="No space left on device") in err
    assert json.loads((out / _io.MANIFEST_NAME).read_text())["run_id"] == first
    assert leftovers(tmp_path) == []


# ----------------------------------------------------------------------------- item 5
@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--duration", "1e6"], cli.DURATION_TOO_LONG.format(value=1e6, limit=3600.0)),
        (["--duration", "1", "--dt", "5"], DT_ABOVE_DURATION.format(dt=5.0, duration=1.0)),
        (["--dt", "1e-320"], DT_TOO_SMALL.format(name="--dt", dt=1e-320, floor=MIN_DT)),
        (["--duration", "3600", "--dt", "1e-6"], "exceeds the limit of 3600001 ticks"),
    ],
)
def test_command_line_overrides_obey_the_run_limits(
    args: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert run("planar3-circle", *args, out=tmp_path / "out") == cli.EXIT_BAD_INPUT
    assert message in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_a_scenario_file_obeys_the_same_run_limits(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = PLANAR.read_text(encoding="utf-8")
    lines = ["duration = 3600.0" if ln.startswith("duration =") else ln for ln in text.splitlines()]
    lines = ["dt = 1e-6" if ln.startswith("dt =") else ln for ln in lines]
    (tmp_path / "long.toml").write_text("\n".join(lines) + "\n")
    assert run(str(tmp_path / "long.toml"), out=tmp_path / "out") == cli.EXIT_BAD_INPUT
    expected = RUN_TOO_LONG.format(ticks=3_600_000_001, duration=3600.0, dt=1e-6, limit=MAX_TICKS)
    assert expected in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------- item 7
def test_scenario_text_in_errors_is_printed_literally(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = PLANAR.read_text(encoding="utf-8")
    assert 'frame = "ee"' in text
    (tmp_path / "a.toml").write_text(text.replace('frame = "ee"', 'frame = "[/red]"'))
    (tmp_path / "b.toml").write_text("levels = []\n" + text.split("[[levels]]")[0])
    assert run(str(tmp_path / "a.toml"), out=tmp_path / "o") == cli.EXIT_BAD_INPUT
    assert "frame '[/red]' is not in robot" in capsys.readouterr().err
    assert run(str(tmp_path / "b.toml"), out=tmp_path / "o") == cli.EXIT_BAD_INPUT
    assert "must be a non-empty array of [[levels]] tables" in capsys.readouterr().err


# ----------------------------------------------------------------------------- items 8, 9
def test_help_and_readme_document_the_exit_codes(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        cli.main(["run", "--help"])
    assert " ".join(cli.EXIT_CODES.split()) in " ".join(capsys.readouterr().out.split())
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    for code, meaning in (("0", "complete"), ("1", "bad input"), ("2", "usage"), ("3", "diverged")):
        assert f"`{code}` {meaning}" in readme
    assert "`130`" in readme and "`143`" in readme


def test_a_usage_error_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        cli.main(["run", "planar3-circle", "--duration", "abc"])
    assert info.value.code == cli.EXIT_USAGE


def test_a_diverged_run_exits_3_and_keeps_its_partial_run(tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert cli.main(["run", "nakamura-torque", "--duration", "10", "--out", str(out)]) == 3
    m = json.loads((out / "metrics.json").read_text())
    assert m["partial"] and m["stop_reason"].startswith("diverged")
    assert Trajectory.load(out / "trajectory.npz").partial


def signal_after_ticks(proc: subprocess.Popen[str], signum: int) -> str:
    """Send ``signum`` once the run announces its first tick and a second has passed; returns
    everything the process wrote to stderr (it is then finished)."""
    lines: list[str] = []
    started = threading.Event()

    def read() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line)
            if line.startswith("simulating "):
                started.set()
        started.set()  # the process ended without announcing: the test fails below

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        assert started.wait(timeout=180) and proc.poll() is None, "".join(lines)
        time.sleep(1.0)
        proc.send_signal(signum)
        proc.wait(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
    reader.join(timeout=10)
    return "".join(lines)


def test_sigterm_ends_a_run_like_ctrl_c(tmp_path: Path) -> None:
    proc = subprocess_cli(
        "run", "planar3-circle", "--duration", "3000", "--out", "out", cwd=tmp_path
    )
    err = signal_after_ticks(proc, signal.SIGTERM)
    assert proc.returncode == cli.EXIT_TERMINATED == 143, err
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["partial"] is True and m["stop_reason"] == "interrupted" and m["ticks"] > 1
    assert "partial" in err
    assert leftovers(tmp_path) == []


def test_a_signal_while_writing_is_held_until_the_files_are_written(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    real_write = writer.write_run

    def write_with_signal(*a: Any, **k: Any) -> Any:
        os.kill(os.getpid(), signal.SIGTERM)  # the first signal while writing is held
        return real_write(*a, **k)

    monkeypatch.setattr(writer, "write_run", write_with_signal)
    out = tmp_path / "out"
    assert run("planar3-circle", *SHORT, out=out) == cli.EXIT_TERMINATED
    assert cli.INTERRUPTED_AFTER_WRITING in capsys.readouterr().err
    assert json.loads((out / "metrics.json").read_text())["partial"] is False


def test_the_command_runs_outside_the_main_thread(tmp_path: Path) -> None:
    codes: list[int] = []
    worker = threading.Thread(
        target=lambda: codes.append(run("planar3-circle", "--dt", "1e-320", out=tmp_path))
    )
    worker.start()
    worker.join(timeout=60)
    assert codes == [cli.EXIT_BAD_INPUT]


# ----------------------------------------------------------------------------- item 4
class _InterruptAt:
    """A velocity controller commanding zero that raises KeyboardInterrupt at ``tick``."""

    command_kind = "velocity"
    level_names = ("one",)

    def __init__(self, robot: Any, tick: int) -> None:
        self.robot, self.tick, self.calls = robot, tick, 0

    def __call__(self, t: float, q: Any, v: Any) -> Any:
        from taskprio.sim.base import ControlOutput

        self.calls += 1
        if self.calls == self.tick:
            raise KeyboardInterrupt
        return ControlOutput(v * 0.0, [0.0], [1.0], [0.0])


def test_ctrl_c_in_the_underwater_loop_keeps_its_ticks() -> None:
    from taskprio import models
    from taskprio.sim.plants import KinematicPlant
    from taskprio.underwater.scenarios import run as underwater_run

    robot = models.load("planar3")
    ctrl = _InterruptAt(robot, tick=6)
    try:
        traj = underwater_run(
            ctrl, KinematicPlant(robot), robot.neutral(), robot.neutral() * 0.0, duration=1.0
        )
    except KeyboardInterrupt:
        pytest.fail("the loop let KeyboardInterrupt out: its ticks are lost")
    assert traj.partial and traj.stop_reason == "interrupted" and len(traj) == 5
