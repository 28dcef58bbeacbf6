"""The planar singularity comparison (Nakamura 1987, Chiaverini 1997) in a few lines.

Shows what an algorithmic singularity does: a planar 3-R arm keeps its tip on a path (level 1)
and its tip orientation at pi/2 (level 2); halfway the two tasks conflict and J_2 N_1 loses
rank. Nakamura's recursion with the pseudo-inverse then commands joint speeds that grow as
1/sigma; Chiaverini's singularity-robust form, and variable damping, stay bounded at the price
of the lower level's error. Prints one line per combination.

Run: ``python examples/planar_singularity.py [--duration S]``.
"""

from __future__ import annotations

import argparse

import numpy as np

from taskprio.errors import SimulationDiverged
from taskprio.scenarios.kinematic_cases import planar_singularity

COMBINATIONS = [
    ("nakamura", "pinv"),
    ("nakamura", "variable_damping"),
    ("chiaverini", "pinv"),
    ("chiaverini", "variable_damping"),
]


def main(duration: float = 20.0) -> None:
    print(f"{'method':>10} {'inverse':>16} {'peak |qdot|':>12} {'min sigma_2':>12} {'e_1 max':>9}")
    for method, inverse in COMBINATIONS:
        try:
            traj, _ = planar_singularity(method, inverse, duration=duration)
            note = ""
        except SimulationDiverged as e:  # the pseudo-inverse may blow up: keep what ran
            traj, note = e.trajectory, f"  (diverged at t = {e.time:.2f} s)"
        speed = np.linalg.norm(traj.v, axis=1).max()  # [rad/s]
        sigma = np.nanmin(traj.sigma_min[:, 1])
        e1 = np.nanmax(traj.level_error[:, 0])  # tip position error [m]
        print(f"{method:>10} {inverse:>16} {speed:12.3g} {sigma:12.2e} {e1:9.2e}{note}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=20.0, help="time along the path [s]")
    main(parser.parse_args().duration)
