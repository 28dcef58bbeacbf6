r"""``taskprio bench``: the full control tick of taskprio beside pink and mink, in one process.

A tick is: update the kinematics for the current q, evaluate the tasks, resolve, integrate
:math:`q \leftarrow q \oplus \dot q\,\Delta t`. Each row times thousands of ticks after a
warm-up, repeated (the variants interleaved so that they share the machine's noise), and
reports the median and 90th percentile in microseconds (up to 5000 ticks per run, fewer
for a variant slower than :data:`RUN_BUDGET_S` allows, never fewer than :data:`MIN_TICKS`).
Variants of ours:

* ``stack``: ``Robot.update(q)`` + ``Stack.velocity(robot)`` + integrate, as shipped (for
  these stacks of built-in tasks: the compiled tick of :mod:`taskprio.compiled`);
* ``ref``: the same Stack with the Python task fills and the plain NumPy reference resolver
  of :mod:`taskprio.hierarchy.velocity` (:func:`reference_resolver`), for comparison.

Torque-level rows (``Robot.update(q, v)`` + ``Stack.torque(robot)`` + a semi-implicit Euler
step with the returned acceleration) have no peer: pink and mink are kinematic.

Peers (optional ``bench`` extra): pink and mink on the same robot and tasks as weighted
costs, with their default limits and the daqp QP solver; marked absent when not installed.
The speedup of a row is peer median / our median.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import resource
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

import taskprio.stack as stack_module
from taskprio import compiled
from taskprio.bench import peers
from taskprio.bench.scenarios import (
    DT,
    Scenario,
    TorqueScenario,
    all_scenarios,
    torque_scenarios,
)
from taskprio.hierarchy import fast
from taskprio.hierarchy import torque as torque_module
from taskprio.hierarchy import velocity as reference
from taskprio.hierarchy.results import LevelDiagnostics, TorqueResult
from taskprio.stack import Assembly, Stack

__all__ = ["Row", "main", "reference_resolver", "run"]

PEERS = ("pink", "mink")
Array = NDArray[np.float64]


@dataclass
class Row:
    """One benchmark row (one scenario against one peer), as printed by ``--json``.

    Attributes:
        name: scenario.
        level: ``"velocity"`` or ``"torque"``.
        median_us, p90_us: our tick (the Stack as shipped) [us].
        peer: ``"pink"``, ``"mink"`` or ``"none"`` (torque rows).
        peer_median_us, peer_p90_us: the peer's tick [us], None when absent.
        speedup: peer_median_us / median_us, None when absent.
        peer_status: ``"ok"`` or why the peer did not run.
        ref_median_us: the same tick with the plain reference resolver [us].
        ref_speedup: ref_median_us / median_us.
        ref_max_diff: largest |x_stack - x_ref| (qdot, or tau for torque rows) on the
            start state.
    """

    name: str
    level: str
    median_us: float
    p90_us: float
    peer: str
    peer_median_us: float | None
    peer_p90_us: float | None
    speedup: float | None
    peer_status: str
    ref_median_us: float
    ref_speedup: float
    ref_max_diff: float


def _reference_solve(
    self: Stack, asm: Assembly, weight: ArrayLike | None
) -> tuple[Array, tuple[LevelDiagnostics, ...]]:
    return reference._resolve(asm.mats, self.method, asm.inverse, self.projector, weight)


def _reference_torque(
    J: Array,
    a: Array,
    sizes: tuple[int, ...],
    mass_matrix: ArrayLike,
    bias: ArrayLike,
    inverse: reference.InverseSpec | Sequence[reference.InverseSpec],
    chol: Array | None = None,
) -> TorqueResult:
    offs = np.cumsum((0, *sizes))
    levels = [(J[offs[k] : offs[k + 1]], a[offs[k] : offs[k + 1]]) for k in range(len(sizes))]
    with _no_fast_torque():
        return torque_module.resolve_torque(
            levels, mass_matrix=mass_matrix, bias=bias, inverse=inverse
        )


@contextlib.contextmanager
def _no_fast_torque() -> Iterator[None]:
    saved = torque_module.recursion_stacked
    torque_module.recursion_stacked = lambda *args, **kwargs: None
    try:
        yield
    finally:
        torque_module.recursion_stacked = saved


def _no_compiled_tick(self: Stack, robot: object) -> None:
    return None


@contextlib.contextmanager
def reference_resolver() -> Iterator[None]:
    """Run every Stack on the Python task fills and the plain NumPy reference resolvers for
    the block (no compiled tick of :mod:`taskprio.compiled`; bench and tests only)."""
    saved = Stack._solve, Stack._compiled_velocity, stack_module._resolve_torque_stacked
    Stack._solve = _reference_solve  # type: ignore[method-assign]
    Stack._compiled_velocity = _no_compiled_tick  # type: ignore[method-assign]
    stack_module._resolve_torque_stacked = _reference_torque
    try:
        yield
    finally:
        Stack._solve = saved[0]  # type: ignore[method-assign]
        Stack._compiled_velocity = saved[1]  # type: ignore[method-assign]
        stack_module._resolve_torque_stacked = saved[2]


def _stack_tick(sc: Scenario) -> tuple[Callable[[], None], Callable[[], Array]]:
    robot = sc.robot
    stack = sc.stack()
    model = robot.model
    state = {"q": sc.q0.copy()}

    def tick() -> None:
        robot.update(state["q"])
        qdot = stack.velocity(robot).qdot
        state["q"] = pin.integrate(model, state["q"], qdot * DT)

    def start() -> Array:
        robot.update(sc.q0)
        return stack.velocity(robot).qdot

    return tick, start


def _torque_tick(sc: TorqueScenario) -> tuple[Callable[[], None], Callable[[], Array]]:
    robot = sc.robot
    stack = sc.stack()
    model = robot.model
    state = {"q": sc.q0.copy(), "v": sc.v0.copy()}

    def tick() -> None:
        robot.update(state["q"], state["v"])
        res = stack.torque(robot)
        v = state["v"] + res.qddot * DT
        state["v"] = v
        state["q"] = pin.integrate(model, state["q"], v * DT)

    def start() -> Array:
        robot.update(sc.q0, sc.v0)
        return stack.torque(robot).tau

    return tick, start


#: Wall-clock budget of one timed run [s]: a slow variant (a peer on the 112-joint snake at
#: ~7 ms per tick) runs fewer ticks, never fewer than :data:`MIN_TICKS`.
RUN_BUDGET_S = 1.5
MIN_TICKS = 200


def _time(tick: Callable[[], None], warm: int, count: int) -> tuple[list[float], float]:
    """Durations [us] of ``count`` ticks after ``warm`` ones, and the RSS growth [MiB] over
    the timed ticks (their sample buffer is allocated before: only the ticks count)."""
    clock = time.perf_counter_ns
    t0 = clock()
    for _ in range(warm):
        tick()
    per_tick = (clock() - t0) * 1e-9 / max(warm, 1)
    count = max(min(count, int(RUN_BUDGET_S / max(per_tick, 1e-9))), min(count, MIN_TICKS))
    out = np.zeros(count, dtype=np.int64)
    rss0 = _rss_kib()
    for i in range(count):
        t0 = clock()
        tick()
        out[i] = clock() - t0
    grown = (_rss_kib() - rss0) / 1024.0
    return (out * 1e-3).tolist(), grown


def _stats(samples: list[float]) -> tuple[float, float]:
    a = np.asarray(samples)
    return float(np.median(a)), float(np.percentile(a, 90))


def _rss_kib() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * (resource.getpagesize() // 1024)


def run(
    *, quick: bool = False, use_peers: bool = True, log: Callable[[str], None] | None = None
) -> tuple[list[Row], dict[str, float]]:
    """Run every row; returns the rows and memory figures (peak RSS, RSS growth) [MiB]."""
    warm, count, repeats = (30, 200, 2) if quick else (300, 5000, 3)
    compiled.warm_up()
    rows: list[Row] = []
    growth = 0.0
    builds: list[Callable[[], Scenario | TorqueScenario]] = [*all_scenarios(quick)]
    builds += torque_scenarios()
    for build in builds:
        sc = build()
        if log:
            log(f"{sc.name} ...")
        torque = isinstance(sc, TorqueScenario)
        tick, start = _torque_tick(sc) if isinstance(sc, TorqueScenario) else _stack_tick(sc)
        ours_x = start()
        with reference_resolver():
            ref_x = start()
        diff = float(np.max(np.abs(ours_x - ref_x)))
        ticks: dict[str, Callable[[], None]] = {"stack": tick}
        status: dict[str, str] = {}
        row_peers: tuple[str, ...] = ("none",) if torque else PEERS
        for peer in row_peers:
            if torque:
                status[peer] = "no torque-level peer (pink and mink are kinematic)"
                continue
            assert isinstance(sc, Scenario)
            why = peers.available(peer) if use_peers else "disabled (--no-peers)"
            if why is None:
                try:
                    make = peers.pink_tick if peer == "pink" else peers.mink_tick
                    ticks[peer] = make(sc)[0]
                    ticks[peer]()
                    why = "ok"
                except Exception as e:  # a peer's failure must not stop our rows
                    why = f"failed: {type(e).__name__}: {e}"[:120]
                    ticks.pop(peer, None)
            status[peer] = why
        samples: dict[str, list[float]] = {k: [] for k in [*ticks, "ref"]}
        for _ in range(repeats):
            got, grown = _time(ticks["stack"], warm, count)
            samples["stack"] += got
            growth = max(growth, grown)
            with reference_resolver():
                samples["ref"] += _time(ticks["stack"], warm, count)[0]
            for peer in PEERS:
                if peer in ticks:
                    samples[peer] += _time(ticks[peer], warm, count)[0]
        med = {k: _stats(v) for k, v in samples.items() if v}
        ours, ours90 = med["stack"]
        ref_m = med["ref"][0]
        for peer in row_peers:
            pm, p90 = med.get(peer, (math.nan, math.nan))
            present = peer in med
            rows.append(
                Row(
                    sc.name,
                    "torque" if torque else "velocity",
                    ours,
                    ours90,
                    peer,
                    pm if present else None,
                    p90 if present else None,
                    pm / ours if present else None,
                    status[peer],
                    ref_m,
                    ref_m / ours,
                    diff,
                )
            )
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return rows, {"peak_rss_mib": peak, "rss_growth_mib": growth}


def _fmt(x: float | None, digits: int = 1) -> str:
    return "absent" if x is None else f"{x:.{digits}f}"


def _table(rows: list[Row], memory: dict[str, float]) -> str:
    head = (
        f"{'row':<30} {'stack':>7} {'p90':>7} {'ref':>7} {'x ref':>6} "
        f"{'peer':>5} {'peer':>8} {'x peer':>7}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r.name:<30} {r.median_us:7.1f} {r.p90_us:7.1f} {r.ref_median_us:7.1f} "
            f"{r.ref_speedup:6.2f} {r.peer:>5} {_fmt(r.peer_median_us):>8} "
            f"{_fmt(r.speedup, 2):>7}"
        )
    lines.append("")
    lines.append(
        "medians in us per full tick (update, tasks, resolve, integrate); stack = as shipped, "
        "ref = the same Stack on the Python task fills and the NumPy reference resolver; "
        "x = other/stack"
    )
    absent = sorted({f"{r.peer}: {r.peer_status}" for r in rows if r.peer_status != "ok"})
    lines += [f"absent {a}" for a in absent]
    worst = max(r.ref_max_diff for r in rows)
    lines.append(f"stack vs reference resolver on the start states: max |diff| {worst:.1e}")
    lines.append(
        f"peak RSS {memory['peak_rss_mib']:.0f} MiB; largest RSS growth over a timed run of ours "
        f"{memory['rss_growth_mib']:.2f} MiB; numba: {fast.HAVE_NUMBA}"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``taskprio bench [--json] [--quick] [--no-peers]``; returns the exit code."""
    parser = argparse.ArgumentParser(prog="taskprio bench", description=__doc__.split("\n")[0])
    parser.add_argument("--json", action="store_true", help="machine-readable rows on stdout")
    parser.add_argument("--quick", action="store_true", help="few ticks, small rows (CI)")
    parser.add_argument("--no-peers", action="store_true", help="do not run pink or mink")
    args = parser.parse_args(argv)
    log = None if args.json else (lambda s: print(s, file=sys.stderr, flush=True))
    rows, memory = run(quick=args.quick, use_peers=not args.no_peers, log=log)
    if args.json:
        print(json.dumps({"rows": [asdict(r) for r in rows], "memory": memory}, indent=1))
    else:
        print(_table(rows, memory))
    return 0
