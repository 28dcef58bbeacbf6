"""Figure-eight tracking with operational-space control (Khatib 1987) on the Franka Panda.

Shows a torque-level controller built by hand: the hand TCP follows a Gerono lemniscate (half
width 0.15 m, period 4 s, in the y-z plane) with its orientation held, a posture acts in the
dynamically consistent null space, gravity and Coriolis forces are compensated through the
model, and a rigid-body plant (Pinocchio's ABA, RK4) integrates the torques at 1 kHz. Prints the
tracking error after the first second and the peak torque against the URDF's limits.

Run: ``python examples/figure_eight_osc.py [--duration S]``.
"""

from __future__ import annotations

import argparse

import numpy as np

import taskprio as tp
from taskprio.control.osc import OperationalSpaceController, constant_orientation_reference
from taskprio.sim import RigidBodyPlant
from taskprio.trajectories import FigureEight


def main(duration: float = 4.0) -> None:
    panda = tp.Robot.from_example_robot_data("panda")
    q0 = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785, 0.02, 0.02])
    panda.update(q0)
    frame = "panda_hand_tcp"
    path = FigureEight(panda.frame_position(frame), size=0.15, period=4.0, normal=(1, 0, 0))
    controller = OperationalSpaceController(
        panda,
        frame,
        constant_orientation_reference(path, panda.frame_rotation(frame)),
        posture=q0,
        kp=400.0,  # [1/s^2]; kd defaults to critical damping 2 sqrt(kp)
        posture_kp=25.0,
    )
    traj = tp.simulate(
        panda, controller, q0, dt=1e-3, duration=duration, plant=RigidBodyPlant(panda)
    )

    err = np.linalg.norm(traj.extras["frame_position"] - traj.extras["frame_target"], axis=1)
    late = traj.t >= min(1.0, traj.t[-1])
    ratio = np.max(np.abs(traj.tau) / panda.torque_limits)
    print(f"{len(traj)} ticks of 1 ms; tool error after 1 s: max {1e3 * err[late].max():.2f} mm")
    print(f"peak torque {np.max(np.abs(traj.tau)):.1f} N m ({100 * ratio:.0f} % of a limit)")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=4.0, help="simulated time [s]")
    main(parser.parse_args().duration)
