r"""Batched prioritized solves: B problems of one structure in one call, in parallel.

A batch is B problems with the same levels (the same rows per level, method, projector and
inverse policies) and different rows and targets: B copies of a robot in different states,
for reinforcement learning or dataset generation. The rows are given stacked,
``J`` of shape (B, M, n) and ``b`` of shape (B, M), with ``sizes`` the rows per level.

There is no second recursion here. The compiled backend runs the engine's own recursion
(:func:`taskprio.hierarchy.engine.kernel.recursion_ws`, or
:func:`~taskprio.hierarchy.engine.kernel.solve_ws` when some rows are set-based) once per
problem inside one numba ``prange`` loop. The batch is split into chunks; every chunk is
processed by one thread with its own workspace, so nothing is allocated per problem. The
threads are numba's: ``NUMBA_NUM_THREADS`` (or the usual OpenMP/TBB variables) at start-up,
:func:`numba.set_num_threads` at run time. The problems the engine hands over (a user-defined
inverse policy; low-isotropic damping of a repeated smallest singular value, see
:mod:`taskprio.hierarchy.problem`) are answered by the reference recursion, one by one, and
marked in ``handed_over``. Every problem therefore gets exactly the answer of
:func:`taskprio.hierarchy.resolve_velocity` on the same backend.
"""

from __future__ import annotations

import operator
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import real_array
from taskprio.errors import TaskprioError
from taskprio.hierarchy.batch_jax import solve_batch_jax
from taskprio.hierarchy.batch_lq import fast_batch_kernel, fast_int_size, fast_workspace_size
from taskprio.hierarchy.engine.kernel import (
    HAND_OVER,
    NONFINITE,
    recursion_ws,
    solve_ws,
    workspace_size,
)
from taskprio.hierarchy.problem import MAX_ENTRY, Problem, check_backend, check_method
from taskprio.hierarchy.solve import NUMBA_MISSING, plan, resolve
from taskprio.inverses import InversePolicy, InverseSpec, as_policies
from taskprio.jit import CACHE, HAVE_NUMBA, numba

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

#: The backend name of the JAX recursion (:mod:`taskprio.hierarchy.batch_jax`), accepted by
#: the batch functions beside the backends of :func:`taskprio.hierarchy.resolve`.
JAX = "jax"
#: The message for set-based rows given to the JAX backend.
JAX_MODES = "backend 'jax' does not take set-based rows (modes): use backend 'auto' or 'compiled'"

#: Chunks per thread of a batch: more than one, so that a thread slowed down by another
#: process does not hold the whole call back, few enough that the workspaces stay small.
CHUNKS_PER_THREAD = 4


class BatchEntryError(TaskprioError):
    """An entry of a batch that is NaN, infinite or above the largest allowed entry.

    The bound is :data:`~taskprio.hierarchy.problem.MAX_ENTRY`; the message names the first
    such entry.

    Attributes:
        argument: ``"J"`` or ``"b"``.
        index: the problem (the first axis of J and b).
        row: the row of that problem.
    """

    def __init__(self, message: str, argument: str, index: int, row: int) -> None:
        super().__init__(message)
        self.argument = argument
        self.index = index
        self.row = row


@dataclass(frozen=True)
class BatchSolution:
    """The answers to B problems of one structure (:func:`solve_batch`).

    Attributes:
        x: the solutions (B, n).
        sigma_min: per problem and level, the smallest singular value of the projected
            Jacobian (0.0 when the level lost a direction, inf for a level without active
            rows), shape (B, L).
        damping: per problem and level, the damping factor lambda of the smallest direction
            (B, L).
        rank: per problem and level, the numerical rank (B, L), int64.
        active: per problem and row, whether the solution kept it (B, M); all True without
            set-based rows.
        backend: ``"compiled"`` when the engine's kernel answered the problems that were not
            handed over, ``"jax"`` when the JAX recursion did, else ``"reference"``.
        handed_over: per problem, True when the engine gave it to the reference (B,).
    """

    x: Array
    sigma_min: Array
    damping: Array
    rank: IntArray
    active: BoolArray
    backend: str
    handed_over: BoolArray


