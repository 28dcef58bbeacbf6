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
- :func:`comparison`: one series of several runs on shared axes (the demo's comparison);
- :func:`pair_distances`: the distance of each collision pair with :math:`d_s`, beside the
  peers' (pink, mink) closest pair on the same reach;
- :func:`joint_limits`: each joint's margin to its nearer position limit, beside the peers';
- :func:`contact_forces`: each contact's friction ratio :math:`\|f_t\| / (\mu f_n)` against
  the cone (1) and its normal force against 0;
- :func:`torque_ratio`: the largest :math:`|\tau_i| / \tau_{max,i}` against 1;
- :func:`thrusts`: each thruster's planned thrust against its limits, beside the run
  without the thrust level.

:func:`render_figures` writes the ones that apply as PNG; :func:`render_gif` writes an
animation of the motion beside time-synchronised plots with a moving cursor.
"""

from __future__ import annotations

import io
import textwrap
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
from cycler import cycler
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from numpy.typing import NDArray

from taskprio.errors import TaskprioError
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
#: Size of a two-panel figure [in] (the distances and margins, the contact forces).
TALL_FIGSIZE = (8.0, 5.6)
#: Colour of a bound (d_safe, a zero margin, a ratio of 1) and of the band beyond it.
BOUND_COLOR = "#d62728"
#: Colour and line style of each peer's curve, in the order the peers are listed.
PEER_STYLES = (("#e377c2", "--"), ("#17becf", "-."), ("#8c564b", ":"))
#: Largest ratio drawn on a linear axis; a run beyond it (far outside its bound) gets a log
#: axis, on which the bound 1 stays visible beside the excursion.
RATIO_LOG_ABOVE = 10.0
#: Lowest ratio shown on such a log axis.
RATIO_LOG_FLOOR = 1e-3
#: Characters per line of a note beside a figure (why a peer did not run).
NOTE_WIDTH = 44
#: Head room above the closest joint's largest margin in the zoom on the closest joint.
MARGIN_ZOOM = 1.2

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


def _extra(traj: Trajectory, key: str) -> Array | None:
    """``traj.extras[key]`` as a (T, n) array, None when the run did not record it.

    Raises:
        TaskprioError: the array has not one row per tick.
    """
    raw = traj.extras.get(key)
    if raw is None:
        return None
    a = np.asarray(raw, dtype=float)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2 or a.shape[0] != len(traj):
        raise TaskprioError(
            f"extras[{key!r}] must be (T, n) with T = {len(traj)} ticks, got shape {a.shape}"
        )
    return a


def _finite(a: Array) -> Array:
    """``a`` with non-finite entries as NaN (drawn as gaps)."""
    return np.where(np.isfinite(a), a, np.nan)


def _peers(
    traj: Trajectory, key: str, width: int, metrics: Mapping[str, Any] | None
) -> tuple[list[tuple[str, Array]], list[tuple[str, str]]]:
    """The peers run beside a case: their ``<peer>_<key>`` series and why others did not run.

    Args:
        traj: the run; a peer's series is ``traj.extras[f"{peer}_{key}"]`` (T, width).
        key: the series' own name (``pair_distance``, ``limit_margin``).
        width: its number of columns.
        metrics: the run's metrics; ``metrics["extra"]["peers"][peer]["unavailable"]`` is
            why a peer did not run.

    Returns:
        (peer, series) of every peer that ran, (peer, reason) of every peer that did not.
    """
    extra = (metrics or {}).get("extra")
    info = extra.get("peers") if isinstance(extra, Mapping) else None
    info = info if isinstance(info, Mapping) else {}
    suffix = f"_{key}"
    names = [str(p) for p in info] + [
        k[: -len(suffix)]
        for k in traj.extras
        if k.endswith(suffix) and k[: -len(suffix)] not in info
    ]
    ran, missing = [], []
    for peer in names:
        series = _extra(traj, f"{peer}{suffix}")
        entry = info.get(peer)
        if series is not None:
            if series.shape[1] != width:
                raise TaskprioError(
                    f"extras['{peer}{suffix}'] has {series.shape[1]} columns, "
                    f"extras[{key!r}] has {width}"
                )
            ran.append((peer, series))
        elif isinstance(entry, Mapping) and entry.get("unavailable"):
            missing.append((peer, str(entry["unavailable"])))
    return ran, missing


def _bound_band(ax: Any, bound: float, label: str, *, above: bool) -> None:
    """The bound as a dashed line and the side beyond it, up to the axes' edge, shaded.

    Call it once the y limits are set: the band spans to the current edge, which it keeps.
    """
    lo, hi = ax.get_ylim()
    if above:
        ax.axhspan(bound, max(hi, bound), color=BOUND_COLOR, alpha=0.07, lw=0)
    else:
        ax.axhspan(min(lo, bound), bound, color=BOUND_COLOR, alpha=0.07, lw=0)
    ax.axhline(bound, color=BOUND_COLOR, ls="--", lw=1.2, label=label)
    ax.set_ylim(lo, hi)


def _ratio_axis(ax: Any, ratio: Array) -> None:
    """The y axis of a ratio to its bound 1: linear from 0, log beyond :data:`RATIO_LOG_ABOVE`."""
    finite = ratio[np.isfinite(ratio)]
    peak = float(finite.max()) if finite.size else 0.0
    if peak > RATIO_LOG_ABOVE:
        ax.set_yscale("log")
        ax.set_ylim(RATIO_LOG_FLOOR, 2.0 * peak)
    else:
        ax.set_ylim(0.0, max(1.15, 1.05 * peak))


def _margin_figure(
    traj: Trajectory,
    ours: Array,
    labels: Sequence[str],
    peers: Sequence[tuple[str, Array]],
    missing: Sequence[tuple[str, str]],
    *,
    bound: float,
    bound_label: str,
    zoom_top: float,
    title: str,
    ylabel: str,
    what: str,
    fmt: Callable[[float], str],
) -> Figure:
    """Each item's margin over time (top) and the smallest over items, ours and the peers'.

    The bottom panel zooms on ``[min(0, lowest), zoom_top]`` (raised to show every run's
    closest approach) so that a margin near the bound is visible; both panels draw the bound
    dashed with the forbidden side (below it) shaded.

    Args:
        traj: the run.
        ours: (T, n) our margin of each item (a pair's distance, a joint's limit margin).
        labels: the n items' names.
        peers: (peer, (T, n) margins) of the peers that ran.
        missing: (peer, why it did not run), written on the figure.
        bound: the value the margins must stay above.
        bound_label: the bound's legend entry.
        zoom_top: top of the zoomed panel.
        title: the figure's title.
        ylabel: the margins' axis label with units.
        what: the items' noun for the legend ("pairs", "joints").
        fmt: a margin with its unit, for the legend.
    """
    s = _stride(len(traj))
    t = traj.t[s]
    closest = [("ours", ours.min(axis=1))] + [(p, a.min(axis=1)) for p, a in peers]
    lows = [float(np.min(c[np.isfinite(c)])) for _, c in closest if np.isfinite(c).any()]
    upper = max([zoom_top, *(1.1 * x for x in lows)])
    floor = min([bound, 0.0, *lows])
    floor -= 0.04 * (upper - floor)
    with _rc():
        fig = _figure(2, 1, size=TALL_FIGSIZE)
        fig.subplots_adjust(hspace=0.35, right=0.66)
        top, bottom = fig.axes
        bottom.sharex(top)
        for i, label in enumerate(labels):
            top.plot(t, _finite(ours[s, i]), lw=1.0, label=label)
        top.plot(t, _finite(closest[0][1][s]), color="k", lw=1.8, label=f"ours: closest of {what}")
        top.set_ylim(bottom=floor)
        _bound_band(top, bound, bound_label, above=False)
        for k, (who, series) in enumerate(closest):
            color, ls = ("k", "-") if k == 0 else PEER_STYLES[(k - 1) % len(PEER_STYLES)]
            finite = series[np.isfinite(series)]
            low = fmt(float(finite.min())) if finite.size else "no finite value"
            below = int(np.count_nonzero(finite < bound))
            note = f"min {low}" + (f", {below} ticks below" if below else "")
            bottom.plot(t, _finite(series[s]), color=color, ls=ls, lw=1.6, label=f"{who} ({note})")
        bottom.set_ylim(floor, upper)
        _bound_band(bottom, bound, bound_label, above=False)
        if missing:
            # under the legend, outside the axes: the note never hides a curve
            bottom.text(
                1.01,
                0.0,
                "\n".join(textwrap.fill(f"{p} not run: {why}", NOTE_WIDTH) for p, why in missing),
                transform=bottom.transAxes,
                va="bottom",
                fontsize=7.5,
                color="#b00020",
            )
        top.set_ylabel(ylabel)
        top.set_title(title)
        bottom.set_title(
            f"closest of {what} at each tick, ours beside the peers (zoom)", fontsize=9.5
        )
        bottom.set_ylabel(ylabel)
        bottom.set_xlabel("time [s]")
        for ax in (top, bottom):
            ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7.5)
        _partial_note(fig, traj)
    return fig


def pair_distances(traj: Trajectory, *, metrics: Mapping[str, Any] | None = None) -> Figure | None:
    r"""The distance of each collision pair against time, with :math:`d_s`, or None.

    Draws ``extras["pair_distance"]`` (T, P): the smallest distance :math:`d_p(t)` [m] of each
    pair named in ``meta["pairs"]`` (``"body|obstacle"``), with the safety distance
    :math:`d_s` = ``meta["d_safe"]`` [m] that the velocity damper of Faverjon and Tournassoud
    keeps (dashed; shaded below). The lower panel compares :math:`\min_p d_p(t)` with each
    peer's, ``extras["<peer>_pair_distance"]`` measured on its own configurations, zoomed on
    :math:`[0, d_i]` (``meta["d_influence"]``, the damper's range).

    Args:
        traj: the run.
        metrics: its metrics; a peer that did not run is named on the figure with the reason
            in ``metrics["extra"]["peers"][peer]["unavailable"]``.

    Returns:
        The figure, None when the run records no ``pair_distance`` (or no pair).

    Raises:
        TaskprioError: ``meta["pairs"]`` does not name every column, or a peer's series has
            another width.
    """
    ours = _extra(traj, "pair_distance")
    if ours is None or ours.shape[1] == 0:
        return None
    pairs = [str(p) for p in traj.meta.get("pairs", [])] or [
        f"pair {i + 1}" for i in range(ours.shape[1])
    ]
    if len(pairs) != ours.shape[1]:
        raise TaskprioError(
            f"meta['pairs'] names {len(pairs)} pairs, extras['pair_distance'] has "
            f"{ours.shape[1]} columns"
        )
    d_safe = float(traj.meta.get("d_safe", 0.0))
    d_influence = float(traj.meta.get("d_influence", 5.0 * d_safe))
    peers, missing = _peers(traj, "pair_distance", ours.shape[1], metrics)
    return _margin_figure(
        traj,
        ours,
        [p.replace("|", " – ") for p in pairs],
        peers,
        missing,
        bound=d_safe,
        bound_label=rf"$d_s$ = {1e3 * d_safe:g} mm",
        zoom_top=max(d_influence, 2.0 * d_safe),
        title="Collision pairs: distance against the safety distance $d_s$",
        ylabel="distance [m]",
        what="pairs",
        fmt=lambda x: f"{1e3 * x:.1f} mm",
    )


def joint_limits(traj: Trajectory, *, metrics: Mapping[str, Any] | None = None) -> Figure | None:
    r"""Each joint's margin to its nearer position limit against time, with 0, or None.

    Draws ``extras["limit_margin"]`` (T, nv): :math:`\min(q_i - q_{i,min}, q_{i,max} - q_i)`
    [rad for revolute joints, m for prismatic ones], negative beyond a limit (shaded). The
    lower panel compares the smallest margin over joints with each peer's
    (``extras["<peer>_limit_margin"]``), zoomed on the range of those (:data:`MARGIN_ZOOM`
    times their largest value).

    Args:
        traj: the run.
        metrics: its metrics (a peer that did not run is named with the reason).

    Returns:
        The figure, None when the run records no ``limit_margin`` (or no joint).

    Raises:
        TaskprioError: a peer's series has another width than ours.
    """
    ours = _extra(traj, "limit_margin")
    if ours is None or ours.shape[1] == 0:
        return None
    names = [str(n) for n in traj.meta.get("joint_names", [])]
    if len(names) != ours.shape[1]:
        names = [f"joint {i + 1}" for i in range(ours.shape[1])]
    peers, missing = _peers(traj, "limit_margin", ours.shape[1], metrics)
    closest = np.concatenate([a.min(axis=1) for a in [ours, *(p for _, p in peers)]])
    closest = closest[np.isfinite(closest)]
    return _margin_figure(
        traj,
        ours,
        names,
        peers,
        missing,
        bound=0.0,
        bound_label="limit (margin 0)",
        zoom_top=MARGIN_ZOOM * float(closest.max()) if closest.size else 1.0,
        title="Joint position limits: margin to the nearer limit, against 0",
        ylabel="margin [rad | m]",
        what="joints",
        fmt=lambda x: f"{x:.3g}",
    )


def _constraints_off(traj: Trajectory) -> str:
    """A title's note for a run whose controller had its constraint levels switched off."""
    off = traj.meta.get("constraints") is False
    return "\nconstraint levels off: forces reported, torques clipped" if off else ""


def contact_forces(traj: Trajectory) -> Figure | None:
    r"""Each contact's force against its friction cone and against 0, or None.

    Top: the friction ratio :math:`\|f_t\| / (\mu f_n)` (``extras["friction_ratio"]``,
    (T, n_c), :math:`\mu` = ``meta["friction"]``) against the cone's boundary 1 (shaded
    outside; a gap where :math:`f_n \le 0`, where the ratio is undefined). Bottom: the normal
    force :math:`f_n = n^T f` [N] (``extras["normal_force"]``, (T, n_c), > 0 pushes the robot
    up) against 0 (shaded below: the contact would pull). A run with ``meta["constraints"]``
    false (the contact and torque levels off) says so in the title; ratios beyond
    :data:`RATIO_LOG_ABOVE` are drawn on a log axis.

    Returns:
        The figure (one panel without normal forces), None without ``friction_ratio``.

    Raises:
        TaskprioError: the normal forces are recorded for another number of contacts.
    """
    ratio = _extra(traj, "friction_ratio")
    if ratio is None:
        return None
    fn = _extra(traj, "normal_force")
    if fn is not None and fn.shape[1] != ratio.shape[1]:
        raise TaskprioError(
            f"extras['normal_force'] has {fn.shape[1]} contacts, "
            f"extras['friction_ratio'] has {ratio.shape[1]}"
        )
    mu = traj.meta.get("friction")
    facets = traj.meta.get("facets")
    cone = "friction cone" + (rf" ($\mu$ = {float(mu):g})" if mu is not None else "")
    if facets is not None:
        cone += f", {int(facets)}-face pyramids"
    off = _constraints_off(traj)
    s = _stride(len(traj))
    with _rc():
        fig = _figure(2 if fn is not None else 1, 1, size=TALL_FIGSIZE)
        fig.subplots_adjust(hspace=0.35, right=0.72, top=0.86 if off else MARGINS["top"])
        ax = fig.axes[0]
        for i in range(ratio.shape[1]):
            r = _finite(ratio[:, i])
            peak = float(np.nanmax(r)) if np.isfinite(r).any() else float("nan")
            ax.plot(traj.t[s], r[s], label=f"contact {i + 1} (max {peak:.3g})")
        _ratio_axis(ax, ratio)
        _bound_band(ax, 1.0, "cone boundary (1)", above=True)
        ax.set_ylabel(r"$\|f_t\| / (\mu f_n)$ [1]")
        ax.set_title(f"Contact forces against the {cone}{off}")
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0))
        if fn is not None:
            axn = fig.axes[1]
            axn.sharex(ax)
            for i in range(fn.shape[1]):
                axn.plot(traj.t[s], fn[s, i], label=f"contact {i + 1} (min {fn[:, i].min():.4g} N)")
            # 0 in view with a margin below it: the unilateral bound is what the panel shows
            axn.set_ylim(bottom=min(0.0, float(fn.min())) - 0.05 * float(np.abs(fn).max()))
            _bound_band(axn, 0.0, "0 (unilateral)", above=False)
            axn.set_ylabel("normal force $f_n$ [N]")
            axn.set_title("normal forces against 0", fontsize=9.5)
            axn.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0))
        fig.axes[-1].set_xlabel("time [s]")
        _partial_note(fig, traj)
    return fig


