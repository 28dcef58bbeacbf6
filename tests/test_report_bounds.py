"""Report figures of the inequality case studies: collision pairs, joint limits, contact forces.

Short runs of ``panda_collision_reach`` (with pink and mink when installed) and
``talos_friction_reach`` go through :func:`~taskprio.report.writer.write_run`; the plotted
series are checked against the recorded arrays and against quantities recomputed here from
the raw records (contact wrenches, commanded torques and the case's torque limits).
"""

from __future__ import annotations

import dataclasses
import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from matplotlib.figure import Figure
from PIL import Image

from taskprio.errors import TaskprioError
from taskprio.report import figures
from taskprio.report.writer import run_metrics, write_run
from taskprio.robot import Robot
from taskprio.scenarios import contact_cases, hqp_cases, wholebody_cases
from taskprio.sim.trajectory import Trajectory

#: The figures of the inequality cases (the arrays that draw them in brackets).
PANDA_FIGURES = {"fig_pair_distances.png", "fig_joint_limits.png"}  # pair_distance, limit_margin
TALOS_FIGURES = {"fig_contact_forces.png", "fig_torque_ratio.png"}  # friction_ratio, torque_ratio
#: Reason of a peer that did not run, as the case writes it.
MISSING = "mujoco is not installed (pip install taskprio[bench])"


@pytest.fixture(scope="module")
def panda() -> tuple[Trajectory, Robot, dict[str, Any]]:
    """0.2 s of the Panda reach (20 ticks) with the peers that are installed, its metrics."""
    traj, extra = hqp_cases.panda_collision_reach(duration=0.2, peers=True)
    robot = Robot.from_example_robot_data("panda")
    traj.meta.setdefault("joint_names", robot.joint_names)
    m = run_metrics(traj, robot, scenario="panda-collision-reach", wall_time_s=0, extra=extra)
    return traj, robot, m


@pytest.fixture(scope="module")
def talos() -> tuple[Trajectory, Robot, dict[str, Any]]:
    """0.1 s of the Talos reach with the hand switched on at once, its robot and metrics."""
    traj, extra = contact_cases.talos_friction_reach(duration=0.1, switch_on=0.0, ramp=0.05)
    robot = wholebody_cases.humanoid("talos")[0]
    m = run_metrics(traj, robot, scenario="talos-friction-reach", wall_time_s=0, extra=extra)
    return traj, robot, m


