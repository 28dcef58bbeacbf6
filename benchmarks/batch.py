"""Batched solves against single ticks: the Panda with three strict levels, B configurations.

For each batch size B one row per thread count (1 and 2, through ``numba.set_num_threads``):

- ``solve``: ``resolve_velocity_batch`` on the B problems' rows (filled beforehand), against B
  calls of ``resolve_velocity`` on the same rows; level-solves per second = 3 B / time;
- ``stack``: ``Stack.velocity_batch`` (the batched fill: Pinocchio per configuration, the rows
  over the whole batch in NumPy; then one batched solve), with its fill / solve split,
  against B single ticks ``robot.update(q); stack.velocity(robot)`` (the compiled tick) in
  the same run.

With ``--jax`` a row ``jax`` times ``backend="jax"`` (after its compilation) on the same rows.

Times are medians (and the 90th percentile) of ``--repeat`` runs after a warm-up (the batched
kernels are compiled on first use and cached), as wall time and as the process's CPU time
(all threads): on a shared machine the wall time counts the other processes' turns too, the
CPU time does not. Speed-ups are ratios of medians measured in the same process.

Run: ``python benchmarks/batch.py [--sizes 64 1024 4096 16384] [--threads 1 2] [--repeat 5]
[--jax]``.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

import numba
import numpy as np

from taskprio.bench.scenarios import panda
from taskprio.hierarchy import resolve_velocity
from taskprio.hierarchy.batch import resolve_velocity_batch


def timed(fn: Callable[[], object], repeat: int) -> tuple[float, float, float]:
    """Median wall time, 90th-percentile wall time and median CPU time of fn [s]."""
    wall, cpu = [], []
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return float(np.median(wall)), float(np.percentile(wall, 90)), float(np.median(cpu))


def rows(B: int, threads: list[int], repeat: int, jax: bool, rng: np.random.Generator) -> None:
    """Print the rows of batch size B, one per thread count."""
    scenario = panda(True)
    robot, stack = scenario.robot, scenario.stack()
    levels = len(stack)
    policies = stack.policies()
    Q = np.array([robot.random_configuration(rng) for _ in range(B)])
    problems = []
    for q in Q:
        robot.update(q)
        problems.append(stack.build(robot))
    J = np.stack([p.J for p in problems])
    b = np.stack([p.b for p in problems])
    sizes = problems[0].sizes
    pairs = [[p.level(k) for k in range(levels)] for p in problems]

    def singles() -> None:
        for lv in pairs:
            resolve_velocity(lv, inverse=policies)

    def ticks() -> None:
        for q in Q:
            robot.update(q)
            stack.velocity(robot)

    def batch() -> None:
        resolve_velocity_batch(J, b, sizes, inverse=policies)

    ticks()  # warm-up: the compiled tick of this stack
    single = timed(singles, repeat)
    tick = timed(ticks, repeat)
    name = f"batch B={B} panda {levels} levels"
    for th in threads:
        numba.set_num_threads(th)
        res = resolve_velocity_batch(J, b, sizes, inverse=policies)
        assert res.backend == "compiled" and not res.handed_over.any()
        solve = timed(batch, repeat)
        full = [stack.velocity_batch(robot, Q) for _ in range(repeat + 1)][1:]
        assert full[0].fill == "batched"
        tot = [r.fill_seconds + r.solve_seconds for r in full]
        fill = float(np.median([r.fill_seconds for r in full]))
        t_full = float(np.median(tot))
        print(
            f"{name}  threads={th}  solve {solve[0] * 1e3:.2f} ms (p90 {solve[1] * 1e3:.2f}) = "
            f"{levels * B / solve[0]:.3g} level-solves/s (per CPU s {levels * B / solve[2]:.3g}), "
            f"x{single[0] / solve[0]:.1f} over B resolve_velocity ({single[0] * 1e3:.1f} ms) | "
            f"stack {t_full * 1e3:.1f} ms (p90 {np.percentile(tot, 90) * 1e3:.1f}; fill "
            f"{fill * 1e3:.1f}), x{tick[0] / t_full:.2f} over B Stack.velocity ticks "
            f"({tick[0] * 1e3:.1f} ms, p90 {tick[1] * 1e3:.1f})"
        )
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    if jax:

        def on_jax() -> None:
            resolve_velocity_batch(J, b, sizes, inverse=policies, backend="jax")

        on_jax()  # compile for this shape
        t = timed(on_jax, repeat)
        print(
            f"{name}  jax  {t[0] * 1e3:.2f} ms (p90 {t[1] * 1e3:.2f}) = "
            f"{levels * B / t[0]:.3g} level-solves/s, x{single[0] / t[0]:.1f} over B "
            "resolve_velocity"
        )


def main(sizes: list[int], threads: list[int], repeat: int, jax: bool) -> None:
    """Print the rows of every batch size."""
    print(
        f"numba {numba.__version__}, {numba.config.NUMBA_NUM_THREADS} threads available, "
        f"load average {os.getloadavg()[0]:.1f}"
    )
    rng = np.random.default_rng(0)
    for B in sizes:
        rows(B, threads, repeat, jax, rng)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 1024, 4096, 16384])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--repeat", type=int, default=5, help="runs per timing (median kept)")
    parser.add_argument("--jax", action="store_true", help="also time backend='jax'")
    args = parser.parse_args()
    main(args.sizes, args.threads, args.repeat, args.jax)
