"""Atomic file writes and the output folder of one run.

Every file is written under a temporary name in the destination folder and renamed into place
(``os.replace`` is atomic on POSIX), so a reader never sees a truncated file.

A run's output folder belongs to taskprio: :class:`RunOutput` refuses a folder that holds
anything taskprio did not write (a folder is taskprio's when it holds the marker
:data:`MANIFEST_NAME`, which lists its files, and nothing else), and replaces an earlier run
only when asked (``force=True``, ``--force``). The whole run is written into a staging folder
beside the target and swapped in with one rename (an atomic exchange where the system has one),
under a lock held from before the simulation until the commit, so a second run into the same
folder is refused, and a process killed at any moment leaves either the previous run or the
new one, never a mix and never neither.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import fcntl
import glob
import json
import os
import re
import shutil
import signal
import tempfile
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import FrameType
from typing import Any

from taskprio.errors import TaskprioError

#: The marker of a folder taskprio wrote: lists the files of the run in it and its id.
MANIFEST_NAME = ".taskprio-manifest.json"

#: Space [bytes] a run's output takes besides its per-tick data: figures, the report's viewer.
BASE_OUTPUT_BYTES = 16 * 2**20

#: Longest folder name :func:`safe_component` returns [characters].
MAX_COMPONENT_CHARS = 100

#: Messages of the errors :class:`RunOutput` raises (``str.format`` fields in braces).
NOT_A_FOLDER = "output folder {path} exists and is not a folder"
SYMLINK = "output folder {path} is a symbolic link; give the folder it points to"
FOREIGN_FILES = (
    "output folder {path} holds files taskprio did not write ({names}); nothing was changed, "
    "choose another output folder"
)
EARLIER_RUN = (
    "output folder {path} holds an earlier taskprio run; pass --force (force=True) to replace "
    "it, or choose another output folder"
)
NOT_WRITABLE = "cannot write the output folder {path}: {reason}"
NO_SPACE = (
    "not enough disk space for the output in {path}: about {need:.0f} MB needed, {free:.0f} MB free"
)
LOCKED = "another taskprio run is writing into {path}; wait for it to finish or choose another one"

_STAGING = ".taskprio-staging-"
_KEPT = ".taskprio-kept-"
_RENAME_EXCHANGE = 2  # linux/fs.h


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


def safe_component(name: str) -> str:
    r"""``name`` reduced to one safe path component: a folder name that stays where it is put.

    Every run of characters other than ASCII letters, digits, ``.``, ``_`` and ``-`` becomes
    one ``-`` (so ``/``, ``\`` and ``..`` cannot climb out), leading dots and dashes are
    dropped (no hidden folder, no option-like name), and the result is cut to
    :data:`MAX_COMPONENT_CHARS`; ``"run"`` if nothing is left.
    """
    cleaned = re.sub(r"[^A-Za-z0-9_.-]+", "-", name).lstrip(".-")[:MAX_COMPONENT_CHARS]
    cleaned = cleaned.rstrip(".-")
    return cleaned or "run"


@contextmanager
def signals_deferred() -> Iterator[None]:
    """Hold SIGINT and SIGTERM inside the block (main thread only), so a commit is not cut.

    A signal received inside the block is delivered again, to the handler that was in place,
    when the block ends.
    """
    received: list[int] = []

    def hold(signum: int, frame: FrameType | None) -> None:
        received.append(signum)

    try:
        previous = {s: signal.signal(s, hold) for s in (signal.SIGINT, signal.SIGTERM)}
    except ValueError:  # not the main thread: signals cannot be handled here anyway
        yield
        return
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        for signum in dict.fromkeys(received):
            signal.raise_signal(signum)


def _exchange(a: Path, b: Path) -> bool:
    """Swap the paths ``a`` and ``b`` in one atomic step; False where the system cannot."""
    libc_name = ctypes.util.find_library("c")
    if libc_name is None:
        return False
    libc = ctypes.CDLL(libc_name, use_errno=True)
    renameat2 = getattr(libc, "renameat2", None)
    if renameat2 is None:
        return False
    at_fdcwd = -100
    rc = renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), _RENAME_EXCHANGE)
    if rc == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(a))


def _listed_files(folder: Path) -> set[str] | None:
    """The files the marker of ``folder`` lists (relative, POSIX), None without a marker."""
    try:
        listed = json.loads((folder / MANIFEST_NAME).read_text(encoding="utf-8"))["files"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if not isinstance(listed, list):
        return None
    return {str(n) for n in listed}


def _foreign_entries(folder: Path) -> list[str]:
    """Entries of ``folder`` that no earlier taskprio run in it wrote (relative names)."""
    listed = _listed_files(folder)
    entries = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*"))
    if listed is None:
        return entries
    parents = {Path(n).parent.as_posix() for n in listed} - {"."}
    own = listed | {MANIFEST_NAME}
    return [
        e
        for e in entries
        if not (
            (e in own and (folder / e).is_file() and not (folder / e).is_symlink())
            or (e in parents and (folder / e).is_dir() and not (folder / e).is_symlink())
        )
    ]


def _remove_run(folder: Path) -> list[str]:
    """Delete a taskprio run folder: its listed files and empty folders; returns what stays."""
    for name in sorted((_listed_files(folder) or set()) | {MANIFEST_NAME}):
        p = folder / name
        if p.is_file() and not p.is_symlink():
            p.unlink()
    for d in sorted((p for p in folder.rglob("*") if p.is_dir()), reverse=True):
        if not any(d.iterdir()):
            d.rmdir()
    left = sorted(p.relative_to(folder).as_posix() for p in folder.iterdir())
    if not left:
        folder.rmdir()
    return left


class RunOutput:
    """The output folder of one run, written through a staging folder beside it.

    Opening checks the target (not a file or a link, no foreign files, an earlier run only with
    ``force``, writable, with space for ``estimated_bytes``), takes the folder's lock and creates
    the staging folder; :meth:`commit` swaps the staged run in, :meth:`abort` drops it. Use it
    as a context manager (the lock is released and the staging removed on leaving).

    Args:
        out_dir: the destination folder (its parents are created if missing).
        force: replace an earlier taskprio run in ``out_dir``.
        estimated_bytes: expected size of the run's files [bytes], checked against the free
            space (the figures and report, :data:`BASE_OUTPUT_BYTES`, are always counted).

    Attributes:
        out_dir: the destination folder.
        staging: the folder files are written into before :meth:`commit`.
        run_id: a random identifier of this run, recorded in the marker.
        committed: whether :meth:`commit` has swapped the run in.

    Raises:
        TaskprioError: a message of this module (:data:`FOREIGN_FILES`, :data:`EARLIER_RUN`,
            ...) naming the folder.
    """

    def __init__(
        self, out_dir: str | Path, *, force: bool = False, estimated_bytes: int = 0
    ) -> None:
        self.out_dir = Path(out_dir).absolute()
        self.force = force
        self.run_id = uuid.uuid4().hex[:12]
        self.committed = False
        self._created: list[Path] = []
        self._lock_fd: int | None = None
        self._check_target()
        parent = self.out_dir.parent
        try:
            missing = [p for p in (parent, *parent.parents) if not p.exists()]
            for p in reversed(missing):
                p.mkdir()
                self._created.append(p)
            self._lock_path = parent / f".{self.out_dir.name}.taskprio-lock"
            self._lock()
            self._recover()
            self.staging = Path(
                tempfile.mkdtemp(prefix=f".{self.out_dir.name}{_STAGING}", dir=parent)
            )
            # mkdtemp creates the folder 0700; give it the permissions a plain mkdir would.
            self.staging.chmod(0o777 & ~_umask())
        except OSError as e:
            self._release()
            raise TaskprioError(
                NOT_WRITABLE.format(path=self.out_dir, reason=e.strerror or e)
            ) from e
        except BaseException:
            self._release()
            raise
        try:
            self._check_target()  # again, under the lock
            self.check_space(estimated_bytes)
        except BaseException:
            self.abort()
            raise

    def __enter__(self) -> RunOutput:
        return self

    def __exit__(self, *exc: object) -> None:
        self.abort()

    def _check_target(self) -> None:
        p = self.out_dir
        if p.is_symlink():
            raise TaskprioError(SYMLINK.format(path=p))
        if not p.exists():
            return
        if not p.is_dir():
            raise TaskprioError(NOT_A_FOLDER.format(path=p))
        if not os.access(p, os.W_OK | os.X_OK):
            raise TaskprioError(NOT_WRITABLE.format(path=p, reason="permission denied"))
        foreign = _foreign_entries(p)
        if foreign:
            shown = ", ".join(foreign[:5]) + (f", ... ({len(foreign)} in all)" * (len(foreign) > 5))
            raise TaskprioError(FOREIGN_FILES.format(path=p, names=shown))
        if (p / MANIFEST_NAME).exists() and not self.force:
            raise TaskprioError(EARLIER_RUN.format(path=p))

    def _recover(self) -> None:
        """Move back an earlier run that a commit without atomic exchange left aside."""
        if self.out_dir.exists():
            return
        pattern = f".{glob.escape(self.out_dir.name)}{_STAGING}old-*"
        for old in sorted(self.out_dir.parent.glob(pattern)):
            if (old / MANIFEST_NAME).is_file():
                os.rename(old, self.out_dir)
                return

    def _lock(self) -> None:
        while True:
            fd = os.open(self._lock_path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise TaskprioError(LOCKED.format(path=self.out_dir)) from None
            # The holder before us may have removed the file after we opened it: retry then.
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(self._lock_path))
            except FileNotFoundError:
                same = False
            if same:
                self._lock_fd = fd
                return
            os.close(fd)

    def _release(self) -> None:
        if self._lock_fd is not None:
            self._lock_path.unlink(missing_ok=True)
            os.close(self._lock_fd)
            self._lock_fd = None
        for p in reversed(self._created):
            try:
                p.rmdir()  # only if still empty: a folder we created for nothing
            except OSError:
                break
        self._created = []

    def check_space(self, estimated_bytes: int) -> None:
        """Raise :data:`NO_SPACE` if the disk lacks ``estimated_bytes`` [bytes] for the run."""
        need = BASE_OUTPUT_BYTES + max(0, int(estimated_bytes))
        free = shutil.disk_usage(self.staging).free
        if free < need:
            raise TaskprioError(
                NO_SPACE.format(path=self.out_dir, need=need / 2**20, free=free / 2**20)
            )

    def path(self, name: str) -> Path:
        """Where to write the file ``name`` (relative) before the commit."""
        p = self.staging / name
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def commit(self) -> list[Path]:
        """Swap this run in for the folder's previous content; returns the final paths.

        The earlier run, if any, is removed afterwards; should a file have appeared in it
        meanwhile, that folder is kept beside the target (``<name>.taskprio-kept-<id>``).
        """
        if self.committed:
            raise RuntimeError("RunOutput already committed")
        rel = sorted(p.relative_to(self.staging).as_posix() for p in self.staging.rglob("*"))
        files = [r for r in rel if (self.staging / r).is_file()]
        write_json_atomic(
            self.staging / MANIFEST_NAME,
            {"run_id": self.run_id, "files": files},
        )
        with signals_deferred():
            self._check_target()
            target = self.out_dir
            if not target.exists():
                os.rename(self.staging, target)
            elif _exchange(self.staging, target):
                pass
            else:
                # No atomic exchange here: the earlier run is moved aside, then the new one in.
                aside = target.parent / f".{target.name}{_STAGING}old-{self.run_id}"
                os.rename(target, aside)
                os.rename(self.staging, target)
                self.staging = aside
            self.committed = True
            if self.staging.exists():
                left = _remove_run(self.staging)
                if left:
                    self.staging.rename(target.parent / f"{target.name}{_KEPT}{self.run_id}")
        self._release()
        return [target / r for r in files]

    def abort(self) -> None:
        """Drop the staged files (unless committed) and release the folder."""
        if not self.committed:
            shutil.rmtree(self.staging, ignore_errors=True)
        self._release()
