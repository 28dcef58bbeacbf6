"""The ``taskprio`` command: ``list``, ``run``, ``demo``, ``sweep`` and ``bench``.

``taskprio run NAME_OR_FILE`` runs a built-in scenario or a scenario file and writes
``metrics.json``, ``trajectory.npz``, the figures and ``report.html`` into a folder that
taskprio owns (see :class:`taskprio.report.writer.RunOutput`); ``taskprio demo`` runs the
singularity comparison; ``taskprio list`` shows the built-in scenarios; ``taskprio sweep`` runs
a parameter sweep. The output folder is checked before anything is simulated. SIGINT (Ctrl-C)
and SIGTERM end a run the same way: the ticks computed so far are saved, marked partial; a
second signal while the files are written abandons them (the folder keeps what it had).
Everything printed that comes from the user (names, paths, messages) is printed as it is,
never read as rich markup. Exit status: :data:`EXIT_CODES`.
"""

from __future__ import annotations

import argparse
import importlib
import json
import signal
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from types import FrameType
from typing import Any

from taskprio.errors import TaskprioError

# The run's size estimate and the message of a failed write, public here as before.
from taskprio.scenarios.runner import OUTPUT_BYTES_PER_TICK
from taskprio.scenarios.runner import WRITE_FAILED as WRITE_FAILED

#: Where runs are written without ``--out``: ``./taskprio-out/<scenario>/``.
DEFAULT_OUT = Path("taskprio-out")

#: Exit status: the run completed and was written.
EXIT_OK = 0
#: Exit status: bad input (scenario, option value, output folder); nothing was written.
EXIT_BAD_INPUT = 1
#: Exit status: the command line itself is wrong (unknown option, missing argument).
EXIT_USAGE = 2
#: Exit status: the run diverged; the partial run (the ticks until then) is written.
EXIT_DIVERGED = 3
#: Exit status after SIGINT (128 + 2) and SIGTERM (128 + 15); the partial run is written.
EXIT_INTERRUPTED, EXIT_TERMINATED = 128 + signal.SIGINT, 128 + signal.SIGTERM
#: The exit codes, as ``--help`` and the README list them.
EXIT_CODES = (
    f"exit status: {EXIT_OK} complete, {EXIT_BAD_INPUT} bad input (nothing written), "
    f"{EXIT_USAGE} usage error, {EXIT_DIVERGED} diverged (partial run kept), "
    f"{EXIT_INTERRUPTED} / {EXIT_TERMINATED} interrupted by SIGINT / SIGTERM (partial run kept)"
)

#: Messages of the command line's own errors (``str.format`` fields in braces).
DURATION_TOO_LONG = "--duration {value:g} s exceeds the longest run, {limit:g} s"
INTERRUPTED_BEFORE = "interrupted before any tick was recorded; nothing written"
INTERRUPTED_WRITING = "interrupted while writing; the output folder keeps what it had"
INTERRUPTED_AFTER_WRITING = "interrupted while writing, after the run was written in full"
SIMULATING = (
    "simulating {name}: {ticks} ticks (SIGINT or SIGTERM stops it, keeping the ticks so far)"
)
DIVERGED_NOTHING = "{reason}; no tick was recorded, nothing written"
FORCE_HELP = "replace an earlier taskprio run in the output folder (never other files)"
BENCH_MISSING = (
    "the benchmarks are not available in this installation (module taskprio.bench is missing)"
)


def _console(stderr: bool = False) -> Any:
    """A rich console that prints text as it is (no markup, emoji codes or highlighting)."""
    from rich.console import Console

    opts: dict[str, Any] = {"stderr": stderr, "highlight": False, "soft_wrap": False}
    console = Console(markup=False, emoji=False, **opts)
    if not console.is_terminal:
        # Piped or logged output: wide enough that the tables are not cut.
        console = Console(markup=False, emoji=False, width=160, **opts)
    return console


