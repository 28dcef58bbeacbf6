"""Compilation of the numerical kernels with numba, and where their machine code is cached.

Every kernel of the engine (:mod:`taskprio.hierarchy.engine`), the compiled control tick
(:mod:`taskprio.compiled`) and the damping law of :mod:`taskprio.inverses` is compiled by
:func:`njit` on first use. numba stores the machine code (``cache=True``) so that later
processes load it instead of compiling again, in ``taskprio-numba/<digest>`` under
``$NUMBA_CACHE_DIR`` when it is set, else under the user's cache directory (or the temporary
directory), the digest covering every module that compiles kernels (so that an edited kernel
is never served from the stale cache of one that calls it). Where no folder can be written
(a read-only install, no home), the kernels are compiled in memory for each process and one
line on stderr says so. A run never fails for want of a cache.
"""

from __future__ import annotations

import hashlib
import os
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])

numba: Any
try:
    import numba
except ImportError:  # pragma: no cover - exercised where numba is absent
    numba = None

#: Whether numba imports (it is a dependency; a broken install may still lack it).
HAVE_NUMBA = numba is not None

#: Floating-point relaxations of the inner-loop kernels: reassociation (vectorized dot
#: products), contraction to FMA, no signed zeros, reciprocals. Never "nnan"/"ninf": the
#: kernels rely on NaN and inf semantics.
FASTMATH = frozenset({"contract", "reassoc", "nsz", "arcp"})

#: The message printed once when no cache folder can be written.
NO_CACHE_MESSAGE = (
    "taskprio: no writable folder for numba's cache (set NUMBA_CACHE_DIR to one); "
    "compiling the kernels in memory for this process"
)


def _writable(folder: Path) -> bool:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder):
            pass
    except OSError:
        return False
    return True


def _kernel_sources_digest() -> str:
    """A digest of every module of the package that compiles kernels.

    numba keys a cached kernel on its own file only, not on the kernels it calls from other
    files; the cache folder is therefore chosen per digest of all of them, so that a changed
    kernel can never be served stale from a caller's cache.
    """
    h = hashlib.sha256()
    for path in sorted(Path(__file__).parent.rglob("*.py")):
        text = path.read_bytes()
        if b"njit(" in text:
            h.update(path.name.encode())
            h.update(text)
    return h.hexdigest()[:16]


def _cache_enabled() -> bool:
    """Whether numba can cache, in ``taskprio-numba/<digest>``.

    The folder is under ``$NUMBA_CACHE_DIR`` if set, else under the user's cache directory or
    the temporary directory.
    """
    env = os.environ.get("NUMBA_CACHE_DIR")
    if env:
        roots = [Path(env)]
    else:
        home = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        roots = [Path(home), Path(tempfile.gettempdir())]
    digest = _kernel_sources_digest()
    for root in roots:
        folder = root / "taskprio-numba" / digest
        if _writable(folder):
            if numba is not None:
                numba.config.CACHE_DIR = str(folder)
            return True
    print(NO_CACHE_MESSAGE, file=sys.stderr)
    return False


CACHE = HAVE_NUMBA and _cache_enabled()


def njit(func: F, *, fastmath: bool = False) -> F:
    """``func`` compiled by numba (no Python objects, no GIL), cached when :data:`CACHE`.

    ``func`` itself when numba is absent (then only the reference backend answers).
    """
    if numba is None:
        return func
    flags: set[str] | bool = set(FASTMATH) if fastmath else False
    compiled: F = numba.njit(cache=CACHE, nogil=True, fastmath=flags)(func)
    return compiled
