"""``taskprio sweep``: what is swept, one run on a worker, and real Dask clusters end to end."""

from __future__ import annotations

import argparse
import json
import logging
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from taskprio.errors import TaskprioError, UnknownNameError
from taskprio.report._io import MANIFEST_NAME
from taskprio.scenarios.loader import builtin_files
from taskprio.scenarios.schema import ScenarioError
from taskprio.sweep import command
from taskprio.sweep.engine import run_sweep
from taskprio.sweep.run import read_row, row_path, run_point, scalar_metrics, set_key
from taskprio.sweep.spec import builtin_sweep_files, parse_set, read_plan

CIRCLE = next(f for f in builtin_files() if f.stem == "planar3-circle").read_text(encoding="utf-8")

SWEEP_TABLE = """
[sweep]
name = "circle-test"
samples = 3
seed = 7

[[sweep.grid]]
key = "controller.eps"
values = [0.02, 0.04]

[[sweep.random]]
key = "levels[1].tasks[0].kp"
distribution = "log_uniform"
low = 0.5
high = 4.0

[[sweep.random]]
key = "simulation.duration"
distribution = "normal"
mean = 0.2
std = 0.5
low = 0.1
high = 0.3
"""


def scenario(tmp_path: Path, text: str = CIRCLE, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def line_of(text: str, needle: str) -> int:
    return next(i for i, ln in enumerate(text.splitlines(), 1) if needle in ln)


# ----------------------------------------------------------------------------- what is swept
def test_set_takes_values_and_inclusive_ranges() -> None:
    axis = parse_set("controller.eps=0.01,0.02, 0.05")
    assert (axis.key, axis.values) == ("controller.eps", (0.01, 0.02, 0.05))
    assert parse_set("controller.inverse=dls,pinv").values == ("dls", "pinv")
    assert parse_set("robot.q0[1]=1").values == (1,)
    ranged = parse_set("controller.lambda_max=0.01:0.1:10").values
    assert len(ranged) == 10 and ranged[0] == 0.01 and ranged[-1] == pytest.approx(0.1)


@pytest.mark.parametrize("bad", ["eps", "controller.eps=", "=1,2", "a..b=1", "x=1,,2", "x=a:b:3"])
def test_a_bad_set_is_a_clear_error(bad: str) -> None:
    with pytest.raises(TaskprioError, match="--set"):
        parse_set(bad)


def test_keys_reach_into_tables_and_arrays() -> None:
    doc: dict[str, Any] = {"current": {"velocity": [0.0, 0.3, 0.0]}, "levels": [{"tasks": [{}]}]}
    set_key(doc, "current.velocity[1]", 0.5)
    set_key(doc, "levels[0].tasks[0].kp", 3.0)
    set_key(doc, "controller.eps", 0.1)
    assert doc["current"]["velocity"] == [0.0, 0.5, 0.0]
    assert doc["levels"][0]["tasks"][0]["kp"] == 3.0 and doc["controller"] == {"eps": 0.1}
    with pytest.raises(TaskprioError, match=r"has no entry \[5\]"):
        set_key(doc, "current.velocity[5]", 1.0)
    with pytest.raises(TaskprioError, match="is not a table"):
        set_key(doc, "controller.eps.x", 1.0)


def test_the_plan_is_the_grid_times_seeded_draws_within_bounds(tmp_path: Path) -> None:
    path = scenario(tmp_path, CIRCLE + SWEEP_TABLE)
    plan = read_plan(path)
    points = plan.points()
    assert plan.name == "circle-test" and len(points) == 2 * 3
    assert [p["controller.eps"] for p in points] == [0.02] * 3 + [0.04] * 3
    kp = np.array([p["levels[1].tasks[0].kp"] for p in points])
    duration = np.array([p["simulation.duration"] for p in points])
    assert np.all((kp >= 0.5) & (kp <= 4.0)) and np.all((duration >= 0.1) & (duration <= 0.3))
    assert points == read_plan(path).points()  # seeded: a resumed sweep finds the same runs
    assert points != read_plan(path, seed=8).points()
    more = read_plan(path, [parse_set("controller.eps=0.01,0.02,0.03")], samples=2)
    assert len(more.points()) == 3 * 2


def test_a_bad_sweep_table_names_the_field_and_line(tmp_path: Path) -> None:
    text = CIRCLE + SWEEP_TABLE.replace('distribution = "log_uniform"', 'distribution = "cauchy"')
    with pytest.raises(ScenarioError) as info:
        read_plan(scenario(tmp_path, text))
    assert info.value.field == "sweep.random[0].distribution"
    assert info.value.line == line_of(text, 'distribution = "cauchy"')
    assert "uniform, log_uniform, normal" in str(info.value)


def test_a_sweep_with_nothing_to_vary_is_refused(tmp_path: Path) -> None:
    with pytest.raises(TaskprioError, match="nothing to sweep"):
        read_plan(scenario(tmp_path))
    with pytest.raises(TaskprioError, match="needs random parameters"):
        read_plan(scenario(tmp_path), samples=5)


def test_the_builtin_sweeps_have_their_sizes() -> None:
    sizes = {f.stem: len(read_plan(f).points()) for f in builtin_sweep_files()}
    assert sizes == {"planar-damping-grid": 25, "vms-model-errors": 30, "talos-push-sizes": 6}


def test_a_builtin_sweep_is_found_by_name_and_a_wrong_name_lists_them(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    with pytest.raises(UnknownNameError) as info:
        command.run(parser.parse_args(["no-such-sweep"]))
    assert {"planar-damping-grid", "vms-model-errors", "talos-push-sizes"} <= set(info.value.valid)
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "mine.txt").write_text("a user's file")
    args = parser.parse_args(["talos-push-sizes", "--out", str(tmp_path / "taken")])
    with pytest.raises(TaskprioError, match="not empty and holds no sweep"):
        command.run(args)
    assert (tmp_path / "taken" / "mine.txt").read_text() == "a user's file"


# ----------------------------------------------------------------------------- one run
def test_one_run_writes_its_folder_and_its_row(tmp_path: Path) -> None:
    folder = tmp_path / "run"
    params = {"simulation.duration": 0.1, "controller.inverse": "dls"}
    row = run_point(CIRCLE, str(tmp_path / "s.toml"), params, str(folder), 0)
    assert row["status"] == "ok" and row["controller.inverse"] == "dls"
    metrics = json.loads((folder / "metrics.json").read_text())
    assert metrics["inverse"] == "dls"
    assert metrics["simulated_time"] == pytest.approx(0.1, abs=0.0101)  # within a tick
    assert row["level1_rms_error"] == metrics["levels"][0]["rms_error"]
    assert row == json.loads(row_path(folder).read_text()) == read_row(folder)
    assert row_path(folder) == tmp_path / "run.sweep-run.json"
    assert (folder / "report.html").is_file()
    # The run folder holds one run and its marker, nothing else: taskprio run may replace it.
    listed = json.loads((folder / MANIFEST_NAME).read_text())["files"]
    assert sorted(p.name for p in folder.iterdir()) == sorted([*listed, MANIFEST_NAME])
    again = run_point(CIRCLE, str(tmp_path / "s.toml"), params, str(folder), 0)
    assert again["status"] == "ok"


def test_a_run_folder_with_a_foreign_file_is_refused_and_kept(tmp_path: Path) -> None:
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "notes.txt").write_text("mine")
    row = run_point(CIRCLE, str(tmp_path / "s.toml"), {}, str(folder), 0)
    assert row["status"] == "invalid" and "did not write" in row["reason"]
    assert row["folder"] == "" and (folder / "notes.txt").read_text() == "mine"


