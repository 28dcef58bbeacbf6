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

**Modules.** :mod:`~taskprio.control.wholebody.contacts` (contacts and their rows),
:mod:`~taskprio.control.wholebody.support` (support-consistent dynamics, the factorization),
:mod:`~taskprio.control.wholebody.resolve` (the levels on the support),
:mod:`~taskprio.control.wholebody.forces` (the contact-force rows),
:mod:`~taskprio.control.wholebody.constrained` (contact forces and torque limits as levels of
the hierarchy, solved by :func:`~taskprio.hierarchy.resolve_hqp`),
:mod:`~taskprio.control.wholebody.polygon` and :mod:`~taskprio.control.wholebody.report`
(support polygon, contact-force checks), :mod:`~taskprio.control.wholebody.controller`.

**Task switching.** A task whose activation :math:`\alpha \in [0, 1]` is ramped over a set time
(:meth:`WholeBodyController.switch`, a smoothstep) contributes
:math:`\Gamma = \Gamma_{\text{without}} + \alpha(\Gamma_{\text{with}} - \Gamma_{\text{without}})`,
so the torque changes continuously, at a rate bounded by
:math:`\tfrac{3}{2}\|\Gamma_{\text{with}} - \Gamma_{\text{without}}\| / T_{\text{ramp}}`.
"""

from taskprio.control.wholebody.contacts import (
    FOOT_CONTACTS,
    FRICTION,
    NORMAL_FORCE_TOL,
    Contact,
    ContactKind,
    foot_contacts,
    support_jacobian,
)
from taskprio.control.wholebody.controller import CONTACT_DAMPING, WholeBodyController
from taskprio.control.wholebody.forces import (
    FORCE_COST,
    FRICTION_FACETS,
    HQP_MISSING,
    MIN_NORMAL_FORCE,
    MOMENT_WEIGHT,
    NORMAL_WEIGHT,
    QP_REGULARIZATION,
    SLACK_COST,
    TANGENTIAL_WEIGHT,
    ForceConstraints,
    force_constraints,
    force_weights,
)
from taskprio.control.wholebody.polygon import convex_hull, support_margin
from taskprio.control.wholebody.report import ContactReport, contact_report, support_polygon
from taskprio.control.wholebody.resolve import WholeBodyResult, resolve_wholebody
from taskprio.control.wholebody.support import (
    BASE_DOF,
    RANK_RCOND,
    SupportConsistentDynamics,
    SupportFactorization,
    factorize_support,
    selection_matrix,
    support_consistent_dynamics,
)

__all__ = [
    "BASE_DOF",
    "CONTACT_DAMPING",
    "FOOT_CONTACTS",
    "FORCE_COST",
    "FRICTION",
    "FRICTION_FACETS",
    "HQP_MISSING",
    "MIN_NORMAL_FORCE",
    "MOMENT_WEIGHT",
    "NORMAL_FORCE_TOL",
    "NORMAL_WEIGHT",
    "QP_REGULARIZATION",
    "RANK_RCOND",
    "SLACK_COST",
    "TANGENTIAL_WEIGHT",
    "Contact",
    "ContactKind",
    "ContactReport",
    "ForceConstraints",
    "SupportConsistentDynamics",
    "SupportFactorization",
    "WholeBodyController",
    "WholeBodyResult",
    "contact_report",
    "convex_hull",
    "factorize_support",
    "foot_contacts",
    "force_constraints",
    "force_weights",
    "resolve_wholebody",
    "selection_matrix",
    "support_consistent_dynamics",
    "support_jacobian",
    "support_margin",
    "support_polygon",
]
