"""Report layer: metrics schema, figures, GIF, 3-D replay scene, HTML, atomic outputs."""

from __future__ import annotations

import io
import json
import time
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from PIL import Image

from taskprio import models
from taskprio.report import figures, metrics, replay
from taskprio.report._io import MANIFEST_NAME, RunOutput, write_json_atomic
from taskprio.report.html import RunSection, render_report
from taskprio.report.replay import build_scene
from taskprio.report.writer import run_metrics, write_comparison, write_run
from taskprio.robot import Robot
from taskprio.sim.trajectory import Trajectory


def synthetic(
    robot: Robot,
    *,
    ticks: int = 120,
    dt: float = 0.02,
    dynamic: bool = False,
    nan_level: bool = False,
    tool: str = "ee",
) -> Trajectory:
    """A smooth made-up motion of ``robot`` with two levels, tool path extras and diagnostics.

    Seven joints move (after the free-flyer of a floating base); ``tool`` is the frame whose
    path goes into the extras.
    """
    t = np.arange(ticks) * dt
    q = np.tile(robot.neutral(), (ticks, 1))
    first = robot.nq - robot.nv + (6 if robot.nq != robot.nv else 0)
    nj = min(robot.nq - first, 7)
    for i in range(nj):
        q[:, first + i] = 0.3 + 0.6 * np.sin(0.8 * t * (i + 1) / nj + i)
    v = np.zeros((ticks, robot.nv))
    v[:, robot.nv - robot.nq + first : robot.nv - robot.nq + first + nj] = np.gradient(
        q[:, first : first + nj], dt, axis=0
    )
    fid = robot.model.getFrameId(tool)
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


def test_unreadable_visual_geometry_falls_back_to_primitives_with_a_note(
    planar3: Robot, tmp_path: Path
) -> None:
    robot = planar3.copy()
    robot.urdf_path = tmp_path / "missing.urdf"
    scene = build_scene(robot, synthetic(robot, ticks=10))
    assert scene.geometry == "primitives"
    assert scene.notes and "could not be read" in scene.notes[0]
    page = render_report(title="t", subtitle="s", runs=[], scenes=[scene])
    assert "could not be read" in page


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
    m = run_metrics(kin, planar3, scenario="b", wall_time_s=0)
    write_run(tmp_path, kin, planar3, m, force=True)  # replacing an earlier run needs force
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


def test_aborted_output_keeps_the_previous_files(planar3: Robot, tmp_path: Path) -> None:
    traj = synthetic(planar3, ticks=20)
    write_run(tmp_path, traj, planar3, run_metrics(traj, planar3, scenario="old", wall_time_s=0))
    before = sorted(p.name for p in tmp_path.iterdir())
    out = RunOutput(tmp_path, force=True)
    write_json_atomic(out.path("metrics.json"), {"new": 1})
    out.abort()
    assert json.loads((tmp_path / "metrics.json").read_text())["scenario"] == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == before


# ------------------------------------------------------------- reports that open fast
#: Size limits of a single run's report and of the demo's [bytes] (issue: reports that open).
RUN_REPORT_MAX = 3_000_000
DEMO_REPORT_MAX = 5_000_000


def _sphere_mesh(n: int) -> tuple[np.ndarray, np.ndarray]:
    """A UV sphere of radius 0.1 m with about 2 n^2 triangles."""
    th, ph = np.meshgrid(np.linspace(0, np.pi, n), np.linspace(0, 2 * np.pi, n), indexing="ij")
    v = 0.1 * np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)]).reshape(-1, 3)
    return v.reshape(-1, 3), faces


def test_stl_binary_and_ascii_read_the_same_triangles(tmp_path: Path) -> None:
    verts, faces = _sphere_mesh(8)
    tri = verts[faces].astype(np.float32)
    rec = np.zeros(len(tri), dtype=[("n", "<f4", (3,)), ("v", "<f4", (3, 3)), ("a", "<u2")])
    rec["v"] = tri
    (tmp_path / "b.stl").write_bytes(b"\0" * 80 + np.uint32(len(tri)).tobytes() + rec.tobytes())
    lines = ["solid s"]
    for t in tri:
        lines += ["facet normal 0 0 0", "outer loop"]
        lines += [f"vertex {x!r} {y!r} {z!r}" for x, y, z in t.tolist()]
        lines += ["endloop", "endfacet"]
    (tmp_path / "a.stl").write_text("\n".join([*lines, "endsolid s"]))
    vb, fb = replay.read_stl(tmp_path / "b.stl")
    va, fa = replay.read_stl(tmp_path / "a.stl")
    assert fb.shape == fa.shape == (len(faces), 3)
    np.testing.assert_allclose(vb[fb], tri, atol=1e-7)
    np.testing.assert_allclose(va[fa], vb[fb], atol=1e-7)
    (tmp_path / "e.stl").write_text("solid empty\nendsolid empty\n")
    with pytest.raises(ValueError, match="no triangles"):
        replay.read_stl(tmp_path / "e.stl")


