r"""Compiled velocity and torque ticks of a :class:`~taskprio.stack.Stack` of built-in tasks.

For a stack whose tasks are all of the kinds below, :meth:`Stack.velocity` runs one numba
function per tick that writes every task's Jacobian rows, errors and velocity targets
:math:`\dot x^* = w\,\dot x_d + K_p\, w\, e` and resolves the hierarchy with the recursion of
:mod:`taskprio.hierarchy.engine`, instead of one Python fill per task and a separate solve.
It computes what the tasks' own ``fill`` methods and the engine compute, in the same
order of operations; ``tests/test_compiled.py`` checks it against them (the Python fills
with the reference recursion, the backend asserted): the rows to 1e-14, the solution to 1e-12
relative on well-conditioned stacks.

Kinds: :class:`~taskprio.tasks.FrameTask`, :class:`~taskprio.tasks.PositionTask`,
:class:`~taskprio.tasks.OrientationTask` (any ``axes``, any mask),
:class:`~taskprio.tasks.ComTask` (any mask), :class:`~taskprio.tasks.PostureTask` (robots
whose joints after the base are 1-DoF vector-space joints), :class:`~taskprio.tasks.JointTask`
and the set-based :class:`~taskprio.tasks.JointLimitTask` (every guarded joint is a row;
the kernel marks the ones inside their band as candidates and the engine activates them in
the same call). A stack holding anything else (user tasks, a weighted solve, a user inverse
policy) is filled in Python and solved by the engine, as :meth:`Stack.build` does.

Inputs are read where Pinocchio keeps them, without copies:

* ``data.J`` (6, nv), the joint Jacobians of :func:`pinocchio.computeJointJacobians` as
  spatial twists at the world origin :math:`[v_O; \omega]`. The frame's world-aligned
  Jacobian has, in the columns of the joints between the root and the frame's parent joint,
  :math:`[v_O + \omega \times p;\ \omega]` (the velocity of the frame origin p of a rigid
  body moving with twist :math:`(v_O, \omega)`), and zeros elsewhere; this is what
  ``pinocchio.getFrameJacobian(..., LOCAL_WORLD_ALIGNED)`` returns.
* ``data.oMf``: Pinocchio stores the frame placements contiguously (rotation column-major,
  then translation); one strided view reads them all. The layout is verified against
  ``data.oMf[i]`` when a program is built, else the stack takes the Python path.
* ``data.com[0]`` and ``data.Jcom`` after ``pinocchio.jacobianCenterOfMass(model, data,
  False)`` (the call :attr:`taskprio.Robot.com_jacobian` makes), for a stack with a CoM task.

The same kernel is the torque tick of :meth:`Stack.torque <taskprio.stack.Stack.torque>`
for frame, position, orientation, posture and joint tasks (:meth:`Program.build` with
``acceleration``): the rows are the acceleration rows of
:meth:`taskprio.tasks.Task.acceleration_target`, the drift :math:`\dot J v` of each frame
is Pinocchio's classical acceleration at :math:`\ddot q = 0` (read per tick by
:meth:`taskprio.Robot.frame_drift_by_id`), the levels are solved on :math:`J L^{-T}` with
the Cholesky factor of M (:attr:`taskprio.Robot.mass_cholesky`) by the engine's triangular
solves, and :math:`\tau = L L^T \ddot q + h` is written after the other outputs, as
:func:`taskprio.hierarchy.resolve` and :func:`taskprio.hierarchy.torque.torque_result` do;
``tests/test_compiled_torque.py`` checks it against ``backend="reference"`` and Pinocchio's
RNEA. CoM tasks and set-based limits at torque level take the Python path.

The kernel is compiled on first use and cached by numba (:func:`warm_up` compiles ahead of
the first tick). Orientation errors are :math:`\log_{SO(3)}(R_d R^T)` by :func:`_log3`, the
map of ``pinocchio.log3`` (equal to 1e-15 up to 2.8 rad; nearer :math:`\pi` the axis comes
from the symmetric part of R, and the two differ by up to 4e-11: there ``_log3`` re-exponentiates
to R within 1e-15, ``pinocchio.log3`` within 4e-11, so the tests compare rows to 1e-14 below
2.9 rad). The task targets, gains, weights and feed-forward velocities are copied into the
program's parameter buffer at every tick, so in-place edits of a task's arrays take effect as
on the Python path.
"""

from __future__ import annotations

import ctypes
import math
import operator
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from taskprio.hierarchy.engine.kernel import solve_ws, workspace_size
from taskprio.hierarchy.engine.triangular import rows_times_inverse_transpose, solve_transpose
from taskprio.hierarchy.solve import plan
from taskprio.inverses import InversePolicy
from taskprio.jit import HAVE_NUMBA, njit
from taskprio.robot import QUATERNION_NORM_TOL, Robot
from taskprio.tasks.base import Task
from taskprio.tasks.frame import FrameTask, OrientationTask, PositionTask
from taskprio.tasks.joint import ComTask, JointLimitTask, JointTask, PostureTask

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

