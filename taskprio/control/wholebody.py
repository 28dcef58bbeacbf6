r"""Whole-body control of floating-base robots in contact (Khatib et al. 2004; Sentis 2005).

**Model.** A floating-base robot with generalized coordinates :math:`q` (free-flyer first,
:math:`n_b = 6` velocity coordinates, then :math:`n_a` actuated joints, :math:`n = n_b + n_a`)
supported by contacts obeys

.. math::
    A \ddot q + h = S^T \Gamma + J_s^T f, \qquad J_s \ddot q = c_s,

with :math:`A = M(q)` the joint-space inertia, :math:`h = C \dot q + g`,
:math:`S = [0_{n_a \times 6}\; I_{n_a}]` the selection of the actuated joints (underactuation:
no torque reaches the six base coordinates), :math:`\Gamma \in \mathbb{R}^{n_a}` the joint
torques, :math:`J_s` the support (contact) Jacobian stacking every contact's rows and
:math:`f` the contact forces the floor exerts on the robot, in the same coordinates.
For a contact that holds, :math:`c_s = -\dot J_s \dot q` (zero contact acceleration); the
controller uses :math:`c_s = -\dot J_s \dot q - K_c J_s \dot q` (``contact_damping``
:math:`K_c`), which also damps any measured contact velocity out (a simulator's soft contacts).

**Contacts** (:class:`Contact`). A 6-D flat-foot contact contributes the 6 rows of the frame
Jacobian in ``local_world_aligned`` coordinates (linear velocity of the frame origin and angular
velocity, world axes; :math:`f` is then the wrench [force; moment about the frame origin], world
axes, [N; N m]); a point contact contributes 3 rows per point :math:`r_i` (frame coordinates),
:math:`J_{p_i} = J_v - [R r_i]_\times J_\omega`, with force [N] in world axes.

**Support-consistent dynamics** (Sentis and Khatib 2005). Eliminating :math:`f`,

.. math::
    \Lambda_s &= (J_s A^{-1} J_s^T)^{+}, \quad \bar J_s = A^{-1} J_s^T \Lambda_s, \quad
    N_s = I - \bar J_s J_s, \\
    f &= \Lambda_s\bigl(c_s - J_s A^{-1}(S^T\Gamma - h)\bigr), \\
    \ddot q &= A^{-1} N_s^T (S^T \Gamma - h) + \bar J_s c_s,

so every torque keeps the contacts (:math:`J_s \ddot q = c_s` whatever :math:`\Gamma`). The
torques act on the motion through :math:`\Phi = S N_s A^{-1} N_s^T S^T` (:math:`n_a \times n_a`,
positive semi-definite, singular by the number of redundant contact constraints) and the
dynamically consistent generalized inverse of :math:`S N_s`,

.. math::
    \overline{S N_s} = A^{-1} N_s^T S^T \Phi^{+}.

A task :math:`\ddot x_k = J_k \ddot q + \dot J_k \dot q` has the contact-consistent Jacobian
:math:`J_k^* = J_k \overline{S N_s}` and, since :math:`J_k A^{-1} N_s^T S^T = J^*_k \Phi`,
:math:`\ddot x_k = J_k^* \Phi\,\Gamma + J_k \ddot q_0 + \dot J_k \dot q` with
:math:`\ddot q_0` the acceleration at :math:`\Gamma = 0`. The hierarchy of levels (highest
first) is the Sentis recursion in torque space with the metric :math:`\Phi`:

.. math::
    J^*_{k|p} &= J^*_k N^*_{p(k)}, \quad \Lambda^*_{k|p} = (J^*_{k|p} \Phi J^{*T}_{k|p})^{+},
    \quad \bar J^*_{k|p} = \Phi J^{*T}_{k|p} \Lambda^*_{k|p}, \\
    \Gamma_k &= \Gamma_{k-1} + J^{*T}_{k|p} \Lambda^*_{k|p}
      \bigl(a_k - J_k \ddot q_0 - J^*_k \Phi \Gamma_{k-1}\bigr), \qquad
    N^*_{p(k+1)} = N^*_{p(k)} - \bar J^*_{k|p} J^*_{k|p},

with :math:`a_k = \ddot x^*_k - \dot J_k \dot q`: every level whose restricted Jacobian has full
row rank gets exactly :math:`\ddot x_k = \ddot x^*_k` under the contacts, lower levels act
only in the dynamically consistent null spaces, and :math:`\tau = S^T \Gamma` is zero on the
base coordinates.

**Computation.** With :math:`A = L L^T`, :math:`z = L^T \ddot q` and
:math:`W = J_s L^{-T} = U_w \Sigma_w V_w^T`, :math:`L^{-1} N_s^T = P_s L^{-1}` where
:math:`P_s = I - V_w V_w^T` is an orthogonal projector, so

.. math::
    z = z_0 + C\,\Gamma, \qquad C = P_s L^{-1} S^T, \qquad
    z_0 = -P_s L^{-1} h + W^{+} c_s, \qquad \Phi = C^T C.

The recursion above is then the Euclidean one on :math:`z` restricted to the range of
:math:`C` (the accelerations torques can produce under the contacts): start from
:math:`z = z_0` and the projector :math:`P_0 = C C^+`, and per level, with
:math:`B_k = J_k L^{-T}` and one SVD of :math:`B_k P_{k-1} = U \Sigma V^T`,
:math:`z \mathrel{+}= V f(\Sigma) U^T (a_k - B_k z)`, :math:`P_k = P_{k-1} - V_r V_r^T`
(:math:`V_r` the directions of rank: singular values above ``LOST_DIRECTION_TOL``
:math:`\|B_k\|_F`); finally :math:`\Gamma = C^{+}(z - z_0)` (the minimum-norm torque, which is
Sentis' :math:`\sum_k J^{*T}_{k|p} F_k`), :math:`\ddot q = L^{-T} z` and the forces
:math:`f = F\Gamma + f_0` (:math:`F = -\Lambda_s J_s A^{-1} S^T`, with
:math:`\Lambda_s = U_w \Sigma_w^{-2} U_w^T`). :math:`A^{-1}` and :math:`\Phi^+` are never
formed; :func:`support_consistent_dynamics` gives the explicit matrices for inspection and
tests.

The projectors are kept as orthonormal bases of their ranges, :math:`P_k = Z_k Z_k^T`, with
:math:`Z_0` the left singular vectors of :math:`C` of nonzero singular value. Since
:math:`B_k P_{k-1} = (B_k Z_{k-1}) Z_{k-1}^T`, the SVD of the small
:math:`B_k Z_{k-1} = U \Sigma Y^T` (:math:`m_k \times d_{k-1}`) has the same nonzero singular
values (hence the same rank test) and :math:`V = Z_{k-1} Y`, and
:math:`Z_k = Z_{k-1} Y_{\perp}` (the right singular vectors beyond the rank): no
:math:`n \times n` matrix is formed. What depends only on the state (the decompositions,
:math:`C^+`, :math:`F`, :math:`f_0` and the internal-force distribution below) is computed
once per state and shared by the solves of a tick (joint-limit activation, task blending).

**Internal forces.** Torques in the null space of :math:`C` (that of :math:`\Phi`) move nothing
and only change :math:`f`: with two feet on the ground they squeeze or twist the feet against
each other. ``distribute_forces=True`` (default) adds a last least-squares level there that
minimizes the weighted contact forces :math:`\|D f\|^2` (tangential forces and foot moments
weighted up), which keeps the solution away from the friction-cone and centre-of-pressure
bounds without changing the motion; violations are still checked and reported. With
:math:`N_c` an orthonormal basis of that null space, :math:`\Gamma \mathrel{+}= N_c y`, y the
minimum-norm least-squares solution of :math:`D(f + F N_c y) = 0`.

**Task switching.** A task whose activation :math:`\alpha \in [0, 1]` is ramped over a set time
(:meth:`WholeBodyController.switch`, a smoothstep) contributes
:math:`\Gamma = \Gamma_{\text{without}} + \alpha(\Gamma_{\text{with}} - \Gamma_{\text{without}})`,
so the torque changes continuously, at a rate bounded by
:math:`\tfrac{3}{2}\|\Gamma_{\text{with}} - \Gamma_{\text{without}}\| / T_{\text{ramp}}`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_matrix, as_vector, positive
from taskprio.errors import TaskprioError, UnknownNameError
from taskprio.hierarchy import LevelDiagnostics, Problem, Solution, resolve
from taskprio.hierarchy.problem import check_backend
from taskprio.inverses import InversePolicy, InverseSpec, Pinv, as_policies
from taskprio.robot import Robot
from taskprio.sim.base import CommandKind, ControlOutput
from taskprio.stack import Stack

__all__ = [
    "FOOT_CONTACTS",
    "HQP_MISSING",
    "Contact",
    "ContactReport",
    "ForceConstraints",
    "SupportFactorization",
    "WholeBodyController",
    "WholeBodyResult",
    "contact_report",
    "factorize_support",
    "foot_contacts",
    "force_constraints",
    "resolve_wholebody",
    "support_consistent_dynamics",
    "support_jacobian",
    "support_margin",
    "support_polygon",
]

Array = NDArray[np.float64]
ContactKind = Literal["6d", "point"]

_gesdd = scipy.linalg.lapack.dgesdd

#: Number of velocity coordinates of a free-flyer base (unactuated).
BASE_DOF = 6

#: Relative threshold below which a singular value of :math:`C` or :math:`W` counts as zero:
#: far above round-off of the Cholesky solves, far below any physical singular value.
RANK_RCOND = 1e-10

#: Default contact damping :math:`K_c` [1/s]: decays a measured contact velocity in ~ 20 ms.
CONTACT_DAMPING = 50.0

#: Default friction coefficient of the contacts (rubber soles on a floor).
FRICTION = 0.8

#: Tolerance [N] below which a normal force counts as zero for the CoP computation.
NORMAL_FORCE_TOL = 1e-6

#: Weights of :math:`\|D f\|^2` in the internal-force distribution: tangential force and foot
#: moments are what the friction cone and the CoP bound limit, the normal force is free.
TANGENTIAL_WEIGHT = 1.0
NORMAL_WEIGHT = 0.05
MOMENT_WEIGHT = 10.0  # [1/m]: a moment of 0.1 N m counts as a 1 N tangential force.


# ---------------------------------------------------------------------------------- contacts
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
            rows.append(J[:3] - _skew(rw) @ J[3:])
            drifts.append(drift[:3] + np.cross(drift[3:], rw) + np.cross(w, np.cross(w, rw)))
        return np.vstack(rows), np.concatenate(drifts)

    def world_points(self, robot: Robot) -> Array:
        """The contact points in the world [m], shape (k, 3)."""
        T = robot.data.oMf[robot.frame_id(self.frame)]
        return np.asarray(self.points @ np.asarray(T.rotation).T + np.asarray(T.translation))


def _skew(a: Array) -> Array:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def _cross(a: Array, b: Array) -> Array:
    """Cross product a x b of two 3-vectors (np.cross costs ~10 us of dispatch at this size)."""
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def _rectangle(x_back: float, x_front: float, half_width: float, z: float) -> Array:
    return np.array(
        [
            [x_front, half_width, z],
            [x_front, -half_width, z],
            [x_back, -half_width, z],
            [x_back, half_width, z],
        ]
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
            np.array(
                [
                    [0.12, 0.03, -0.035],
                    [0.12, -0.03, -0.035],
                    [-0.05, -0.025, -0.035],
                    [-0.05, 0.025, -0.035],
                ]
            ),
        ),
        (
            "right_foot",
            "right_ankle_roll_link",
            np.array(
                [
                    [0.12, 0.03, -0.035],
                    [0.12, -0.03, -0.035],
                    [-0.05, -0.025, -0.035],
                    [-0.05, 0.025, -0.035],
                ]
            ),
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


# ---------------------------------------------------------------------------------- dynamics
@dataclass(frozen=True)
class SupportConsistentDynamics:
    r"""The explicit support-consistent matrices (for inspection and tests; n = nv).

    Attributes:
        support_inertia: :math:`\Lambda_s = (J_s A^{-1} J_s^T)^+` (m_s, m_s).
        support_inverse: :math:`\bar J_s = A^{-1} J_s^T \Lambda_s` (n, m_s).
        null_space: :math:`N_s = I - \bar J_s J_s` (n, n).
        phi: :math:`\Phi = S N_s A^{-1} N_s^T S^T` (n_a, n_a).
        sn_inverse: :math:`\overline{S N_s} = A^{-1} N_s^T S^T \Phi^+` (n, n_a).
        free_acceleration: :math:`\ddot q_0 = -A^{-1} N_s^T h + \bar J_s c_s` (n,), the
            acceleration at zero torque.
        selection: :math:`S` (n_a, n).
    """

    support_inertia: Array
    support_inverse: Array
    null_space: Array
    phi: Array
    sn_inverse: Array
    free_acceleration: Array
    selection: Array


def selection_matrix(nv: int, n_base: int = BASE_DOF) -> Array:
    r""":math:`S = [0\; I]` (nv - n_base, nv) selecting the actuated coordinates."""
    S = np.zeros((nv - n_base, nv))
    S[:, n_base:] = np.eye(nv - n_base)
    return S


def support_consistent_dynamics(
    mass_matrix: ArrayLike,
    bias: ArrayLike,
    support: ArrayLike,
    support_acceleration: ArrayLike,
    *,
    n_base: int = BASE_DOF,
    rcond: float = RANK_RCOND,
) -> SupportConsistentDynamics:
    r"""The support-consistent matrices, formed explicitly with :math:`A^{-1}` (naive reference).

    Args:
        mass_matrix: A (n, n) [kg, kg m^2].
        bias: h = C qdot + g (n,) [N, N m].
        support: J_s (m_s, n).
        support_acceleration: :math:`c_s` (m_s,), the commanded :math:`J_s \ddot q`.
        n_base: number of unactuated (base) coordinates, first in q's tangent.
        rcond: relative threshold of the pseudo-inverses.
    """
    A = as_matrix(mass_matrix, "mass_matrix")
    n = A.shape[0]
    h = as_vector(bias, "bias", size=n)
    Js = as_matrix(support, "support", cols=n)
    cs = as_vector(support_acceleration, "support_acceleration", size=Js.shape[0])
    Ainv: Array = np.asarray(np.linalg.inv(A), dtype=float)
    Lam: Array = np.asarray(np.linalg.pinv(Js @ Ainv @ Js.T, rcond=rcond, hermitian=True), float)
    Jbar = Ainv @ Js.T @ Lam
    Ns = np.eye(n) - Jbar @ Js
    S = selection_matrix(n, n_base)
    phi = S @ Ns @ Ainv @ Ns.T @ S.T
    phi = 0.5 * (phi + phi.T)
    sn: Array = (
        Ainv @ Ns.T @ S.T @ np.asarray(np.linalg.pinv(phi, rcond=rcond, hermitian=True), float)
    )
    qdd0 = -Ainv @ Ns.T @ h + Jbar @ cs
    return SupportConsistentDynamics(Lam, Jbar, Ns, phi, sn, qdd0, S)


@dataclass(frozen=True)
class WholeBodyResult:
    r"""Result of :func:`resolve_wholebody`.

    Attributes:
        tau: generalized forces (n,), :math:`S^T \Gamma`: exactly zero on the base coordinates.
        qddot: the joint acceleration these torques produce under the model and the contacts.
        contact_forces: :math:`f` (m_s,), the forces the floor exerts, in the support
            Jacobian's coordinates (see :class:`Contact`).
        levels: one :class:`~taskprio.hierarchy.LevelDiagnostics` per level (residual
            :math:`J_k \ddot q - a_k`).
        support_rank: rank of :math:`J_s` (independent contact constraints).
        torque_rank: rank of :math:`\Phi` (independent accelerations the torques produce).
        force_slack: with force constraints, the largest violation [N or N m] the QP had to
            accept (0 when the strict levels leave room for forces inside the cone).
        backend: the path that resolved the levels: ``"reference"`` or ``"compiled"``.
        handed_over: True when the engine gave the levels to the reference.
    """

    tau: Array
    qddot: Array
    contact_forces: Array
    levels: tuple[LevelDiagnostics, ...]
    support_rank: int
    torque_rank: int
    force_slack: float = 0.0
    backend: str = "reference"
    handed_over: bool = False


def _svd(a: Array, full_matrices: bool) -> tuple[Array, Array, Array]:
    """``np.linalg.svd(a, full_matrices)`` of a nonempty matrix by LAPACK's gesdd directly.

    NumPy's wrapper costs 4-8 us per call at these sizes. Applied to :math:`a^T`, which is in
    Fortran order for a C-ordered a. Falls back to NumPy (which raises) if gesdd does not
    converge.
    """
    ut, s, vtt, info = _gesdd(a.T, full_matrices=int(full_matrices))
    if info != 0:
        return np.linalg.svd(a, full_matrices=full_matrices)
    return vtt.T, s, ut.T


def _svd_rank(a: Array, rcond: float) -> tuple[Array, Array, Array, int]:
    if a.size == 0:
        k = min(a.shape)
        return np.zeros((a.shape[0], k)), np.zeros(k), np.zeros((k, a.shape[1])), 0
    u, s, vt = _svd(a, False)
    rank = int(np.count_nonzero(s > rcond * s[0])) if s[0] > 0 else 0
    return u, s, vt, rank


@dataclass(frozen=True)
class SupportFactorization:
    r"""The per-state decompositions of :func:`resolve_wholebody` (module docstring).

    Reusable by several solves at the same state (joint-limit activation, task blending).

    Attributes:
        linv: :math:`L^{-1}` with :math:`A = L L^T`.
        uw, sw, vw: the nonzero part of the SVD of :math:`W = J_s L^{-T}`.
        z0: :math:`z_0 = -P_s L^{-1} h + W^+ c_s`.
        uc, sc, vct: SVD of :math:`C = P_s L^{-1} S^T`: ``uc`` (n, rank) the orthonormal
            basis :math:`Z_0` of its range (the accelerations torques can produce), ``sc``
            and ``vct`` all singular values and right singular vectors.
        c_pinv: :math:`C^+` (n_a, n).
        force_map, force_offset: the contact forces are affine in the torques,
            :math:`f = F \Gamma + f_0` with :math:`F = -\Lambda_s J_s A^{-1} S^T` (m_s, n_a)
            and :math:`f_0 = \Lambda_s (c_s + J_s A^{-1} h)` (m_s,).
        support_rank, torque_rank: ranks of :math:`W` and :math:`C`.
    """

    linv: Array
    uw: Array
    sw: Array
    vw: Array
    z0: Array
    uc: Array
    sc: Array
    vct: Array
    c_pinv: Array
    force_map: Array
    force_offset: Array
    support_rank: int
    torque_rank: int


def factorize_support(
    mass_matrix: Array,
    bias: Array,
    support: Array,
    support_acceleration: Array,
    *,
    n_base: int = BASE_DOF,
) -> SupportFactorization:
    """Decompose the support-consistent dynamics at one state (validated inputs).

    Raises:
        TaskprioError: the mass matrix is not symmetric positive definite.
    """
    A, h, Js, cs = mass_matrix, bias, support, support_acceleration
    n = A.shape[0]
    L, info = scipy.linalg.lapack.dpotrf(0.5 * (A + A.T), lower=1, clean=1)
    if info != 0:
        raise TaskprioError("mass_matrix must be symmetric positive definite")
    # L^{-1} once (LAPACK trtri, a few microseconds); every solve is then a product, which
    # is far cheaper than repeated triangular solves at these sizes.
    Linv, info = scipy.linalg.lapack.dtrtri(L, lower=1)
    if info != 0:
        raise TaskprioError("mass_matrix must be symmetric positive definite")
    # W = J_s L^{-T}; P_s = I - V_w V_w^T projects z onto the contact-consistent subspace.
    uw, sw, vwt, rs = (
        _svd_rank(Js @ Linv.T, RANK_RCOND)
        if Js.shape[0]
        else (np.zeros((0, 0)), np.zeros(0), np.zeros((0, n)), 0)
    )
    Vw = vwt[:rs]
    Uw = uw[:, :rs]
    sw = sw[:rs]
    Linv_S = np.array(Linv[:, n_base:])  # L^{-1} S^T
    Linv_h = Linv @ h
    Vw_S, Vw_h = Vw @ Linv_S, Vw @ Linv_h
    C = Linv_S - Vw.T @ Vw_S
    z0 = -(Linv_h - Vw.T @ Vw_h) + Vw.T @ ((Uw.T @ cs) / sw)
    uc, sc, vct, rc = _svd_rank(C, RANK_RCOND)
    Uc = uc[:, :rc]
    Cp = vct[:rc].T @ (Uc.T / sc[:rc, None])
    # f = Lambda_s (c_s - W L^{-1} (S^T Gamma - h)), Lambda_s = U_w S_w^-2 U_w^T.
    F = -(Uw / sw) @ Vw_S
    f0 = Uw @ ((Uw.T @ cs) / sw**2 + Vw_h / sw)
    return SupportFactorization(Linv, Uw, sw, Vw, z0, Uc, sc, vct, Cp, F, f0, rs, rc)


def _torque_map(fac: SupportFactorization, weights: Array | None) -> tuple[Array, Array]:
    r"""(T, c) with :math:`\Gamma = T (z - z_0) + c` for the accelerations z of a solve.

    Without weights :math:`T = C^+`, c = 0: the minimum-norm torque. With the diagonal of D,
    the internal-force distribution (module docstring) adds :math:`N_c y`, y the
    minimum-norm least-squares solution of :math:`D(f + K y) = 0`, :math:`K = F N_c`,
    that is :math:`\Gamma \mathrel{+}= G f` with :math:`G = -N_c (D K)^+ D`. It depends only
    on the state, so it is formed once for every solve there.
    """
    Cp, F, rc = fac.c_pinv, fac.force_map, fac.torque_rank
    n_a = Cp.shape[0]
    if weights is None or not F.shape[0] or rc == n_a:
        return Cp, np.zeros(n_a)
    Nc = fac.vct[rc:].T  # torques that move nothing (internal forces)
    u, s, vt, r = _svd_rank(weights[:, None] * (F @ Nc), RANK_RCOND)
    G = -(Nc @ vt[:r].T) @ ((u[:, :r].T / s[:r, None]) * weights)
    # Gamma + G f(Gamma) = (I + G F) Gamma + G f_0.
    return Cp + G @ (F @ Cp), G @ fac.force_offset


@dataclass(frozen=True)
class _Solution:
    """The accelerations of one solve.

    :meth:`finish` forms the torques, forces and level diagnostics.
    """

    z: Array
    qddot: Array
    gamma: Array | None  # set by the force level, else T (z - z0) + c
    slack: float
    levels: tuple[LevelDiagnostics, ...]  # of the engine's solve (residuals over active rows)
    active: NDArray[np.bool_]  # the rows the engine kept
    backend: str
    handed_over: bool

    def finish(self, fac: SupportFactorization, torque_map: tuple[Array, Array]) -> WholeBodyResult:
        T, c = torque_map
        gamma = T @ (self.z - fac.z0) + c if self.gamma is None else self.gamma
        f = fac.force_map @ gamma + fac.force_offset
        n = self.qddot.size
        tau = np.zeros(n)
        tau[n - gamma.size :] = gamma
        if not np.all(np.isfinite(tau)):
            raise TaskprioError(
                "resolve_wholebody produced non-finite torques: ill-conditioned model"
            )
        return WholeBodyResult(
            tau,
            self.qddot,
            f,
            self.levels,
            fac.support_rank,
            fac.torque_rank,
            self.slack,
            self.backend,
            self.handed_over,
        )


def _reduced(
    B: Array,
    a: Array,
    sizes: Sequence[int],
    policies: Sequence[InversePolicy],
    modes: NDArray[np.int8] | None,
    z: Array,
    Z: Array,
    backend: str,
    every_removed: bool = False,
) -> tuple[Solution, Array]:
    r"""The levels (B, a) solved by the engine in the subspace :math:`z + Z y`.

    Z is orthonormal, the start's null space: levels :math:`B_k Z y = a_k - B_k z`, thresholds
    relative to :math:`\|B_k\|_F`. Returns the solution in y and :math:`z + Z y`. With
    ``every_removed`` the solution's ``removed`` rows include the last level's (a level without
    rows is appended: the recursion forms no projector after its last level).
    """
    if not sizes:
        empty = Solution(np.zeros(Z.shape[1]), (), np.ones(0, dtype=bool), Z[:0], "compiled", False)
        return empty, z
    offs = np.cumsum((0, *sizes))
    norms = np.array([float(np.linalg.norm(B[offs[k] : offs[k + 1]])) for k in range(len(sizes))])
    extra = (0,) if every_removed else ()
    problem = Problem(
        np.ascontiguousarray(B @ Z),
        a - B @ z,
        (*sizes, *extra),
        "nakamura",
        "exact",
        (*policies, *(Pinv(),) * len(extra)),
        None,
        modes,
        np.concatenate([norms, np.zeros(len(extra))]),
    )
    sol = resolve(problem, backend)
    # sigma_min reads 0 once a level has lost a direction of the full space (rank below
    # min(m_k, n)), as in the unreduced recursion, also where the subspace is the limit.
    n = B.shape[1]
    levels = tuple(
        d if d.rank >= min(m, n) or m == 0 else replace(d, sigma_min=0.0)
        for d, m in zip(sol.levels[: len(sizes)], sizes)
    )
    return replace(sol, levels=levels), z + Z @ sol.x


def _solve_levels(
    J: Array,
    target: Array,
    sizes: Sequence[int],
    policies: Sequence[InversePolicy],
    fac: SupportFactorization,
    constraints: ForceConstraints | None,
    relax_levels: int,
    weights: Array | None,
    modes: NDArray[np.int8] | None = None,
    backend: str = "auto",
) -> _Solution:
    """The recursion of the module docstring on the stacked rows J (m, n), a (m,) of the levels.

    ``sizes`` gives the rows of each level; ``modes`` marks set-based rows as in
    :class:`~taskprio.hierarchy.Problem`. The engine starts from :math:`z_0` in the range of C,
    then solves the force level if ``constraints`` (validated inputs; ``weights`` the diagonal
    of D there, None for ones).
    """
    B_all = J @ fac.linv.T  # B_k = J_k L^{-T}, stacked
    z0, U = fac.z0, fac.uc
    L = len(sizes)
    n_strict = max(0, L - relax_levels) if constraints is not None else L
    row_strict = int(sum(sizes[:n_strict]))
    rows, relaxed_rows = slice(0, row_strict), slice(row_strict, None)
    part = None if modes is None else modes[rows]
    sol, z = _reduced(
        B_all[rows],
        target[rows],
        sizes[:n_strict],
        policies[:n_strict],
        part,
        z0,
        U,
        backend,
        every_removed=constraints is not None,
    )
    levels = list(sol.levels)
    active = sol.active
    gamma: Array | None = None
    slack = 0.0
    if constraints is not None:
        # The free directions after the strict levels: the complement of the removed ones.
        Y = U
        if sol.removed.shape[0]:
            _, _, vt = np.linalg.svd(sol.removed, full_matrices=True)
            Y = U @ vt[sol.removed.shape[0] :].T
        part = None if modes is None else modes[relaxed_rows]
        rel, _ = _reduced(
            B_all[relaxed_rows],
            target[relaxed_rows],
            sizes[n_strict:],
            policies[n_strict:],
            part,
            z,
            Y,
            backend,
        )
        d = np.ones(fac.force_map.shape[0]) if weights is None else weights
        # Free torques: those moving z within the range of P after the strict levels (its
        # basis Y), and the internal-force torques N_c that move nothing.
        F, f0, Cp = fac.force_map, fac.force_offset, fac.c_pinv
        gamma_s = Cp @ (z - z0)
        f_s = F @ gamma_s + f0
        T = np.hstack([Cp @ Y, fac.vct[fac.torque_rank :].T])
        K = F @ T  # df / dw
        relaxed = B_all[relaxed_rows]
        Bu = np.hstack([relaxed @ Y, np.zeros((relaxed.shape[0], T.shape[1] - Y.shape[1]))])
        w, slack = _force_qp(
            Bu,
            relaxed @ z - target[relaxed_rows],
            d[:, None] * K,
            d * f_s,
            constraints.matrix @ K,
            constraints.bound - constraints.matrix @ f_s,
        )
        gamma = gamma_s + T @ w
        z = z + Y @ w[: Y.shape[1]]
        # The QP moves z in the strict levels' null space: only the relaxed residuals change.
        res = relaxed @ z - target[relaxed_rows]
        row = 0
        for k, m in enumerate(sizes[n_strict:]):
            dk = rel.levels[k]
            rk = res[row : row + m]
            if part is not None:
                rk = rk[rel.active[row : row + m]]
            levels.append(LevelDiagnostics(dk.sigma_min, dk.damping, dk.rank, rk))
            row += m
        active = np.concatenate([active, rel.active])
    qddot = fac.linv.T @ z
    return _Solution(z, qddot, gamma, slack, tuple(levels), active, sol.backend, sol.handed_over)


def resolve_wholebody(
    levels: Sequence[tuple[ArrayLike, ArrayLike]],
    *,
    mass_matrix: ArrayLike,
    bias: ArrayLike,
    support: ArrayLike,
    support_acceleration: ArrayLike,
    n_base: int = BASE_DOF,
    inverse: InverseSpec | Sequence[InverseSpec] | None = "pinv",
    force_weights: ArrayLike | None = None,
    factorization: SupportFactorization | None = None,
    force_constraints: ForceConstraints | None = None,
    relax_levels: int = 1,
    backend: str = "auto",
) -> WholeBodyResult:
    r"""Actuated torques for prioritized task accelerations under contacts (Sentis 2005).

    See the module docstring for the recursion. Pure numerics: matrices in, result out.

    Args:
        levels: ``(J_k, a_k)`` highest priority first: J_k (m_k, n), :math:`a_k = \ddot x^*_k -
            \dot J_k \dot q` (m_k,) in the task's units (m/s^2, rad/s^2). May be empty (the
            torque then only keeps the contacts, :math:`\Gamma = 0` up to internal forces).
        mass_matrix: A (n, n), symmetric positive definite [kg, kg m^2].
        bias: h = C qdot + g (n,) [N, N m].
        support: :math:`J_s` (m_s, n), from :func:`support_jacobian` (m_s may be 0: flight).
        support_acceleration: :math:`c_s` (m_s,), the commanded :math:`J_s \ddot q`
            (:math:`-\dot J_s \dot q` for contacts that hold).
        n_base: unactuated coordinates, first in the tangent (6 for a free flyer).
        inverse: ``"pinv"`` or a policy for each level's :math:`(J^*_{k|p}\Phi J^{*T}_{k|p})`
            (default the exact :class:`~taskprio.inverses.Pinv` with the pseudo-inverse
            fallback; None means the same); one or one per level.
        force_weights: diagonal of D (m_s,) for the internal-force distribution
            :math:`\min \|D f\|^2` in the null space of :math:`\Phi`; None: no distribution
            (minimum-norm torque).
        factorization: :func:`factorize_support` of these same inputs, to reuse between
            solves at one state (then ``mass_matrix``, ``bias``, ``support`` and
            ``support_acceleration`` are not decomposed again).
        force_constraints: :math:`G f \le h_f` (:func:`force_constraints`): the force level of
            the module docstring, solved as a QP over the internal forces and the freedom of
            the lowest ``relax_levels`` levels (a QP through qpsolvers). None: forces only
            reported.
        relax_levels: how many of the lowest levels the force level may override (>= 0;
            those levels are then met in the least-squares sense together, without priority
            among them).
        backend: ``"auto"``, ``"reference"`` or ``"compiled"``: which implementation of the
            recursion runs (started from :math:`z_0` in the range of C).

    Returns:
        :class:`WholeBodyResult`.

    Raises:
        TaskprioError: bad shapes, a level without rows, non-finite entries, a mass matrix
            that is not SPD.
    """
    A = as_matrix(mass_matrix, "mass_matrix")
    n = A.shape[0]
    if A.shape != (n, n):
        raise TaskprioError(f"mass_matrix must be square, got shape {A.shape}")
    if not 0 <= n_base < n:
        raise TaskprioError(f"n_base must be in [0, {n}), got {n_base}")
    h = as_vector(bias, "bias", size=n)
    Js = as_matrix(np.reshape(np.asarray(support, dtype=float), (-1, n)), "support", cols=n)
    cs = as_vector(support_acceleration, "support_acceleration", size=Js.shape[0])
    mats = [
        (
            as_matrix(J, f"levels[{k}] Jacobian", cols=n),
            as_vector(a, f"levels[{k}] target"),
        )
        for k, (J, a) in enumerate(levels)
    ]
    for k, (J, a) in enumerate(mats):
        if J.shape[0] != a.shape[0]:
            raise TaskprioError(f"levels[{k}]: Jacobian has {J.shape[0]} rows, target {a.shape[0]}")
        if J.shape[0] == 0:
            raise TaskprioError(f"levels[{k}] has zero rows: drop inactive levels before resolving")
    policies = as_policies("pinv" if inverse is None else inverse, len(mats))
    check_backend(backend)
    if relax_levels < 0:
        raise TaskprioError(f"relax_levels must be >= 0, got {relax_levels}")
    d = None if force_weights is None else as_vector(force_weights, "force_weights", size=cs.size)
    fac = factorize_support(A, h, Js, cs, n_base=n_base) if factorization is None else factorization
    constraints = force_constraints if Js.shape[0] else None
    J_all = np.vstack([J for J, _ in mats]) if mats else np.zeros((0, n))
    a_all = np.concatenate([a for _, a in mats]) if mats else np.zeros(0)
    sizes = [J.shape[0] for J, _ in mats]
    sol = _solve_levels(
        J_all, a_all, sizes, policies, fac, constraints, relax_levels, d, backend=backend
    )
    return sol.finish(fac, _torque_map(fac, d if constraints is None else None))


# ---------------------------------------------------------------------------------- force level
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
            Mc = np.hstack([_skew(o - centre), np.eye(3)])
            cop = (R.T @ _skew(n))[:2] @ Mc  # (2, 6)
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


def _force_qp(
    Bu: Array, r0: Array, Kd: Array, fd0: Array, G: Array, h: Array
) -> tuple[Array, float]:
    r"""Solve the force level over the free torques w (the QP of the module docstring).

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


