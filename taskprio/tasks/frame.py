r"""Tasks on frames: position, orientation, pose, and the pose of one frame relative to another.

Coordinates. The task equations are those of the frame's world-aligned twist
(``local_world_aligned``: linear velocity of the frame origin and angular velocity, both in
world axes), optionally rotated into the axes of ``axes``: ``"world"`` (default), ``"local"``
(the task frame's own axes) or the name of another frame. The rotation R is applied to the
error, the Jacobian rows, the drift and the feed-forward alike (it rotates the equation
:math:`J \ddot q = a`, so the instantaneous rotation needs no derivative term); the axis
``mask`` then selects rows in those axes.

Orientation error: :math:`e_R = \log_{SO(3)}(R_d R^T)`, the world-axes rotation vector that
takes R to :math:`R_d`; with :math:`\omega = K_p e_R` the frame follows the geodesic and the
error decays exactly as :math:`e^{-K_p t}` for a fixed target.
"""

from __future__ import annotations

import math
from typing import TypeGuard

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_matrix, as_vector
from taskprio.errors import TaskprioError
from taskprio.robot import Robot
from taskprio.tasks.base import Task, axis_mask

Array = NDArray[np.float64]
_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


def _jacobian(robot: Robot, fid: int) -> Array:
    """The frame's local-world-aligned Jacobian (6, nv) from the cached update."""
    jac = pin.getFrameJacobian(robot.model, robot.data, fid, _LWA)
    return jac if jac.ndim == 2 else jac.reshape(6, robot.nv)


#: Largest entry of :math:`|R^T R - I|` of a matrix accepted as a rotation.
ROTATION_TOL = 1e-6
#: The end of the message refusing a rotation target (after the argument's name).
ROTATION_REFUSED = "is not a rotation matrix (R^T R != I or det < 0)"


def _is_rotation(R: Array) -> bool:
    r"""Whether a finite 3 x 3 R has :math:`\max|R^T R - I| \le` ROTATION_TOL and det R >= 0.

    On Python floats: a per-tick target costs no NumPy call. The columns' dot products are
    the entries of :math:`R^T R`; det R is the triple product :math:`c_0 \cdot (c_1 \times
    c_2)` of the columns.
    """
    (a, b, c), (d, e, f), (g, h, i) = R.tolist()
    gram = (
        a * a + d * d + g * g - 1.0,
        b * b + e * e + h * h - 1.0,
        c * c + f * f + i * i - 1.0,
        a * b + d * e + g * h,
        a * c + d * f + g * i,
        b * c + e * f + h * i,
    )
    if max(abs(x) for x in gram) > ROTATION_TOL:
        return False
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    return det >= 0.0


def _float_matrix(value: object, shape: tuple[int, int]) -> TypeGuard[Array]:
    """Whether ``value`` is a float64 ndarray of ``shape`` with finite entries (no copy made).

    The per-tick case, checked without the general validation's conversions; anything else
    takes :func:`taskprio._validation.as_matrix`, which names what is wrong.
    """
    if not (type(value) is np.ndarray and value.dtype == np.float64 and value.shape == shape):
        return False
    flat = value.ravel()
    return math.isfinite(flat.dot(flat))  # NaN, inf (or overflow: then the full check)


def _as_rotation(value: ArrayLike, name: str) -> Array:
    """A copy of ``value`` as a rotation matrix, or a TaskprioError naming ``name``."""
    R = value if _float_matrix(value, (3, 3)) else as_matrix(value, name, cols=3)
    if R.shape != (3, 3):
        raise TaskprioError(f"{name} must be a 3 x 3 rotation matrix, got shape {R.shape}")
    if not _is_rotation(R):
        raise TaskprioError(f"{name} {ROTATION_REFUSED}")
    return np.array(R, dtype=float)


