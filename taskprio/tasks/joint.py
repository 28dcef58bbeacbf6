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
        self._set_value(target)

    def _set_value(self, target: ArrayLike) -> None:
        self.target = as_vector(target, f"task {self.name!r} target", size=3).copy()

    def _feedforward(self, full: Array | None, m: int) -> Array:
        if full is None:
            return np.zeros(m)
        return full if full.shape[0] == m else full[self._rows]

    def compute(self, robot: Robot) -> tuple[Array, Array, Array]:
        r = self._rows
        return (self.target - robot.com)[r], robot.com_jacobian[r], robot.com_drift[r]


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

    def _set_value(self, target: ArrayLike) -> None:
        self.target = as_vector(target, f"task {self.name!r} target").copy()

    def compute(self, robot: Robot) -> tuple[Array, Array, Array]:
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
        J = np.zeros((robot.nv - iv, robot.nv))
        J[:, iv:] = np.eye(robot.nv - iv)
        return e, J, np.zeros(robot.nv - iv)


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
        self._set_value(target)

    def _set_value(self, target: ArrayLike) -> None:
        self.target = as_vector(target, f"task {self.name!r} target", size=1).copy()

    def check(self, robot: Robot) -> None:
        """Raise if the joint is unknown or not 1-DoF."""
        robot.joint_v_index(self.joint)
        robot.joint_q_index(self.joint)

    def compute(self, robot: Robot) -> tuple[Array, Array, Array]:
        iv, iq = robot.joint_v_index(self.joint), robot.joint_q_index(self.joint)
        J = np.zeros((1, robot.nv))
        J[0, iv] = 1.0
        return self.target - robot.q[iq], J, np.zeros(1)


class JointLimitTask(Task):
    r"""Set-based joint limits (Moe et al. 2016); see the module docstring.

    Args:
        name: task name.
        robot: the robot whose finite position limits are guarded.
        band: width of the safety band inside each limit [rad or m] (> 0); a joint whose
            range is shorter than four bands gets a quarter of its range.
        kp: gain driving an active joint back to the band edge [1/s].
    """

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
        """Velocity indices of the guarded joints."""
        return self._v_index.copy()

    def compute(self, robot: Robot) -> tuple[Array, Array, Array]:
        rows = np.flatnonzero(self._active)
        q = robot.q[self._q_index[rows]]
        upper = q >= self._upper[rows]
        edge = np.where(upper, self._upper[rows], self._lower[rows])
        J = np.zeros((rows.size, self._nv))
        J[np.arange(rows.size), self._v_index[rows]] = 1.0
        return edge - q, J, np.zeros(rows.size)
