"""One run of a sweep, as a Dask task: edit the scenario document, run it, write its folder.

:func:`run_point` is what every worker executes. It never raises for a run that goes wrong:
an invalid value, an exception or a divergence is the row's ``status`` with its ``reason``,
so one bad run never ends the sweep. Its row is also written into the run's folder
(:data:`ROW_FILE`), which is how ``--resume`` knows the run is complete.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import tempfile
import time
import traceback
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from taskprio.errors import TaskprioError

#: The row of a finished run, in its folder.
ROW_FILE = "sweep-run.json"
#: Status of a run: completed, diverged (partial results kept), invalid value, failed,
#: interrupted (Ctrl-C reached the worker; partial results kept).
STATUSES = ("ok", "diverged", "invalid", "failed", "interrupted")
#: Statuses ``--resume`` does not run again (an invalid or failed run is retried).
COMPLETE = ("ok", "diverged")

_INDEX = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)")


def run_id(index: int) -> str:
    """The folder name of the run at ``index`` (0-based): ``run-0001``, ..."""
    return f"run-{index + 1:04d}"


def fingerprint(text: str, params: Mapping[str, Any]) -> str:
    """A digest of the scenario text and one run's parameters (resume matches on it)."""
    blob = json.dumps({"text": text, "params": dict(params)}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode("utf-8")).hexdigest()[:16]


def set_key(doc: dict[str, Any], key: str, value: Any) -> None:
    """Set ``doc[key]`` for a dotted key with ``[i]`` indices (``current.velocity[1]``).

    Missing tables on the way are created; an index must exist.

    Raises:
        TaskprioError: the path crosses a value that is not a table or array, or an index
            is out of range.
    """
    node: Any = doc
    parts = key.split(".")
    for n, part in enumerate(parts):
        m = _INDEX.fullmatch(part)
        if m is None:
            raise TaskprioError(f"key {key!r}: {part!r} is not a name with optional [i] indices")
        name, indices = m.group(1), [int(i) for i in re.findall(r"\d+", m.group(2))]
        last = n == len(parts) - 1
        if not isinstance(node, dict):
            raise TaskprioError(f"key {key!r}: {'.'.join(parts[:n])!r} is not a table")
        if last and not indices:
            node[name] = value
            return
        node = node.setdefault(name, {} if indices == [] else [])
        for j, i in enumerate(indices):
            if not isinstance(node, list) or i >= len(node):
                raise TaskprioError(f"key {key!r}: {name} has no entry [{i}]")
            if last and j == len(indices) - 1:
                node[i] = value
                return
            node = node[i]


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


def read_row(folder: Path) -> dict[str, Any] | None:
    """The row a finished run left in its folder, or None (no row, or unreadable)."""
    try:
        row = json.loads((folder / ROW_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return row if isinstance(row, dict) else None


def run_point(
    text: str, source: str, params: Mapping[str, Any], folder: str, index: int
) -> dict[str, Any]:
    """Run one point of a sweep and write its outputs into ``folder``; returns its row.

    Args:
        text: the scenario file's text (workers need not see the file itself).
        source: the scenario file's path, for errors and to find a robot file beside it.
        params: ``{dotted key: value}`` applied to the parsed document.
        folder: the run's output folder.
        index: the run's 0-based index in the sweep.

    Returns:
        ``run``, ``index``, the parameters, ``status`` (one of :data:`STATUSES`),
        ``reason``, ``wall_time_s`` [s], ``folder``, ``fingerprint`` and the
        :func:`scalar_metrics`.
    """
    from taskprio.report.writer import run_metrics, write_run
    from taskprio.scenarios.loader import RunOptions, parse_document, scenario_from_document

    row: dict[str, Any] = {"run": run_id(index), "index": index, **dict(params)}
    row.update(status="ok", reason="", wall_time_s=None, folder=folder)
    row["fingerprint"] = fingerprint(text, params)
    start = time.perf_counter()
    out = Path(folder)
    try:
        doc, locate = parse_document(text, file=source)
        for key, value in params.items():
            set_key(doc, key, value)
        scenario = scenario_from_document(
            doc, file=source, base_dir=Path(source).resolve().parent, locate=locate
        )
        result = scenario.run(RunOptions())
        wall = time.perf_counter() - start
        traj = result.trajectory
        metrics = run_metrics(
            traj, result.robot, scenario=scenario.name, wall_time_s=wall, extra=result.extra
        )
        write_run(
            out,
            traj,
            result.robot,
            metrics,
            settings=result.settings,
            description=scenario.description,
        )
        if traj.partial:
            interrupted = str(traj.stop_reason).startswith("interrupted")
            status = "interrupted" if interrupted else "diverged"
            row.update(status=status, reason=str(traj.stop_reason))
        row.update(scalar_metrics(metrics))
    except TaskprioError as e:
        row.update(status="invalid", reason=str(e))
    except Exception as e:  # any failure of one run is that run's row
        last = traceback.extract_tb(e.__traceback__)[-1:]
        at = f" (at {Path(last[0].filename).name}:{last[0].lineno})" if last else ""
        row.update(status="failed", reason=f"{type(e).__name__}: {e}{at}")
    row["wall_time_s"] = time.perf_counter() - start
    write_json(out / ROW_FILE, row)
    return row
