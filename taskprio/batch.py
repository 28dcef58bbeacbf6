r"""A stack resolved for B configurations at once: the body of ``Stack.velocity_batch``.

:func:`stack_velocity_batch` writes the rows of a :class:`~taskprio.stack.Stack` for every
configuration of ``Q`` and resolves them in one call of
:func:`taskprio.hierarchy.batch.solve_batch` (the engine's recursion once per problem in a
numba ``prange`` loop). The result says how the time divides between the fill and the solve.

Two fills, the same rows:

* **Batched fill** (:class:`BatchFill`), for a stack of frame tasks in world axes
  (:class:`~taskprio.tasks.FrameTask`, :class:`~taskprio.tasks.PositionTask`,
  :class:`~taskprio.tasks.OrientationTask`, any mask), :class:`~taskprio.tasks.PostureTask`
  and :class:`~taskprio.tasks.JointTask` on a robot whose joints are all vector-space joints
  (nq = nv, no floating base). Per configuration only Pinocchio runs, in three calls:
  :func:`pinocchio.computeJointJacobians` and :func:`pinocchio.updateFramePlacements`, whose
  joint Jacobians ``data.J`` (6, nv) and frame placements ``data.oMf`` are copied into batch
  arrays, and :func:`pinocchio.log3` of each orientation error. Everything else is NumPy
  over the whole batch: the world-aligned frame Jacobian of frame f with origin p,

  .. math:: J_f = \begin{bmatrix} J_v + [\omega]_\times^T p \\ J_\omega \end{bmatrix}
            \quad\text{i.e. column } c:\ [v_c + \omega_c \times p;\ \omega_c]

  over the joints supporting f (what ``pinocchio.getFrameJacobian(...,
  LOCAL_WORLD_ALIGNED)`` returns), the errors :math:`e = p_d - p`,
  :math:`\log_{SO(3)}(R_d R^T)`, :math:`q_d - q`, and the targets
  :math:`\dot x^* = w\,\dot x_d + K_p\, w\, e` with the task's weight w, gains and
  feed-forward (the same for every configuration), as :meth:`Task.fill
  <taskprio.tasks.Task.fill>` writes them. The layout (rows per task and level) is the one
  :meth:`Stack.build <taskprio.stack.Stack.build>` gives at the first configuration.
* **Python fill**, for any other stack: one ``robot.update`` and one
  :meth:`~taskprio.stack.Stack.build` per configuration. Configurations whose stacks have the
  same rows per level (the same set-based rows inside their bands, for joint limits) form one
  batch; there are as many solves as such structures. Set-based rows are activated inside
  the engine's call, as in :meth:`Stack.velocity <taskprio.stack.Stack.velocity>`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from taskprio.compiled import frame_placements_view
from taskprio.errors import TaskprioError
from taskprio.hierarchy.batch import BatchEntryError, solve_batch
from taskprio.hierarchy.problem import Problem
from taskprio.robot import Robot
from taskprio.tasks.base import Task
from taskprio.tasks.frame import FrameTask, OrientationTask, PositionTask
from taskprio.tasks.joint import JointTask, PostureTask

if TYPE_CHECKING:  # taskprio.stack imports this module for Stack.velocity_batch
    from taskprio.stack import Stack

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: The frame tasks of the batched fill: the rows of their 6-D [position; orientation]
#: output that they have before their mask.
_FRAME_OUTPUT: dict[type[Task], tuple[int, int]] = {
    FrameTask: (0, 6),
    PositionTask: (0, 3),
    OrientationTask: (3, 6),
}
_BATCHED_KINDS = frozenset({*_FRAME_OUTPUT, PostureTask, JointTask})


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
        fill: ``"batched"`` (:class:`BatchFill`) or ``"python"`` (``Stack.build`` per
            configuration).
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
    fill: str = "python"


@dataclass(frozen=True)
class _FrameRows:
    """A frame task's part of the batched fill (see :class:`BatchFill`)."""

    task: Task
    row0: int
    frame: int  # the frame id
    rows: IntArray  # selected rows of the 6-D [position; orientation] output
    support: Array  # (nv,) 1.0 on the joints between the root and the frame, else 0.0
    orientation: int  # index in the fill's orientation targets, or -1


