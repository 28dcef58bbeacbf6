r"""The seam between a stack and the resolvers: a frozen problem and its solution.

A :class:`Problem` holds everything one prioritized solve needs, as arrays: the stacked rows
:math:`J = [J_1; \dots; J_L]` and targets b, the rows per level, the method, the projector, one
inverse policy per level, an optional SPD weight, and the set-based rows (their outward sign).
:meth:`taskprio.stack.Stack.build` returns one; :func:`taskprio.hierarchy.resolve` solves it on
the backend asked for and returns a :class:`Solution` that says which backend answered.

Backends (the ``backend`` argument of every resolver and of :class:`~taskprio.stack.Stack`):

- ``"reference"``: the NumPy recursion of :mod:`taskprio.hierarchy.reference`;
- ``"compiled"``: the numba engine of :mod:`taskprio.hierarchy.engine` (needs numba);
- ``"auto"`` (default): the engine wherever it can answer.

The engine hands a problem to the reference (``handed_over=True``) only for a user-defined
inverse policy (it has no compiled filter) and for low-isotropic damping of a repeated
smallest singular value (the direction it damps is not unique).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_matrix, as_spd, as_vector
from taskprio.errors import TaskprioError
from taskprio.hierarchy.reference import METHODS, PROJECTORS
from taskprio.hierarchy.results import LevelDiagnostics
from taskprio.inverses import InversePolicy, InverseSpec, as_policies

Array = NDArray[np.float64]

#: The values of every ``backend`` argument.
BACKENDS = ("auto", "reference", "compiled")

#: Largest magnitude of a row entry or target, the largest float below 2^499 (about 1.6e150):
#: beyond it the squares inside a singular value decomposition overflow (1e154 squared is
#: inf) and a level would be silently lost. Just below a power of two, so that the engine
#: tests it exactly on the exponent bits.
MAX_ENTRY = float(np.nextafter(2.0**499, 0.0))


def check_backend(backend: str) -> str:
    """``backend`` if it is one of :data:`BACKENDS`, else a TaskprioError listing them."""
    if backend not in BACKENDS:
        raise TaskprioError(f"backend {backend!r} unknown; backends are: {', '.join(BACKENDS)}")
    return backend


def check_method(method: str, projector: str) -> None:
    """Raise for an unknown method or projector, or for Nakamura with the damped projector."""
    if method not in METHODS:
        raise TaskprioError(f"method {method!r} unknown; methods are: {', '.join(METHODS)}")
    if projector not in PROJECTORS:
        raise TaskprioError(
            f"projector {projector!r} unknown; projectors are: {', '.join(PROJECTORS)}"
        )
    if method == "nakamura" and projector == "damped":
        raise TaskprioError(
            "projector 'damped' is defined for method 'chiaverini' only: in the nakamura "
            "recursion a damped projector leaves directions of order lambda^2 that the next "
            "level's inverse amplifies; use projector 'exact'"
        )


@dataclass(frozen=True, eq=False)
class Problem:
    r"""One prioritized problem: level k asks :math:`J_k x = b_k`, highest priority first.

    Attributes:
        J: stacked rows (M, n), read-only; level k is ``J[offsets[k]:offsets[k + 1]]``.
        b: stacked targets (M,), read-only.
        sizes: rows per level (a level may have none: it is skipped).
        method: ``"nakamura"`` or ``"chiaverini"``.
        projector: ``"exact"`` or ``"damped"``.
        policies: one inverse policy per level.
        weight: SPD metric W (n, n) making every inverse the W-weighted one, or None.
        modes: per row, 0 for an equality row, +1 or -1 for a set-based row (the sign of its
            outward direction: the row is kept only when the solution would pass its target
            that way); None when every row is an equality.
        norms: per level, the norm its thresholds are relative to (> 0), for levels given in
            the coordinates of a subspace; None: each level's Frobenius norm.
        rows: per task name, its rows in J (a slice).
        errors: per level, the stacked task errors (set-based tasks: their candidate rows).
        names: one name per level.
        chol: the lower Cholesky factor L of ``weight`` (W = L L^T) when it is known (the
            validation of the weight computes it), so that the solve does not factor W again;
            None: :func:`~taskprio.hierarchy.resolve` factors it.
    """

    J: Array
    b: Array
    sizes: tuple[int, ...]
    method: str = "nakamura"
    projector: str = "exact"
    policies: tuple[InversePolicy, ...] = ()
    weight: Array | None = None
    modes: NDArray[np.int8] | None = None
    norms: Array | None = None
    rows: Mapping[str, slice] = field(default_factory=dict)
    errors: tuple[Array, ...] = ()
    names: tuple[str, ...] = ()
    chol: Array | None = None

    @classmethod
    def from_levels(
        cls,
        levels: Sequence[tuple[ArrayLike, ArrayLike]],
        *,
        method: str = "nakamura",
        inverse: InverseSpec | Sequence[InverseSpec] = "pinv",
        projector: str = "exact",
        weight: ArrayLike | None = None,
        name: str = "levels",
    ) -> Problem:
        """A validated problem from ``(J_k, b_k)`` pairs (each with >= 1 row).

        Raises:
            TaskprioError: an empty sequence, a level without rows or of the wrong shape, a
                non-finite entry, an entry above :data:`MAX_ENTRY` (naming the level), an
                unknown method, projector or inverse.
        """
        check_method(method, projector)
        mats = validate_levels(levels, name)
        n = mats[0][0].shape[1]
        W = chol = None
        if weight is not None:
            # Symmetric positive definite, or it names why; its factor is kept for the solve.
            chol = as_spd(weight, "weight", size=n)
            W = as_matrix(weight, "weight", cols=n)
        J = mats[0][0] if len(mats) == 1 else np.vstack([J for J, _ in mats])
        b = mats[0][1] if len(mats) == 1 else np.concatenate([b for _, b in mats])
        return cls(
            J,
            b,
            tuple(J.shape[0] for J, _ in mats),
            method,
            projector,
            tuple(as_policies(inverse, len(mats))),
            W,
            chol=chol,
        )

    @property
    def n(self) -> int:
        """Number of unknowns (columns of J)."""
        return int(self.J.shape[1])

    @property
    def offsets(self) -> NDArray[np.int64]:
        """Row offsets of the levels (L + 1,)."""
        offs = np.zeros(len(self.sizes) + 1, dtype=np.int64)
        offs[1:] = np.cumsum(self.sizes)
        return offs

    def level(self, k: int) -> tuple[Array, Array]:
        """(J_k, b_k) of level k (views)."""
        offs = self.offsets
        return self.J[offs[k] : offs[k + 1]], self.b[offs[k] : offs[k + 1]]


def validate_levels(
    levels: Sequence[tuple[ArrayLike, ArrayLike]], name: str = "levels"
) -> list[tuple[Array, Array]]:
    """Check a sequence of (J_k, b_k).

    It must be non-empty, each J_k 2-D with >= 1 row and the same columns, with finite entries
    no larger than :data:`MAX_ENTRY`.
    """
    if isinstance(levels, np.ndarray) or len(levels) == 0:
        raise TaskprioError(f"{name} must be a non-empty sequence of (J, b) pairs")
    out: list[tuple[Array, Array]] = []
    n: int | None = None
    for k, level in enumerate(levels):
        try:
            J_raw, b_raw = level
        except (TypeError, ValueError) as e:
            raise TaskprioError(f"{name}[{k}] must be a pair (J, b)") from e
        try:
            J = as_matrix(J_raw, f"{name}[{k}] J", cols=n)
        except TaskprioError as e:
            raw = np.asarray(J_raw, dtype=float) if "NaN" in str(e) else None
            if raw is None or raw.ndim != 2:
                raise
            row = int(np.flatnonzero(~np.isfinite(raw).all(axis=1))[0])
            raise TaskprioError(f"{e} (row {row})") from e
        if J.shape[1] == 0:
            raise TaskprioError(f"{name}[{k}] J has zero columns")
        if J.shape[0] == 0:
            raise TaskprioError(f"{name}[{k}] has zero rows: drop inactive levels before resolving")
        n = J.shape[1]
        try:
            b = as_vector(b_raw, f"{name}[{k}] target", size=J.shape[0])
        except TaskprioError as e:
            raw_b = np.asarray(b_raw, dtype=float) if "NaN" in str(e) else None
            if raw_b is None or raw_b.ndim != 1:
                raise
            raise TaskprioError(f"{e} (row {int(np.flatnonzero(~np.isfinite(raw_b))[0])})") from e
        for what, a in (("J", J), ("target", b)):
            big = float(np.max(np.abs(a)))
            if big > MAX_ENTRY:
                raise TaskprioError(
                    f"{name}[{k}] {what} has an entry of magnitude {big:.3g}, above "
                    f"{MAX_ENTRY:.3g}: its singular values would overflow; rescale the level's "
                    "units"
                )
        out.append((J, b))
    return out


@dataclass(frozen=True)
class Solution:
    """The answer to a :class:`Problem`.

    Attributes:
        x: the solution (n,).
        levels: one :class:`LevelDiagnostics` per level (over its active rows; a level
            without active rows reads sigma_min = inf, damping 0, rank 0).
        active: per row of the problem, whether it was kept (set-based rows may not be).
        removed: the directions removed from the null space, as rows (r, n), in the metric
            of the weight (z = L^T x) when there is one.
        backend: ``"reference"`` or ``"compiled"``: the path that produced x.
        handed_over: True when the engine gave the problem to the reference.
    """

    x: Array
    levels: tuple[LevelDiagnostics, ...]
    active: NDArray[np.bool_]
    removed: Array
    backend: str
    handed_over: bool
