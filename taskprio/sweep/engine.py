"""Run a sweep on Dask distributed: a local cluster by default, or an existing scheduler.

Dask is the engine: every run is one task (:func:`taskprio.sweep.run.run_point`) submitted
to a :class:`distributed.Client`, results are collected with
:func:`distributed.as_completed`, and a lost worker is handled by Dask's own rules (the task
is given to another worker, and after Dask's ``allowed-failures`` it is reported as failed:
that run's row says so). There is no scheduler, pool or retry loop here.

Layout of the output folder::

    sweep.json            what was swept (file, keys, number of runs)
    runs/run-0001/        the outputs of one run (taskprio.scenarios.run_to_folder: a run
                          folder like taskprio run's, nothing else in it)
    runs/run-0001.sweep-run.json   its row, written once the folder is complete
    results.parquet       one row per finished run: parameters, status, reason, wall time,
    results.csv           every scalar metric
    sweep.html            the self-contained report
"""

from __future__ import annotations

import logging
import os
import time
import uuid
from collections.abc import Callable, Mapping
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from taskprio.errors import TaskprioError
from taskprio.scenarios.loader import read_text
from taskprio.sweep.run import COMPLETE, fingerprint, read_row, run_id, run_point, write_json
from taskprio.sweep.spec import SweepPlan

__all__ = ["MANIFEST", "SweepOutcome", "run_sweep"]

#: The file that marks a folder as a sweep's output folder.
MANIFEST = "sweep.json"
#: Seconds to wait for an existing scheduler to answer.
CONNECT_TIMEOUT = 10.0

Progress = Callable[[int, int, Mapping[str, Any] | None], None]


@dataclass
class SweepOutcome:
    """What a sweep left behind.

    Attributes:
        out_dir: the sweep's folder.
        rows: one row per finished run, by run index.
        total: the number of runs of the sweep.
        skipped: runs already complete in the folder (``--resume``).
        interrupted: Ctrl-C stopped the sweep before every run finished.
        files: the tables and the report written.
    """

    out_dir: Path
    rows: list[dict[str, Any]]
    total: int
    skipped: int = 0
    interrupted: bool = False
    files: list[Path] = field(default_factory=list)


def _prepare(out_dir: Path, plan: SweepPlan, total: int, resume: bool) -> None:
    """Check the folder may take this sweep and write its manifest (never delete anything)."""
    manifest = out_dir / MANIFEST
    if out_dir.exists() and not out_dir.is_dir():
        raise TaskprioError(f"--out {out_dir} exists and is not a folder")
    if manifest.is_file() and not resume:
        raise TaskprioError(
            f"{out_dir} already holds a sweep; pass --resume to continue it or choose another --out"
        )
    if not manifest.is_file() and out_dir.is_dir() and any(out_dir.iterdir()):
        raise TaskprioError(
            f"{out_dir} is not empty and holds no sweep; choose an empty or new --out folder"
        )
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(
        manifest,
        {"source": str(plan.source), "name": plan.name, "keys": plan.keys, "runs": total},
    )


def _client(stack: ExitStack, scheduler: str | None, workers: int | None) -> Any:
    """A Dask client: on the scheduler at ``scheduler``, or on a new local cluster."""
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            return stack.enter_context(Client(scheduler, timeout=CONNECT_TIMEOUT))
        except (OSError, TimeoutError) as e:
            raise TaskprioError(f"cannot reach the Dask scheduler at {scheduler}: {e}") from e
    n = workers if workers is not None else os.cpu_count() or 1
    if n < 1:
        raise TaskprioError(f"--workers must be >= 1, got {n}")
    cluster = stack.enter_context(
        LocalCluster(
            n_workers=n,
            threads_per_worker=1,
            processes=True,
            dashboard_address=":0",  # a free port: never clashes with another cluster
            silence_logs=logging.ERROR,
        )
    )
    return stack.enter_context(Client(cluster))


def _collect(
    futures: Mapping[Any, int],
    points: list[dict[str, Any]],
    out: Path,
    rows: dict[int, dict[str, Any]],
    progress: Progress | None,
) -> bool:
    """Put each run's row into ``rows`` as it finishes; True if Ctrl-C stopped the wait."""
    from distributed import as_completed

    try:
        for future in as_completed(futures):
            i = futures[future]
            try:
                row = future.result()
            except Exception as e:  # Dask gave up on this run: its row says why
                row = {
                    "run": run_id(i),
                    "index": i,
                    **points[i],
                    "status": "failed",
                    "reason": f"{type(e).__name__}: {e}",
                    "folder": str(out / "runs" / run_id(i)),
                }
            rows[i] = row
            if progress is not None:
                progress(len(rows), len(points), row)
    except KeyboardInterrupt:
        return True
    return False


def run_sweep(
    plan: SweepPlan,
    out_dir: str | Path,
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    resume: bool = False,
    progress: Progress | None = None,
) -> SweepOutcome:
    """Run every point of ``plan`` on Dask and write the runs, tables and report.

    Args:
        plan: the sweep (:func:`taskprio.sweep.spec.read_plan`).
        out_dir: the sweep's folder (new or empty; or, with ``resume``, a sweep's folder).
        scheduler: address of an existing Dask scheduler (``tcp://host:8786``); None starts
            a local cluster.
        workers: worker processes of the local cluster (default: the number of cores).
        resume: keep the runs already complete in ``out_dir`` and run the others.
        progress: called as ``progress(done, total, row)`` after each run (``row`` None at
            the start).

    Returns:
        The outcome; on Ctrl-C the runs that finished are kept and written, and
        ``interrupted`` is set.

    Raises:
        TaskprioError: a folder that cannot take the sweep, or an unreachable scheduler.
    """
    from taskprio.sweep.report import write_results

    out = Path(out_dir)
    text = read_text(plan.source)
    points = plan.points()
    _prepare(out, plan, len(points), resume)
    rows: dict[int, dict[str, Any]] = {}
    for i, params in enumerate(points):
        row = read_row(out / "runs" / run_id(i)) if resume else None
        if (
            row is not None
            and row.get("status") in COMPLETE
            and row.get("fingerprint") == fingerprint(text, params)
        ):
            rows[i] = row
    skipped = len(rows)
    todo = [i for i in range(len(points)) if i not in rows]
    outcome = SweepOutcome(out, [], len(points), skipped)
    if progress is not None:
        progress(skipped, len(points), None)
    source = str(plan.source.resolve())
    start = time.perf_counter()
    try:
        with ExitStack() as stack:
            if todo:
                client = _client(stack, scheduler, workers)
                futures = {
                    client.submit(
                        run_point,
                        text,
                        source,
                        points[i],
                        str((out / "runs" / run_id(i)).resolve()),
                        i,
                        # A new key per submission: a resumed sweep never meets a cancelled task.
                        key=f"taskprio-{plan.name}-{run_id(i)}-{uuid.uuid4().hex[:12]}",
                        pure=False,
                    ): i
                    for i in todo
                }
                outcome.interrupted = _collect(futures, points, out, rows, progress)
                if outcome.interrupted:
                    client.cancel(list(futures))
    finally:
        # Whatever stopped the sweep, the runs that finished are tabulated.
        outcome.rows = [rows[i] for i in sorted(rows)]
        wall = time.perf_counter() - start
        outcome.files = write_results(out, plan, outcome.rows, total=len(points), wall_time_s=wall)
    return outcome
