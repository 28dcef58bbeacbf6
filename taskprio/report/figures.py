r"""Matplotlib figures of a run, the kinds the task-priority papers show.

Every function takes a :class:`~taskprio.sim.Trajectory` and returns a
:class:`matplotlib.figure.Figure` built without pyplot (no global state, no GUI backend):

- :func:`task_errors`: norm of each level's task error, log scale;
- :func:`joint_velocities`: every joint's velocity and the norm;
- :func:`sigma_min`: smallest singular value of each level's projected Jacobian, with the
  singular region :math:`\sigma < \epsilon` of variable damping drawn;
- :func:`damping`: the damping factor :math:`\lambda` applied at each level;
- :func:`torques`: applied torques with their limits (dynamic plants);
- :func:`snapshots`: stick figures of a planar arm with the desired and actual paths;
- :func:`tool_path`: desired and actual tool position against time (non-planar robots);
- :func:`comparison`: one series of several runs on shared axes (the demo's comparison).

:func:`render_figures` writes the ones that apply as PNG; :func:`render_gif` writes an
animation of the motion beside time-synchronised plots with a moving cursor.
"""

from __future__ import annotations

import io
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
from cycler import cycler
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from numpy.typing import NDArray

from taskprio.report._io import write_bytes_atomic
from taskprio.report._kinematics import (
    ACTUAL_PATH_KEYS,
    DESIRED_PATH_KEYS,
    Skeleton,
    extras_path,
    skeleton,
)
from taskprio.sim.trajectory import Trajectory

Array = NDArray[np.float64]

#: Resolution of the PNG figures [dots per inch].
DPI = 110
#: Size of a single-panel figure [in].
FIGSIZE = (7.5, 3.4)
#: Most samples drawn per series; longer runs are strided (about two per pixel column).
MAX_POINTS = 2000
#: Axes margins of every figure, as fractions of its size.
MARGINS = {"left": 0.1, "right": 0.97, "bottom": 0.14, "top": 0.9}
#: Right edge of the axes when the legend sits outside them (one or two legend columns).
OUTSIDE_LEGEND_RIGHT = (0.74, 0.56)
#: Floor drawn for a zero error on a log axis (a level met to machine precision).
LOG_FLOOR = 1e-16

_STYLE: dict[str, Any] = {
    "font.size": 9.5,
    "axes.titlesize": 10.5,
    "axes.titleweight": "bold",
    "axes.labelsize": 9.5,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "grid.linewidth": 0.6,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "legend.fontsize": 8.5,
    "legend.frameon": False,
    "lines.linewidth": 1.4,
    "axes.prop_cycle": cycler(
        color=[
            "#1f77b4",
            "#d62728",
            "#2ca02c",
            "#ff7f0e",
            "#9467bd",
            "#8c564b",
            "#e377c2",
            "#7f7f7f",
            "#bcbd22",
            "#17becf",
        ]
    ),
}


def _rc() -> Any:
    """The report style as an rc context (matplotlib types rcParams keys as literals)."""
    return matplotlib.rc_context(_STYLE)  # type: ignore[arg-type]


def _figure(rows: int = 1, cols: int = 1, size: tuple[float, float] = FIGSIZE) -> Figure:
    # Fixed margins, no layout engine: constrained layout measures every text and tick label
    # in an extra draw pass, about 40 % of a figure's cost.
    with _rc():
        fig = Figure(figsize=size, dpi=DPI)
        FigureCanvasAgg(fig)
        fig.subplots(rows, cols, squeeze=False)
        fig.subplots_adjust(**MARGINS)
    return fig


def _stride(n: int) -> slice:
    return slice(None, None, max(1, int(np.ceil(n / MAX_POINTS))))


def _legend(ax: Any, n: int) -> None:
    if n > 5:
        cols = 1 if n <= 14 else 2
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), ncols=cols)
        ax.figure.subplots_adjust(right=OUTSIDE_LEGEND_RIGHT[cols - 1])
    elif n:
        ax.legend(loc="best")


def _eps(traj: Trajectory) -> float | None:
    params = traj.meta.get("inverse_params", {})
    eps = params.get("eps") if isinstance(params, dict) else None
    if eps is None:
        eps = traj.meta.get("eps")
    try:
        return float(eps) if eps is not None else None
    except (TypeError, ValueError):
        return None


def _partial_note(fig: Figure, traj: Trajectory) -> None:
    if traj.partial:
        fig.suptitle(
            f"partial run: {traj.stop_reason or 'stopped early'}", color="#b00020", fontsize=9
        )


