r"""Generalized inverses of task Jacobians, from one SVD core.

Every inverse here is a *spectral filter* of the singular value decomposition

.. math:: J = U \Sigma V^T = \sum_i \sigma_i u_i v_i^T, \qquad
          J^\# = \sum_i f(\sigma_i)\, v_i u_i^T

with, for :math:`J \in \mathbb{R}^{m \times n}` of any rank and either shape, the filter

============================  ==================================================================
policy                        :math:`f(\sigma_i)`
============================  ==================================================================
:class:`Pinv`                 :math:`1/\sigma_i` if :math:`\sigma_i > r\,\sigma_1`, else 0
                              (r = ``rcond``)
:class:`Damped`               :math:`\sigma_i / (\sigma_i^2 + \lambda^2)`
:class:`VariableDamping`      as :class:`Damped` with Chiaverini's (1997) law
                              :math:`\lambda^2 = (1 - (\sigma_m/\epsilon)^2)\lambda_{max}^2` if
                              :math:`\sigma_m < \epsilon`, else 0
:class:`LowIsotropic`         :math:`\sigma_i / (\sigma_i^2 + \beta^2)`, and for the smallest one
                              :math:`\sigma_m / (\sigma_m^2 + \beta^2 + \lambda^2)`
============================  ==================================================================

:math:`\sigma_m` is the smallest of the :math:`\min(m, n)` singular values. A weight (an SPD
metric :math:`W = L L^T`) is handled by the change of variables :math:`z = L^T x`: the weighted
inverse is :math:`L^{-T} (J L^{-T})^\#`, which for :class:`Pinv` is the minimum-:math:`W`-norm
least-squares map (valid for rank-deficient :math:`J` too) and, with :math:`W = M`, Khatib's
dynamically consistent inverse :math:`\bar J = M^{-1} J^T (J M^{-1} J^T)^{+}` (Khatib 1987),
with the pseudo-inverse where :math:`\Lambda` does not exist (Khatib et al. 2004).
The filters are those of Chiaverini (1997); see :doc:`/papers/chiaverini1997`.

The functions (:func:`pinv`, :func:`dls`, ...) return the inverse only. The policies return an
:class:`Inverse` that also carries the decomposition and diagnostics (smallest singular value,
damping applied, numerical rank), so nothing is decomposed twice.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_matrix, as_spd, positive
from taskprio.errors import TaskprioError
from taskprio.jit import njit

__all__ = [
    "Damped",
    "Inverse",
    "InversePolicy",
    "InverseSpec",
    "LowIsotropic",
    "Pinv",
    "VariableDamping",
    "as_policies",
    "as_policy",
    "dls",
    "dynamically_consistent",
    "low_isotropic",
    "pinv",
    "policy_from_name",
    "variable_damping",
    "variable_damping_law",
    "variable_damping_sq",
    "weighted_pinv",
]

Array = NDArray[np.float64]

#: Default relative threshold below which a singular value counts as zero.
DEFAULT_RCOND = 1e-12
#: Largest damping factor a policy takes [units of J's singular values]: its square must stay
#: finite (1e154 squared overflows).
MAX_DAMPING = 1e150


def _damping(value: float, name: str, *, allow_zero: bool = False) -> float:
    v = positive(value, name, allow_zero=allow_zero)
    if v > MAX_DAMPING:
        raise TaskprioError(
            f"{name} must be <= {MAX_DAMPING:g} (its square must be finite), got {value!r}"
        )
    return v


@dataclass(frozen=True)
class Inverse:
    r"""A generalized inverse with the decomposition it came from.

    Attributes:
        matrix: the inverse :math:`J^\#`, shape (n, m).
        u: left singular vectors of the (weighted) matrix, shape (m, k), k = min(m, n).
        s: singular values, descending, shape (k,).
        vt: right singular vectors, shape (k, n) (in the weighted coordinates z = L^T x
            when a weight was given).
        sigma_min: smallest singular value :math:`\sigma_m` (0.0 for an empty matrix).
        damping_sq: :math:`\lambda^2` applied to the smallest direction (0.0 for Pinv).
        rank: numerical rank: singular values above ``rcond * sigma_max``, with the policy's
            ``rcond`` for :class:`Pinv` (the values it inverts) and 1e-12 for the others.
    """

    matrix: Array
    u: Array
    s: Array
    vt: Array
    sigma_min: float
    damping_sq: float
    rank: int

    @property
    def damping(self) -> float:
        r"""Damping factor :math:`\lambda` applied to the smallest direction."""
        return float(np.sqrt(self.damping_sq))


def _numerical_rank(s: Array, rcond: float) -> int:
    if s.size == 0 or s[0] <= 0.0:
        return 0
    return int(np.count_nonzero(s > rcond * s[0]))


class InversePolicy(Protocol):
    """What a resolver needs from an inverse: a spectral filter of the singular values."""

    def filter(self, s: Array) -> tuple[Array, float]:
        """Return f(s) and the damping lambda^2 applied to the smallest direction.

        ``s`` holds singular values in descending order and may be empty (no direction left:
        an empty f and the damping the policy would apply without a smallest value).
        """
        ...

    def compute(self, J: ArrayLike, weight: ArrayLike | None = None) -> Inverse:
        """Decompose J (optionally in the metric ``weight``) and return the inverse."""
        ...


class _SpectralPolicy:
    """Shared decomposition: SVD, filter, assembly, optional SPD weight."""

    def filter(self, s: Array) -> tuple[Array, float]:  # pragma: no cover - abstract
        raise NotImplementedError

    def compute(self, J: ArrayLike, weight: ArrayLike | None = None) -> Inverse:
        """Return the inverse of J and its diagnostics.

        Args:
            J: matrix (m, n), any rank.
            weight: optional SPD metric W (n, n); the result minimises x^T W x.

        Raises:
            TaskprioError: J or W has the wrong shape, is non-finite, or W is not SPD.
        """
        a = as_matrix(J, "J")
        chol = None if weight is None else as_spd(weight, "weight", size=a.shape[1])
        return self._compute(a, chol)

    def _rank_rcond(self) -> float:
        """Relative threshold of the reported numerical rank."""
        return DEFAULT_RCOND

    def _compute(self, a: Array, chol: Array | None) -> Inverse:
        """``compute`` on validated input; ``chol`` is the lower Cholesky factor of the weight."""
        m, n = a.shape
        if chol is not None:
            # A = J L^{-T}: solve L X = J^T for X = L^{-1} J^T, then A = X^T.
            a = np.asarray(np.linalg.solve(chol, a.T).T, dtype=np.float64)
        if m == 0 or n == 0:
            k = min(m, n)
            return Inverse(
                np.zeros((n, m)), np.zeros((m, k)), np.zeros(k), np.zeros((k, n)), 0.0, 0.0, 0
            )
        u, s, vt = np.linalg.svd(a, full_matrices=False)
        f, damping_sq = self.filter(s)
        x = (vt.T * f) @ u.T
        if chol is not None:
            x = np.linalg.solve(chol.T, x)
        return Inverse(
            x, u, s, vt, float(s[-1]), float(damping_sq), _numerical_rank(s, self._rank_rcond())
        )


@dataclass(frozen=True)
class Pinv(_SpectralPolicy):
    """Moore-Penrose pseudo-inverse.

    Args:
        rcond: singular values below ``rcond * sigma_max`` are treated as zero.
    """

    rcond: float = DEFAULT_RCOND

    def __post_init__(self) -> None:
        if not 0.0 <= self.rcond < 1.0 or not np.isfinite(self.rcond):
            raise TaskprioError(f"rcond must be in [0, 1), got {self.rcond!r}")

    def _rank_rcond(self) -> float:
        return float(self.rcond)

    def filter(self, s: Array) -> tuple[Array, float]:
        """Return (f, 0.0): f_i = 1/s_i for s_i above ``rcond * s_1``, else 0 (no damping)."""
        if s.size == 0:
            return np.zeros(0), 0.0
        keep = s > self.rcond * s[0] if s[0] > 0 else np.zeros(s.shape, dtype=bool)
        f = np.zeros_like(s)
        f[keep] = 1.0 / s[keep]
        return f, 0.0


@dataclass(frozen=True)
class Damped(_SpectralPolicy):
    r"""Damped least squares :math:`J^T (J J^T + \lambda^2 I)^{-1}` (as in Chiaverini 1997).

    Args:
        damping: the damping factor :math:`\lambda` [units of J's singular values].
    """

    damping: float

    def __post_init__(self) -> None:
        _damping(self.damping, "damping", allow_zero=True)

    def filter(self, s: Array) -> tuple[Array, float]:
        """Return (s_i / (s_i^2 + damping^2); damping^2), the same for every direction."""
        lam2 = float(self.damping) ** 2
        return _damped_filter(s, lam2), lam2


def _damped_filter(s: Array, lam2: float) -> Array:
    den = s * s + lam2
    f = np.zeros_like(s)
    nz = den > 0.0
    f[nz] = s[nz] / den[nz]
    return f


def variable_damping_sq(sigma_min: float, *, eps: float, lambda_max: float) -> float:
    r"""Chiaverini's (1997) variable damping law.

    .. math:: \lambda^2 = \begin{cases} (1 - (\sigma_m/\epsilon)^2)\,\lambda_{max}^2 &
              \sigma_m < \epsilon \\ 0 & \text{otherwise} \end{cases}

    Args:
        sigma_min: smallest singular value (or an estimate of it).
        eps: size of the singular region.
        lambda_max: damping at the singularity.

    Returns:
        :math:`\lambda^2`.
    """
    return float(variable_damping_law(sigma_min, eps, lambda_max))


def _variable_damping_law(sigma_min: float, eps: float, lambda_max: float) -> float:
    if sigma_min >= eps:
        return 0.0
    r = sigma_min / eps
    return (1.0 - r * r) * lambda_max * lambda_max


#: The one implementation of Chiaverini's law (:func:`variable_damping_sq`), compiled: the
#: engine's kernels call it, and so do the policies here.
variable_damping_law = njit(_variable_damping_law)


@dataclass(frozen=True)
class VariableDamping(_SpectralPolicy):
    r"""Damped least squares with Chiaverini's (1997) variable damping (squared ratio).

    The damping :math:`\lambda^2` of :func:`variable_damping_sq` applies to every direction,
    so away from the singular region (:math:`\sigma_m \ge \epsilon`) this is the exact
    pseudo-inverse. The joint speed :math:`\|J^\circ \dot x\|` is bounded by
    :math:`B \|\dot x\|`, the largest filter value over all :math:`\sigma_i \ge \sigma_m`:

    .. math:: B = \begin{cases} 1/\epsilon & \epsilon^2 \le 2\lambda_{max}^2 \\
              \dfrac{\epsilon}{2\lambda_{max}\sqrt{\epsilon^2 - \lambda_{max}^2}} &
              \text{otherwise} \end{cases}

    (reached at :math:`\sigma_m = \epsilon\lambda_{max}/\sqrt{\epsilon^2-\lambda_{max}^2}`);
    for :math:`\epsilon \gg \lambda_{max}` it is about :math:`1/(2\lambda_{max})`, slightly
    above it, because :math:`\lambda < \lambda_{max}` where the bound is reached.

    Args:
        eps: size of the singular region :math:`\epsilon` (> 0).
        lambda_max: damping at the singularity :math:`\lambda_{max}` (> 0).
    """

    eps: float
    lambda_max: float

    def __post_init__(self) -> None:
        positive(self.eps, "eps")
        _damping(self.lambda_max, "lambda_max")

    def filter(self, s: Array) -> tuple[Array, float]:
        """Return the damped filter with Chiaverini's lambda^2 (the exact inverse if it is 0)."""
        if s.size == 0:
            return np.zeros(0), 0.0
        lam2 = variable_damping_sq(float(s[-1]), eps=self.eps, lambda_max=self.lambda_max)
        if lam2 == 0.0:
            return Pinv().filter(s)[0], 0.0
        return _damped_filter(s, lam2), lam2


@dataclass(frozen=True)
class LowIsotropic(_SpectralPolicy):
    r"""Low-isotropic variable damping (Chiaverini 1997).

    Every direction is damped by :math:`\beta^2`; the smallest singular direction by
    :math:`\beta^2 + \lambda^2` with :math:`\lambda^2` from :func:`variable_damping_sq`.

    Args:
        eps: size of the singular region (> 0).
        lambda_max: extra damping at the singularity (> 0).
        beta: small isotropic damping :math:`\beta` (>= 0, :math:`\beta \ll \lambda_{max}`).
    """

    eps: float
    lambda_max: float
    beta: float

    def __post_init__(self) -> None:
        positive(self.eps, "eps")
        _damping(self.lambda_max, "lambda_max")
        _damping(self.beta, "beta", allow_zero=True)

    def filter(self, s: Array) -> tuple[Array, float]:
        """Return (s_i / (s_i^2 + beta^2), lambda^2 added for the smallest; beta^2 + lambda^2)."""
        b2 = float(self.beta) ** 2
        if s.size == 0:
            return np.zeros(0), b2
        lam2 = variable_damping_sq(float(s[-1]), eps=self.eps, lambda_max=self.lambda_max)
        den = s * s + b2
        den[-1] += lam2
        f = np.zeros_like(s)
        nz = den > 0.0
        f[nz] = s[nz] / den[nz]
        return f, b2 + lam2


def pinv(J: ArrayLike, *, rcond: float = DEFAULT_RCOND) -> Array:
    """Moore-Penrose pseudo-inverse of J (m, n) -> (n, m).

    Singular values below ``rcond * sigma_max`` are dropped. For diagnostics use
    ``Pinv(rcond=...).compute(J)``.
    """
    return Pinv(rcond=rcond).compute(J).matrix


def dls(J: ArrayLike, *, damping: float) -> Array:
    r"""Damped least-squares inverse :math:`J^T (J J^T + \lambda^2 I)^{-1}` (as in Chiaverini 1997).

    For diagnostics use ``Damped(damping=...).compute(J)``.
    """
    return Damped(damping=damping).compute(J).matrix


def variable_damping(J: ArrayLike, *, eps: float, lambda_max: float) -> Array:
    """Damped least squares with Chiaverini's variable damping; see :class:`VariableDamping`."""
    return VariableDamping(eps=eps, lambda_max=lambda_max).compute(J).matrix


def low_isotropic(J: ArrayLike, *, eps: float, lambda_max: float, beta: float) -> Array:
    """Low-isotropic variable damped inverse (Chiaverini 1997); see :class:`LowIsotropic`."""
    return LowIsotropic(eps=eps, lambda_max=lambda_max, beta=beta).compute(J).matrix


def weighted_pinv(J: ArrayLike, W: ArrayLike, *, rcond: float = DEFAULT_RCOND) -> Array:
    r"""Weighted pseudo-inverse: the solution map of :math:`\min x^T W x` s.t. :math:`J x = y`.

    For full-row-rank J this is :math:`W^{-1} J^T (J W^{-1} J^T)^{-1}`; for a
    rank-deficient J it is the minimum-W-norm least-squares map
    :math:`L^{-T} (J L^{-T})^+`, :math:`W = L L^T`.

    Args:
        J: matrix (m, n), any rank.
        W: symmetric positive definite (n, n).
        rcond: singular values of :math:`J L^{-T}` below ``rcond * sigma_max`` are treated
            as zero.

    Raises:
        TaskprioError: J or W has the wrong shape, is non-finite, or W is not SPD.
    """
    a = as_matrix(J, "J")
    return Pinv(rcond=rcond)._compute(a, as_spd(W, "W", size=a.shape[1])).matrix


def dynamically_consistent(J: ArrayLike, M: ArrayLike, *, rcond: float = DEFAULT_RCOND) -> Array:
    r"""Khatib's dynamically consistent inverse :math:`\bar J = M^{-1} J^T \Lambda`.

    :math:`\Lambda = (J M^{-1} J^T)^{-1}` when it exists, else its pseudo-inverse (Khatib et
    al. 2004).
    Computed as :math:`L^{-T} (J L^{-T})^+` with :math:`M = L L^T`, which equals
    :math:`M^{-1} J^T (J M^{-1} J^T)^+` exactly and never forms :math:`M^{-1}`.

    Args:
        J: task Jacobian (m, n).
        M: joint-space inertia (n, n), symmetric positive definite.
        rcond: singular values of :math:`J L^{-T}` below ``rcond * sigma_max`` are treated
            as zero.

    Raises:
        TaskprioError: J or M has the wrong shape, is non-finite, or M is not SPD.
    """
    a = as_matrix(J, "J")
    return Pinv(rcond=rcond)._compute(a, as_spd(M, "M", size=a.shape[1])).matrix


_POLICY_NAMES = ("pinv", "dls", "variable_damping", "low_isotropic")


def policy_from_name(name: str, **params: float) -> _SpectralPolicy:
    """Build a policy from its name ("pinv", "dls", "variable_damping", "low_isotropic").

    Args:
        name: policy name.
        **params: the policy's keyword arguments (``damping`` for dls; ``eps``,
            ``lambda_max`` and for low_isotropic ``beta``).
    """
    try:
        if name == "pinv":
            return Pinv(**params)
        if name == "dls":
            return Damped(**params)
        if name == "variable_damping":
            return VariableDamping(**params)
        if name == "low_isotropic":
            return LowIsotropic(**params)
    except TypeError as e:
        raise TaskprioError(f"inverse {name!r}: bad parameters {sorted(params)}: {e}") from e
    raise TaskprioError(f"inverse {name!r} unknown; inverses are: {', '.join(_POLICY_NAMES)}")


#: What ``inverse=`` accepts wherever a resolver takes it: ``"pinv"`` (the exact
#: :class:`Pinv`) or any object with the :class:`InversePolicy` filter.
InverseSpec = str | InversePolicy

#: The message of an ``inverse`` argument that is neither "pinv" nor a policy.
INVERSE_NOT_UNDERSTOOD = (
    "inverse {spec!r} not understood: use 'pinv' or a policy from taskprio.inverses "
    "(Pinv(), Damped(damping=...), VariableDamping(eps=..., lambda_max=...), "
    "LowIsotropic(eps=..., lambda_max=..., beta=...)) or an object with a filter(s) method"
)


def as_policy(spec: object) -> InversePolicy:
    """One ``inverse`` entry as a policy: ``"pinv"`` means :class:`Pinv` everywhere."""
    if isinstance(spec, str):
        if spec == "pinv":
            return Pinv()
    elif callable(getattr(spec, "filter", None)):
        return spec  # type: ignore[return-value]
    raise TaskprioError(INVERSE_NOT_UNDERSTOOD.format(spec=spec))


def as_policies(inverse: InverseSpec | Sequence[InverseSpec], count: int) -> list[InversePolicy]:
    """The ``inverse`` argument as one policy per level.

    A single entry (a string or a policy) serves every level; a sequence must have exactly
    ``count`` entries.

    Raises:
        TaskprioError: an entry that is neither "pinv" nor a policy, or a sequence whose
            length is not ``count``.
    """
    if isinstance(inverse, str) or not isinstance(inverse, Sequence):
        return [as_policy(inverse)] * count
    if len(inverse) != count:
        raise TaskprioError(f"inverse has {len(inverse)} entries for {count} levels")
    return [as_policy(s) for s in inverse]
