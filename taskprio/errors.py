"""Exceptions of taskprio.

Every error the library raises on purpose derives from :class:`TaskprioError`, which is a
:class:`ValueError`, so ``except ValueError`` also catches them. Messages name the bad
argument and, where there is a finite set of valid values, list them.
"""

from __future__ import annotations

from collections.abc import Iterable


class TaskprioError(ValueError):
    """Root of the exceptions raised by taskprio."""


class UnknownNameError(TaskprioError):
    """A frame, joint, robot or scenario name that does not exist.

    Attributes:
        kind: what was looked up ("frame", "joint", "robot", ...).
        name: the name asked for.
        valid: the names that exist.
    """

    def __init__(self, kind: str, name: str, valid: Iterable[str]) -> None:
        self.kind = kind
        self.name = name
        self.valid = sorted(valid)
        shown = ", ".join(self.valid[:60])
        more = f", ... ({len(self.valid)} in all)" if len(self.valid) > 60 else ""
        super().__init__(f"{kind} {name!r} not found; {kind}s are: {shown}{more}")


class SimulationDiverged(TaskprioError):
    """A simulation produced a non-finite or exploding state.

    Attributes:
        time: simulated time [s] at which the divergence was detected.
        reason: what was detected.
        trajectory: what was computed until then (a :class:`taskprio.sim.Trajectory`).
    """

    def __init__(self, time: float, reason: str, trajectory: object) -> None:
        self.time = time
        self.reason = reason
        self.trajectory = trajectory
        super().__init__(f"simulation diverged at t = {time:.4f} s: {reason}")