def _say(console: Any, text: str, style: str = "") -> None:
    """Print ``text`` literally, in ``style`` (a rich style such as ``"red"``)."""
    from rich.text import Text

    console.print(Text(text, style=style))


def _error(text: str) -> None:
    """Print one error line on stderr, never wrapped (scripts read it whole)."""
    from rich.text import Text

    _console(stderr=True).print(Text("error: ", style="red") + Text(text), soft_wrap=True)


class _Stop:
    """The handler of SIGINT and SIGTERM during a run.

    While ``armed`` (the simulation) a signal raises ``KeyboardInterrupt``, which the
    simulation turns into a partial run; afterwards (writing) the first signal is only
    recorded, so the ticks so far are written, and a second one raises.

    Attributes:
        signum: the last signal received (None if none).
        count: how many were received.
        armed: whether the next signal raises.
    """

    def __init__(self) -> None:
        self.signum: int | None = None
        self.count = 0
        self.armed = True

    def __call__(self, signum: int, frame: FrameType | None) -> None:
        self.signum = signum
        self.count += 1
        if self.armed or self.count > 1:
            raise KeyboardInterrupt

    def exit_code(self, default: int) -> int:
        """128 + the signal received, or ``default`` without one."""
        return default if self.signum is None else 128 + self.signum


@contextmanager
def _stop_signals() -> Iterator[_Stop]:
    """Handle SIGINT and SIGTERM with one :class:`_Stop` inside the block.

    Main thread only: elsewhere signals cannot be handled, and the block runs with the handlers
    in place.
    """
    stop = _Stop()
    try:
        previous = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    except ValueError:  # not the main thread
        yield stop
        return
    try:
        yield stop
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def _fmt(x: Any) -> str:
    if x is None:
        return "–"
    if isinstance(x, float):
        if x == 0.0:
            return "0"
        return f"{x:.3e}" if abs(x) >= 1e4 or abs(x) < 1e-3 else f"{x:.4g}"
    return str(x)


# ----------------------------------------------------------------------------- run
def summary_table(metrics: dict[str, Any]) -> Any:
    """The per-level summary of a run as a rich table."""
    from rich.table import Table

    us = metrics.get("controller_us") or {}
    table = Table(
        title=f"{metrics['scenario']} · {metrics['robot']} · {metrics['method']} · "
        f"{metrics['inverse']} · {metrics['plant']}",
        title_justify="left",
    )
    for col in ("level", "RMS error", "max error", "final error", "min σ", "peak λ"):
        table.add_column(col, justify="left" if col == "level" else "right")
    for k, lv in enumerate(metrics["levels"]):
        table.add_row(
            f"{k + 1}. {lv['name']}",
            _fmt(lv["rms_error"]),
            _fmt(lv["max_error"]),
            _fmt(lv["final_error"]),
            _fmt(lv["min_sigma"]),
            _fmt(lv["peak_damping"]),
        )
    table.caption = (
        f"peak joint speed {_fmt(metrics['peak_joint_speed'])} rad/s · smallest σ "
        f"{_fmt(metrics['min_sigma'])} · peak damping {_fmt(metrics['peak_damping'])}"
        f" · controller {_fmt(us.get('median'))} µs/tick (median), "
        f"{_fmt(us.get('p99'))} (p99)"
    )
    if metrics.get("peak_torque") is not None:
        table.caption += f" · peak torque {_fmt(metrics['peak_torque'])} N m"
    table.caption_justify = "left"
    return table


def _check_timing(args: argparse.Namespace) -> None:
    """The command line's --duration and --dt against the limits every run obeys."""
    from taskprio.scenarios.schema import MAX_DURATION
    from taskprio.sim.simulate import check_dt, check_run_length

    if args.duration is not None and args.duration > MAX_DURATION:
        raise TaskprioError(DURATION_TOO_LONG.format(value=args.duration, limit=MAX_DURATION))
    if args.dt is not None:
        check_dt(args.dt, "--dt")
        if args.duration is not None:
            check_run_length(args.dt, args.duration)


