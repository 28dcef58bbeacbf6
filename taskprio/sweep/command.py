"""``taskprio sweep FILE``: run a parameter sweep of a scenario file on Dask.

``FILE`` is a scenario file or the name of a built-in sweep (``taskprio list``).

``--set KEY=V1,V2,...`` (repeatable; ``KEY=START:STOP:COUNT`` for a linear range) puts a key
of the scenario file on the grid; ``--samples N --seed S`` draws N random points from the
file's ``[[sweep.random]]`` distributions; ``--scheduler tcp://host:port`` runs on an existing
Dask cluster instead of a local one of ``--workers`` processes; ``--resume`` keeps the runs
already complete in ``--out``. Exit status: 0 when the sweep ran (failed runs are rows of the
table), 2 for a bad file or option, 130 after Ctrl-C (finished runs kept and tabulated).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from taskprio.errors import TaskprioError, UnknownNameError

__all__ = ["DEFAULT_OUT", "EXIT_INTERRUPTED", "add_arguments", "run"]

#: Where a sweep is written without ``--out``: ``./taskprio-out/sweep-<name>/``.
DEFAULT_OUT = Path("taskprio-out")
#: Exit status after Ctrl-C (128 + SIGINT).
EXIT_INTERRUPTED = 130


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the arguments of ``taskprio sweep`` to ``parser``."""
    parser.add_argument(
        "file",
        metavar="FILE",
        help="the scenario file (.toml) to sweep, or the name of a built-in sweep (taskprio list)",
    )
    parser.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="KEY=V1,V2,...",
        help="sweep a dotted key of the file over values (or START:STOP:COUNT); repeat for "
        "a grid, e.g. --set controller.eps=0.01,0.05 --set controller.lambda_max=0.05:0.2:4",
    )
    parser.add_argument(
        "--samples",
        type=int,
        metavar="N",
        help="random draws per grid point from the file's [[sweep.random]] distributions",
    )
    parser.add_argument("--seed", type=int, metavar="S", help="seed of the random draws")
    parser.add_argument(
        "--out", metavar="DIR", help="output folder (default ./taskprio-out/sweep-<name>)"
    )
    parser.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="address of a running Dask scheduler (tcp://host:8786); default: a local cluster",
    )
    parser.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="worker processes of the local cluster (default: the number of cores)",
    )
    parser.add_argument(
        "--resume", action="store_true", help="keep the runs already complete in --out"
    )


class _Bar:
    """Runs done / total with the estimated time left: a rich bar on a terminal, else lines."""

    def __init__(self, name: str) -> None:
        from rich.console import Console

        self.console = Console(stderr=True, highlight=False)
        self.name = name
        self.bar: Any = None
        self.task: Any = None

    def __enter__(self) -> _Bar:
        if self.console.is_terminal:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeRemainingColumn,
            )

            self.bar = Progress(
                TextColumn(f"[bold]{self.name}"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("runs"),
                TimeRemainingColumn(),
                console=self.console,
            )
            self.bar.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.bar is not None:
            self.bar.__exit__(*exc)

    def __call__(self, done: int, total: int, row: Mapping[str, Any] | None) -> None:
        if self.bar is not None:
            if self.task is None:
                self.task = self.bar.add_task("runs", total=total, completed=done)
            self.bar.update(self.task, completed=done)
        elif row is None:
            self.console.print(f"{self.name}: {done} of {total} runs already complete")
        else:
            reason = f" ({row.get('reason')})" if row.get("status") != "ok" else ""
            self.console.print(
                f"[{done}/{total}] {row.get('run')} {row.get('status')}{reason}", markup=False
            )


def _source(given: str) -> Path:
    """The file to sweep: a path, or the file of the built-in sweep of that name."""
    from taskprio.sweep.spec import builtin_sweeps

    path = Path(given)
    if path.is_file() or given.endswith(".toml"):
        return path
    shipped = {s.name: s.source for s in builtin_sweeps()}
    if given not in shipped:
        raise UnknownNameError("sweep", given, shipped)
    return shipped[given]


def run(args: argparse.Namespace) -> int:
    """Run the sweep; returns the exit status."""
    from rich.console import Console

    from taskprio.sweep.engine import run_sweep
    from taskprio.sweep.spec import parse_set, read_plan

    if args.workers is not None and args.workers < 1:
        raise TaskprioError(f"--workers must be >= 1, got {args.workers}")
    if args.scheduler is not None and args.workers is not None:
        raise TaskprioError("--workers sets the local cluster; it cannot go with --scheduler")
    plan = read_plan(
        _source(args.file), [parse_set(s) for s in args.sets], samples=args.samples, seed=args.seed
    )
    out_dir = Path(args.out) if args.out else DEFAULT_OUT / f"sweep-{plan.name}"
    with _Bar(plan.name) as bar:
        outcome = run_sweep(
            plan,
            out_dir,
            scheduler=args.scheduler,
            workers=args.workers,
            resume=args.resume,
            progress=bar,
        )
    console = Console(highlight=False)
    counts: dict[str, int] = {}
    for row in outcome.rows:
        counts[str(row.get("status"))] = counts.get(str(row.get("status")), 0) + 1
    summary = ", ".join(f"{n} {s}" for s, n in sorted(counts.items())) or "no run finished"
    console.print(
        f"{len(outcome.rows)} of {outcome.total} runs ({summary}); {outcome.skipped} were "
        f"already complete",
        markup=False,
    )
    for f in outcome.files:
        console.print(f"wrote {f}", markup=False)
    if outcome.interrupted:
        print("interrupted: the finished runs are kept; --resume continues", file=sys.stderr)
        return EXIT_INTERRUPTED
    return 0
