"""One run of a sweep, as a Dask task: edit the scenario document, run it, write its folder.

:func:`run_point` is what every worker executes. It never raises for a run that goes wrong:
an invalid value, an exception or a divergence is the row's ``status`` with its ``reason``,
so one bad run never ends the sweep. The run itself goes through
:func:`taskprio.scenarios.run_to_folder`, as ``taskprio run`` does: its folder holds the
outputs of one run and nothing else. The row is written *beside* the folder
(``runs/run-0001.sweep-run.json`` next to ``runs/run-0001/``, :func:`row_path`), once the run
folder is complete, which is how ``--resume`` knows the run is done.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
import time
import traceback
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from taskprio.errors import TaskprioError
from taskprio.scenarios.runner import set_key

__all__ = [
    "COMPLETE",
    "ROW_FILE",
    "STATUSES",
    "fingerprint",
    "read_row",
    "row_path",
    "run_id",
    "run_point",
    "scalar_metrics",
    "set_key",
    "write_atomic",
    "write_json",
]

#: The name ending of a finished run's row, beside its folder (:func:`row_path`).
ROW_FILE = "sweep-run.json"
#: Status of a run: completed, diverged (partial results kept), invalid value, failed,
#: interrupted (Ctrl-C reached the worker; partial results kept).
STATUSES = ("ok", "diverged", "invalid", "failed", "interrupted")
#: Statuses ``--resume`` does not run again (an invalid or failed run is retried).
COMPLETE = ("ok", "diverged")


def run_id(index: int) -> str:
    """The folder name of the run at ``index`` (0-based): ``run-0001``, ..."""
    return f"run-{index + 1:04d}"


def fingerprint(text: str, params: Mapping[str, Any]) -> str:
    """A digest of the scenario text and one run's parameters (resume matches on it)."""
    blob = json.dumps({"text": text, "params": dict(params)}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode("utf-8")).hexdigest()[:16]


def scalar_metrics(metrics: Mapping[str, Any]) -> dict[str, float | None]:
    """The scalar metrics of a run, flattened into columns.

    Top-level numbers keep their names (``peak_joint_speed``, ``min_sigma``, ...); the
    levels give ``level1_rms_error``, ``level1_final_error``, ...; the controller timing
    ``controller_us_median``; the scenario's own numbers and flags (1.0 / 0.0)
    ``extra_<name>``. Every run has the metric columns of the schema, None where missing.
    """
    out: dict[str, float | None] = {}

    def put(name: str, value: Any) -> None:
        if isinstance(value, bool):
            out[name] = float(value)
        elif isinstance(value, int | float):
            out[name] = float(value) if math.isfinite(value) else None
        elif value is None and name not in out:
            out[name] = None

    for key in ("simulated_time", "ticks", "peak_joint_speed", "peak_abs_joint_velocity"):
        put(key, metrics.get(key))
    for key in ("min_sigma", "peak_damping", "peak_torque", "peak_torque_ratio"):
        put(key, metrics.get(key))
    for k, level in enumerate(metrics.get("levels") or []):
        for field in ("rms_error", "max_error", "final_error", "min_sigma", "peak_damping"):
            put(f"level{k + 1}_{field}", level.get(field))
    put("controller_us_median", (metrics.get("controller_us") or {}).get("median"))
    for key, value in sorted((metrics.get("extra") or {}).items()):
        if isinstance(value, bool | int | float):
            put(f"extra_{key}", value)
    return out


def write_atomic(path: Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file renamed into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp makes the file 0600; give it the permissions a plain open() would.
        mask = os.umask(0o022)
        os.umask(mask)
        os.fchmod(fd, 0o666 & ~mask)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_json(path: Path, obj: Mapping[str, Any]) -> Path:
    """Write ``obj`` as indented JSON to ``path`` atomically."""
    return write_atomic(path, json.dumps(dict(obj), indent=2, default=str).encode("utf-8"))


def row_path(folder: str | Path) -> Path:
    """Where the row of the run in ``folder`` is kept: beside it, ``<folder>.sweep-run.json``."""
    p = Path(folder)
    return p.parent / f"{p.name}.{ROW_FILE}"


def read_row(folder: Path) -> dict[str, Any] | None:
    """The row a finished run left beside its folder, or None (no row, or unreadable)."""
    try:
        row = json.loads(row_path(folder).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return row if isinstance(row, dict) else None


def run_point(
    text: str, source: str, params: Mapping[str, Any], folder: str, index: int
) -> dict[str, Any]:
    """Run one point of a sweep and write its outputs into ``folder``; returns its row.

    The folder is replaced if it holds an earlier taskprio run (a run of this sweep that
    was not complete); it is refused, as by ``taskprio run``, if it holds anything else.

    Args:
        text: the scenario file's text (workers need not see the file itself).
        source: the scenario file's path, for errors and to find a robot file beside it.
        params: ``{dotted key: value}`` applied to the parsed document.
        folder: the run's output folder.
        index: the run's 0-based index in the sweep.

    Returns:
        ``run``, ``index``, the parameters, ``status`` (one of :data:`STATUSES`),
        ``reason``, ``wall_time_s`` [s], ``folder`` (empty when nothing was written),
        ``fingerprint`` and the :func:`scalar_metrics`.
    """
    from taskprio.scenarios.runner import run_to_folder

    row: dict[str, Any] = {"run": run_id(index), "index": index, **dict(params)}
    row.update(status="ok", reason="", wall_time_s=None, folder="")
    row["fingerprint"] = fingerprint(text, params)
    start = time.perf_counter()
    try:
        run = run_to_folder(source, folder, text=text, overrides=params, force=True)
        traj = run.result.trajectory
        row["folder"] = str(run.out_dir)
        if traj.partial:
            interrupted = str(traj.stop_reason).startswith("interrupted")
            status = "interrupted" if interrupted else "diverged"
            row.update(status=status, reason=str(traj.stop_reason))
        row.update(scalar_metrics(run.metrics))
    except TaskprioError as e:
        row.update(status="invalid", reason=str(e))
    except Exception as e:  # any failure of one run is that run's row
        last = traceback.extract_tb(e.__traceback__)[-1:]
        at = f" (at {Path(last[0].filename).name}:{last[0].lineno})" if last else ""
        row.update(status="failed", reason=f"{type(e).__name__}: {e}{at}")
    row["wall_time_s"] = time.perf_counter() - start
    write_json(row_path(folder), row)
    return row
