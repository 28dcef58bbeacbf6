"""Headless Chromium opens report.html from disk: no console errors, a non-blank 3-D replay
whose time slider moves the robot, for a drawn (primitives) and a meshed robot.

Chromium is Debian's ``chromium`` package (CI installs it). Without it this test fails, on
purpose: a report that was never opened in a browser is not tested.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from test_report import synthetic

from taskprio import models
from taskprio.report.metrics import compute_metrics
from taskprio.report.writer import write_run

pytestmark = pytest.mark.browser

#: Flags that keep headless Chromium offline and quiet (it retries the network otherwise).
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--enable-logging=stderr",
    "--v=0",
    "--virtual-time-budget=6000",
)
#: Console lines that mean the page failed.
ERROR_LINE = re.compile(
    r"Uncaught|ERROR:CONSOLE|\bTypeError\b|\bReferenceError\b|"
    r"\bSyntaxError\b|Failed to load"
)


def chromium() -> str:
    for name in ("chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path
    pytest.fail(
        "chromium is not installed: the browser test needs Debian's chromium package "
        "(apt-get install -y chromium); CI installs it"
    )


def run_chromium(args: list[str], profile: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [chromium(), *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    robot = models.load("planar3")
    traj = synthetic(robot, ticks=100, dt=0.02)
    out = tmp_path_factory.mktemp("report")
    write_run(out, traj, robot, compute_metrics(traj), settings={"a": 1})
    return out / "report.html"


def test_report_loads_without_console_errors(report: Path, tmp_path: Path) -> None:
    res = run_chromium(["--dump-dom", report.as_uri()], tmp_path / "profile")
    errors = [ln for ln in res.stderr.splitlines() if "CONSOLE" in ln and ERROR_LINE.search(ln)]
    errors += [ln for ln in res.stderr.splitlines() if "Uncaught" in ln]
    assert not errors, "\n".join(errors)
    body = re.search(r"<body[^>]*>", res.stdout)
    assert body is not None, res.stderr[-2000:]
    assert 'data-replay="ready"' in body.group(0), body.group(0)


def test_screenshot_of_the_replay_is_not_blank(report: Path, tmp_path: Path) -> None:
    shot = tmp_path / "shot.png"
    res = run_chromium(
        ["--window-size=1200,900", f"--screenshot={shot}", report.as_uri()], tmp_path / "profile"
    )
    assert shot.is_file(), res.stderr[-2000:]
    img = np.asarray(Image.open(shot).convert("RGB"), dtype=np.int32)
    pane = img[220:660, 60:1120]  # the replay pane sits under the header
    assert pane.std() > 10.0, "replay area is flat"
    # The robot is drawn: the orange joint spheres and blue links of the primitive robot.
    orange = (
        (pane[..., 0] > 180) & (pane[..., 1] > 100) & (pane[..., 1] < 200) & (pane[..., 2] < 110)
    )
    assert orange.sum() > 30, "no robot joints visible in the 3-D replay"


def pane(report_uri: str, profile: Path, shot: Path) -> np.ndarray:
    """Screenshot of the replay pane of the page at ``report_uri``."""
    res = run_chromium(["--window-size=1200,900", f"--screenshot={shot}", report_uri], profile)
    assert shot.is_file(), res.stderr[-2000:]
    return np.asarray(Image.open(shot).convert("RGB"), dtype=np.int32)[220:660, 60:1120]


def test_time_slider_moves_the_robot(report: Path, tmp_path: Path) -> None:
    # "#t=S" sets the slider and fires its input event, as a user dragging it does.
    start = pane(report.as_uri() + "#t=0", tmp_path / "p0", tmp_path / "a.png")
    end = pane(report.as_uri() + "#t=1.9", tmp_path / "p1", tmp_path / "b.png")
    changed = np.abs(start - end).sum(axis=2) > 60
    assert changed.sum() > 500, "the robot did not move with the time slider"


@pytest.fixture(scope="module")
def mesh_report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    robot = models.load("talos")
    traj = synthetic(robot, ticks=200, dt=0.01, tool="gripper_left_base_link")
    out = tmp_path_factory.mktemp("mesh-report")
    write_run(out, traj, robot, compute_metrics(traj))
    return out / "report.html"


def test_decimated_meshes_render(mesh_report: Path, tmp_path: Path) -> None:
    res = run_chromium(["--dump-dom", mesh_report.as_uri()], tmp_path / "profile")
    body = re.search(r"<body[^>]*>", res.stdout)
    assert body is not None and 'data-replay="ready"' in body.group(0), res.stderr[-2000:]
    img = pane(mesh_report.as_uri(), tmp_path / "p", tmp_path / "m.png")
    # The sky gradient is blue; the robot's meshes are grey and black.
    grey = (np.abs(img[..., 0] - img[..., 2]) < 25) & (img[..., 0] < 235)
    assert grey.sum() > 3000, "no robot meshes visible in the 3-D replay"
