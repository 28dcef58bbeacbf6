r"""One entry that resolves a :class:`~taskprio.hierarchy.problem.Problem` on a chosen backend.

:func:`resolve` runs the compiled engine (:mod:`taskprio.hierarchy.engine`) or the reference
(:mod:`taskprio.hierarchy.reference`) on the same problem, with the same rules, and says in
the :class:`~taskprio.hierarchy.problem.Solution` which one answered. A weight :math:`W = L L^T`
is handled by both in the same way: the levels are solved in :math:`z = L^T x` on
:math:`J_k L^{-T}` and mapped back, so each level minimises :math:`x^T W x` among the solutions
left by the higher levels and the null spaces are W-orthogonal (dynamically consistent for
W = M).
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.linalg.blas import dtrsm
from scipy.linalg.lapack import dpotrf, dtrtrs

from taskprio.errors import TaskprioError
from taskprio.hierarchy import reference
from taskprio.hierarchy.engine.kernel import HAND_OVER, NONFINITE, solve_ws, workspace_size
from taskprio.hierarchy.engine.policies import policy_row
from taskprio.hierarchy.engine.triangular import rows_times_inverse_transpose, solve_transpose
from taskprio.hierarchy.problem import MAX_ENTRY, Problem, Solution, check_backend, check_method
from taskprio.hierarchy.results import LevelDiagnostics
from taskprio.inverses import InversePolicy
from taskprio.jit import HAVE_NUMBA

Array = NDArray[np.float64]

#: The message of ``backend="compiled"`` without numba.
NUMBA_MISSING = (
    "backend 'compiled' needs numba, which is not installed: pip install numba "
    "(or use backend='reference')"
)

#: Per (policies, sizes): level offsets and the kernel's policy rows (None: a user policy).
_PLANS: dict[Any, tuple[NDArray[np.int64], Array | None]] = {}
_MAX_PLANS = 256


def plan(
    policies: tuple[InversePolicy, ...], sizes: tuple[int, ...]
) -> tuple[NDArray[np.int64], Array | None]:
    """Row offsets and kernel policy rows of a structure (cached).

    The rows are None for a user policy, which only the reference can apply.
    """
    try:
        key: Any = (policies, sizes)
        got = _PLANS.get(key)
    except TypeError:  # an unhashable user policy
        key, got = None, None
    if got is not None:
        return got
    offs = np.zeros(len(sizes) + 1, dtype=np.int64)
    offs[1:] = np.cumsum(sizes)
    rows = [policy_row(p) for p in policies]
    pols = None if any(r is None for r in rows) else np.array(rows, dtype=float).reshape(-1, 4)
    got = (offs, pols)
    if key is not None and len(_PLANS) < _MAX_PLANS:
        _PLANS[key] = got
    return got


def cholesky(weight: Array) -> Array:
    """Lower Cholesky factor of an SPD weight (LAPACK potrf), or a TaskprioError."""
    L, info = dpotrf(0.5 * (weight + weight.T), lower=1, clean=1)
    if info != 0:
        raise TaskprioError("weight must be symmetric positive definite")
    return np.asarray(L)


def _first_nonfinite(problem: Problem) -> TaskprioError:
    """The error naming the first non-finite row: its level (index and name) and row."""
    offs = problem.offsets
    with np.errstate(invalid="ignore"):
        nan_J = np.asarray(~np.isfinite(problem.J).all(axis=1), dtype=bool)
        nan_b = ~np.isfinite(problem.b)
        big_J = np.asarray((np.abs(problem.J) > MAX_ENTRY).any(axis=1), dtype=bool)
        big_b = np.abs(problem.b) > MAX_ENTRY
    bad = np.flatnonzero(nan_J | nan_b | big_J | big_b)
    row = int(bad[0]) if bad.size else 0
    k = int(np.searchsorted(offs, row, side="right") - 1)
    what = "J" if nan_J[row] or big_J[row] else "target"
    named = f" ({problem.names[k]!r})" if k < len(problem.names) else ""
    where = f"(row {row - int(offs[k])})"
    if nan_J[row] or nan_b[row]:
        return TaskprioError(f"levels[{k}]{named} {what} contains NaN or infinite entries {where}")
    return TaskprioError(
        f"levels[{k}]{named} {what} has an entry above {MAX_ENTRY:.3g} in magnitude {where}: "
        "its singular values would overflow; rescale the level's units"
    )


def resolve(problem: Problem, backend: str = "auto", *, chol: Array | None = None) -> Solution:
    r"""Solve ``problem`` on ``backend`` (``"auto"``, ``"reference"`` or ``"compiled"``).

    Args:
        problem: the levels, their policies and options.
        backend: which implementation answers (see :mod:`taskprio.hierarchy.problem`).
        chol: the lower Cholesky factor of ``problem.weight`` when the caller has it
            (default: ``problem.chol``, else W is factored here).

    Returns:
        :class:`~taskprio.hierarchy.problem.Solution`: x, per-level diagnostics over the
        active rows (residual :math:`J_k x - b_k`), the active rows, the backend that answered
        and whether the engine handed the problem to the reference.

    Raises:
        TaskprioError: an unknown backend, ``"compiled"`` without numba, a non-finite entry
            (naming the level and row), a weight that is not SPD.
    """
    check_backend(backend)
    check_method(problem.method, problem.projector)
    J, b = problem.J, problem.b
    if problem.weight is not None:
        if chol is None:
            chol = problem.chol if problem.chol is not None else cholesky(problem.weight)
        # A = J L^{-T}: the triangular solve A L^T = J. A NaN or infinite entry of J gives
        # one in A, which both backends refuse (naming the entry of J).
        A = np.empty(J.shape)
        if HAVE_NUMBA:
            rows_times_inverse_transpose(
                J if J.flags.c_contiguous else np.ascontiguousarray(J),
                np.ascontiguousarray(chol),
                A,
            )
        else:
            A = np.ascontiguousarray(dtrsm(1.0, chol, J, side=1, lower=1, trans_a=1))
    else:
        # The kernels take writable C-ordered float64 arrays (one compiled specialisation).
        A = J if J.flags.c_contiguous and J.flags.writeable else np.array(J, order="C")
    if not (b.flags.c_contiguous and b.flags.writeable):
        b = np.array(b)
    offs, pols = plan(problem.policies, problem.sizes)
    handed_over = False
    if backend != "reference":
        if not HAVE_NUMBA:
            if backend == "compiled":
                raise TaskprioError(NUMBA_MISSING)
        elif pols is None:
            handed_over = True
        else:
            sol = _engine(problem, A, b, offs, pols)
            if sol is not None:
                return _finish(problem, offs, chol, *sol, "compiled", False)
            handed_over = True
    return _finish(problem, offs, chol, *_reference(problem, A, b, offs), "reference", handed_over)


class _Scratch:
    """The engine's buffers of one problem shape, overwritten by every call (none returned).

    ``modes`` and ``norms`` hold zeros (no set-based rows; each level's own norm).
    """

    __slots__ = ("Jc", "Q", "bc", "modes", "norms", "offc", "wq", "ws")

    def __init__(self, M: int, n: int, L: int, set_based: bool) -> None:
        Mq = max(M, 1)
        self.Q = np.empty((Mq, n))
        self.wq = np.empty(Mq)
        self.ws = np.empty(workspace_size(M, n))
        rows = Mq if set_based else 1  # the set-based scratch is used only with such rows
        self.Jc = np.empty((rows, n))
        self.bc = np.empty(rows)
        self.offc = np.empty(L + 1, dtype=np.int64)
        self.modes = np.zeros(M, dtype=np.int64)
        self.norms = np.zeros(L)


#: Per thread (a sweep resolves in several), the scratch of the shapes last solved.
_SCRATCH = threading.local()
_MAX_SCRATCH = 32


def _scratch(M: int, n: int, L: int, set_based: bool) -> _Scratch:
    """This thread's scratch for the shape (a control loop allocates it once)."""
    cache: dict[tuple[int, int, int, bool], _Scratch] | None = getattr(_SCRATCH, "cache", None)
    if cache is None:
        cache = _SCRATCH.cache = {}
    key = (M, n, L, set_based)
    got = cache.get(key)
    if got is None:
        if len(cache) >= _MAX_SCRATCH:
            cache.clear()
        got = cache[key] = _Scratch(M, n, L, set_based)
    return got


def _engine(
    problem: Problem, A: Array, b: Array, offs: NDArray[np.int64], pols: Array
) -> tuple[Array, Array, NDArray[np.bool_], Array] | None:
    """(z, diag (L, 3), active, removed rows) from the engine, None to hand over."""
    M, n = A.shape
    L = len(problem.sizes)
    set_based = problem.modes is not None
    sc = _scratch(M, n, L, set_based)
    if set_based:
        modes = problem.modes.astype(np.int64)  # type: ignore[union-attr]
    else:
        modes = sc.modes
    norms = sc.norms if problem.norms is None else problem.norms
    x = np.empty(n)
    diag = np.empty((L, 3))
    active = np.empty(M, dtype=np.int64)
    Q, wq, ws, Jc, bc, offc = sc.Q, sc.wq, sc.ws, sc.Jc, sc.bc, sc.offc
    r = solve_ws(
        A,
        b,
        offs,
        pols,
        norms,
        modes,
        0 if problem.method == "nakamura" else 1,
        problem.projector == "damped",
        x,
        diag,
        active,
        Q,
        wq,
        ws,
        Jc,
        bc,
        offc,
    )
    if r == HAND_OVER:
        return None
    if r == NONFINITE:
        raise _first_nonfinite(problem)
    return x, diag, active.astype(bool), Q[:r].copy()


def _reference(
    problem: Problem, A: Array, b: Array, offs: NDArray[np.int64]
) -> tuple[Array, Array, NDArray[np.bool_], Array]:
    """(z, diag (L, 3), active, removed rows) from the reference recursion."""
    # NaN compares False: "not <=" catches it as well as an entry above MAX_ENTRY.
    if not all(a.size == 0 or float(np.max(np.abs(a))) <= MAX_ENTRY for a in (A, b)):
        raise _first_nonfinite(problem)
    L = len(problem.sizes)
    mats = [(A[offs[k] : offs[k + 1]], b[offs[k] : offs[k + 1]]) for k in range(L)]
    norms = None if problem.norms is None else problem.norms.tolist()
    if problem.modes is None:
        z, diags, Q = reference.recursion(
            mats, problem.method, problem.policies, problem.projector, norms
        )
        active = np.ones(A.shape[0], dtype=bool)
    else:
        modes = [problem.modes[offs[k] : offs[k + 1]] for k in range(L)]
        z, diags, Q, act = reference.solve_set_based(
            mats, modes, problem.method, problem.policies, problem.projector, norms
        )
        active = np.concatenate(act) if act else np.zeros(0, dtype=bool)
    return z, np.array(diags, dtype=float).reshape(L, 3), active, Q


def _finish(
    problem: Problem,
    offs: NDArray[np.int64],
    chol: Array | None,
    z: Array,
    diag: Array,
    active: NDArray[np.bool_],
    removed: Array,
    backend: str,
    handed_over: bool,
) -> Solution:
    """The solution in x coordinates with its per-level diagnostics."""
    if chol is None:
        x = z
    elif HAVE_NUMBA:
        x = np.empty(z.shape[0])
        solve_transpose(np.ascontiguousarray(chol), np.ascontiguousarray(z), x)
    else:
        x, _ = dtrtrs(chol, z, lower=1, trans=1)  # L^T x = z
        x = np.asarray(x)
    res = problem.J @ x - problem.b
    all_active = bool(active.all())
    levels = []
    for k, d in enumerate(diag.tolist()):
        sl = slice(int(offs[k]), int(offs[k + 1]))
        rk = res[sl] if all_active else res[sl][active[sl]]
        levels.append(LevelDiagnostics(d[0], d[1], int(d[2]), rk))
    return Solution(x, tuple(levels), active, removed, backend, handed_over)
