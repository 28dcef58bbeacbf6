"""The two interfaces a simulation joins: a controller and a plant.

A *controller* maps the measured state (t, q, v) to a command of one kind (joint velocity,
joint acceleration or generalized force) and reports per-level diagnostics. A *plant*
integrates the true system under that command. :func:`taskprio.sim.simulate` runs one against
the other and records a :class:`taskprio.sim.Trajectory`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
CommandKind = Literal["velocity", "acceleration", "torque"]


@dataclass
class ControlOutput:
    """One controller tick.

    Attributes:
        command: qdot, qddot or tau (shape nv), as the controller's ``command_kind`` says.
        level_error: norm of each level's task error (shape L). For a level without rows
            (no active task) the stack-based controllers (:class:`~taskprio.control.CLIK`,
            the acceleration and torque controllers, the underwater ones) write 0.0, the
            norm of an empty error; :class:`~taskprio.control.wholebody.WholeBodyController`
            writes NaN.
        sigma_min: smallest singular value of each level's projected Jacobian (shape L).
        damping: damping factor applied at each level (shape L).
        extras: scenario series to record (each a fixed-shape array per tick).
    """

    command: Array
    level_error: Array
    sigma_min: Array
    damping: Array
    extras: dict[str, Array] = field(default_factory=dict)


class Controller(Protocol):
    """What :func:`taskprio.sim.simulate` calls every control tick."""

    command_kind: CommandKind
    level_names: list[str]

    def __call__(self, t: float, q: Array, v: Array) -> ControlOutput:
        """Compute the command for the measured state at time t [s]."""
        ...


class Plant(Protocol):
    """The simulated system.

    Attributes:
        input_kind: the command kind it accepts ("velocity" for the kinematic plant,
            "torque" for dynamic plants; an acceleration command is turned into torque by
            the model's inverse dynamics before it reaches a dynamic plant).
    """

    input_kind: CommandKind

    def reset(self, q0: Array, v0: Array) -> None:
        """Set the state."""
        ...

    def step(self, command: Array, dt: float) -> tuple[Array, Array]:
        """Advance by dt [s] under ``command`` (held constant) and return the new (q, v)."""
        ...

    def energy(self) -> float:
        """Total mechanical energy of the current state [J] (NaN if not defined)."""
        ...
