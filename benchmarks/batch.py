"""Batched solves against single ticks: the Panda with three strict levels, B configurations.

For each batch size B one row per thread count (1 and 2, through ``numba.set_num_threads``):

- ``solve``: ``resolve_velocity_batch`` on the B problems' rows (filled beforehand), against B
  calls of ``resolve_velocity`` on the same rows; level-solves per second = 3 B / time;
- ``stack``: ``stack_velocity_batch`` (the body of ``Stack.velocity_batch``: Pinocchio and the
  task rows per configuration, one batched solve), with its fill / solve split, against B
  single ticks ``robot.update(q); stack.velocity(robot)`` (the compiled tick) in the same run.

Times are the best of ``--repeat`` runs after a warm-up (the batched kernel is compiled on
first use and cached), as wall time and as the process's CPU time (all threads): on a shared
machine the wall time counts the other processes' turns too, the CPU time does not.

Run: ``python benchmarks/batch.py [--sizes 64 1024 4096 16384] [--threads 1 2] [--repeat 3]``.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

import numba
import numpy as np

from taskprio.batch import stack_velocity_batch
from taskprio.bench.scenarios import panda
from taskprio.hierarchy import resolve_velocity
from taskprio.hierarchy.batch import resolve_velocity_batch


def best(fn: Callable[[], object], repeat: int) -> tuple[float, float]:
    """The shortest wall time and the shortest CPU time of the process (all its threads)
    over ``repeat`` calls of fn [s]."""
    wall = cpu = np.inf
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall = min(wall, time.perf_counter() - t)
        cpu = min(cpu, time.process_time() - c)
    return float(wall), float(cpu)


def rows(B: int, threads: list[int], repeat: int, rng: np.random.Generator) -> None:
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
    t_single, c_single = best(singles, repeat)
    t_ticks, c_ticks = best(ticks, repeat)
    for th in threads:
        numba.set_num_threads(th)
        res = resolve_velocity_batch(J, b, sizes, inverse=policies)
        assert res.backend == "compiled" and not res.handed_over.any()
        t_solve, c_solve = best(batch, repeat)
        full = [stack_velocity_batch(stack, robot, Q) for _ in range(repeat)]
        fastest = min(full, key=lambda r: r.fill_seconds + r.solve_seconds)
        t_full = fastest.fill_seconds + fastest.solve_seconds
        print(
            f"batch B={B} panda {levels} levels  threads={th}  "
            f"solve {t_solve * 1e3:.2f} ms = {levels * B / t_solve:.3g} level-solves/s "
            f"(CPU {c_solve * 1e3:.2f} ms = {levels * B / c_solve:.3g} per CPU s), "
            f"x{t_single / t_solve:.1f} over B resolve_velocity ({t_single * 1e3:.1f} ms, "
            f"CPU {c_single * 1e3:.1f}) | stack {t_full * 1e3:.1f} ms "
            f"(fill {fastest.fill_seconds * 1e3:.1f}, solve {fastest.solve_seconds * 1e3:.1f}), "
            f"x{t_ticks / t_full:.2f} over B Stack.velocity ticks ({t_ticks * 1e3:.1f} ms, "
            f"CPU {c_ticks * 1e3:.1f})"
        )
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)


def main(sizes: list[int], threads: list[int], repeat: int) -> None:
    """Print the rows of every batch size."""
    print(
        f"numba {numba.__version__}, {numba.config.NUMBA_NUM_THREADS} threads available, "
        f"load average {os.getloadavg()[0]:.1f}"
    )
    rng = np.random.default_rng(0)
    for B in sizes:
        rows(B, threads, repeat, rng)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 1024, 4096, 16384])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--repeat", type=int, default=3, help="runs per timing (best kept)")
    args = parser.parse_args()
    main(args.sizes, args.threads, args.repeat)