@dataclass(frozen=True)
class _JointRows:
    """A posture or joint task's part of the batched fill: rows e_j^T on the joints ``iv``."""

    row0: int
    iv: IntArray  # the v (and q: vector-space joints) index of each row
    target: Array  # the target configuration (posture) or joint position [rad, m]


@dataclass(frozen=True)
class _Targets:
    """The constants of a task's velocity targets w xdot_d + K_p w e (module docstring)."""

    rows: slice
    weight: float
    kp: Array | float  # one gain per row, or one for all
    feedforward: Array  # w-less feed-forward velocity per row


def _frame_rows(robot: Robot, task: Task, rows: slice, orientation: int) -> _FrameRows | None:
    """The batched fill of a frame task in world axes, or None if its rows do not match."""
    lo, hi = _FRAME_OUTPUT[type(task)]
    sel = np.asarray(task.selected_rows, dtype=np.int64) + lo  # type: ignore[attr-defined]
    if sel.shape[0] != rows.stop - rows.start or (sel >= hi).any():
        return None
    model = robot.model
    fid = robot.frame_id(task.frame)  # type: ignore[attr-defined]
    support = np.zeros(robot.nv)
    for j in model.supports[model.frames[fid].parentJoint]:
        if j > 0:
            iv = int(model.joints[j].idx_v)
            support[iv : iv + model.joints[j].nv] = 1.0
    return _FrameRows(task, rows.start, fid, sel, support, orientation if hi == 6 else -1)


def _joint_rows(robot: Robot, task: Task, rows: slice) -> _JointRows | None:
    """The batched fill of a posture or joint task, or None if its rows do not match."""
    target = np.array(task.target, dtype=np.float64)  # type: ignore[attr-defined]
    if type(task) is JointTask:
        iv = np.array([robot.joint_v_index(task.joint)], dtype=np.int64)
        target = np.full(robot.nq, float(target[0]))
    else:
        iv = np.arange(robot.nv, dtype=np.int64)
    if target.shape != (robot.nq,) or iv.shape[0] != rows.stop - rows.start:
        return None
    return _JointRows(rows.start, iv, target)


