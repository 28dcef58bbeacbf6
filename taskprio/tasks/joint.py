r"""Joint-space tasks: centre of mass, posture, a single joint, and set-based joint limits.

The set-based joint-limit task follows Moe, Antonelli, Teel, Pettersen and Schrimpf (2016):
joint i is a candidate when it is inside the safety band at its limit,
:math:`q_i > q_{max,i} - b` (or :math:`q_i < q_{min,i} + b`). A candidate row becomes an
equality task only when the solution without it would move the joint further out than
allowed; when active it drives the joint to the band edge,
:math:`\dot q_i^* = K_p (q_{max,i} - b - q_i) \le 0`, so it never leaves the band by more than
one step's motion, and otherwise it takes no degree of freedom.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_vector, positive
from taskprio.errors import TaskprioError
from taskprio.robot import Robot
from taskprio.tasks.base import Task, axis_mask

Array = NDArray[np.float64]


class ComTask(Task):
    """Centre of mass in the world [m] (3 rows before masking).

    Args:
        name: task name.
        target: desired CoM position in the world [m].
        mask: 3 booleans selecting world axes (e.g. (1, 1, 0) for balance over the feet).
    """

    def __init__(
        self,
        name: str,
        target: ArrayLike = (0.0, 0.0, 0.0),
        *,
        mask: ArrayLike | None = None,
        **gains: float,
    ) -> None:
        super().__init__(name, **gains)
        self._rows = axis_mask(mask, 3, f"task {name!r}")
        self._full = self._rows.size == 3
        self._set_value(target)

    def _set_value(self, target: ArrayLike) -> None:
        self.target = as_vector(target, f"task {self.name!r} target", size=3).copy()

    @property
    def selected_rows(self) -> NDArray[np.intp]:
        """The indices of the CoM coordinates kept by the mask (a copy)."""
        return self._rows.copy()

    def feedforward_rows(self, full: Array | None, m: int) -> Array:
        """Feed-forward ``full`` (3,) reduced to the mask's m rows (zeros if None)."""
        if full is None:
            return np.zeros(m)
        return full if full.shape[0] == m else full[self._rows]

    def compute(self, robot: Robot) -> tuple[Array, Array, Array]:
        """Return (CoM error [m], CoM Jacobian (m, nv), CoM drift) in world axes, masked."""
        r = self._rows
        return (self.target - robot.com)[r], robot.com_jacobian[r], robot.com_drift[r]

    def fill_size(self, robot: Robot) -> int | None:
        """Rows :meth:`fill` writes: the mask's row count (None for a subclass)."""
        return int(self._rows.size) if type(self) is ComTask else None

    def fill(
        self, robot: Robot, J: Array, b: Array, *, acceleration: bool, v: Array | None = None
    ) -> Array:
        """Write the CoM rows into ``J`` and targets into ``b`` as :meth:`Task.fill` does."""
        if type(self) is not ComTask:
            return super().fill(robot, J, b, acceleration=acceleration, v=v)
        vv = robot.v if v is None else v
        if self._full:
            e = self.target - robot.com
            drift = robot.com_drift if acceleration else None
            return self._fill_rows(e, robot.com_jacobian, drift, J, b, acceleration, vv)
        r = self._rows
        drift = robot.com_drift[r] if acceleration else None
        e = (self.target - robot.com)[r]
        return self._fill_rows(e, robot.com_jacobian[r], drift, J, b, acceleration, vv)


_ZERO1 = np.zeros(1)
_ZERO1.flags.writeable = False


def _actuated_slices(robot: Robot) -> tuple[int, int]:
    """(first configuration index, first velocity index) of the joints after the base."""
    return (7, 6) if robot.floating_base else (0, 0)


