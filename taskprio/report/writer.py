"""Write the outputs of a run (or of a comparison) into a folder, atomically.

:func:`write_run` writes ``metrics.json``, ``trajectory.npz``, the ``fig_*.png`` figures,
optionally ``animation.gif``, and ``report.html``; :func:`write_comparison` does the same for
several runs side by side (the demo). Both stage every file and commit them together through
:class:`~taskprio.report._io.RunOutput`: the folder is taskprio's own (a folder holding anything
else is refused), an earlier run in it is replaced only with ``force=True``, and the new run
replaces it in one rename, so the folder never mixes two runs.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from taskprio.report import figures as F
from taskprio.report._io import RunOutput, safe_component, write_json_atomic
from taskprio.report.html import RunSection, render_report
from taskprio.report.metrics import compute_metrics
from taskprio.report.replay import build_scene
from taskprio.robot import Robot
from taskprio.sim.trajectory import Trajectory

__all__ = [
    "COMPARISON_SCHEMA",
    "RunOutput",
    "RunOutputs",
    "run_metrics",
    "safe_component",
    "write_comparison",
    "write_run",
]

#: Schema tag of a comparison's ``metrics.json`` (``runs`` holds per-run metrics).
COMPARISON_SCHEMA = "taskprio-comparison-1"


@dataclass
class RunOutputs:
    """Where a run's files went and its metrics."""

    out_dir: Path
    report: Path
    files: list[Path]
    metrics: dict[str, Any]


def _version() -> str:
    from taskprio import __version__

    return __version__


def _subtitle(m: Mapping[str, Any]) -> str:
    return (
        f"{m.get('robot')} · {m.get('method')} · {m.get('inverse')} · plant "
        f"{m.get('plant')} · {m.get('simulated_time') or 0:.3g} s"
    )


def run_metrics(
    traj: Trajectory,
    robot: Robot,
    *,
    scenario: str,
    wall_time_s: float | None,
    extra: Mapping[str, Any] | None = None,
    duration: float | None = None,
) -> dict[str, Any]:
    """The metrics of a run, with the robot's torque limits."""
    return compute_metrics(
        traj,
        scenario=scenario,
        duration=duration,
        torque_limits=robot.torque_limits,
        wall_time_s=wall_time_s,
        extra=extra,
    )


def _open(out_dir: str | Path | RunOutput, force: bool) -> RunOutput:
    return out_dir if isinstance(out_dir, RunOutput) else RunOutput(out_dir, force=force)


def write_run(
    out_dir: str | Path | RunOutput,
    traj: Trajectory,
    robot: Robot,
    metrics: dict[str, Any],
    *,
    settings: Mapping[str, Any] | None = None,
    gif: bool = False,
    description: str = "",
    force: bool = False,
) -> RunOutputs:
    """Write every output of one run into ``out_dir`` and return where they went.

    Args:
        out_dir: the folder, or a :class:`~taskprio.report._io.RunOutput` opened on it
            before the run (which checked the folder and holds its lock).
        traj: the run.
        robot: its robot (figures, 3-D replay).
        metrics: its metrics (:func:`run_metrics`).
        settings: the settings the report lists.
        gif: also write ``animation.gif``.
        description: the report's introduction.
        force: replace an earlier taskprio run in ``out_dir`` (a path only).

    Raises:
        TaskprioError: the folder holds foreign files, an earlier run (without ``force``),
            cannot be written, or lacks space; nothing is changed then.
    """
    out = _open(out_dir, force)
    # A robot that does not match the recorded configurations gets no stick figures or replay.
    matches = len(traj) > 0 and traj.q.shape[1] == robot.nq
    try:
        traj.save(out.path("trajectory.npz"))
        write_json_atomic(out.path("metrics.json"), metrics)
        figs = F.figures_for(
            traj,
            robot.model if matches else None,
            torque_limits=robot.torque_limits,
            metrics=metrics,
        )
        pngs = {name: F.figure_png(fig) for name, fig in figs.items()}
        for name, data in pngs.items():
            out.path(name).write_bytes(data)
        if gif and matches and len(traj) > 1:
            F.render_gif(traj, robot.model, out.path("animation.gif"))
            pngs["animation.gif"] = out.path("animation.gif").read_bytes()
        scenes = (
            [build_scene(robot, traj, label=str(metrics.get("scenario", "")))] if matches else []
        )
        page = render_report(
            title=str(metrics.get("scenario") or "taskprio run"),
            subtitle=_subtitle(metrics),
            intro=description,
            runs=[
                RunSection(str(metrics.get("scenario", "run")), metrics, pngs, dict(settings or {}))
            ],
            scenes=scenes,
            version=_version(),
        )
        out.path("report.html").write_text(page, encoding="utf-8")
        files = out.commit()
    except BaseException:
        out.abort()
        raise
    return RunOutputs(out.out_dir, out.out_dir / "report.html", files, metrics)


