r"""``taskprio bench``: the full control tick of taskprio beside pink and mink, in one process.

A tick is: update the kinematics for the current q, evaluate the tasks, resolve, integrate
:math:`q \leftarrow q \oplus \dot q\,\Delta t`. Each row times thousands of ticks after a
warm-up, repeated (the variants interleaved so that they share the machine's noise), and
reports the median and 90th percentile in microseconds (up to 5000 ticks per run, fewer for
a variant slower than the run's budget allows; see :data:`taskprio.bench.ticks.FULL`).

Rows (:mod:`taskprio.bench.scenarios`): Panda pose > posture and pose > elbow > posture,
Talos and G1 lfoot > rfoot > CoM > posture (floating base), snakes of 7 to 112 joints, each
beside its twin ``<row> +limits``, the Panda, Talos and G1 rows also beside ``<row> +hard
limits``; ``panda collision``; then the torque rows (Panda OSC + posture, Panda 4 levels,
Talos fixed base 4 levels) and their ``+limits`` twins.

Variants of a row, all on the same tasks:

* ours, ``stack``: ``Robot.update(q)`` + ``Stack(levels)`` ``.velocity(robot)`` (backend
  ``"auto"``, as shipped) + integrate. The row's ``backend`` is the ``.backend`` of its
  result on the start state; ``handed_over_fraction`` is the fraction of the timed ticks
  whose result had ``handed_over=True`` (a second, untimed pass over the same ticks);
* ``ref``: the same tasks in ``Stack(levels, backend="reference")``: the NumPy reference
  recursion of :mod:`taskprio.hierarchy.reference` on the Python task fills. It is chosen
  by the ``backend`` argument alone; the bench patches nothing (the former
  ``reference_resolver`` context manager, which monkeypatched Stack internals, is gone);
* pink and mink (optional ``bench`` extra; marked absent when not installed): the same
  tasks as weighted costs (1, 1e-1, 1e-2, 1e-3 by level), the daqp QP solver, and limits
  chosen so that each row compares like with like (:mod:`taskprio.bench.peers`):

  - a row without limits: our stack has no limit task; pink and mink get ``limits=[]``
    (no inequality; in particular not pink's default velocity limits);
  - a ``+limits`` row: our stack has ``JointLimitTask("limits", robot, band=0.1)`` as its
    first level (set-based: a joint inside 0.1 rad or m of a limit, or a quarter of a
    short range, becomes an equality row when the solution would drive it outward); pink
    gets ``[pink.limits.ConfigurationLimit(model)]`` and mink
    ``[mink.ConfigurationLimit(model)]`` (each at its default gain), which bound every
    joint with finite position limits: the same joints (``peer_limited_dofs``);
  - a ``+hard limits`` row: our stack has ``JointPositionLimits(robot, gain=0.5)`` and
    ``JointVelocityLimits(robot)`` as one inequality level on top (a strict hierarchy with
    inequalities, :func:`taskprio.hierarchy.resolve_hqp`); pink and mink get their
    ``ConfigurationLimit`` at the same gain and their ``VelocityLimit`` with the same
    bounds;
  - ``panda collision``: our stack has ``CollisionAvoidance`` on 3 pairs on top; mink gets
    ``CollisionAvoidanceLimit`` and pink ``SelfCollisionBarrier`` (pink has no collision
    limit) on the same pairs, distances and rate (:mod:`taskprio.bench.peers`).

Torque rows (``Robot.update(q, v)`` + ``Stack.torque(robot)`` + a semi-implicit Euler step
with the returned acceleration) have no peer (pink and mink are kinematic); beside them the
velocity tick of the same tasks is timed, and ``torque_over_velocity`` is the ratio of the
two medians. The speedup of a row is peer median / our median.

The whole run uses one BLAS thread (``threadpoolctl``), for every variant alike: a control
tick is single-threaded, and OpenBLAS's threads on small matrices only add contention (on a
loaded 2-core machine a 47 x 32 triangular solve was about 100 times slower with two threads
than with one). Log records up to WARNING are silenced during the run (pink warns on every
tick whose configuration is out of limits; its check still runs).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import resource
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, fields
from typing import Literal

import numpy as np
from threadpoolctl import threadpool_limits

from taskprio import compiled
from taskprio.bench import peers
from taskprio.bench.peers import PEERS, PeerTick
from taskprio.bench.scenarios import (
    Scenario,
    TorqueScenario,
    all_scenarios,
    collision_scenarios,
    torque_scenarios,
)
from taskprio.bench.ticks import (
    FULL,
    QUICK,
    Counts,
    OurTick,
    handed_over_fraction,
    stats,
    time_ticks,
)
from taskprio.jit import HAVE_NUMBA
from taskprio.tasks import JointLimitTask, JointPositionLimits

__all__ = ["Row", "main", "run"]


@dataclass
class Row:
    """One benchmark row (one scenario against one peer), as printed by ``--json``.

    Attributes:
        name: scenario (``<row> +limits`` with the joint-limit level on top, ``<row> +hard
            limits`` with hard position and velocity limits on top).
        level: ``"velocity"`` or ``"torque"``.
        limits: the row has joint limits on both sides.
        guarded_dofs: joints our joint-limit level (set-based or hard position limits)
            guards (0 without limits).
        median_us, p90_us: our tick (the Stack as shipped, backend ``"auto"``) [us].
        backend: ``.backend`` of our result on the start state.
        handed_over_fraction: fraction of our timed ticks handed over to the reference.
        peer: ``"pink"``, ``"mink"`` or ``"none"`` (torque rows).
        peer_median_us, peer_p90_us: the peer's tick [us], None when absent.
        speedup: peer_median_us / median_us, None when absent.
        peer_status: ``"ok"`` or why the peer did not run.
        peer_limited_dofs: velocity coordinates bounded by the peer's limits (0 without
            limits), None when absent.
        ref_median_us: the same tasks on ``backend="reference"`` [us].
        ref_speedup: ref_median_us / median_us.
        ref_backend: ``.backend`` of the reference stack's result on the start state.
        ref_max_diff: largest |x_stack - x_ref| (qdot, or tau for torque rows) on the
            start state.
        velocity_median_us: torque rows: the velocity tick of the same tasks [us].
        torque_over_velocity: torque rows: median_us / velocity_median_us.
        peer_limits: the limit objects the peer was built with (not in the JSON).
    """

    name: str
    level: str
    limits: bool
    guarded_dofs: int
    median_us: float
    p90_us: float
    backend: str
    handed_over_fraction: float
    peer: str
    peer_median_us: float | None
    peer_p90_us: float | None
    speedup: float | None
    peer_status: str
    peer_limited_dofs: int | None
    ref_median_us: float
    ref_speedup: float
    ref_backend: str
    ref_max_diff: float
    velocity_median_us: float | None = None
    torque_over_velocity: float | None = None
    peer_limits: tuple[object, ...] = field(default=(), metadata={"json": False})

    def as_json(self) -> dict[str, object]:
        """The row's JSON fields (every attribute but ``peer_limits``)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.metadata.get("json", True)}


