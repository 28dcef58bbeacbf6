r"""What a sweep runs: the grid of ``--set`` values and the random draws of a ``[sweep]`` table.

A sweep starts from one scenario file. Its points are the cartesian product of the grid axes
(``--set KEY=V1,V2,...`` on the command line, ``[[sweep.grid]]`` tables in the file), each
combined with ``N`` random draws (``--samples N``, ``[[sweep.random]]`` tables in the file);
a key is a dotted path into the scenario document, with ``[i]`` for an array entry
(``controller.eps``, ``current.velocity[1]``, ``levels[0].tasks[0].kp``). Every point is a
dictionary ``{key: value}`` applied to the parsed file before it is validated, so a bad value
fails with the scenario's own located error.

The ``[sweep]`` table of a scenario file (ignored by ``taskprio run``)::

    [sweep]
    name = "planar-damping-grid"    # shown by taskprio list (default: the scenario's name)
    description = "..."
    samples = 100                   # random draws per grid point (default 0, or 1 with draws)
    seed = 0                        # seed of the draws

    [[sweep.grid]]
    key = "controller.eps"
    values = [0.01, 0.02, 0.05]     # or: range = [start, stop, count], spacing = "linear" | "log"

    [[sweep.random]]
    key = "mismatch.added_mass"
    distribution = "uniform"        # uniform (low, high) | log_uniform (low, high > 0) |
    low = -0.2                      # normal (mean, std, low, high: truncated to the bounds)
    high = 0.2
"""

from __future__ import annotations

import itertools
import math
import re
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from taskprio.errors import TaskprioError
from taskprio.scenarios.loader import file_scenario, parse_document, read_text
from taskprio.scenarios.schema import ScenarioError

__all__ = [
    "Axis",
    "BuiltinSweep",
    "Draw",
    "SweepPlan",
    "builtin_sweeps",
    "parse_set",
    "read_plan",
]

#: Distributions of ``[[sweep.random]]``.
DISTRIBUTIONS = ("uniform", "log_uniform", "normal")
#: Largest number of runs one sweep may have (a typo guard).
MAX_RUNS = 100_000
#: A key: names and ``[i]`` indices joined by dots.
KEY_PATTERN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\[\d+\])*(\.[A-Za-z_][A-Za-z0-9_]*(\[\d+\])*)*")


@dataclass(frozen=True)
class Axis:
    """One grid axis: a key and its values."""

    key: str
    values: tuple[Any, ...]


