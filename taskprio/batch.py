r"""A stack resolved for B configurations at once: the body of ``Stack.velocity_batch``.

:func:`stack_velocity_batch` writes the rows of a :class:`~taskprio.stack.Stack` for every
configuration of ``Q`` and resolves them in one call of
:func:`taskprio.hierarchy.batch.solve_batch` (the engine's recursion once per problem in a
numba ``prange`` loop). The result says how the time divides between the fill and the solve.

Two fills, the same rows:

* **Batched fill** (:class:`BatchFill`), for a stack of frame tasks in world axes
  (:class:`~taskprio.tasks.FrameTask`, :class:`~taskprio.tasks.PositionTask`,
  :class:`~taskprio.tasks.OrientationTask`, any mask), :class:`~taskprio.tasks.PostureTask`
  and :class:`~taskprio.tasks.JointTask` on a robot whose joints are 1-DoF revolute or
  prismatic joints (:data:`CONSTANT_SUBSPACE_JOINTS`), after a free-flyer base or not. Per
  configuration one Pinocchio call runs, :func:`pinocchio.forwardKinematics`, and the joint
  placements :math:`{}^0M_j = (R_j, p_j)` the tasks need are copied out of ``data.oMi`` into
  one (B, joints, 12) array. Everything else runs in numba over the whole batch, in parallel
  (``prange``), from those placements and constants read once from the model:

  - the frame placement :math:`{}^0M_f = {}^0M_j\,{}^jM_f`: :math:`R_f = R_j R_{jf}`,
    :math:`p_f = p_j + R_j p_{jf}` (what :func:`pinocchio.updateFramePlacements` computes);
  - the joint Jacobian column of joint j for its motion subspace column
    :math:`S = [S_v; S_\omega]` (constant in the joint's frame for these joints), the twist
    at the world origin :math:`{}^0X_j S`: :math:`\omega_c = R_j S_\omega`,
    :math:`v_c = R_j S_v + p_j \times \omega_c` (Pinocchio's ``data.J`` after
    :func:`pinocchio.computeJointJacobians`);
  - the world-aligned frame Jacobian, column c on the joints supporting the frame:
    :math:`[v_c + \omega_c \times p_f;\ \omega_c]`, zero elsewhere (what
    ``pinocchio.getFrameJacobian(..., LOCAL_WORLD_ALIGNED)`` returns);
  - the errors :math:`e = p_d - p_f`, :math:`\log_{SO(3)}(R_d R_f^T)`, :math:`q_d - q` (the
    joints after the base: :func:`pinocchio.difference` there is the subtraction), the
    weighted rows :math:`w J`, errors :math:`w e` and targets
    :math:`\dot x^* = w\,\dot x_d + K_p\, w\, e` with the task's weight w, gains and
    feed-forward (the same for every configuration), in the order of operations of
    :meth:`Task.fill <taskprio.tasks.Task.fill>`.

  The rotation vectors are Pinocchio's :func:`pinocchio.log3` of :math:`R_d R_f^T` (the
  map the tasks' own fill uses), one call per configuration and orientation target between
  the two compiled passes (the frame rotations, then the rows), the product formed by NumPy
  as the tasks form it. Every operation is the one of Pinocchio and the tasks, in their
  order, so the rows are those of ``Stack.build`` to the bit on the Panda (tested to 1e-14;
  near :math:`\pi` ``log3`` turns rounding differences of R into 1e-11 differences of e).
  The layout (rows per task and level) is the one :meth:`Stack.build
  <taskprio.stack.Stack.build>` gives at the first configuration.
* **Python fill**, for any other stack: one ``robot.update`` and one
  :meth:`~taskprio.stack.Stack.build` per configuration. Configurations whose stacks have the
  same rows per level (the same set-based rows inside their bands, for joint limits) form one
  batch; there are as many solves as such structures. Set-based rows are activated inside
  the engine's call, as in :meth:`Stack.velocity <taskprio.stack.Stack.velocity>`.
"""

from __future__ import annotations

