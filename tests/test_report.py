"""Report layer: metrics schema, figures, GIF, 3-D replay scene, HTML, atomic outputs."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from PIL import Image

from taskprio import models
from taskprio.report import figures, metrics
from taskprio.report._io import MANIFEST_NAME, RunOutput, write_json_atomic
from taskprio.report.html import RunSection, render_report
from taskprio.report.replay import build_scene
from taskprio.report.writer import run_metrics, write_run
from taskprio.robot import Robot
from taskprio.sim.trajectory import Trajectory


def synthetic(
    robot: Robot,
    *,
    ticks: int = 120,
    dt: float = 0.02,
    dynamic: bool = False,
    nan_level: bool = False,
) -> Trajectory:
    """A smooth made-up motion of ``robot`` with two levels, tool path extras and diagnostics."""
    t = np.arange(ticks) * dt
    q = np.tile(robot.neutral(), (ticks, 1))
    nj = min(robot.nq, 7)
    for i in range(nj):
        q[:, i] = 0.3 + 0.6 * np.sin(0.8 * t * (i + 1) / nj + i)
    v = np.gradient(q[:, : robot.nv], dt, axis=0)
    fid = robot.model.getFrameId("ee")
    data = robot.model.createData()
    ee = []
    for qi in q:
        pin.framesForwardKinematics(robot.model, data, qi)
        ee.append(data.oMf[fid].translation.copy())
    path = np.array(ee)
    err = np.stack([1e-3 * np.exp(-t) + 1e-9, 0.05 * (1.1 + np.sin(t))], axis=1)
    if nan_level:
        err[::3, 1] = np.nan
    sigma = np.stack([0.3 + 0.1 * np.cos(t), 0.05 + 0.045 * np.sin(2 * t)], axis=1)
    damping = np.where(sigma < 0.04, 0.04 * np.sqrt(np.clip(1 - (sigma / 0.04) ** 2, 0, 1)), 0.0)
    tau = 20.0 * np.sin(t)[:, None] * np.ones(robot.nv) if dynamic else np.zeros_like(v)
    return Trajectory(
        t=t,
        q=q,
        v=v,
        command=v,
        tau=tau,
        level_error=err,
        sigma_min=sigma,
        damping=damping,
        controller_us=np.full(ticks, 42.0),
        level_names=["tip position", "posture"],
        extras={"path_actual": path, "path_desired": path + 0.005},
        meta={
            "scenario": "synthetic",
            "robot": robot.name,
            "method": "nakamura",
            "inverse": "variable_damping",
            "plant": "kinematic",
            "inverse_params": {"eps": 0.04, "lambda_max": 0.04},
            "command_kind": "torque" if dynamic else "velocity",
        },
    )


def assert_non_blank_png(data: bytes) -> None:
    """A PNG with real content: many colours, not one flat field."""
    img = Image.open(io.BytesIO(data)).convert("RGB")
    a = np.asarray(img, dtype=np.uint32)
    assert img.width > 200 and img.height > 150
    assert a.std() > 10.0, "image is nearly uniform"
    packed = (a[..., 0] << 16) | (a[..., 1] << 8) | a[..., 2]
    assert len(np.unique(packed)) > 50


@pytest.fixture(scope="module")
def planar3() -> Robot:
    return models.load("planar3")


@pytest.fixture(scope="module")
def arm7() -> Robot:
    return models.load("anthropomorphic7")


def test_metrics_have_the_documented_keys_and_no_nan(planar3: Robot) -> None:
    traj = synthetic(planar3, nan_level=True)
    m = metrics.compute_metrics(traj, scenario="s", wall_time_s=1.0)
    metrics.validate_metrics(m)
    assert tuple(m) == metrics.TOP_LEVEL_KEYS
    text = json.dumps(m, allow_nan=False)  # raises on NaN / inf
    assert json.loads(text)["levels"][1]["name"] == "posture"
    e = traj.level_error[:, 0]
    assert m["levels"][0]["rms_error"] == pytest.approx(np.sqrt(np.mean(e**2)))
    assert m["levels"][0]["final_error"] == pytest.approx(e[-1])
    assert m["peak_joint_speed"] == pytest.approx(np.max(np.linalg.norm(traj.v, axis=1)))
    assert m["peak_torque"] is None and m["peak_torque_ratio"] is None
    assert m["min_sigma"] == pytest.approx(np.min(traj.sigma_min))


def test_metrics_torque_ratio_against_limits(arm7: Robot) -> None:
    traj = synthetic(arm7, dynamic=True)
    m = metrics.compute_metrics(traj, torque_limits=arm7.torque_limits)
    assert m["peak_torque"] == pytest.approx(np.max(np.abs(traj.tau)))
    assert m["peak_torque_ratio"] == pytest.approx(m["peak_torque"] / 50.0)


def test_validate_metrics_rejects_a_changed_schema(planar3: Robot) -> None:
    m = metrics.compute_metrics(synthetic(planar3))
    del m["peak_damping"]
    with pytest.raises(ValueError, match="peak_damping"):
        metrics.validate_metrics(m)


def test_planar_figures_include_snapshots_and_are_not_blank(planar3: Robot) -> None:
    figs = figures.figures_for(synthetic(planar3), planar3.model)
    assert set(figs) == {
        "fig_task_errors.png",
        "fig_joint_velocities.png",
        "fig_sigma_min.png",
        "fig_damping.png",
        "fig_snapshots.png",
    }
    for fig in figs.values():
        assert_non_blank_png(figures.figure_png(fig))


def test_eps_is_drawn_on_the_sigma_figure(planar3: Robot) -> None:
    fig = figures.sigma_min(synthetic(planar3))
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert any("0.04" in s for s in labels)


def test_dynamic_figures_include_torques_with_limits(arm7: Robot) -> None:
    figs = figures.figures_for(
        synthetic(arm7, dynamic=True), arm7.model, torque_limits=arm7.torque_limits
    )
    assert "fig_torques.png" in figs and "fig_tool_path.png" in figs
    assert "fig_snapshots.png" not in figs
    assert_non_blank_png(figures.figure_png(figs["fig_torques.png"]))


@pytest.mark.parametrize("name", ["planar3", "anthropomorphic7"])
def test_gif_animates_with_a_moving_cursor(name: str, tmp_path: Path) -> None:
    robot = models.load(name)
    path = figures.render_gif(synthetic(robot, ticks=40, dt=0.05), robot.model, tmp_path / "a.gif")
    img = Image.open(path)
    assert img.n_frames > 10
    img.seek(0)
    first = np.asarray(img.convert("RGB"), dtype=float)
    img.seek(img.n_frames - 1)
    last = np.asarray(img.convert("RGB"), dtype=float)
    assert np.abs(first - last).mean() > 0.1, "frames do not move"


def test_replay_scene_of_a_builtin_robot_uses_primitives(planar3: Robot) -> None:
    traj = synthetic(planar3)
    scene = build_scene(planar3, traj, label="x")
    assert scene.geometry == "primitives"
    assert scene.duration == pytest.approx(traj.t[-1])
    assert len(scene.commands) > 5
    assert scene.camera["target"] and scene.camera["position"]


def test_replay_scene_of_a_urdf_robot_uses_its_meshes() -> None:
    panda = Robot.from_example_robot_data("panda")
    traj = Trajectory(
        t=np.arange(3) * 0.1,
        q=np.tile(panda.neutral(), (3, 1)),
        v=np.zeros((3, panda.nv)),
        command=np.zeros((3, panda.nv)),
        tau=np.zeros((3, panda.nv)),
        level_error=np.zeros((3, 1)),
        sigma_min=np.ones((3, 1)),
        damping=np.zeros((3, 1)),
        controller_us=np.zeros(3),
        level_names=["a"],
    )
    scene = build_scene(panda, traj)
    assert scene.geometry == "meshes"


def test_report_is_self_contained(planar3: Robot) -> None:
    traj = synthetic(planar3)
    m = metrics.compute_metrics(traj)
    figs = {n: figures.figure_png(f) for n, f in figures.figures_for(traj, planar3.model).items()}
    page = render_report(
        title="t <&>",
        subtitle="s",
        runs=[RunSection("r", m, figs, {"a": 1})],
        scenes=[build_scene(planar3, traj)],
        version="0",
    )
    assert page.count("<figure><img") == len(figs)
    assert page.count('src="data:image/png;base64,') == len(figs)
    assert "MeshCat" in page and "replay-play" in page and "replay-time" in page
    assert "t &lt;&amp;&gt;" in page
    for external in ('src="http', "src='http", 'href="http', "<link "):
        assert external not in page


def test_partial_runs_are_flagged_in_the_report(planar3: Robot) -> None:
    traj = synthetic(planar3)
    traj.partial, traj.stop_reason = True, "interrupted"
    m = metrics.compute_metrics(traj)
    page = render_report(title="t", subtitle="s", runs=[RunSection("r", m)], scenes=[])
    assert m["partial"] is True and "Partial run: interrupted" in page


def test_rerun_into_the_same_folder_never_mixes_files(
    arm7: Robot, planar3: Robot, tmp_path: Path
) -> None:
    dyn = synthetic(arm7, dynamic=True)
    first = write_run(tmp_path, dyn, arm7, run_metrics(dyn, arm7, scenario="a", wall_time_s=0))
    assert (tmp_path / "fig_torques.png").is_file()
    manifest1 = json.loads((tmp_path / MANIFEST_NAME).read_text())
    kin = synthetic(planar3)
    write_run(tmp_path, kin, planar3, run_metrics(kin, planar3, scenario="b", wall_time_s=0))
    manifest2 = json.loads((tmp_path / MANIFEST_NAME).read_text())
    assert manifest1["run_id"] != manifest2["run_id"]
    assert not (tmp_path / "fig_torques.png").exists(), "a file of the first run survived"
    assert (tmp_path / "fig_snapshots.png").is_file()
    names = sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith("."))
    assert names == sorted(manifest2["files"])
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".taskprio-staging")]
    assert json.loads((tmp_path / "metrics.json").read_text())["scenario"] == "b"
    assert Trajectory.load(tmp_path / "trajectory.npz").q.shape[1] == planar3.nq
    assert first.report.name == "report.html"


def test_aborted_output_keeps_the_previous_files(tmp_path: Path) -> None:
    write_json_atomic(tmp_path / "metrics.json", {"old": 1})
    out = RunOutput(tmp_path)
    write_json_atomic(out.path("metrics.json"), {"new": 1})
    out.abort()
    assert json.loads((tmp_path / "metrics.json").read_text()) == {"old": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]
