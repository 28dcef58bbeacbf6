r"""Hard joint limits as rows of inequalities for :func:`taskprio.hierarchy.hqp.resolve_hqp`.

Each class returns, at the robot's cached state (the last :meth:`taskprio.Robot.update`),
``bounds(robot, dt=...) -> (J, lower, upper)`` with J of shape (m, nv): a level
:math:`\text{lower} \le J x \le \text{upper}` ready for
``Level(J, lower, upper)``. The unknown x is the joint velocity :math:`v` [rad/s, m/s] for
the velocity-level limits and the joint acceleration :math:`\dot v` [rad/s^2] for
:class:`TorqueLimits`. One row per limited velocity coordinate of a 1-DoF joint (the free
flyer and joints without finite limits get none); rows are in the order of the velocity
vector and their count never changes, so a QP's structure repeats from tick to tick.

Formulas (the velocity-level forms of pink and mink, with :math:`\Delta q = v\,dt`):

- :class:`JointPositionLimits` (pink's ``ConfigurationLimit``, mink's ``ConfigurationLimit``;
  the gain of Kanoun 2012):
  :math:`\gamma (q_{min} - q) / dt \le v \le \gamma (q_{max} - q) / dt`, :math:`0 < \gamma
  \le 1`. After one step of length dt, :math:`q + v\,dt` lies between
  :math:`q + \gamma(q_{min} - q)` and :math:`q + \gamma(q_{max} - q)`, so a joint inside its
  range stays inside and covers at most the fraction :math:`\gamma` of its distance to a
  limit per step (geometric approach, never a jump onto the limit).
- :class:`JointVelocityLimits` (pink's/mink's ``VelocityLimit``):
  :math:`-v_{max} \le v \le v_{max}`.
- :class:`JointAccelerationLimits`: the velocity one step of acceleration
  :math:`|\dot v| \le a_{max}` can reach from the current velocity :math:`v_0`:
  :math:`v_0 - a_{max}\,dt \le v \le v_0 + a_{max}\,dt`.
- :class:`TorqueLimits` (torque level, x = :math:`\dot v`): the inverse dynamics without
  contact forces, :math:`\tau = M(q)\dot v + h(q, v)`, within :math:`|\tau| \le \tau_{max}`:
  :math:`-\tau_{max} - h \le M_a \dot v \le \tau_{max} - h` on the rows a of the limited
  joints (with contacts add :math:`-J_c^T f` to h yourself).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import positive
from taskprio.errors import TaskprioError
from taskprio.robot import Robot

Array = NDArray[np.float64]
IndexArray = NDArray[np.intp]

#: Default fraction of the distance to a position limit a joint may cover in one step:
#: pink's default (mink uses 0.95); smaller is safer and slower near the limit.
DEFAULT_POSITION_GAIN = 0.5


def _one_dof_joints(robot: Robot) -> tuple[IndexArray, IndexArray]:
    """(q index, v index) of every 1-DoF joint with one configuration coordinate."""
    pairs = [
        (int(j.idx_q), int(j.idx_v)) for j in robot.model.joints[1:] if j.nq == 1 and j.nv == 1
    ]
    q_idx = np.array([q for q, _ in pairs], dtype=np.intp)
    v_idx = np.array([v for _, v in pairs], dtype=np.intp)
    return q_idx, v_idx


def _selection(v_idx: IndexArray, nv: int) -> Array:
    """The rows of the identity at the given velocity indices, shape (len(v_idx), nv)."""
    S = np.zeros((v_idx.size, nv))
    S[np.arange(v_idx.size), v_idx] = 1.0
    return S


def _per_joint(
    robot: Robot, given: ArrayLike | None, default: Array | None, what: str
) -> tuple[IndexArray, Array]:
    """Velocity indices of the 1-DoF joints with a finite limit, and those limits.

    ``given`` overrides ``default``: a scalar for every joint or shape (nv,), ``inf`` for none.
    """
    if given is None:
        if default is None:
            raise TaskprioError(f"{what} must be given")
        values = default
    else:
        raw = np.asarray(given, dtype=np.float64)
        values = np.full(robot.nv, float(raw)) if raw.ndim == 0 else raw.reshape(-1)
        if values.shape != (robot.nv,):
            raise TaskprioError(f"{what} must be a scalar or have nv = {robot.nv} entries")
    if np.any(np.isnan(values)) or np.any(values <= 0.0):
        raise TaskprioError(f"{what} must be > 0 (inf for none)")
    _, v_idx = _one_dof_joints(robot)
    rows = v_idx[np.isfinite(values[v_idx])]
    return rows, np.array(values[rows], dtype=np.float64)


def _frozen(a: NDArray[Any]) -> NDArray[Any]:
    """``a`` made read-only (an attribute the rows are built from, fixed at construction)."""
    a.flags.writeable = False
    return a


def _time_step(dt: float) -> float:
    return positive(dt, "dt")


class JointPositionLimits:
    r"""Joint position limits as velocity bounds (see the module docstring).

    Args:
        robot: the robot whose finite position limits are guarded (1-DoF joints).
        gain: :math:`\gamma \in (0, 1]`, the fraction of the distance to a limit one step may
            cover.

    Attributes:
        v_indices: velocity index of each row.
        q_indices: configuration index of each row (read-only).
        q_min: lower position limit of each row [rad or m] (read-only).
        q_max: upper position limit of each row [rad or m] (read-only).
        gain: :math:`\gamma`, read at every :meth:`bounds` call.
    """

    def __init__(self, robot: Robot, *, gain: float = DEFAULT_POSITION_GAIN) -> None:
        if not 0.0 < gain <= 1.0:
            raise TaskprioError(f"JointPositionLimits gain must be in (0, 1], got {gain!r}")
        self.gain = float(gain)
        lo, hi = robot.position_limits
        q_idx, v_idx = _one_dof_joints(robot)
        finite = np.isfinite(lo[q_idx]) & np.isfinite(hi[q_idx])
        self.q_indices = _frozen(q_idx[finite])
        self.v_indices = v_idx[finite]
        self.q_min = _frozen(lo[self.q_indices])
        self.q_max = _frozen(hi[self.q_indices])
        self._J = _frozen(_selection(self.v_indices, robot.nv))

    def bounds(self, robot: Robot, *, dt: float) -> tuple[Array, Array, Array]:
        r"""Rows :math:`\gamma (q_{min} - q)/dt \le v_i \le \gamma (q_{max} - q)/dt` [rad/s].

        Args:
            robot: the robot, at its cached configuration q.
            dt: the control period [s] (> 0).

        Returns:
            (J, lower, upper): J the constant selection rows (read-only, the same array at
            every call), fresh bounds.
        """
        step = _time_step(dt)
        q = robot.q[self.q_indices]
        scale = self.gain / step
        return self._J, scale * (self.q_min - q), scale * (self.q_max - q)


class JointVelocityLimits:
    r"""Joint speed limits :math:`-v_{max} \le v \le v_{max}` [rad/s, m/s].

    Args:
        robot: the robot (its finite ``velocity_limits`` are used).
        limits: optional speeds overriding the model's, a scalar or shape (nv,) (``inf`` for
            none).

    Attributes:
        v_indices: velocity index of each row.
        v_max: the speed limit of each row [rad/s, m/s] (read-only).
    """

    def __init__(self, robot: Robot, *, limits: ArrayLike | None = None) -> None:
        self.v_indices, v_max = _per_joint(robot, limits, robot.velocity_limits, "velocity limits")
        self.v_max = _frozen(v_max)
        self._J = _frozen(_selection(self.v_indices, robot.nv))

    def bounds(self, robot: Robot, *, dt: float) -> tuple[Array, Array, Array]:
        r"""Rows :math:`-v_{max} \le v_i \le v_{max}`; dt (> 0) is checked, not used.

        Returns:
            (J, lower, upper): J the constant selection rows (read-only, the same array at
            every call), fresh bounds.
        """
        _time_step(dt)
        return self._J, -self.v_max, self.v_max.copy()


class JointAccelerationLimits:
    r"""Joint acceleration limits at velocity level.

    :math:`v_0 - a_{max}\,dt \le v \le v_0 + a_{max}\,dt`.

    Args:
        robot: the robot.
        limits: :math:`a_{max}` [rad/s^2, m/s^2], a scalar for every 1-DoF joint or shape
            (nv,) (``inf`` for none). Pinocchio models carry no acceleration limits.

    Attributes:
        v_indices: velocity index of each row.
        a_max: the acceleration limit of each row [rad/s^2, m/s^2] (read-only).
    """

    def __init__(self, robot: Robot, limits: ArrayLike) -> None:
        self.v_indices, a_max = _per_joint(robot, limits, None, "acceleration limits")
        self.a_max = _frozen(a_max)
        self._J = _frozen(_selection(self.v_indices, robot.nv))

    def bounds(self, robot: Robot, *, dt: float) -> tuple[Array, Array, Array]:
        r"""Rows :math:`v_0 - a_{max} dt \le v_i \le v_0 + a_{max} dt` at the cached velocity.

        Returns:
            (J, lower, upper): J the constant selection rows (read-only, the same array at
            every call), fresh bounds.
        """
        step = _time_step(dt)
        v0 = robot.v[self.v_indices]
        reach = self.a_max * step
        return self._J, v0 - reach, v0 + reach


class TorqueLimits:
    r"""Joint torque limits at torque level, on x = :math:`\dot v` [rad/s^2].

    :math:`-\tau_{max} - h \le M_a \dot v \le \tau_{max} - h`, rows a of the joints with a
    finite limit; M and h are the robot's cached mass matrix and nonlinear effects
    (Coriolis, centrifugal, gravity) at (q, v). The joint torques of a solution are
    :math:`\tau = M \dot v + h`.

    Args:
        robot: the robot (its finite ``torque_limits`` are used).
        limits: optional limits overriding the model's, a scalar or shape (nv,) (``inf`` for
            none).

    Attributes:
        v_indices: velocity index (row of M) of each row.
        variable: ``"acceleration"``: the rows are on :math:`\dot v` (a
            :class:`~taskprio.Stack` uses them at acceleration and torque level only).
    """

    variable = "acceleration"

    def __init__(self, robot: Robot, *, limits: ArrayLike | None = None) -> None:
        self.v_indices, self._tmax = _per_joint(robot, limits, robot.torque_limits, "torque limits")

    def bounds(self, robot: Robot, *, dt: float) -> tuple[Array, Array, Array]:
        r"""Rows :math:`-\tau_{max} - h_a \le M_a \dot v \le \tau_{max} - h_a` [N m].

        Args:
            robot: the robot at its cached (q, v).
            dt: the control period [s] (> 0), checked only: torque bounds hold at each
                instant.
        """
        _time_step(dt)
        rows = self.v_indices
        M = robot.mass_matrix
        h = robot.nonlinear_effects[rows]
        return np.array(M[rows]), -self._tmax - h, self._tmax - h