def _guarded(sc: Scenario | TorqueScenario) -> int:
    """Joints guarded by the row's joint-limit tasks (set-based, or hard position limits)."""
    tasks = [t for level in sc.levels() for t in level]
    return sum(len(t.guarded_v_indices) for t in tasks if isinstance(t, JointLimitTask)) + sum(
        len(t.v_indices) for t in tasks if isinstance(t, JointPositionLimits)
    )


def _peer_ticks(sc: Scenario, use_peers: bool) -> tuple[dict[str, PeerTick], dict[str, str]]:
    """The peers that run on ``sc`` and, for every peer, ``"ok"`` or why it does not."""
    built: dict[str, PeerTick] = {}
    status: dict[str, str] = {}
    for peer in PEERS:
        why = peers.available(peer) if use_peers else "disabled (--no-peers)"
        if why is None:
            try:
                tick = peers.build(peer, sc)
                tick.step()
                built[peer] = tick
                why = "ok"
            except Exception as e:  # a peer's failure must not stop our rows
                why = f"failed: {type(e).__name__}: {e}"[:120]
        status[peer] = why
    return built, status


def _time_variants(
    steps: dict[str, Callable[[], object]], counts: Counts
) -> tuple[dict[str, tuple[float, float]], list[tuple[int, int]], float]:
    """Time every variant, interleaved, ``counts.repeats`` times.

    Returns:
        Per variant (median, p90) [us]; the (warm-up, timed) ticks of each run of
        ``"stack"``; the largest RSS growth over a run of ``"stack"`` [MiB].
    """
    samples: dict[str, list[float]] = {k: [] for k in steps}
    runs: list[tuple[int, int]] = []
    growth = 0.0
    for _ in range(counts.repeats):
        for name, step in steps.items():
            got, grown, ran = time_ticks(step, counts)
            samples[name] += got
            if name == "stack":
                runs.append(ran)
                growth = max(growth, grown)
    return {k: stats(v) for k, v in samples.items()}, runs, growth