@dataclass(frozen=True)
class VelocityBatchResult:
    """Result of :func:`resolve_velocity_batch`.

    Attributes:
        qdot: joint velocities (B, n).
        sigma_min: smallest singular value of each level's projected Jacobian (B, L).
        damping: damping factor lambda applied to each level's smallest direction (B, L).
        rank: numerical rank of each level's projected Jacobian (B, L), int64.
        backend: the path that answered the problems not handed over: ``"compiled"``,
            ``"jax"`` or ``"reference"``.
        handed_over: per problem, True when the engine gave it to the reference (B,).
    """

    qdot: Array
    sigma_min: Array
    damping: Array
    rank: IntArray
    backend: str
    handed_over: BoolArray


@dataclass(frozen=True)
class AccelerationBatchResult:
    """Result of :func:`resolve_acceleration_batch`.

    Attributes:
        qddot: joint accelerations (B, n).
        sigma_min: smallest singular value of each level's projected Jacobian (B, L).
        damping: damping factor lambda applied to each level's smallest direction (B, L).
        rank: numerical rank of each level's projected Jacobian (B, L), int64.
        backend: the path that answered the problems not handed over: ``"compiled"``,
            ``"jax"`` or ``"reference"``.
        handed_over: per problem, True when the engine gave it to the reference (B,).
    """

    qddot: Array
    sigma_min: Array
    damping: Array
    rank: IntArray
    backend: str
    handed_over: BoolArray


def batch_kernel(
    J: Array,
    b: Array,
    offs: IntArray,
    pols: Array,
    norms: Array,
    modes: IntArray,
    method: int,
    damped_projector: bool,
    set_based: bool,
    x: Array,
    diag: Array,
    active: IntArray,
    status: IntArray,
    ws: Array,
    Q: Array,
    wq: Array,
    Jc: Array,
    bc: Array,
    offc: IntArray,
) -> None:
    """The engine's recursion on every problem of the batch, chunks in parallel.

    Problem i gets ``status[i]`` as returned by the engine (its count of removed directions,
    or :data:`~taskprio.hierarchy.engine.kernel.HAND_OVER`), or
    :data:`~taskprio.hierarchy.engine.kernel.NONFINITE` for an entry that is not finite or
    above :data:`~taskprio.hierarchy.problem.MAX_ENTRY`; x[i] (n) and diag[i] (L, 3) are
    meaningful for a status >= 0 only. With ``set_based`` every problem goes through
    :func:`~taskprio.hierarchy.engine.kernel.solve_ws` with its ``modes[i]`` (M) and writes
    ``active[i]`` (M), else through :func:`~taskprio.hierarchy.engine.kernel.recursion_ws`
    (``modes`` and ``active`` are not read). The scratch ws, Q, wq, Jc, bc, offc has one
    slice per chunk (their first axis; the number of chunks).
    """
    B = J.shape[0]
    chunks = ws.shape[0]
    step = (B + chunks - 1) // chunks
    for c in numba.prange(chunks):
        for i in range(c * step, min(B, (c + 1) * step)):
            # The engine returns NONFINITE itself for an entry not finite or above MAX_ENTRY.
            if set_based:
                status[i] = solve_ws(
                    J[i],
                    b[i],
                    offs,
                    pols,
                    norms,
                    modes[i],
                    method,
                    damped_projector,
                    x[i],
                    diag[i],
                    active[i],
                    Q[c],
                    wq[c],
                    ws[c],
                    Jc[c],
                    bc[c],
                    offc[c],
                )
            else:
                status[i] = recursion_ws(
                    J[i],
                    b[i],
                    offs,
                    pols,
                    norms,
                    method,
                    damped_projector,
                    False,
                    x[i],
                    diag[i],
                    Q[c],
                    wq[c],
                    ws[c],
                )


if HAVE_NUMBA:
    # The only caller of the engine's kernels that nothing else calls: numba keys its cache
    # on this file, and the engine's digest folder on theirs, so both stay fresh.
    batch_kernel = numba.jit(nopython=True, nogil=True, parallel=True, cache=CACHE)(batch_kernel)