# Task kinds of the kernel.
_POSE, _POSITION, _ORIENTATION, _COM, _POSTURE, _JOINT, _LIMIT = range(7)
#: Row mode of a guarded joint outside its bands: not a candidate (never active).
_EXCLUDED = 2
# Columns of the task table: kind, frame id, axes (-2 world, -1 the frame's own, else a frame
# id), first row in the stacked buffers, rows, position of the selected rows in ``code``,
# offset of the parameters in P, position and count of the support columns in ``code``
# (posture: the offset of the joints in its target; limits: the v indices), q index, v index,
# row of the frame's drift in ``D`` and offset of the derivative gains in P (acceleration rows).
_KIND, _FRAME, _AXES, _ROW0, _ROWS, _SEL, _PAR, _SUP, _NSUP, _IQ, _IV, _DRIFT, _KD = range(13)
_COLUMNS = 13
_WORLD, _LOCAL = -2, -1
#: Status of a posture target whose base quaternion is not unit (the Python path raises).
_BAD_TARGET = 3

#: Size of an SE3 in ``data.oMf`` as this module reads it: 9 rotation + 3 translation doubles.
_SE3_DOUBLES = 12
#: Below this angle [rad] log3 uses the series of theta / sin(theta).
_SMALL_ANGLE = 1e-4
#: Below this cosine of the angle (theta above ~2.82 rad) log3 takes the axis from the
#: symmetric part of R, where the antisymmetric part has lost its precision.
_NEAR_PI_COS = -0.95


# --------------------------------------------------------------------------- kernels
def _log3(R: Array, out: Array) -> None:
    r"""Rotation vector :math:`\theta a` of a rotation matrix R, written into ``out`` (3,).

    :math:`R = \exp([\theta a]_\times)`, :math:`0 \le \theta \le \pi`.
    """
    sx = 0.5 * (R[2, 1] - R[1, 2])
    sy = 0.5 * (R[0, 2] - R[2, 0])
    sz = 0.5 * (R[1, 0] - R[0, 1])
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    c = min(1.0, max(-1.0, c))
    sn = math.sqrt(sx * sx + sy * sy + sz * sz)
    theta = math.atan2(sn, c)
    if c > _NEAR_PI_COS:
        if theta < _SMALL_ANGLE:
            t2 = theta * theta
            k = 1.0 + t2 / 6.0 + 7.0 * t2 * t2 / 360.0
        else:
            k = theta / sn
        out[0] = k * sx
        out[1] = k * sy
        out[2] = k * sz
        return
    # Near pi: (R + R^T)/2 - c I = (1 - c) a a^T; take the column of the largest diagonal.
    d = 1.0 - c
    b00 = (R[0, 0] - c) / d
    b11 = (R[1, 1] - c) / d
    b22 = (R[2, 2] - c) / d
    if b00 >= b11 and b00 >= b22:
        ax = math.sqrt(max(b00, 0.0))
        ay = 0.5 * (R[0, 1] + R[1, 0]) / (d * ax)
        az = 0.5 * (R[0, 2] + R[2, 0]) / (d * ax)
    elif b11 >= b22:
        ay = math.sqrt(max(b11, 0.0))
        ax = 0.5 * (R[0, 1] + R[1, 0]) / (d * ay)
        az = 0.5 * (R[1, 2] + R[2, 1]) / (d * ay)
    else:
        az = math.sqrt(max(b22, 0.0))
        ax = 0.5 * (R[0, 2] + R[2, 0]) / (d * az)
        ay = 0.5 * (R[1, 2] + R[2, 1]) / (d * az)
    if ax * sx + ay * sy + az * sz < 0.0:
        ax, ay, az = -ax, -ay, -az
    nrm = math.sqrt(ax * ax + ay * ay + az * az)
    out[0] = theta * ax / nrm
    out[1] = theta * ay / nrm
    out[2] = theta * az / nrm


def _rotate_blocks(Rt: Array, v: Array) -> None:
    """v[0:3] <- Rt v[0:3] and v[3:6] <- Rt v[3:6], in place."""
    for blk in range(2):
        o = 3 * blk
        a0, a1, a2 = v[o], v[o + 1], v[o + 2]
        for i in range(3):
            v[o + i] = Rt[i, 0] * a0 + Rt[i, 1] * a1 + Rt[i, 2] * a2


