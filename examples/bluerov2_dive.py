"""BlueROV2 Heavy dive (Schmidt-Didlauskies et al. 2018): an underwater vehicle under priorities.

Shows the underwater model inside the controller and in the plant: the BlueROV2 Heavy (Fossen
model: added mass, linear and quadratic damping, restoring forces, eight saturating thrusters
through a thrust allocation) dives from 0.5 m to 5 m and turns to heading 90 deg under the
hierarchy roll/pitch > depth > heading > horizontal position. ``--current`` adds a constant
current (NED, m/s) that the controller knows. Prints the errors over the last quarter of the
run and the depth settling time.

Run: ``python examples/bluerov2_dive.py [--duration S] [--current N E D]``.
"""

from __future__ import annotations

import argparse

from taskprio.underwater.scenarios import vehicle_dive


def main(duration: float = 20.0, current: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
    traj, m = vehicle_dive(duration=duration, current=current)
    print(f"bluerov2_heavy: {len(traj)} ticks, current {current} m/s")
    print(f"depth error {m['depth_error_m']:.3f} m, heading error {m['heading_error_rad']:.3f} rad")
    print(f"horizontal drift {m['xy_error_m']:.3f} m, roll/pitch {m['roll_pitch_max_rad']:.3f} rad")
    print(f"depth settling time {m['depth_settling_time_s']:.1f} s")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=20.0, help="simulated time [s]")
    parser.add_argument("--current", type=float, nargs=3, default=(0.0, 0.0, 0.0))
    args = parser.parse_args()
    main(args.duration, tuple(args.current))