class _FrameTask(Task):
    """Shared machinery: frame lookup, axes rotation, masks."""

    _size = 6

    def __init__(
        self,
        name: str,
        frame: str,
        *,
        axes: str = "world",
        mask: ArrayLike | None = None,
        **gains: float,
    ) -> None:
        super().__init__(name, **gains)
        self.frame = frame
        self.axes = axes
        self._rows = axis_mask(mask, self._size, f"task {name!r}")
        self._full = self._rows.size == self._size
        self._id_cache: tuple[Robot, str, str, int, int] | None = None

    @property
    def selected_rows(self) -> NDArray[np.intp]:
        """The indices of the task's output kept by its mask (a copy)."""
        return self._rows.copy()

    def _ids(self, robot: Robot) -> tuple[int, int]:
        """(frame id, axes frame id or -1), resolved once per robot and names."""
        c = self._id_cache
        if c is not None and c[0] is robot and c[1] == self.frame and c[2] == self.axes:
            return c[3], c[4]
        fid = robot.frame_id(self.frame)
        aid = -1 if self.axes in ("world", "local") else robot.frame_id(self.axes)
        self._id_cache = (robot, self.frame, self.axes, fid, aid)
        return fid, aid

    def _axes_rotation(self, robot: Robot) -> Array | None:
        """R mapping world axes to task axes (None for the world)."""
        if self.axes == "world":
            return None
        fid, aid = self._ids(robot)
        return np.array(robot.data.oMf[fid if aid < 0 else aid].rotation).T

    def _terms(self, robot: Robot, drift: bool) -> tuple[Array, Array, Array | None]:
        """(error, Jacobian, drift or None) in task coordinates (masked rows)."""
        return self.compute(robot)

    def fill_size(self, robot: Robot) -> int | None:
        return int(self._rows.size) if type(self) in _FAST_TYPES else None

    def fill(
        self, robot: Robot, J: Array, b: Array, *, acceleration: bool, v: Array | None = None
    ) -> Array:
        if type(self) not in _FAST_TYPES:
            return super().fill(robot, J, b, acceleration=acceleration, v=v)
        e, Jt, drift = self._terms(robot, acceleration)
        return self._fill_rows(e, Jt, drift, J, b, acceleration, robot.v if v is None else v)

    def check(self, robot: Robot) -> None:
        """Raise if the frame names are unknown for ``robot``."""
        robot.frame_id(self.frame)
        if self.axes not in ("world", "local"):
            robot.frame_id(self.axes)

    def _finish(
        self, robot: Robot, e: Array, J: Array, drift: Array | None
    ) -> tuple[Array, Array, Array | None]:
        R = self._axes_rotation(robot)
        if R is not None:
            blocks = self._size // 3
            Rb = np.kron(np.eye(blocks), R)
            e, J = Rb @ e, Rb @ J
            drift = None if drift is None else Rb @ drift
        if self._full:
            return e, J, drift
        r = self._rows
        return e[r], J[r], None if drift is None else drift[r]

    def feedforward_rows(self, full: Array | None, m: int) -> Array:
        if full is None:
            return np.zeros(m)
        if full.shape[0] == m:
            return full
        if full.shape[0] != self._size:
            raise TaskprioError(
                f"task {self.name!r}: feed-forward must have {self._size} entries (or {m} "
                f"for the masked rows), got {full.shape[0]}"
            )
        return full[self._rows]


class PositionTask(_FrameTask):
    """Position of a frame's origin in the world [m].

    Args:
        name: task name.
        frame: frame whose origin is controlled.
        target: desired position in the world [m] (default: the origin at neutral is not
            assumed; call :meth:`set_target` before use).
        axes: axes of the task equations ("world", "local" or a frame name).
        mask: 3 booleans selecting rows in those axes.
    """

    _size = 3

    def __init__(
        self,
        name: str,
        frame: str,
        target: ArrayLike = (0.0, 0.0, 0.0),
        *,
        axes: str = "world",
        mask: ArrayLike | None = None,
        **gains: float,
    ) -> None:
        super().__init__(name, frame, axes=axes, mask=mask, **gains)
        self._set_value(target)

    def _set_value(self, target: ArrayLike) -> None:
        self.target = as_vector(target, f"task {self.name!r} target", size=3).copy()

    def compute(self, robot: Robot) -> tuple[Array, Array, Array]:
        """Return (position error [m], Jacobian (m, nv), drift) in the task axes, masked."""
        return self._terms(robot, True)  # type: ignore[return-value]

    def _terms(self, robot: Robot, drift: bool) -> tuple[Array, Array, Array | None]:
        fid, _ = self._ids(robot)
        J = _jacobian(robot, fid)[:3]
        p = robot.data.oMf[fid].translation
        d = robot.frame_drift_by_id(fid)[:3] if drift else None
        return self._finish(robot, self.target - p, J, d)


