r"""The levels resolved on the support: the engine started in the support basis.

:func:`resolve_wholebody` (pure numerics) and :func:`solve_levels`, which the controller calls
on its per-state factorization; the recursion is in the docstring of
:mod:`taskprio.control.wholebody`. With whole-body constraints (contact forces, torque
limits) the same levels and the constraint levels are one hierarchy of bounds, solved by
:func:`~taskprio.hierarchy.resolve_hqp` (:mod:`~taskprio.control.wholebody.constrained`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_matrix, as_vector
from taskprio.control.wholebody.constrained import solve_constrained
from taskprio.control.wholebody.forces import ForceConstraints
from taskprio.control.wholebody.support import (
    BASE_DOF,
    SupportFactorization,
    factorize_support,
    torque_map,
)
from taskprio.errors import TaskprioError
from taskprio.hierarchy import HQPWarmStart, LevelDiagnostics, Problem, Solution, resolve
from taskprio.hierarchy.problem import check_backend
from taskprio.inverses import InversePolicy, InverseSpec, as_policies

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
        force_slack: with force constraints, the largest violation [N or N m] the contact
            level had to accept (0 when the levels above it leave room for forces inside the
            cones and soles).
        backend: the path that resolved the levels: ``"reference"`` or ``"compiled"`` (the
            recursion), or with constraint levels the backend of
            :func:`~taskprio.hierarchy.resolve_hqp` prefixed by ``"hqp:"``.
        handed_over: True when the engine gave the levels to the reference.
        torque_slack: with torque limits as a level, the largest excess [N m] over a limit
            the torque level had to accept.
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
    torque_slack: float = 0.0


@dataclass(frozen=True)
class LevelSolution:
    r"""The accelerations of one solve of the levels on the support (:func:`solve_levels`).

    Attributes:
        z: :math:`L^T \ddot q` (n,).
        qddot: the joint acceleration (n,).
        gamma: the actuated torques when the force level set them, else None (then
            :meth:`finish` forms them as :math:`T (z - z_0) + c`).
        slack: the contact level's largest accepted violation (0 without it).
        torque_slack: the torque level's largest accepted excess (0 without it).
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
    torque_slack: float = 0.0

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
            self.torque_slack,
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
) -> tuple[Solution, Array]:
    r"""The levels (B, a) solved by the engine in the subspace :math:`z + Z y`.

    Z is orthonormal, the start's null space: levels :math:`B_k Z y = a_k - B_k z`, thresholds
    relative to :math:`\|B_k\|_F`. Returns the solution in y and :math:`z + Z y`.
    """
    if not sizes:
        empty = Solution(np.zeros(Z.shape[1]), (), np.ones(0, dtype=bool), Z[:0], "compiled", False)
        return empty, z
    offs = np.cumsum((0, *sizes))
    norms = np.array([float(np.linalg.norm(B[offs[k] : offs[k + 1]])) for k in range(len(sizes))])
    problem = Problem(
        np.ascontiguousarray(B @ Z),
        a - B @ z,
        tuple(sizes),
        "nakamura",
        "exact",
        tuple(policies),
        None,
        modes,
        norms,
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
    *,
    torque_limits: Array | None = None,
    warm_start: HQPWarmStart | None = None,
) -> LevelSolution:
    """The levels on the stacked rows J (m, n), a (m,) (validated inputs).

    ``sizes`` gives the rows of each level; ``modes`` marks set-based rows as in
    :class:`~taskprio.hierarchy.Problem`. Without constraints: the recursion of
    :mod:`~taskprio.control.wholebody`, the engine started from :math:`z_0` in the range of C.
    With ``constraints`` (contact forces) or ``torque_limits`` (n_a,): the hierarchy of
    :func:`~taskprio.control.wholebody.constrained.solve_constrained`, the constraint levels
    above the lowest ``relax_levels`` levels, ``weights`` (the diagonal of D) its last level;
    its levels are exact (``policies`` do not apply).
    """
    if constraints is not None or torque_limits is not None:
        c = solve_constrained(
            J,
            target,
            sizes,
            fac,
            constraints=constraints,
            torque_limits=torque_limits,
            relax_levels=relax_levels,
            force_weights=weights,
            modes=modes,
            warm_start=warm_start,
        )
        return LevelSolution(
            c.z,
            fac.linv.T @ c.z,
            c.gamma,
            c.force_slack,
            c.levels,
            c.active,
            f"hqp:{c.backend}",
            False,
            c.torque_slack,
        )
    sol, z = _reduced(J @ fac.linv.T, target, sizes, policies, modes, fac.z0, fac.uc, backend)
    return LevelSolution(
        z, fac.linv.T @ z, None, 0.0, sol.levels, sol.active, sol.backend, sol.handed_over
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
    torque_limits: ArrayLike | None = None,
    warm_start: HQPWarmStart | None = None,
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
        force_constraints: :math:`G f \le h_f` (:func:`force_constraints`) as the contact
            level of the hierarchy (:mod:`~taskprio.control.wholebody.constrained`), above the
            lowest ``relax_levels`` levels. None: forces only reported.
        relax_levels: how many of the lowest levels sit below the constraint levels (>= 0;
            a value at least the number of levels puts the constraints on top). Those
            levels keep their priorities among themselves (the former force QP met them
            together in the least-squares sense).
        backend: ``"auto"``, ``"reference"`` or ``"compiled"``: which implementation of the
            recursion runs (started from :math:`z_0` in the range of C); the constrained
            hierarchy is solved by :func:`~taskprio.hierarchy.resolve_hqp`.
        torque_limits: :math:`\Gamma_{max}` (n - n_base,) [N m] (``inf`` where none): the
            torque level :math:`|\Gamma_i| \le \Gamma_{max,i}` below the contact level.
            None: no torque level.
        warm_start: a :class:`~taskprio.hierarchy.HQPWarmStart` kept between the ticks of a
            control loop (constrained hierarchy only).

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
    if constraints is not None and constraints.matrix.shape[1] != cs.size:
        raise TaskprioError(
            f"force_constraints has {constraints.matrix.shape[1]} columns, the support "
            f"{cs.size} rows"
        )
    limits = None
    if torque_limits is not None:
        limits = as_vector(torque_limits, "torque_limits", size=n - n_base)
        if np.any(np.isnan(limits)) or np.any(limits < 0.0):
            raise TaskprioError("torque_limits must be >= 0 (inf where a joint has none)")
    J_all = np.vstack([J for J, _ in mats]) if mats else np.zeros((0, n))
    a_all = np.concatenate([a for _, a in mats]) if mats else np.zeros(0)
    sizes = [J.shape[0] for J, _ in mats]
    sol = solve_levels(
        J_all,
        a_all,
        sizes,
        policies,
        fac,
        constraints,
        relax_levels,
        d,
        backend=backend,
        torque_limits=limits,
        warm_start=warm_start,
    )
    hqp = constraints is not None or limits is not None
    return sol.finish(fac, torque_map(fac, None if hqp else d))