def _progress(
    bar: Callable[[float, float], None] | None,
    announce: Callable[[int], None] | None = None,
) -> Callable[[float, float], None]:
    """The run's progress callback.

    ``announce(ticks)`` at the first tick (the tick count is then known), then
    ``bar(t, total)`` at every tick.
    """
    state = {"ticks": 0}

    def progress(t: float, total: float) -> None:
        if state["ticks"] == 0 and t > 0 and announce is not None:
            announce(round(total / t + 1))
        state["ticks"] += 1
        if bar is not None:
            bar(t, total)

    return progress


@contextmanager
def _bar(scenario: Any, err: Any, show_bar: bool) -> Iterator[Callable[[float, float], None]]:
    """The progress callback of a run: a bar on a terminal, one announcement line otherwise."""
    if not show_bar:

        def announce(ticks: int) -> None:
            _say(err, SIMULATING.format(name=scenario.name, ticks=ticks))

        yield _progress(None, announce)
        return
    from rich.markup import escape
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    with Progress(
        TextColumn(f"[bold]{escape(scenario.name)}"),
        BarColumn(),
        TextColumn("{task.fields[t]:.2f} / {task.total:.2f} s"),
        TimeRemainingColumn(),
        console=err,
        transient=True,
    ) as bar:
        task = bar.add_task("run", total=1.0, t=0.0)
        shown = {"ticks": 0}

        def update(t: float, total: float) -> None:
            shown["ticks"] += 1
            if shown["ticks"] % 50 == 0 or t >= total:
                bar.update(task, total=total, completed=t, t=t)

        yield _progress(update)


def cmd_run(args: argparse.Namespace) -> int:
    """Run one scenario and write its outputs; returns the exit status (:data:`EXIT_CODES`).

    The run goes through :func:`taskprio.scenarios.run_to_folder`, as every sweep run does.
    """
    from taskprio.errors import SimulationDiverged
    from taskprio.report.writer import safe_component
    from taskprio.scenarios.loader import RunOptions
    from taskprio.scenarios.runner import WriteInterrupted, run_to_folder, scenario_for

    err = _console(stderr=True)
    with _stop_signals() as stop:
        try:
            scenario = scenario_for(args.scenario)
            opts = RunOptions(
                duration=args.duration,
                dt=args.dt,
                method=args.method,
                inverse=args.inverse,
                plant=args.plant,
                seed=args.seed,
            )
            scenario.check_options(opts)
            _check_timing(args)
            out_dir = Path(args.out) if args.out else DEFAULT_OUT / safe_component(scenario.name)

            def simulated() -> None:
                stop.armed = False

            try:
                with _bar(scenario, err, err.is_terminal and not args.json) as progress:
                    run = run_to_folder(
                        scenario,
                        out_dir,
                        options=opts,
                        force=args.force,
                        gif=args.gif,
                        progress=progress,
                        on_simulated=simulated,
                        bytes_per_tick=OUTPUT_BYTES_PER_TICK,
                    )
            except SimulationDiverged as e:
                _say(err, DIVERGED_NOTHING.format(reason=e), "red")
                return EXIT_DIVERGED
            except WriteInterrupted as e:
                _say(err, INTERRUPTED_AFTER_WRITING if e.committed else INTERRUPTED_WRITING, "red")
                return stop.exit_code(EXIT_INTERRUPTED)
        except KeyboardInterrupt:
            _say(err, INTERRUPTED_BEFORE, "red")
            return stop.exit_code(EXIT_INTERRUPTED)
    metrics, traj = run.metrics, run.result.trajectory
    if args.json:
        sys.stdout.write(json.dumps(metrics, indent=2, allow_nan=False) + "\n")
    else:
        out = _console()
        out.print(summary_table(metrics))
        _say(out, f"wrote {len(run.files)} files into {run.out_dir}")
        _say(out, f"report: {run.report}")
    if traj.partial:
        _say(
            err,
            f"partial run ({traj.stop_reason}) at t = {traj.t[-1]:.3f} s: the saved results "
            "are marked partial"
            if len(traj)
            else "partial run: no tick completed",
            "yellow",
        )
        if stop.signum is None and traj.stop_reason == "interrupted":
            return EXIT_INTERRUPTED  # a KeyboardInterrupt raised by other means
        return stop.exit_code(EXIT_DIVERGED)
    if stop.signum is not None:
        _say(err, INTERRUPTED_AFTER_WRITING, "yellow")
    return stop.exit_code(EXIT_OK)