class OrientationTask(_FrameTask):
    """Orientation of a frame, error through the SO(3) log (world axes by default).

    Args:
        name: task name.
        frame: frame whose orientation is controlled.
        target: desired rotation world_R_frame (3 x 3).
        axes, mask: as for :class:`PositionTask`.
    """

    _size = 3

    def __init__(
        self,
        name: str,
        frame: str,
        target: ArrayLike | None = None,
        *,
        axes: str = "world",
        mask: ArrayLike | None = None,
        **gains: float,
    ) -> None:
        super().__init__(name, frame, axes=axes, mask=mask, **gains)
        self._set_value(np.eye(3) if target is None else target)

    def _set_value(self, target: ArrayLike) -> None:
        self.target = _as_rotation(target, f"task {self.name!r} target")

    def compute(self, robot: Robot) -> tuple[Array, Array, Array]:
        """Return (SO(3) log error [rad], Jacobian (m, nv), drift) in the task axes, masked."""
        return self._terms(robot, True)  # type: ignore[return-value]

    def _terms(self, robot: Robot, drift: bool) -> tuple[Array, Array, Array | None]:
        fid, _ = self._ids(robot)
        R = robot.data.oMf[fid].rotation
        e = np.asarray(pin.log3(self.target @ R.T))
        J = _jacobian(robot, fid)[3:]
        d = robot.frame_drift_by_id(fid)[3:] if drift else None
        return self._finish(robot, e, J, d)


class FrameTask(_FrameTask):
    """Pose of a frame: [position; orientation] (6 rows before masking).

    Args:
        name: task name.
        frame: controlled frame.
        target: desired placement as a ``pin.SE3`` or a 4 x 4 homogeneous matrix.
        axes, mask: as for :class:`PositionTask`, mask of 6 entries.
    """

    _size = 6

    def __init__(
        self,
        name: str,
        frame: str,
        target: pin.SE3 | ArrayLike | None = None,
        *,
        axes: str = "world",
        mask: ArrayLike | None = None,
        **gains: float,
    ) -> None:
        super().__init__(name, frame, axes=axes, mask=mask, **gains)
        self._set_value(pin.SE3.Identity() if target is None else target)

    def _set_value(self, target: pin.SE3 | ArrayLike) -> None:
        self.target_rotation, self.target_position = _parse_pose(target, self.name)

    def compute(self, robot: Robot) -> tuple[Array, Array, Array]:
        """Return ([position [m]; orientation [rad]] error, Jacobian, drift) in task axes."""
        return self._terms(robot, True)  # type: ignore[return-value]

    def _terms(self, robot: Robot, drift: bool) -> tuple[Array, Array, Array | None]:
        fid, _ = self._ids(robot)
        M = robot.data.oMf[fid]
        e = np.empty(6)
        np.subtract(self.target_position, M.translation, out=e[:3])
        e[3:] = pin.log3(self.target_rotation @ M.rotation.T)
        d = robot.frame_drift_by_id(fid) if drift else None
        return self._finish(robot, e, _jacobian(robot, fid), d)