@dataclass(frozen=True)
class BatchFill:
    """The rows of a stack of frame, posture and joint tasks at B configurations.

    Build it with :meth:`plan` (None when the stack or robot is outside the supported kinds
    of the module docstring); :meth:`fill` then writes J (B, M, nv) and b (B, M) with
    Pinocchio per configuration and NumPy over the batch.

    Attributes:
        robot: the robot whose model and data fill the rows.
        first: the stack's problem at the robot's state when planned (its layout is used).
        frames: the frame tasks' parts.
        rotations: the orientation targets R_d, in the order of ``_FrameRows.orientation``.
        joints: the posture and joint tasks' parts.
        targets: per task, the constants of its velocity targets.
    """

    robot: Robot
    first: Problem
    frames: list[_FrameRows]
    rotations: list[Array]
    joints: list[_JointRows]
    targets: list[_Targets]

    @classmethod
    def plan(cls, stack: Stack, robot: Robot) -> BatchFill | None:
        """The batched fill of ``stack`` on ``robot`` at its current state, or None.

        The layout is that of ``stack.build(robot)``; the task targets, gains, weights and
        feed-forward velocities are read now and apply to every configuration.
        """
        tasks = stack.tasks
        if (
            not tasks
            or any(type(t) not in _BATCHED_KINDS for t in tasks)
            or any(getattr(t, "axes", "world") != "world" for t in tasks)
            or robot.floating_base
            or robot.nq != robot.nv
            or robot.data.J.ndim != 2
            or frame_placements_view(robot.data) is None
        ):
            return None
        first = stack.build(robot)
        if first.modes is not None:
            return None
        frames: list[_FrameRows] = []
        rotations: list[Array] = []
        joints: list[_JointRows] = []
        targets: list[_Targets] = []
        for t in tasks:
            rows = first.rows[t.name]
            m = rows.stop - rows.start
            if type(t) in _FRAME_OUTPUT:
                fr = _frame_rows(robot, t, rows, len(rotations))
                if fr is None:
                    return None
                if fr.orientation >= 0:
                    R = t.target if type(t) is OrientationTask else t.target_rotation  # type: ignore[attr-defined]
                    rotations.append(np.array(R, dtype=np.float64))
                frames.append(fr)
            else:
                jr = _joint_rows(robot, t, rows)
                if jr is None:
                    return None
                joints.append(jr)
            ffv = t.velocity_feedforward
            ff = np.zeros(m) if ffv is None else np.asarray(t.feedforward_rows(ffv, m))
            targets.append(_Targets(rows, float(t.weight), t.row_gain(t.kp, m), ff))
        return cls(robot, first, frames, rotations, joints, targets)

    def fill(self, Q: Array) -> tuple[Array, Array]:
        """The stacked rows J (B, M, nv) and velocity targets b (B, M) at configurations Q.

        Q (B, nq) holds valid configurations. Leaves ``robot.data`` at the last one (the
        caller restores the robot).
        """
        robot = self.robot
        model, data = robot.model, robot.data
        B = Q.shape[0]
        nv = robot.nv
        M = self.first.J.shape[0]
        Jd = data.J
        view = frame_placements_view(data)
        if view is None:  # pragma: no cover - checked by plan on the same data
            raise TaskprioError("Pinocchio's frame placements are not laid out as planned")
        Jw = np.empty((B, 6, nv))
        F = np.empty((B, view.shape[0], 12))
        jacobians = pin.computeJointJacobians
        placements = pin.updateFramePlacements
        for i in range(B):
            jacobians(model, data, Q[i])
            placements(model, data)
            Jw[i] = Jd
            F[i] = view
        # The rows are assembled batch-last, (M, nv, B): every NumPy operation then runs over
        # contiguous runs of B entries instead of rows of nv.
        JT = np.zeros((M, nv, B))
        ET = np.empty((M, B))
        Jt = np.ascontiguousarray(Jw.transpose(1, 2, 0))  # (6, nv, B)
        v, w = Jt[:3], Jt[3:]
        logs = self._orientation_errors(F)
        six = np.empty((6, nv, B))
        err = np.empty((6, B))
        for fr in self.frames:
            p = np.ascontiguousarray(F[:, fr.frame, 9:].T)  # (3, B) frame origin, world [m]
            # Column c: [v_c + omega_c x p; omega_c], zero off the frame's supporting joints.
            six[0] = v[0] + w[1] * p[2] - w[2] * p[1]
            six[1] = v[1] + w[2] * p[0] - w[0] * p[2]
            six[2] = v[2] + w[0] * p[1] - w[1] * p[0]
            six[3:] = w
            six *= fr.support[:, None]
            if fr.rows[0] < 3:
                err[:3] = self._target_position(fr.task)[:, None] - p
            if fr.orientation >= 0:
                err[3:] = logs[fr.orientation]
            m = fr.rows.shape[0]
            JT[fr.row0 : fr.row0 + m] = six[fr.rows]
            ET[fr.row0 : fr.row0 + m] = err[fr.rows]
        for jr in self.joints:
            m = jr.iv.shape[0]
            ET[jr.row0 : jr.row0 + m] = jr.target[jr.iv, None] - Q[:, jr.iv].T
            JT[np.arange(jr.row0, jr.row0 + m), jr.iv] = 1.0
        bT = np.empty((M, B))
        for tg in self.targets:
            rows, wt = tg.rows, tg.weight
            if wt != 1.0:
                JT[rows] *= wt
                ET[rows] *= wt
            gain = tg.kp[:, None] if isinstance(tg.kp, np.ndarray) else tg.kp
            bT[rows] = wt * tg.feedforward[:, None] + gain * ET[rows]
        return np.ascontiguousarray(JT.transpose(2, 0, 1)), np.ascontiguousarray(bT.T)

    def _orientation_errors(self, F: Array) -> Array:
        r""":math:`\log_{SO(3)}(R_d R^T)` per orientation target and configuration (k, 3, B)."""
        B = F.shape[0]
        out = np.empty((len(self.rotations), B, 3))
        log3 = pin.log3
        for k, Rd in enumerate(self.rotations):
            fr = next(f for f in self.frames if f.orientation == k)
            # F stores R column-major: R[r, c] = F[3 c + r], so F[:9] reshaped is R^T.
            Rt = F[:, fr.frame, :9].reshape(B, 3, 3)
            Rerr = np.ascontiguousarray(Rd @ Rt)
            for i in range(B):
                out[k, i] = log3(Rerr[i])
        return out.transpose(0, 2, 1)

    @staticmethod
    def _target_position(task: Task) -> Array:
        """The position target of a frame task [m]."""
        if type(task) is FrameTask:
            return np.asarray(task.target_position)
        return np.asarray(task.target)  # type: ignore[attr-defined]