def task_errors(traj: Trajectory) -> Figure:
    r"""Norm of each level's task error :math:`\|e_k\|` against time, log scale."""
    with _rc():
        fig = _figure()
        ax = fig.axes[0]
        s = _stride(len(traj))
        for k, name in enumerate(traj.level_names):
            e = traj.level_error[s, k]
            ax.semilogy(
                traj.t[s], np.where(e > LOG_FLOOR, e, LOG_FLOOR), label=f"level {k + 1}: {name}"
            )
        ax.set_xlabel("time [s]")
        ax.set_ylabel(r"task error $\|e_k\|$ [m | rad]")
        ax.set_title("Task error per priority level")
        _legend(ax, len(traj.level_names))
        _partial_note(fig, traj)
    return fig


def joint_velocities(traj: Trajectory) -> Figure:
    r"""Generalized velocity :math:`\dot q_i` per joint and its norm against time."""
    names = [str(n) for n in traj.meta.get("joint_names", [])]
    with _rc():
        fig = _figure()
        ax = fig.axes[0]
        s = _stride(len(traj))
        nv = traj.v.shape[1] if traj.v.ndim == 2 else 0
        for i in range(nv):
            label = (
                names[i]
                if i < len(names) and nv <= 12
                else (f"joint {i + 1}" if nv <= 12 else None)
            )
            ax.plot(traj.t[s], traj.v[s, i], lw=1.0, label=label)
        if nv:
            ax.plot(
                traj.t[s],
                np.linalg.norm(traj.v[s], axis=1),
                color="k",
                lw=1.6,
                ls="--",
                label=r"$\|\dot q\|$",
            )
        ax.set_xlabel("time [s]")
        ax.set_ylabel(r"joint velocity $\dot q$ [rad/s]")
        ax.set_title("Joint velocities")
        _legend(ax, (nv if nv <= 12 else 0) + 1)
        _partial_note(fig, traj)
    return fig


def sigma_min(traj: Trajectory, *, eps: float | None = None) -> Figure:
    r"""Smallest singular value of :math:`J_k N_{k-1}` per level, with :math:`\epsilon`."""
    eps = eps if eps is not None else _eps(traj)
    with _rc():
        fig = _figure()
        ax = fig.axes[0]
        s = _stride(len(traj))
        for k, name in enumerate(traj.level_names):
            ax.plot(traj.t[s], traj.sigma_min[s, k], label=f"level {k + 1}: {name}")
        if eps is not None:
            ax.axhspan(0.0, eps, color="#d62728", alpha=0.08, lw=0)
            ax.axhline(
                eps,
                color="#d62728",
                ls=":",
                lw=1.2,
                label=rf"$\epsilon$ = {eps:g} (damping active below)",
            )
        ax.set_ylim(bottom=0.0)
        ax.set_xlabel("time [s]")
        ax.set_ylabel(r"$\sigma_{min}(J_k N_{k-1})$ [m/rad | 1]")
        ax.set_title("Smallest singular value per level")
        _legend(ax, len(traj.level_names) + (eps is not None))
        _partial_note(fig, traj)
    return fig


def damping(traj: Trajectory) -> Figure:
    r"""Damping factor :math:`\lambda` applied at each level against time."""
    with _rc():
        fig = _figure()
        ax = fig.axes[0]
        s = _stride(len(traj))
        for k, name in enumerate(traj.level_names):
            ax.plot(traj.t[s], traj.damping[s, k], label=f"level {k + 1}: {name}")
        lam = traj.meta.get("inverse_params", {})
        lam_max = lam.get("lambda_max") if isinstance(lam, dict) else None
        if lam_max is not None:
            ax.axhline(
                float(lam_max),
                color="0.4",
                ls=":",
                lw=1.0,
                label=rf"$\lambda_{{max}}$ = {float(lam_max):g}",
            )
        ax.set_ylim(bottom=0.0)
        ax.set_xlabel("time [s]")
        ax.set_ylabel(r"damping $\lambda$ [m/rad | 1]")
        ax.set_title("Damping factor per level")
        _legend(ax, len(traj.level_names) + (lam_max is not None))
        _partial_note(fig, traj)
    return fig