def _real(value: ArrayLike, name: str, ndim: int, shape: str) -> Array:
    """``value`` as a C-contiguous float64 array of ``ndim`` dimensions, or a TaskprioError."""
    a = np.ascontiguousarray(real_array(value, name, f"array of shape {shape}"))
    if a.ndim != ndim:
        raise TaskprioError(f"{name} must have shape {shape}, got shape {a.shape}")
    # A read-only array would make numba compile (and cache) a second kernel for its type.
    return a if a.flags.writeable else a.copy()


def check_batch(
    J: ArrayLike, b: ArrayLike, sizes: Sequence[int], *, empty_levels: bool = False
) -> tuple[Array, Array, tuple[int, ...]]:
    """J (B, M, n) and b (B, M) as C-contiguous float64 arrays, and the sizes as a tuple.

    Args:
        J: stacked rows per problem (B, M, n).
        b: stacked targets per problem (B, M).
        sizes: rows per level, summing to M.
        empty_levels: whether a level may have no rows (else each needs at least one, as for
            :func:`taskprio.hierarchy.resolve_velocity`).

    Raises:
        TaskprioError: naming the argument (and the first bad level) for a wrong shape, a
            non-integer or negative size, sizes that do not sum to M, no columns. Entries are
            checked by the solve.
    """
    Ja = _real(J, "J", 3, "(B, M, n)")
    B, M, n = Ja.shape
    if n == 0:
        raise TaskprioError("J has zero columns")
    if M == 0:
        raise TaskprioError("J has zero rows: a problem needs at least one level with rows")
    ba = _real(b, "b", 2, f"(B, M) = ({B}, {M})")
    if ba.shape != (B, M):
        raise TaskprioError(f"b must have shape (B, M) = ({B}, {M}) to match J, got {ba.shape}")
    if isinstance(sizes, str | bytes) or not isinstance(sizes, Sequence | np.ndarray):
        raise TaskprioError(f"sizes must be a sequence of rows per level, got {sizes!r}")
    if len(sizes) == 0:
        raise TaskprioError("sizes must hold at least one level")
    out: list[int] = []
    for k, s in enumerate(sizes):
        try:
            m = operator.index(s)
        except TypeError as e:
            raise TaskprioError(f"sizes[{k}] must be an integer, got {s!r}") from e
        if m < 0 or (m == 0 and not empty_levels):
            raise TaskprioError(
                f"sizes[{k}] is {m}: every level needs at least one row"
                if m == 0
                else f"sizes[{k}] is {m}: rows per level cannot be negative"
            )
        out.append(m)
    if sum(out) != M:
        raise TaskprioError(f"sizes sum to {sum(out)} rows, but J has M = {M} rows per problem")
    return Ja, ba, tuple(out)


def _entry_error(J: Array, b: Array, i: int) -> BatchEntryError:
    """The error naming the first entry of problem i that is not finite or above MAX_ENTRY."""
    for name, a in (("J", J[i]), ("b", b[i])):
        bad = np.flatnonzero(~(np.abs(a) <= MAX_ENTRY))
        if bad.size:
            where = np.unravel_index(int(bad[0]), a.shape)
            at = f"row {where[0]}" + (f", column {where[1]}" if a.ndim == 2 else "")
            v = float(a[where])
            if not np.isfinite(v):
                text = f"{name}[{i}] has a NaN or infinite entry at {at}"
            else:
                text = (
                    f"{name}[{i}] has an entry of magnitude {abs(v):.3g} at {at}, above "
                    f"{MAX_ENTRY:g}: its singular values would overflow; rescale the level's units"
                )
            return BatchEntryError(text, name, i, int(where[0]))
    raise AssertionError(f"problem {i} has no bad entry")  # pragma: no cover


def _first_bad(J: Array, b: Array) -> int | None:
    """The index of the first problem with an entry not finite or above MAX_ENTRY, or None."""
    ok = (np.abs(J) <= MAX_ENTRY).all(axis=(1, 2)) & (np.abs(b) <= MAX_ENTRY).all(axis=1)
    bad = np.flatnonzero(~ok)
    return int(bad[0]) if bad.size else None