@dataclass(frozen=True)
class Draw:
    """One random parameter: a key, a distribution and its parameters (with the bounds)."""

    key: str
    distribution: str
    params: Mapping[str, float]

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` draws from the distribution, within its bounds."""
        p = self.params
        if self.distribution == "uniform":
            return rng.uniform(p["low"], p["high"], n)
        if self.distribution == "log_uniform":
            return np.exp(rng.uniform(math.log(p["low"]), math.log(p["high"]), n))
        from scipy.stats import truncnorm

        a, b = (p["low"] - p["mean"]) / p["std"], (p["high"] - p["mean"]) / p["std"]
        return np.asarray(
            truncnorm.rvs(a, b, loc=p["mean"], scale=p["std"], size=n, random_state=rng)
        )


@dataclass(frozen=True)
class SweepPlan:
    """The runs of one sweep.

    Attributes:
        source: the scenario file.
        name: the sweep's name (its ``[sweep] name`` or the scenario's name).
        axes: the grid axes, in order.
        draws: the random parameters.
        samples: random draws per grid point (0: the grid only).
        seed: seed of the draws.
    """

    source: Path
    name: str
    axes: tuple[Axis, ...] = ()
    draws: tuple[Draw, ...] = ()
    samples: int = 0
    seed: int = 0

    @property
    def keys(self) -> list[str]:
        """The swept keys: the grid's, then the random ones."""
        return [a.key for a in self.axes] + [d.key for d in self.draws]

    def points(self) -> list[dict[str, Any]]:
        """Every run's ``{key: value}``: grid points in order, each with its draws.

        The same plan gives the same points (the draws are seeded), which is what lets a
        resumed sweep recognise the runs it already has.
        """
        grid = [dict(zip([a.key for a in self.axes], combo)) for combo in self._combos()]
        if not self.draws or self.samples == 0:
            return grid
        rng = np.random.default_rng(self.seed)
        out: list[dict[str, Any]] = []
        for base in grid:
            columns = {d.key: d.sample(rng, self.samples) for d in self.draws}
            out.extend(
                {**base, **{k: float(v[i]) for k, v in columns.items()}}
                for i in range(self.samples)
            )
        return out

    def _combos(self) -> list[tuple[Any, ...]]:
        return list(itertools.product(*(a.values for a in self.axes)))


@dataclass(frozen=True)
class BuiltinSweep:
    """A sweep file shipped with taskprio, for ``taskprio list``."""

    name: str
    description: str
    robot: str
    level: str
    source: Path


# ----------------------------------------------------------------------------- values
def _scalar(text: str) -> Any:
    """A command-line value as TOML would read it: integer, float, boolean or string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _range(start: float, stop: float, count: int, spacing: str, where: str) -> tuple[float, ...]:
    if count < 1:
        raise TaskprioError(f"{where}: the range needs a count >= 1, got {count}")
    if spacing == "log":
        if start <= 0 or stop <= 0:
            raise TaskprioError(f"{where}: a log range needs start and stop > 0")
        return tuple(float(x) for x in np.geomspace(start, stop, count))
    return tuple(float(x) for x in np.linspace(start, stop, count))


def parse_set(text: str) -> Axis:
    """One ``--set`` option: ``KEY=V1,V2,...`` or ``KEY=START:STOP:COUNT`` (linear, inclusive).

    Raises:
        TaskprioError: a key that is not a dotted path, no value, or a bad range.
    """
    key, sep, values = text.partition("=")
    key = key.strip()
    where = f"--set {text!r}"
    if not sep or not KEY_PATTERN.fullmatch(key):
        raise TaskprioError(
            f"{where}: expected KEY=V1,V2,... or KEY=START:STOP:COUNT with a dotted KEY "
            "such as controller.eps"
        )
    if re.fullmatch(r"[^,:]+:[^,:]+:\d+", values.strip()):
        start, stop, count = values.split(":")
        try:
            return Axis(key, _range(float(start), float(stop), int(count), "linear", where))
        except ValueError as e:
            raise TaskprioError(f"{where}: START and STOP must be numbers") from e
    items = [v.strip() for v in values.split(",")]
    if not values.strip() or any(not v for v in items):
        raise TaskprioError(f"{where}: give at least one value, separated by commas")
    return Axis(key, tuple(_scalar(v) for v in items))


# ----------------------------------------------------------------------------- the table
class _Where:
    """Located errors of one file's ``[sweep]`` table."""

    def __init__(self, file: str, locate: Callable[[str], int | None]) -> None:
        self.file = file
        self.locate = locate

    def error(self, path: str, problem: str) -> ScenarioError:
        return ScenarioError(path, problem, file=self.file, line=self.locate(path))

    def table(self, obj: Any, path: str, allowed: Sequence[str]) -> dict[str, Any]:
        if not isinstance(obj, Mapping):
            raise self.error(path, f"must be a table, got {type(obj).__name__}")
        for k in obj:
            if k not in allowed:
                raise self.error(f"{path}.{k}", f"unknown field; fields are: {', '.join(allowed)}")
        return dict(obj)

    def number(self, obj: Mapping[str, Any], key: str, path: str) -> float:
        if key not in obj:
            raise self.error(f"{path}.{key}", "is required")
        v = obj[key]
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise self.error(f"{path}.{key}", f"must be a finite number, got {v!r}")
        return float(v)

    def count(self, obj: Mapping[str, Any], key: str, path: str, default: int) -> int:
        v = obj.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise self.error(f"{path}.{key}", f"must be an integer >= 0, got {v!r}")
        return int(v)

    def key(self, obj: Mapping[str, Any], path: str) -> str:
        k = obj.get("key")
        if not isinstance(k, str) or not KEY_PATTERN.fullmatch(k):
            raise self.error(
                f"{path}.key", f"must be a dotted key such as 'controller.eps', got {k!r}"
            )
        if k.split(".")[0].split("[")[0] == "sweep":
            raise self.error(f"{path}.key", "cannot sweep the [sweep] table itself")
        return k


def _grid_axis(w: _Where, obj: Any, path: str) -> Axis:
    t = w.table(obj, path, ("key", "values", "range", "spacing"))
    key = w.key(t, path)
    if ("values" in t) == ("range" in t):
        raise w.error(path, "give exactly one of 'values' (an array) and 'range'")
    if "values" in t:
        values = t["values"]
        if not isinstance(values, list) or not values:
            raise w.error(f"{path}.values", "must be a non-empty array")
        return Axis(key, tuple(values))
    r = t["range"]
    if (
        not isinstance(r, list)
        or len(r) != 3
        or isinstance(r[2], bool)
        or not isinstance(r[2], int)
    ):
        raise w.error(f"{path}.range", "must be [start, stop, count] with an integer count")
    spacing = t.get("spacing", "linear")
    if spacing not in ("linear", "log"):
        raise w.error(f"{path}.spacing", f"must be 'linear' or 'log', got {spacing!r}")
    bounds = {"start": r[0], "stop": r[1]}
    start, stop = (w.number(bounds, k, f"{path}.range") for k in ("start", "stop"))
    try:
        return Axis(key, _range(start, stop, r[2], spacing, path))
    except TaskprioError as e:
        raise w.error(f"{path}.range", str(e).split(": ", 1)[-1]) from e


def _draw(w: _Where, obj: Any, path: str) -> Draw:
    t = w.table(obj, path, ("key", "distribution", "low", "high", "mean", "std"))
    key = w.key(t, path)
    dist = t.get("distribution")
    if dist not in DISTRIBUTIONS:
        raise w.error(
            f"{path}.distribution", f"{dist!r} is not allowed; allowed: {', '.join(DISTRIBUTIONS)}"
        )
    needed = ("mean", "std", "low", "high") if dist == "normal" else ("low", "high")
    extra = sorted(set(t) - {"key", "distribution", *needed})
    if extra:
        raise w.error(f"{path}.{extra[0]}", f"is not a parameter of the {dist} distribution")
    params = {k: w.number(t, k, path) for k in needed}
    if params["high"] <= params["low"]:
        raise w.error(f"{path}.high", "must be > low")
    if dist == "log_uniform" and params["low"] <= 0:
        raise w.error(f"{path}.low", "must be > 0 for a log-uniform distribution")
    if dist == "normal" and params["std"] <= 0:
        raise w.error(f"{path}.std", "must be > 0")
    return Draw(key, dist, params)


def _read_document(path: Path) -> tuple[dict[str, Any], Callable[[str], int | None]]:
    """The parsed TOML of a scenario file and its line locator."""
    return parse_document(read_text(path), file=str(path))


def read_plan(
    path: str | Path,
    sets: Sequence[Axis] = (),
    *,
    samples: int | None = None,
    seed: int | None = None,
) -> SweepPlan:
    """The sweep of a scenario file: its ``[sweep]`` table, then the command-line options.

    A ``--set`` axis replaces the file's grid axis of the same key (or adds one);
    ``samples`` and ``seed`` replace the file's.

    Raises:
        ScenarioError: a ``[sweep]`` table that does not follow the format (file, line, field).
        TaskprioError: a sweep with no run, or more than :data:`MAX_RUNS`.
    """
    p = Path(path)
    doc, locate = _read_document(p)
    w = _Where(str(p), locate)
    sw = w.table(
        doc.get("sweep", {}), "sweep", ("name", "description", "samples", "seed", "grid", "random")
    )
    scenario = doc.get("scenario", {})
    name = sw.get("name", scenario.get("name", p.stem) if isinstance(scenario, Mapping) else p.stem)
    if not isinstance(name, str) or not re.fullmatch(r"[a-z0-9][a-z0-9-]*", name):
        raise w.error("sweep.name", f"must be lowercase letters, digits and dashes, got {name!r}")
    for table in ("grid", "random"):
        if table in sw and not isinstance(sw[table], list):
            raise w.error(f"sweep.{table}", f"must be an array of [[sweep.{table}]] tables")
    axes = {
        a.key: a
        for a in (_grid_axis(w, g, f"sweep.grid[{i}]") for i, g in enumerate(sw.get("grid", [])))
    }
    draws = tuple(_draw(w, d, f"sweep.random[{i}]") for i, d in enumerate(sw.get("random", [])))
    for a in sets:
        axes[a.key] = a
    clash = sorted(set(axes) & {d.key for d in draws})
    if clash:
        raise TaskprioError(f"{p}: key {clash[0]!r} is both on the grid and drawn at random")
    n = samples if samples is not None else w.count(sw, "samples", "sweep", 1 if draws else 0)
    if samples is not None and samples < 0:
        raise TaskprioError(f"--samples must be >= 0, got {samples}")
    if n > 0 and not draws:
        raise TaskprioError(
            f"{p}: --samples needs random parameters; declare them in [[sweep.random]] tables"
        )
    plan = SweepPlan(
        p,
        name,
        tuple(axes.values()),
        draws,
        n,
        seed if seed is not None else w.count(sw, "seed", "sweep", 0),
    )
    total = math.prod(len(a.values) for a in plan.axes) * (n if draws and n else 1)
    if not plan.axes and not (draws and n):
        raise TaskprioError(
            f"{p}: nothing to sweep; give --set KEY=V1,V2,... or declare [[sweep.grid]] or "
            "[[sweep.random]] tables in the file"
        )
    if total > MAX_RUNS:
        raise TaskprioError(f"{p}: the sweep has {total} runs; at most {MAX_RUNS} are allowed")
    return plan


def builtin_sweep_files() -> list[Path]:
    """The sweep files shipped in the package, sorted by name."""
    root = resources.files("taskprio.scenarios").joinpath("sweeps")
    if not root.is_dir():
        return []
    return sorted(Path(str(p)) for p in root.iterdir() if str(p).endswith(".toml"))


def builtin_sweeps() -> list[BuiltinSweep]:
    """The shipped sweeps, with their scenario's robot and control level."""
    out = []
    for f in builtin_sweep_files():
        plan = read_plan(f)
        doc, _ = _read_document(f)
        info = file_scenario(f)
        out.append(
            BuiltinSweep(
                plan.name,
                str(doc.get("sweep", {}).get("description", info.description)),
                info.robot,
                info.level,
                f,
            )
        )
    return out