# ----------------------------------------------------------------------------- demo
def _comparison_grid(kc: Any, scale: float, progress: Any) -> dict[str, tuple[Any, Any]]:
    """The demo's runs.

    A run that diverges (Nakamura with the pseudo-inverse may) keeps its partial trajectory,
    marked partial, as its result.
    """
    from taskprio.errors import SimulationDiverged

    def guarded(fn: Any, *a: Any, **k: Any) -> tuple[Any, Any]:
        try:
            return fn(*a, **k)
        except SimulationDiverged as e:
            return e.trajectory, {"diverged_at": e.time, "diverged": e.reason}

    grid: dict[str, tuple[Any, Any]] = {}
    for method, inverse in kc.PLANAR_COMBINATIONS:
        label = f"planar3/{method}/{inverse}"
        progress(label)
        grid[label] = guarded(kc.planar_singularity, method, inverse, duration=20.0 * scale)
    for inverse in kc.INVERSES:
        label = f"anthropomorphic7/nakamura/{inverse}"
        progress(label)
        grid[label] = guarded(
            kc.arm7_singularity, "anthropomorphic7", inverse, duration=10.0 * scale
        )
    return grid


def _demo_write(args: argparse.Namespace, output: Any, status: Any) -> tuple[list[Any], Any]:
    """Run the comparison grid and write it into ``output``; returns the runs and outputs."""
    from taskprio import models
    from taskprio.report.writer import run_metrics, write_comparison
    from taskprio.scenarios import kinematic_cases as kc

    def progress(label: str) -> None:
        status.update(f"running {label} ...")

    grid = _comparison_grid(kc, args.scale, progress)
    robots = {name: models.load(name) for name in ("planar3", "anthropomorphic7")}
    runs = []
    for label, (traj, extra) in grid.items():
        robot_name, method, inverse = label.split("/")
        traj.meta.update(
            {
                "scenario": label,
                "robot": robot_name,
                "method": method,
                "inverse": inverse,
                "plant": "kinematic",
                "joint_names": robots[robot_name].joint_names,
            }
        )
        if inverse in ("variable_damping", "low_isotropic"):
            traj.meta["inverse_params"] = {"eps": kc.EPS, "lambda_max": kc.LAMBDA_MAX}
        m = run_metrics(traj, robots[robot_name], scenario=label, wall_time_s=None, extra=extra)
        runs.append((label, traj, robots[robot_name], m))
    status.update("writing the report ...")
    planar = [lb for lb in grid if lb.startswith("planar3/")]
    arm = [lb for lb in grid if lb.startswith("anthropomorphic7/")]
    outputs = write_comparison(
        output,
        runs,
        title="Singularity comparison: methods × inverses",
        intro=(
            "A planar 3-R arm (tip position > tip orientation) crosses an algorithmic "
            "singularity, and a 7-DoF anthropomorphic arm (joint limits > hand pose > "
            "elbow > posture) is stretched beyond its reach. Nakamura's recursion with "
            "the pseudo-inverse commands joint speeds that grow as 1/σ; Chiaverini's "
            "singularity-robust form and the damped inverses stay bounded, at the cost "
            "of the lower level's error."
        ),
        groups=[("planar 3-R", planar, 1), ("7-DoF arm", arm, 1)],
        eps=kc.EPS,
    )
    return runs, outputs