# ---------------------------------------------------------------------------------- reports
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


def convex_hull(points: ArrayLike) -> Array:
    """Convex hull of 2-D points, counter-clockwise, shape (k, 2) (Andrew's monotone chain)."""
    # Python floats: a few points, for which NumPy's per-call cost dominates.
    pts = sorted(set(map(tuple, np.asarray(points, dtype=float).reshape(-1, 2).tolist())))
    if len(pts) <= 2:
        return np.array(pts, dtype=float).reshape(-1, 2)

    def cross(o: tuple[float, ...], a: tuple[float, ...], b: tuple[float, ...]) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple[float, ...]] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list[tuple[float, ...]] = []
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def support_margin(point: ArrayLike, polygon: ArrayLike) -> float:
    """Signed distance [m] of a 2-D point to a convex CCW polygon: > 0 inside, < 0 outside."""
    p = np.asarray(point, dtype=float)[:2]
    poly = np.asarray(polygon, dtype=float)
    if len(poly) < 3:
        return -math.inf
    return _margin(float(p[0]), float(p[1]), poly.tolist())


def _margin(px: float, py: float, polygon: list[list[float]]) -> float:
    """:func:`support_margin` on Python floats (a polygon of at least 3 vertices)."""
    margin = math.inf
    outside2 = 0.0  # the largest squared distance to an edge segment the point is outside of
    ax, ay = polygon[-1]
    for bx, by in polygon:
        ex, ey = bx - ax, by - ay
        length2 = ex * ex + ey * ey
        rx, ry = px - ax, py - ay
        # CCW: the interior is on the left of every edge.
        d = (ex * ry - ey * rx) / math.sqrt(length2)
        margin = min(margin, d)
        if d < 0:
            s = min(max((rx * ex + ry * ey) / length2, 0.0), 1.0)
            gx, gy = rx - s * ex, ry - s * ey
            outside2 = max(outside2, gx * gx + gy * gy)
        ax, ay = bx, by
    return margin if margin >= 0 else -math.sqrt(outside2)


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
            w, fn_i, uni[i], fric[i], local = _flat_foot(
                T.rotation.tolist(), T.translation.tolist(), c, fc.tolist()
            )
            wrench[i] = w
            fn[i] = fn_i
            if local is not None:
                cop[i] = local
                copv[i] = max(0.0, -_margin(local[0], local[1], c._polygon_list))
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