def _program(
    code: IntArray,
    P: Array,
    Jw: Array,
    F: Array,
    com: Array,
    Jcom: Array,
    q: Array,
    W: Array,
    Wi: IntArray,
    method: int,
    damped: bool,
    out: Array,
    ws: Array,
    acc: bool,
    v: Array,
    D: Array,
    Lc: Array,
    h: Array,
    A: Array,
    z: Array,
) -> int:
    r"""Write every task's rows (J, b, errors E) and resolve.

    Returns 0, or a negative status when the call must take the Python path.

    ``code`` = [T, L, task table (T x 11), selected rows and support columns (indexed from
    the table by their position in ``code``), level offsets (L + 1)]; ``P`` = [task
    parameters, inverse policy rows (L x 4)]; ``W`` = [J, the engine's scratch Jc and Q (each
    M x n), b, bc and wq (each M)], the buffers the rows are written to (M at least 1 in the
    sizes); ``Wi`` = [row modes (M), active rows (M), scratch offsets (L + 1)]. Per task t
    with weight w = P[par], gains K_p = P[par+1 : par+1+m],
    feed-forward P[par+1+m : par+1+2m] and target from P[par+1+2m]: rows w J_t, errors w e_t,
    targets w xdot_d + K_p w e_t (a joint limit: P[par+1+2m:] = lower and upper band edges,
    the error towards the edge of the band the joint is in, the row a candidate there). Then
    x, diag as :func:`taskprio.hierarchy.engine.kernel.solve_ws` with the workspace ``ws``,
    and res = J x - b, written into ``out`` = [x (n), diag (3 L), res (M), errors (M),
    active (M)].

    With ``acc`` the rows are acceleration rows at velocity ``v`` and the solve is M-weighted
    (a torque tick): the table's ``_KD`` column points at m derivative gains K_d and m
    feed-forward accelerations in P, ``D`` holds per frame task the drift
    :math:`\dot J v` (6,) in world-aligned axes (row ``_DRIFT``), and the targets are those of
    :meth:`taskprio.tasks.Task.acceleration_target`,
    :math:`a = w \ddot x_d + K_d (w \dot x_d - w J v) + K_p w e - w \dot J v`. With the
    lower Cholesky factor ``Lc`` of M (M = L L^T) the levels are solved on
    :math:`A = J L^{-T}` (into ``A``, z into ``z``), :math:`\ddot q = L^{-T} z` is x and
    :math:`\tau = L (L^T \ddot q) + h` follows the active rows in ``out`` (n more entries).
    """
    for i in range(P.shape[0]):
        if not math.isfinite(P[i]):
            return -1  # a non-finite target, gain or feed-forward: the Python path names it
    T = code[0]
    L = code[1]
    tab = code[2 : 2 + T * _COLUMNS].reshape(T, _COLUMNS)
    offs = code[code.shape[0] - L - 1 :]
    pols = P[P.shape[0] - 4 * L :].reshape(L, 4)
    idx = code
    n = Jw.shape[1]
    M = offs[L]
    Mq = max(M, 1)
    mats = W[: 3 * Mq * n].reshape(3 * Mq, n)
    J = mats[:M]
    Jc = mats[Mq : 2 * Mq]
    Qb = mats[2 * Mq :]
    b = W[3 * Mq * n : 3 * Mq * n + M]
    bc = W[3 * Mq * n + Mq : 3 * Mq * n + 2 * Mq]
    wq = W[3 * Mq * n + 2 * Mq :]
    modes = Wi[:M]
    active = Wi[Mq : Mq + M]
    offc = Wi[2 * Mq :]
    x = out[:n]
    diag = out[n : n + 3 * L].reshape(L, 3)
    res = out[n + 3 * L : n + 3 * L + M]
    E = out[n + 3 * L + M : n + 3 * L + 2 * M]
    act = out[n + 3 * L + 2 * M :]
    for i in range(M):
        modes[i] = 0
        res[i] = 0.0  # with acc: each row's weighted drift until the residuals are written
        for j in range(n):
            J[i, j] = 0.0
    R = np.empty((3, 3))
    Rt = np.empty((3, 3))
    Rerr = np.empty((3, 3))
    e6 = np.zeros(6)
    v6 = np.zeros(6)
    d6 = np.zeros(6)
    w3 = np.empty(3)
    for t in range(tab.shape[0]):
        kind = tab[t, _KIND]
        row0 = tab[t, _ROW0]
        m = tab[t, _ROWS]
        s0 = tab[t, _SEL]
        par = tab[t, _PAR]
        w = P[par]
        kp = par + 1
        ff = kp + m
        tg = ff + m
        if kind <= _ORIENTATION:
            f = tab[t, _FRAME]
            for r in range(3):
                for c in range(3):
                    R[r, c] = F[f, 3 * c + r]
            px, py, pz = F[f, 9], F[f, 10], F[f, 11]
            if kind != _ORIENTATION:
                e6[0] = P[tg] - px
                e6[1] = P[tg + 1] - py
                e6[2] = P[tg + 2] - pz
            if kind != _POSITION:
                rt = tg + 3 if kind == _POSE else tg
                for i in range(3):
                    for j in range(3):
                        Rerr[i, j] = (
                            P[rt + 3 * i] * R[j, 0]
                            + P[rt + 3 * i + 1] * R[j, 1]
                            + P[rt + 3 * i + 2] * R[j, 2]
                        )
                _log3(Rerr, w3)
                e6[3] = w3[0]
                e6[4] = w3[1]
                e6[5] = w3[2]
            axes = tab[t, _AXES]
            rotate = axes != _WORLD
            if rotate:
                a = f if axes == _LOCAL else axes
                for i in range(3):
                    for j in range(3):
                        Rt[i, j] = F[a, 3 * i + j]  # (R_a^T)[i, j] = R_a[j, i]
                _rotate_blocks(Rt, e6)
            off = 3 if kind == _ORIENTATION else 0
            if acc:
                dr = tab[t, _DRIFT]
                for i in range(6):
                    d6[i] = D[dr, i]
                if rotate:
                    _rotate_blocks(Rt, d6)
                for i in range(m):
                    res[row0 + i] = w * d6[idx[s0 + i] + off]
            for i in range(m):
                e = w * e6[idx[s0 + i] + off]
                E[row0 + i] = e
                b[row0 + i] = w * P[ff + i] + P[kp + i] * e
            c0 = tab[t, _SUP]
            for jj in range(tab[t, _NSUP]):
                c = idx[c0 + jj]
                ax, ay, az = Jw[3, c], Jw[4, c], Jw[5, c]
                v6[0] = Jw[0, c] + (ay * pz - az * py)
                v6[1] = Jw[1, c] + (az * px - ax * pz)
                v6[2] = Jw[2, c] + (ax * py - ay * px)
                v6[3] = ax
                v6[4] = ay
                v6[5] = az
                if rotate:
                    _rotate_blocks(Rt, v6)
                for i in range(m):
                    J[row0 + i, c] = w * v6[idx[s0 + i] + off]
        elif kind == _COM:
            for i in range(m):
                k = idx[s0 + i]
                e = w * (P[tg + k] - com[k])
                E[row0 + i] = e
                b[row0 + i] = w * P[ff + i] + P[kp + i] * e
                for j in range(n):
                    J[row0 + i, j] = w * Jcom[k, j]
        elif kind == _LIMIT:
            c0 = tab[t, _SUP]
            for i in range(m):
                qi = q[idx[s0 + i]]
                lo = P[tg + i]
                hi = P[tg + m + i]
                if qi >= hi:
                    e = w * (hi - qi)
                    modes[row0 + i] = 1
                elif qi <= lo:
                    e = w * (lo - qi)
                    modes[row0 + i] = -1
                else:
                    e = 0.0
                    modes[row0 + i] = _EXCLUDED
                E[row0 + i] = e
                b[row0 + i] = P[kp + i] * e
                J[row0 + i, idx[c0 + i]] = w
        else:  # posture (m joints from iv) or one joint
            iq = tab[t, _IQ]
            iv = tab[t, _IV]
            base = tab[t, _SUP]
            if base == 7:  # a full-size target: its base quaternion must have unit norm
                nq2 = 0.0
                for i in range(3, 7):
                    nq2 += P[tg + i] * P[tg + i]
                if abs(math.sqrt(nq2) - 1.0) > QUATERNION_NORM_TOL:
                    return _BAD_TARGET
            tg += base
            for i in range(m):
                e = w * (P[tg + i] - q[iq + i])
                E[row0 + i] = e
                b[row0 + i] = w * P[ff + i] + P[kp + i] * e
                J[row0 + i, iv + i] = w
    norms = np.zeros(L)
    if acc:
        _acceleration_targets(tab, P, J, E, res, v, b)
        S = A[:M]
        rows_times_inverse_transpose(J, Lc, S)
        xs = z
    else:
        S = J
        xs = x
    status: int = solve_ws(
        S, b, offs, pols, norms, modes, method, damped, xs, diag, active, Qb, wq, ws, Jc, bc, offc
    )
    if status < 0:
        return status
    if acc:
        solve_transpose(Lc, z, x)
        tau = out[n + 3 * L + 3 * M :]
        for i in range(n):  # z <- L^T qddot, then tau = L z + h
            acc_i = 0.0
            for k in range(i, n):
                acc_i += Lc[k, i] * x[k]
            z[i] = acc_i
        for i in range(n):
            acc_i = 0.0
            for k in range(i + 1):
                acc_i += Lc[i, k] * z[k]
            acc_i += h[i]
            if not math.isfinite(acc_i):
                return -1  # a degenerate mass matrix: the Python path names it
            tau[i] = acc_i
    for i in range(M):
        acc_r = 0.0
        for j in range(n):
            acc_r += J[i, j] * x[j]
        res[i] = acc_r - b[i]
        act[i] = active[i]
    return 0


