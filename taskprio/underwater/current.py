r"""Ocean current: a velocity field uniform in space, constant or a function of time.

The current :math:`v_c(t)` is given in the NED world [m/s] and assumed irrotational, so it
enters each link through its relative twist
:math:`V_{r,i} = V_i - [R_i^T v_c; 0]` (Fossen 2011, §8.3) and, in the added-mass inertia
force, through :math:`\dot V_{r,i} = \dot V_i + [\omega_i \times R_i^T v_c - R_i^T \dot v_c; 0]`.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_vector
from taskprio.errors import TaskprioError

__all__ = ["Current"]

Array = NDArray[np.float64]

#: Time step [s] of the central difference that differentiates a time-varying current.
CURRENT_FD_STEP = 1e-4


class Current:
    """A uniform current in the NED world.

    Args:
        velocity: constant velocity (3,) [m/s] in the world, or a function ``t -> (3,)``.
        acceleration: for a function, optionally its time derivative ``t -> (3,)``
            [m/s^2]; without it a central difference of step :data:`CURRENT_FD_STEP` is used.

    Example:
        ``Current([0.0, 0.3, 0.0])``: 0.3 m/s towards east (a cross current for a vehicle
        heading north).
    """

    def __init__(
        self,
        velocity: ArrayLike | Callable[[float], ArrayLike] = (0.0, 0.0, 0.0),
        acceleration: Callable[[float], ArrayLike] | None = None,
    ) -> None:
        if callable(velocity):
            self._fn: Callable[[float], ArrayLike] | None = velocity
            self._const = np.zeros(3)
            as_vector(velocity(0.0), "current velocity(0)", size=3)
        else:
            if acceleration is not None:
                raise TaskprioError("acceleration is only meaningful for a time-varying current")
            self._fn = None
            self._const = as_vector(velocity, "current velocity", size=3).copy()
        self._acc = acceleration

    @property
    def is_constant(self) -> bool:
        """Whether the current does not depend on time."""
        return self._fn is None

    @property
    def is_zero(self) -> bool:
        """Whether there is no current at all."""
        return self._fn is None and not np.any(self._const)

    def velocity(self, t: float = 0.0) -> Array:
        """Current velocity in the world at time t [s], shape (3,) [m/s]."""
        if self._fn is None:
            return self._const.copy()
        return as_vector(self._fn(t), "current velocity", size=3)

    def acceleration(self, t: float = 0.0) -> Array:
        """Time derivative of the current velocity at time t, shape (3,) [m/s^2]."""
        if self._fn is None:
            return np.zeros(3)
        if self._acc is not None:
            return as_vector(self._acc(t), "current acceleration", size=3)
        h = CURRENT_FD_STEP
        return (self.velocity(t + h) - self.velocity(t - h)) / (2.0 * h)

    def __repr__(self) -> str:
        if self._fn is None:
            return f"Current({self._const.tolist()})"
        return "Current(<function of time>)"