class PostureTask(Task):
    r"""Joint configuration (all joints after a floating base): :math:`e = q_d \ominus q`.

    Args:
        name: task name.
        target: desired configuration, full (nq) or joints only (nq - 7 for a floating base).
    """

    def __init__(self, name: str, target: ArrayLike, **gains: float) -> None:
        super().__init__(name, **gains)
        self._set_value(target)
        #: (model, nv, iv, the constant Jacobian (nv - iv, nv), zero drift) of the last robot.
        self._const: tuple[object, int, int, Array, Array] | None = None
        self._written: tuple[Array, float] | None = None

    def _constant(self, robot: Robot) -> tuple[int, Array, Array]:
        c = self._const
        if c is not None and c[0] is robot.model and c[1] == robot.nv:
            return c[2], c[3], c[4]
        _, iv = _actuated_slices(robot)
        nv = robot.nv
        J = np.zeros((nv - iv, nv))
        J[:, iv:] = np.eye(nv - iv)
        J.flags.writeable = False
        drift = np.zeros(nv - iv)
        drift.flags.writeable = False
        self._const = (robot.model, nv, iv, J, drift)
        return iv, J, drift

    def _error(self, robot: Robot, iv: int) -> Array:
        iq = 7 if robot.floating_base else 0
        q = robot._q
        target = self.target
        if target.size == robot.nq - iq and iq:
            qd = q.copy()
            qd[iq:] = target
        elif target.size != robot.nq:
            raise TaskprioError(
                f"task {self.name!r}: target has {target.size} entries, robot has nq = "
                f"{robot.nq} ({robot.nq - iq} joint coordinates)"
            )
        else:
            qd = target
            robot.check_configuration(qd, "q1")
        d = pin.difference(robot.model, q, qd)
        return np.array(d[iv:]) if iv else np.asarray(d)

    def fill_size(self, robot: Robot) -> int | None:
        """Rows :meth:`fill` writes: nv minus the floating base's 6 (None for a subclass)."""
        if type(self) is not PostureTask:
            return None
        return robot.nv - (6 if robot.floating_base else 0)

    def fill(
        self, robot: Robot, J: Array, b: Array, *, acceleration: bool, v: Array | None = None
    ) -> Array:
        """Write the posture rows into ``J`` and targets into ``b`` as :meth:`Task.fill` does."""
        if type(self) is not PostureTask:
            return super().fill(robot, J, b, acceleration=acceleration, v=v)
        iv, Jc, drift = self._constant(robot)
        e = self._error(robot, iv)
        w = self.weight
        # The Jacobian is constant: write it only when the buffer or the weight changed.
        done = self._written
        if done is not None and done[0] is J and done[1] == w and not acceleration:
            if self._ff_velocity is None and self.kp.ndim == 0 and w == 1.0:
                np.multiply(e, float(self.kp), out=b)
                return e
        vv = robot.v if v is None else v
        out = self._fill_rows(e, Jc, drift if acceleration else None, J, b, acceleration, vv)
        self._written = (J, w)
        return out

    def _set_value(self, target: ArrayLike) -> None:
        self.target = as_vector(target, f"task {self.name!r} target").copy()

    def compute(self, robot: Robot) -> tuple[Array, Array, Array]:
        """Return (q_d minus q on the configuration manifold, selection Jacobian, zero drift)."""
        iq, iv = _actuated_slices(robot)
        q = robot.q
        if self.target.size == robot.nq:
            qd = self.target
        elif self.target.size == robot.nq - iq:
            qd = q.copy()
            qd[iq:] = self.target
        else:
            raise TaskprioError(
                f"task {self.name!r}: target has {self.target.size} entries, robot has nq = "
                f"{robot.nq} ({robot.nq - iq} joint coordinates)"
            )
        e = robot.difference(q, qd)[iv:]
        _, Jc, _ = self._constant(robot)
        return e, Jc.copy(), np.zeros(robot.nv - iv)


class JointTask(Task):
    """One 1-DoF joint's position [rad or m].

    Args:
        name: task name.
        joint: joint name.
        target: desired position.
    """

    def __init__(self, name: str, joint: str, target: float = 0.0, **gains: float) -> None:
        super().__init__(name, **gains)
        self.joint = joint
        self._idx: tuple[Robot, str, int, int, Array] | None = None
        self._set_value(target)

    def _set_value(self, target: ArrayLike) -> None:
        self.target = as_vector(target, f"task {self.name!r} target", size=1).copy()

    def check(self, robot: Robot) -> None:
        """Raise if the joint is unknown or not 1-DoF."""
        robot.joint_v_index(self.joint)
        robot.joint_q_index(self.joint)

    def _indices(self, robot: Robot) -> tuple[int, int, Array]:
        c = self._idx
        if c is not None and c[0] is robot and c[1] == self.joint:
            return c[2], c[3], c[4]
        iv, iq = robot.joint_v_index(self.joint), robot.joint_q_index(self.joint)
        J = np.zeros((1, robot.nv))
        J[0, iv] = 1.0
        J.flags.writeable = False
        self._idx = (robot, self.joint, iv, iq, J)
        return iv, iq, J

    def compute(self, robot: Robot) -> tuple[Array, Array, Array]:
        """Return (position error (1,) [rad or m], Jacobian (1, nv), zero drift (1,))."""
        _, iq, J = self._indices(robot)
        return self.target - robot.q[iq], J.copy(), np.zeros(1)

    def fill_size(self, robot: Robot) -> int | None:
        """Rows :meth:`fill` writes: 1 (None for a subclass)."""
        return 1 if type(self) is JointTask else None

    def fill(
        self, robot: Robot, J: Array, b: Array, *, acceleration: bool, v: Array | None = None
    ) -> Array:
        """Write the joint's row into ``J`` and its target into ``b`` as :meth:`Task.fill` does."""
        if type(self) is not JointTask:
            return super().fill(robot, J, b, acceleration=acceleration, v=v)
        _, iq, Jc = self._indices(robot)
        e = self.target - robot._q[iq]
        drift = _ZERO1 if acceleration else None
        return self._fill_rows(e, Jc, drift, J, b, acceleration, robot.v if v is None else v)