def write_comparison(
    out_dir: str | Path | RunOutput,
    runs: Sequence[tuple[str, Trajectory, Robot, dict[str, Any]]],
    *,
    title: str,
    intro: str = "",
    groups: Sequence[tuple[str, Sequence[str], int]] = (),
    eps: float | None = None,
    force: bool = False,
) -> RunOutputs:
    """Write a comparison of several runs: one report, per-run trajectories and metrics.

    Args:
        out_dir: the folder, or a :class:`~taskprio.report._io.RunOutput` opened on it.
        runs: (label, trajectory, robot, metrics) per run.
        title: report heading.
        intro: a paragraph under it.
        groups: (group title, labels, level index) for comparison figures: joint speed,
            task error and smallest singular value of that level, per group of runs.
        eps: singular region drawn on the singular-value figures.
        force: replace an earlier taskprio run in ``out_dir`` (a path only).

    Raises:
        TaskprioError: as :func:`write_run`.
    """
    out = _open(out_dir, force)
    try:
        table = []
        for label, traj, _robot, m in runs:
            traj.save(out.path(f"{safe_component(label)}/trajectory.npz"))
            table.append((label, m))
        write_json_atomic(
            out.path("metrics.json"),
            {"schema": COMPARISON_SCHEMA, "runs": {label: m for label, m in table}},
        )
        by_label = {label: traj for label, traj, _, _ in runs}
        comp: dict[str, bytes] = {}
        for gi, (gtitle, labels, level) in enumerate(groups):
            sel = [(lb, by_label[lb]) for lb in labels if lb in by_label]
            if not sel:
                continue
            name = sel[0][1].level_names[level] if level < len(sel[0][1].level_names) else ""

            def speed(t: Trajectory) -> np.ndarray:
                return np.linalg.norm(t.v, axis=1)

            def error(t: Trajectory, k: int = level) -> np.ndarray:
                return t.level_error[:, k]

            def sigma(t: Trajectory, k: int = level) -> np.ndarray:
                return t.sigma_min[:, k]

            for kind, fig in (
                (
                    "speed",
                    F.comparison(
                        sel,
                        speed,
                        title=f"{gtitle}: joint speed",
                        ylabel=r"$\|\dot q\|$ [rad/s]",
                        log=True,
                    ),
                ),
                (
                    "error",
                    F.comparison(
                        sel,
                        error,
                        title=f"{gtitle}: error of level {level + 1} ({name})",
                        ylabel=r"$\|e\|$ [m | rad]",
                        log=True,
                    ),
                ),
                (
                    "sigma",
                    F.comparison(
                        sel,
                        sigma,
                        title=f"{gtitle}: σ_min of level {level + 1} ({name})",
                        ylabel=r"$\sigma_{min}(J_k N_{k-1})$",
                        eps=eps,
                    ),
                ),
            ):
                fname = f"fig_compare_{gi}_{kind}.png"
                comp[fname] = F.figure_png(fig)
                out.path(fname).write_bytes(comp[fname])
        sections = []
        scenes = []
        for label, traj, robot, m in runs:
            figs = F.figures_for(traj, robot.model, torque_limits=robot.torque_limits, metrics=m)
            sections.append(RunSection(label, m, {n: F.figure_png(f) for n, f in figs.items()}, {}))
            scenes.append(build_scene(robot, traj, label=label))
        page = render_report(
            title=title,
            subtitle=f"{len(runs)} runs",
            intro=intro,
            runs=sections,
            scenes=scenes,
            comparison=table,
            comparison_figures=comp,
            version=_version(),
        )
        page = (
            page.replace("<section><details class='run' open>", "<section><details class='run'>", 1)
            if len(runs) > 1
            else page
        )
        out.path("report.html").write_text(page, encoding="utf-8")
        files = out.commit()
    except BaseException:
        out.abort()
        raise
    return RunOutputs(
        out.out_dir,
        out.out_dir / "report.html",
        files,
        {"schema": COMPARISON_SCHEMA, "runs": dict(table)},
    )
