r"""The contact-force level: unilaterality, linearised friction cones and CoP bounds.

Also the weights of the internal-force distribution :math:`\min \|D f\|^2`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from taskprio._validation import positive
from taskprio.control.wholebody.contacts import Contact
from taskprio.errors import TaskprioError
from taskprio.robot import Robot

__all__ = [
    "FORCE_COST",
    "FRICTION_FACETS",
    "HQP_MISSING",
    "MIN_NORMAL_FORCE",
    "MOMENT_WEIGHT",
    "NORMAL_WEIGHT",
    "QP_REGULARIZATION",
    "SLACK_COST",
    "TANGENTIAL_WEIGHT",
    "ForceConstraints",
    "force_constraints",
    "force_weights",
]

Array = NDArray[np.float64]

#: Weights of :math:`\|D f\|^2` in the internal-force distribution: tangential force and foot
#: moments are what the friction cone and the CoP bound limit, the normal force is free.
TANGENTIAL_WEIGHT = 1.0
NORMAL_WEIGHT = 0.05
MOMENT_WEIGHT = 10.0  # [1/m]: a moment of 0.1 N m counts as a 1 N tangential force.

#: Deprecated: the message of a missing QP solver. The force level is now a level of the
#: hierarchy solved by :func:`~taskprio.hierarchy.resolve_hqp`, whose solvers (daqp,
#: proxsuite) are core dependencies, so nothing raises it any more.
HQP_MISSING = (
    "keep_forces_inside needs a QP solver: install it with `pip install 'qpsolvers[daqp]'`"
)

#: Deprecated, unused: the penalty weights of the former force QP (a weighted
#: :math:`\|D f\|^2`, a squared slack cost and a Tikhonov term). The force level is now a
#: level of the hierarchy with exact lexicographic priorities, which needs no weights: a
#: violation is accepted only when every point that keeps the levels above violates it, and
#: the distribution is its own level (:mod:`~taskprio.control.wholebody.constrained`).
FORCE_COST = 1e-3
SLACK_COST = 1e6
QP_REGULARIZATION = 1e-9

#: Default number of facets of the linearised friction cones: the pyramid inscribed in the
#: cone with faces normal to the two floor tangents (as TSID and OpenSoT use).
FRICTION_FACETS = 4

#: Default smallest normal force [N] the force level keeps per contact (per point for point
#: contacts): a margin against a foot unloading completely.
MIN_NORMAL_FORCE = 5.0


@dataclass(frozen=True)
class ForceConstraints:
    r"""Linear inequalities :math:`G f \le h_f` on the contact forces (support coordinates).

    Attributes:
        matrix: G (m_c, m_s).
        bound: :math:`h_f` (m_c,) [N, N m].
    """

    matrix: Array
    bound: Array


def force_constraints(
    robot: Robot,
    contacts: Sequence[Contact],
    *,
    min_normal_force: float = MIN_NORMAL_FORCE,
    facets: int = FRICTION_FACETS,
) -> ForceConstraints:
    r"""Unilaterality, linearized friction cones and CoP bounds at the robot's state.

    Per contact with normal :math:`n` (world) and tangents :math:`t_1, t_2` (the frame's x
    axis projected on the floor, and :math:`n \times t_1`); F the contact force [N] in world
    axes (of each point for point contacts, of the wrench for 6-D ones):

    - unilateral: :math:`n^T F \ge f_{min}` (per point for point contacts);
    - friction: the cone :math:`\|F_t\| \le \mu\, n^T F` linearised by the pyramid of p =
      ``facets`` faces inscribed in it, with face normals
      :math:`d_j = \cos\theta_j t_1 + \sin\theta_j t_2`, :math:`\theta_j = 2\pi j / p`:
      :math:`d_j^T F \le \mu \cos(\pi / p)\, n^T F` (the apothem of the regular p-gon
      inscribed in the circle of radius :math:`\mu f_n`; its vertices lie on the cone, so
      the pyramid implies :math:`\|F_t\| \le \mu f_n` and leaves out at most a fraction
      :math:`1 - \cos(\pi/p)` of the friction; p = 4 is
      :math:`|t_i^T F| \le \tfrac{\mu}{\sqrt 2} n^T F`);
    - centre of pressure (6-D contacts): inside the convex hull of the sole points, one row
      per hull edge, in the sole frame's (x, y) as :class:`ContactReport` measures it:
      :math:`\nu_e^T((c - a_e) f_n + [R^T (n \times M_c)]_{xy}) \ge 0` with :math:`M_c` the
      moment about the sole centre c, :math:`a_e` a vertex and :math:`\nu_e` the inward
      normal of edge e.

    These are exactly the checks of :func:`contact_report` (the pyramid is inside its cone),
    so forces satisfying them report no violation.

    Args:
        robot: updated at the state.
        contacts: the contacts, in the order of the support Jacobian.
        min_normal_force: :math:`f_{min}` [N] (>= 0).
        facets: p, the number of faces of each friction pyramid (an integer >= 3).

    Raises:
        TaskprioError: a negative ``min_normal_force`` or fewer than 3 facets.
    """
    fmin = positive(min_normal_force, "min_normal_force", allow_zero=True)
    if isinstance(facets, bool) or not isinstance(facets, int | np.integer) or facets < 3:
        raise TaskprioError(f"facets must be an integer >= 3, got {facets!r}")
    angles = 2.0 * math.pi * np.arange(facets) / facets
    apothem = math.cos(math.pi / facets)
    m_s = sum(c.dim for c in contacts)
    rows: list[Array] = []
    bounds: list[float] = []
    col = 0
    for c in contacts:
        T = robot.data.oMf[robot.frame_id(c.frame)]
        R, o = np.asarray(T.rotation), np.asarray(T.translation)
        n = c.normal
        t1 = R[:, 0] - (R[:, 0] @ n) * n
        t1 /= np.linalg.norm(t1)
        t2 = np.cross(n, t1)
        # One row d_j - mu cos(pi / p) n per face: d_j^T F <= mu cos(pi / p) n^T F.
        cone = np.outer(np.cos(angles), t1) + np.outer(np.sin(angles), t2)
        cone -= c.friction * apothem * n
        if c.kind == "6d":
            centre = o + R @ c.sole_centre
            # Mc = [skew(o - centre), I] f_c; the CoP offset in the sole's (x, y) is
            # E R^T skew(n) Mc / f_n.
            Mc = np.hstack([pin.skew(o - centre), np.eye(3)])
            cop = (R.T @ pin.skew(n))[:2] @ Mc  # (2, 6)
            Fn = np.concatenate([n, np.zeros(3)])
            local: list[Array] = [-Fn]
            lb: list[float] = [-fmin]
            for face in cone:
                local.append(np.concatenate([face, np.zeros(3)]))
                lb.append(0.0)
            hull = c.sole_polygon
            for i in range(len(hull)):
                a, b = hull[i], hull[(i + 1) % len(hull)]
                e = b - a
                nu = np.array([-e[1], e[0]]) / float(np.hypot(e[0], e[1]))
                local.append(-(float(nu @ (c.sole_centre[:2] - a)) * Fn + nu @ cop))
                lb.append(0.0)
            for r, h in zip(local, lb):
                full = np.zeros(m_s)
                full[col : col + 6] = r
                rows.append(full)
                bounds.append(h)
        else:
            for k in range(c.points.shape[0]):
                sl = slice(col + 3 * k, col + 3 * k + 3)
                for r, h in [(-n, -fmin)] + [(face, 0.0) for face in cone]:
                    full = np.zeros(m_s)
                    full[sl] = r
                    rows.append(full)
                    bounds.append(h)
        col += c.dim
    G = np.vstack(rows) if rows else np.zeros((0, m_s))
    return ForceConstraints(G, np.array(bounds))


def force_weights(contacts: Sequence[Contact]) -> Array:
    r"""Diagonal of D (m_s,) of the internal-force distribution :math:`\min \|D f\|^2`."""
    out = []
    for c in contacts:
        if c.kind == "6d":
            # Rows [F; M] in world axes; the normal is taken as z for the weighting.
            w = np.full(6, TANGENTIAL_WEIGHT)
            w[:3] -= (TANGENTIAL_WEIGHT - NORMAL_WEIGHT) * np.abs(c.normal)
            w[3:] = MOMENT_WEIGHT
        else:
            w3 = np.full(3, TANGENTIAL_WEIGHT) - (TANGENTIAL_WEIGHT - NORMAL_WEIGHT) * np.abs(
                c.normal
            )
            w = np.tile(w3, c.points.shape[0])
        out.append(w)
    return np.concatenate(out) if out else np.zeros(0)