def torque_ratio(traj: Trajectory) -> Figure | None:
    r"""The largest :math:`|\tau_i| / \tau_{max,i}` of the commanded torques against 1, or None.

    Draws ``extras["torque_ratio"]`` (T, 1): the largest ratio over the actuated joints of the
    torque the hierarchy commands, before any clipping, to the controller's limit (a fraction
    ``meta["torque_scale"]`` of the robot's where the run says so); above 1 is shaded, and
    a run with ``meta["constraints"]`` false says so in the title. Ratios beyond
    :data:`RATIO_LOG_ABOVE` are drawn on a log axis.

    Returns:
        The figure, None when the run records no ``torque_ratio``.

    Raises:
        TaskprioError: ``torque_ratio`` is not one value per tick.
    """
    ratio = _extra(traj, "torque_ratio")
    if ratio is None:
        return None
    if ratio.shape[1] != 1:
        raise TaskprioError(f"extras['torque_ratio'] must be (T, 1), got shape {ratio.shape}")
    r = _finite(ratio[:, 0])
    scale = traj.meta.get("torque_scale")
    limit = r"$\tau_{max}$" + (f" = {float(scale):g} × the robot's limits" if scale else "")
    off = _constraints_off(traj)
    s = _stride(len(traj))
    with _rc():
        fig = _figure()
        fig.subplots_adjust(top=0.8 if off else MARGINS["top"])  # room for the note's line
        ax = fig.axes[0]
        peak = float(np.nanmax(r)) if np.isfinite(r).any() else 0.0
        ax.plot(traj.t[s], r[s], color="k", label=f"commanded, before clipping (max {peak:.3g})")
        _ratio_axis(ax, r)
        _bound_band(ax, 1.0, "limit (1)", above=True)
        ax.set_xlabel("time [s]")
        ax.set_ylabel(r"$\max_i |\tau_i| / \tau_{max,i}$ [1]")
        ax.set_title(f"Largest joint torque against its limit ({limit}){off}")
        ax.legend(loc="best")
        _partial_note(fig, traj)
    return fig


