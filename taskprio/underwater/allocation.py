r"""Thrust allocation: from a requested base wrench to thrusts within their limits.

The thrusters produce the generalized force :math:`B(q) u`; the rows of the base (the first
six for a floating base) must come from them alone, the joint rows are completed by the
joint motors. Allocation solves :math:`B_0 u = \tau_0` for the thrusts u
(:math:`B_0` = the base rows of :math:`B(q)`, :math:`\tau_0` = the requested base wrench).

1. **Unsaturated** (the common case): the weighted minimum-norm solution
   :math:`u = W^{-1} B_0^T (B_0 W^{-1} B_0^T)^{+} \tau_0` (Fossen 2011, §12.3.2). If it is
   within :math:`[u_{min}, u_{max}]` it is the answer.
2. **Saturated**: the wrench components are split into priority groups
   :math:`G_1, G_2, \dots` (e.g. roll and pitch moments before surge). Group k gets the
   bounded least-squares best
   :math:`\min_u \|B_{G_k} u - \tau_{G_k}\|^2` s.t. :math:`u_{min} \le u \le u_{max}` and
   the higher groups' achieved wrench held (as heavily weighted rows), so the
   highest-priority components are kept exactly whenever they are feasible and the lower
   ones are degraded first. A small :math:`\epsilon \|W^{1/2} u\|^2` picks the smallest
   thrusts among equal fits.

The result reports whether it saturated, which thrusters sit at a limit and each group's
residual.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import lsq_linear

from taskprio._validation import as_matrix, as_vector
from taskprio.errors import TaskprioError
from taskprio.inverses import weighted_pinv

__all__ = ["AllocationResult", "ThrustAllocator"]

Array = NDArray[np.float64]

#: Weight of the rows of the higher-priority groups in the bounded least squares of a lower
#: group: their leakage is of order 1 / weight^2 relative.
PRIORITY_WEIGHT = 1e6
#: Regularization epsilon on the thrust norm in the saturated case.
THRUST_REGULARIZATION = 1e-12
#: Tolerance [N] for a thrust to count as at its limit.
LIMIT_TOL = 1e-7


@dataclass(frozen=True)
class AllocationResult:
    """One allocation.

    Attributes:
        thrust: u (p,) [N], within the limits.
        wrench: achieved wrench :math:`B_0 u` (m,).
        requested: the requested wrench (m,).
        saturated: whether the unsaturated solution violated a limit.
        at_limit: which thrusters sit at a limit (p,) bool.
        group_residual: norm of the residual of each priority group (G,).
    """

    thrust: Array
    wrench: Array
    requested: Array
    saturated: bool
    at_limit: NDArray[np.bool_]
    group_residual: Array


class ThrustAllocator:
    r"""Weighted pseudo-inverse allocation with prioritized saturation handling.

    Args:
        lower: lower thrust limits (p,) [N].
        upper: upper thrust limits (p,) [N].
        priorities: groups of wrench-component indices, highest priority first; components
            not listed form a last group. Default: one group with all components.
        weights: positive thrust weights (p,) of :math:`W = \mathrm{diag}` (a larger weight
            makes a thruster less used). Default ones.
    """

    def __init__(
        self,
        lower: ArrayLike,
        upper: ArrayLike,
        *,
        priorities: Sequence[Sequence[int]] | None = None,
        weights: ArrayLike | None = None,
    ) -> None:
        self.lower = as_vector(lower, "lower").copy()
        self.upper = as_vector(upper, "upper", size=self.lower.size).copy()
        if np.any(self.lower > self.upper):
            raise TaskprioError("thrust limits must satisfy lower <= upper")
        p = self.lower.size
        self.weights = np.ones(p) if weights is None else as_vector(weights, "weights", size=p)
        if np.any(self.weights <= 0):
            raise TaskprioError("thrust weights must be positive")
        self.priorities = None if priorities is None else [list(map(int, g)) for g in priorities]
        # B_0 of a hull's thrusters does not change with q: its pseudo-inverse is cached
        # (keyed on the exact matrix) and so are the priority groups (keyed on m)
        self._pinv_key: bytes | None = None
        self._pinv = np.zeros((0, 0))
        self._groups_cache: dict[int, list[list[int]]] = {}

    @classmethod
    def for_model(
        cls,
        model: object,
        *,
        priorities: Sequence[Sequence[int]] | None = None,
        weights: ArrayLike | None = None,
    ) -> ThrustAllocator:
        """An allocator with the thrust limits of an :class:`UnderwaterModel`."""
        lo, hi = model.thrust_limits  # type: ignore[attr-defined]
        return cls(lo, hi, priorities=priorities, weights=weights)

    def _groups(self, m: int) -> list[list[int]]:
        if m not in self._groups_cache:
            self._groups_cache[m] = self._make_groups(m)
        return self._groups_cache[m]

    def _make_groups(self, m: int) -> list[list[int]]:
        if self.priorities is None:
            return [list(range(m))]
        seen: set[int] = set()
        groups = []
        for g in self.priorities:
            bad = [i for i in g if not 0 <= i < m or i in seen]
            if bad:
                raise TaskprioError(
                    f"priority group {g} has indices out of range 0..{m - 1} or repeated: {bad}"
                )
            seen.update(g)
            groups.append(g)
        rest = [i for i in range(m) if i not in seen]
        if rest:
            groups.append(rest)
        return groups

    def allocate(self, matrix: ArrayLike, wrench: ArrayLike) -> AllocationResult:
        """Thrusts u for the requested wrench: B u = wrench (B: (m, p), wrench: (m,))."""
        b = as_matrix(matrix, "matrix", cols=self.lower.size)
        w = as_vector(wrench, "wrench", size=b.shape[0])
        groups = self._groups(b.shape[0])
        key = b.tobytes() + bytes(str(b.shape), "ascii")
        if key != self._pinv_key:
            self._pinv = weighted_pinv(b, np.diag(self.weights))
            self._pinv_key = key
        u = self._pinv @ w
        saturated = bool(np.any(u < self.lower - LIMIT_TOL) or np.any(u > self.upper + LIMIT_TOL))
        if saturated:
            fallback = u
            u = self._prioritized(b, w, groups)
            if not np.all(np.isfinite(u)):
                # BVLS can break down on a degenerate (e.g. non-finite or enormous) request;
                # fall back to the clipped weighted pseudo-inverse rather than fail.
                u = np.nan_to_num(fallback, nan=0.0)
        u = np.clip(u, self.lower, self.upper)
        achieved = b @ u
        at_limit = (u <= self.lower + LIMIT_TOL) | (u >= self.upper - LIMIT_TOL)
        if not saturated:
            at_limit &= False
        residual = np.array([float(np.linalg.norm(achieved[g] - w[g])) for g in groups])
        return AllocationResult(u, achieved, w.copy(), saturated, at_limit, residual)

    def _prioritized(self, b: Array, w: Array, groups: list[list[int]]) -> Array:
        p = b.shape[1]
        reg = np.sqrt(THRUST_REGULARIZATION) * np.diag(np.sqrt(self.weights))
        held_rows: list[Array] = []
        held_targets: list[Array] = []
        u = np.clip(np.zeros(p), self.lower, self.upper)
        for g in groups:
            rows = [PRIORITY_WEIGHT * r for r in held_rows] + [b[g]] + [reg]
            targets = [PRIORITY_WEIGHT * t for t in held_targets] + [w[g], np.zeros(p)]
            a = np.vstack(rows)
            y = np.concatenate(targets)
            sol = lsq_linear(a, y, bounds=(self.lower, self.upper), method="bvls")
            u = np.asarray(sol.x, dtype=float)
            held_rows.append(b[g])
            held_targets.append(b[g] @ u)
        return u
