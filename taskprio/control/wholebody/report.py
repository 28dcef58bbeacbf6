r"""Contact forces of a solution and their checks; the support polygon at a state."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_vector
from taskprio.control.wholebody.contacts import NORMAL_FORCE_TOL, Contact, flat_foot_check
from taskprio.control.wholebody.polygon import convex_hull
from taskprio.robot import Robot

__all__ = ["ContactReport", "contact_report", "support_polygon"]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class ContactReport:
    r"""Contact forces of a solution and their checks, one entry per contact.

    Attributes:
        wrench: (n_c, 6) total wrench each contact receives from the floor, [force; moment
            about the sole centre], world axes [N; N m] (point forces summed).
        normal_force: (n_c,) :math:`f_n = n^T f` [N] (> 0 pushes the robot up).
        unilateral_violation: (n_c,) :math:`\max(0, -f_n)` [N] (for point contacts the worst
            point).
        friction_violation: (n_c,) :math:`\max(0, \|f_t\| - \mu f_n)` [N] (worst point).
        cop: (n_c, 2) centre of pressure in the sole's frame coordinates (x, y) [m] (NaN when
            :math:`f_n \le 0`).
        cop_violation: (n_c,) distance of the CoP outside the sole polygon [m] (0 inside; 0 for
            point contacts, whose unilateral forces keep it inside).
    """

    wrench: Array
    normal_force: Array
    unilateral_violation: Array
    friction_violation: Array
    cop: Array
    cop_violation: Array

    @property
    def violated(self) -> bool:
        """True when any contact leaves its cone or its sole (beyond 1e-9 N / 1e-9 m)."""
        worst = max(
            float(np.max(self.unilateral_violation, initial=0.0)),
            float(np.max(self.friction_violation, initial=0.0)),
            float(np.max(self.cop_violation, initial=0.0)),
        )
        return worst > 1e-9


def _cross(a: Array, b: Array) -> Array:
    """Cross product a x b of two 3-vectors (np.cross costs ~10 us of dispatch at this size)."""
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def support_polygon(robot: Robot, contacts: Sequence[Contact]) -> Array:
    """Convex hull (k, 2) of every contact point's world (x, y) at the robot's state [m]."""
    pts = np.vstack([c.world_points(robot)[:, :2] for c in contacts])
    return convex_hull(pts)


def contact_report(robot: Robot, contacts: Sequence[Contact], forces: ArrayLike) -> ContactReport:
    """Wrenches, normal forces, cone and CoP checks of contact forces at the robot's state.

    Args:
        robot: updated at the state the forces belong to.
        contacts: the contacts, in the order of the support Jacobian.
        forces: f (m_s,) in the support Jacobian's coordinates.
    """
    f = as_vector(forces, "forces", size=sum(c.dim for c in contacts))
    nc = len(contacts)
    wrench = np.zeros((nc, 6))
    fn = np.zeros(nc)
    uni = np.zeros(nc)
    fric = np.zeros(nc)
    cop = np.full((nc, 2), np.nan)
    copv = np.zeros(nc)
    row = 0
    for i, c in enumerate(contacts):
        T = robot.data.oMf[robot.frame_id(c.frame)]
        fc = f[row : row + c.dim]
        row += c.dim
        if c.kind == "6d":
            w, fn_i, uni[i], fric[i], local, copv[i] = flat_foot_check(
                T.rotation.tolist(), T.translation.tolist(), c, fc.tolist()
            )
            wrench[i] = w
            fn[i] = fn_i
            if local is not None:
                cop[i] = local
            continue
        R, o = np.asarray(T.rotation), np.asarray(T.translation)
        centre = o + R @ c.sole_centre
        n = c.normal
        pw = c.world_points(robot)
        pf = fc.reshape(-1, 3)
        F = pf.sum(axis=0)
        Mc = np.sum(np.cross(pw - centre, pf), axis=0)
        fn_pts = pf @ n
        ft_pts = np.linalg.norm(pf - fn_pts[:, None] * n, axis=1)
        fn_i = float(fn_pts.sum())
        uni[i] = float(np.max(np.maximum(0.0, -fn_pts)))
        fric[i] = float(np.max(np.maximum(0.0, ft_pts - c.friction * fn_pts)))
        if fn_i > NORMAL_FORCE_TOL:
            cop_w = centre + _cross(n, Mc) / fn_i
            cop[i] = (R.T @ (cop_w - o))[:2]
        wrench[i] = np.concatenate([F, Mc])
        fn[i] = fn_i
    return ContactReport(wrench, fn, uni, fric, cop, copv)