def test_a_bad_value_is_a_row_with_the_located_reason(tmp_path: Path) -> None:
    row = run_point(CIRCLE, "s.toml", {"controller.inverse": "magic"}, str(tmp_path / "r"), 3)
    assert row["run"] == "run-0004" and row["status"] == "invalid"
    assert (
        "controller.inverse" in row["reason"]
        and f"line {line_of(CIRCLE, 'inverse =')}" in (row["reason"])
    )


def test_scalar_metrics_are_flat_columns() -> None:
    m = {
        "ticks": 10,
        "min_sigma": None,
        "levels": [{"rms_error": 0.1, "max_error": float("nan")}],
        "controller_us": {"median": 12.0},
        "extra": {"ee_error_m": 0.002, "completed": True, "label": "x"},
    }
    flat = scalar_metrics(m)
    assert {k: v for k, v in flat.items() if v is not None} == {
        "ticks": 10.0,
        "level1_rms_error": 0.1,
        "controller_us_median": 12.0,
        "extra_ee_error_m": 0.002,
        "extra_completed": 1.0,
    }
    # Every run has the same columns, missing values as None.
    assert {"min_sigma", "peak_torque", "level1_max_error", "level1_final_error"} <= set(flat)


# ----------------------------------------------------------------------------- on Dask
def _check_tables(out: Path, statuses: Mapping[str, str]) -> pd.DataFrame:
    """The parquet and CSV tables agree, with one row and status per run."""
    frame = pd.read_parquet(out / "results.parquet")
    csv = pd.read_csv(out / "results.csv")
    assert list(frame["run"]) == list(csv["run"]) == sorted(statuses)
    assert dict(zip(frame["run"], frame["status"])) == dict(statuses)
    assert list(frame.columns[:1]) == ["run"] and "wall_time_s" in frame.columns
    return frame