import time
import types
import weakref
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from taskprio.compiled import frame_placements_view
from taskprio.errors import TaskprioError
from taskprio.hierarchy.batch import CHUNKS_PER_THREAD, BatchEntryError, solve_batch
from taskprio.hierarchy.problem import Problem
from taskprio.jit import CACHE, HAVE_NUMBA, numba
from taskprio.robot import QUATERNION_NORM_TOL, Robot
from taskprio.tasks.base import Task
from taskprio.tasks.frame import FrameTask, OrientationTask, PositionTask
from taskprio.tasks.joint import JointTask, PostureTask

if TYPE_CHECKING:  # taskprio.stack imports this module for Stack.velocity_batch
    from taskprio.stack import Stack

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: The joints of the batched fill after an optional free-flyer base (Pinocchio's short
#: names): one coordinate, one velocity, and a motion subspace constant in the joint frame.
CONSTANT_SUBSPACE_JOINTS = frozenset(
    {
        "JointModelRX",
        "JointModelRY",
        "JointModelRZ",
        "JointModelRevoluteUnaligned",
        "JointModelPX",
        "JointModelPY",
        "JointModelPZ",
        "JointModelPrismaticUnaligned",
    }
)

#: The frame tasks of the batched fill: the first row of their 6-D [position; orientation]
#: output and its size before their mask.
_FRAME_OUTPUT: dict[type[Task], tuple[int, int]] = {
    FrameTask: (0, 6),
    PositionTask: (0, 3),
    OrientationTask: (3, 3),
}
_BATCHED_KINDS = frozenset({*_FRAME_OUTPUT, PostureTask, JointTask})

# Task kinds of the kernels and the columns of their task table: kind, first stacked row,
# rows m, position of the task's indices in ``idx`` (frame: the selected rows of the 6-D
# output; joint rows: (q index, v index) pairs), first support column and count, the row of
# the frame's parent joint in the placements X, the orientation target's index (-1: none),
# then offsets in the parameters P of the weight w, the m gains K_p, the m feed-forward
# velocities, the target (a frame: its position (3); joint rows: one per row) and, for a
# frame, its placement in the parent joint (R column-major (9), p (3)).
_FRAME, _JOINTS = 0, 1
_KIND, _ROW0, _ROWS, _IDX, _SUP, _NSUP, _XROW, _ROT, _W, _KP, _FF, _TG, _PLACE = range(13)
_COLUMNS = 13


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


# --------------------------------------------------------------------------- kernels
def _frame_origin(Xi: Array, a: int, P: Array, o: int, out: Array) -> None:
    r"""Frame origin :math:`p_f = p_j + R_j p_{jf}` [m] into ``out`` (3,).

    ``Xi[a]`` is the parent joint's placement (R column-major, p), ``P[o : o + 12]`` the
    frame's placement in the joint (the same layout).
    """
    for r in range(3):
        out[r] = Xi[a, 9 + r] + (
            Xi[a, r] * P[o + 9] + Xi[a, 3 + r] * P[o + 10] + Xi[a, 6 + r] * P[o + 11]
        )


def _frame_rotations(X: Array, tab: IntArray, P: Array, out: Array) -> None:
    r""":math:`R_f^T` of the frame of every orientation target at every configuration.

    ``out`` (B, K, 3, 3); :math:`R_f = R_j R_{jf}` (module docstring), the product
    :func:`pinocchio.updateFramePlacements` forms (to the bit, tested).
    """
    for i in range(X.shape[0]):
        Xi = X[i]
        for t in range(tab.shape[0]):
            k = tab[t, _ROT]
            if k < 0:
                continue
            a = tab[t, _XROW]
            o = tab[t, _PLACE]
            for r in range(3):
                for s in range(3):
                    out[i, k, s, r] = (
                        Xi[a, r] * P[o + 3 * s]
                        + Xi[a, 3 + r] * P[o + 3 * s + 1]
                        + Xi[a, 6 + r] * P[o + 3 * s + 2]
                    )


def _rows(
    X: Array,
    Q: Array,
    logs: Array,
    tab: IntArray,
    idx: IntArray,
    cols: IntArray,
    S: Array,
    P: Array,
    J: Array,
    b: Array,
    chunks: int,
) -> None:
    r"""Every task's weighted rows ``J`` (B, M, nv) and targets ``b`` (B, M), in parallel.

    Per configuration i: X[i] the joint placements, Q[i] the configuration, logs[i] (K, 3)
    the rotation vectors of the orientation targets; the task table, indices and parameters
    P as laid out at the table's columns. A support column s of a frame task is Jacobian
    column ``cols[s, 0]`` of the joint whose placement is X row ``cols[s, 1]``, with motion
    subspace column S[s] = [S_v; S_w] (module docstring for the formulas). The batch is cut
    into ``chunks`` runs of configurations, in parallel.
    """
    B, M, n = J.shape
    step = (B + chunks - 1) // chunks
    for c in numba.prange(chunks):
        pf = np.empty(3)
        v6 = np.empty(6)
        for i in range(c * step, min(B, (c + 1) * step)):
            Xi = X[i]
            Ji = J[i]
            bi = b[i]
            for r in range(M):
                for j in range(n):
                    Ji[r, j] = 0.0
            for t in range(tab.shape[0]):
                row0, m, s0 = tab[t, _ROW0], tab[t, _ROWS], tab[t, _IDX]
                w, kp, ff, tg = P[tab[t, _W]], tab[t, _KP], tab[t, _FF], tab[t, _TG]
                if tab[t, _KIND] == _FRAME:
                    a = tab[t, _XROW]
                    k = tab[t, _ROT]
                    _frame_origin(Xi, a, P, tab[t, _PLACE], pf)
                    for r in range(m):
                        ax = idx[s0 + r]
                        e = P[tg + ax] - pf[ax] if ax < 3 else logs[i, k, ax - 3]
                        bi[row0 + r] = w * P[ff + r] + P[kp + r] * (w * e)
                    for s in range(tab[t, _SUP], tab[t, _SUP] + tab[t, _NSUP]):
                        x = cols[s, 1]
                        # omega_c = R_j S_w, v_c = R_j S_v + p_j x omega_c (R column-major).
                        for r in range(3):
                            v6[3 + r] = (
                                Xi[x, r] * S[s, 3]
                                + Xi[x, 3 + r] * S[s, 4]
                                + (Xi[x, 6 + r] * S[s, 5])
                            )
                        ox, oy, oz = v6[3], v6[4], v6[5]
                        px, py, pz = Xi[x, 9], Xi[x, 10], Xi[x, 11]
                        for r in range(3):
                            v6[r] = (
                                Xi[x, r] * S[s, 0]
                                + Xi[x, 3 + r] * S[s, 1]
                                + (Xi[x, 6 + r] * S[s, 2])
                            )
                        v6[0] += py * oz - pz * oy
                        v6[1] += pz * ox - px * oz
                        v6[2] += px * oy - py * ox
                        # The frame origin's velocity: v_c + omega_c x p_f.
                        v6[0] += oy * pf[2] - oz * pf[1]
                        v6[1] += oz * pf[0] - ox * pf[2]
                        v6[2] += ox * pf[1] - oy * pf[0]
                        col = cols[s, 0]
                        for r in range(m):
                            Ji[row0 + r, col] = w * v6[idx[s0 + r]]
                else:
                    for r in range(m):
                        e = P[tg + r] - Q[i, idx[s0 + 2 * r]]
                        bi[row0 + r] = w * P[ff + r] + P[kp + r] * (w * e)
                        Ji[row0 + r, idx[s0 + 2 * r + 1]] = w


_kernels: Any = None
if HAVE_NUMBA:
    # numba keys the cache of these kernels on this file; they call no kernel of another.
    _frame_origin = numba.jit(nopython=True, nogil=True, cache=CACHE)(_frame_origin)
    _kernels = (
        # A few products per configuration: in parallel, the threads' start costs more.
        numba.jit(nopython=True, nogil=True, cache=CACHE)(_frame_rotations),
        numba.jit(nopython=True, nogil=True, parallel=True, cache=CACHE)(_rows),
    )


def _joint_placements_view(data: pin.Data) -> Array | None:
    """A live (njoints, 12) view of ``data.oMi`` (row j: R_j column-major, p_j), or None.

    :func:`taskprio.compiled.frame_placements_view` reads and verifies the layout of the
    placements named ``oMf`` of the object it is given; here they are the joints'.
    """
    return frame_placements_view(types.SimpleNamespace(oMf=data.oMi))


def _batched_robot(robot: Robot) -> bool:
    """Whether every joint after an optional free-flyer base is in CONSTANT_SUBSPACE_JOINTS."""
    model = robot.model
    first = 2 if robot.floating_base else 1
    return all(
        model.joints[j].shortname() in CONSTANT_SUBSPACE_JOINTS for j in range(first, model.njoints)
    )


@dataclass(frozen=True)
class _Frame:
    """A frame's constants in the batched fill, read from the model once per robot."""

    parent: int  # the parent joint's id
    columns: tuple[tuple[int, int], ...]  # (Jacobian column, joint id) of the supporting joints
    subspaces: Array  # per column, its joint's motion subspace column [S_v; S_w] (., 6)
    placement: Array  # the frame in its parent joint: R column-major (9), p (3)


@dataclass
class _RobotParts:
    """What the batched fill reads from a robot's model and data, once per robot."""

    data: pin.Data
    placements: Array | None  # the view of data.oMi; None: not a robot of the batched fill
    frames: dict[int, _Frame] = field(default_factory=dict)

    def frame(self, robot: Robot, fid: int) -> _Frame:
        """The constants of frame ``fid`` (computed on first use)."""
        known = self.frames.get(fid)
        if known is not None:
            return known
        model = robot.model
        parent = int(model.frames[fid].parentJoint)
        columns: list[tuple[int, int]] = []
        subspaces: list[Array] = []
        for j in model.supports[parent]:
            if j == 0:
                continue
            S = np.asarray(self.data.joints[j].S, dtype=np.float64).reshape(6, -1)
            for k in range(model.joints[j].nv):
                columns.append((int(model.joints[j].idx_v) + k, int(j)))
                subspaces.append(S[:, k])
        M = model.frames[fid].placement
        made = _Frame(
            parent,
            tuple(columns),
            np.array(subspaces, dtype=np.float64).reshape(-1, 6),
            np.concatenate([M.rotation.ravel(order="F"), M.translation]),
        )
        self.frames[fid] = made
        return made


#: Per robot (weakly held), its parts: a stack's plan reads the model once, not per call.
_PARTS: weakref.WeakKeyDictionary[Robot, _RobotParts] = weakref.WeakKeyDictionary()


def _robot_parts(robot: Robot) -> _RobotParts:
    """The robot's parts, read again when its data object was replaced."""
    parts = _PARTS.get(robot)
    if parts is None or parts.data is not robot.data:
        view = _joint_placements_view(robot.data) if _batched_robot(robot) else None
        parts = _RobotParts(robot.data, view)
        _PARTS[robot] = parts
    return parts


@dataclass(frozen=True)
class BatchFill:
    """The rows of a stack of frame, posture and joint tasks at B configurations.

    Build it with :meth:`plan` (None when the stack or robot is outside the supported kinds
    of the module docstring); :meth:`fill` then writes J (B, M, nv) and b (B, M): one
    Pinocchio call and one copy per configuration, the rows by the compiled kernels.

    Attributes:
        robot: the robot whose model and data fill the rows.
        first: the stack's problem at the robot's state when planned (its layout is used).
        rotations: the orientation targets R_d (K, 3, 3), in the order of the task table.
        joints: the joints whose placements are copied per configuration:
            ``data.oMi[joints.start : joints.stop]``.
        placements: a live, read-only view of those placements in ``robot.data`` (one row
            per joint: R column-major, p), contiguous.
        table: the task table (T, 13), int64 (columns in this module's source).
        indices: the tasks' selected output rows and (q, v) index pairs, int64.
        supports: per support column of a frame task, (Jacobian column, row of its joint in
            the copied placements) (S, 2), int64.
        subspaces: per support column, its joint's motion subspace column [S_v; S_w] (S, 6).
        parameters: the tasks' weights, gains, feed-forward velocities, targets and frame
            placements in their parent joints, float64.
    """

    robot: Robot
    first: Problem
    rotations: Array
    joints: slice
    placements: Array
    table: IntArray
    indices: IntArray
    supports: IntArray
    subspaces: Array
    parameters: Array

    @classmethod
    def plan(cls, stack: Stack, robot: Robot) -> BatchFill | None:
        """The batched fill of ``stack`` on ``robot`` at its current state, or None.

        The layout is that of ``stack.build(robot)``; the task targets, gains, weights and
        feed-forward velocities are read now and apply to every configuration.
        """
        tasks = stack.tasks
        if (
            _kernels is None
            or not tasks
            or any(type(t) not in _BATCHED_KINDS for t in tasks)
            or any(getattr(t, "axes", "world") != "world" for t in tasks)
        ):
            return None
        parts = _robot_parts(robot)
        view = parts.placements
        if view is None:
            return None
        first = stack.build(robot)
        if first.modes is not None:
            return None
        tab = np.zeros((len(tasks), _COLUMNS), dtype=np.int64)
        idx: list[int] = []
        sup: list[tuple[int, int]] = []  # (Jacobian column, joint id) until the slab is known
        subspaces: list[Array] = [np.zeros((0, 6))]
        pars: list[Array] = []
        rotations: list[Array] = []
        parents: list[int] = []
        par = 0
        for i, t in enumerate(tasks):
            rows = first.rows[t.name]
            m = rows.stop - rows.start
            tab[i, _ROW0], tab[i, _ROWS], tab[i, _IDX] = rows.start, m, len(idx)
            tab[i, _ROT] = -1
            ffv = t.velocity_feedforward
            ff = np.zeros(m) if ffv is None else np.asarray(t.feedforward_rows(ffv, m))
            head = [np.array([float(t.weight)]), np.broadcast_to(t.row_gain(t.kp, m), (m,)), ff]
            if type(t) in _FRAME_OUTPUT:
                lo, size = _FRAME_OUTPUT[type(t)]
                sel = np.asarray(t.selected_rows, dtype=np.int64) + lo  # type: ignore[attr-defined]
                if sel.shape[0] != m or (sel >= lo + size).any():
                    return None
                idx.extend(int(r) for r in sel)
                frame = parts.frame(robot, robot.frame_id(t.frame))  # type: ignore[attr-defined]
                parents.append(frame.parent)
                tab[i, _KIND], tab[i, _XROW] = _FRAME, frame.parent
                tab[i, _SUP], tab[i, _NSUP] = len(sup), len(frame.columns)
                sup.extend(frame.columns)
                subspaces.append(frame.subspaces)
                target = np.zeros(3)
                if type(t) is FrameTask:
                    target = np.asarray(t.target_position, dtype=np.float64)
                elif type(t) is PositionTask:
                    target = np.asarray(t.target, dtype=np.float64)
                if (sel >= 3).any():
                    tab[i, _ROT] = len(rotations)
                    R = t.target if type(t) is OrientationTask else t.target_rotation  # type: ignore[attr-defined]
                    rotations.append(np.array(R, dtype=np.float64))
                block = [*head, target, frame.placement]
            else:
                if type(t) is JointTask:
                    iq = [robot.joint_q_index(t.joint)]
                    iv = [robot.joint_v_index(t.joint)]
                    target = np.asarray(t.target, dtype=np.float64)
                else:  # a posture: the joints after the base (Stack.build checked its size)
                    iq0, iv0 = (7, 6) if robot.floating_base else (0, 0)
                    iq, iv = list(range(iq0, iq0 + m)), list(range(iv0, iv0 + m))
                    target = np.asarray(t.target, dtype=np.float64)[-m:]  # type: ignore[attr-defined]
                if len(iq) != m or target.shape != (m,):
                    return None
                tab[i, _KIND] = _JOINTS
                idx.extend(k for pair in zip(iq, iv) for k in pair)
                block = [*head, target]
            starts = par + np.cumsum([0] + [p.shape[0] for p in block[:-1]])
            tab[i, _W : _W + len(block)] = starts
            pars.append(np.concatenate(block))
            par += pars[-1].shape[0]
        used = parents + [j for _, j in sup]
        joints = slice(min(used), max(used) + 1) if used else slice(0, 1)
        if not view[joints].flags.c_contiguous:
            return None  # the copy per configuration is one block of memory
        tab[:, _XROW] -= joints.start
        supports = np.array([(c, j - joints.start) for c, j in sup], dtype=np.int64).reshape(-1, 2)
        return cls(
            robot,
            first,
            np.array(rotations, dtype=np.float64).reshape(-1, 3, 3),
            joints,
            view[joints],
            tab,
            np.array(idx, dtype=np.int64),
            supports,
            np.concatenate(subspaces),
            np.concatenate(pars) if pars else np.zeros(0),
        )

    def fill(self, Q: Array) -> tuple[Array, Array]:
        """The stacked rows J (B, M, nv) and velocity targets b (B, M) at configurations Q.

        Q (B, nq) holds valid configurations (``stack_velocity_batch`` checks them). Leaves
        ``robot.data`` at the last one's joint placements (the caller restores the robot).
        """
        Q = np.ascontiguousarray(Q, dtype=np.float64)
        model, data = self.robot.model, self.robot.data
        src = self.placements
        B = Q.shape[0]
        X = np.empty((B, src.shape[0], 12))
        # One forwardKinematics and one copy of the joint placements per configuration: the
        # copy as a memoryview slice, the cheapest call from Python (a quarter of the loop
        # less than a NumPy assignment, measured).
        dst = X.data.cast("B")
        block = src.data.cast("B")
        size = src.nbytes
        kinematics = pin.forwardKinematics
        for i, q in enumerate(Q):
            kinematics(model, data, q)
            dst[i * size : (i + 1) * size] = block
        frame_rotations, rows = _kernels
        chunks = max(1, min(B, CHUNKS_PER_THREAD * numba.get_num_threads()))
        K = self.rotations.shape[0]
        logs = np.empty((B, K, 3))
        if K:
            Rt = np.empty((B, K, 3, 3))
            frame_rotations(X, self.table, self.parameters, Rt)
            log3 = pin.log3
            for k in range(K):
                # R_d R_f^T as the tasks form it (a NumPy product: the same bits).
                logs[:, k] = [log3(R) for R in np.matmul(self.rotations[k], Rt[:, k])]
        M, n = self.first.J.shape
        J = np.empty((B, M, n))
        b = np.empty((B, M))
        rows(
            X,
            Q,
            logs,
            self.table,
            self.indices,
            self.supports,
            self.subspaces,
            self.parameters,
            J,
            b,
            chunks,
        )
        return J, b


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
    if robot.nq - robot.nv == int(robot.floating_base):
        # Every unit-norm block adds a coordinate (nq = nv + 1 for each): here the only one is
        # a free-flyer base's quaternion q[3:7]. A row is valid when it is finite and that
        # quaternion has unit norm; the rows that fail (or come within 1e-9 of the tolerance,
        # where the rounding of the norm could decide) get the robot's own check and message.
        bad = ~np.isfinite(Qa).all(axis=1)
        if robot.floating_base:
            quat = Qa[:, 3:7]
            norm = np.sqrt(np.einsum("ij,ij->i", quat, quat))
            bad |= ~(np.abs(norm - 1.0) <= QUATERNION_NORM_TOL * (1.0 - 1e-9))
        for k in np.flatnonzero(bad):
            robot.check_configuration(Qa[k], f"Q[{k}]")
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
