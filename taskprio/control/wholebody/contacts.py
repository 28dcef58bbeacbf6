r"""Contacts of a floating-base robot with the floor and their rows in the support Jacobian.

A 6-D flat-foot contact contributes the 6 rows of the frame Jacobian in
``local_world_aligned`` coordinates (linear velocity of the frame origin and angular velocity,
world axes; its force is then the wrench [force; moment about the frame origin], world axes,
[N; N m]); a point contact contributes 3 rows per point :math:`r_i` (frame coordinates),
:math:`J_{p_i} = J_v - [R r_i]_\times J_\omega`, with force [N] in world axes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from taskprio._validation import as_matrix, as_vector, positive
from taskprio.control.wholebody.polygon import convex_hull, polygon_margin
from taskprio.errors import TaskprioError, UnknownNameError
from taskprio.robot import Robot

__all__ = [
    "FOOT_CONTACTS",
    "FRICTION",
    "NORMAL_FORCE_TOL",
    "Contact",
    "ContactKind",
    "flat_foot_check",
    "foot_contacts",
    "support_jacobian",
]

Array = NDArray[np.float64]
ContactKind = Literal["6d", "point"]

#: Default friction coefficient of the contacts (rubber soles on a floor).
FRICTION = 0.8

#: Tolerance [N] below which a normal force counts as zero for the CoP computation.
NORMAL_FORCE_TOL = 1e-6


@dataclass(frozen=True)
class Contact:
    r"""A contact of the robot with the floor.

    Args:
        name: unique name (used in reports).
        frame: the robot frame the contact is attached to (a foot or sole link).
        kind: ``"6d"`` (flat foot: the frame's full twist is constrained, 6 rows, wrench
            reported at the sole centre) or ``"point"`` (3 rows per point in :attr:`points`).
        points: contact points in the frame's coordinates [m], shape (k, 3): for a point
            contact, the points constrained; for a 6-D contact, the corners of the sole (its
            support polygon and the CoP bound). At least one point.
        friction: Coulomb friction coefficient :math:`\mu` (> 0).
        normal: the floor normal in world axes (unit; default +z).
    """

    name: str
    frame: str
    kind: ContactKind = "6d"
    points: Array = field(default_factory=lambda: np.zeros((1, 3)))
    friction: float = FRICTION
    normal: Array = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    # Constant, so computed once (the CoP check runs every tick): the sole polygon, its
    # vertices and the sole centre as Python floats.
    _polygon: Array = field(init=False, repr=False, compare=False)
    _polygon_list: list[list[float]] = field(init=False, repr=False, compare=False)
    _centre: list[float] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.kind not in ("6d", "point"):
            raise TaskprioError(
                f"contact {self.name!r}: kind {self.kind!r} unknown; kinds are: 6d, point"
            )
        pts = np.atleast_2d(
            as_matrix(np.atleast_2d(self.points), f"contact {self.name!r} points", cols=3)
        )
        if pts.shape[0] == 0:
            raise TaskprioError(f"contact {self.name!r}: needs at least one point")
        object.__setattr__(self, "points", pts.copy())
        positive(self.friction, f"contact {self.name!r} friction")
        n = as_vector(self.normal, f"contact {self.name!r} normal", size=3)
        if abs(np.linalg.norm(n) - 1.0) > 1e-9:
            raise TaskprioError(f"contact {self.name!r}: normal must be a unit vector")
        object.__setattr__(self, "normal", n.copy())
        polygon = convex_hull(pts[:, :2])
        object.__setattr__(self, "_polygon", polygon)
        object.__setattr__(self, "_polygon_list", polygon.tolist())
        object.__setattr__(self, "_centre", pts.mean(axis=0).tolist())

    @property
    def sole_polygon(self) -> Array:
        """Convex hull (k, 2) of the points' (x, y) in the frame [m], counter-clockwise."""
        return self._polygon

    @property
    def dim(self) -> int:
        """Rows of the contact in the support Jacobian."""
        return 6 if self.kind == "6d" else 3 * self.points.shape[0]

    @property
    def sole_centre(self) -> Array:
        """Mean of :attr:`points` in frame coordinates [m] (where a 6-D wrench is reported)."""
        return np.array(self._centre)

    def rows(self, robot: Robot) -> tuple[Array, Array]:
        r"""Jacobian rows (dim, nv) and drift :math:`\dot J v` (dim,) at the robot's state.

        6-D: ``local_world_aligned`` frame Jacobian and classical acceleration. Point
        :math:`p = o + R r`: :math:`\dot p = v_o + \omega \times R r`, drift
        :math:`a_o + \dot\omega \times R r + \omega \times (\omega \times R r)`.
        """
        J = robot.frame_jacobian(self.frame, "local_world_aligned")
        drift = robot.frame_drift(self.frame, "local_world_aligned")
        if self.kind == "6d":
            return J, drift
        R = robot.frame_rotation(self.frame)
        w = J[3:] @ robot.v
        rows, drifts = [], []
        for r in self.points:
            rw = R @ r
            rows.append(J[:3] - pin.skew(rw) @ J[3:])
            drifts.append(drift[:3] + np.cross(drift[3:], rw) + np.cross(w, np.cross(w, rw)))
        return np.vstack(rows), np.concatenate(drifts)

    def world_points(self, robot: Robot) -> Array:
        """The contact points in the world [m], shape (k, 3)."""
        T = robot.data.oMf[robot.frame_id(self.frame)]
        return np.asarray(self.points @ np.asarray(T.rotation).T + np.asarray(T.translation))