def _flat_foot(
    R: list[list[float]], o: list[float], c: Contact, fc: list[float]
) -> tuple[list[float], float, float, float, tuple[float, float] | None]:
    """:func:`contact_report` of one 6-D contact on Python floats.

    The contact is given by the rotation R and origin o of its frame and the wrench
    fc = [F; M about o]. Returns the wrench [F; M about the sole centre], the normal force, the
    unilateral and friction violations and the CoP in the sole frame's (x, y) (None when the
    normal force is below :data:`NORMAL_FORCE_TOL`).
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
    return wrench, fn, max(0.0, -fn), max(0.0, ft - c.friction * fn), local


def force_weights(contacts: Sequence[Contact]) -> Array:
    """Diagonal of D for the internal-force distribution (module docstring), shape (m_s,)."""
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


# ---------------------------------------------------------------------------------- controller
@dataclass
class _Ramp:
    start: float
    duration: float
    begin: float
    end: float

    def value(self, t: float) -> float:
        if t < self.start:
            return self.begin
        if self.duration <= 0.0 or t >= self.start + self.duration:
            return self.end
        s = (t - self.start) / self.duration
        smooth = s * s * (3.0 - 2.0 * s)  # C^1 smoothstep: zero rate at both ends
        return self.begin + (self.end - self.begin) * smooth


class _Schedule:
    """A task's activation over time: an initial value and ramps in time order."""

    def __init__(self, initial: float) -> None:
        self.initial = initial
        self.ramps: list[_Ramp] = []

    def value(self, t: float) -> float:
        out = self.initial
        for r in self.ramps:
            if t < r.start:
                break
            out = r.value(t)
        return out

    def add(self, start: float, duration: float, end: float) -> None:
        # A new switch overrides the ramps scheduled after it and starts from the value the
        # activation has at its start (so a ramp interrupted midway continues smoothly).
        begin = self.value(start)
        # A running ramp is cut there: value() uses the latest ramp that has started.
        self.ramps = [r for r in self.ramps if r.start < start]
        self.ramps.append(_Ramp(start, duration, begin, end))