def _configurations(robot: Robot, Q: ArrayLike) -> Array:
    """Q as a float64 array (B, nq), B >= 1, every row a valid configuration of the robot."""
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
    Qa = np.ascontiguousarray(Qa)
    if robot.nq == robot.nv and not robot.floating_base:
        # Vector-space joints: a configuration is valid when it is finite; the first bad row
        # gets the robot's own message.
        bad = np.flatnonzero(~np.isfinite(Qa).all(axis=1))
        if bad.size:
            robot.check_configuration(Qa[int(bad[0])], f"Q[{int(bad[0])}]")
    else:
        for i in range(Qa.shape[0]):
            robot.check_configuration(Qa[i], f"Q[{i}]")
    return Qa


def stack_velocity_batch(stack: Stack, robot: Robot, Q: ArrayLike) -> StackVelocityBatchResult:
    r"""Joint velocities of ``stack`` at B configurations, resolved in batched calls.

    Configuration i gets what ``robot.update(Q[i]); stack.velocity(robot)`` returns (velocity
    targets :math:`\dot x_d + K_p e` at zero joint velocity, the stack's method, projector,
    inverses and backend). The robot and the set-based tasks' active rows are left as they
    were before the call. The rows come from the batched fill where the stack allows it
    (module docstring), else from ``Stack.build`` per configuration.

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
    Qa = _configurations(robot, Q)
    B = Qa.shape[0]
    q0, v0 = robot.q.copy(), robot.v.copy()
    kept = [(t, t.active) for t in stack.tasks if t.set_based]  # type: ignore[attr-defined]
    start = time.perf_counter()
    groups: dict[tuple[int, ...], list[tuple[int, Problem]]] = {}
    batches: list[tuple[IntArray, tuple[int, ...], Array, Array, NDArray[np.int8] | None]] = []
    how = "python"
    try:
        robot.update(Qa[0])
        plan = BatchFill.plan(stack, robot)
        if plan is not None:
            how = "batched"
            J, b = plan.fill(Qa)
            first = plan.first
            groups[first.sizes] = [(0, first)]
            batches.append((np.arange(B, dtype=np.int64), first.sizes, J, b, None))
        else:
            for i in range(B):
                robot.update(Qa[i])
                p = stack.build(robot)
                groups.setdefault(p.sizes, []).append((i, p))
    finally:
        robot.update(q0, v0 if v0.any() else None)
        for t, active in kept:
            t.set_active(active)  # type: ignore[attr-defined]
    for sizes, members in groups.items() if how == "python" else ():
        J = np.stack([p.J for _, p in members])
        b = np.stack([p.b for _, p in members])
        modes: NDArray[np.int8] | None = None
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
            members = groups[sizes]
            p = members[e.index if how == "python" else 0][1]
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
        how,
    )
