"""A task of your own: subclass ``tp.Task`` with its own error and Jacobian.

Shows the one method a task needs, ``compute(robot) -> (error, jacobian, drift)``, on a 1-row
task: keep the height of a frame at a value (a table the tool must stay on). The task sits
under the tool's position in the x-y plane and above a posture, on the built-in 7-DoF
anthropomorphic arm; the base class adds the gains, feed-forward and weights, and the stack
treats it like any built-in task. Prints the three levels' errors, and checks the Jacobian
against a finite difference.

Run: ``python examples/custom_task.py [--steps N]``.
"""

from __future__ import annotations

import argparse

import numpy as np
from numpy.typing import ArrayLike, NDArray

import taskprio as tp

Array = NDArray[np.float64]


class HeightTask(tp.Task):
    """Height z of a frame in the world [m]: e = z_d - z, J = the z row of its Jacobian."""

    def __init__(self, name: str, frame: str, height: float, **gains: float) -> None:
        super().__init__(name, **gains)
        self.frame = frame
        self.height = float(height)

    def _set_value(self, target: ArrayLike) -> None:  # called by set_target
        self.height = float(np.asarray(target).reshape(-1)[0])

    def compute(self, robot: tp.Robot) -> tuple[Array, Array, Array]:
        z = robot.frame_position(self.frame)[2]
        jacobian = robot.frame_jacobian(self.frame)[2:3]  # world-aligned linear z row (1, nv)
        drift = robot.frame_drift(self.frame)[2:3]  # Jdot v, used at acceleration level
        return np.array([self.height - z]), jacobian, drift


def main(steps: int = 300) -> None:
    robot = tp.models.load("anthropomorphic7")
    q = robot.neutral() + 0.3
    robot.update(q)
    tool = "ee"
    start = robot.frame_position(tool)
    height = HeightTask("height", tool, start[2] - 0.05, kp=5.0)

    # The Jacobian of the new task against a finite difference along a random direction.
    dq = np.random.default_rng(0).normal(size=robot.nv) * 1e-6
    e0, J, _ = height.compute(robot)
    robot.update(robot.integrate(q, dq))
    e1, _, _ = height.compute(robot)
    assert abs((e0 - e1)[0] - (J @ dq)[0]) < 1e-9, "Jacobian does not match the error"

    xy = tp.PositionTask("tool_xy", tool, start + np.array([0.05, 0.05, 0.0]), mask=[1, 1, 0])
    stack = tp.Stack(
        [height, xy, tp.PostureTask("posture", q, kp=0.5)], inverse=tp.Damped(damping=1e-3)
    )
    for _ in range(steps):
        robot.update(q)
        result = stack.velocity(robot)
        q = robot.integrate(q, result.qdot, 0.01)
    for name, err in zip(stack.level_names, result.error_norms):
        print(f"{name:>8}: error {err:.2e}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300, help="IK steps of 10 ms")
    main(parser.parse_args().steps)