def cmd_demo(args: argparse.Namespace) -> int:
    """The singularity comparison: methods x inverses on the planar 3-R and a 7-DoF arm.

    A signal ends it with nothing written (a comparison is only shown complete).
    """
    from rich.table import Table
    from rich.text import Text

    from taskprio.report.writer import RunOutput

    if not (args.scale > 0):
        raise TaskprioError(f"--scale must be > 0, got {args.scale}")
    err = _console(stderr=True)
    out = _console()
    start = time.perf_counter()
    with _stop_signals() as stop:
        try:
            with (
                RunOutput(Path(args.out), force=args.force) as output,
                err.status("running the singularity comparison ...") as status,
            ):
                runs, outputs = _demo_write(args, output, status)
        except KeyboardInterrupt:
            _say(err, "interrupted; nothing written", "red")
            return stop.exit_code(EXIT_INTERRUPTED)
    wall = time.perf_counter() - start
    table = Table(title="Singularity comparison", title_justify="left")
    for col in ("run", "peak ‖q̇‖ [rad/s]", "min σ₂", "peak λ₂", "final e₁", "final e₂", "µs/tick"):
        table.add_column(col, justify="left" if col == "run" else "right")
    for label, _traj, _robot, m in runs:
        lv = m["levels"]
        e1 = lv[1]["final_error"] if label.startswith("anthropomorphic7") else lv[0]["final_error"]
        e2 = lv[2]["final_error"] if label.startswith("anthropomorphic7") else lv[1]["final_error"]
        cell = Text(label)
        if m["partial"]:
            cell.append(
                f" (stopped at {m['simulated_time']:.2f} s: {m['stop_reason']})", style="red"
            )
        table.add_row(
            cell,
            _fmt(m["peak_joint_speed"]),
            _fmt(lv[1]["min_sigma"]),
            _fmt(lv[1]["peak_damping"]),
            _fmt(e1),
            _fmt(e2),
            _fmt((m["controller_us"] or {}).get("median")),
        )
    table.caption = (
        "σ₂, λ₂: smallest singular value and peak damping of level 2 (planar: tip "
        "orientation; 7-DoF: hand pose, below the joint limits). e₁/e₂: final "
        "error of the tracking level and of the level below it (planar: tip "
        "position / orientation; 7-DoF: hand pose / elbow)."
    )
    table.caption_justify = "left"
    out.print(table)
    _say(out, f"done in {wall:.1f} s; report: {outputs.report}")
    return stop.exit_code(EXIT_OK)


# ----------------------------------------------------------------------------- bench
def cmd_bench(argv: Sequence[str]) -> int:
    """Hand over to ``taskprio.bench.main(argv)`` with every argument after ``bench``."""
    try:
        bench = importlib.import_module("taskprio.bench")
    except ImportError as e:
        if e.name not in ("taskprio.bench",):
            raise
        _error(BENCH_MISSING)
        return EXIT_BAD_INPUT
    return int(bench.main(list(argv)) or 0)


