r"""Vehicle tasks: attitude (roll and pitch), depth and heading of a floating base.

Angles are Fossen's zyx Euler angles of the frame's rotation,
:math:`R = R_z(\psi) R_y(\theta) R_x(\phi)` (NED world, FRD body): roll
:math:`\phi = \mathrm{atan2}(R_{32}, R_{33})`, pitch :math:`\theta = -\arcsin R_{31}`,
yaw (heading) :math:`\psi = \mathrm{atan2}(R_{21}, R_{11})`. Their rates follow from the
body angular velocity :math:`\omega` (Fossen 2011, Eq. 2.29):

.. math::
    \begin{bmatrix}\dot\phi\\ \dot\theta\\ \dot\psi\end{bmatrix} = T(\phi, \theta)\,\omega,
    \quad T = \begin{bmatrix} 1 & s_\phi t_\theta & c_\phi t_\theta \\ 0 & c_\phi & -s_\phi
    \\ 0 & s_\phi / c_\theta & c_\phi / c_\theta \end{bmatrix},

so a task's Jacobian is rows of :math:`T J_\omega` (:math:`J_\omega` the angular rows of the
LOCAL frame Jacobian) and its drift :math:`\dot T \omega + T \dot J_\omega v`. Singular at
:math:`\theta = \pm 90°`, far from the attitudes a vehicle holds. Depth is the world z of the
frame origin (z down) [m].
"""

from __future__ import annotations

import math
import weakref

import numpy as np
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_vector
from taskprio.robot import Robot
from taskprio.tasks.base import Task

__all__ = ["AttitudeTask", "DepthTask", "HeadingTask", "euler_zyx"]

Array = NDArray[np.float64]


def euler_zyx(rotation: ArrayLike) -> Array:
    """(roll, pitch, yaw) [rad] of a rotation world_R_body, zyx convention."""
    r = np.asarray(rotation, dtype=float)
    return np.array(
        [
            math.atan2(r[2, 1], r[2, 2]),
            -math.asin(max(-1.0, min(1.0, r[2, 0]))),
            math.atan2(r[1, 0], r[0, 0]),
        ]
    )


def _wrap(angle: Array) -> Array:
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


#: The last Euler terms per (robot, frame), keyed on the robot's state: the attitude and
#: heading tasks of one stack share them.
_EULER_MEMO: dict[
    tuple[int, str], tuple[weakref.ref[Robot], bytes, tuple[Array, Array, Array]]
] = {}


def _euler_rate_terms(robot: Robot, frame: str) -> tuple[Array, Array, Array]:
    """Euler angles, their Jacobian (3, nv) and drift (3,) for ``frame``.

    Memoized on the robot's (q, v), so that tasks on the same frame compute them once per
    state.
    """
    key = (id(robot), frame)
    state = robot.q.tobytes() + robot.v.tobytes()
    hit = _EULER_MEMO.get(key)
    # the weak reference guards against a new robot that reuses a collected one's id
    if hit is not None and hit[0]() is robot and hit[1] == state:
        angles, jac, drift = hit[2]
        return angles.copy(), jac.copy(), drift.copy()
    out = _euler_rate_terms_uncached(robot, frame)
    if len(_EULER_MEMO) > 64:
        _EULER_MEMO.clear()
    _EULER_MEMO[key] = (weakref.ref(robot), state, out)
    angles, jac, drift = out
    return angles.copy(), jac.copy(), drift.copy()


def _euler_rate_terms_uncached(robot: Robot, frame: str) -> tuple[Array, Array, Array]:
    """Euler angles, their Jacobian (3, nv) and drift (3,) for ``frame``."""
    phi, theta, psi = euler_zyx(robot.frame_rotation(frame))
    sp, cp = math.sin(phi), math.cos(phi)
    st, ct = math.sin(theta), math.cos(theta)
    tt = st / ct
    t_mat = np.array([[1.0, sp * tt, cp * tt], [0.0, cp, -sp], [0.0, sp / ct, cp / ct]])
    jac = robot.frame_jacobian(frame, "local")[3:]
    w = jac @ robot.v
    rates = t_mat @ w
    dphi, dtheta = rates[0], rates[1]
    d_phi = np.array([[0.0, cp * tt, -sp * tt], [0.0, -sp, -cp], [0.0, cp / ct, -sp / ct]])
    d_theta = np.array(
        [[0.0, sp / ct**2, cp / ct**2], [0.0, 0.0, 0.0], [0.0, sp * tt / ct, cp * tt / ct]]
    )
    t_dot = dphi * d_phi + dtheta * d_theta
    drift = t_dot @ w + t_mat @ robot.frame_drift(frame, "local")[3:]
    return np.array([phi, theta, psi]), t_mat @ jac, drift


class _EulerTask(Task):
    """Rows ``_rows`` of the ZYX Euler angles (roll, pitch, yaw) of a vehicle frame [rad].

    Errors are wrapped to (-pi, pi].
    """

    _rows = slice(0, 3)

    def __init__(self, name: str, frame: str, target: ArrayLike, **gains: float) -> None:
        super().__init__(name, **gains)
        self.frame = frame
        self._set_value(target)

    def _set_value(self, target: ArrayLike) -> None:
        size = len(range(3)[self._rows])
        self.target = as_vector(target, f"task {self.name!r} target", size=size).copy()

    def compute(self, robot: Robot) -> tuple[Array, Array, Array]:
        angles, jac, drift = _euler_rate_terms(robot, self.frame)
        r = self._rows
        return _wrap(self.target - angles[r]), jac[r], drift[r]


class AttitudeTask(_EulerTask):
    """Roll and pitch of a vehicle frame (2 rows) [rad]; level by default.

    Args:
        name: task name.
        frame: the vehicle body frame (e.g. ``base``).
        target: (roll, pitch) [rad].
        **gains: ``kp``, ``kd``, ``weight`` of :class:`taskprio.tasks.Task`.
    """

    _rows = slice(0, 2)

    def __init__(
        self, name: str, frame: str = "base", target: ArrayLike = (0.0, 0.0), **gains: float
    ) -> None:
        super().__init__(name, frame, target, **gains)


class HeadingTask(_EulerTask):
    """Heading (yaw) of a vehicle frame (1 row) [rad]; the error is wrapped to (-pi, pi].

    Args:
        name: task name.
        frame: the vehicle body frame.
        target: heading [rad] (0: north, pi/2: east).
    """

    _rows = slice(2, 3)

    def __init__(self, name: str, frame: str = "base", target: float = 0.0, **gains: float) -> None:
        super().__init__(name, frame, target, **gains)


class DepthTask(Task):
    """Depth of a frame origin: the world z (NED, down) [m] (1 row).

    Args:
        name: task name.
        frame: the frame whose depth is controlled.
        target: depth [m] (positive below the surface).
    """

    def __init__(self, name: str, frame: str = "base", target: float = 0.0, **gains: float) -> None:
        super().__init__(name, **gains)
        self.frame = frame
        self._set_value(target)

    def _set_value(self, target: ArrayLike) -> None:
        self.target = as_vector(target, f"task {self.name!r} target", size=1).copy()

    def compute(self, robot: Robot) -> tuple[Array, Array, Array]:
        """Return (depth error (1,) [m], Jacobian (1, nv), drift (1,)): world z, NED down."""
        z = robot.frame_position(self.frame)[2:]
        jac = robot.frame_jacobian(self.frame)[2:3]
        drift = robot.frame_drift(self.frame)[2:3]
        return self.target - z, jac, drift
