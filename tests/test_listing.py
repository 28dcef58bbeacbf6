"""``taskprio list``: every built-in scenario and sweep, as plain text, a drawn table or JSON."""

from __future__ import annotations

import argparse
import io
import json
from pathlib import Path

import pytest

from taskprio.scenarios import listing
from taskprio.scenarios.loader import builtin_scenarios

SWEEPS = {"planar-damping-grid", "vms-model-errors", "talos-push-sizes"}


def _run(*argv: str) -> int:
    parser = argparse.ArgumentParser()
    listing.add_arguments(parser)
    return listing.run(parser.parse_args(list(argv)))


def test_json_lists_every_scenario_and_sweep_with_its_file(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert _run("--json") == 0
    rows = json.loads(capsys.readouterr().out)
    assert all(tuple(r) == listing.COLUMNS for r in rows)
    by_name = {r["name"]: r for r in rows}
    assert set(builtin_scenarios()) | SWEEPS == set(by_name)
    assert all(Path(r["file"]).is_file() and r["description"] for r in rows)
    assert {by_name[s]["kind"] for s in SWEEPS} == {"sweep"}
    assert by_name["talos-push"]["kind"] == "whole-body"
    assert by_name["underwater-vms"]["kind"] == "underwater"
    assert by_name["nakamura-torque"]["level"] == "torque"
    assert by_name["panda-waypoints"]["level"] == "acceleration"
    assert by_name["vms-model-errors"]["robot"] == "bluerov2_manipulator"


def test_off_a_terminal_the_table_is_plain_text(capsys: pytest.CaptureFixture[str]) -> None:
    assert _run() == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == list(listing.COLUMNS)
    assert len(lines) == len(builtin_scenarios()) + len(SWEEPS) + 1
    assert not any(ch in "".join(lines) for ch in "│┃━─")
    planar = next(ln for ln in lines if ln.startswith("planar-singularity "))
    assert planar.split()[1:4] == ["planar3", "fixed-base", "velocity"]
    assert all(ln == ln.rstrip() for ln in lines)


def test_on_a_terminal_the_table_is_drawn(monkeypatch: pytest.MonkeyPatch) -> None:
    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    out = Terminal()
    monkeypatch.setattr("sys.stdout", out)
    assert _run() == 0
    text = out.getvalue()
    assert "talos-push-sizes" in text and any(ch in text for ch in "│┃━─")
