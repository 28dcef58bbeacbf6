r"""Operational-space quantities of a task (Khatib 1987; Khatib et al. 2004).

For a task :math:`\dot x = J \dot q` on a robot :math:`M \ddot q + h = \tau`,
:math:`h = C \dot q + g`, projecting the dynamics with the dynamically consistent inverse
gives the task-space dynamics :math:`\Lambda \ddot x + \mu + p = F` with

.. math::
    \Lambda &= (J M^{-1} J^T)^{-1}   &\text{task-space inertia [kg] or [kg m^2]} \\
    \bar J &= M^{-1} J^T \Lambda      &\text{dynamically consistent inverse} \\
    \mu &= \bar J^T C \dot q - \Lambda \dot J \dot q &\text{Coriolis and centrifugal forces} \\
    p &= \bar J^T g                   &\text{gravity forces} \\
    N &= I - \bar J J                 &\text{dynamically consistent null space}

and torques :math:`N^T \tau_0` produce no task acceleration: :math:`J M^{-1} N^T = 0`.

**Fallback.** When :math:`J M^{-1} J^T` is singular (the task Jacobian loses rank),
:math:`\Lambda` does not exist and its pseudo-inverse is used (Khatib et al. 2004), or, with a
damped policy, :math:`(J M^{-1} J^T + \lambda^2 I)^{-1}`. :attr:`OperationalSpace.singular` says
when that happened. All quantities come from one SVD of :math:`J L^{-T}` (:math:`M = L L^T`):
:math:`J L^{-T} = U \Sigma V^T` gives :math:`\Lambda = U\,\mathrm{diag}(f(\sigma)/\sigma)\,U^T`,
:math:`\bar J = L^{-T} V \mathrm{diag}(f(\sigma)) U^T` and
:math:`N = I - L^{-T} V_r V_r^T L^T`, which is idempotent even when damped (the r directions
with nonzero singular values). :math:`M^{-1}` is never formed.

The robot's cached mass matrix and nonlinear effects are read, so call
:meth:`taskprio.Robot.update` with the current (q, v) first.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_matrix, as_vector
from taskprio.errors import TaskprioError
from taskprio.hierarchy.velocity import LOST_DIRECTION_TOL
from taskprio.inverses import InversePolicy, Pinv
from taskprio.robot import FrameName, Robot

__all__ = [
    "OperationalSpace",
    "frame_operational_space",
    "operational_space",
    "pseudo_inverse_null_space",
]

Array = NDArray[np.float64]

_TINY = np.finfo(float).tiny

#: Rows of a frame Jacobian selected by name: [linear; angular].
FRAME_ROWS = {"pose": slice(0, 6), "position": slice(0, 3), "orientation": slice(3, 6)}


@dataclass(frozen=True)
class OperationalSpace:
    r"""Operational-space quantities of one task at the robot's current state.

    Shapes: m task rows, n = nv joints.

    Attributes:
        jacobian: J (m, n).
        inertia: :math:`\Lambda` (m, m), or its pseudo-inverse/damped substitute when
            :attr:`singular`.
        jbar: :math:`\bar J = M^{-1} J^T \Lambda` (n, m).
        null_space: :math:`N = I - \bar J J` restricted to the rank of J (n, n); torques
            :math:`N^T \tau_0` give no task acceleration.
        mu: Coriolis/centrifugal task forces :math:`\bar J^T C\dot q - \Lambda \dot J \dot q`
            (m,); zero drift when none was given.
        p: gravity task forces :math:`\bar J^T g` (m,).
        sigma_min: smallest singular value of :math:`J L^{-T}` (square root of the smallest
            eigenvalue of :math:`\Lambda^{-1}`), 0.0 when J has lost rank.
        rank: numerical rank of J.
        damping: damping :math:`\lambda` applied by the inverse policy (0 for pinv).
    """

    jacobian: Array
    inertia: Array
    jbar: Array
    null_space: Array
    mu: Array
    p: Array
    sigma_min: float
    rank: int
    damping: float

    @property
    def singular(self) -> bool:
        r"""True when :math:`\Lambda` does not exist and the pseudo-inverse fallback was used."""
        return self.rank < self.jacobian.shape[0]

    def force(self, acceleration: ArrayLike) -> Array:
        r"""Task force :math:`F = \Lambda \ddot x^* + \mu + p` (Khatib 1987), shape (m,)."""
        a = as_vector(acceleration, "acceleration", size=self.jacobian.shape[0])
        return np.asarray(self.inertia @ a + self.mu + self.p)

    def torque(self, acceleration: ArrayLike, posture_torque: ArrayLike | None = None) -> Array:
        r"""Khatib's (1987) law :math:`\Gamma = J^T(\Lambda \ddot x^* + \mu + p) + N^T\Gamma_0`.

        Args:
            acceleration: desired task acceleration :math:`\ddot x^*` (m,).
            posture_torque: :math:`\Gamma_0` (n,), projected into the null space; zero if None.
        """
        tau = self.jacobian.T @ self.force(acceleration)
        if posture_torque is not None:
            g0 = as_vector(posture_torque, "posture_torque", size=self.jacobian.shape[1])
            tau = tau + self.null_space.T @ g0
        return np.asarray(tau)


def operational_space(
    robot: Robot,
    jacobian: ArrayLike,
    drift: ArrayLike | None = None,
    *,
    inverse: InversePolicy | None = None,
) -> OperationalSpace:
    r"""Operational-space quantities of a task with Jacobian J at the robot's current state.

    Args:
        robot: the robot, updated at the current (q, v) (its cached M and h are used).
        jacobian: task Jacobian J (m, nv), in the task's coordinates.
        drift: :math:`\dot J \dot q` (m,) in the same coordinates (zero if None).
        inverse: policy for the inverse of :math:`J M^{-1} J^T` (default exact
            :class:`~taskprio.inverses.Pinv`, with the pseudo-inverse fallback).

    Raises:
        TaskprioError: bad shapes or non-finite entries; a robot without masses.
    """
    J = as_matrix(jacobian, "jacobian", cols=robot.nv)
    m, n = J.shape
    dv = np.zeros(m) if drift is None else as_vector(drift, "drift", size=m)
    policy = Pinv() if inverse is None else inverse
    M = robot.mass_matrix
    h = robot.nonlinear_effects
    g = robot.gravity
    L = np.linalg.cholesky(M)
    A = np.linalg.solve(L, J.T).T  # J L^{-T}
    tol = LOST_DIRECTION_TOL * max(float(np.linalg.norm(A)), _TINY)
    if m == 0:
        z = np.zeros((0, 0))
        return OperationalSpace(
            J, z, np.zeros((n, 0)), np.eye(n), np.zeros(0), np.zeros(0), 0.0, 0, 0.0
        )
    u, s, vt = np.linalg.svd(A, full_matrices=False)
    rank = int(np.count_nonzero(s > tol))
    lam2 = 0.0
    if rank > 0:
        f, lam2 = policy.filter(s[:rank])
        ur, vr = u[:, :rank], vt[:rank]
        Lam = (ur * (f / s[:rank])) @ ur.T
        jbar = np.linalg.solve(L.T, (vr.T * f) @ ur.T)
        N = np.eye(n) - np.linalg.solve(L.T, vr.T) @ (vr @ L.T)
    else:
        Lam = np.zeros((m, m))
        jbar = np.zeros((n, m))
        N = np.eye(n)
    coriolis = h - g
    mu = jbar.T @ coriolis - Lam @ dv
    p = jbar.T @ g
    sigma = float(s[-1]) if rank == s.size and rank == m else 0.0
    return OperationalSpace(J, Lam, jbar, N, mu, p, sigma, rank, float(np.sqrt(lam2)))


def frame_operational_space(
    robot: Robot,
    frame: str,
    *,
    rows: str = "pose",
    reference: FrameName = "local_world_aligned",
    inverse: InversePolicy | None = None,
) -> OperationalSpace:
    r"""Operational-space quantities of a frame of the robot.

    Args:
        robot: the robot, updated at the current (q, v).
        frame: frame name.
        rows: ``"pose"`` (6 rows [linear; angular]), ``"position"`` or ``"orientation"``.
        reference: coordinates of the Jacobian and drift (see :class:`taskprio.Robot`).
        inverse: policy for the inverse of :math:`J M^{-1} J^T` (default exact).
    """
    if rows not in FRAME_ROWS:
        raise TaskprioError(f"rows {rows!r} unknown; rows are: {', '.join(FRAME_ROWS)}")
    sel = FRAME_ROWS[rows]
    J = robot.frame_jacobian(frame, reference)[sel]
    drift = robot.frame_drift(frame, reference)[sel]
    return operational_space(robot, J, drift, inverse=inverse)


def pseudo_inverse_null_space(jacobian: ArrayLike) -> Array:
    r"""The Moore-Penrose projector :math:`I - J^+ J` (n, n), for comparison.

    It is the null space of the *kinematic* (unweighted) inverse: torques
    :math:`(I - J^+ J)^T \tau_0` do in general accelerate the task
    (:math:`J M^{-1} (I - J^+J)^T \ne 0`), unlike the dynamically consistent
    :attr:`OperationalSpace.null_space`.
    """
    J = as_matrix(jacobian, "jacobian")
    return np.asarray(np.eye(J.shape[1]) - Pinv().compute(J).matrix @ J)