def test_decimation_cuts_triangles_and_keeps_the_surface() -> None:
    verts, faces = _sphere_mesh(120)
    v, f = replay.decimate(verts, faces, 0.01)
    assert len(f) < len(faces) / 4
    assert f.min() >= 0 and f.max() == len(v) - 1, "unused vertices are dropped"
    assert np.all((f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2]))
    radius = np.linalg.norm(v, axis=1)
    assert np.all(np.abs(radius - 0.1) < 0.01), "vertices stay within a cell of the surface"
    assert len(np.unique(np.sort(f, axis=1), axis=0)) == len(f), "no triangle twice"


def test_scenes_of_one_robot_share_their_geometry(planar3: Robot) -> None:
    a, b = synthetic(planar3, ticks=50), synthetic(planar3, ticks=80)
    one = replay.scene_payload([build_scene(planar3, a)])
    two = json.loads(replay.scene_payload([build_scene(planar3, a), build_scene(planar3, b)]))
    shared = set(two["scenes"][0]["commands"]) & set(two["scenes"][1]["commands"])
    assert len(shared) >= len(two["scenes"][0]["commands"]) - 3  # all but pose and animation
    assert len(json.dumps(two)) < 1.5 * len(one)


def _write_and_measure(robot: Robot, traj: Trajectory, out: Path) -> tuple[int, float]:
    start = time.process_time()
    write_run(out, traj, robot, run_metrics(traj, robot, scenario="s", wall_time_s=0))
    return (out / "report.html").stat().st_size, time.process_time() - start


def test_humanoid_report_of_one_second_is_small_and_written_in_five_seconds(
    tmp_path: Path,
) -> None:
    robot = models.load("talos")
    traj = synthetic(robot, ticks=500, dt=0.002, dynamic=True, tool="gripper_left_base_link")
    size, cpu = _write_and_measure(robot, traj, tmp_path)
    assert size <= RUN_REPORT_MAX, f"report.html is {size / 1e6:.2f} MB"
    # CPU time of this process: the limit holds on a machine other jobs share.
    assert cpu <= 5.0, f"report written in {cpu:.1f} s of CPU time"
    scene = build_scene(robot, traj)
    assert scene.geometry == "meshes" and 0 < scene.triangles <= replay.MAX_TRIANGLES


def test_report_of_the_largest_meshes_and_a_long_run_stays_under_the_limit(
    tmp_path: Path,
) -> None:
    robot = models.load("g1")  # about 14.5 MB of STL meshes
    traj = synthetic(robot, ticks=6000, dt=0.01, dynamic=True, tool="pelvis")  # 60 s
    size, _ = _write_and_measure(robot, traj, tmp_path)
    assert size <= RUN_REPORT_MAX, f"report.html is {size / 1e6:.2f} MB"


def test_demo_sized_comparison_stays_under_the_limit(
    planar3: Robot, arm7: Robot, tmp_path: Path
) -> None:
    # The demo's runs: three planar ones of 20 s and four 7-DoF ones of 10 s, with replays of
    # full length (the replay's size follows the duration, not the number of ticks).
    runs = []
    for k in range(7):
        robot, duration = (planar3, 20.0) if k < 3 else (arm7, 10.0)
        traj = synthetic(robot, ticks=int(duration / 0.02), dt=0.02)
        runs.append((f"run{k}", traj, robot, run_metrics(traj, robot, scenario="s", wall_time_s=0)))
    labels = [r[0] for r in runs]
    out = write_comparison(tmp_path, runs, title="t", groups=[("g", labels[:3], 1)], eps=0.04)
    size = out.report.stat().st_size
    assert size <= DEMO_REPORT_MAX, f"report.html is {size / 1e6:.2f} MB"
    page = out.report.read_text()
    assert page.count("<figure><img") >= 7 * 4 + 3
