r"""Our control ticks, restartable from their start state, and the timing loop.

A tick is: update the robot for the current state, resolve the stack, integrate
:math:`q \leftarrow q \oplus \dot q\,\Delta t` (velocity level) or take a semi-implicit Euler
step with the returned acceleration (torque level). The same :class:`OurTick` serves the
timing (:func:`time_ticks`) and the pass that reads each tick's result (``reset`` then
``step`` again: the ticks are deterministic, so the pass sees the timed states).
"""

from __future__ import annotations

import resource
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from taskprio.bench.scenarios import DT
from taskprio.robot import Robot
from taskprio.stack import Stack, StackTorqueResult, StackVelocityResult

Array = NDArray[np.float64]
Result = StackVelocityResult | StackTorqueResult


class OurTick:
    """One stack on one robot, ticked from a start state.

    Args:
        robot: the robot (shared with other ticks: every tick updates it first).
        stack: the stack to resolve.
        q0: start configuration.
        v0: start velocity (torque level).
        level: ``"velocity"`` (``Stack.velocity``) or ``"torque"`` (``Stack.torque``).
    """

    def __init__(
        self,
        robot: Robot,
        stack: Stack,
        q0: Array,
        v0: Array | None = None,
        level: Literal["velocity", "torque"] = "velocity",
    ) -> None:
        self.robot = robot
        self.stack = stack
        self.level = level
        self._q0 = q0.copy()
        self._v0 = np.zeros(robot.nv) if v0 is None else v0.copy()
        self._state = {"q": self._q0.copy(), "v": self._v0.copy()}
        self.step: Callable[[], Result] = (
            self._torque_step() if level == "torque" else self._velocity_step()
        )

    def _velocity_step(self) -> Callable[[], Result]:
        robot, stack, state, model = self.robot, self.stack, self._state, self.robot.model

        def step() -> Result:
            robot.update(state["q"])
            res = stack.velocity(robot, dt=DT)
            state["q"] = pin.integrate(model, state["q"], res.qdot * DT)
            return res

        return step

    def _torque_step(self) -> Callable[[], Result]:
        robot, stack, state, model = self.robot, self.stack, self._state, self.robot.model

        def step() -> Result:
            robot.update(state["q"], state["v"])
            res = stack.torque(robot)
            v = state["v"] + res.qddot * DT
            state["v"] = v
            state["q"] = pin.integrate(model, state["q"], v * DT)
            return res

        return step

    def reset(self) -> None:
        """Back to the start state."""
        self._state["q"] = self._q0.copy()
        self._state["v"] = self._v0.copy()

    def start(self) -> Result:
        """The stack's result on the start state (the tick's state is not changed)."""
        if self.level == "torque":
            self.robot.update(self._q0, self._v0)
            return self.stack.torque(self.robot)
        self.robot.update(self._q0)
        return self.stack.velocity(self.robot, dt=DT)

    @staticmethod
    def output(res: Result) -> Array:
        """The command a result gives the plant: tau (torque level) or qdot."""
        return res.tau if isinstance(res, StackTorqueResult) else res.qdot


@dataclass(frozen=True)
class Counts:
    """How many ticks a row times.

    Attributes:
        warm: untimed ticks before each timed run (fewer when they take more than
            :data:`WARM_SHARE` of ``budget_s``; at least one).
        ticks: timed ticks per run (fewer for a variant slower than ``budget_s`` allows).
        repeats: timed runs per variant (the variants interleaved).
        min_ticks: never fewer timed ticks per run than this (nor than ``ticks``).
        budget_s: wall-clock budget of one timed run [s].
    """

    warm: int
    ticks: int
    repeats: int
    min_ticks: int
    budget_s: float

    def with_ticks(self, ticks: int) -> Counts:
        """The same counts with at most ``ticks`` timed and warm-up ticks per run."""
        return Counts(
            min(self.warm, ticks), ticks, self.repeats, min(self.min_ticks, ticks), self.budget_s
        )


#: The full run: up to 5000 ticks, 3 runs, 1.5 s per run (a peer on the 112-joint snake at
#: ~7 ms per tick runs 200).
FULL = Counts(warm=300, ticks=5000, repeats=3, min_ticks=200, budget_s=1.5)
#: ``--quick``: a few seconds in all.
QUICK = Counts(warm=10, ticks=100, repeats=2, min_ticks=20, budget_s=0.2)


#: Share of a run's budget the warm-up may take (a slow variant warms up on fewer ticks).
WARM_SHARE = 0.25


def time_ticks(
    step: Callable[[], object], counts: Counts
) -> tuple[list[float], float, tuple[int, int]]:
    """One timed run of ``step``.

    Returns:
        The durations [us] of the timed ticks, the RSS growth [MiB] over them (their
        sample buffer is allocated before: only the ticks count), and (warm-up ticks, timed
        ticks) as run.
    """
    clock = time.perf_counter_ns
    t0 = clock()
    stop = t0 + int(WARM_SHARE * counts.budget_s * 1e9)
    warm = 0
    while warm < counts.warm and (warm == 0 or clock() < stop):
        step()
        warm += 1
    per_tick = (clock() - t0) * 1e-9 / max(warm, 1)
    budget = int(counts.budget_s / max(per_tick, 1e-9))
    count = max(min(counts.ticks, budget), min(counts.ticks, counts.min_ticks))
    out = np.zeros(count, dtype=np.int64)
    rss0 = rss_kib()
    for i in range(count):
        t0 = clock()
        step()
        out[i] = clock() - t0
    grown = (rss_kib() - rss0) / 1024.0
    return (out * 1e-3).tolist(), grown, (warm, count)


def handed_over_fraction(tick: OurTick, runs: list[tuple[int, int]]) -> float:
    """Fraction of the timed ticks whose result was handed over to the reference.

    Found by a second pass over the same ticks (from the start state, the same warm-up and
    timed runs).
    """
    tick.reset()
    step = tick.step
    handed = total = 0
    for warm, count in runs:
        for _ in range(warm):
            step()
        for _ in range(count):
            handed += step().handed_over
        total += count
    return handed / total if total else 0.0


def stats(samples: list[float]) -> tuple[float, float]:
    """Median and 90th percentile of ``samples``."""
    a = np.asarray(samples)
    return float(np.median(a)), float(np.percentile(a, 90))


def rss_kib() -> int:
    """Resident set size of this process [KiB]."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * (resource.getpagesize() // 1024)
