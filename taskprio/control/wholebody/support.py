r"""Support-consistent dynamics of a floating base on its contacts (Sentis and Khatib 2005).

The explicit matrices (:func:`support_consistent_dynamics`, for inspection and tests) and the
per-state factorization the solver uses (:func:`factorize_support`, :math:`A^{-1}` never
formed), with the map from task accelerations to torques (:func:`torque_map`); the math is in
the docstring of :mod:`taskprio.control.wholebody`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_matrix, as_vector
from taskprio.errors import TaskprioError

__all__ = [
    "BASE_DOF",
    "RANK_RCOND",
    "SupportConsistentDynamics",
    "SupportFactorization",
    "factorize_support",
    "selection_matrix",
    "support_consistent_dynamics",
    "svd_rank",
    "torque_map",
]

Array = NDArray[np.float64]

_gesdd = scipy.linalg.lapack.dgesdd

#: Number of velocity coordinates of a free-flyer base (unactuated).
BASE_DOF = 6

#: Relative threshold below which a singular value of :math:`C` or :math:`W` counts as zero:
#: far above round-off of the Cholesky solves, far below any physical singular value.
RANK_RCOND = 1e-10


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


def svd_rank(a: Array, rcond: float) -> tuple[Array, Array, Array, int]:
    """Thin SVD (u, s, vt) of a and its rank: singular values above ``rcond`` times the largest."""
    if a.size == 0:
        k = min(a.shape)
        return np.zeros((a.shape[0], k)), np.zeros(k), np.zeros((k, a.shape[1])), 0
    u, s, vt = _svd(a, False)
    rank = int(np.count_nonzero(s > rcond * s[0])) if s[0] > 0 else 0
    return u, s, vt, rank


@dataclass(frozen=True)
class SupportFactorization:
    r"""The per-state decompositions of the solver (see :mod:`taskprio.control.wholebody`).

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
        svd_rank(Js @ Linv.T, RANK_RCOND)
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
    uc, sc, vct, rc = svd_rank(C, RANK_RCOND)
    Uc = uc[:, :rc]
    Cp = vct[:rc].T @ (Uc.T / sc[:rc, None])
    # f = Lambda_s (c_s - W L^{-1} (S^T Gamma - h)), Lambda_s = U_w S_w^-2 U_w^T.
    F = -(Uw / sw) @ Vw_S
    f0 = Uw @ ((Uw.T @ cs) / sw**2 + Vw_h / sw)
    return SupportFactorization(Linv, Uw, sw, Vw, z0, Uc, sc, vct, Cp, F, f0, rs, rc)


def torque_map(fac: SupportFactorization, weights: Array | None) -> tuple[Array, Array]:
    r"""(T, c) with :math:`\Gamma = T (z - z_0) + c` for the accelerations z of a solve.

    Without weights :math:`T = C^+`, c = 0: the minimum-norm torque. With the diagonal of D,
    the internal-force distribution (:mod:`~taskprio.control.wholebody`) adds :math:`N_c y`, y the
    minimum-norm least-squares solution of :math:`D(f + K y) = 0`, :math:`K = F N_c`,
    that is :math:`\Gamma \mathrel{+}= G f` with :math:`G = -N_c (D K)^+ D`. It depends only
    on the state, so it is formed once for every solve there.
    """
    Cp, F, rc = fac.c_pinv, fac.force_map, fac.torque_rank
    n_a = Cp.shape[0]
    if weights is None or not F.shape[0] or rc == n_a:
        return Cp, np.zeros(n_a)
    Nc = fac.vct[rc:].T  # torques that move nothing (internal forces)
    u, s, vt, r = svd_rank(weights[:, None] * (F @ Nc), RANK_RCOND)
    G = -(Nc @ vt[:r].T) @ ((u[:, :r].T / s[:r, None]) * weights)
    # Gamma + G f(Gamma) = (I + G F) Gamma + G f_0.
    return Cp + G @ (F @ Cp), G @ fac.force_offset
