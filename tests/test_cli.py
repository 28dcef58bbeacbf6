"""The taskprio command: help, list, every built-in scenario, JSON output, demo, bench, Ctrl-C."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from test_reliability import signal_after_ticks
from test_report import assert_non_blank_png

from taskprio.cli import BENCH_MISSING, EXIT_BAD_INPUT, build_parser, main
from taskprio.report.metrics import LEVEL_KEYS, TOP_LEVEL_KEYS, validate_metrics
from taskprio.scenarios.loader import builtin_scenarios
from taskprio.sim.trajectory import Trajectory

#: Shortened durations [s] so that every built-in scenario runs in a few seconds. The planar
#: acceleration case scales its path to the duration: squeezed into 0.6 s it passes the
#: singularity so fast that Nakamura's exact law amplifies round-off past the speed bound
#: (a 1e-11 difference in one tick decides whether it diverges); 1 s keeps it well inside.
SHORT = {
    "planar-acceleration": 1.0,
    "panda-figure-eight": 0.2,
    "panda-singularity": 0.3,
    "panda-waypoints": 0.3,
    **{f"{robot}-{case}": 0.1 for robot in ("g1", "talos") for case in ("push", "reach", "squat")},
}
DEFAULT_SHORT = 0.6


def test_no_arguments_prints_help(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 0
    out = capsys.readouterr().out
    for command in ("list", "run", "demo", "bench"):
        assert command in out


@pytest.mark.parametrize("command", ["list", "run", "demo"])
def test_every_subcommand_has_help(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main([command, "--help"])
    assert info.value.code == 0
    assert "usage: taskprio " + command in capsys.readouterr().out


def test_list_and_sweep_belong_to_their_modules() -> None:
    from taskprio.scenarios import listing
    from taskprio.sweep import command

    parser = build_parser()
    assert parser.parse_args(["list", "--json"]).func is listing.run
    assert parser.parse_args(["sweep", "file.toml"]).func is command.run


def test_list_shows_every_scenario_with_its_robot(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    for s in builtin_scenarios().values():
        assert s.name in out and s.robot in out


@pytest.mark.parametrize("name", sorted(builtin_scenarios()))
def test_every_builtin_scenario_runs_and_writes_valid_outputs(
    name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / name
    duration = SHORT.get(name, DEFAULT_SHORT)
    assert main(["run", name, "--out", str(out), "--duration", str(duration)]) == 0
    printed = capsys.readouterr().out
    assert "report:" in printed and "RMS error" in printed
    m = json.loads((out / "metrics.json").read_text())
    validate_metrics(m)
    assert tuple(m) == TOP_LEVEL_KEYS
    assert all(tuple(lv) == LEVEL_KEYS for lv in m["levels"])
    assert m["scenario"] == name and m["ticks"] > 1 and not m["partial"]
    traj = Trajectory.load(out / "trajectory.npz")
    assert len(traj) == m["ticks"]
    pngs = sorted(out.glob("fig_*.png"))
    assert len(pngs) >= 4
    for p in pngs:
        assert_non_blank_png(p.read_bytes())
    html = (out / "report.html").read_text(encoding="utf-8")
    assert "MeshCat" in html and name in html


def test_json_prints_the_metrics_to_stdout(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert (
        main(
            [
                "run",
                "planar3-circle",
                "--out",
                str(tmp_path),
                "--duration",
                "0.3",
                "--inverse",
                "dls",
                "--method",
                "chiaverini",
                "--json",
            ]
        )
        == 0
    )
    m = json.loads(capsys.readouterr().out)
    validate_metrics(m)
    assert (m["method"], m["inverse"]) == ("chiaverini", "dls")
    assert m == json.loads((tmp_path / "metrics.json").read_text())


def test_gif_is_written_on_request(tmp_path: Path) -> None:
    assert (
        main(["run", "planar3-circle", "--out", str(tmp_path), "--duration", "0.5", "--gif"]) == 0
    )
    assert (tmp_path / "animation.gif").stat().st_size > 10_000


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["run", "no-such-scenario"], "scenario 'no-such-scenario' not found; scenarios are:"),
        (["run", "planar3-circle", "--inverse", "magic"], "--inverse 'magic' is not allowed"),
        (["run", "underwater-dive", "--method", "nakamura"], "does not take --method"),
        (["run", "planar3-circle", "--duration", "nan"], "--duration must be a finite number"),
    ],
)
def test_bad_options_fail_clearly_and_write_nothing(
    args: list[str], words: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    assert main([*args, "--out", str(out)]) == EXIT_BAD_INPUT
    assert words in capsys.readouterr().err
    assert not out.exists()


def test_demo_prints_the_comparison_and_the_report(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--scale", "0.05"]) == 0
    printed = capsys.readouterr().out
    assert "planar3/nakamura/pinv" in printed and "anthropomorphic7/nakamura/dls" in printed
    assert f"report: {out / 'report.html'}" in printed
    runs = json.loads((out / "metrics.json").read_text())["runs"]
    assert len(runs) == 7
    for m in runs.values():
        validate_metrics(m)
    assert len(list(out.glob("*/trajectory.npz"))) == 7


def test_bench_without_the_module_says_so(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "taskprio.bench", None)  # import now raises ImportError
    assert main(["bench", "--quick"]) == EXIT_BAD_INPUT
    assert BENCH_MISSING in capsys.readouterr().err


def test_sigint_saves_a_partial_run_marked_as_such(tmp_path: Path) -> None:
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "taskprio.cli",
            "run",
            "planar3-circle",
            "--out",
            str(out),
            "--duration",
            "3000",
            "--dt",
            "0.01",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        text=True,
    )
    stderr = signal_after_ticks(proc, signal.SIGINT)
    assert proc.returncode == 130, stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["partial"] is True and m["stop_reason"] == "interrupted"
    traj = Trajectory.load(out / "trajectory.npz")
    assert traj.partial and 1 < len(traj) < 300_000
    assert "partial" in stderr
    assert not [p for p in tmp_path.iterdir() if ".taskprio-" in p.name]