class JointLimitTask(Task):
    r"""Set-based joint limits (Moe et al. 2016); see the module docstring.

    Args:
        name: task name.
        robot: the robot whose finite position limits are guarded.
        band: width of the safety band inside each limit [rad or m] (> 0); a joint whose
            range is shorter than four bands gets a quarter of its range.
        kp: gain driving an active joint back to the band edge [1/s].
    """

    set_based = True

    def __init__(self, name: str, robot: Robot, *, band: float = 0.05, **gains: float) -> None:
        super().__init__(name, **gains)
        self.band = positive(band, f"task {name!r} band")
        lo, hi = robot.position_limits
        iq, _ = _actuated_slices(robot)
        idx = [
            (int(j.idx_q), int(j.idx_v))
            for j in robot.model.joints[1:]
            if j.nq == 1 and j.idx_q >= iq and np.isfinite(lo[j.idx_q]) and np.isfinite(hi[j.idx_q])
        ]
        self._q_index = np.array([i for i, _ in idx], dtype=int)
        self._v_index = np.array([i for _, i in idx], dtype=int)
        lo_g, hi_g = lo[self._q_index], hi[self._q_index]
        # A joint with a short range (a gripper finger) gets a quarter of its range as band.
        band_i = np.minimum(self.band, 0.25 * (hi_g - lo_g))
        self._lower = lo_g + band_i
        self._upper = hi_g - band_i
        for a in (self._lower, self._upper, self._q_index, self._v_index):
            a.flags.writeable = False
        self._nv = robot.nv
        self._active = np.zeros(len(idx), dtype=bool)

    def _set_value(self, target: ArrayLike) -> None:
        raise TaskprioError(f"task {self.name!r}: joint limits have no target to set")

    def candidates(self, robot: Robot) -> NDArray[np.bool_]:
        """Boolean per guarded joint: inside a safety band (may need to become active)."""
        q = robot.q[self._q_index]
        return (q >= self._upper) | (q <= self._lower)

    def outward(self, robot: Robot) -> Array:
        """Per guarded joint: +1 in the upper band, -1 in the lower band, 0 elsewhere."""
        q = robot.q[self._q_index]
        return np.where(q >= self._upper, 1.0, np.where(q <= self._lower, -1.0, 0.0))

    def set_active(self, active: ArrayLike) -> None:
        """Choose which guarded joints are active equality rows (used by the Stack)."""
        self._active = np.asarray(active, dtype=bool).copy()

    @property
    def active(self) -> NDArray[np.bool_]:
        """Boolean per guarded joint: currently an active row."""
        return self._active.copy()

    @property
    def guarded_v_indices(self) -> NDArray[np.intp]:
        """Velocity indices of the guarded joints (read-only)."""
        return self._v_index

    @property
    def guarded_q_indices(self) -> NDArray[np.intp]:
        """Configuration indices of the guarded joints (read-only)."""
        return self._q_index

    @property
    def lower_edges(self) -> Array:
        """Per guarded joint, the inner edge of its lower band [rad or m] (read-only)."""
        return self._lower

    @property
    def upper_edges(self) -> Array:
        """Per guarded joint, the inner edge of its upper band [rad or m] (read-only)."""
        return self._upper

    def fill_size(self, robot: Robot) -> int | None:
        """Rows :meth:`fill` writes: the number of active joints (None for a subclass)."""
        return int(np.count_nonzero(self._active)) if type(self) is JointLimitTask else None

    def fill(
        self, robot: Robot, J: Array, b: Array, *, acceleration: bool, v: Array | None = None
    ) -> Array:
        """Write the active joints' rows into ``J`` and targets into ``b`` (:meth:`Task.fill`)."""
        if type(self) is not JointLimitTask:
            return super().fill(robot, J, b, acceleration=acceleration, v=v)
        e, Jt, drift = self.compute(robot)
        return self._fill_rows(e, Jt, drift, J, b, acceleration, robot.v if v is None else v)

    def compute(self, robot: Robot) -> tuple[Array, Array, Array]:
        """Return (band edge minus q per active joint, selection Jacobian, zero drift)."""
        rows = np.flatnonzero(self._active)
        q = robot.q[self._q_index[rows]]
        upper = q >= self._upper[rows]
        edge = np.where(upper, self._upper[rows], self._lower[rows])
        J = np.zeros((rows.size, self._nv))
        J[np.arange(rows.size), self._v_index[rows]] = 1.0
        return edge - q, J, np.zeros(rows.size)
