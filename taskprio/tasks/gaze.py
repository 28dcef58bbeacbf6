r"""Gaze: point an axis of a head or camera frame at a point of the world.

**Frames and quantities.** Frame H (a head or camera link) has origin :math:`o` and rotation
:math:`R` (world_R_H); :math:`a` is the pointing axis in H's coordinates (the optical axis),
:math:`b_1, b_2` complete it to an orthonormal basis of H, :math:`B = [b_1\ b_2]` (3 x 2).
The target :math:`p_t` is a point in the world [m]. The target seen from H, in H's coordinates,
is

.. math::
    r = R^T (p_t - o), \qquad \hat r = r / \|r\|,

and the task coordinates are the components of the unit direction perpendicular to the axis,
:math:`x = B^T \hat r \in \mathbb{R}^2` (the sines of the two pointing angles): :math:`x = 0`
when the axis points at the target (and at the antipode, :math:`a^T \hat r = -1`, an unstable
equilibrium of the controlled motion). The error is :math:`e = x_d - x = -B^T \hat r`
(dimensionless; :math:`x_d = 0`).

**Jacobian.** With H's body twist :math:`(v_H, \omega_H)` in H's axes (Pinocchio's ``LOCAL``
Jacobian :math:`[J_v; J_\omega]`), :math:`\dot r = -\omega_H \times r - v_H`, i.e.
:math:`\dot r = G v` with :math:`G = -J_v + [r]_\times J_\omega`, and

.. math::
    \dot x = B^T \frac{(I - \hat r \hat r^T)}{\|r\|} G\, v .

**Drift** (:math:`\dot J v` at :math:`\ddot q = 0`). With H's body acceleration at zero joint
acceleration :math:`(a_H, \alpha_H)` (the ``LOCAL`` frame drift),
:math:`\ddot r = -\alpha_H \times r - \omega_H \times \dot r - a_H`; with
:math:`\rho = \|r\|`, :math:`\dot{\hat r} = (I - \hat r \hat r^T)\dot r / \rho`,

.. math::
    \ddot x = B^T \Bigl[\frac{(I - \hat r \hat r^T)\ddot r}{\rho}
      - \frac{2 (\hat r^T \dot r)\,\dot{\hat r} + (\dot{\hat r}^T \dot r)\,\hat r}{\rho}\Bigr].

A feed-forward (:meth:`~taskprio.tasks.Task.set_target` ``velocity``/``acceleration``) is in
the task coordinates (2 entries); a moving target point is followed through :meth:`follow`
with zero feed-forward.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_vector
from taskprio.errors import TaskprioError
from taskprio.robot import Robot
from taskprio.tasks.base import Task

__all__ = ["GazeTask"]

Array = NDArray[np.float64]

#: Smallest distance [m] between the frame origin and the target: closer, the pointing
#: direction is undefined.
MIN_TARGET_DISTANCE = 1e-3

_TARGET_TOO_CLOSE = "task {name!r}: the target is {dist:.2e} m from frame {frame!r} (< {min} m)"


def _skew(a: Array) -> Array:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def _perpendicular_basis(axis: Array) -> Array:
    """Two unit vectors (3, 2) completing ``axis`` to a right-handed orthonormal basis."""
    helper = np.eye(3)[int(np.argmin(np.abs(axis)))]
    b1 = np.cross(axis, helper)
    b1 /= np.linalg.norm(b1)
    b2 = np.cross(axis, b1)
    return np.column_stack([b1, b2])


class GazeTask(Task):
    r"""Point axis ``axis`` of frame ``frame`` at a world point (2 rows, module docstring).

    Args:
        name: task name.
        frame: the head or camera frame H.
        target: the world point to look at [m], (3,).
        axis: the pointing axis in H's coordinates (normalized; default +x, the forward axis
            of Talos' ``rgbd_link`` and G1's ``d435_link``). For an optical frame (z forward)
            pass ``(0, 0, 1)``.
        **gains: ``kp``, ``kd``, ``weight`` of :class:`~taskprio.tasks.Task` (gains in
            [1/s^2], [1/s] at the acceleration level; the error is dimensionless).

    Raises:
        TaskprioError: a zero axis, a target that is not 3 finite numbers; at evaluation, a
            target closer than :data:`MIN_TARGET_DISTANCE` to the frame origin.
    """

    def __init__(
        self,
        name: str,
        frame: str,
        target: ArrayLike,
        *,
        axis: ArrayLike = (1.0, 0.0, 0.0),
        **gains: float,
    ) -> None:
        super().__init__(name, **gains)
        self.frame = frame
        a = as_vector(axis, f"task {name!r} axis", size=3)
        norm = float(np.linalg.norm(a))
        if norm < 1e-12:
            raise TaskprioError(f"task {name!r}: axis must be nonzero")
        self.axis = a / norm
        #: (3, 2) the perpendicular axes b_1, b_2 in H's coordinates.
        self.basis = _perpendicular_basis(self.axis)
        self._set_value(target)

    def _set_value(self, target: ArrayLike) -> None:
        self.target = as_vector(target, f"task {self.name!r} target", size=3).copy()

    def check(self, robot: Robot) -> None:
        """Raise if the frame is unknown for ``robot``."""
        robot.frame_id(self.frame)

    def target_in_frame(self, robot: Robot) -> Array:
        """:math:`r = R^T (p_t - o)`, the target in H's coordinates [m], (3,)."""
        T = robot.data.oMf[robot.frame_id(self.frame)]
        return np.asarray(T.rotation.T @ (self.target - T.translation))

    def pointing_angle(self, robot: Robot) -> float:
        """Angle [rad] between the axis and the direction to the target (0: on target)."""
        r = self.target_in_frame(robot)
        c = float(self.axis @ r) / max(float(np.linalg.norm(r)), np.finfo(float).tiny)
        return float(np.arccos(np.clip(c, -1.0, 1.0)))

    def compute(self, robot: Robot) -> tuple[Array, Array, Array]:
        """Return (gaze error (2,), Jacobian (2, nv), drift (2,)) along the basis normal to axis."""
        r = self.target_in_frame(robot)
        rho = float(np.linalg.norm(r))
        if rho < MIN_TARGET_DISTANCE:
            raise TaskprioError(
                _TARGET_TOO_CLOSE.format(
                    name=self.name, dist=rho, frame=self.frame, min=MIN_TARGET_DISTANCE
                )
            )
        rh = r / rho
        J = robot.frame_jacobian(self.frame, "local")
        G = -J[:3] + _skew(r) @ J[3:]
        P = np.eye(3) - np.outer(rh, rh)
        Bt = self.basis.T
        jac = (Bt @ P / rho) @ G
        # Drift: the second derivative of x at zero joint acceleration.
        twist = J @ robot.v
        acc = robot.frame_drift(self.frame, "local")
        rdot = -np.cross(twist[3:], r) - twist[:3]
        rddot = -np.cross(acc[3:], r) - np.cross(twist[3:], rdot) - acc[:3]
        rh_dot = P @ rdot / rho
        drift = Bt @ ((P @ rddot) - 2.0 * (rh @ rdot) * rh_dot - (rh_dot @ rdot) * rh) / rho
        return -(Bt @ rh), jac, drift
