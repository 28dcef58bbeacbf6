"""Every script in examples/ runs, shortened, as a user runs it: ``python examples/NAME.py``."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"

#: Shortening arguments and a line each script must print (what it shows).
RUNS: dict[str, tuple[list[str], str]] = {
    "batch_dataset.py": (["--samples", "200"], "samples (q, target) -> qdot"),
    "panda_pose_ik.py": (["--steps", "30"], "hand: error"),
    "figure_eight_osc.py": (["--duration", "0.3"], "peak torque"),
    "planar_singularity.py": (["--duration", "1.0"], "chiaverini variable_damping"),
    "custom_task.py": (["--steps", "30"], "height: error"),
    "custom_urdf_robot.py": (["--steps", "30"], "arm4: nq = 4, nv = 4"),
    "humanoid_reach.py": (["--duration", "0.3"], "support margin min"),
    "push_recovery.py": (["--duration", "0.3"], "push at"),
    "bluerov2_dive.py": (["--duration", "0.3"], "depth error"),
    "vms_current_hold.py": (["--duration", "0.3"], "controller without hydrodynamics"),
    "swimming_snake.py": (["--duration", "0.3"], "tail tracking error"),
    "read_run_outputs.py": (["--duration", "0.3"], "my_plot.png"),
}


def test_every_example_is_exercised_and_opens_with_its_docstring() -> None:
    scripts = sorted(p.name for p in EXAMPLES.glob("*.py"))
    assert scripts == sorted(RUNS), "an example without a test run, or a run without a script"
    for name in scripts:
        doc = ast.get_docstring(ast.parse((EXAMPLES / name).read_text()))
        assert doc and len(doc.splitlines()) >= 3, f"{name} does not say what it shows"
        assert f"python examples/{name}" in doc, f"{name}: docstring lacks how to run it"


@pytest.mark.parametrize("name", sorted(RUNS))
def test_example_runs(name: str, tmp_path: Path) -> None:
    args, expected = RUNS[name]
    res = subprocess.run(
        [sys.executable, str(EXAMPLES / name), *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
        check=False,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert expected in res.stdout, res.stdout[-2000:]
