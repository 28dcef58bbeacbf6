"""Where the compiled kernels are cached, and a run without any writable cache folder."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from taskprio.jit import NO_CACHE_MESSAGE

#: Compiles one small kernel (the damping law) and prints its value.
_PROBE = (
    "from taskprio.inverses import variable_damping_sq; "
    "print(variable_damping_sq(0.5, eps=1.0, lambda_max=2.0))"
)


def _run(env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", _PROBE],
        env={**os.environ, **env},
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )


def test_no_writable_cache_folder_compiles_in_memory(tmp_path: Path) -> None:
    """NUMBA_CACHE_DIR below a regular file (no folder can be made there): one line on
    stderr says so, the kernel compiles in memory and gives the law's value (1 - 0.25) 4."""
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    out = _run({"NUMBA_CACHE_DIR": str(blocker / "cache")})
    assert out.returncode == 0, out.stderr
    assert float(out.stdout) == 3.0
    assert out.stderr.count(NO_CACHE_MESSAGE) == 1


def test_cache_folder_is_named_by_the_kernel_digest(tmp_path: Path) -> None:
    """With a writable NUMBA_CACHE_DIR the kernels are cached in taskprio-numba/<digest>
    under it (index files written), and a second process reads them without a message."""
    first = _run({"NUMBA_CACHE_DIR": str(tmp_path)})
    assert first.returncode == 0 and first.stderr == "", first.stderr
    folders = list((tmp_path / "taskprio-numba").iterdir())
    assert len(folders) == 1 and len(folders[0].name) == 16
    assert any(p.suffix == ".nbi" for p in folders[0].rglob("*"))
    second = _run({"NUMBA_CACHE_DIR": str(tmp_path)})
    assert second.returncode == 0 and second.stdout == first.stdout and second.stderr == ""
