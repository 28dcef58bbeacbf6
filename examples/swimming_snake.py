"""A swimming snake robot holds its head pose while its tail swings.

Shows an articulated underwater robot without a vehicle: an Eelume-like snake of ten links
(added mass, damping and buoyancy per link, thrusters along the body) keeps its head pose
(level 1) while the last two yaw joints of its tail follow a sinusoid (level 2), posture below.
The head has to reject the reaction forces of the tail's motion through the water. Prints the
steady-state head errors and how well the tail tracked.

Run: ``python examples/swimming_snake.py [--duration S] [--links N]``.
"""

from __future__ import annotations

import argparse

from taskprio.underwater.scenarios import snake_head_hold


def main(duration: float = 10.0, links: int = 10) -> None:
    traj, m = snake_head_hold(duration=duration, n_links=links)
    print(f"eelume_snake ({links} links): {len(traj)} ticks")
    print(
        f"head error {1e3 * m['head_position_error_m']:.1f} mm, "
        f"{m['head_orientation_error_rad']:.4f} rad"
    )
    print(f"tail tracking error {m['tail_tracking_error_rad']:.4f} rad")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=10.0, help="simulated time [s]")
    parser.add_argument("--links", type=int, default=10, help="number of links")
    args = parser.parse_args()
    main(args.duration, args.links)