def _scenario_rows(
    sc: Scenario | TorqueScenario, counts: Counts, use_peers: bool
) -> tuple[list[Row], float]:
    """The rows of one scenario and the largest RSS growth over a timed run of ours [MiB].

    There is one row per peer, and one for a torque row.
    """
    torque = isinstance(sc, TorqueScenario)
    level: Literal["velocity", "torque"] = "torque" if torque else "velocity"
    v0 = sc.v0 if isinstance(sc, TorqueScenario) else None
    ours = OurTick(sc.robot, sc.stack(), sc.q0, v0, level)
    ref = OurTick(sc.robot, sc.stack("reference"), sc.q0, v0, level)
    start, ref_start = ours.start(), ref.start()
    diff = float(np.max(np.abs(ours.output(start) - ref.output(ref_start))))
    steps: dict[str, Callable[[], object]] = {"stack": ours.step, "ref": ref.step}
    built: dict[str, PeerTick] = {}
    status: dict[str, str] = {"none": "no torque-level peer (pink and mink are kinematic)"}
    if torque:
        steps["velocity"] = OurTick(sc.robot, sc.stack(), sc.q0).step
    else:
        assert isinstance(sc, Scenario)
        built, status = _peer_ticks(sc, use_peers)
        steps.update({peer: tick.step for peer, tick in built.items()})
    med, runs, growth = _time_variants(steps, counts)
    fraction = handed_over_fraction(ours, runs)
    ours_m, ours_90 = med["stack"]
    ref_m = med["ref"][0]
    vel_m = med["velocity"][0] if torque else None
    rows = []
    for peer in ("none",) if torque else PEERS:
        tick = built.get(peer)
        pm, p90 = med.get(peer, (math.nan, math.nan))
        rows.append(
            Row(
                sc.name,
                level,
                sc.limits,
                _guarded(sc),
                ours_m,
                ours_90,
                start.backend,
                fraction,
                peer,
                None if tick is None else pm,
                None if tick is None else p90,
                None if tick is None else pm / ours_m,
                status[peer],
                None if tick is None else tick.limited_dofs,
                ref_m,
                ref_m / ours_m,
                ref_start.backend,
                diff,
                vel_m,
                None if vel_m is None else ours_m / vel_m,
                () if tick is None else tick.limits,
            )
        )
    return rows, growth


@contextlib.contextmanager
def _quiet_peers() -> Iterator[None]:
    """Silence log records up to WARNING for the block.

    pink warns on every tick whose configuration is out of limits (rows without limits, where
    nothing keeps the joints inside); its check still runs, only the printing goes.
    """
    logging.disable(logging.WARNING)
    try:
        yield
    finally:
        logging.disable(logging.NOTSET)


def run(
    *,
    quick: bool = False,
    use_peers: bool = True,
    log: Callable[[str], None] | None = None,
    ticks: int | None = None,
) -> tuple[list[Row], dict[str, float]]:
    """Run every row.

    Args:
        quick: few ticks and the small rows only (snakes 7 and 14).
        use_peers: run pink and mink where installed.
        log: called with each scenario's name before it runs.
        ticks: at most this many timed (and warm-up) ticks per run.

    Returns:
        The rows, and memory figures (peak RSS, largest RSS growth over a timed run of
        ours) [MiB].
    """
    counts = QUICK if quick else FULL
    if ticks is not None:
        counts = counts.with_ticks(ticks)
    compiled.warm_up()
    rows: list[Row] = []
    growth = 0.0
    builds: list[Callable[[], Scenario | TorqueScenario]] = [
        *all_scenarios(quick),
        *collision_scenarios(),
        *torque_scenarios(),
    ]
    with threadpool_limits(limits=1, user_api="blas"), _quiet_peers():
        for build in builds:
            base = build()
            variants: list[Scenario | TorqueScenario] = [base]
            if base.collision is None:
                variants.append(base.with_limits())
            if isinstance(base, Scenario) and base.hard_twin:
                variants.append(base.with_hard_limits())
            for sc in variants:
                if log:
                    log(f"{sc.name} ...")
                got, grown = _scenario_rows(sc, counts, use_peers)
                rows += got
                growth = max(growth, grown)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return rows, {"peak_rss_mib": peak, "rss_growth_mib": growth}


def _fmt(x: float | None, digits: int = 1) -> str:
    return "absent" if x is None else f"{x:.{digits}f}"