def _acceleration_targets(
    tab: IntArray, P: Array, J: Array, E: Array, drift: Array, v: Array, b: Array
) -> None:
    r"""The acceleration targets of every task row, written into ``b``.

    :math:`b = w \ddot x_d + K_d (w \dot x_d - J v) + K_p E - drift`.

    J and E are the weighted rows and errors, ``drift`` the weighted :math:`\dot J v` per row
    (zero for joint tasks); P and the table as in :func:`_program`. The order of operations of
    :meth:`taskprio.tasks.Task.fill` at acceleration level.
    """
    n = J.shape[1]
    for t in range(tab.shape[0]):
        first = tab[t, _ROW0]
        rows = tab[t, _ROWS]
        w = P[tab[t, _PAR]]
        gain = tab[t, _PAR] + 1
        vel = gain + rows
        kd = tab[t, _KD]
        for i in range(rows):
            r = first + i
            xdot = 0.0
            for j in range(n):
                xdot += J[r, j] * v[j]
            a = P[kd + i] * (w * P[vel + i] - xdot) + w * P[kd + rows + i]
            b[r] = a + P[gain + i] * E[r] - drift[r]


_log3 = njit(_log3)
_acceleration_targets = njit(_acceleration_targets)
_rotate_blocks = njit(_rotate_blocks)
_program_numba: Any = njit(_program) if HAVE_NUMBA else None