def _reference_into(
    J: Array,
    b: Array,
    sizes: tuple[int, ...],
    policies: tuple[InversePolicy, ...],
    method: str,
    projector: str,
    modes: NDArray[np.int8] | None,
    i: int,
    x: Array,
    diag: Array,
    active: BoolArray,
) -> None:
    """Problem i solved by the reference recursion, written into x[i], diag[i], active[i]."""
    problem = Problem(
        J[i], b[i], sizes, method, projector, policies, None, None if modes is None else modes[i]
    )
    sol = resolve(problem, "reference")
    x[i] = sol.x
    diag[i] = [(lv.sigma_min, lv.damping, lv.rank) for lv in sol.levels]
    active[i] = sol.active


def solve_batch(
    J: ArrayLike,
    b: ArrayLike,
    sizes: Sequence[int],
    policies: Sequence[InversePolicy],
    *,
    method: str = "nakamura",
    projector: str = "exact",
    modes: ArrayLike | None = None,
    backend: str = "auto",
) -> BatchSolution:
    """B problems of one structure, each as :func:`taskprio.hierarchy.resolve` solves it.

    Args:
        J: stacked rows per problem (B, M, n), in the units of each level's task.
        b: stacked targets per problem (B, M).
        sizes: rows per level, summing to M; a level may have none (it is skipped: sigma_min
            inf, damping 0, rank 0).
        policies: one inverse policy per level.
        method: ``"nakamura"`` or ``"chiaverini"``.
        projector: ``"exact"`` or ``"damped"``.
        modes: per problem and row, 0 for an equality row, +1 or -1 for a set-based row (the
            sign of its outward direction), shape (B, M) (see
            :class:`~taskprio.hierarchy.Problem`); None when every row is an equality.
        backend: ``"auto"`` (the engine where it can answer), ``"compiled"`` (the engine; an
            error without numba), ``"reference"`` (the NumPy recursion, one by one) or
            ``"jax"`` (:mod:`taskprio.hierarchy.batch_jax`, on JAX's device; an error naming
            the package without jax; no set-based rows).

    Returns:
        :class:`BatchSolution`.

    Raises:
        BatchEntryError: a non-finite entry or one above
            :data:`~taskprio.hierarchy.problem.MAX_ENTRY` (naming the first bad problem, row
            and column).
        TaskprioError: a bad shape (naming the argument), an unknown method, projector or
            backend, a policy count that is not the number of levels, ``"compiled"`` without
            numba.
    """
    if backend != JAX:
        check_backend(backend)
    check_method(method, projector)
    Ja, ba, sz = check_batch(J, b, sizes, empty_levels=True)
    B, M, n = Ja.shape
    L = len(sz)
    pols_t = tuple(policies)
    if len(pols_t) != L:
        raise TaskprioError(f"{len(pols_t)} inverse policies for {L} levels")
    md: NDArray[np.int8] | None = None
    if modes is not None:
        md = np.ascontiguousarray(modes, dtype=np.int8)
        if md.shape != (B, M):
            raise TaskprioError(f"modes must have shape (B, M) = ({B}, {M}), got {md.shape}")
    x = np.zeros((B, n))
    diag = np.zeros((B, L, 3))
    active = np.ones((B, M), dtype=bool)
    handed = np.zeros(B, dtype=bool)
    offs, rows = plan(pols_t, sz)
    if backend == JAX:
        if md is not None:
            raise TaskprioError(JAX_MODES)
        return _solve_jax(Ja, ba, sz, pols_t, rows, method, projector)
    engine = backend != "reference" and HAVE_NUMBA and rows is not None
    if backend == "compiled" and not HAVE_NUMBA:
        raise TaskprioError(NUMBA_MISSING)
    if not engine:
        bad = _first_bad(Ja, ba)
        if bad is not None:
            raise _entry_error(Ja, ba, bad)
        handed[:] = backend != "reference" and HAVE_NUMBA
        for i in range(B):
            _reference_into(Ja, ba, sz, pols_t, method, projector, md, i, x, diag, active)
    elif B and rows is not None:
        status = _run_kernel(Ja, ba, offs, rows, md, method, projector, x, diag, active)
        bad_problems = np.flatnonzero(status == NONFINITE)
        if bad_problems.size:
            raise _entry_error(Ja, ba, int(bad_problems[0]))
        handed = status == HAND_OVER
        for i in np.flatnonzero(handed).tolist():
            _reference_into(Ja, ba, sz, pols_t, method, projector, md, i, x, diag, active)
    return _solution(x, diag, active, "compiled" if engine else "reference", handed)


