r"""The :class:`Trajectory` a simulation returns, saved and loaded as ``.npz``.

Arrays are sampled at the control ticks, ``T`` samples:

=================  ===========  ================================================================
field              shape        meaning
=================  ===========  ================================================================
``t``              (T,)         time [s]
``q``              (T, nq)      configuration
``v``              (T, nv)      generalized velocity
``command``        (T, nv)      what the controller commanded: qdot [rad/s, m/s] (kinematic),
                                qddot (acceleration) or tau [N m, N] (torque)
``tau``            (T, nv)      applied generalized forces (after saturation; zeros when kinematic)
``level_error``    (T, L)       norm of each level's task error (its residual e = x_d - x)
``sigma_min``      (T, L)       smallest singular value of each level's projected Jacobian
``damping``        (T, L)       damping factor lambda applied at each level
``controller_us``  (T,)         wall time of the controller call [us]
``extras[k]``      (T, ...)     scenario-specific series (end-effector path, desired path, CoM,
                                contact forces, thrust, ...), keys documented where produced
=================  ===========  ================================================================

``level_names`` names the L levels; ``meta`` is a JSON-serialisable dict (robot, scenario
settings, plant); ``partial`` marks a run stopped early (interrupted or diverged) with
``stop_reason``.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from taskprio.errors import TaskprioError

Array = NDArray[np.float64]

#: The per-tick array fields, in the order of the table above.
ARRAY_FIELDS = (
    "t",
    "q",
    "v",
    "command",
    "tau",
    "level_error",
    "sigma_min",
    "damping",
    "controller_us",
)


@dataclass
class Trajectory:
    """Time series of one simulation; see the module docstring for the fields."""

    t: Array
    q: Array
    v: Array
    command: Array
    tau: Array
    level_error: Array
    sigma_min: Array
    damping: Array
    controller_us: Array
    level_names: list[str]
    extras: dict[str, Array] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)
    partial: bool = False
    stop_reason: str = ""

    def __post_init__(self) -> None:
        n = len(self.t)
        for name in ARRAY_FIELDS:
            a = np.asarray(getattr(self, name), dtype=float)
            if a.shape[:1] != (n,):
                raise TaskprioError(f"Trajectory.{name} must have {n} rows, got shape {a.shape}")
            setattr(self, name, a)
        for key, a in self.extras.items():
            if np.asarray(a).shape[:1] != (n,):
                raise TaskprioError(f"Trajectory.extras[{key!r}] must have {n} rows")
        if self.level_error.ndim != 2 or self.level_error.shape[1] != len(self.level_names):
            raise TaskprioError("Trajectory.level_error must be (T, L) with L = len(level_names)")

    def __len__(self) -> int:
        return len(self.t)

    @property
    def dt(self) -> float:
        """Control period [s] (0.0 for fewer than two samples)."""
        return float(self.t[1] - self.t[0]) if len(self.t) > 1 else 0.0

    def save(self, path: str | Path) -> Path:
        """Write to ``path`` (``.npz``) atomically: a temporary file renamed into place."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        arrays: dict[str, Any] = {name: getattr(self, name) for name in ARRAY_FIELDS}
        arrays.update({f"extras__{k}": np.asarray(a) for k, a in self.extras.items()})
        header = {
            "level_names": self.level_names,
            "meta": self.meta,
            "partial": self.partial,
            "stop_reason": self.stop_reason,
            "format": "taskprio-trajectory-1",
        }
        arrays["header"] = np.array(json.dumps(header))
        fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
        try:
            with os.fdopen(fd, "wb") as fh:
                np.savez_compressed(fh, **arrays)
            # mkstemp creates 0600; give the file the permissions a plain open() would.
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)
            os.replace(tmp, p)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return p

    @classmethod
    def load(cls, path: str | Path) -> Trajectory:
        """Read a trajectory written by :meth:`save`."""
        try:
            with np.load(Path(path), allow_pickle=False) as z:
                header = json.loads(str(z["header"]))
                kwargs = {name: z[name] for name in ARRAY_FIELDS}
                extras = {k[len("extras__") :]: z[k] for k in z.files if k.startswith("extras__")}
        except (OSError, KeyError, ValueError) as e:
            raise TaskprioError(f"cannot read trajectory {str(path)!r}: {e}") from e
        return cls(
            **kwargs,
            level_names=list(header["level_names"]),
            extras=extras,
            meta=header["meta"],
            partial=bool(header["partial"]),
            stop_reason=str(header["stop_reason"]),
        )