# ----------------------------------------------------------------------------- parser
def _add_delegated(sub: Any, name: str, module: str, *, help: str, description: str) -> None:
    """Add subcommand ``name`` whose arguments and action belong to ``module``.

    The module provides ``add_arguments(parser)`` and ``run(args) -> int``.
    """
    mod = importlib.import_module(module)
    p = sub.add_parser(name, help=help, description=description)
    mod.add_arguments(p)
    p.set_defaults(func=mod.run)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``taskprio``."""
    from taskprio.scenarios.schema import INVERSES, METHODS, PLANTS

    parser = argparse.ArgumentParser(
        prog="taskprio",
        description="Task-priority control of redundant robots: run scenarios, compare "
        "methods, write figures and an HTML report with a 3-D replay.",
        epilog=f"Start with: taskprio demo. {EXIT_CODES}.",
    )
    from taskprio import __version__

    parser.add_argument("--version", action="version", version=f"taskprio {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    _add_delegated(
        sub,
        "list",
        "taskprio.scenarios.listing",
        help="list the built-in scenarios",
        description="List the built-in scenarios with their robot and a one-line description.",
    )
    _add_delegated(
        sub,
        "sweep",
        "taskprio.sweep.command",
        help="parameter sweep of a scenario file on Dask",
        description="Parameter sweep of a scenario file on Dask.",
    )

    p = sub.add_parser(
        "run",
        help="run a built-in scenario or a scenario file",
        description="Run a built-in scenario (see `taskprio list`) or a TOML "
        "scenario file; write metrics.json, trajectory.npz, "
        "figures and report.html into the output folder. The folder is taskprio's own: a "
        "folder holding other files is refused, an earlier run in it is replaced only with "
        "--force. Ctrl-C or SIGTERM stops the run and saves the ticks so far, marked partial.",
        epilog=f"{EXIT_CODES}.",
    )
    p.add_argument("scenario", metavar="NAME_OR_FILE", help="built-in name or path to a .toml")
    p.add_argument("--out", metavar="DIR", help="output folder (default ./taskprio-out/<scenario>)")
    p.add_argument("--force", action="store_true", help=FORCE_HELP)
    p.add_argument("--duration", type=float, metavar="S", help="simulated time [s]")
    p.add_argument("--dt", type=float, metavar="S", help="control period [s]")
    p.add_argument(
        "--method",
        metavar="NAME",
        help=f"priority method: {', '.join(METHODS)} (case studies may have their "
        "own, e.g. the torque laws)",
    )
    p.add_argument("--inverse", metavar="NAME", help=f"inverse: {', '.join(INVERSES)}")
    p.add_argument("--plant", metavar="NAME", help=f"plant: {', '.join(PLANTS)}")
    p.add_argument("--seed", type=int, metavar="N", help="seed of the scenario's random draws")
    p.add_argument(
        "--json",
        action="store_true",
        help="print the metrics as JSON to stdout instead of the table",
    )
    p.add_argument(
        "--gif",
        action="store_true",
        help="also write animation.gif (motion with time-synchronised plots)",
    )
    p.set_defaults(func=cmd_run)

    p = sub.add_parser(
        "demo",
        help="the singularity comparison (methods x inverses)",
        description="Run the singularity comparison on the planar 3-R arm and "
        "the 7-DoF anthropomorphic arm, print the comparison table "
        "and write one report.",
        epilog=f"{EXIT_CODES}.",
    )
    p.add_argument(
        "--out",
        metavar="DIR",
        default=str(DEFAULT_OUT / "demo"),
        help="output folder (default ./taskprio-out/demo)",
    )
    p.add_argument("--force", action="store_true", help=FORCE_HELP)
    p.add_argument(
        "--scale",
        type=float,
        default=1.0,
        metavar="X",
        help="scale every case's duration (1.0 = the full studies)",
    )
    p.set_defaults(func=cmd_demo)

    # Its arguments (--json, --quick, ...) belong to taskprio.bench: see `taskprio bench --help`.
    sub.add_parser(
        "bench", help="speed benchmarks against pink and mink [--json] [--quick]", add_help=False
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``taskprio`` command; returns the exit status (:data:`EXIT_CODES`)."""
    args_list = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if not args_list:
        parser.print_help()
        return EXIT_OK
    try:
        if args_list[0] == "bench":
            return cmd_bench(args_list[1:])
        args = parser.parse_args(args_list)
        if args.command is None:
            parser.print_help()
            return EXIT_OK
        return int(args.func(args))
    except TaskprioError as e:
        _error(str(e))
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        _say(_console(stderr=True), "interrupted", "red")
        return EXIT_INTERRUPTED


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
