r"""``taskprio bench``: the full control tick of taskprio beside pink and mink, in one process.

A tick is: update the kinematics for the current q, evaluate the tasks, resolve, integrate
:math:`q \leftarrow q \oplus \dot q\,\Delta t`. Each row times thousands of ticks after a
warm-up, repeated (the variants interleaved so that they share the machine's noise), and
reports the median and 90th percentile in microseconds (up to 5000 ticks per run, fewer
for a variant slower than :data:`RUN_BUDGET_S` allows, never fewer than :data:`MIN_TICKS`).
Variants of ours:

* ``stack``: ``Robot.update(q)`` + ``Stack.velocity(robot)`` + integrate, as shipped;
* ``stack+fast``: the same with the Stack's resolver switched to
  :func:`taskprio.hierarchy.fast.resolve_velocity_fast` (what the one-line wiring gives);
* ``lean``: :class:`taskprio.bench.lean.LeanTick`, the prototype of the proposed assembly.

Peers (optional ``bench`` extra): pink and mink on the same robot and tasks as weighted
costs, with their default limits and the daqp QP solver; marked absent when not installed.
The speedup of a row is peer median / our median (``stack+fast``; ``lean`` in its own column).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import resource
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass

import numpy as np
import pinocchio as pin

from taskprio.bench import peers
from taskprio.bench.lean import LeanTick
from taskprio.bench.scenarios import DT, Scenario, all_scenarios
from taskprio.hierarchy import fast

__all__ = ["Row", "main", "run"]

PEERS = ("pink", "mink")


@dataclass
class Row:
    """One benchmark row (one scenario against one peer), as printed by ``--json``.

    Attributes:
        name: scenario.
        median_us, p90_us: our tick (``stack+fast``) [us].
        peer: ``"pink"`` or ``"mink"``.
        peer_median_us, peer_p90_us: the peer's tick [us], None when absent.
        speedup: peer_median_us / median_us, None when absent.
        peer_status: ``"ok"`` or why the peer did not run.
        stack_median_us: our tick with the Stack as shipped [us].
        lean_median_us, lean_p90_us: the lean prototype [us].
        lean_speedup: peer_median_us / lean_median_us.
        lean_max_dqdot: largest |qdot_lean - qdot_stack| on the start state.
    """

    name: str
    median_us: float
    p90_us: float
    peer: str
    peer_median_us: float | None
    peer_p90_us: float | None
    speedup: float | None
    peer_status: str
    stack_median_us: float
    lean_median_us: float
    lean_p90_us: float
    lean_speedup: float | None
    lean_max_dqdot: float


@contextlib.contextmanager
def fast_stack_resolver() -> Iterator[None]:
    """Switch the Stack's velocity resolver to the fast one for the block (bench only)."""
    import taskprio.stack as stack_module

    saved = stack_module.resolve_velocity
    stack_module.resolve_velocity = fast.resolve_velocity_fast
    try:
        yield
    finally:
        stack_module.resolve_velocity = saved


def _stack_tick(sc: Scenario) -> Callable[[], None]:
    robot = sc.robot
    stack = sc.stack()
    model = robot.model
    state = {"q": sc.q0.copy()}

    def tick() -> None:
        robot.update(state["q"])
        qdot = stack.velocity(robot).qdot
        state["q"] = pin.integrate(model, state["q"], qdot * DT)

    return tick


def _lean_tick(sc: Scenario) -> tuple[Callable[[], None], float]:
    lean = LeanTick(sc.robot, sc.stack(), DT)
    err = lean.check(sc.robot, sc.q0)
    state = {"q": sc.q0.copy()}

    def tick() -> None:
        state["q"] = lean.step(state["q"])

    return tick, err


#: Wall-clock budget of one timed run [s]: a slow variant (a peer on the 112-joint snake at
#: ~7 ms per tick) runs fewer ticks, never fewer than :data:`MIN_TICKS`.
RUN_BUDGET_S = 1.5
MIN_TICKS = 200


def _time(tick: Callable[[], None], warm: int, count: int) -> list[float]:
    clock = time.perf_counter_ns
    t0 = clock()
    for _ in range(warm):
        tick()
    per_tick = (clock() - t0) * 1e-9 / max(warm, 1)
    count = max(min(count, int(RUN_BUDGET_S / max(per_tick, 1e-9))), min(count, MIN_TICKS))
    out = []
    for _ in range(count):
        t0 = clock()
        tick()
        out.append((clock() - t0) * 1e-3)
    return out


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
    fast.warm_up()
    rows: list[Row] = []
    growth = 0.0
    for build in all_scenarios(quick):
        sc = build()
        if log:
            log(f"{sc.name} ...")
        ticks: dict[str, Callable[[], None]] = {"stack": _stack_tick(sc)}
        lean, lean_err = _lean_tick(sc)
        ticks["lean"] = lean
        status: dict[str, str] = {}
        for peer in PEERS:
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
        samples: dict[str, list[float]] = {k: [] for k in [*ticks, "stack+fast"]}
        for _ in range(repeats):
            samples["stack"] += _time(ticks["stack"], warm, count)
            with fast_stack_resolver():
                samples["stack+fast"] += _time(ticks["stack"], warm, count)
            before = _rss_kib()
            samples["lean"] += _time(ticks["lean"], warm, count)
            growth = max(growth, (_rss_kib() - before) / 1024.0)
            for peer in PEERS:
                if peer in ticks:
                    samples[peer] += _time(ticks[peer], warm, count)
        med = {k: _stats(v) for k, v in samples.items() if v}
        ours, ours90 = med["stack+fast"]
        lean_m, lean90 = med["lean"]
        for peer in PEERS:
            pm, p90 = med.get(peer, (math.nan, math.nan))
            present = peer in med
            rows.append(
                Row(
                    sc.name,
                    ours,
                    ours90,
                    peer,
                    pm if present else None,
                    p90 if present else None,
                    pm / ours if present else None,
                    status[peer],
                    med["stack"][0],
                    lean_m,
                    lean90,
                    pm / lean_m if present else None,
                    lean_err,
                )
            )
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return rows, {"peak_rss_mib": peak, "lean_rss_growth_mib": growth}


def _fmt(x: float | None, digits: int = 1) -> str:
    return "absent" if x is None else f"{x:.{digits}f}"


def _table(rows: list[Row], memory: dict[str, float]) -> str:
    head = (
        f"{'row':<30} {'stack':>7} {'+fast':>7} {'p90':>7} {'lean':>6} {'p90':>6} "
        f"{'peer':>5} {'peer':>8} {'x fast':>7} {'x lean':>7}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r.name:<30} {r.stack_median_us:7.1f} {r.median_us:7.1f} {r.p90_us:7.1f} "
            f"{r.lean_median_us:6.1f} {r.lean_p90_us:6.1f} {r.peer:>5} "
            f"{_fmt(r.peer_median_us):>8} {_fmt(r.speedup, 2):>7} {_fmt(r.lean_speedup, 2):>7}"
        )
    lines.append("")
    lines.append("medians in us per full tick (update, tasks, resolve, integrate); x = peer/ours")
    absent = sorted({f"{r.peer}: {r.peer_status}" for r in rows if r.peer_status != "ok"})
    lines += [f"absent {a}" for a in absent]
    worst = max(r.lean_max_dqdot for r in rows)
    lines.append(f"lean vs Stack qdot: max |diff| {worst:.1e}")
    lines.append(
        f"peak RSS {memory['peak_rss_mib']:.0f} MiB; RSS growth over a timed run "
        f"{memory['lean_rss_growth_mib']:.2f} MiB; numba: {fast.HAVE_NUMBA}"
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