def png_size(data: bytes) -> tuple[int, int]:
    """Width and height of a valid PNG (PIL verifies its chunks), with real content."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    Image.open(io.BytesIO(data)).verify()
    img = Image.open(io.BytesIO(data)).convert("RGB")
    assert np.asarray(img, dtype=float).std() > 10.0, "image is nearly uniform"
    return img.size


def lines(ax: Any) -> dict[str, np.ndarray]:
    """The y data of every labelled line of an axes, by label."""
    return {
        str(ln.get_label()): np.asarray(ln.get_ydata(), dtype=float)
        for ln in ax.get_lines()
        if not str(ln.get_label()).startswith("_")
    }


def texts(fig: Figure) -> str:
    """Every text drawn on a figure (titles, labels, legends, notes), one per line."""
    from matplotlib.text import Text

    return "\n".join(t.get_text() for t in fig.findobj(Text))


def without_peer(traj: Trajectory, peer: str) -> Trajectory:
    """The run as if ``peer`` had not run: its series removed."""
    extras = {k: v for k, v in traj.extras.items() if not k.startswith(f"{peer}_")}
    return dataclasses.replace(traj, extras=extras, meta=dict(traj.meta))


def test_panda_case_figures_are_in_the_report(
    panda: tuple[Trajectory, Robot, dict[str, Any]], tmp_path: Path
) -> None:
    traj, robot, m = panda
    out = write_run(tmp_path, traj, robot, m)
    names = {p.name for p in out.files}
    assert PANDA_FIGURES <= names and not TALOS_FIGURES & names
    page = out.report.read_text()
    for name in PANDA_FIGURES:
        width, height = png_size((tmp_path / name).read_bytes())
        assert width > 600 and height > 400
        assert f'alt="{name}"' in page


def test_pair_distance_figure_draws_every_pair_d_safe_and_the_peers_closest_pair(
    panda: tuple[Trajectory, Robot, dict[str, Any]],
) -> None:
    traj, _, m = panda
    fig = figures.figures_for(traj, metrics=m)["fig_pair_distances.png"]
    top, bottom = fig.axes
    assert top.get_title() == "Collision pairs: distance against the safety distance $d_s$"
    assert top.get_ylabel() == bottom.get_ylabel() == "distance [m]"
    assert bottom.get_xlabel() == "time [s]"
    d = traj.extras["pair_distance"]
    drawn = lines(top)
    for i, pair in enumerate(traj.meta["pairs"]):
        body, obstacle = pair.split("|")
        np.testing.assert_array_equal(drawn[f"{body} – {obstacle}"], d[:, i])
    d_safe = traj.meta["d_safe"]
    assert d_safe == hqp_cases.D_SAFE
    for ax in (top, bottom):
        np.testing.assert_array_equal(lines(ax)[f"$d_s$ = {1e3 * d_safe:g} mm"], [d_safe, d_safe])
    assert bottom.get_ylim()[0] < 0.0 < d_safe < bottom.get_ylim()[1]
    ran = [p for p in hqp_cases.PEERS if f"{p}_pair_distance" in traj.extras]
    assert ran == [p for p in hqp_cases.PEERS if hqp_cases.peer_missing(p) is None]
    closest = lines(bottom)
    assert len(closest) == 1 + len(ran) + 1  # ours, each peer, d_safe
    for who in ["ours", *ran]:
        series = traj.extras["pair_distance" if who == "ours" else f"{who}_pair_distance"]
        per_tick = np.array([min(row) for row in series.tolist()])
        (label,) = [k for k in closest if k.startswith(f"{who} (")]
        np.testing.assert_array_equal(closest[label], per_tick)
        assert f"min {1e3 * per_tick.min():.1f} mm" in label
        below = int(np.sum(per_tick < d_safe))
        assert (f", {below} ticks below" in label) == (below > 0)
    # A peer that did not run is named on the figure (the run's metrics reach it), no other.
    for p in hqp_cases.PEERS:
        assert (f"{p} not run" in texts(fig)) == (p not in ran)


def test_a_peer_that_did_not_run_is_named_with_its_reason(
    panda: tuple[Trajectory, Robot, dict[str, Any]],
) -> None:
    traj, _, m = panda
    alone = without_peer(traj, "mink")
    reported = json.loads(json.dumps(m))
    reported["extra"]["peers"]["mink"] = {"unavailable": MISSING}
    figs = figures.figures_for(alone, metrics=reported)
    for name in PANDA_FIGURES:
        fig = figs[name]
        note = " ".join(texts(fig).split())
        assert f"mink not run: {MISSING}" in note
        assert not [k for k in lines(fig.axes[1]) if k.startswith("mink")]
    # without the metrics the figure has no reason to give, and draws the runs it has
    plain = figures.pair_distances(alone)
    assert plain is not None and "not run" not in texts(plain)


def test_joint_limit_figure_draws_each_joint_the_zero_line_and_the_peers_closest_joint(
    panda: tuple[Trajectory, Robot, dict[str, Any]],
) -> None:
    traj, robot, m = panda
    fig = figures.figures_for(traj, robot.model, metrics=m)["fig_joint_limits.png"]
    top, bottom = fig.axes
    assert top.get_title() == "Joint position limits: margin to the nearer limit, against 0"
    assert top.get_ylabel() == "margin [rad | m]" and bottom.get_xlabel() == "time [s]"
    lo, hi = robot.position_limits
    drawn = lines(top)
    for name in robot.joint_names:
        # the margin recomputed from the configurations and the model's limits
        i = robot.joint_q_index(name)
        q = traj.q[:, i]
        np.testing.assert_allclose(drawn[name], np.minimum(q - lo[i], hi[i] - q), atol=1e-15)
    np.testing.assert_array_equal(lines(bottom)["limit (margin 0)"], [0.0, 0.0])
    for peer in hqp_cases.PEERS:
        if f"{peer}_limit_margin" in traj.extras:
            (label,) = [k for k in lines(bottom) if k.startswith(f"{peer} (")]
            expected = traj.extras[f"{peer}_limit_margin"].min(axis=1)
            np.testing.assert_array_equal(lines(bottom)[label], expected)
    assert bottom.get_ylim()[0] < 0.0


def test_talos_case_figures_are_in_the_report(
    talos: tuple[Trajectory, Robot, dict[str, Any]], tmp_path: Path
) -> None:
    traj, robot, m = talos
    out = write_run(tmp_path, traj, robot, m)
    names = {p.name for p in out.files}
    assert TALOS_FIGURES <= names and not PANDA_FIGURES & names
    page = out.report.read_text()
    for name in TALOS_FIGURES:
        png_size((tmp_path / name).read_bytes())
        assert f'alt="{name}"' in page


def test_contact_figure_draws_the_friction_ratio_against_1_and_normal_forces_against_0(
    talos: tuple[Trajectory, Robot, dict[str, Any]],
) -> None:
    traj, _, _ = talos
    fig = figures.contact_forces(traj)
    assert fig is not None
    ratio_ax, normal_ax = fig.axes
    mu, facets = traj.meta["friction"], traj.meta["facets"]
    assert ratio_ax.get_title() == (
        rf"Contact forces against the friction cone ($\mu$ = {mu:g}), {facets}-face pyramids"
    )
    assert ratio_ax.get_ylabel() == r"$\|f_t\| / (\mu f_n)$ [1]"
    assert normal_ax.get_ylabel() == "normal force $f_n$ [N]"
    assert normal_ax.get_xlabel() == "time [s]"
    # the ratio and the normal force recomputed from the contact wrenches (floor normal z)
    force = traj.extras["contact_wrench"][..., :3]
    fn = force[..., 2]
    ft = np.hypot(force[..., 0], force[..., 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        expected = np.where(fn > 0.0, ft / (mu * fn), np.nan)  # a gap where f_n <= 0
    assert np.isfinite(expected).any()
    drawn, normals = lines(ratio_ax), lines(normal_ax)
    for i in range(force.shape[1]):
        (label,) = [k for k in drawn if k.startswith(f"contact {i + 1} (")]
        np.testing.assert_allclose(drawn[label], expected[:, i], rtol=1e-12)
        (label,) = [k for k in normals if k.startswith(f"contact {i + 1} (")]
        np.testing.assert_allclose(normals[label], fn[:, i], rtol=1e-12)
    np.testing.assert_array_equal(drawn["cone boundary (1)"], [1.0, 1.0])
    np.testing.assert_array_equal(normals["0 (unilateral)"], [0.0, 0.0])
    assert ratio_ax.get_ylim()[1] > 1.0 and normal_ax.get_ylim()[0] < 0.0


def test_torque_ratio_figure_is_the_commanded_torque_over_the_cases_limits(
    talos: tuple[Trajectory, Robot, dict[str, Any]],
) -> None:
    traj, robot, _ = talos
    fig = figures.torque_ratio(traj)
    assert fig is not None
    ax = fig.axes[0]
    scale = traj.meta["torque_scale"]
    assert ax.get_title() == (
        rf"Largest joint torque against its limit ($\tau_{{max}}$ = {scale:g} × the robot's limits)"
    )
    assert ax.get_ylabel() == r"$\max_i |\tau_i| / \tau_{max,i}$ [1]"
    drawn = lines(ax)
    (label,) = [k for k in drawn if k.startswith("commanded, before clipping")]
    limits = scale * robot.torque_limits[6:]
    expected = np.max(np.abs(traj.command[:, 6:]) / limits, axis=1)
    held = drawn[label] <= 1.0  # no clipping: the command is the hierarchy's torque
    assert held.any()
    np.testing.assert_allclose(drawn[label][held], expected[held], rtol=1e-12)
    np.testing.assert_array_equal(drawn["limit (1)"], [1.0, 1.0])


def test_no_bound_figure_for_a_run_without_their_arrays(
    panda: tuple[Trajectory, Robot, dict[str, Any]],
    talos: tuple[Trajectory, Robot, dict[str, Any]],
) -> None:
    traj, _, _ = panda
    plain = dataclasses.replace(traj, extras={"path_actual": traj.extras["path_actual"]})
    assert not (PANDA_FIGURES | TALOS_FIGURES) & set(figures.figures_for(plain))
    assert figures.pair_distances(plain) is None and figures.joint_limits(plain) is None
    assert figures.contact_forces(plain) is None and figures.torque_ratio(plain) is None
    empty = dataclasses.replace(plain, extras=dict(plain.extras), meta={**traj.meta, "pairs": []})
    empty.extras["pair_distance"] = np.zeros((len(traj), 0))  # a collision task of no pair
    assert figures.pair_distances(empty) is None
    # a whole-body run without friction ratios gets its torque ratio only
    wb, _, _ = talos
    extras = {k: v for k, v in wb.extras.items() if k != "friction_ratio"}
    names = set(figures.figures_for(dataclasses.replace(wb, extras=extras)))
    assert "fig_torque_ratio.png" in names and "fig_contact_forces.png" not in names


def test_figures_refuse_arrays_that_do_not_match_their_labels(
    panda: tuple[Trajectory, Robot, dict[str, Any]],
    talos: tuple[Trajectory, Robot, dict[str, Any]],
) -> None:
    traj, _, _ = panda
    short = dataclasses.replace(traj, meta={**traj.meta, "pairs": traj.meta["pairs"][:-1]})
    with pytest.raises(TaskprioError, match=r"meta\['pairs'\] names 6 pairs"):
        figures.pair_distances(short)
    extras = {**traj.extras, "pink_limit_margin": traj.extras["limit_margin"][:, :3]}
    with pytest.raises(TaskprioError, match=r"extras\['pink_limit_margin'\] has 3 columns"):
        figures.joint_limits(dataclasses.replace(traj, extras=extras))
    # a series added to the extras after the run (as the cases add theirs) is checked too
    rows = dataclasses.replace(traj, extras=dict(traj.extras))
    rows.extras["pair_distance"] = traj.extras["pair_distance"][:-1]
    with pytest.raises(TaskprioError, match=r"extras\['pair_distance'\] must be \(T, n\)"):
        figures.pair_distances(rows)
    wb, _, _ = talos
    wide = {**wb.extras, "torque_ratio": np.ones((len(wb), 2))}
    with pytest.raises(TaskprioError, match=r"extras\['torque_ratio'\] must be \(T, 1\)"):
        figures.torque_ratio(dataclasses.replace(wb, extras=wide))
    one = {**wb.extras, "normal_force": wb.extras["normal_force"][:, :1]}
    with pytest.raises(TaskprioError, match=r"extras\['normal_force'\] has 1 contacts"):
        figures.contact_forces(dataclasses.replace(wb, extras=one))


def test_a_run_without_the_constraint_levels_says_so_on_its_figures(
    talos: tuple[Trajectory, Robot, dict[str, Any]],
) -> None:
    traj, _, _ = talos
    assert traj.meta["constraints"] is True
    free = dataclasses.replace(traj, meta={**traj.meta, "constraints": False})
    note = "constraint levels off: forces reported, torques clipped"
    for draw in (figures.contact_forces, figures.torque_ratio):
        on, off = draw(traj), draw(free)
        assert on is not None and off is not None
        assert note not in on.axes[0].get_title()
        assert off.axes[0].get_title() == f"{on.axes[0].get_title()}\n{note}"


def test_a_ratio_far_beyond_its_bound_is_drawn_on_a_log_axis_with_the_bound(
    talos: tuple[Trajectory, Robot, dict[str, Any]],
) -> None:
    traj, _, _ = talos
    plain = figures.torque_ratio(traj)
    assert plain is not None and plain.axes[0].get_yscale() == "linear"
    wild = dataclasses.replace(traj, extras=dict(traj.extras))
    wild.extras["torque_ratio"] = traj.extras["torque_ratio"] * 1e4
    wild.extras["friction_ratio"] = traj.extras["friction_ratio"] * 1e4
    cases = (
        (figures.torque_ratio, "torque_ratio", "limit (1)"),
        (figures.contact_forces, "friction_ratio", "cone boundary (1)"),
    )
    for draw, key, bound in cases:
        fig = draw(wild)
        assert fig is not None
        ax = fig.axes[0]
        assert ax.get_yscale() == "log"
        lo, hi = ax.get_ylim()
        assert lo < 1.0 < np.max(wild.extras[key]) <= hi  # the bound and the peak in view
        np.testing.assert_array_equal(lines(ax)[bound], [1.0, 1.0])
