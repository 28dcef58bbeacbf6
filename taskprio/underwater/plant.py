r"""The underwater plant: forward dynamics with the full model, integrated with RK4.

State :math:`(q, \zeta)`, dynamics :math:`\dot\zeta = M(q)^{-1}(\tau + B(q)u - b(q,\zeta,t))`
(:class:`~taskprio.underwater.model.UnderwaterModel`). Integration is the
Runge-Kutta-Munthe-Kaas scheme of order 4 on the configuration manifold: stages live in the
tangent space at the step's start, :math:`q_i = q_0 \oplus \theta_i`, and the stage
velocity is pulled back through the right Jacobian of the exponential,
:math:`\dot\theta = J_r(\theta)^{-1}\zeta` (Pinocchio's ``dIntegrate``), so the free-flyer
rotation keeps fourth order (plain RK4 on the local velocities would not).

Actuation: ``"generalized"`` applies the command (nv,) as a generalized force;
``"thrusters"`` treats the base rows of the command as a requested wrench, allocates it to
the thrusters with a :class:`~taskprio.underwater.allocation.ThrustAllocator` (saturation),
holds the thrusts over the step (:math:`B(q)u` follows the configuration inside the step)
and lets the joint motors supply the rest of the joint rows within their torque limits.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_vector, positive
from taskprio.errors import TaskprioError
from taskprio.sim.base import CommandKind
from taskprio.underwater.allocation import AllocationResult, ThrustAllocator
from taskprio.underwater.model import UnderwaterModel

__all__ = ["UnderwaterPlant"]

Array = NDArray[np.float64]
Actuation = Literal["generalized", "thrusters"]

#: Default largest internal RK4 step [s].
DEFAULT_MAX_STEP = 0.005


class UnderwaterPlant:
    """Simulated underwater robot (implements :class:`taskprio.sim.base.Plant`).

    Args:
        model: the true model (hydrodynamics, thrusters, current).
        actuation: ``"generalized"`` or ``"thrusters"`` (see the module docstring).
        allocator: allocator for ``"thrusters"`` (default: the model's limits, one group).
        max_step: largest internal RK4 step [s]; a control period is split evenly.
        t0: initial time [s] (the current may depend on time).

    Attributes:
        t: simulated time [s].
        last_tau: generalized force applied during the last step at its start (nv,).
        last_thrust: thrusts of the last step (p,) [N].
        last_allocation: the last :class:`AllocationResult` (``"thrusters"`` only).
    """

    input_kind: CommandKind = "torque"

    def __init__(
        self,
        model: UnderwaterModel,
        *,
        actuation: Actuation = "generalized",
        allocator: ThrustAllocator | None = None,
        max_step: float = DEFAULT_MAX_STEP,
        t0: float = 0.0,
    ) -> None:
        if actuation not in ("generalized", "thrusters"):
            raise TaskprioError(
                f"actuation {actuation!r} unknown; actuations are: generalized, thrusters"
            )
        if actuation == "thrusters" and model.n_thrusters == 0:
            raise TaskprioError(f"model {model.name!r} has no thrusters for actuation='thrusters'")
        self.model = model
        self.actuation = actuation
        self.allocator = allocator or (
            ThrustAllocator.for_model(model) if model.n_thrusters else None
        )
        self.max_step = positive(max_step, "max_step")
        self.t = float(t0)
        self._q = model.robot.neutral()
        self._v = np.zeros(model.nv)
        self.last_tau = np.zeros(model.nv)
        self.last_thrust = np.zeros(model.n_thrusters)
        self.last_allocation: AllocationResult | None = None
        self._tau_limits = model.robot.torque_limits
        self._nb = 6 if model.floating_base else 0

    @property
    def q(self) -> Array:
        """Current configuration (copy)."""
        return self._q.copy()

    @property
    def v(self) -> Array:
        """Current velocity (copy)."""
        return self._v.copy()

    def reset(self, q0: ArrayLike, v0: ArrayLike, t0: float | None = None) -> None:
        """Set the state (and optionally the time)."""
        self._q = self.model.robot.check_configuration(q0).copy()
        self._v = as_vector(v0, "v0", size=self.model.nv).copy()
        if t0 is not None:
            self.t = float(t0)

    def _actuate(self, command: Array) -> tuple[Array, Array | None, Array | None]:
        """Split a command into (generalized force without thrusters, thrust or None, B(q))."""
        if self.actuation == "generalized":
            tau = command.copy()
            tau[self._nb :] = np.clip(
                tau[self._nb :], -self._tau_limits[self._nb :], self._tau_limits[self._nb :]
            )
            return tau, None, None
        assert self.allocator is not None
        b = self.model.thruster_matrix(self._q)
        nb = self._nb if self._nb else self.model.nv
        alloc = self.allocator.allocate(b[:nb], command[:nb])
        self.last_allocation = alloc
        tau = np.zeros(self.model.nv)
        if self._nb:
            lim = self._tau_limits[nb:]
            tau[nb:] = np.clip(command[nb:] - b[nb:] @ alloc.thrust, -lim, lim)
        return tau, alloc.thrust, b

    def step(self, command: ArrayLike, dt: float) -> tuple[Array, Array]:
        """Advance by dt [s] under the command held constant; return copies of (q, v)."""
        cmd = as_vector(command, "command", size=self.model.nv)
        dt = positive(dt, "dt")
        tau, thrust, b = self._actuate(cmd)
        self.last_thrust = np.zeros(self.model.n_thrusters) if thrust is None else thrust
        self.last_tau = tau + (b @ thrust if b is not None and thrust is not None else 0.0)
        n = max(1, int(np.ceil(dt / self.max_step - 1e-9)))
        h = dt / n
        for _ in range(n):
            self._q, self._v = self._rk4(self._q, self._v, tau, thrust, self.t, h)
            self.t += h
        if not (np.all(np.isfinite(self._q)) and np.all(np.isfinite(self._v))):
            raise TaskprioError(f"underwater plant diverged at t = {self.t:.4f} s")
        return self.q, self.v

    def _rk4(
        self, q0: Array, v0: Array, tau: Array, thrust: Array | None, t: float, h: float
    ) -> tuple[Array, Array]:
        model = self.model
        pm = model.robot.model

        def accel(q: Array, v: Array, s: float) -> Array:
            # the validated inputs of step(): the unchecked per-stage path of the model
            terms = model._terms(q, v, s, thrust)
            rhs = tau + terms.thrust - terms.bias
            return np.asarray(np.linalg.solve(terms.mass_matrix, rhs), dtype=float)

        def pull_back(theta: Array, v: Array) -> Array:
            # theta' = J_r(theta)^{-1} v, J_r = d(q0 + theta)/d theta in the tangent at q.
            jr = pin.dIntegrate(pm, q0, theta, pin.ARG1)
            return np.linalg.solve(jr, v)

        a1 = accel(q0, v0, t)
        k1 = v0
        th = 0.5 * h * k1
        v2 = v0 + 0.5 * h * a1
        a2 = accel(pin.integrate(pm, q0, th), v2, t + 0.5 * h)
        k2 = pull_back(th, v2)
        th = 0.5 * h * k2
        v3 = v0 + 0.5 * h * a2
        a3 = accel(pin.integrate(pm, q0, th), v3, t + 0.5 * h)
        k3 = pull_back(th, v3)
        th = h * k3
        v4 = v0 + h * a3
        a4 = accel(pin.integrate(pm, q0, th), v4, t + h)
        k4 = pull_back(th, v4)
        theta = h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        q = np.asarray(pin.integrate(pm, q0, theta), dtype=float)
        v = v0 + h / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        if model.floating_base:
            q[3:7] /= np.linalg.norm(q[3:7])
        return q, v

    def energy(self) -> float:
        """Kinetic (rigid body + added mass) plus potential (weight, buoyancy) energy [J]."""
        return self.model.energy(self._q, self._v)
