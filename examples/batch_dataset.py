"""A dataset of (q, target) -> qdot for random Panda states, resolved in one batched call.

Draws N random configurations q of the Franka Panda and, for each, a hand target within 10 cm
of where the hand is; the stack is "hand position to the target > posture" (strict priority,
Nakamura's recursion, variable damping). The rows of every sample are filled with the stack's
own tasks (one Pinocchio pass and ``Stack.build`` per sample), then all N problems are solved
by ``resolve_velocity_batch``: the compiled engine once per problem, in parallel over the
CPU's cores (``NUMBA_NUM_THREADS``). Prints the time of the fill and of the solve, checks a
few samples against the single resolver, and with ``--out`` saves ``q``, ``target`` and
``qdot`` to a ``.npz`` file.

Run: ``python examples/batch_dataset.py [--samples N] [--out dataset.npz]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import taskprio as tp
from taskprio.hierarchy.batch import resolve_velocity_batch


def main(samples: int = 100_000, out: str | None = None) -> None:
    robot = tp.Robot.from_example_robot_data("panda")  # offline, from example-robot-data
    q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8, 0.02, 0.02])
    hand = tp.PositionTask("hand", "panda_hand", np.zeros(3), kp=5.0)  # [m]
    stack = tp.Stack(
        [hand, tp.PostureTask("posture", q0, kp=1.0)],
        method="nakamura",
        inverse=tp.VariableDamping(eps=0.04, lambda_max=0.04),
    )
    rng = np.random.default_rng(0)
    Q = np.array([robot.random_configuration(rng) for _ in range(samples)])
    offsets = rng.uniform(-0.1, 0.1, size=(samples, 3))  # [m]

    robot.update(Q[0])
    first = stack.build(robot)
    t0 = time.perf_counter()  # the kernel loads from numba's cache (compiles on a first run)
    resolve_velocity_batch(first.J[None], first.b[None], first.sizes, inverse=stack.policies())
    warm = time.perf_counter() - t0

    start = time.perf_counter()
    targets = np.empty((samples, 3))
    J = np.empty((samples, *first.J.shape))
    b = np.empty((samples, first.b.shape[0]))
    for i, q in enumerate(Q):
        robot.update(q)
        targets[i] = robot.frame_position("panda_hand") + offsets[i]
        hand.set_target(targets[i])
        problem = stack.build(robot)
        J[i], b[i] = problem.J, problem.b
    filled = time.perf_counter()
    result = resolve_velocity_batch(
        J, b, first.sizes, method=stack.method, inverse=stack.policies()
    )
    solved = time.perf_counter()

    fill, solve = filled - start, solved - filled
    print(f"{samples} samples (q, target) -> qdot, backend {result.backend}")
    print(f"  (kernel ready in {warm:.2f} s before the timing)")
    print(f"  fill  {fill:7.3f} s  ({fill / samples * 1e6:6.1f} us per sample: Pinocchio + rows)")
    print(f"  solve {solve:7.3f} s  ({solve / samples * 1e6:6.1f} us per sample, batched)")
    print(f"  total {fill + solve:7.3f} s")
    print(f"  hand level lost a direction in {int((result.sigma_min[:, 0] == 0.0).sum())} samples")

    for i in range(min(samples, 3)):  # the batch gives what the single resolver gives
        levels = [(J[i, :3], b[i, :3]), (J[i, 3:], b[i, 3:])]
        one = tp.resolve_velocity(levels, inverse=stack.policies())
        assert np.allclose(one.qdot, result.qdot[i], rtol=1e-12, atol=1e-12)
    if out is not None:
        np.savez(out, q=Q, target=targets, qdot=result.qdot)
        print(f"saved q {Q.shape}, target {targets.shape}, qdot {result.qdot.shape} to {out}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=100_000, help="random Panda states")
    parser.add_argument("--out", default=None, help="save q, target, qdot to this .npz file")
    args = parser.parse_args()
    main(args.samples, args.out)
