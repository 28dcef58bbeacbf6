"""Run one scenario into an output folder: what ``taskprio run`` and every sweep run do.

:func:`run_to_folder` is the one way a run reaches the disk. The folder follows the rules of
:class:`~taskprio.report.writer.RunOutput` and nothing else: it is opened (checked, locked,
its free space counted) *before* anything is simulated, it holds only the files of one run and
the marker that lists them, an earlier run in it is replaced only with ``force=True``, a
folder with any other file is refused, and the new run is swapped in with one rename. A sweep
keeps its own bookkeeping (each run's row) beside the run folders, never inside them.

Overrides are dotted keys into the scenario file (``controller.eps``,
``levels[1].tasks[0].kp``, ``current.velocity[1]``) applied to the parsed document before it
is validated, so an override is checked, and located, like a value written in the file.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from taskprio.errors import TaskprioError
from taskprio.scenarios.loader import RunOptions, RunResult, Scenario

__all__ = [
    "OUTPUT_BYTES_PER_TICK",
    "WRITE_FAILED",
    "FolderRun",
    "WriteInterrupted",
    "run_to_folder",
    "scenario_for",
    "set_key",
]

#: Estimated output size per recorded tick [bytes] (trajectory and replay; an upper bound),
#: checked against the free disk space once the run's tick count is known (its first tick).
OUTPUT_BYTES_PER_TICK = 2048

#: The error of a write that failed (``str.format`` fields in braces).
WRITE_FAILED = "could not write the run into {path}: {reason}; the folder keeps what it had"
#: Overrides given for a scenario that has no file to apply them to.
NO_FILE_FOR_OVERRIDES = (
    "scenario {name!r} is defined in code, not by a file: overrides ({keys}) need a scenario file"
)

_INDEX = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)")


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


class WriteInterrupted(KeyboardInterrupt):
    """Ctrl-C (or SIGTERM turned into it) arrived while the run's files were written.

    Attributes:
        committed: whether the run had already been swapped into its folder in full.
    """

    def __init__(self, committed: bool) -> None:
        super().__init__("interrupted while writing")
        self.committed = committed


@dataclass
class FolderRun:
    """A run written into its folder.

    Attributes:
        scenario: the registry entry that ran (overrides applied).
        result: the run (trajectory, robot, the scenario's own metrics, settings).
        metrics: what ``metrics.json`` holds.
        out_dir: the folder.
        report: its ``report.html``.
        files: every file written (the marker excluded).
        wall_time_s: the simulation's wall time [s].
    """

    scenario: Scenario
    result: RunResult
    metrics: dict[str, Any]
    out_dir: Path
    report: Path
    files: list[Path]
    wall_time_s: float

    @property
    def partial(self) -> bool:
        """Whether the run stopped early (diverged or interrupted; its ticks are kept)."""
        return bool(self.result.trajectory.partial)


def scenario_for(
    source: str | Path | Scenario | Mapping[str, Any],
    *,
    text: str | None = None,
    overrides: Mapping[str, Any] | None = None,
    file: str | None = None,
) -> Scenario:
    """The registry entry to run: a built-in name, a file, its text, or a parsed document.

    Args:
        source: a built-in name or a ``.toml`` path (:func:`~taskprio.scenarios.loader.
            find_scenario`), a :class:`Scenario`, or a parsed document (``tomllib`` output).
        text: the file's text, read instead of the file ``source`` names (a worker that
            cannot see the file); ``source`` then names it in errors and a robot file is
            looked for beside it.
        overrides: ``{dotted key: value}`` applied to the document before validation.
        file: the name errors show for a document (default ``<scenario>``; its folder is
            where a robot file is looked for).

    Raises:
        ScenarioError: an invalid file, or an override that makes it invalid (located).
        UnknownNameError: neither a built-in name nor an existing file.
        TaskprioError: overrides for a scenario defined in code, or a bad override key.
    """
    from taskprio.scenarios import loader

    keys = dict(overrides or {})
    doc: dict[str, Any] | None = None
    locate = None
    name = file or "<scenario>"
    if text is not None:
        name = str(source)
        doc, locate = loader.parse_document(text, file=name)
    elif isinstance(source, Mapping):
        doc = _copy(source)
    elif isinstance(source, Scenario):
        if not keys:
            return source
        if not source.source:
            raise TaskprioError(
                NO_FILE_FOR_OVERRIDES.format(name=source.name, keys=", ".join(keys))
            )
        name = source.source
        doc, locate = loader.parse_document(loader.read_text(name), file=name)
    else:
        if not keys:
            return loader.find_scenario(str(source))
        entry = loader.find_scenario(str(source))
        return scenario_for(entry, overrides=keys)
    for key, value in keys.items():
        set_key(doc, key, value)
    base_dir = Path(name).resolve().parent if name != "<scenario>" else Path.cwd()
    return loader.scenario_from_document(doc, file=name, base_dir=base_dir, locate=locate)


def _copy(obj: Any) -> Any:
    """A deep copy of a parsed document (tables and arrays; leaves are immutable)."""
    if isinstance(obj, Mapping):
        return {k: _copy(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_copy(v) for v in obj]
    return obj


def run_to_folder(
    source: str | Path | Scenario | Mapping[str, Any],
    out: str | Path,
    *,
    text: str | None = None,
    overrides: Mapping[str, Any] | None = None,
    options: RunOptions | None = None,
    force: bool = False,
    gif: bool = False,
    progress: Callable[[float, float], None] | None = None,
    on_simulated: Callable[[], None] | None = None,
    bytes_per_tick: int = OUTPUT_BYTES_PER_TICK,
) -> FolderRun:
    """Run one scenario and write its outputs into the folder ``out``.

    In order: the scenario is resolved and validated (:func:`scenario_for`), the options are
    checked against it, the folder is opened (refused if it holds foreign files, or an
    earlier run without ``force``), the scenario is simulated, at its first tick the disk
    space for every tick is checked, and ``metrics.json``, ``trajectory.npz``, the figures
    and ``report.html`` are written and swapped in together. Nothing reaches the folder
    before the run is complete (or stopped: a diverged or interrupted run is written, marked
    partial).

    Args:
        source: see :func:`scenario_for`.
        out: the run's folder.
        text: see :func:`scenario_for`.
        overrides: ``{dotted key: value}`` into the scenario file (see :func:`set_key`).
        options: command-line style overrides (duration, dt, method, ...).
        force: replace an earlier taskprio run in ``out``.
        gif: also write ``animation.gif``.
        progress: called as ``progress(t, duration)`` after simulated ticks.
        on_simulated: called once the simulation is over, before the files are written (the
            CLI stops turning signals into an interrupted run there).
        bytes_per_tick: the output size per tick [bytes] the space check counts.

    Returns:
        The run, its metrics and where its files went.

    Raises:
        ScenarioError: an invalid scenario or override (nothing written).
        TaskprioError: an option the scenario does not take, an unusable folder, too little
            space, or a write that failed (:data:`WRITE_FAILED`; the folder keeps what it had).
        SimulationDiverged: the run diverged before its first tick (nothing to write).
        WriteInterrupted: Ctrl-C while the files were written.
    """
    from taskprio.report.writer import RunOutput, run_metrics, write_run

    scenario = scenario_for(source, text=text, overrides=overrides)
    opts = options or RunOptions()
    scenario.check_options(opts)
    with RunOutput(Path(out), force=force) as output:
        state = {"ticks": 0}

        def tick(t: float, total: float) -> None:
            if state["ticks"] == 0 and t > 0:
                output.check_space(round(total / t + 1) * bytes_per_tick)
            state["ticks"] += 1
            if progress is not None:
                progress(t, total)

        start = time.perf_counter()
        result = scenario.run(replace(opts, progress=tick))
        wall = time.perf_counter() - start
        if on_simulated is not None:
            on_simulated()
        metrics = run_metrics(
            result.trajectory,
            result.robot,
            scenario=scenario.name,
            wall_time_s=wall,
            extra=result.extra,
            duration=opts.duration,
        )
        try:
            written = write_run(
                output,
                result.trajectory,
                result.robot,
                metrics,
                settings=result.settings,
                gif=gif,
                description=scenario.description,
            )
        except OSError as e:  # disk full or removed under us: nothing was swapped in
            raise TaskprioError(
                WRITE_FAILED.format(path=output.out_dir, reason=e.strerror or e)
            ) from e
        except KeyboardInterrupt as e:
            raise WriteInterrupted(output.committed) from e
    return FolderRun(
        scenario, result, metrics, written.out_dir, written.report, written.files, wall
    )