def _solution(
    x: Array, diag: Array, active: BoolArray, backend: str, handed: BoolArray
) -> BatchSolution:
    """The :class:`BatchSolution` of x (B, n) and the diagnostics diag (B, L, 3)."""
    return BatchSolution(
        x,
        diag[:, :, 0].copy(),
        diag[:, :, 1].copy(),
        diag[:, :, 2].astype(np.int64),
        active,
        backend,
        handed,
    )


def _solve_jax(
    J: Array,
    b: Array,
    sizes: tuple[int, ...],
    policies: tuple[InversePolicy, ...],
    rows: Array | None,
    method: str,
    projector: str,
) -> BatchSolution:
    """:func:`solve_batch` with ``backend="jax"``: the JAX recursion.

    The reference answers where it must (a user policy: every problem; a repeated smallest
    singular value under low-isotropic damping: those problems).
    """
    bad = _first_bad(J, b)
    if bad is not None:
        raise _entry_error(J, b, bad)
    B, M, n = J.shape
    x = np.zeros((B, n))
    diag = np.zeros((B, len(sizes), 3))
    active = np.ones((B, M), dtype=bool)
    handed = np.ones(B, dtype=bool)
    if rows is not None and B:
        x, diag, handed = solve_batch_jax(J, b, sizes, rows, method, projector)
    for i in np.flatnonzero(handed).tolist():
        _reference_into(J, b, sizes, policies, method, projector, None, i, x, diag, active)
    return _solution(x, diag, active, JAX if rows is not None else "reference", handed)


def _run_kernel(
    J: Array,
    b: Array,
    offs: IntArray,
    pols: Array,
    modes: NDArray[np.int8] | None,
    method: str,
    projector: str,
    x: Array,
    diag: Array,
    active: BoolArray,
) -> IntArray:
    """:func:`batch_kernel` on a validated batch with its scratch.

    Returns the statuses (B,) and writes x, diag and (set-based rows) active.
    """
    B, M, n = J.shape
    L = offs.shape[0] - 1
    chunks = max(1, min(B, CHUNKS_PER_THREAD * numba.get_num_threads()))
    Mq = max(M, 1)
    set_based = modes is not None
    status = np.empty(B, dtype=np.int64)
    act = np.empty((B, M) if set_based else (1, 1), dtype=np.int64)
    rows = (chunks, Mq) if set_based else (chunks, 1)
    if not set_based and method == "nakamura" and projector == "exact":
        # The LQ path for well-conditioned levels, the engine's recursion for the rest.
        fast_batch_kernel(
            J,
            b,
            offs,
            pols,
            x,
            diag,
            status,
            np.empty(B, dtype=np.int64),
            np.empty((chunks, workspace_size(M, n))),
            np.empty((chunks, Mq, n)),
            np.empty((chunks, Mq)),
            np.empty((chunks, fast_workspace_size(M, n))),
            np.empty((chunks, fast_int_size(M, n)), dtype=np.int64),
        )
        return status
    batch_kernel(
        J,
        b,
        offs,
        pols,
        np.zeros(L),
        np.zeros((1, 1), dtype=np.int64) if modes is None else modes.astype(np.int64),
        0 if method == "nakamura" else 1,
        projector == "damped",
        set_based,
        x,
        diag,
        act,
        status,
        np.empty((chunks, workspace_size(M, n))),
        np.empty((chunks, Mq, n)),
        np.empty((chunks, Mq)),
        np.empty((*rows, n)),
        np.empty(rows),
        np.empty((chunks, L + 1), dtype=np.int64),
    )
    if set_based:
        active[:] = act != 0
    return status