# --------------------------------------------------------------------------- Pinocchio views
def _address(a: Array) -> int:
    return int(a.__array_interface__["data"][0])


def frame_placements_view(data: pin.Data) -> Array | None:
    """A live (nframes, 12) view of ``data.oMf``: row i = [R_i column-major, p_i] (read only).

    None when Pinocchio's storage is not the contiguous layout this reads (checked against
    ``data.oMf[i]`` for every frame).
    """
    nf = len(data.oMf)
    if nf == 0:
        return None
    rot = [data.oMf[i].rotation for i in range(nf)]
    base = _address(rot[0])
    stride = _address(rot[1]) - base if nf > 1 else _SE3_DOUBLES * 8
    if stride < _SE3_DOUBLES * 8 or stride % 8:
        return None
    for i in range(nf):
        Ri, ti = rot[i], data.oMf[i].translation
        if (
            _address(Ri) != base + i * stride
            or _address(ti) != base + i * stride + 72
            or not Ri.flags.f_contiguous
        ):
            return None
    raw = (ctypes.c_double * ((nf - 1) * (stride // 8) + _SE3_DOUBLES)).from_address(base)
    flat = np.ctypeslib.as_array(raw)
    view = np.lib.stride_tricks.as_strided(flat, shape=(nf, _SE3_DOUBLES), strides=(stride, 8))
    view.flags.writeable = False
    for i in range(nf):
        M = data.oMf[i]
        if not (
            np.array_equal(view[i, :9], M.rotation.ravel(order="F"))
            and np.array_equal(view[i, 9:], M.translation)
        ):
            return None
    return view


# --------------------------------------------------------------------------- program
_FRAME_KINDS: dict[type, int] = {
    FrameTask: _POSE,
    PositionTask: _POSITION,
    OrientationTask: _ORIENTATION,
}
_FRAME_TARGET_SIZES: dict[type, int] = {FrameTask: 12, PositionTask: 3, OrientationTask: 9}
_KINDS = frozenset({*_FRAME_KINDS, ComTask, PostureTask, JointTask, JointLimitTask})
#: The kinds of the torque tick (acceleration rows from the frames' drift; joint tasks).
_TORQUE_KINDS = frozenset({*_FRAME_KINDS, PostureTask, JointTask})
#: The weight and bias of a velocity tick (unread): the kernel's argument types of a torque tick.
_NO_WEIGHT = np.zeros((1, 1))
_NO_BIAS = np.zeros(1)
_NO_BIAS.flags.writeable = False


def _vector_space_joints(robot: Robot) -> bool:
    """Whether every joint after a floating base has nq == nv == 1 (difference = q1 - q0)."""
    first = 2 if robot.floating_base else 1
    return all(
        robot.model.joints[j].nq == 1 and robot.model.joints[j].nv == 1
        for j in range(first, robot.model.njoints)
    )


class _Binding:
    """One task's slot in the program: what it copies into P per tick and what it checks.

    P[par] holds the weight, then m gains, m feed-forward velocities and the target, whose
    arrays ``copies`` pairs with the task attributes they are copied from; a program of
    acceleration rows then holds m derivative gains and m feed-forward accelerations.
    ``fixed`` reads the attributes the program's structure was built from (their values:
    ``fixed_values``).
    """

    __slots__ = (
        "aff",
        "aff_src",
        "copies",
        "ff",
        "ff_src",
        "fixed",
        "fixed_values",
        "held",
        "kd",
        "kd_value",
        "kp",
        "kp_value",
        "m",
        "par",
        "row0",
        "sized",
        "task",
        "weight",
    )

    def __init__(
        self, task: Task, m: int, par: int, P: Array, target_size: int, row0: int, kd: int
    ) -> None:
        self.task = task
        self.m = m
        self.row0 = row0
        self.par = par
        self.kp = P[par + 1 : par + 1 + m]
        self.weight = math.nan  # the weight in P (NaN: none yet)
        self.kp_value = math.nan  # the scalar gain in kp (NaN: none yet, or a vector)
        self.ff = P[par + 1 + m : par + 1 + 2 * m]
        self.ff_src: object = False  # never a task's feed-forward: copied on the first tick
        target = P[par + 1 + 2 * m : par + 1 + 2 * m + target_size]
        #: Acceleration rows (kd >= 0): m derivative gains and m feed-forward accelerations.
        self.kd = P[kd : kd + m] if kd >= 0 else None
        self.kd_value = math.nan
        self.aff = P[kd + m : kd + 2 * m] if kd >= 0 else None
        self.aff_src: object = False
        self.copies: tuple[tuple[Array, str], ...]
        # Only a posture target may change size (and with it the program's structure).
        self.sized = type(task) is PostureTask
        if type(task) is JointLimitTask:
            self.copies = (
                (target[:m], "lower_edges"),
                (target[m:], "upper_edges"),
            )
        elif type(task) is FrameTask:
            self.copies = (
                (target[:3], "target_position"),
                (target[3:].reshape(3, 3), "target_rotation"),
            )
        elif type(task) is OrientationTask:
            self.copies = ((target.reshape(3, 3), "target"),)
        else:
            self.copies = ((target, "target"),)
        names = (
            ("frame", "axes")
            if type(task) in _FRAME_KINDS
            else ("joint",)
            if type(task) is JointTask
            else ()
        )
        self.fixed = operator.attrgetter(*names) if names else None
        self.fixed_values = self.fixed(task) if self.fixed is not None else None
        #: Per copy, the source last copied when it is an array no one can write (read-only
        #: and owning its data, as a joint limit's band edges): its values are in P already.
        self.held: list[object] = [None] * len(self.copies)


class Program:
    """The compiled tick of one stack structure on one robot (see the module docstring).

    Build it with :meth:`build` (None when the stack or robot is not supported); then
    :meth:`run` per tick.
    """

    def __init__(
        self,
        robot: Robot,
        frames: Array,
        code: IntArray,
        bindings: list[_Binding],
        P: Array,
        offs: IntArray,
        method: int,
        damped: bool,
        has_com: bool,
        drift_frames: list[int] | None = None,
    ) -> None:
        self.robot = robot
        self.data = robot.data
        self.frames = frames
        self.code = code
        self.bindings = bindings
        self.P = P
        self.offs = offs
        self.method = method
        self.damped = damped
        self.has_com = has_com
        M = int(offs[-1])
        Mq = max(M, 1)
        n = robot.nv
        self.W = np.zeros(3 * Mq * n + 3 * Mq)
        self.Wi = np.zeros(2 * Mq + len(offs), dtype=np.int64)
        #: The rows and targets of the last tick (views of the kernel's buffer ``W``).
        self.J = self.W[: M * n].reshape(M, n)
        self.b = self.W[3 * Mq * n : 3 * Mq * n + M]
        self.ws = np.empty(workspace_size(M, n))  # the recursion's workspace
        self.out_size = n + 3 * (len(offs) - 1) + 3 * M
        #: The set-based tasks and where their active flags are in the output of :meth:`run`.
        o = n + 3 * (len(offs) - 1) + 2 * M
        self.set_based: list[tuple[Task, slice]] = [
            (b.task, slice(o + b.row0, o + b.row0 + b.m)) for b in bindings if b.task.set_based
        ]
        self.Jw = robot.data.J
        self.com = robot.data.com[0]
        self.Jcom = robot.data.Jcom
        #: Acceleration rows and an M-weighted solve (a torque tick): the frames whose drift
        #: is read per tick into D, the scratch A = J L^-T and z, and tau after the output.
        self.acceleration = drift_frames is not None
        self.drift_frames = drift_frames or []
        self.D = np.zeros((max(len(self.drift_frames), 1), 6))
        self.A = np.empty((Mq if self.acceleration else 1, n))
        self.z = np.empty(n)
        if self.acceleration:
            self.out_size += n

    @classmethod
    def build(
        cls,
        robot: Robot,
        levels: list[list[Task]],
        method: str,
        policies: tuple[InversePolicy, ...],
        projector: str,
        acceleration: bool = False,
    ) -> Program | None:
        """The program of ``levels`` on ``robot``, or None when a part is not supported.

        ``method`` and ``projector`` are valid, as the Stack checks them. With
        ``acceleration`` the program is the torque tick of :meth:`taskprio.Stack.torque`
        (acceleration rows, the weight M; frame, posture and joint tasks only).
        """
        if _program_numba is None:
            return None
        tasks = [t for level in levels for t in level]
        kinds = _TORQUE_KINDS if acceleration else _KINDS
        if not tasks or any(type(t) not in kinds for t in tasks):
            return None
        if acceleration and not robot.has_mass:
            return None
        if any(type(t) is ComTask for t in tasks) and not robot.has_mass:
            return None
        if any(type(t) is PostureTask for t in tasks) and not _vector_space_joints(robot):
            return None
        data = robot.data
        if data.J.ndim != 2 or data.Jcom.ndim != 2:
            return None  # nv = 1: Pinocchio hands the Jacobians back as vectors
        frames = frame_placements_view(data)
        if frames is None:
            return None
        layouts = [_layout(robot, t) for t in tasks]
        for t, (_, m, _, _) in zip(tasks, layouts):
            if m < 0:  # a posture target of the wrong size: the task's own error, raised
                t.compute(robot)  # here rather than remembered as "not compilable"
        model = robot.model
        idx: list[int] = []
        tab = np.zeros((len(tasks), _COLUMNS), dtype=np.int64)
        sizes: list[int] = []
        bindings: list[_Binding] = []
        n_par = sum((4 if acceleration else 2) * m + 1 + size for _, m, size, _ in layouts)
        drift_frames: list[int] = []
        P = np.zeros(n_par + 4 * len(levels))
        row0 = 0
        par = 0
        i = 0
        for level in levels:
            start = row0
            for t in level:
                kind, m, target_size, picked = layouts[i]
                tab[i, _KIND] = kind
                tab[i, _ROW0] = row0
                tab[i, _ROWS] = m
                tab[i, _SEL] = len(idx)
                idx.extend(picked)
                tab[i, _PAR] = par
                if kind <= _ORIENTATION:
                    fid = robot.frame_id(t.frame)  # type: ignore[attr-defined]
                    axes = t.axes  # type: ignore[attr-defined]
                    tab[i, _FRAME] = fid
                    tab[i, _DRIFT] = len(drift_frames)
                    drift_frames.append(fid)
                    tab[i, _AXES] = (
                        _WORLD
                        if axes == "world"
                        else _LOCAL
                        if axes == "local"
                        else robot.frame_id(axes)
                    )
                    joint = model.frames[fid].parentJoint
                    cols = [
                        int(model.joints[j].idx_v) + k
                        for j in model.supports[joint]
                        if j > 0
                        for k in range(model.joints[j].nv)
                    ]
                    tab[i, _SUP] = len(idx)
                    tab[i, _NSUP] = len(cols)
                    idx.extend(cols)
                elif kind == _POSTURE:
                    tab[i, _IQ], tab[i, _IV] = (7, 6) if robot.floating_base else (0, 0)
                    tab[i, _SUP] = target_size - m  # a full-size target starts with the base
                elif kind == _LIMIT:
                    vi = [int(i) for i in t.guarded_v_indices]  # type: ignore[attr-defined]
                    tab[i, _SUP] = len(idx)
                    tab[i, _NSUP] = len(vi)
                    idx.extend(vi)
                elif kind == _JOINT:
                    tab[i, _IQ] = robot.joint_q_index(t.joint)  # type: ignore[attr-defined]
                    tab[i, _IV] = robot.joint_v_index(t.joint)  # type: ignore[attr-defined]
                kd = par + 1 + 2 * m + target_size if acceleration else -1
                tab[i, _KD] = kd
                bindings.append(_Binding(t, m, par, P, target_size, row0, kd))
                row0 += m
                par += 1 + (4 if acceleration else 2) * m + target_size
                i += 1
            sizes.append(row0 - start)
        offs, pols = plan(policies, tuple(sizes))
        if pols is None:
            return None  # a user policy: only the reference applies it
        P[n_par:] = pols.ravel()
        base = 2 + tab.size  # positions in ``code`` of the selected rows and support columns
        tab[:, _SEL] += base
        indexed = (tab[:, _KIND] <= _ORIENTATION) | (tab[:, _KIND] == _LIMIT)
        tab[indexed, _SUP] += base
        code = np.concatenate([[len(tasks), len(levels)], tab.ravel(), idx, offs]).astype(np.int64)
        return cls(
            robot,
            frames,
            code,
            bindings,
            P,
            offs,
            0 if method == "nakamura" else 1,
            projector == "damped",
            any(type(t) is ComTask for t in tasks),
            drift_frames if acceleration else None,
        )

    def _gather(self) -> bool:
        """Copy every task's current target, gains, weight and feed-forward into P.

        Returns False (P then partly updated, and unused) when a task's structure changed.
        """
        P = self.P
        for bnd in self.bindings:
            t = bnd.task
            if bnd.fixed is not None and bnd.fixed(t) != bnd.fixed_values:
                return False
            w = t.weight
            if w != bnd.weight:
                P[bnd.par] = w
                bnd.weight = w
            bnd.kp_value = _copy_gain(t, t.kp, bnd.kp, bnd.kp_value)
            ffv = t.velocity_feedforward
            if ffv is not bnd.ff_src:
                bnd.ff[...] = 0.0 if ffv is None else t.feedforward_rows(ffv, bnd.m)
                bnd.ff_src = ffv
            if bnd.kd is not None:
                bnd.kd_value = _copy_gain(t, t.kd, bnd.kd, bnd.kd_value)
                ffa = t.acceleration_feedforward
                if ffa is not bnd.aff_src:
                    bnd.aff[...] = 0.0 if ffa is None else t.feedforward_rows(ffa, bnd.m)  # type: ignore[index]
                    bnd.aff_src = ffa
            held = bnd.held
            for j, (dst, name) in enumerate(bnd.copies):
                src = getattr(t, name)
                if src is held[j]:
                    continue
                if bnd.sized and src.shape != dst.shape:
                    return False
                dst[...] = src
                held[j] = None if src.flags.writeable or not src.flags.owndata else src
        return True

    def run(self, robot: Robot) -> Array | bool | None:
        """One tick at the robot's cached state.

        Returns [x (n), diag (3 L: sigma_min, damping, rank per level), residuals J x - b
        (M), errors (M), active rows (M)] (a torque program: x is qddot, then tau (n)) in one
        fresh array; None when the kernel hands the
        call to the Python path (a problem for the reference, a bad target); False when the
        program no longer matches the robot or the tasks (rebuild it).
        """
        if robot is not self.robot or robot.data is not self.data or not self._gather():
            return False
        if self.has_com:
            pin.jacobianCenterOfMass(robot.model, self.data, False)
        if self.acceleration:
            D = self.D
            for k, fid in enumerate(self.drift_frames):
                D[k] = robot.frame_drift_by_id(fid)
            Lc = np.ascontiguousarray(robot.mass_cholesky)
            h = robot.nonlinear_effects
        else:
            Lc, h = _NO_WEIGHT, _NO_BIAS
        out = np.empty(self.out_size)
        status = _program_numba(
            self.code,
            self.P,
            self.Jw,
            self.frames,
            self.com,
            self.Jcom,
            robot.q,
            self.W,
            self.Wi,
            self.method,
            self.damped,
            out,
            self.ws,
            self.acceleration,
            robot.v,
            self.D,
            Lc,
            h,
            self.A,
            self.z,
        )
        return out if status == 0 else None


def _copy_gain(task: Task, gain: Array, dst: Array, last: float) -> float:
    """Copy a task's gain (scalar or per row) into ``dst`` (its m rows in P).

    ``last`` is the scalar copied last (NaN: none, or a vector); returns the new one, so an
    unchanged scalar gain is not copied again.
    """
    if gain.ndim == 0:
        k = float(gain)
        if k != last:
            dst[...] = k
        return k
    dst[...] = task.row_gain(gain, dst.shape[0])
    return math.nan


def _layout(robot: Robot, t: Task) -> tuple[int, int, int, list[int]]:
    """(kind, rows, target size, selected rows within the task) of a supported task.

    Rows is -1 for a posture target of the wrong size, which the task's compute reports.
    """
    tp = type(t)
    if tp in _FRAME_KINDS:
        rows = [int(r) for r in t.selected_rows]  # type: ignore[attr-defined]
        size = _FRAME_TARGET_SIZES[tp]
        return _FRAME_KINDS[tp], len(rows), size, rows
    if tp is ComTask:
        rows = [int(r) for r in t.selected_rows]  # type: ignore[attr-defined]
        return _COM, len(rows), 3, rows
    if tp is JointTask:
        return _JOINT, 1, 1, [0]
    if tp is JointLimitTask:
        qi = [int(i) for i in t.guarded_q_indices]  # type: ignore[attr-defined]
        return _LIMIT, len(qi), 2 * len(qi), qi
    iq = 7 if robot.floating_base else 0
    size = t.target.size  # type: ignore[attr-defined]
    if size not in (robot.nq, robot.nq - iq):
        return _POSTURE, -1, 0, []
    m = robot.nq - iq
    return _POSTURE, m, size, list(range(m))


_WARM = False


def warm_up() -> None:
    """Compile (or load from numba's cache) the engine's kernels and the compiled tick.

    The first control tick of a real-time loop then pays neither; a no-op without numba.
    """
    global _WARM
    if _program_numba is None or _WARM:
        return
    _WARM = True
    from taskprio.hierarchy import resolve_velocity
    from taskprio.inverses import Pinv
    from taskprio.models import snake

    rng = np.random.default_rng(0)
    levels = [(rng.normal(size=(m, 9)), rng.normal(size=m)) for m in (6, 3, 9)]
    for method, projector in (
        ("nakamura", "exact"),
        ("chiaverini", "exact"),
        ("chiaverini", "damped"),
    ):
        resolve_velocity(levels, method=method, projector=projector)
    robot = snake(4)
    robot.update(robot.neutral())
    tasks: list[Task] = [
        FrameTask("pose", "ee", pin.SE3.Identity()),
        ComTask("com", np.zeros(3)),
        JointLimitTask("limits", robot),
        PostureTask("posture", robot.neutral()),
    ]
    prog = Program.build(robot, [[t] for t in tasks], "nakamura", (Pinv(),) * 4, "exact")
    if prog is not None:
        prog.run(robot)
