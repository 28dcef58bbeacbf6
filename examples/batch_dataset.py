"""A dataset of (q, target) -> qdot for random Panda states, resolved in one batched call.

Draws N random configurations q of the Franka Panda and, for each, a hand target within 10 cm
of where the hand is; the stack is "hand position to the target > posture" (strict priority,
Nakamura's recursion, variable damping). The rows of all N samples are written at once by the
stack's batched fill (:class:`taskprio.batch.BatchFill`: one Pinocchio forward kinematics
per configuration, the rows by compiled kernels over the batch); the hand's velocity target
is :math:`K_p (x_d - x)`, so each sample's own target :math:`x_{d,i}` adds
:math:`K_p (x_{d,i} - x_{d,0})` to the common one.
Then all N problems are solved by ``resolve_velocity_batch`` in parallel over the CPU's cores
(``NUMBA_NUM_THREADS``). Prints the time of the fill and of the solve, checks a few samples
against ``Stack.build`` with their own target and the single resolver, and with ``--out``
saves ``q``, ``target`` and ``qdot`` to a ``.npz`` file.

Run: ``python examples/batch_dataset.py [--samples N] [--out dataset.npz]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import taskprio as tp
from taskprio.batch import BatchFill
from taskprio.hierarchy.batch import resolve_velocity_batch


def main(samples: int = 100_000, out: str | None = None) -> None:
    """Generate, time and check the dataset; save it with ``out``."""
    robot = tp.Robot.from_example_robot_data("panda")  # offline, from example-robot-data
    q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8, 0.02, 0.02])
    kp = 5.0
    robot.update(q0)
    x0 = robot.frame_position("panda_hand").copy()
    hand = tp.PositionTask("hand", "panda_hand", x0, kp=kp)  # [m]
    stack = tp.Stack(
        [hand, tp.PostureTask("posture", q0, kp=1.0)],
        method="nakamura",
        inverse=tp.VariableDamping(eps=0.04, lambda_max=0.04),
    )
    rng = np.random.default_rng(0)
    Q = np.array([robot.random_configuration(rng) for _ in range(samples)])
    offsets = rng.uniform(-0.1, 0.1, size=(samples, 3))  # [m]

    t0 = time.perf_counter()  # the kernels load from numba's cache (compile on a first run)
    robot.update(Q[0])
    fill = BatchFill.plan(stack, robot)
    assert fill is not None  # a position and a posture task: the batched fill applies
    sizes = fill.first.sizes
    resolve_velocity_batch(fill.first.J[None], fill.first.b[None], sizes, inverse=stack.policies())
    warm = time.perf_counter() - t0

    start = time.perf_counter()
    J, b = fill.fill(Q)
    targets = np.empty((samples, 3))
    # The hand's position: the target minus the error that the common target x0 gave.
    targets[:] = x0 - b[:, :3] / kp + offsets
    b[:, :3] += kp * (targets - x0)
    filled = time.perf_counter()
    result = resolve_velocity_batch(J, b, sizes, method=stack.method, inverse=stack.policies())
    solved = time.perf_counter()

    t_fill, t_solve = filled - start, solved - filled
    print(f"{samples} samples (q, target) -> qdot, backend {result.backend}")
    print(f"  (kernels ready in {warm:.2f} s before the timing)")
    per = 1e6 / samples
    print(f"  fill  {t_fill:7.3f} s  ({t_fill * per:6.1f} us per sample: Pinocchio + rows)")
    print(f"  solve {t_solve:7.3f} s  ({t_solve * per:6.1f} us per sample, batched)")
    print(f"  total {t_fill + t_solve:7.3f} s")
    print(f"  hand level lost a direction in {int((result.sigma_min[:, 0] == 0.0).sum())} samples")

    for i in range(min(samples, 3)):  # the rows Stack.build writes, the single resolver's answer
        robot.update(Q[i])
        hand.set_target(targets[i])
        p = stack.build(robot)
        assert np.allclose(p.J, J[i], rtol=0.0, atol=1e-14)
        assert np.allclose(p.b, b[i], rtol=0.0, atol=1e-12)
        one = tp.resolve_velocity([p.level(k) for k in range(2)], inverse=stack.policies())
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