def _rectangle(x_back: float, x_front: float, half_width: float, z: float) -> Array:
    return np.array(
        [
            [x_front, half_width, z],
            [x_front, -half_width, z],
            [x_back, -half_width, z],
            [x_back, half_width, z],
        ]
    )


#: G1's sole corners in its ankle-roll link [m] (both feet).
_G1_SOLE = np.array(
    [[0.12, 0.03, -0.035], [0.12, -0.03, -0.035], [-0.05, -0.025, -0.035], [-0.05, 0.025, -0.035]]
)

#: Foot contacts of the example-robot-data humanoids: robot -> ((name, frame, sole corners in
#: the frame [m]), ...). Talos: the ``*_sole_link`` frames lie on the sole, 0.21 x 0.138 m
#: (PAL's dimensions, as used by TSID). G1: no sole frame; the ankle-roll link with the four
#: corner spheres of its URDF collision model (radius 5 mm, centres 30 mm below the link).
FOOT_CONTACTS: dict[str, tuple[tuple[str, str, Array], ...]] = {
    "talos": (
        ("left_foot", "left_sole_link", _rectangle(-0.11, 0.10, 0.069, 0.0)),
        ("right_foot", "right_sole_link", _rectangle(-0.11, 0.10, 0.069, 0.0)),
    ),
    "g1": (
        (
            "left_foot",
            "left_ankle_roll_link",
            _G1_SOLE,
        ),
        (
            "right_foot",
            "right_ankle_roll_link",
            _G1_SOLE,
        ),
    ),
}


def foot_contacts(
    robot: str, *, kind: ContactKind = "6d", friction: float = FRICTION
) -> list[Contact]:
    """The two foot contacts of a known humanoid (``"talos"`` or ``"g1"``).

    Args:
        robot: robot short name, a key of :data:`FOOT_CONTACTS`.
        kind: ``"6d"`` flat feet, or ``"point"`` contacts at the four sole corners.
        friction: friction coefficient.
    """
    if robot not in FOOT_CONTACTS:
        raise UnknownNameError("humanoid", robot, FOOT_CONTACTS)
    return [Contact(n, f, kind, pts, friction) for n, f, pts in FOOT_CONTACTS[robot]]


def support_jacobian(robot: Robot, contacts: Sequence[Contact]) -> tuple[Array, Array]:
    r"""Support Jacobian :math:`J_s` (m_s, nv) and drift :math:`\dot J_s v` (m_s,), stacked."""
    if not contacts:
        return np.zeros((0, robot.nv)), np.zeros(0)
    parts = [c.rows(robot) for c in contacts]
    return np.vstack([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


def flat_foot_check(
    R: list[list[float]], o: list[float], c: Contact, fc: list[float]
) -> tuple[list[float], float, float, float, tuple[float, float] | None, float]:
    """The checks of ``contact_report`` for one 6-D contact, on Python floats (every tick).

    The contact is given by the rotation R and origin o of its frame and the wrench
    fc = [F; M about o]. Returns the wrench [F; M about the sole centre], the normal force, the
    unilateral and friction violations [N], the CoP in the sole frame's (x, y) [m] (None when
    the normal force is below :data:`NORMAL_FORCE_TOL`) and its distance outside the sole
    polygon [m] (0 inside or without a CoP).
    """
    sx, sy, sz = c._centre
    nx, ny, nz = c.normal.tolist()
    fx, fy, fz, mx, my, mz = fc
    # centre = o + R s; Mc = Mo + (o - centre) x F
    cx = o[0] + (R[0][0] * sx + R[0][1] * sy + R[0][2] * sz)
    cy = o[1] + (R[1][0] * sx + R[1][1] * sy + R[1][2] * sz)
    cz = o[2] + (R[2][0] * sx + R[2][1] * sy + R[2][2] * sz)
    dx, dy, dz = o[0] - cx, o[1] - cy, o[2] - cz
    mcx = mx + (dy * fz - dz * fy)
    mcy = my + (dz * fx - dx * fz)
    mcz = mz + (dx * fy - dy * fx)
    fn = nx * fx + ny * fy + nz * fz
    tx, ty, tz = fx - fn * nx, fy - fn * ny, fz - fn * nz
    ft = math.sqrt(tx * tx + ty * ty + tz * tz)
    local: tuple[float, float] | None = None
    if fn > NORMAL_FORCE_TOL:
        # CoP = centre + n x Mc / fn, in the frame: R^T (CoP - o).
        wx = cx + (ny * mcz - nz * mcy) / fn - o[0]
        wy = cy + (nz * mcx - nx * mcz) / fn - o[1]
        wz = cz + (nx * mcy - ny * mcx) / fn - o[2]
        local = (
            R[0][0] * wx + R[1][0] * wy + R[2][0] * wz,
            R[0][1] * wx + R[1][1] * wy + R[2][1] * wz,
        )
    wrench = [fx, fy, fz, mcx, mcy, mcz]
    outside = 0.0 if local is None else max(0.0, -polygon_margin(*local, c._polygon_list))
    return wrench, fn, max(0.0, -fn), max(0.0, ft - c.friction * fn), local, outside