def torques(traj: Trajectory, *, limits: Array | None = None) -> Figure:
    r"""Applied generalized forces :math:`\tau_i` with their limits :math:`\pm\tau_{i,max}`."""
    names = [str(n) for n in traj.meta.get("joint_names", [])]
    with _rc():
        fig = _figure()
        ax = fig.axes[0]
        s = _stride(len(traj))
        nv = traj.tau.shape[1]
        colors = _STYLE["axes.prop_cycle"].by_key()["color"]
        for i in range(nv):
            c = colors[i % len(colors)]
            label = names[i] if i < len(names) else f"joint {i + 1}"
            ax.plot(traj.t[s], traj.tau[s, i], color=c, lw=1.0, label=label if nv <= 12 else None)
            if limits is not None and i < len(limits) and np.isfinite(limits[i]):
                ax.axhline(limits[i], color=c, ls=":", lw=0.8)
                ax.axhline(-limits[i], color=c, ls=":", lw=0.8)
        ax.set_xlabel("time [s]")
        ax.set_ylabel(r"torque $\tau$ [N m]")
        ax.set_title("Joint torques (dotted: limits)")
        _legend(ax, nv if nv <= 12 else 0)
        _partial_note(fig, traj)
    return fig


def _draw_arm(
    ax: Any, pts: Array, segs: Sequence[tuple[int, int]], *, color: Any, alpha: float, lw: float
) -> list[Any]:
    arts = []
    for a, b in segs:
        (ln,) = ax.plot(
            [pts[a, 0], pts[b, 0]],
            [pts[a, 1], pts[b, 1]],
            color=color,
            alpha=alpha,
            lw=lw,
            solid_capstyle="round",
        )
        arts.append(ln)
    (joints,) = ax.plot(pts[1:, 0], pts[1:, 1], "o", ms=3.5, color=color, alpha=alpha)
    arts.append(joints)
    return arts


def snapshots(traj: Trajectory, skel: Skeleton, *, count: int = 8) -> Figure:
    """Stick figures of a planar arm at ``count`` instants with the desired and actual paths."""
    desired = extras_path(traj.extras, DESIRED_PATH_KEYS)
    actual = extras_path(traj.extras, ACTUAL_PATH_KEYS)
    tip = skel.points[:, -1, :]
    if actual is None:
        actual = tip
    with _rc():
        fig = _figure(size=(6.0, 5.0))
        fig.subplots_adjust(left=0.14)
        ax = fig.axes[0]
        cmap = matplotlib.colormaps["viridis"]
        idx = np.linspace(0, len(traj) - 1, min(count, len(traj))).round().astype(int)
        for j, i in enumerate(idx):
            frac = j / max(1, len(idx) - 1)
            _draw_arm(
                ax,
                skel.points[i],
                skel.segments,
                color=cmap(0.1 + 0.8 * frac),
                alpha=0.35 + 0.65 * frac,
                lw=2.2,
            )
        if desired is not None:
            ax.plot(desired[:, 0], desired[:, 1], color="k", ls="--", lw=1.2, label="desired path")
        ax.plot(actual[:, 0], actual[:, 1], color="#d62728", lw=1.4, label="actual path")
        ax.plot([0], [0], "ks", ms=6)
        sm = matplotlib.cm.ScalarMappable(
            cmap=cmap, norm=matplotlib.colors.Normalize(float(traj.t[0]), float(traj.t[-1]))
        )
        fig.colorbar(sm, ax=ax, label="time [s]", shrink=0.8)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_title("Arm snapshots with desired and actual tool path")
        ax.legend(loc="best")
        _partial_note(fig, traj)
    return fig


def tool_path(traj: Trajectory) -> Figure | None:
    """Desired (dashed) and actual tool position per axis against time, or None without data."""
    actual = extras_path(traj.extras, ACTUAL_PATH_KEYS)
    if actual is None:
        return None
    desired = extras_path(traj.extras, DESIRED_PATH_KEYS)
    with _rc():
        fig = _figure()
        ax = fig.axes[0]
        s = _stride(len(traj))
        colors = _STYLE["axes.prop_cycle"].by_key()["color"]
        for i, axis in enumerate("xyz"[: actual.shape[1]]):
            ax.plot(traj.t[s], actual[s, i], color=colors[i], label=f"{axis} actual")
            if desired is not None:
                ax.plot(
                    traj.t[s],
                    desired[s, i],
                    color=colors[i],
                    ls="--",
                    lw=1.0,
                    label=f"{axis} desired",
                )
        ax.set_xlabel("time [s]")
        ax.set_ylabel("tool position [m]")
        ax.set_title("Tool position: desired (dashed) and actual")
        _legend(ax, 6)
        _partial_note(fig, traj)
    return fig


