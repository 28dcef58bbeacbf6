r"""Median time per tick of :class:`~taskprio.control.wholebody.WholeBodyController`.

Not a test (timings are never asserted); run it as a script::

    python benchmarks/wholebody.py                  # Talos and G1, push/reach/squat, 0.6 s
    python benchmarks/wholebody.py --duration 2 --robots talos --cases push
    python benchmarks/wholebody.py --static         # standing tick: recursion vs constraint levels

Each case of :mod:`taskprio.scenarios.wholebody_cases` runs as shipped (MuJoCo plant,
single-threaded BLAS), except that the reach case switches the hand on early, so that its
activation ramp (three blended solves per tick) falls inside the short run. Only the
controller's ``__call__`` is timed (``time.perf_counter`` around it), so the plant and the
recording do not count. Prints the median and the 95th percentile [ms] per case.

``--static`` times one standing tick (hand task on) of the same stack three ways, interleaved
in one process (so a loaded machine slows all of them alike): the recursion alone, with the
contact level (:func:`~taskprio.control.wholebody.force_constraints`) and with the contact and
torque levels (:mod:`taskprio.control.wholebody.constrained`, solved by ``resolve_hqp``).
Prints medians and p90 [ms] and the ratios of the medians to the recursion's.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

import taskprio.control.wholebody as wb
from taskprio.scenarios import wholebody_cases as wc

CASES: dict[str, Callable[[str, float], Any]] = {
    "push": lambda robot, duration: wc.push_recovery(robot, duration),
    # The hand ramps on from a sixth of the run (off again at 0.7 of it): blended solves.
    "reach": lambda robot, duration: wc.reach(
        robot, duration, switch_on=duration / 6, ramp=duration / 2
    ),
    "squat": lambda robot, duration: wc.squat(robot, duration),
}


@contextmanager
def timed_ticks() -> Iterator[list[float]]:
    """Record the duration [s] of every controller tick while the block runs."""
    original = wb.WholeBodyController.__call__
    times: list[float] = []

    def timed(self: wb.WholeBodyController, t: float, q: Any, v: Any) -> Any:
        t0 = time.perf_counter()
        out = original(self, t, q, v)
        times.append(time.perf_counter() - t0)
        return out

    wb.WholeBodyController.__call__ = timed  # type: ignore[method-assign]
    try:
        yield times
    finally:
        wb.WholeBodyController.__call__ = original  # type: ignore[method-assign]


def static_ticks(robot: str, repeats: int) -> dict[str, np.ndarray]:
    """Tick times [s] of a standing stack with the hand on: recursion, +contact, +torque."""
    from taskprio.tasks import PositionTask

    rb, spec, _, q0 = wc.humanoid(robot)
    contacts = wb.foot_contacts(robot, friction=0.15)
    rb.update(q0)
    stack, _ = wc.standing_stack(rb, spec, contacts, q0, com_height=float(rb.com[2]))
    target = rb.frame_position(spec.left_hand) + np.array([0.35, 0.0, 0.05])
    stack.add_level([PositionTask("hand", spec.left_hand, target, kp=wc.HAND_KP)], index=2)
    limits = np.zeros(rb.nv)
    limits[6:] = 0.6 * rb.torque_limits[6:]
    variants = {
        "recursion": {},
        "+contact": {"keep_forces_inside": True},
        "+contact+torque": {"keep_forces_inside": True, "limit_torques": True},
    }
    ctls = {
        name: wb.WholeBodyController(
            rb, stack, contacts, torque_limits=limits, relax_levels=len(stack) - 1, **kw
        )
        for name, kw in variants.items()
    }
    v = np.zeros(rb.nv)
    times: dict[str, list[float]] = {name: [] for name in ctls}
    for k in range(repeats + 5):
        for name, ctl in ctls.items():
            t0 = time.perf_counter()
            ctl(0.0, q0, v)
            if k >= 5:  # warm-up: caches, compiled kernels
                times[name].append(time.perf_counter() - t0)
    return {name: np.asarray(t) for name, t in times.items()}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=0.6, help="simulated seconds")
    parser.add_argument("--robots", nargs="+", default=["talos", "g1"])
    parser.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    parser.add_argument("--static", action="store_true", help="standing tick, three variants")
    parser.add_argument("--repeats", type=int, default=100, help="ticks per variant (--static)")
    args = parser.parse_args(argv)
    if args.static:
        print(f"{'robot':6} {'variant':16} {'median ms':>10} {'p90 ms':>8} {'ratio':>6}")
        for robot in args.robots:
            times = static_ticks(robot, args.repeats)
            base = float(np.median(times["recursion"]))
            for name, t in times.items():
                print(
                    f"{robot:6} {name:16} {1e3 * np.median(t):10.3f} "
                    f"{1e3 * np.percentile(t, 90):8.3f} {np.median(t) / base:6.2f}"
                )
        return
    print(f"{'robot':6} {'case':6} {'ticks':>6} {'median ms':>10} {'p95 ms':>8}")
    for robot in args.robots:
        for case in args.cases:
            with timed_ticks() as times:
                CASES[case](robot, args.duration)
            ms = np.asarray(times) * 1e3
            print(
                f"{robot:6} {case:6} {ms.size:6d} {np.median(ms):10.3f} "
                f"{np.percentile(ms, 95):8.3f}"
            )


if __name__ == "__main__":
    main()