def _thrust_limits(traj: Trajectory, p: int) -> tuple[Array, Array] | None:
    """``meta["thrust_min"]``, ``meta["thrust_max"]`` as (p,) arrays, None when not recorded.

    A number stands for every thruster.

    Raises:
        TaskprioError: limits recorded for another number of thrusters.
    """
    lo, hi = traj.meta.get("thrust_min"), traj.meta.get("thrust_max")
    if lo is None or hi is None:
        return None
    out = []
    for key, value in (("thrust_min", lo), ("thrust_max", hi)):
        a = np.asarray(value, dtype=float)
        if a.ndim == 0:
            a = np.full(p, float(a))
        if a.shape != (p,):
            raise TaskprioError(f"meta[{key!r}] has {a.size} entries for {p} thrusters")
        out.append(a)
    return out[0], out[1]


def _thrust_panel(
    ax: Any, traj: Trajectory, thrust: Array, limits: tuple[Array, Array] | None
) -> None:
    """Each thruster's thrust against time, with its limits (one band when they are shared)."""
    s = _stride(len(traj))
    # the bound's red is kept for the limits
    colors = [c for c in _STYLE["axes.prop_cycle"].by_key()["color"] if c != BOUND_COLOR]
    for j in range(thrust.shape[1]):
        u = _finite(thrust[:, j])
        ax.plot(traj.t[s], u[s], color=colors[j % len(colors)], lw=1.1, label=f"T{j + 1}")
    if limits is None:
        return
    lo, hi = limits
    finite = thrust[np.isfinite(thrust)]
    top = max(float(hi.max()), float(finite.max()) if finite.size else 0.0)
    bottom = min(float(lo.min()), float(finite.min()) if finite.size else 0.0)
    pad = 0.08 * max(top - bottom, 1.0)
    ax.set_ylim(bottom - pad, top + pad)
    if np.all(lo == lo[0]) and np.all(hi == hi[0]):
        _bound_band(ax, float(hi[0]), f"$u_{{max}}$ = {hi[0]:g} N", above=True)
        _bound_band(ax, float(lo[0]), f"$u_{{min}}$ = {lo[0]:g} N", above=False)
        return
    for j in range(thrust.shape[1]):
        for bound in (lo[j], hi[j]):
            ax.axhline(bound, color=colors[j % len(colors)], ls="--", lw=0.9)