def comparison(
    runs: Sequence[tuple[str, Trajectory]],
    series: Callable[[Trajectory], Array],
    *,
    title: str,
    ylabel: str,
    log: bool = False,
    eps: float | None = None,
) -> Figure:
    """One scalar series of several runs on shared axes.

    Args:
        runs: (label, trajectory) pairs.
        series: maps a trajectory to its (T,) series.
        title: figure title.
        ylabel: y-axis label with units.
        log: log-scale y axis.
        eps: draw a horizontal line at this value (the singular region).
    """
    with _rc():
        fig = _figure()
        ax = fig.axes[0]
        for label, traj in runs:
            y = np.asarray(series(traj), dtype=float)
            s = _stride(len(traj))
            if log:
                ax.semilogy(traj.t[s], np.where(y[s] > LOG_FLOOR, y[s], LOG_FLOOR), label=label)
            else:
                ax.plot(traj.t[s], y[s], label=label)
        if eps is not None:
            ax.axhline(eps, color="#d62728", ls=":", lw=1.2, label=rf"$\epsilon$ = {eps:g}")
        ax.set_xlabel("time [s]")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        _legend(ax, len(runs) + (eps is not None))
    return fig


def figure_png(fig: Figure) -> bytes:
    """Render a figure to PNG bytes."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    return buf.getvalue()


def figures_for(
    traj: Trajectory,
    model: Any | None = None,
    *,
    torque_limits: Array | None = None,
) -> dict[str, Figure]:
    """The figures that apply to a run, keyed by file name (``fig_*.png``).

    Args:
        traj: the run.
        model: its ``pin.Model``, for the stick figures of a planar arm.
        torque_limits: per-joint limits [N m] drawn on the torque figure.
    """
    figs: dict[str, Figure] = {
        "fig_task_errors.png": task_errors(traj),
        "fig_joint_velocities.png": joint_velocities(traj),
        "fig_sigma_min.png": sigma_min(traj),
        "fig_damping.png": damping(traj),
    }
    dynamic = str(traj.meta.get("command_kind", "velocity")) != "velocity" or bool(
        np.any(traj.tau != 0.0)
    )
    if dynamic:
        figs["fig_torques.png"] = torques(traj, limits=torque_limits)
    skel = skeleton(model, traj.q) if model is not None and len(traj) else None
    if skel is not None and skel.planar:
        figs["fig_snapshots.png"] = snapshots(traj, skel)
    else:
        path_fig = tool_path(traj)
        if path_fig is not None:
            figs["fig_tool_path.png"] = path_fig
    return figs


def render_figures(
    traj: Trajectory,
    out_dir: str | Path,
    model: Any | None = None,
    *,
    torque_limits: Array | None = None,
) -> dict[str, Path]:
    """Write the figures of :func:`figures_for` as PNG files (atomically) into ``out_dir``."""
    out = Path(out_dir)
    paths = {}
    for name, fig in figures_for(traj, model, torque_limits=torque_limits).items():
        paths[name] = write_bytes_atomic(out / name, figure_png(fig))
    return paths


# ---------------------------------------------------------------------------- animation
#: Frames per second of the GIF animation.
GIF_FPS = 15
#: Most frames of the GIF (longer runs play faster than real time).
GIF_MAX_FRAMES = 150


def render_gif(traj: Trajectory, model: Any, path: str | Path) -> Path:
    """Animate the motion beside the task errors and joint speed, with a moving cursor.

    Planar arms are drawn as stick figures in x-y, other robots as a 3-D skeleton. The GIF
    plays in real time up to :data:`GIF_MAX_FRAMES` frames at :data:`GIF_FPS`.

    Args:
        traj: the run.
        model: its ``pin.Model``.
        path: the ``.gif`` file to write (atomically).
    """
    from PIL import Image

    n = len(traj)
    duration = float(traj.t[-1] - traj.t[0]) if n > 1 else 0.0
    frames = int(np.clip(round(duration * GIF_FPS), 2, GIF_MAX_FRAMES)) if n > 1 else 1
    idx = np.unique(np.linspace(0, n - 1, frames).round().astype(int))
    skel = skeleton(model, traj.q[idx])
    allpts = skel.points.reshape(-1, 3)
    lo, hi = allpts.min(axis=0), allpts.max(axis=0)
    span = float(np.max(hi - lo)) or 1.0
    centre = 0.5 * (lo + hi)
    desired = extras_path(traj.extras, DESIRED_PATH_KEYS)
    actual = extras_path(traj.extras, ACTUAL_PATH_KEYS)
    speed = np.linalg.norm(traj.v, axis=1)
    images = []
    with _rc():
        fig = Figure(figsize=(9.6, 4.2), dpi=80, layout="constrained")
        canvas = FigureCanvasAgg(fig)
        grid = fig.add_gridspec(2, 2, width_ratios=[1.0, 1.25])
        if skel.planar:
            ax_arm = fig.add_subplot(grid[:, 0])
            ax_arm.set_aspect("equal")
            half = 0.6 * span
            ax_arm.set_xlim(centre[0] - half, centre[0] + half)
            ax_arm.set_ylim(centre[1] - half, centre[1] + half)
            ax_arm.set_xlabel("x [m]")
            ax_arm.set_ylabel("y [m]")
            if desired is not None:
                ax_arm.plot(desired[:, 0], desired[:, 1], "k--", lw=1.0, label="desired")
            if actual is not None:
                ax_arm.plot(
                    actual[:, 0], actual[:, 1], color="#d62728", lw=1.0, alpha=0.6, label="actual"
                )
        else:
            ax_arm = fig.add_subplot(grid[:, 0], projection="3d")
            half = 0.6 * span
            for setter, c in zip((ax_arm.set_xlim, ax_arm.set_ylim, ax_arm.set_zlim), centre):
                setter(c - half, c + half)
            ax_arm.set_xlabel("x [m]")
            ax_arm.set_ylabel("y [m]")
            ax_arm.set_zlabel("z [m]")
            if desired is not None and desired.shape[1] >= 3:
                ax_arm.plot(
                    desired[:, 0], desired[:, 1], desired[:, 2], "k--", lw=1.0, label="desired"
                )
        ax_arm.set_title(traj.meta.get("scenario", "") or "motion")
        ax_err = fig.add_subplot(grid[0, 1])
        for k, name in enumerate(traj.level_names):
            e = traj.level_error[:, k]
            ax_err.semilogy(traj.t, np.where(e > LOG_FLOOR, e, LOG_FLOOR), label=name)
        ax_err.set_ylabel(r"$\|e_k\|$ [m | rad]")
        ax_err.legend(loc="upper right", fontsize=7)
        ax_v = fig.add_subplot(grid[1, 1], sharex=ax_err)
        ax_v.plot(traj.t, speed, color="k")
        ax_v.set_ylabel(r"$\|\dot q\|$ [rad/s]")
        ax_v.set_xlabel("time [s]")
        cursors = [
            ax.axvline(traj.t[0], color="#d62728", lw=1.2, animated=True) for ax in (ax_err, ax_v)
        ]
        if skel.planar:
            stamp = ax_arm.text(0.02, 0.95, "", transform=ax_arm.transAxes, animated=True)
        else:
            stamp = ax_arm.text2D(  # type: ignore[attr-defined]
                0.02, 0.95, "", transform=ax_arm.transAxes, animated=True
            )
        arm_lines: list[Any] = []
        for _ in skel.segments:
            if skel.planar:
                (ln,) = ax_arm.plot(
                    [], [], color="#1f4e79", lw=3.0, animated=True, solid_capstyle="round"
                )
            else:
                (ln,) = ax_arm.plot([], [], [], color="#1f4e79", lw=3.0, animated=True)
            arm_lines.append(ln)
        # Blitting: the axes are drawn once; each frame redraws only the moving artists.
        canvas.draw()
        fig.set_layout_engine("none")
        background = canvas.copy_from_bbox(fig.bbox)
        for f, i in enumerate(idx):
            canvas.restore_region(background)
            pts = skel.points[f]
            for ln, (a, b) in zip(arm_lines, skel.segments):
                if skel.planar:
                    ln.set_data([pts[a, 0], pts[b, 0]], [pts[a, 1], pts[b, 1]])
                else:
                    ln.set_data_3d(
                        [pts[a, 0], pts[b, 0]], [pts[a, 1], pts[b, 1]], [pts[a, 2], pts[b, 2]]
                    )
                ax_arm.draw_artist(ln)
            for c, ax in zip(cursors, (ax_err, ax_v)):
                c.set_xdata([traj.t[i], traj.t[i]])
                ax.draw_artist(c)
            stamp.set_text(f"t = {traj.t[i]:.2f} s")
            ax_arm.draw_artist(stamp)
            canvas.blit(fig.bbox)
            rgba = np.asarray(canvas.buffer_rgba())
            images.append(
                Image.fromarray(rgba[..., :3].copy()).quantize(
                    colors=128, method=Image.Quantize.MEDIANCUT
                )
            )
    buf = io.BytesIO()
    step_ms = int(1000 * max(duration / max(1, len(idx) - 1), 1.0 / GIF_FPS)) if n > 1 else 100
    images[0].save(
        buf,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        loop=0,
        duration=step_ms,
        disposal=2,
    )
    return write_bytes_atomic(path, buf.getvalue())
