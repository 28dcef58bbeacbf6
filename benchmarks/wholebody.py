r"""Median time per tick of :class:`~taskprio.control.wholebody.WholeBodyController`.

Not a test (timings are never asserted); run it as a script::

    python benchmarks/wholebody.py                  # Talos and G1, push/reach/squat, 0.6 s
    python benchmarks/wholebody.py --duration 2 --robots talos --cases push

Each case of :mod:`taskprio.scenarios.wholebody_cases` runs as shipped (MuJoCo plant,
single-threaded BLAS), except that the reach case switches the hand on early, so that its
activation ramp (three blended solves per tick) falls inside the short run. Only the
controller's ``__call__`` is timed (``time.perf_counter`` around it), so the plant and the
recording do not count. Prints the median and the 95th percentile [ms] per case.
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


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=0.6, help="simulated seconds")
    parser.add_argument("--robots", nargs="+", default=["talos", "g1"])
    parser.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    args = parser.parse_args(argv)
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