class WholeBodyController:
    r"""Whole-body torque controller of a floating-base robot on its contacts.

    Every tick: :meth:`Robot.update` at the measured (q, v), the support Jacobian of
    ``contacts``, the stack's levels (tasks weighted by their activation), then
    :func:`resolve_wholebody`. Implements the :class:`~taskprio.sim.base.Controller` protocol
    with ``command_kind = "torque"``: the command is the (nv,) generalized force with zeros on
    the 6 base coordinates.

    Suggested stack (highest first): joint limits; balance (:class:`~taskprio.tasks.ComTask`,
    optionally a trunk orientation); operational tasks (hands, head); posture. The contacts are
    above all of them: they are built into :math:`N_s`.

    Args:
        robot: the controller's model (floating base); it is updated every tick.
        stack: the :class:`~taskprio.stack.Stack` of levels (the same object as for fixed-base
            robots; its ``inverse`` setting is not used, see ``inverse``).
        contacts: the contacts that hold (at least one for a standing robot).
        contact_damping: :math:`K_c` [1/s] in :math:`c_s = -\dot J_s v - K_c J_s v`.
        inverse: inverse policy, one or one per level; None (default): the stack's.
        distribute_forces: minimize the weighted contact forces in the internal-force null
            space (module docstring).
        torque_limits: (nv,) symmetric bounds [N m]; default the robot's (``inf`` where none);
            the command is clipped and the clipped joints counted in ``extras["saturated"]``.
        inactive: names of tasks that start switched off (activation 0).
        keep_forces_inside: add the force level (:func:`force_constraints`): the contact
            forces are kept unilateral, inside the linearized friction cones and with the CoP
            inside the soles, by the internal forces and the freedom of the lowest
            ``relax_levels`` levels (a QP through qpsolvers and daqp).
        relax_levels: levels the force level may override, counted from the lowest.
        min_normal_force: smallest normal force [N] the force level keeps per contact.

    Extras recorded per tick: ``com`` (3,) [m]; ``contact_wrench`` (n_c, 6); ``normal_force``,
    ``unilateral_violation``, ``friction_violation`` [N], ``cop_violation`` [m] (n_c,)
    (:class:`ContactReport`); ``support_margin`` (1,) [m] signed distance of the CoM's ground
    projection to the support polygon (> 0 inside); ``contact_speed`` (1,) [m/s, rad/s]
    :math:`\|J_s v\|`; ``saturated`` (1,) number of clipped joints; ``force_slack`` (1,)
    the force level's largest accepted violation (0 without it); ``activation``
    (n_tasks,) in the order of ``stack.tasks``.
    """

    command_kind: CommandKind = "torque"

    def __init__(
        self,
        robot: Robot,
        stack: Stack,
        contacts: Sequence[Contact],
        *,
        contact_damping: float = CONTACT_DAMPING,
        inverse: InverseSpec | Sequence[InverseSpec] | None = None,
        distribute_forces: bool = True,
        torque_limits: ArrayLike | None = None,
        inactive: Sequence[str] = (),
        keep_forces_inside: bool = False,
        relax_levels: int = 1,
        min_normal_force: float = MIN_NORMAL_FORCE,
    ) -> None:
        if not robot.floating_base:
            raise TaskprioError(
                f"robot {robot.name!r} has a fixed base; the whole-body controller needs a "
                "free-flyer root (Robot.from_example_robot_data(name, floating_base=True))"
            )
        if len(stack) == 0:
            raise TaskprioError("the stack is empty: add at least one level")
        stack.check(robot)
        for c in contacts:
            robot.frame_id(c.frame)
        names = [c.name for c in contacts]
        if len(set(names)) != len(names):
            raise TaskprioError(f"contact names must be unique, got {names}")
        self.robot = robot
        self.stack = stack
        self.contacts = list(contacts)
        self.contact_damping = positive(contact_damping, "contact_damping", allow_zero=True)
        self.inverse = inverse
        self.distribute_forces = distribute_forces
        self.keep_forces_inside = keep_forces_inside
        if relax_levels < 0:
            raise TaskprioError(f"relax_levels must be >= 0, got {relax_levels}")
        self.relax_levels = int(relax_levels)
        self.min_normal_force = positive(min_normal_force, "min_normal_force", allow_zero=True)
        if keep_forces_inside:
            try:
                import qpsolvers  # noqa: F401
            except ImportError as e:
                raise TaskprioError(HQP_MISSING) from e
        self._constraints: ForceConstraints | None = None
        self._support: Array = np.zeros((0, robot.nv))
        lim = (
            robot.torque_limits
            if torque_limits is None
            else as_vector(torque_limits, "torque_limits", size=robot.nv)
        )
        self.torque_limits = np.array(lim, dtype=float)
        self.torque_limits[:BASE_DOF] = np.inf
        self._force_weights = force_weights(self.contacts)
        task_names = [t.name for t in stack.tasks]
        self._ramps: dict[str, _Schedule] = {n: _Schedule(1.0) for n in task_names}
        for name in inactive:
            if name not in self._ramps:
                raise UnknownNameError("task", name, task_names)
            self._ramps[name] = _Schedule(0.0)
        self.last_result: WholeBodyResult | None = None
        self.last_report: ContactReport | None = None
        self._factorization: SupportFactorization | None = None
        self._torques: tuple[Array, Array] = (np.zeros((0, 0)), np.zeros(0))
        #: Names of the stack's levels (refreshed every tick).
        self.level_names: list[str] = stack.level_names

    # ------------------------------------------------------------------ activation
    def activation(self, name: str, t: float) -> float:
        """Activation in [0, 1] of task ``name`` at time t [s]."""
        if name not in self._ramps:
            raise UnknownNameError("task", name, self._ramps)
        return self._ramps[name].value(t)

    def switch(self, name: str, on: bool, *, start: float, duration: float = 0.5) -> None:
        """Ramp task ``name`` on (to 1) or off (to 0) from time ``start`` over ``duration`` [s].

        The ramp is a smoothstep from the activation the task has at ``start``; switches can
        be scheduled ahead (on at 1 s, off at 7 s); a switch replaces those scheduled after
        its ``start``.
        """
        if name not in self._ramps:
            raise UnknownNameError("task", name, self._ramps)
        duration = positive(duration, "duration", allow_zero=True)
        self._ramps[name].add(float(start), duration, 1.0 if on else 0.0)

    # ------------------------------------------------------------------ solve
    def _solve(self, active: set[str]) -> tuple[WholeBodyResult, list[int], list[Array]]:
        """Solve the active tasks on the support, on this tick's factorization.

        Set-based joint limits are activated by the engine (Moe et al. 2016).
        """
        fac = self._factorization
        if fac is None:
            raise TaskprioError("the whole-body controller has no factorization: call solve(t)")
        weights = self._force_weights if self.distribute_forces else None
        problem = self.stack.build(self.robot, acceleration=True, include=active)
        policies = (
            problem.policies
            if self.inverse is None
            else tuple(as_policies(self.inverse, len(problem.sizes)))
        )
        sol = _solve_levels(
            problem.J,
            problem.b,
            problem.sizes,
            policies,
            fac,
            self._constraints,
            self.relax_levels,
            weights,
            problem.modes,
            self.stack.backend,
        )
        self.stack.record_active(problem, sol.active)
        errors = Stack.errors(
            problem, Solution(sol.qddot, sol.levels, sol.active, np.zeros((0, 0)), "", False)
        )
        return sol.finish(fac, self._torques), list(range(len(problem.sizes))), list(errors)

    def solve(self, t: float) -> tuple[WholeBodyResult, list[int], list[Array]]:
        """Solve at the robot's current (updated) state for time t, activations blended.

        Returns:
            The blended :class:`WholeBodyResult` (its ``levels`` are those of the solve with
            every task of nonzero activation), the stack indices of its levels, and every
            stack level's errors.
        """
        robot = self.robot
        Js, drift = support_jacobian(robot, self.contacts)
        self._support = Js
        cs = -drift - self.contact_damping * (Js @ robot.v)
        self._constraints = (
            force_constraints(robot, self.contacts, min_normal_force=self.min_normal_force)
            if self.keep_forces_inside and self.contacts
            else None
        )
        # One decomposition per state, shared by every solve.
        fac = factorize_support(robot.mass_matrix, robot.nonlinear_effects, Js, cs)
        self._factorization = fac
        distribute = self.distribute_forces and self._constraints is None
        self._torques = _torque_map(fac, self._force_weights if distribute else None)
        alpha = {name: r.value(t) for name, r in self._ramps.items()}
        full = {n for n, a in alpha.items() if a > 0.0}
        partial = [n for n, a in alpha.items() if 0.0 < a < 1.0]
        res, index, errors = self._solve(full)
        if partial:
            base = {n for n, a in alpha.items() if a >= 1.0}
            r0, _, _ = self._solve(base)
            if len(partial) == 1:
                r_all = [res]
            else:
                r_all = [self._solve(base | {n})[0] for n in partial]
            w = [alpha[n] for n in partial]
            tau = r0.tau + sum((a * (r.tau - r0.tau) for a, r in zip(w, r_all)), np.zeros(robot.nv))
            qdd = r0.qddot + sum(
                (a * (r.qddot - r0.qddot) for a, r in zip(w, r_all)), np.zeros(robot.nv)
            )
            f = r0.contact_forces + sum(
                (a * (r.contact_forces - r0.contact_forces) for a, r in zip(w, r_all)),
                np.zeros_like(r0.contact_forces),
            )
            slack = max([r0.force_slack] + [r.force_slack for r in r_all])
            res = WholeBodyResult(
                tau,
                qdd,
                f,
                res.levels,
                res.support_rank,
                res.torque_rank,
                slack,
                res.backend,
                res.handed_over,
            )
        return res, index, errors

    def __call__(self, t: float, q: Array, v: Array) -> ControlOutput:
        """One tick: torques (nv,) with zeros on the base, diagnostics and extras."""
        robot = self.robot
        robot.update(q, v)
        self.level_names = self.stack.level_names
        self.stack.update_references(t)
        res, index, errors = self.solve(t)
        report = contact_report(robot, self.contacts, res.contact_forces)
        self.last_result, self.last_report = res, report
        tau = np.clip(res.tau, -self.torque_limits, self.torque_limits)
        saturated = int(np.count_nonzero(np.abs(res.tau) > self.torque_limits))
        L = len(self.stack)
        level_error = np.full(L, np.nan)
        sigma = np.full(L, np.inf)
        damping = np.zeros(L)
        for k, e in enumerate(errors):
            if e.size:
                level_error[k] = float(np.linalg.norm(e))
        for k, d in zip(index, res.levels):
            sigma[k] = d.sigma_min
            damping[k] = d.damping
        com = np.array(robot.com)
        Js = self._support
        margin = (
            support_margin(com[:2], support_polygon(robot, self.contacts))
            if self.contacts
            else -math.inf
        )
        extras = {
            "com": com,
            "contact_wrench": report.wrench,
            "normal_force": report.normal_force,
            "unilateral_violation": report.unilateral_violation,
            "friction_violation": report.friction_violation,
            "cop_violation": report.cop_violation,
            "support_margin": np.array([margin]),
            "contact_speed": np.array([float(np.linalg.norm(Js @ robot.v))]),
            "saturated": np.array([float(saturated)]),
            "force_slack": np.array([res.force_slack]),
            "activation": np.array([self._ramps[tk.name].value(t) for tk in self.stack.tasks]),
        }
        return ControlOutput(tau, level_error, sigma, damping, extras)