def thrusts(traj: Trajectory) -> Figure | None:
    r"""Each thruster's planned thrust against its limits, and the run without the level, or None.

    Top: ``extras["commanded_thrust"]`` (T, p) [N], the thrusts the controller planned
    (:math:`u = P S \tau`, before the plant's allocator), against
    ``meta["thrust_min"]``/``meta["thrust_max"]`` (shaded beyond). Bottom, when recorded:
    the same reach's planned thrusts with the thrust level switched the other way
    (``extras["free_commanded_thrust"]``: without it; ``"bounded_commanded_thrust"``: with
    it), on the same axes.

    Returns:
        The figure, None when the run records no ``commanded_thrust``.

    Raises:
        TaskprioError: the other run's thrusts or the limits are for another number of
            thrusters.
    """
    ours = _extra(traj, "commanded_thrust")
    if ours is None:
        return None
    p = ours.shape[1]
    limits = _thrust_limits(traj, p)
    other, other_label = None, ""
    for key, label in (
        ("free_commanded_thrust", "without the thrust level (the plant's allocator saturates)"),
        ("bounded_commanded_thrust", "with the thrust level on top"),
    ):
        got = _extra(traj, key)
        if got is not None:
            if got.shape[1] != p:
                raise TaskprioError(f"extras[{key!r}] has {got.shape[1]} thrusters, not {p}")
            other, other_label = got, label
    bounded = traj.meta.get("thrust_limits")
    title = "with the thrust level on top" if bounded is not False else "without the thrust level"
    with _rc():
        fig = _figure(2 if other is not None else 1, 1, size=TALL_FIGSIZE)
        fig.subplots_adjust(hspace=0.4, right=0.8)
        ax = fig.axes[0]
        _thrust_panel(ax, traj, ours, limits)
        ax.set_ylabel("thrust [N]")
        ax.set_title(f"Planned thrust per thruster, {title}")
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0))
        if other is not None:
            axo = fig.axes[1]
            axo.sharex(ax)
            _thrust_panel(axo, traj, other, limits)
            axo.set_ylabel("thrust [N]")
            axo.set_title(f"the same reach {other_label}", fontsize=9.5)
        fig.axes[-1].set_xlabel("time [s]")
        _partial_note(fig, traj)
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
    metrics: Mapping[str, Any] | None = None,
) -> dict[str, Figure]:
    """The figures that apply to a run, keyed by file name (``fig_*.png``).

    Besides the figures every run gets, a run that records them gets
    ``fig_pair_distances.png`` (``extras["pair_distance"]``), ``fig_joint_limits.png``
    (``extras["limit_margin"]``), ``fig_contact_forces.png`` (``extras["friction_ratio"]``)
    ``fig_torque_ratio.png`` (``extras["torque_ratio"]``) and ``fig_thrusts.png``
    (``extras["commanded_thrust"]``).

    Args:
        traj: the run.
        model: its ``pin.Model``, for the stick figures of a planar arm.
        torque_limits: per-joint limits [N m] drawn on the torque figure.
        metrics: the run's metrics (``metrics.json``): the reason a peer of a comparison did
            not run is written on its figures.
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
    for name, fig in (
        ("fig_pair_distances.png", pair_distances(traj, metrics=metrics)),
        ("fig_joint_limits.png", joint_limits(traj, metrics=metrics)),
        ("fig_contact_forces.png", contact_forces(traj)),
        ("fig_torque_ratio.png", torque_ratio(traj)),
        ("fig_thrusts.png", thrusts(traj)),
    ):
        if fig is not None:
            figs[name] = fig
    return figs


def render_figures(
    traj: Trajectory,
    out_dir: str | Path,
    model: Any | None = None,
    *,
    torque_limits: Array | None = None,
    metrics: Mapping[str, Any] | None = None,
) -> dict[str, Path]:
    """Write the figures of :func:`figures_for` as PNG files (atomically) into ``out_dir``."""
    out = Path(out_dir)
    paths = {}
    for name, fig in figures_for(traj, model, torque_limits=torque_limits, metrics=metrics).items():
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
