"""A vehicle-manipulator holds its end effector in a 0.3 m/s cross current.

Shows a floating underwater robot with an arm (BlueROV2 with a 4-DoF manipulator): joint
limits > end-effector pose > roll/pitch > heading + arm posture, the current pushing the
vehicle sideways while the arm keeps the tool still. Run once with the hydrodynamics in the
controller's model and once without (``controller_hydrodynamics=False``), it shows what the
model buys (Schmidt-Didlauskies et al. 2018). Prints the steady-state tool errors of both.

Run: ``python examples/vms_current_hold.py [--duration S]``.
"""

from __future__ import annotations

import argparse

from taskprio.underwater.scenarios import vms_inspection


def main(duration: float = 10.0) -> None:
    for hydro in (True, False):
        traj, m = vms_inspection(duration=duration, controller_hydrodynamics=hydro)
        label = "with" if hydro else "without"
        print(
            f"controller {label} hydrodynamics ({len(traj)} ticks): tool error "
            f"{1e3 * m['ee_position_error_m']:.1f} mm, {m['ee_orientation_error_rad']:.4f} rad "
            f"(max {1e3 * m['ee_position_error_max_m']:.1f} mm)"
        )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=10.0, help="simulated time [s]")
    main(parser.parse_args().duration)
