"""Read a run's ``trajectory.npz`` and ``metrics.json`` and make your own plot.

Shows the files ``taskprio run`` writes and how to use them without taskprio's report: the
metrics are plain JSON (schema in docs/metrics.md), the trajectory loads with
``taskprio.sim.Trajectory.load`` (or ``numpy.load``: one array per field). Without ``--run`` it
first runs the built-in ``planar3-circle`` scenario for ``--duration`` seconds into a temporary
folder. Writes ``my_plot.png`` (task errors and joint speed) next to the run's files.

Run: ``python examples/read_run_outputs.py [--run DIR] [--duration S]``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from taskprio.cli import main as taskprio_cli
from taskprio.sim import Trajectory


def plot(run: Path) -> Path:
    metrics = json.loads((run / "metrics.json").read_text())
    traj = Trajectory.load(run / "trajectory.npz")
    print(
        f"{metrics['scenario']} on {metrics['robot']}: {metrics['ticks']} ticks, "
        f"peak joint speed {metrics['peak_joint_speed']:.3f} rad/s"
    )
    for level in metrics["levels"]:
        print(f"  {level['name']:>12}: RMS error {level['rms_error']:.2e}")

    fig = Figure(figsize=(7, 4))
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    for k, name in enumerate(traj.level_names):
        ax1.semilogy(traj.t, np.maximum(traj.level_error[:, k], 1e-16), label=name)
    ax1.set_ylabel("task error [m | rad]")
    ax1.legend()
    ax2.plot(traj.t, np.linalg.norm(traj.v, axis=1), color="k")
    ax2.set_ylabel("|qdot| [rad/s]")
    ax2.set_xlabel("time [s]")
    out = run / "my_plot.png"
    fig.savefig(out, dpi=100)
    return out


def main(run: str | None, duration: float) -> None:
    if run is not None:
        print(f"wrote {plot(Path(run))}")
        return
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "circle"
        taskprio_cli(["run", "planar3-circle", "--duration", str(duration), "--out", str(folder)])
        print(f"wrote {plot(folder)} (a temporary folder: pass --run DIR to keep your plot)")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", metavar="DIR", help="a folder written by `taskprio run`")
    parser.add_argument("--duration", type=float, default=4.0, help="simulated time [s]")
    args = parser.parse_args()
    main(args.run, args.duration)
