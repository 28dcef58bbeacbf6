"""A robot of your own from a URDF file: load it, check it, and drive its tool.

Shows ``tp.Robot.from_urdf`` on a small 4-DoF arm written out as a URDF file (a yaw joint and
three pitch joints, with limits), the model's sizes, limits and frames, and a two-level stack
(tool position, then posture) solved as closed-loop IK. Replace ``URDF`` by the path of your own
file; meshes are looked up in ``package_dirs``.

Run: ``python examples/custom_urdf_robot.py [--steps N]``.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

import taskprio as tp


def _link(name: str, length: float) -> str:
    return f"""
  <link name="{name}">
    <inertial><origin xyz="0 0 {length / 2}"/><mass value="1.0"/>
      <inertia ixx="0.01" iyy="0.01" izz="0.001" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0 0 {length / 2}"/>
      <geometry><cylinder length="{length}" radius="0.03"/></geometry></visual>
  </link>"""


def _joint(name: str, parent: str, child: str, z: float, axis: str) -> str:
    return f"""
  <joint name="{name}" type="revolute">
    <parent link="{parent}"/><child link="{child}"/>
    <origin xyz="0 0 {z}"/><axis xyz="{axis}"/>
    <limit lower="-2.5" upper="2.5" effort="50" velocity="3"/>
  </joint>"""


URDF = (
    '<?xml version="1.0"?>\n<robot name="arm4">'
    + _link("base", 0.1)
    + _link("link1", 0.3)
    + _link("link2", 0.3)
    + _link("link3", 0.25)
    + _link("link4", 0.1)
    + _joint("yaw", "base", "link1", 0.1, "0 0 1")
    + _joint("shoulder", "link1", "link2", 0.3, "0 1 0")
    + _joint("elbow", "link2", "link3", 0.3, "0 1 0")
    + _joint("wrist", "link3", "link4", 0.25, "0 1 0")
    + '\n  <link name="tool"/>\n'
    + '  <joint name="tool_fixed" type="fixed"><parent link="link4"/><child link="tool"/>'
    + '<origin xyz="0 0 0.1"/></joint>\n</robot>\n'
)


def main(steps: int = 200) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "arm4.urdf"
        path.write_text(URDF)
        robot = tp.Robot.from_urdf(path)  # fixed base; floating_base=True for a free flyer
    lower, upper = robot.position_limits
    print(f"{robot.name}: nq = {robot.nq}, nv = {robot.nv}, joints {robot.joint_names}")
    print(f"limits [rad]: {lower} .. {upper}; tool frame present: {'tool' in robot.frame_names}")

    q = np.array([0.0, 0.4, 0.8, 0.4])
    robot.update(q)
    goal = robot.frame_position("tool") + np.array([0.1, 0.1, -0.1])
    stack = tp.Stack(
        [tp.PositionTask("tool", "tool", goal, kp=5.0), tp.PostureTask("posture", q, kp=0.5)]
    )
    for _ in range(steps):
        robot.update(q)
        q = robot.integrate(q, stack.velocity(robot).qdot, 0.01)
    robot.update(q)
    print(f"tool error {np.linalg.norm(goal - robot.frame_position('tool')):.2e} m")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200, help="IK steps of 10 ms")
    main(parser.parse_args().steps)