def test_a_grid_on_a_local_cluster_with_a_failing_run(tmp_path: Path) -> None:
    path = scenario(tmp_path)
    plan = read_plan(
        path,
        [parse_set("controller.eps=0.04,-1"), parse_set("simulation.duration=0.1,0.15")],
    )
    out = tmp_path / "sweep"
    outcome = run_sweep(plan, out, workers=2)
    assert outcome.total == 4 and not outcome.interrupted
    statuses = {"run-0001": "ok", "run-0002": "ok", "run-0003": "invalid", "run-0004": "invalid"}
    frame = _check_tables(out, statuses)
    ok = frame[frame["status"] == "ok"]
    assert list(ok["simulation.duration"]) == [0.1, 0.15]
    assert np.allclose(ok["simulated_time"], [0.1, 0.15], atol=0.0101)  # within a tick
    assert ok["level1_rms_error"].notna().all() and ok["wall_time_s"].gt(0).all()
    bad = frame[frame["status"] == "invalid"]
    assert bad["reason"].str.contains("controller.eps").all()
    for run in ("run-0001", "run-0002"):
        assert (out / "runs" / run / "report.html").is_file()
    page = (out / "sweep.html").read_text(encoding="utf-8")
    assert page.count("data:image/png;base64,") >= 3 and "<script" in page
    assert "must be &gt; 0" in page and 'class="sortable"' in page
    assert "http://" not in page and "https://" not in page
    with pytest.raises(TaskprioError, match="already holds a sweep"):
        run_sweep(plan, out, workers=2)


@pytest.fixture(scope="module")
def cluster() -> Iterator[Any]:
    """A second cluster, started here: the sweep reaches it by its scheduler's address."""
    from distributed import LocalCluster

    with LocalCluster(
        n_workers=1,
        threads_per_worker=1,
        processes=True,
        dashboard_address=":0",
        silence_logs=logging.ERROR,
    ) as c:
        yield c


def test_interrupted_then_resumed_on_a_scheduler_address(tmp_path: Path, cluster: Any) -> None:
    path = scenario(tmp_path)
    out = tmp_path / "sweep"
    plan = read_plan(path, [parse_set("simulation.duration=0.05,0.08")])
    assert len(plan.points()) == 2

    def interrupt(done: int, total: int, row: Mapping[str, Any] | None) -> None:
        if row is not None:
            raise KeyboardInterrupt

    first = run_sweep(plan, out, scheduler=cluster.scheduler_address, progress=interrupt)
    assert first.interrupted and len(first.rows) == 1
    done = first.rows[0]["run"]
    _check_tables(out, {done: "ok"})
    kept = (out / "runs" / done / "metrics.json").stat().st_mtime_ns

    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    argv = [str(path), "--set", "simulation.duration=0.05,0.08", "--out", str(out)]
    args = parser.parse_args([*argv, "--scheduler", cluster.scheduler_address, "--resume"])
    assert command.run(args) == 0
    _check_tables(out, {"run-0001": "ok", "run-0002": "ok"})
    assert (out / "runs" / done / "metrics.json").stat().st_mtime_ns == kept
    prefixes = {str(k) for k in cluster.scheduler.task_prefixes}
    assert any(p.startswith("taskprio") for p in prefixes)
