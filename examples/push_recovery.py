"""Push recovery: a humanoid on MuJoCo keeps its balance under a 0.1 s push on the pelvis.

Shows the balance level of a whole-body hierarchy at work: the Unitree G1 stands on both feet,
a horizontal force of 1.5 N per kg of its mass (an impulse of 0.15 m/s times its mass) hits the
pelvis at ``--push-time``, and the centre-of-mass task brings the CoM back over the feet.
Prints how far the CoM was pushed, when it was back within 5 mm, and what the contacts did.

Run: ``python examples/push_recovery.py [--duration S]``.
"""

from __future__ import annotations

import argparse

import numpy as np

from taskprio.scenarios.wholebody_cases import push_recovery


def main(duration: float = 3.0) -> None:
    push_time = min(1.0, 0.3 * duration)
    traj, m = push_recovery("g1", duration, push_time=push_time)
    print(f"g1: push at {push_time:.2f} s for 0.1 s; {len(traj)} ticks of 2 ms")
    print(f"CoM error max {1e3 * m['com_error_max']:.1f} mm, rms {1e3 * m['com_error_rms']:.1f} mm")
    recovered = m.get("recovery_time")
    if recovered is not None and np.isfinite(recovered):
        print(f"CoM back within 5 mm {recovered:.2f} s after the push")
    else:
        print("CoM not back within 5 mm before the end (run longer with --duration)")
    print(
        f"foot slip max {1e3 * m['foot_slip_max']:.2f} mm; CoP outside the sole by at most "
        f"{1e3 * m['cop_violation_max']:.1f} mm"
    )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=3.0, help="simulated time [s]")
    main(parser.parse_args().duration)