def _parse_pose(target: pin.SE3 | ArrayLike, task: str) -> tuple[Array, Array]:
    """(rotation, position) of a pose target given as ``pin.SE3`` or a 4 x 4 matrix."""
    if isinstance(target, pin.SE3):
        T = np.asarray(target.homogeneous)
    elif _float_matrix(target, (4, 4)):
        T = target
    else:
        T = as_matrix(target, f"task {task!r} target", cols=4)
        if T.shape != (4, 4):
            raise TaskprioError(f"task {task!r} target must be 4 x 4 or a pin.SE3")
    # T is finite here (a pin.SE3 always is): only the rotation remains to be checked.
    if not _is_rotation(T[:3, :3]):
        raise TaskprioError(f"task {task!r} target rotation {ROTATION_REFUSED}")
    return np.array(T[:3, :3]), np.array(T[:3, 3])


def _skew(a: Array) -> Array:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


class RelativeFrameTask(_FrameTask):
    r"""Pose of frame ``frame`` relative to frame ``reference``, in the reference's axes.

    With :math:`p = R_a^T (p_b - p_a)` and :math:`R = R_a^T R_b` (a: reference, b: frame),
    the task velocity is :math:`[R_a^T(v_b - v_a) - \omega^a \times p;\;
    R_a^T(\omega_b - \omega_a)]`, :math:`\omega^a = R_a^T \omega_a`, and the drift follows by
    differentiating it once more at :math:`\ddot q = 0`. The orientation error is
    :math:`\log(R_d R^T)` in the reference's axes.

    Args:
        name: task name.
        frame: the controlled frame (b).
        reference: the frame it is measured from (a).
        target: desired relative placement (``pin.SE3`` or 4 x 4).
        mask: 6 booleans (rows in the reference's axes).
    """

    _size = 6

    def __init__(
        self,
        name: str,
        frame: str,
        reference: str,
        target: pin.SE3 | ArrayLike | None = None,
        *,
        mask: ArrayLike | None = None,
        **gains: float,
    ) -> None:
        super().__init__(name, frame, axes="world", mask=mask, **gains)
        self.reference = reference
        self._set_value(pin.SE3.Identity() if target is None else target)

    def _set_value(self, target: pin.SE3 | ArrayLike) -> None:
        self.target_rotation, self.target_position = _parse_pose(target, self.name)

    def check(self, robot: Robot) -> None:
        """Raise if ``frame`` or ``reference`` is an unknown frame name for ``robot``."""
        robot.frame_id(self.frame)
        robot.frame_id(self.reference)

    def compute(self, robot: Robot) -> tuple[Array, Array, Array]:
        """Return (relative pose error, Jacobian (m, nv), drift), reference axes."""
        a, b = (
            robot.data.oMf[robot.frame_id(self.reference)],
            robot.data.oMf[robot.frame_id(self.frame)],
        )
        Ra_T = a.rotation.T
        p = Ra_T @ (b.translation - a.translation)
        R = Ra_T @ b.rotation
        Ja, Jb = robot.frame_jacobian(self.reference), robot.frame_jacobian(self.frame)
        Va, Vb = Ja @ robot.v, Jb @ robot.v
        Aa, Ab = robot.frame_drift(self.reference), robot.frame_drift(self.frame)
        J = np.vstack(
            [Ra_T @ (Jb[:3] - Ja[:3]) + _skew(p) @ Ra_T @ Ja[3:], Ra_T @ (Jb[3:] - Ja[3:])]
        )
        wa = Ra_T @ Va[3:]
        dv, dw = Ra_T @ (Vb[:3] - Va[:3]), Ra_T @ (Vb[3:] - Va[3:])
        pdot = dv - np.cross(wa, p)
        alpha_a = Ra_T @ Aa[3:]
        drift = np.concatenate(
            [
                -np.cross(wa, dv)
                + Ra_T @ (Ab[:3] - Aa[:3])
                - np.cross(alpha_a, p)
                - np.cross(wa, pdot),
                -np.cross(wa, dw) + Ra_T @ (Ab[3:] - Aa[3:]),
            ]
        )
        e = np.concatenate([self.target_position - p, pin.log3(self.target_rotation @ R.T)])
        r = self._rows
        return e[r], J[r], drift[r]


_FAST_TYPES: frozenset[type] = frozenset(
    {PositionTask, OrientationTask, FrameTask, RelativeFrameTask}
)
