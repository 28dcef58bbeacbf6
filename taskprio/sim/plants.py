r"""Plants integrated by :func:`taskprio.sim.simulate`: kinematic and rigid body.

- :class:`KinematicPlant`: the commanded joint velocity (or, with ``input_kind =
  "acceleration"``, acceleration) is integrated exactly on the configuration manifold,
  :math:`q_{k+1} = q_k \oplus \dot q\,\Delta t` (``pin.integrate``).
- :class:`RigidBodyPlant`: Pinocchio forward dynamics (ABA),
  :math:`\ddot q = M^{-1}(\tau - h(q, v) - D v)` with an optional viscous joint damping D,
  integrated with semi-implicit Euler (:math:`v_{k+1} = v_k + \Delta t\,\ddot q(q_k, v_k)`,
  :math:`q_{k+1} = q_k \oplus v_{k+1}\Delta t`; first order, symplectic for conservative
  systems) or classical RK4 (fourth order; on the manifold every stage is
  :math:`q \oplus \Delta t \sum_i c_i k_i`, exact for fixed-base robots, whose configuration
  space is a vector space of angles and lengths; for a free flyer it adds the stages'
  body twists, which keeps order two in the base rotation).

The MuJoCo plant lives in :mod:`taskprio.sim.mujoco_plant`.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from taskprio.errors import TaskprioError
from taskprio.robot import Robot
from taskprio.sim.base import CommandKind

__all__ = ["INTEGRATORS", "KinematicPlant", "RigidBodyPlant", "make_plant"]

Array = NDArray[np.float64]
Integrator = Literal["rk4", "euler"]

#: Integrators of :class:`RigidBodyPlant`.
INTEGRATORS = ("rk4", "euler")


class KinematicPlant:
    r"""Integrates the commanded joint velocity (or acceleration) on the manifold.

    Args:
        robot: the robot (its model is copied; the plant has its own data).
        input_kind: ``"velocity"`` (:math:`v_{k+1} = \dot q`, :math:`q_{k+1} = q_k \oplus
            \dot q \Delta t`) or ``"acceleration"`` (double integrator,
            :math:`v_{k+1} = v_k + \ddot q \Delta t`, :math:`q_{k+1} = q_k \oplus v_{k+1}\Delta t`).
    """

    name = "kinematic"

    def __init__(self, robot: Robot, *, input_kind: CommandKind = "velocity") -> None:
        if input_kind not in ("velocity", "acceleration"):
            raise TaskprioError(
                f"KinematicPlant input_kind {input_kind!r} unknown; kinds are: velocity, "
                "acceleration (use RigidBodyPlant or MujocoPlant for torque)"
            )
        self.input_kind: CommandKind = input_kind
        self.model = robot.model.copy()
        self._q = robot.neutral()
        self._v = np.zeros(robot.nv)

    def reset(self, q0: Array, v0: Array) -> None:
        """Set the state (copied)."""
        self._q = np.array(q0, dtype=float)
        self._v = np.array(v0, dtype=float)

    def step(self, command: Array, dt: float) -> tuple[Array, Array]:
        """Advance by dt [s] holding ``command`` and return copies of the new (q, v)."""
        if self.input_kind == "velocity":
            self._v = np.array(command, dtype=float)
        else:
            self._v = self._v + dt * np.asarray(command, dtype=float)
        self._q = np.asarray(pin.integrate(self.model, self._q, self._v * dt))
        return self._q.copy(), self._v.copy()

    def energy(self) -> float:
        """Not defined for a kinematic plant: NaN."""
        return float("nan")


class RigidBodyPlant:
    r"""Rigid-body dynamics through Pinocchio's ABA, semi-implicit Euler or RK4.

    Args:
        robot: the robot (its model is copied; the plant has its own data).
        integrator: ``"rk4"`` (default) or ``"euler"`` (semi-implicit).
        damping: viscous joint damping D [N m s/rad] (scalar or (nv,)), default 0: the plant
            is conservative and :meth:`energy` is then a first integral at zero torque.
    """

    name = "rigid_body"
    input_kind: CommandKind = "torque"

    def __init__(
        self, robot: Robot, *, integrator: Integrator = "rk4", damping: ArrayLike = 0.0
    ) -> None:
        if integrator not in INTEGRATORS:
            raise TaskprioError(
                f"integrator {integrator!r} unknown; integrators are: {', '.join(INTEGRATORS)}"
            )
        d = np.broadcast_to(np.asarray(damping, dtype=float), (robot.nv,)).copy()
        if not np.all(np.isfinite(d)) or np.any(d < 0):
            raise TaskprioError(f"damping must be finite and >= 0, got {damping!r}")
        self.integrator = integrator
        self.damping = d
        self.model = robot.model.copy()
        self.data = self.model.createData()
        self._q = robot.neutral()
        self._v = np.zeros(robot.nv)

    def reset(self, q0: Array, v0: Array) -> None:
        """Set the state (copied)."""
        self._q = np.array(q0, dtype=float)
        self._v = np.array(v0, dtype=float)

    @property
    def state(self) -> tuple[Array, Array]:
        """Copies of the current (q, v)."""
        return self._q.copy(), self._v.copy()

    def _accel(self, q: Array, v: Array, tau: Array) -> Array:
        return np.asarray(pin.aba(self.model, self.data, q, v, tau - self.damping * v))

    def step(self, command: Array, dt: float) -> tuple[Array, Array]:
        """Advance by dt [s] under the torque ``command`` (held) and return the new (q, v)."""
        tau = np.asarray(command, dtype=float)
        q, v, model = self._q, self._v, self.model
        if self.integrator == "euler":
            v_new = v + dt * self._accel(q, v, tau)
            q_new = pin.integrate(model, q, v_new * dt)
        else:
            a1 = self._accel(q, v, tau)
            v2 = v + 0.5 * dt * a1
            a2 = self._accel(pin.integrate(model, q, 0.5 * dt * v), v2, tau)
            v3 = v + 0.5 * dt * a2
            a3 = self._accel(pin.integrate(model, q, 0.5 * dt * v2), v3, tau)
            v4 = v + dt * a3
            a4 = self._accel(pin.integrate(model, q, dt * v3), v4, tau)
            q_new = pin.integrate(model, q, dt / 6.0 * (v + 2.0 * v2 + 2.0 * v3 + v4))
            v_new = v + dt / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        self._q = np.asarray(q_new, dtype=float)
        self._v = np.asarray(v_new, dtype=float)
        return self._q.copy(), self._v.copy()

    def energy(self) -> float:
        r"""Kinetic plus gravitational potential energy :math:`\tfrac12 v^T M v + U(q)` [J]."""
        kin = pin.computeKineticEnergy(self.model, self.data, self._q, self._v)
        pot = pin.computePotentialEnergy(self.model, self.data, self._q)
        return float(kin + pot)


def make_plant(robot: Robot, plant: str, **options: object) -> object:
    """Build a plant by name: ``"kinematic"``, ``"rigid_body"`` or ``"mujoco"``.

    Args:
        robot: the robot.
        plant: plant name.
        **options: keyword arguments of the plant's constructor.
    """
    try:
        if plant == "kinematic":
            return KinematicPlant(robot, **options)  # type: ignore[arg-type]
        if plant == "rigid_body":
            return RigidBodyPlant(robot, **options)  # type: ignore[arg-type]
        if plant == "mujoco":
            from taskprio.sim.mujoco_plant import MujocoPlant

            return MujocoPlant(robot, **options)  # type: ignore[arg-type]
    except TypeError as e:
        raise TaskprioError(f"plant {plant!r}: bad options {sorted(options)}: {e}") from e
    raise TaskprioError(f"plant {plant!r} unknown; plants are: kinematic, rigid_body, mujoco")