def _levels_batch(
    J: ArrayLike,
    b: ArrayLike,
    sizes: Sequence[int],
    method: str,
    inverse: InverseSpec | Sequence[InverseSpec],
    projector: str,
    backend: str,
) -> BatchSolution:
    """The shared body of the two public batch resolvers (levels of >= 1 row each)."""
    Ja, ba, sz = check_batch(J, b, sizes)
    return solve_batch(
        Ja,
        ba,
        sz,
        as_policies(inverse, len(sz)),
        method=method,
        projector=projector,
        backend=backend,
    )


def resolve_velocity_batch(
    J: ArrayLike,
    b: ArrayLike,
    sizes: Sequence[int],
    *,
    method: str = "nakamura",
    inverse: InverseSpec | Sequence[InverseSpec] = "pinv",
    projector: str = "exact",
    backend: str = "auto",
) -> VelocityBatchResult:
    r"""Joint velocities of B prioritized velocity problems :math:`J_k \dot q = \dot x_k`.

    Problem i is :func:`taskprio.hierarchy.resolve_velocity` on the levels
    ``(J[i, offs[k]:offs[k+1]], b[i, offs[k]:offs[k+1]])``, ``offs`` the cumulative sums of
    ``sizes``, with the same answer on the same backend.

    Args:
        J: the stacked task Jacobians of every problem (B, M, n), in each task's units per
            joint velocity unit (m/s or rad/s per rad/s).
        b: the stacked task velocities xdot_k of every problem (B, M) [m/s, rad/s].
        sizes: rows per level (each >= 1), highest priority first, summing to M.
        method: ``"nakamura"`` or ``"chiaverini"``.
        inverse: ``"pinv"``, a built-in policy of :mod:`taskprio.inverses` or a user policy
            (answered by the reference), one for every level or a sequence of one per level.
        projector: ``"exact"`` or ``"damped"`` (Chiaverini only).
        backend: ``"auto"`` (the engine where it can answer), ``"compiled"``,
            ``"reference"`` or ``"jax"`` (the JAX recursion on a GPU or the CPU, equal to the
            reference to about 1e-9; needs the ``gpu`` extra).

    Returns:
        :class:`VelocityBatchResult`: ``qdot`` (B, n) [rad/s], ``sigma_min``, ``damping``,
        ``rank`` (B, L), ``backend`` and ``handed_over`` (B,).

    Raises:
        TaskprioError: a bad shape or size, a non-finite or overflowing entry (naming the
            argument and the first bad problem, row and column), an unknown method, projector,
            inverse or backend. Singular or conflicting levels never raise.
    """
    sol = _levels_batch(J, b, sizes, method, inverse, projector, backend)
    return VelocityBatchResult(
        sol.x, sol.sigma_min, sol.damping, sol.rank, sol.backend, sol.handed_over
    )


def resolve_acceleration_batch(
    J: ArrayLike,
    b: ArrayLike,
    sizes: Sequence[int],
    *,
    method: str = "nakamura",
    inverse: InverseSpec | Sequence[InverseSpec] = "pinv",
    projector: str = "exact",
    backend: str = "auto",
) -> AccelerationBatchResult:
    r"""Joint accelerations of B prioritized problems :math:`J_k \ddot q = a_k`.

    :math:`a_k = \ddot x^*_k - \dot J_k \dot q` per problem (reference acceleration with
    feedback, minus the drift). Problem i is :func:`taskprio.hierarchy.resolve_acceleration`
    on its levels; arguments as :func:`resolve_velocity_batch` with ``b`` in m/s^2 and
    rad/s^2.

    Returns:
        :class:`AccelerationBatchResult`: ``qddot`` (B, n) [rad/s^2], ``sigma_min``,
        ``damping``, ``rank`` (B, L), ``backend`` and ``handed_over`` (B,).
    """
    sol = _levels_batch(J, b, sizes, method, inverse, projector, backend)
    return AccelerationBatchResult(
        sol.x, sol.sigma_min, sol.damping, sol.rank, sol.backend, sol.handed_over
    )
