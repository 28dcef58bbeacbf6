r"""Centroidal angular momentum (Orin and Goswami 2008), a balance primitive.

**Quantities.** The centroidal momentum :math:`h_G = [m \dot c;\ k_G] = A_G(q)\, v` (world axes,
about the centre of mass :math:`c`: linear [kg m/s], angular [kg m^2/s]), :math:`A_G` the
centroidal momentum matrix (6, nv) (Pinocchio's ``computeCentroidalMap``). This task takes the
angular rows: :math:`k_G = A_k v`, :math:`A_k = A_G[3{:}6]`, and its drift
:math:`\dot A_k v` (Pinocchio's ``computeCentroidalMapTimeVariation``: :math:`\dot h_G =
A_G \dot v + \dot A_G v`).

**Targets.** The task has no position-level coordinate (the angular momentum is not the
derivative of a configuration function), so the error is empty of meaning and set to zero;
the desired momentum :math:`k_d` [kg m^2/s] (default 0) enters as the velocity reference:

.. math::
    \text{velocity level: } A_k v = k_d, \qquad
    \text{acceleration level: } A_k \dot v = \dot k_d + K_d (k_d - A_k v) - \dot A_k v,

so at the acceleration level the task *damps* the angular momentum to :math:`k_d` with rate
``kd`` [1/s] (``kp`` is unused and 0).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_vector
from taskprio.robot import Robot
from taskprio.tasks.base import Task, TaskTerms

__all__ = ["AngularMomentumTask", "centroidal_momentum_terms"]

Array = NDArray[np.float64]

#: Default damping of the angular momentum [1/s]: a time constant of 0.1 s.
ANGULAR_MOMENTUM_DAMPING = 10.0


def centroidal_momentum_terms(robot: Robot, data: pin.Data | None = None) -> tuple[Array, Array]:
    r""":math:`A_G` (6, nv) and :math:`\dot A_G v` (6,) at the robot's state.

    World axes, about the CoM, rows [linear; angular].

    Args:
        robot: the updated robot.
        data: Pinocchio data to compute in (default: a fresh one, so that the robot's own
            kinematic caches are not overwritten).
    """
    model = robot.model
    d = model.createData() if data is None else data
    q, v = np.asarray(robot.q), np.asarray(robot.v)
    pin.computeCentroidalMapTimeVariation(model, d, q, v)
    Ag = np.asarray(d.Ag, dtype=float).reshape(6, robot.nv)
    drift = np.asarray(d.dAg, dtype=float).reshape(6, robot.nv) @ v
    return Ag, drift


class AngularMomentumTask(Task):
    r"""Centroidal angular momentum :math:`k_G = A_k v` to a target (3 rows, world axes).

    Args:
        name: task name.
        target: desired angular momentum :math:`k_d` about the CoM [kg m^2/s], world axes
            (default zero: no rotation of the robot as a whole).
        kd: damping gain [1/s] (acceleration level).
        weight: scale of the rows within their level.
    """

    def __init__(
        self,
        name: str,
        target: ArrayLike = (0.0, 0.0, 0.0),
        *,
        kd: float = ANGULAR_MOMENTUM_DAMPING,
        weight: float = 1.0,
    ) -> None:
        super().__init__(name, kp=0.0, kd=kd, weight=weight)
        self._set_value(target)
        self._data: pin.Data | None = None
        self._model: pin.Model | None = None

    def _set_value(self, target: ArrayLike) -> None:
        self.target = as_vector(target, f"task {self.name!r} target", size=3).copy()

    def compute(self, robot: Robot) -> tuple[Array, Array, Array]:
        """Return (zero error, A_k (3, nv), drift (3,)), world axes; :meth:`evaluate` adds k_d."""
        if self._model is not robot.model:
            self._model, self._data = robot.model, robot.model.createData()
        Ag, drift = centroidal_momentum_terms(robot, self._data)
        return np.zeros(3), Ag[3:], drift[3:]

    def evaluate(self, robot: Robot) -> TaskTerms:
        """Terms with the desired momentum as the velocity reference (module docstring)."""
        terms = super().evaluate(robot)
        return dataclasses.replace(
            terms, velocity_ref=terms.velocity_ref + self.weight * self.target
        )
