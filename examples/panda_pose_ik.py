"""Panda pose IK with joint limits: four strict priority levels at velocity level.

Shows the first stack of the README on the Franka Panda: set-based joint limits on top, the
hand's 6-D pose 10 cm forward, the elbow held where it is, and a posture, resolved with
Nakamura's recursion and Chiaverini's variable damping, integrated as closed-loop IK at 100 Hz.
Prints the task error per level and the smallest singular value per level, and checks that no
joint left its limits.

Run: ``python examples/panda_pose_ik.py [--steps N]``.
"""

from __future__ import annotations

import argparse

import numpy as np

import taskprio as tp


def main(steps: int = 500) -> None:
    robot = tp.Robot.from_example_robot_data("panda")  # offline, from example-robot-data
    q = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8, 0.02, 0.02])
    robot.update(q)

    target = robot.frame_transform("panda_hand")
    target.translation[0] += 0.10  # 10 cm forward, orientation kept
    stack = tp.Stack(
        [
            tp.JointLimitTask("limits", robot, band=0.1),  # set-based: active near a limit
            tp.FrameTask("hand", "panda_hand", target, kp=5.0),  # 6-D pose [m, rad]
            tp.PositionTask("elbow", "panda_link4", robot.frame_position("panda_link4")),
            tp.PostureTask("posture", q, kp=1.0),
        ],
        method="nakamura",
        inverse=tp.VariableDamping(eps=0.04, lambda_max=0.04),
    )

    dt = 0.01  # [s]
    lower, upper = robot.position_limits
    for _ in range(steps):
        robot.update(q)
        result = stack.velocity(robot)
        q = robot.integrate(q, result.qdot, dt)
        assert np.all(q >= lower - 1e-9) and np.all(q <= upper + 1e-9), "a joint left its limits"

    for name, err, level in zip(stack.level_names, result.error_norms, result.levels):
        print(f"{name:>8}: error {err:.2e} (m | rad), sigma_min {level.sigma_min:.3f}")
    robot.update(q)
    moved = robot.frame_position("panda_hand") - (target.translation - np.array([0.10, 0.0, 0.0]))
    print(f"hand moved by {np.round(moved, 4)} m (target: [0.1, 0, 0])")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=500, help="IK steps of 10 ms")
    main(parser.parse_args().steps)
