r"""The levels resolved on the support: the engine started in the support basis.

:func:`resolve_wholebody` (pure numerics) and :func:`solve_levels`, which the controller calls
on its per-state factorization; the recursion is in the docstring of
:mod:`taskprio.control.wholebody`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_matrix, as_vector
from taskprio.control.wholebody.forces import ForceConstraints, force_qp
from taskprio.control.wholebody.support import (
    BASE_DOF,
    SupportFactorization,
    factorize_support,
    torque_map,
)
from taskprio.errors import TaskprioError
from taskprio.hierarchy import LevelDiagnostics, Problem, Solution, resolve
from taskprio.hierarchy.problem import check_backend
from taskprio.inverses import InversePolicy, InverseSpec, Pinv, as_policies

__all__ = ["LevelSolution", "WholeBodyResult", "resolve_wholebody", "solve_levels"]

Array = NDArray[np.float64]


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


@dataclass(frozen=True)
class LevelSolution:
    r"""The accelerations of one solve of the levels on the support (:func:`solve_levels`).

    Attributes:
        z: :math:`L^T \ddot q` (n,).
        qddot: the joint acceleration (n,).
        gamma: the actuated torques when the force level set them, else None (then
            :meth:`finish` forms them as :math:`T (z - z_0) + c`).
        slack: the force level's largest accepted violation (0 without it).
        levels: the engine's diagnostics per level (residuals over the rows it kept).
        active: the rows the engine kept.
        backend, handed_over: the path that answered.
    """

    z: Array
    qddot: Array
    gamma: Array | None  # set by the force level, else T (z - z0) + c
    slack: float
    levels: tuple[LevelDiagnostics, ...]  # of the engine's solve (residuals over active rows)
    active: NDArray[np.bool_]  # the rows the engine kept
    backend: str
    handed_over: bool

    def finish(self, fac: SupportFactorization, torques: tuple[Array, Array]) -> WholeBodyResult:
        """The :class:`WholeBodyResult`: torques, forces, diagnostics.

        Args:
            fac: the factorization the levels were solved on.
            torques: (T, c) of :func:`~taskprio.control.wholebody.support.torque_map`.

        Raises:
            TaskprioError: non-finite torques (an ill-conditioned model).
        """
        T, c = torques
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


def solve_levels(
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
) -> LevelSolution:
    """The recursion of :mod:`~taskprio.control.wholebody` on the stacked rows J (m, n), a (m,).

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
        w, slack = force_qp(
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
    return LevelSolution(
        z, qddot, gamma, slack, tuple(levels), active, sol.backend, sol.handed_over
    )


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

    See :mod:`taskprio.control.wholebody` for the recursion. Pure numerics: matrices in, result
    out.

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
            the package docstring, solved as a QP over the internal forces and the freedom of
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
    sol = solve_levels(
        J_all, a_all, sizes, policies, fac, constraints, relax_levels, d, backend=backend
    )
    return sol.finish(fac, torque_map(fac, d if constraints is None else None))
