r"""The inverse policies as the engine's kernels apply them: one row of four numbers each.

A built-in policy of :mod:`taskprio.inverses` is encoded as ``(code, p1, p2, p3)``
(:func:`policy_row`); :func:`spectral_filter` applies the filter of that policy's row of the
table in :mod:`taskprio.inverses` to the kept singular values, with the same damping law
(:func:`taskprio.inverses.variable_damping_law`). A user-defined policy has no row: the engine
hands such a stack to the reference, which calls its ``filter``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from taskprio.inverses import (
    DEFAULT_RCOND,
    Damped,
    InversePolicy,
    LowIsotropic,
    Pinv,
    VariableDamping,
    variable_damping_law,
)
from taskprio.jit import njit

Array = NDArray[np.float64]

#: Policy codes, the first entry of a policy row.
PINV, DAMPED, VARIABLE, LOW_ISOTROPIC = 0, 1, 2, 3
#: Relative gap below which two singular values count as one repeated value (see ambiguous).
DEGENERATE_GAP = 1e-8


def policy_row(policy: InversePolicy) -> Array | None:
    """The kernel row ``(code, p1, p2, p3)`` of a built-in policy; None for any other."""
    t = type(policy)
    if t is Pinv:
        return np.array([PINV, policy.rcond, 0.0, 0.0])  # type: ignore[attr-defined]
    if t is Damped:
        return np.array([DAMPED, policy.damping, 0.0, 0.0])  # type: ignore[attr-defined]
    if t is VariableDamping:
        p = policy
        return np.array([VARIABLE, p.eps, p.lambda_max, 0.0])  # type: ignore[attr-defined]
    if t is LowIsotropic:
        p = policy
        return np.array([LOW_ISOTROPIC, p.eps, p.lambda_max, p.beta])  # type: ignore[attr-defined]
    return None


def pinv_filter(s: Array, k: int, rcond: float, f: Array) -> None:
    """f[:k] = 1 / s[:k] above ``rcond`` times the largest, else 0 (:class:`Pinv`)."""
    for i in range(k):
        f[i] = 0.0
    if s[0] > 0.0:
        cut = rcond * s[0]
        for i in range(k):
            if s[i] > cut:
                f[i] = 1.0 / s[i]


def damped_filter(s: Array, k: int, lam2: float, extra_last: float, f: Array) -> None:
    """Write f[:k] = s / (s^2 + lambda^2), the last one with ``extra_last`` added.

    ``extra_last`` is added to the last denominator (:class:`Damped`, :class:`VariableDamping`,
    :class:`LowIsotropic`).
    """
    for i in range(k):
        den = s[i] * s[i] + lam2
        if i == k - 1:
            den += extra_last
        f[i] = s[i] / den if den > 0.0 else 0.0


def spectral_filter(s: Array, k: int, pol: Array, f: Array) -> float:
    """Write f[:k] = the spectral filter f(s[:k]) of a policy row (code, p1, p2, p3), k >= 1.

    Returns lambda^2.
    """
    code = int(pol[0])
    if code == PINV:
        pinv_filter(s, k, pol[1], f)
        return 0.0
    if code == DAMPED:
        lam2 = pol[1] * pol[1]
        damped_filter(s, k, lam2, 0.0, f)
        return lam2
    lam2 = variable_damping_law(s[k - 1], pol[1], pol[2])
    if code == VARIABLE:
        if lam2 == 0.0:
            pinv_filter(s, k, DEFAULT_RCOND, f)
            return 0.0
        damped_filter(s, k, lam2, 0.0, f)
        return lam2
    b2 = pol[3] * pol[3]
    damped_filter(s, k, b2, lam2, f)
    return b2 + lam2


def ambiguous(s: Array, rank: int, pol: Array) -> bool:
    """LowIsotropic's extra damping of "the smallest direction" on a repeated smallest kept value.

    Which vector of a repeated singular value is "the smallest direction" is arbitrary (it
    depends on the SVD routine's choice of basis), so no two implementations agree there;
    such calls are handed over to the reference, so that the engine always returns its answer.
    """
    if int(pol[0]) != LOW_ISOTROPIC or rank < 2:
        return False
    if variable_damping_law(s[rank - 1], pol[1], pol[2]) == 0.0:
        return False
    return s[rank - 2] - s[rank - 1] <= DEGENERATE_GAP * s[rank - 2]


def kept_filter(s: Array, rank: int, pol: Array, f: Array) -> float:
    """Write f[:rank] and return lambda^2 of the policy on the kept singular values s[:rank].

    As the reference does.
    """
    if rank == 0:
        return 0.0
    return spectral_filter(s, rank, pol, f)


pinv_filter = njit(pinv_filter)
damped_filter = njit(damped_filter)
spectral_filter = njit(spectral_filter)
ambiguous = njit(ambiguous)
kept_filter = njit(kept_filter)
