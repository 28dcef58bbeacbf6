r"""The task interface: residual, Jacobian, drift, reference and gains.

A task is a function :math:`x = f(q)` with Jacobian :math:`J` (:math:`\dot x = J v`) and drift
:math:`\dot J v`. From the cached :meth:`taskprio.Robot.update` it evaluates
:class:`TaskTerms`; the targets the resolvers see are

.. math::
    \dot x^* = \dot x_d + K_p e, \qquad
    \ddot x^* - \dot J v = \ddot x_d + K_d (\dot x_d - J v) + K_p e - \dot J v,

with the error :math:`e = x_d \ominus x` (a difference on the task's manifold: the SO(3) log
for orientations). Within a level, rows of several tasks are stacked; ``weight`` scales a
task's rows (and targets), which matters only where rows of one level conflict.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_vector, positive
from taskprio.errors import TaskprioError
from taskprio.robot import Robot

if TYPE_CHECKING:
    from taskprio.tasks.bounded import Bounded

Array = NDArray[np.float64]
Reference = Callable[[float], tuple[Array, Array, Array]]


@dataclass(frozen=True)
class TaskTerms:
    """What a task contributes at the current robot state (m rows).

    Attributes:
        error: e = x_d - x (or its manifold version), shape (m,).
        jacobian: J, shape (m, nv).
        drift: Jdot v, shape (m,).
        velocity_ref: feed-forward xdot_d, shape (m,).
        acceleration_ref: feed-forward xddot_d, shape (m,).
    """

    error: Array
    jacobian: Array
    drift: Array
    velocity_ref: Array
    acceleration_ref: Array

    @property
    def dim(self) -> int:
        """Number of rows."""
        return int(self.error.shape[0])


class Task(ABC):
    r"""Base class of tasks.

    Subclasses implement :meth:`compute` (error, Jacobian, drift at the current state, in the
    task's coordinates, without feed-forward); the base class owns gains, the reference
    feed-forward, the row weight and the assembly into targets.

    Args:
        name: unique name within a stack.
        kp: proportional gain [1/s at velocity level, 1/s^2 at acceleration level], scalar or
            one per row.
        kd: derivative gain [1/s] (acceleration level); default :math:`2\sqrt{K_p}`
            (critical damping).
        weight: scale of the task's rows within its level (> 0).

    Set-based tasks (``set_based = True``, e.g. :class:`~taskprio.tasks.JointLimitTask`) give
    candidate rows that the resolver keeps only when needed; they implement
    ``candidates(robot)`` (a boolean per row: may become active), ``outward(robot)`` (per row,
    the sign of the direction that leaves the allowed set) and ``set_active(mask)`` (which rows
    :meth:`fill` writes). The stack writes every candidate row and lets the engine activate them.
    """

    #: Whether the task is set-based (see the class docstring).
    set_based = False

    def __init__(
        self, name: str, *, kp: ArrayLike = 10.0, kd: ArrayLike | None = None, weight: float = 1.0
    ) -> None:
        if not isinstance(name, str) or not name:
            raise TaskprioError(f"task name must be a non-empty string, got {name!r}")
        self.name = name
        self.kp = kp
        self.kd = 2.0 * np.sqrt(self.kp) if kd is None else kd
        self.weight = positive(weight, f"task {name!r} weight")
        self._reference: Reference | None = None
        self._ff_velocity: Array | None = None
        self._ff_acceleration: Array | None = None

    # -------------------------------------------------------------- gains
    @property
    def kp(self) -> Array:
        """Proportional gain (a 0-d array, or one entry per row); assign a number or array."""
        return self._kp

    @kp.setter
    def kp(self, value: ArrayLike) -> None:
        self._kp = self._check_gain(value, "kp")

    @property
    def kd(self) -> Array:
        """Derivative gain (a 0-d array, or one entry per row); assign a number or array."""
        return self._kd

    @kd.setter
    def kd(self, value: ArrayLike) -> None:
        self._kd = self._check_gain(value, "kd")

    def _check_gain(self, value: ArrayLike, what: str) -> Array:
        g = np.array(value, dtype=float)
        if not np.all(np.isfinite(g)) or np.any(g < 0):
            raise TaskprioError(f"task {self.name!r}: {what} must be finite and >= 0")
        return g

    # -------------------------------------------------------------- reference handling
    def follow(self, reference: Reference | None) -> None:
        """Track a time-varying reference ``reference(t) -> (x_d, xdot_d, xddot_d)``.

        :meth:`update_reference` then samples it; ``None`` returns to a fixed target.
        """
        self._reference = reference

    def update_reference(self, t: float) -> None:
        """Sample the followed reference at time t [s] (no-op without one)."""
        if self._reference is None:
            return
        x, xd, xdd = self._reference(t)
        self.set_target(x, velocity=xd, acceleration=xdd)

    def set_target(
        self,
        target: ArrayLike,
        *,
        velocity: ArrayLike | None = None,
        acceleration: ArrayLike | None = None,
    ) -> None:
        """Set the target value and optional feed-forward velocity/acceleration (copied)."""
        self._set_value(target)
        self._ff_velocity = None if velocity is None else as_vector(velocity, "velocity").copy()
        self._ff_acceleration = (
            None if acceleration is None else as_vector(acceleration, "acceleration").copy()
        )

    @abstractmethod
    def _set_value(self, target: ArrayLike) -> None:
        """Validate and store the target value."""

    # -------------------------------------------------------------- evaluation
    @abstractmethod
    def compute(self, robot: Robot) -> tuple[Array, Array, Array]:
        """Return (error, Jacobian, drift) at the robot's cached state, in task coordinates."""

    @property
    def velocity_feedforward(self) -> Array | None:
        r"""The reference velocity :math:`\dot x_d` set with the target (None: zero).

        In the task's full coordinates (before a mask).
        """
        return self._ff_velocity

    @property
    def acceleration_feedforward(self) -> Array | None:
        r"""The reference acceleration :math:`\ddot x_d` set with the target (None: zero).

        In the task's full coordinates (before a mask).
        """
        return self._ff_acceleration

    def feedforward_rows(self, full: Array | None, m: int) -> Array:
        """Feed-forward ``full`` mapped to the task's m rows (subclasses with masks override)."""
        if full is None:
            return np.zeros(m)
        if full.shape[0] != m:
            raise TaskprioError(
                f"task {self.name!r}: feed-forward has {full.shape[0]} entries, expected {m}"
            )
        return full

    def evaluate(self, robot: Robot) -> TaskTerms:
        """Error, Jacobian, drift and feed-forward at the cached state, scaled by ``weight``."""
        e, J, drift = self.compute(robot)
        m = e.shape[0]
        vref = self.feedforward_rows(self._ff_velocity, m)
        aref = self.feedforward_rows(self._ff_acceleration, m)
        w = self.weight
        if w != 1.0:
            return TaskTerms(w * e, w * J, w * drift, w * vref, w * aref)
        return TaskTerms(e, J, drift, vref, aref)

    # -------------------------------------------------------------- in-place assembly
    def fill_size(self, robot: Robot) -> int | None:
        """Rows that :meth:`fill` writes at the robot's cached state, if known.

        Known without evaluating the task; None: the Stack evaluates it first to learn its size.
        """
        return None

    def fill(
        self, robot: Robot, J: Array, b: Array, *, acceleration: bool, v: Array | None = None
    ) -> Array:
        """Write the task's Jacobian rows into ``J`` (m, nv) and its targets into ``b`` (m,).

        The rows are those of :meth:`evaluate` (weight included) and the targets those of
        :meth:`velocity_target` or, with ``acceleration``, :meth:`acceleration_target` at
        velocity ``v`` (default: the robot's). Returns the task error (a fresh array). The
        default evaluates the task; built-in tasks override it to skip the intermediate
        arrays.
        """
        terms = self.evaluate(robot)
        self.write_terms(terms, J, b, acceleration=acceleration, v=robot.v if v is None else v)
        return terms.error

    def write_terms(
        self, terms: TaskTerms, J: Array, b: Array, *, acceleration: bool, v: Array
    ) -> None:
        """Write evaluated terms into ``J`` and their targets into ``b`` (see :meth:`fill`)."""
        J[...] = terms.jacobian
        b[...] = self.acceleration_target(terms, v) if acceleration else self.velocity_target(terms)

    def _fill_rows(
        self,
        e: Array,
        Jt: Array,
        drift: Array | None,
        J: Array,
        b: Array,
        acceleration: bool,
        v: Array,
    ) -> Array:
        """:meth:`fill` for terms computed by a built-in task (unweighted, no feed-forward).

        The same arithmetic as :meth:`evaluate` and the targets, with no zero arrays.
        """
        m = e.shape[0]
        ffv, ffa = self._ff_velocity, self._ff_acceleration
        vref = None if ffv is None else self.feedforward_rows(ffv, m)
        w = self.weight
        if w != 1.0:
            e = w * e
            J[...] = Jt
            J *= w
            if vref is not None:
                vref = w * vref
        else:
            J[...] = Jt
        kp = self.kp
        if not acceleration:
            if kp.ndim == 0:
                k = float(kp)
                if vref is None:
                    np.multiply(e, k, out=b)
                else:
                    np.add(vref, k * e, out=b)
            else:
                g = self.row_gain(kp, m)
                b[...] = g * e if vref is None else vref + g * e
            return e
        if drift is None:  # pragma: no cover - built-in tasks pass their drift here
            raise TaskprioError(f"task {self.name!r}: no drift for an acceleration target")
        aref = None if ffa is None else self.feedforward_rows(ffa, m)
        if w != 1.0:
            drift = w * drift
            if aref is not None:
                aref = w * aref
        xdot = J @ v
        kd = self.row_gain(self.kd, m)
        dv = -xdot if vref is None else vref - xdot
        out = kd * dv
        if aref is not None:
            out = aref + out
        b[...] = out + self.row_gain(kp, m) * e - drift
        return e

    def row_gain(self, gain: Array, m: int) -> Array | float:
        """A gain (scalar, or one per row) for the task's m rows; raises for a wrong length."""
        if gain.ndim == 0:
            return float(gain)
        if gain.shape != (m,):
            raise TaskprioError(f"task {self.name!r}: gain has shape {gain.shape}, expected ({m},)")
        return gain

    def velocity_target(self, terms: TaskTerms) -> Array:
        r""":math:`\dot x^* = \dot x_d + K_p e`."""
        return terms.velocity_ref + self.row_gain(self.kp, terms.dim) * terms.error

    def acceleration_target(self, terms: TaskTerms, v: Array) -> Array:
        r""":math:`a = \ddot x_d + K_d(\dot x_d - J v) + K_p e - \dot J v`."""
        m = terms.dim
        xdot = terms.jacobian @ v
        return (
            terms.acceleration_ref
            + self.row_gain(self.kd, m) * (terms.velocity_ref - xdot)
            + self.row_gain(self.kp, m) * terms.error
            - terms.drift
        )

    def within(
        self,
        lower: ArrayLike | None = None,
        upper: ArrayLike | None = None,
        *,
        gain: ArrayLike | None = None,
    ) -> Bounded:
        r"""This task's output kept within bounds instead of driven to its target.

        ``task.within(lower, upper)`` is :class:`taskprio.tasks.Bounded` (task, lower=lower,
        upper=upper): the bound task :math:`y_{lo} \le y \le y_{hi}` on :math:`y = -e`
        (the value measured from the target), for a stack level.

        Args:
            lower: lower bound per row or for all rows (None or ``-inf``: none).
            upper: upper bound (None or ``inf``: none).
            gain: the approach rate [1/s] (default
                :data:`taskprio.tasks.bounded.DEFAULT_BOUND_GAIN`).
        """
        from taskprio.tasks.bounded import DEFAULT_BOUND_GAIN, Bounded

        return Bounded(
            self, lower=lower, upper=upper, gain=DEFAULT_BOUND_GAIN if gain is None else gain
        )

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r})"


def axis_mask(mask: ArrayLike | None, size: int, name: str) -> NDArray[np.intp]:
    """Indices of the selected rows of a ``size``-row task (mask of 0/1 or booleans)."""
    if mask is None:
        return np.arange(size)
    m = np.asarray(mask)
    if m.shape != (size,):
        raise TaskprioError(f"{name}: mask must have {size} entries, got shape {m.shape}")
    idx = np.flatnonzero(m.astype(bool))
    if idx.size == 0:
        raise TaskprioError(f"{name}: mask selects no axis")
    return idx
