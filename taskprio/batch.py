r"""A stack resolved for B configurations at once: the body of ``Stack.velocity_batch``.

:func:`stack_velocity_batch` fills the rows of a :class:`~taskprio.stack.Stack` for every
configuration of ``Q`` (one Pinocchio pass and one :meth:`~taskprio.stack.Stack.build` each,
in Python) and resolves them in one call of
:func:`taskprio.hierarchy.batch.solve_batch`: the engine's recursion once per problem in a
numba ``prange`` loop. Configurations whose stacks have the same rows per level (the same
set-based rows inside their bands, for joint limits) form one batch; there are as many calls
as such structures. Set-based rows are activated inside the engine's call, as in
:meth:`Stack.velocity <taskprio.stack.Stack.velocity>`. The result says how the time divides
between the fill and the solve.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from taskprio.errors import TaskprioError
from taskprio.hierarchy.batch import BatchEntryError, solve_batch
from taskprio.hierarchy.problem import Problem
from taskprio.robot import Robot

if TYPE_CHECKING:  # taskprio.stack imports this module for Stack.velocity_batch
    from taskprio.stack import Stack

Array = NDArray[np.float64]


@dataclass(frozen=True)
class StackVelocityBatchResult:
    """Result of :func:`stack_velocity_batch` (``Stack.velocity_batch``).

    Attributes:
        qdot: joint velocity per configuration (B, nv) [rad/s, m/s].
        sigma_min: per configuration and level, the smallest singular value of the projected
            Jacobian (0.0 when the level lost a direction, inf for a level without active
            rows), shape (B, L).
        damping: per configuration and level, the damping factor lambda (B, L).
        rank: per configuration and level, the numerical rank (B, L), int64.
        backend: ``"compiled"`` when the engine answered the configurations that were not
            handed over, else ``"reference"``.
        handed_over: per configuration, True when the engine gave it to the reference (B,).
        structures: how many distinct structures (rows per level) the batch held, i.e. how
            many batched solves ran.
        fill_seconds: wall time of the fill: robot updates, task rows, stacking [s].
        solve_seconds: wall time of the batched solves [s].
    """

    qdot: Array
    sigma_min: Array
    damping: Array
    rank: NDArray[np.int64]
    backend: str
    handed_over: NDArray[np.bool_]
    structures: int
    fill_seconds: float
    solve_seconds: float


def stack_velocity_batch(stack: Stack, robot: Robot, Q: ArrayLike) -> StackVelocityBatchResult:
    r"""Joint velocities of ``stack`` at B configurations, resolved in batched calls.

    Configuration i gets what ``robot.update(Q[i]); stack.velocity(robot)`` returns (velocity
    targets :math:`\dot x_d + K_p e` at zero joint velocity, the stack's method, projector,
    inverses and backend). The robot and the set-based tasks' active rows are left as they
    were before the call.

    Args:
        stack: the stack (its tasks' targets apply to every configuration).
        robot: the robot whose Pinocchio model fills the rows.
        Q: configurations (B, nq), B >= 1, each a valid configuration of the robot [rad, m].

    Returns:
        :class:`StackVelocityBatchResult` with ``qdot`` (B, nv), the per-level diagnostics
        (B, L), the backend, the hand-overs and the time split between fill and solve.

    Raises:
        TaskprioError: Q not of shape (B, nq) or empty, a configuration that is not valid
            (naming ``Q[i]``), a task row that is not finite (naming the configuration), an
            empty stack.
    """
    try:
        raw = np.asarray(Q)
        Qa = None if np.iscomplexobj(raw) else np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError):  # ragged or not numbers
        Qa = None
    if Qa is None or Qa.ndim != 2 or Qa.shape[1] != robot.nq or Qa.shape[0] == 0:
        got = "entries that are not real numbers" if Qa is None else f"shape {Qa.shape}"
        raise TaskprioError(
            f"Q must be a real array of shape (B, nq) = (B, {robot.nq}) with B >= 1, got {got}"
        )
    B = Qa.shape[0]
    q0, v0 = robot.q.copy(), robot.v.copy()
    kept = [(t, t.active) for t in stack.tasks if t.set_based]  # type: ignore[attr-defined]
    start = time.perf_counter()
    groups: dict[tuple[int, ...], list[tuple[int, Problem]]] = {}
    try:
        for i in range(B):
            robot.update(robot.check_configuration(Qa[i], f"Q[{i}]"))
            p = stack.build(robot)
            groups.setdefault(p.sizes, []).append((i, p))
    finally:
        robot.update(q0, v0 if v0.any() else None)
        for t, active in kept:
            t.set_active(active)  # type: ignore[attr-defined]
    batches = []
    for sizes, members in groups.items():
        J = np.stack([p.J for _, p in members])
        b = np.stack([p.b for _, p in members])
        modes = None
        if any(p.modes is not None for _, p in members):
            modes = np.zeros(b.shape, dtype=np.int8)
            for row, (_, p) in enumerate(members):
                if p.modes is not None:
                    modes[row] = p.modes
        idx = np.array([i for i, _ in members], dtype=np.int64)
        batches.append((idx, sizes, J, b, modes))
    filled = time.perf_counter()
    n = robot.nv
    L = len(stack)
    qdot = np.empty((B, n))
    sigma = np.empty((B, L))
    damping = np.empty((B, L))
    rank = np.empty((B, L), dtype=np.int64)
    handed = np.empty(B, dtype=bool)
    backend = "reference"
    policies = stack.policies()
    for idx, sizes, J, b, modes in batches:
        try:
            sol = solve_batch(
                J,
                b,
                sizes,
                policies,
                method=stack.method,
                projector=stack.projector,
                modes=modes,
                backend=stack.backend,
            )
        except BatchEntryError as e:
            p = groups[sizes][e.index][1]
            k = int(np.searchsorted(p.offsets, e.row, side="right") - 1)
            what = "Jacobian" if e.argument == "J" else "target"
            raise TaskprioError(
                f"Q[{int(idx[e.index])}]: level {p.names[k]}: row {e.row - int(p.offsets[k])} "
                f"of its {what} has NaN, infinite or overflowing entries"
            ) from e
        qdot[idx] = sol.x
        sigma[idx] = sol.sigma_min
        damping[idx] = sol.damping
        rank[idx] = sol.rank
        handed[idx] = sol.handed_over
        backend = sol.backend
    solved = time.perf_counter()
    return StackVelocityBatchResult(
        qdot,
        sigma,
        damping,
        rank,
        backend,
        handed,
        len(batches),
        filled - start,
        solved - filled,
    )
