r"""Thruster limits as a level of the strict hierarchy, at acceleration (torque) level.

The decision variable is :math:`x = \dot\zeta \in \mathbb{R}^{n_v}` (Pinocchio's
:math:`\dot v`): the base body acceleration :math:`\dot\nu_0` [m/s^2; rad/s^2] in the base
frame (FRD axes, about the base origin) followed by the joint accelerations [rad/s^2]. The
controller's model (:class:`~taskprio.underwater.model.UnderwaterModel`: rigid body, added
mass, damping in the current it assumes, buoyancy) gives the generalized force

.. math:: \tau = M(q)\,x + b(q, \zeta, t) \qquad [\mathrm{N};\ \mathrm{N\,m}],

with :math:`b = C\zeta + D\zeta + g`. Its first six rows
:math:`\tau_0 = S\tau`, :math:`S = [I_6\ 0]`, are the base wrench [N; N m] in the base
frame, which the thrusters alone produce: :math:`\tau_0 = B_0(q)\,u`, :math:`B_0 = S B(q)`
(6 x p) with :math:`B(q)` the thruster map of :mod:`taskprio.underwater.thrusters`; for
thrusters on the hull :math:`B_0` is the thruster configuration matrix with columns
:math:`[e_j; r_j \times e_j]` (Fossen 2011, Ch. 12). The thrusts u [N] come from the
allocation's unsaturated stage (:class:`~taskprio.underwater.allocation.ThrustAllocator`,
Fossen 2011, §12.3.2), the weighted least-norm map

.. math:: u = P\,\tau_0, \qquad P = W^{-1} B_0^T (B_0 W^{-1} B_0^T)^{+},
          \quad W = \mathrm{diag}(w) \succ 0,

so u is affine in x and each limit :math:`u_{min,j} \le u_j \le u_{max,j}` is a linear
inequality on the decision variable, one row per thruster [N]:

.. math:: u_{min} - P S b \;\le\; (P S M)\,x \;\le\; u_{max} - P S b.

When :math:`B_0` has rank r < 6 (an under-actuated vehicle) the wrench components outside
its range cannot be produced: :math:`P` drops them, and the level also holds the 6 - r
equality rows :math:`U_\perp^T S (M x + b) = 0` [N, N m] (:math:`U_\perp`: an orthonormal
basis of the left null space of :math:`B_0 W^{-1/2}`), so the tasks are resolved with the
vehicle's unactuated directions moving as the physics makes them.

The level is always feasible when :math:`u_{min} \le 0 \le u_{max}`: :math:`S M` has full
row rank, so some x gives :math:`\tau_0 = 0`, u = 0. A plant allocating with the same
weights and limits at least as wide then receives a wrench its unsaturated stage meets
within the limits (no saturation): the thrusts the hierarchy planned are the thrusts
applied, held over the control period.

:class:`ThrustLimits` is that level (a bound task of :class:`taskprio.stack.Stack` on
:math:`\dot v`, ``variable = "acceleration"``); :class:`ThrustLimitedController` resolves a
stack holding it with :func:`taskprio.hierarchy.resolve_hqp` (through
:meth:`~taskprio.stack.Stack.acceleration` with the weight M, the least
:math:`x^T M x` among the lexicographic optima) and commands
:math:`\tau = M x + b`, the base rows allocated to the thrusters.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_vector, positive
from taskprio.errors import TaskprioError
from taskprio.inverses import DEFAULT_RCOND, weighted_pinv
from taskprio.robot import Robot
from taskprio.sim.base import CommandKind, ControlOutput
from taskprio.stack import BoundTask, Stack
from taskprio.tasks.base import Task
from taskprio.underwater.allocation import AllocationResult, ThrustAllocator
from taskprio.underwater.model import UnderwaterModel

__all__ = ["BASE_ROWS", "ThrustLimitedController", "ThrustLimits"]

Array = NDArray[np.float64]

#: Rows of the base wrench in the generalized force of a floating base (force; moment).
BASE_ROWS = 6


def _limits(value: ArrayLike | None, default: Array, what: str) -> Array:
    """One side of the thrust limits, broadcast to the p thrusters, NaN refused."""
    if value is None:
        return default.copy()
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise TaskprioError(f"{what} must be a number or one number per thruster: {e}") from e
    if a.ndim > 1 or (a.ndim == 1 and a.size != default.size):
        raise TaskprioError(
            f"{what} must be a number or {default.size} numbers (one per thruster), "
            f"got shape {a.shape}"
        )
    out = np.array(np.broadcast_to(a, default.shape), dtype=np.float64)
    bad = np.flatnonzero(np.isnan(out))
    if bad.size:
        raise TaskprioError(f"{what}[{bad[0]}] is NaN")
    return out


class ThrustLimits:
    r"""Thrust limits :math:`u_{min} \le u \le u_{max}` as rows on :math:`\dot v` (module doc).

    Before each solve the controller hands the model's terms at the robot's state with
    :meth:`update`; :meth:`bounds` then gives the rows.

    Args:
        model: the controller's underwater model (floating base, with thrusters).
        lower: :math:`u_{min}` [N], a number or one per thruster (default: the model's).
        upper: :math:`u_{max}` [N] (default: the model's).
        weights: the allocation weights w (p,) > 0 of :math:`W = \mathrm{diag}(w)`, those of
            the plant's :class:`~taskprio.underwater.allocation.ThrustAllocator` (default ones).
        name: the level's name.

    Attributes:
        variable: ``"acceleration"``: the rows are on :math:`\dot v`.
        lower, upper: the limits (p,) [N].
        weights: w (p,).

    Raises:
        TaskprioError: a model without a floating base or thrusters, NaN limits, a lower
            limit above an upper one, non-positive weights.
    """

    variable = "acceleration"

    def __init__(
        self,
        model: UnderwaterModel,
        *,
        lower: ArrayLike | None = None,
        upper: ArrayLike | None = None,
        weights: ArrayLike | None = None,
        name: str = "thrust_limits",
    ) -> None:
        if not isinstance(model, UnderwaterModel):
            raise TaskprioError(f"model must be an UnderwaterModel, got {type(model).__name__}")
        if not model.floating_base or model.n_thrusters == 0:
            raise TaskprioError(
                f"thrust limits need a floating base with thrusters; model {model.name!r} has "
                f"floating base {model.floating_base} and {model.n_thrusters} thrusters"
            )
        self.model = model
        self.name = str(name)
        lo, hi = model.thrust_limits
        self.lower = _limits(lower, np.asarray(lo, float), f"{self.name}: lower")
        self.upper = _limits(upper, np.asarray(hi, float), f"{self.name}: upper")
        bad = np.flatnonzero(self.lower > self.upper)
        if bad.size:
            j = int(bad[0])
            raise TaskprioError(
                f"{self.name}: thruster {j} has lower = {self.lower[j]} above "
                f"upper = {self.upper[j]} [N]"
            )
        p = model.n_thrusters
        w = np.ones(p) if weights is None else as_vector(weights, f"{self.name}: weights", size=p)
        if np.any(~np.isfinite(w)) or np.any(w <= 0.0):
            raise TaskprioError(f"{self.name}: weights must be finite and > 0, got {w}")
        self.weights = np.array(w, dtype=np.float64)
        self._key: bytes | None = None
        self._map = np.zeros((p, BASE_ROWS))
        self._perp = np.zeros((BASE_ROWS, 0))
        self._state: tuple[Array, Array] | None = None
        self._b0 = np.zeros((BASE_ROWS, p))
        self._mass = np.zeros((0, 0))
        self._bias = np.zeros(0)

    def __repr__(self) -> str:
        return f"ThrustLimits({self.model.name!r}, lower={self.lower}, upper={self.upper})"

    def base_matrix(self, q: ArrayLike) -> Array:
        r""":math:`B_0(q)` (6, p): the base wrench [N; N m] per newton of each thruster.

        At the configuration of the last :meth:`update` it is that update's (a copy).
        """
        state = self._state
        if state is not None and np.array_equal(np.asarray(q), state[0]):
            return self._b0.copy()
        return np.asarray(self.model.thruster_matrix(q)[:BASE_ROWS], dtype=np.float64)

    def _maps(self, b0: Array) -> tuple[Array, Array]:
        """(P (p, 6), U_perp (6, 6 - r)) of B_0, cached on the exact matrix."""
        key = b0.tobytes()
        if key != self._key:
            self._map = weighted_pinv(b0, np.diag(self.weights))
            scaled = b0 / np.sqrt(self.weights)  # B_0 W^{-1/2}
            u, s, _ = np.linalg.svd(scaled)
            rank = int(np.count_nonzero(s > DEFAULT_RCOND * (s[0] if s.size else 0.0)))
            self._perp = np.array(u[:, rank:])
            self._key = key
        return self._map, self._perp

    def allocation(self, q: ArrayLike) -> Array:
        r"""The allocation map P (p, 6) at q: :math:`u = P \tau_0`."""
        return np.array(self._maps(self.base_matrix(q))[0])

    def thrusts(self, q: ArrayLike, tau: ArrayLike) -> Array:
        r"""The thrusts :math:`u = P S \tau` [N] (p,) of a generalized force ``tau`` (nv,)."""
        t = as_vector(tau, "tau", size=self.model.nv)
        return np.asarray(self._maps(self.base_matrix(q))[0] @ t[:BASE_ROWS], dtype=np.float64)

    def update(self, robot: Robot, mass: ArrayLike, bias: ArrayLike) -> None:
        r"""Hand over the model's M (nv, nv) and b (nv,) at the robot's state (q, v).

        Args:
            robot: the controller's robot, updated to (q, v).
            mass: M with added mass at (q, v) [kg, kg m, kg m^2].
            bias: :math:`b = C\zeta + D\zeta + g` [N; N m].
        """
        nv = self.model.nv
        m = np.asarray(mass, dtype=np.float64)
        if m.shape != (nv, nv):
            raise TaskprioError(f"{self.name}: mass must be ({nv}, {nv}), got {m.shape}")
        self._mass = m
        self._bias = as_vector(bias, f"{self.name}: bias", size=nv).copy()
        self._b0 = np.asarray(self.model.thruster_matrix(robot.q)[:BASE_ROWS], dtype=np.float64)
        self._state = (robot.q.copy(), robot.v.copy())

    def bounds(self, robot: Robot, *, dt: float) -> tuple[Array, Array, Array]:
        r"""Rows :math:`u_{min} - PSb \le PSM\,\dot v \le u_{max} - PSb` [N] (and the 6 - r rows).

        Args:
            robot: the robot at the state of the last :meth:`update`.
            dt: the control period [s] (> 0), checked only: the limits hold at each instant.

        Returns:
            (A (p + 6 - r, nv), lower, upper): p thrust rows, then the unreachable wrench
            rows with lower = upper.

        Raises:
            TaskprioError: :meth:`update` was not called at the robot's state.
        """
        positive(dt, "dt")
        state = self._state
        if (
            state is None
            or not np.array_equal(state[0], robot.q)
            or not np.array_equal(state[1], robot.v)
        ):
            raise TaskprioError(
                f"{self.name}: call update(robot, mass, bias) at the robot's state before "
                "resolving (the rows need the underwater model's M and b)"
            )
        pmap, perp = self._maps(self._b0)
        m0, b0 = self._mass[:BASE_ROWS], self._bias[:BASE_ROWS]
        thrust_rows = pmap @ m0
        offset = pmap @ b0
        if perp.shape[1] == 0:
            return thrust_rows, self.lower - offset, self.upper - offset
        fixed = -(perp.T @ b0)
        return (
            np.vstack([thrust_rows, perp.T @ m0]),
            np.concatenate([self.lower - offset, fixed]),
            np.concatenate([self.upper - offset, fixed]),
        )


class ThrustLimitedController:
    r"""Torque-level task priority on an underwater model with the thrust limits as a level.

    Every tick: the model's :math:`M(q)` and :math:`b(q, \zeta, t)` at the measured state,
    the stack's acceleration rows resolved with the weight M (with the thrust level:
    :func:`taskprio.hierarchy.resolve_hqp`; without it: the recursion),
    :math:`\tau = M\dot v + b`, the base rows allocated to the thrusters. Implements
    :class:`taskprio.sim.base.Controller` (``command_kind = "torque"``).

    Args:
        model: the controller's model.
        levels: tasks and bound tasks per level, highest priority first (no set-based task:
            give joint limits as :class:`taskprio.tasks.JointPositionLimits`).
        thrust_limits: the thrust level; it also reports the planned thrusts
            :math:`P S \tau` every tick (``extras["commanded_thrust"]``, before the
            allocator; ``extras["level_residual"]``: per level the norm of its rows'
            residual, the slack of the strict hierarchy).
        dt: the control period [s].
        bound_level: where the thrust level is inserted (0: on top), or None to leave it
            out of the hierarchy (the thrusts are only reported: the comparison run).
        allocator: the plant's allocator, for the command's base rows (None: the resolved
            wrench is commanded); its weights must be the thrust level's.

    Attributes:
        stack: the :class:`~taskprio.stack.Stack` resolved every tick.
        level_names: one name per level.
        last_allocation: the last tick's allocation (None before or without an allocator).
    """

    command_kind: CommandKind = "torque"

    def __init__(
        self,
        model: UnderwaterModel,
        levels: Sequence[Sequence[Task | BoundTask]],
        *,
        thrust_limits: ThrustLimits,
        dt: float,
        bound_level: int | None = 0,
        allocator: ThrustAllocator | None = None,
    ) -> None:
        if not isinstance(thrust_limits, ThrustLimits) or thrust_limits.model is not model:
            raise TaskprioError("thrust_limits must be a ThrustLimits on the controller's model")
        if allocator is not None and not np.array_equal(allocator.weights, thrust_limits.weights):
            raise TaskprioError(
                "the allocator's weights differ from the thrust level's: the level would bound "
                "another allocation than the one applied"
            )
        rows: list[list[Task | BoundTask]] = [list(level) for level in levels]
        if not rows or any(not level for level in rows):
            raise TaskprioError("levels must be a non-empty list of non-empty task lists")
        if bound_level is not None:
            if not 0 <= bound_level <= len(rows):
                raise TaskprioError(f"bound_level must be in 0..{len(rows)}, got {bound_level}")
            rows.insert(bound_level, [thrust_limits])
        self.model = model
        self.robot = Robot(model.robot.model, name=model.robot.name)
        self.stack = Stack(rows)
        self.stack.check(self.robot)
        self.dt = positive(dt, "dt")
        self.level_names = list(self.stack.level_names)
        self.thrust_limits = thrust_limits
        self.allocator = allocator
        self.last_allocation: AllocationResult | None = None

    def __call__(self, t: float, q: Array, v: Array) -> ControlOutput:
        """Torque command (nv,) for the measured state at time t [s]."""
        start = time.perf_counter()
        robot = self.robot
        robot.update(q, v)
        self.stack.update_references(t)
        dyn = self.model.terms(robot.q, robot.v, float(t))
        mass, bias = dyn.mass_matrix, dyn.bias
        self.thrust_limits.update(robot, mass, bias)
        res = self.stack.acceleration(robot, weight=mass, dt=self.dt)
        tau = mass @ res.qddot + bias
        planned = self.thrust_limits.thrusts(robot.q, tau)
        extras: dict[str, Any] = {
            "commanded_thrust": planned,
            # per level: the norm of its rows' residual (the HQP's slack with the thrust level)
            "level_residual": np.array([float(np.linalg.norm(d.residual)) for d in res.levels]),
        }
        command = tau.copy()
        if self.allocator is not None:
            alloc = self.allocator.allocate(
                self.thrust_limits.base_matrix(robot.q), tau[:BASE_ROWS]
            )
            self.last_allocation = alloc
            command[:BASE_ROWS] = alloc.wrench
            extras["thrust"] = alloc.thrust
            extras["saturated"] = np.array([float(alloc.saturated)])
        extras["controller_s"] = np.array([time.perf_counter() - start])
        return ControlOutput(command, res.error_norms, res.sigma_mins, res.dampings, extras)
