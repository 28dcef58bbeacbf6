"""A humanoid standing and reaching on MuJoCo (Khatib et al. 2004, Sentis and Khatib 2005).

Shows whole-body torque control of a floating base on real floor contacts: the Unitree G1
stands on two 6-D flat-foot contacts (MuJoCo simulates them; the controller sees only the
measured state), and under the hierarchy joint limits > centre of mass + pelvis orientation >
left hand > posture its hand reaches a target in front of the toes, out of the support polygon,
while the centre of mass stays over the feet. Prints the case study's numbers: CoM error, how
far inside the support polygon the CoM stayed, foot slip, peak torque against the limits.

Run: ``python examples/humanoid_reach.py [--duration S]`` (the hand switches on at 1 s).
"""

from __future__ import annotations

import argparse

from taskprio.scenarios.wholebody_cases import reach


def main(duration: float = 4.0, robot: str = "g1") -> None:
    traj, m = reach(robot, duration, switch_on=min(1.0, 0.25 * duration))
    print(f"{robot}: {len(traj)} ticks of 2 ms on MuJoCo contacts")
    print(f"CoM error max {1e3 * m['com_error_max']:.1f} mm, rms {1e3 * m['com_error_rms']:.1f} mm")
    print(f"support margin min {1e3 * m['support_margin_min']:.0f} mm (CoM inside the feet)")
    print(f"foot slip max {1e3 * m['foot_slip_max']:.2f} mm")
    print(f"peak torque {m['peak_torque']:.1f} N m ({100 * m['peak_torque_ratio']:.0f} % of limit)")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=4.0, help="simulated time [s]")
    parser.add_argument("--robot", choices=("g1", "talos"), default="g1")
    args = parser.parse_args()
    main(args.duration, args.robot)
