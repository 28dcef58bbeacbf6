"""Atomic file writes and the output folder of one run.

Every file is written under a temporary name in the destination folder and renamed into place
(``os.replace`` is atomic on POSIX), so a reader never sees a truncated file. A run's files are
first written into a staging folder; :meth:`RunOutput.commit` then removes the previous run's
files and moves the new ones in, so a folder never holds a mix of two runs.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import tempfile
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

#: The manifest that lists the files of the last run written into a folder.
MANIFEST_NAME = ".taskprio-manifest.json"

#: Names a run writes at the top of its folder (besides the ``fig_*.png`` figures), removed
#: before a new run's files are moved in even when the manifest is missing.
KNOWN_OUTPUTS = ("metrics.json", "trajectory.npz", "report.html", "animation.gif")


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file renamed into place."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    try:
        # mkstemp creates the file 0600; give it the permissions a plain open() would.
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return p


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    return write_bytes_atomic(path, text.encode("utf-8"))


def write_json_atomic(path: str | Path, obj: Any) -> Path:
    """Write ``obj`` as indented, strict JSON (no NaN) to ``path`` atomically."""
    return write_text_atomic(path, json.dumps(obj, indent=2, allow_nan=False) + "\n")


@contextmanager
def sigint_deferred() -> Iterator[None]:
    """Ignore SIGINT inside the block (only in the main thread), so a commit is not cut."""
    try:
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not the main thread: signals cannot be handled here anyway
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


class RunOutput:
    """The output folder of one run, written through a staging folder.

    Args:
        out_dir: the destination folder (created if missing).

    Attributes:
        out_dir: the destination folder.
        staging: the folder files are written into before :meth:`commit`.
        run_id: a random identifier of this run, recorded in the manifest.
    """

    def __init__(self, out_dir: str | Path) -> None:
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.run_id = uuid.uuid4().hex[:12]
        self.staging = Path(tempfile.mkdtemp(prefix=".taskprio-staging-", dir=self.out_dir))
        self._committed = False

    def path(self, name: str) -> Path:
        """Where to write the file ``name`` (relative) before the commit."""
        p = self.staging / name
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def _previous_files(self) -> set[Path]:
        old: set[Path] = {self.out_dir / n for n in KNOWN_OUTPUTS}
        old.update(self.out_dir.glob("fig_*.png"))
        manifest = self.out_dir / MANIFEST_NAME
        try:
            listed = json.loads(manifest.read_text(encoding="utf-8")).get("files", [])
        except (OSError, ValueError, AttributeError):
            listed = []
        for name in listed:
            p = (self.out_dir / str(name)).resolve()
            # Never follow a manifest entry out of the folder.
            if p.is_relative_to(self.out_dir.resolve()):
                old.add(p)
        return old

    def commit(self) -> list[Path]:
        """Replace the previous run's files by this run's; returns the final paths."""
        if self._committed:
            raise RuntimeError("RunOutput already committed")
        new = sorted(p for p in self.staging.rglob("*") if p.is_file())
        rel = [p.relative_to(self.staging) for p in new]
        with sigint_deferred():
            for old in self._previous_files():
                if old.is_file():
                    old.unlink()
            (self.out_dir / MANIFEST_NAME).unlink(missing_ok=True)
            final = []
            for src, r in zip(new, rel):
                dst = self.out_dir / r
                dst.parent.mkdir(parents=True, exist_ok=True)
                os.replace(src, dst)
                final.append(dst)
            write_json_atomic(
                self.out_dir / MANIFEST_NAME,
                {"run_id": self.run_id, "files": [str(r) for r in rel]},
            )
            shutil.rmtree(self.staging, ignore_errors=True)
        self._committed = True
        return final

    def abort(self) -> None:
        """Drop the staged files; the folder keeps the previous run's files."""
        shutil.rmtree(self.staging, ignore_errors=True)