def _peer_cells(r: Row | None) -> str:
    """A peer's median and speedup in the table ("absent" when it did not run)."""
    if r is None:
        return f"{'absent':>7} {'absent':>6}"
    return f"{_fmt(r.peer_median_us):>7} {_fmt(r.speedup, 2):>6}"


def _table(rows: list[Row], memory: dict[str, float]) -> str:
    """One line per scenario: ours, the reference, both peers, the torque/velocity ratio."""
    head = (
        f"{'row':<36} {'ours':>7} {'p90':>7} {'backend':>8} {'h/o':>5} {'ref':>8} {'x ref':>6} "
        f"{'pink':>7} {'x pink':>6} {'mink':>7} {'x mink':>6} {'tq/vel':>6}"
    )
    lines = [head, "-" * len(head)]
    by_name: dict[str, dict[str, Row]] = {}
    for r in rows:
        by_name.setdefault(r.name, {})[r.peer] = r
    for name, got in by_name.items():
        r = next(iter(got.values()))
        pink, mink = (got.get(p) for p in PEERS)
        tq = "" if r.torque_over_velocity is None else f"{r.torque_over_velocity:6.2f}"
        lines.append(
            f"{name:<36} {r.median_us:7.1f} {r.p90_us:7.1f} {r.backend:>8} "
            f"{r.handed_over_fraction:5.2f} {r.ref_median_us:8.1f} {r.ref_speedup:6.1f} "
            f"{_peer_cells(pink)} {_peer_cells(mink)} {tq:>6}"
        )
    lines.append("")
    lines.append(
        "medians in us per full tick (update, tasks, resolve, integrate); ours = Stack as "
        "shipped (backend auto), h/o = fraction of its ticks handed over to the reference, "
        "ref = the same tasks on backend='reference'; x = other/ours; tq/vel = torque tick / "
        "velocity tick of the same tasks; +limits: JointLimitTask(band=0.1) on top, pink and "
        "mink with ConfigurationLimit; +hard limits: JointPositionLimits + JointVelocityLimits "
        "as one inequality level on top, pink and mink with ConfigurationLimit + VelocityLimit "
        "(same gain and bounds); panda collision: CollisionAvoidance on 3 pairs on top, mink "
        "CollisionAvoidanceLimit, pink SelfCollisionBarrier (other rows: no limits on any side)"
    )
    absent = sorted({f"{r.peer}: {r.peer_status}" for r in rows if r.peer_status != "ok"})
    lines += [f"absent {a}" for a in absent if not a.startswith("none:")]
    worst = max(r.ref_max_diff for r in rows)
    lines.append(f"ours vs reference on the start states: max |diff| {worst:.1e}")
    lines.append(
        f"peak RSS {memory['peak_rss_mib']:.0f} MiB; largest RSS growth over a timed run of ours "
        f"{memory['rss_growth_mib']:.2f} MiB; numba: {HAVE_NUMBA}"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``taskprio bench [--json] [--quick] [--no-peers] [--ticks N]``.

    Returns the exit code. The JSON holds the rows, the memory figures and the machine's CPU
    count and 1-minute load average before and after the run (a shared machine's noise).
    """
    parser = argparse.ArgumentParser(prog="taskprio bench", description=__doc__.split("\n")[0])
    parser.add_argument("--json", action="store_true", help="machine-readable rows on stdout")
    parser.add_argument("--quick", action="store_true", help="few ticks, small rows (CI)")
    parser.add_argument("--no-peers", action="store_true", help="do not run pink or mink")
    parser.add_argument(
        "--ticks", type=int, default=None, metavar="N", help="at most N timed ticks per run"
    )
    args = parser.parse_args(argv)
    if args.ticks is not None and args.ticks < 1:
        parser.error("--ticks must be at least 1")
    log = None if args.json else (lambda s: print(s, file=sys.stderr, flush=True))
    load0 = os.getloadavg()[0]
    rows, memory = run(quick=args.quick, use_peers=not args.no_peers, log=log, ticks=args.ticks)
    load1 = os.getloadavg()[0]
    if args.json:
        machine = {"cpus": os.cpu_count(), "load_average_1min": [load0, load1]}
        doc = {"rows": [r.as_json() for r in rows], "memory": memory, "machine": machine}
        print(json.dumps(doc, indent=1))
    else:
        print(_table(rows, memory))
        print(f"{os.cpu_count()} CPUs; 1-min load average {load0:.1f} before, {load1:.1f} after")
    return 0
