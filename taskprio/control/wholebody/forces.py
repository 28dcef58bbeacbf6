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
    "HQP_MISSING",
    "MIN_NORMAL_FORCE",
    "MOMENT_WEIGHT",
    "NORMAL_WEIGHT",
    "QP_REGULARIZATION",
    "SLACK_COST",
    "TANGENTIAL_WEIGHT",
    "ForceConstraints",
    "force_constraints",
    "force_qp",
    "force_weights",
]

Array = NDArray[np.float64]

#: Weights of :math:`\|D f\|^2` in the internal-force distribution: tangential force and foot
#: moments are what the friction cone and the CoP bound limit, the normal force is free.
TANGENTIAL_WEIGHT = 1.0
NORMAL_WEIGHT = 0.05
MOMENT_WEIGHT = 10.0  # [1/m]: a moment of 0.1 N m counts as a 1 N tangential force.

#: Message when the optional QP dependency is missing.
HQP_MISSING = (
    "keep_forces_inside needs a QP solver: install it with `pip install 'qpsolvers[daqp]'`"
)

#: Weight of :math:`\|D f\|^2` [1/N^2 relative to the relaxed levels' squared residuals]
#: in the force QP: small, so the relaxed levels are met first, enough to spread the forces.
FORCE_COST = 1e-3

#: Weight of the squared slack of a force constraint [per N^2]: a violation costs far more
#: than any residual of the relaxed levels, so it is accepted only when the strict levels
#: leave no other way.
SLACK_COST = 1e6

#: Tikhonov term of the force QP on the free torques: keeps the Hessian positive definite.
QP_REGULARIZATION = 1e-9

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
) -> ForceConstraints:
    r"""Unilaterality, linearized friction cones and CoP bounds at the robot's state.

    Per contact with normal :math:`n` (world) and tangents :math:`t_1, t_2` (the frame's x
    axis projected on the floor, and :math:`n \times t_1`):

    - unilateral: :math:`n^T F \ge f_{min}` (per point for point contacts);
    - friction: the inscribed pyramid :math:`|t_i^T F| \le \tfrac{\mu}{\sqrt 2}\, n^T F`,
      which implies :math:`\|F_t\| \le \mu f_n` (per point for point contacts);
    - centre of pressure (6-D contacts): inside the convex hull of the sole points, one row
      per hull edge, in the sole frame's (x, y) as :class:`ContactReport` measures it:
      :math:`\nu_e^T((c - a_e) f_n + [R^T (n \times M_c)]_{xy}) \ge 0` with :math:`M_c` the
      moment about the sole centre c, :math:`a_e` a vertex and :math:`\nu_e` the inward
      normal of edge e.

    These are exactly the checks of :func:`contact_report` (the pyramid is inside its cone),
    so forces satisfying them report no violation.
    """
    fmin = positive(min_normal_force, "min_normal_force", allow_zero=True)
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
        mu = c.friction / math.sqrt(2.0)
        if c.kind == "6d":
            centre = o + R @ c.sole_centre
            # Mc = [skew(o - centre), I] f_c; the CoP offset in the sole's (x, y) is
            # E R^T skew(n) Mc / f_n.
            Mc = np.hstack([pin.skew(o - centre), np.eye(3)])
            cop = (R.T @ pin.skew(n))[:2] @ Mc  # (2, 6)
            Fn = np.concatenate([n, np.zeros(3)])
            local: list[Array] = [-Fn]
            lb: list[float] = [-fmin]
            for t in (t1, t2):
                Ft = np.concatenate([t, np.zeros(3)])
                local += [Ft - mu * Fn, -Ft - mu * Fn]
                lb += [0.0, 0.0]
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
                for r, h in [(-n, -fmin)] + [
                    (sgn * t - mu * n, 0.0) for t in (t1, t2) for sgn in (1.0, -1.0)
                ]:
                    full = np.zeros(m_s)
                    full[sl] = r
                    rows.append(full)
                    bounds.append(h)
        col += c.dim
    G = np.vstack(rows) if rows else np.zeros((0, m_s))
    return ForceConstraints(G, np.array(bounds))


def force_qp(
    Bu: Array, r0: Array, Kd: Array, fd0: Array, G: Array, h: Array
) -> tuple[Array, float]:
    r"""Solve the force level over the free torques w (the QP below).

    The problem is

    .. math::
        \min_{w, s \ge 0} \tfrac12\|B_u w + r_0\|^2 + \tfrac{\epsilon}{2}\|K_d w + f_{d0}\|^2
        + \tfrac{\rho}{2}\|s\|^2 \quad \text{s.t.} \quad G w - s \le h.

    Returns:
        (w, the largest slack).

    Raises:
        TaskprioError: qpsolvers or daqp missing, or the solver failing.
    """
    try:
        import qpsolvers
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise TaskprioError(HQP_MISSING) from e
    if "daqp" not in qpsolvers.available_solvers:  # pragma: no cover
        raise TaskprioError(HQP_MISSING)
    nw, nc = Bu.shape[1], G.shape[0]
    H = np.zeros((nw + nc, nw + nc))
    H[:nw, :nw] = Bu.T @ Bu + FORCE_COST * (Kd.T @ Kd) + QP_REGULARIZATION * np.eye(nw)
    H[nw:, nw:] = SLACK_COST * np.eye(nc)
    g = np.concatenate([Bu.T @ r0 + FORCE_COST * (Kd.T @ fd0), np.zeros(nc)])
    A = np.hstack([G, -np.eye(nc)])
    lb = np.concatenate([np.full(nw, -np.inf), np.zeros(nc)])
    x = qpsolvers.solve_qp(H, g, A, h, lb=lb, solver="daqp")
    if x is None:
        raise TaskprioError("the force QP failed (daqp returned no solution)")
    return np.asarray(x[:nw]), float(np.max(x[nw:], initial=0.0))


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
