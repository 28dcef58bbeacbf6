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
import itertools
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
from taskprio.tasks.limits import JointAccelerationLimits, JointPositionLimits, JointVelocityLimits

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
#: Integers before the task table in ``code`` (see :func:`_program`).
_HEADER = 6
_WORLD, _LOCAL = -2, -1
#: Kinds of the joint-limit rows of :func:`_bound_rows`.
_POSITION_LIMIT, _VELOCITY_LIMIT, _ACCELERATION_LIMIT = range(3)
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


def _write_rows(
    tab: IntArray,
    inputs: tuple[IntArray, Array, Array, Array, Array, Array],
    q: Array,
    J: Array,
    b: Array,
    E: Array,
    modes: IntArray,
    drift: Array,
    acc: bool,
    D: Array,
) -> int:
    r"""Write the rows of every task of the table ``tab``: J, targets b, errors E.

    The row writer of the compiled ticks (:func:`_program`) and of the bound stack's rows
    (:func:`_bound_rows`). Task t (a row of ``tab``, the columns of the module's table) owns
    rows ``row0 : row0 + m`` of J (n columns), b, E, ``modes`` and ``drift``, which are
    written and nothing else: J zero outside the task's support, the row mode 0 (an equality
    row; a joint limit's rows: their mode), and the drift (with ``acc``: a frame row's
    weighted :math:`w \dot J v` from its frame's drift in ``D``, else zero).
    ``inputs`` = (idx, P, Jw, F, com, Jcom) as the first arguments of :func:`_program`: idx
    holds the selected rows and support columns the table points into (it is ``code``), P
    the parameters (weight, m gains, m feed-forward velocities, the target). Per task of weight
    w: rows :math:`w J_t`, errors :math:`w e_t`, velocity targets
    :math:`w \dot x_d + K_p w e_t` (the acceleration targets are then written from these by
    :func:`_acceleration_targets`).

    Returns 0, -1 for a non-finite entry of P (a target, gain or feed-forward: the Python
    path names it), or :data:`_BAD_TARGET` (a full posture target whose base quaternion is
    not unit: the Python path raises).
    """
    idx, P, Jw, F, com, Jcom = inputs
    for i in range(P.shape[0]):
        if not math.isfinite(P[i]):
            return -1
    n = J.shape[1]
    for t in range(tab.shape[0]):
        row0 = tab[t, _ROW0]
        for i in range(row0, row0 + tab[t, _ROWS]):
            modes[i] = 0
            drift[i] = 0.0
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
                    drift[row0 + i] = w * d6[idx[s0 + i] + off]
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
    return 0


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
    out: Array,
    v: Array,
    Lc: Array,
    h: Array,
) -> int:
    r"""Write every task's rows (J, b, errors E) and resolve.

    Returns 0, or a negative status when the call must take the Python path.

    ``code`` = [T, L, method (0 Nakamura, 1 Chiaverini), damped projector (0/1), acc (0/1),
    number of drift frames, task table (T x 13), selected rows and support columns (indexed
    from the table by their position in ``code``), level offsets (L + 1)]; ``P`` = [task
    parameters, inverse policy rows (L x 4)]; ``W`` = [J, the engine's scratch Jc and Q (each
    M x n), b, bc and wq (each M), the recursion's workspace ``ws``, the drifts D, the
    scratch A and z of a torque tick], the buffers the rows are written to (M at least 1 in
    the sizes); ``Wi`` = [row modes (M), active rows (M), scratch offsets (L + 1)]. Per task t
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
    T = code[0]
    L = code[1]
    method = code[2]
    damped = code[3] != 0
    acc = code[4] != 0
    tab = code[_HEADER : _HEADER + T * _COLUMNS].reshape(T, _COLUMNS)
    offs = code[code.shape[0] - L - 1 :]
    pols = P[P.shape[0] - 4 * L :].reshape(L, 4)
    n = Jw.shape[1]
    M = offs[L]
    Mq = max(M, 1)
    mats = W[: 3 * Mq * n].reshape(3 * Mq, n)
    J = mats[:M]
    Jc = mats[Mq : 2 * Mq]
    Qb = mats[2 * Mq :]
    o = 3 * Mq * n
    b = W[o : o + M]
    bc = W[o + Mq : o + 2 * Mq]
    wq = W[o + 2 * Mq : o + 3 * Mq]
    o += 3 * Mq
    size = workspace_size(M, n)
    ws = W[o : o + size]
    o += size
    nd = max(code[5], 1)
    D = W[o : o + 6 * nd].reshape(nd, 6)
    o += 6 * nd
    A = W[o : o + (Mq if acc else 1) * n].reshape(Mq if acc else 1, n)
    o += (Mq if acc else 1) * n
    z = W[o : o + n]
    modes = Wi[:M]
    active = Wi[Mq : Mq + M]
    offc = Wi[2 * Mq :]
    x = out[:n]
    diag = out[n : n + 3 * L].reshape(L, 3)
    res = out[n + 3 * L : n + 3 * L + M]
    E = out[n + 3 * L + M : n + 3 * L + 2 * M]
    act = out[n + 3 * L + 2 * M :]
    wrote = _write_rows(tab, (code, P, Jw, F, com, Jcom), q, J, b, E, modes, res, acc, D)
    if wrote != 0:
        return wrote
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


def _bound_rows(
    inputs: tuple[IntArray, Array, Array, Array, Array, Array],
    q: Array,
    v: Array,
    A: Array,
    lo: Array,
    hi: Array,
    E: Array,
    lim: IntArray,
    lpar: Array,
    dt: float,
) -> int:
    r"""Write the rows of a bound stack's built-in tasks and joint limits into A, lo, hi.

    The equality rows of the tasks (``inputs`` = (code, P, Jw, F, com, Jcom) as the first
    arguments of :func:`_program`, ``code`` = [T, header, task table, selected rows and
    support columns], P the tasks' parameters) by :func:`_write_rows`:
    rows :math:`w J_t` of A, velocity targets as ``lo = hi``, errors :math:`w e_t` in E.
    Each row r of ``lim`` = (row of A, kind, v index, q index) with ``lpar[r]`` = (a, c, g)
    is a joint limit on :math:`v_i` (the unit row :math:`e_i^T`; :mod:`taskprio.tasks.limits`):

    * position: :math:`(g/dt)(a - q_i) \le v_i \le (g/dt)(c - q_i)` (a, c the position
      limits, g the gain);
    * velocity: :math:`a \le v_i \le c` (:math:`\mp v_{max}`);
    * acceleration: :math:`v_{0,i} - a\,dt \le v_i \le v_{0,i} + c\,dt` (a = c =
      :math:`a_{max}`, :math:`v_0` the velocity ``v``).

    Returns 0, -1 for a non-finite parameter, or :data:`_BAD_TARGET`; the rows other than
    these are left as they are.
    """
    code = inputs[0]
    T = code[0]
    tab = code[_HEADER : _HEADER + T * _COLUMNS].reshape(T, _COLUMNS)
    M, n = A.shape
    modes = np.empty(M, dtype=np.int64)
    drift = np.empty(M)
    wrote = _write_rows(tab, inputs, q, A, lo, E, modes, drift, False, A)
    if wrote != 0:
        return wrote
    for t in range(T):
        row0 = tab[t, _ROW0]
        for i in range(row0, row0 + tab[t, _ROWS]):
            hi[i] = lo[i]
    for r in range(lim.shape[0]):
        row = lim[r, 0]
        kind = lim[r, 1]
        vi = lim[r, 2]
        for j in range(n):
            A[row, j] = 0.0
        A[row, vi] = 1.0
        a = lpar[r, 0]
        c = lpar[r, 1]
        if kind == _POSITION_LIMIT:
            scale = lpar[r, 2] / dt
            x = q[lim[r, 3]]
            lo[row] = scale * (a - x)
            hi[row] = scale * (c - x)
        elif kind == _VELOCITY_LIMIT:
            lo[row] = a
            hi[row] = c
        else:
            lo[row] = v[vi] - a * dt
            hi[row] = v[vi] + c * dt
    return 0


_log3 = njit(_log3)
_acceleration_targets = njit(_acceleration_targets)
_rotate_blocks = njit(_rotate_blocks)
_write_rows = njit(_write_rows)
_program_numba: Any = njit(_program) if HAVE_NUMBA else None
_bound_rows_numba: Any = njit(_bound_rows) if HAVE_NUMBA else None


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
#: The bound tasks whose rows :class:`RowWriter` writes, and the kind of their rows.
_LIMIT_KINDS: dict[type, int] = {
    JointPositionLimits: _POSITION_LIMIT,
    JointVelocityLimits: _VELOCITY_LIMIT,
    JointAccelerationLimits: _ACCELERATION_LIMIT,
}
#: The kinds of :class:`RowWriter`: the equality tasks of the velocity tick and the limits.
_ROW_KINDS = frozenset({*_FRAME_KINDS, ComTask, PostureTask, JointTask, *_LIMIT_KINDS})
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
    parts ``targets`` are copied from the task attributes ``sources`` reads (in one call: a
    tuple, or the one array when ``single``); a program of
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
        "single",
        "sized",
        "sources",
        "targets",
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
        copies: tuple[tuple[Array, str], ...]
        # Only a posture target may change size (and with it the program's structure).
        self.sized = type(task) is PostureTask
        if type(task) is JointLimitTask:
            copies = ((target[:m], "lower_edges"), (target[m:], "upper_edges"))
        elif type(task) is FrameTask:
            copies = (
                (target[:3], "target_position"),
                (target[3:].reshape(3, 3), "target_rotation"),
            )
        elif type(task) is OrientationTask:
            copies = ((target.reshape(3, 3), "target"),)
        else:
            copies = ((target, "target"),)
        #: The (destination in P, task attribute) pairs of the target.
        self.copies = copies
        self.targets = tuple(dst for dst, _ in copies)
        self.sources = operator.attrgetter(*(name for _, name in copies))
        self.single = len(copies) == 1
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
        self.held: list[object] = [None] * len(copies)


class _Compiled:
    """What the compiled ticks share: one robot's live arrays, the tasks' bindings, P.

    ``inputs`` = (code, P, data.J, the frame placements, data.com[0], data.Jcom), the first
    arguments of the kernels.
    """

    def __init__(
        self,
        robot: Robot,
        frames: Array,
        code: IntArray,
        bindings: list[_Binding],
        P: Array,
        has_com: bool,
    ) -> None:
        self.robot = robot
        self.data = robot.data
        self.frames = frames
        self.bindings = bindings
        self.P = P
        self.code = code
        self.has_com = has_com
        self.Jw = robot.data.J
        self.com = robot.data.com[0]
        self.Jcom = robot.data.Jcom
        self.inputs = (code, P, self.Jw, frames, self.com, self.Jcom)

    def ready(self, robot: Robot) -> bool:
        """Gather the tasks' values into P for a tick at the robot's cached state.

        False when the program no longer matches the robot or the tasks (rebuild it).
        """
        if robot is not self.robot or robot.data is not self.data:
            return False
        if not gather(self.bindings, self.P):
            return False
        if self.has_com:
            pin.jacobianCenterOfMass(robot.model, self.data, False)
        return True


class Program(_Compiled):
    """The compiled tick of one stack structure on one robot (see the module docstring).

    Build it with :meth:`build` (None when the stack or robot is not supported); then
    :meth:`run` per tick.
    """

    def __init__(
        self,
        robot: Robot,
        offs: IntArray,
        method: int,
        damped: bool,
        frames: Array,
        code: IntArray,
        bindings: list[_Binding],
        P: Array,
        has_com: bool,
        drift_frames: list[int] | None = None,
    ) -> None:
        self.offs = offs
        self.method = method
        self.damped = damped
        #: Acceleration rows and an M-weighted solve (a torque tick): the frames whose drift
        #: is read per tick into D, the scratch A = J L^-T and z, and tau after the output.
        self.acceleration = drift_frames is not None
        self.drift_frames = drift_frames or []
        code[:_HEADER] = (
            code[0],
            code[1],
            method,
            int(damped),
            int(self.acceleration),
            len(self.drift_frames),
        )
        super().__init__(robot, frames, code, bindings, P, has_com)
        M = int(offs[-1])
        Mq = max(M, 1)
        n = robot.nv
        nd = max(len(self.drift_frames), 1)
        na = Mq if self.acceleration else 1
        size = int(workspace_size(M, n))
        #: [J, Jc, Q, b, bc, wq, the recursion's workspace, D, A, z]: see :func:`_program`.
        self.W = np.zeros(3 * Mq * n + 3 * Mq + size + 6 * nd + na * n + n)
        self.Wi = np.zeros(2 * Mq + len(offs), dtype=np.int64)
        #: The rows and targets of the last tick (views of the kernel's buffer ``W``).
        self.J = self.W[: M * n].reshape(M, n)
        self.b = self.W[3 * Mq * n : 3 * Mq * n + M]
        o = 3 * Mq * n + 3 * Mq + size
        self.D = self.W[o : o + 6 * nd].reshape(nd, 6)
        self.out_size = n + 3 * (len(offs) - 1) + 3 * M
        #: The set-based tasks and where their active flags are in the output of :meth:`run`.
        o = n + 3 * (len(offs) - 1) + 2 * M
        self.set_based: list[tuple[Task, slice]] = [
            (b.task, slice(o + b.row0, o + b.row0 + b.m)) for b in bindings if b.task.set_based
        ]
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
        tasks = [t for level in levels for t in level]
        kinds = _TORQUE_KINDS if acceleration else _KINDS
        if not tasks or any(type(t) not in kinds for t in tasks):
            return None
        frames = _supported(robot, tasks, acceleration)
        if frames is None:
            return None
        layouts = _layouts(robot, tasks)
        rows0 = [0, *itertools.accumulate(m for _, m, _, _ in layouts)]
        table = _Table(robot, tasks, layouts, rows0[:-1], acceleration, 4 * len(levels))
        sizes: list[int] = []
        i = 0
        for level in levels:
            sizes.append(rows0[i + len(level)] - rows0[i])
            i += len(level)
        offs, pols = plan(policies, tuple(sizes))
        if pols is None:
            return None  # a user policy: only the reference applies it
        table.P[table.n_par :] = pols.ravel()
        head = [len(tasks), len(levels)] + [0] * (_HEADER - 2)
        code = np.concatenate([head, table.code, offs]).astype(np.int64)
        return cls(
            robot,
            offs,
            0 if method == "nakamura" else 1,
            projector == "damped",
            frames,
            code,
            table.bindings,
            table.P,
            any(type(t) is ComTask for t in tasks),
            table.drift_frames if acceleration else None,
        )

    def run(self, robot: Robot) -> Array | bool | None:
        """One tick at the robot's cached state.

        Returns [x (n), diag (3 L: sigma_min, damping, rank per level), residuals J x - b
        (M), errors (M), active rows (M)] (a torque program: x is qddot, then tau (n)) in one
        fresh array; None when the kernel hands the
        call to the Python path (a problem for the reference, a bad target); False when the
        program no longer matches the robot or the tasks (rebuild it).
        """
        if not self.ready(robot):
            return False
        if self.acceleration:
            D = self.D
            for k, fid in enumerate(self.drift_frames):
                D[k] = robot.frame_drift_by_id(fid)
            Lc = np.ascontiguousarray(robot.mass_cholesky)
            h = robot.nonlinear_effects
        else:
            Lc, h = _NO_WEIGHT, _NO_BIAS
        out = np.empty(self.out_size)
        status = _program_numba(*self.inputs, robot.q, self.W, self.Wi, out, robot.v, Lc, h)
        return out if status == 0 else None


class RowWriter(_Compiled):
    r"""The compiled rows of a bound stack's levels (:meth:`taskprio.Stack.velocity`).

    One numba call (:func:`_bound_rows`, the row writer of the compiled tick) writes, straight
    into the stacked buffers of :meth:`taskprio.hierarchy.HQPWarmStart.rows`, the equality
    rows of the built-in tasks (velocity targets :math:`w \dot x_d + K_p w e` as lower =
    upper) and the bound rows of the joint position, velocity and acceleration limits of
    :mod:`taskprio.tasks.limits`; the rows of anything else are the caller's (a user task's
    fill, a collision task's bounds). Build it with :meth:`build`, then :meth:`write` per
    tick.

    Attributes:
        rows: per entry given to :meth:`build`, its rows in the stacked buffers.
    """

    def __init__(
        self,
        robot: Robot,
        frames: Array,
        table: _Table,
        limits: list[tuple[Any, int]],
        rows: list[slice],
        has_com: bool,
    ) -> None:
        head = [len(table.bindings)] + [0] * (_HEADER - 1)
        code = np.concatenate([head, table.code]).astype(np.int64)
        super().__init__(robot, frames, code, table.bindings, table.P, has_com)
        self.rows = rows
        self.M = rows[-1].stop if rows else 0
        count = sum(len(lim.v_indices) for lim, _ in limits)
        self.lim = np.zeros((count, 4), dtype=np.int64)
        self.lpar = np.zeros((count, 3))
        #: The position limits, their rows in ``lpar`` and the gain last copied there.
        self.gains: list[list[Any]] = []
        r = 0
        for lim, row0 in limits:
            kind = _LIMIT_KINDS[type(lim)]
            m = len(lim.v_indices)
            sl = slice(r, r + m)
            self.lim[sl, 0] = np.arange(row0, row0 + m)
            self.lim[sl, 1] = kind
            self.lim[sl, 2] = lim.v_indices
            if kind == _POSITION_LIMIT:
                self.lim[sl, 3] = lim.q_indices
                self.lpar[sl, 0] = lim.q_min
                self.lpar[sl, 1] = lim.q_max
                self.gains.append([lim, sl, math.nan])
            elif kind == _VELOCITY_LIMIT:
                self.lpar[sl, 0] = -lim.v_max
                self.lpar[sl, 1] = lim.v_max
            else:
                self.lpar[sl, 0] = lim.a_max
                self.lpar[sl, 1] = lim.a_max
            r += m

    @staticmethod
    def covers(item: object) -> bool:
        """Whether :meth:`build` writes the rows of ``item`` (a task or a bound task)."""
        return type(item) in _ROW_KINDS

    @classmethod
    def build(cls, robot: Robot, entries: list[object]) -> RowWriter | None:
        """The writer of ``entries`` on ``robot``, or None when the robot is not supported.

        ``entries`` are in the order of their rows: the tasks and limits it
        :meth:`covers`, and for every other part the number of rows its owner fills.
        """
        tasks = [e for e in entries if isinstance(e, Task)]
        if any(not cls.covers(e) for e in entries if not isinstance(e, int)):
            return None
        frames = _supported(robot, tasks, False)
        if frames is None:
            return None
        layouts = _layouts(robot, tasks)
        sizes = iter(m for _, m, _, _ in layouts)
        placed: list[tuple[Task, int]] = []
        limits: list[tuple[Any, int]] = []
        rows: list[slice] = []
        row = 0
        for e in entries:
            if isinstance(e, Task):
                placed.append((e, row))
                m = next(sizes)
            elif isinstance(e, int):
                m = e
            else:
                limits.append((e, row))
                m = len(e.v_indices)  # type: ignore[attr-defined]
            rows.append(slice(row, row + m))
            row += m
        table = _Table(robot, tasks, layouts, [r for _, r in placed], False, 0)
        has_com = any(type(t) is ComTask for t in tasks)
        return cls(robot, frames, table, limits, rows, has_com)

    def write(self, robot: Robot, A: Array, lo: Array, hi: Array, dt: float) -> Array | bool | None:
        """Write the rows at the robot's cached state into A (M, n), lo and hi (M,).

        ``dt`` [s] is the control period (> 0, checked by the caller). Returns the errors of
        the task rows (a fresh (M,) array; other rows undefined); None when a value is bad
        (a non-finite target: the Python path names it); False when the writer no longer
        matches the robot or the tasks (rebuild it).
        """
        if not self.ready(robot):
            return False
        for entry in self.gains:
            g = entry[0].gain
            if g != entry[2]:
                self.lpar[entry[1], 2] = g
                entry[2] = g
        E = np.empty(self.M)
        status = _bound_rows_numba(
            self.inputs, robot.q, robot.v, A, lo, hi, E, self.lim, self.lpar, float(dt)
        )
        return E if status == 0 else None


def gather(bindings: list[_Binding], P: Array) -> bool:
    """Copy every task's current target, gains, weight and feed-forward into P.

    Returns False (P then partly updated, and unused) when a task's structure changed.
    What a setter replaced is copied; arrays a user may edit in place (targets, gains) are
    copied at every call, except those no one can write (read-only arrays owning their data).
    """
    for bnd in bindings:
        t = bnd.task
        fixed = bnd.fixed
        if fixed is not None and fixed(t) != bnd.fixed_values:
            return False
        w = t.weight
        if w != bnd.weight:
            P[bnd.par] = w
            bnd.weight = w
        kp = t.kp
        if kp.ndim:
            bnd.kp[...] = t.row_gain(kp, bnd.m)
            bnd.kp_value = math.nan
        else:
            k = float(kp)
            if k != bnd.kp_value:
                bnd.kp[...] = k
                bnd.kp_value = k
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
        srcs = (bnd.sources(t),) if bnd.single else bnd.sources(t)
        for j, dst in enumerate(bnd.targets):
            src = srcs[j]
            if src is held[j]:
                continue
            if bnd.sized and src.shape != dst.shape:
                return False
            dst[...] = src
            held[j] = None if src.flags.writeable or not src.flags.owndata else src
    return True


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


def _supported(robot: Robot, tasks: list[Task], acceleration: bool) -> Array | None:
    """The live view of the frame placements when ``robot`` supports a program of ``tasks``.

    None without numba, for a task kind the robot lacks the data of (a CoM or a torque tick
    without masses, a posture of a robot with joints other than 1-DoF vector-space ones), or
    for Pinocchio storage this module does not read.
    """
    if _program_numba is None:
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
    return frame_placements_view(data)


def _layouts(robot: Robot, tasks: list[Task]) -> list[tuple[int, int, int, list[int]]]:
    """:func:`_layout` of each task; a posture target of the wrong size raises its error."""
    layouts = [_layout(robot, t) for t in tasks]
    for t, (_, m, _, _) in zip(tasks, layouts):
        if m < 0:  # a posture target of the wrong size: the task's own error, raised
            t.compute(robot)  # here rather than remembered as "not compilable"
    return layouts


class _Table:
    """The kernel's description of tasks whose rows start at given rows.

    ``code`` = [task table (T x 13), selected rows and support columns] (positions in the
    table count from :data:`_HEADER`, the integers a caller puts first), ``P`` the parameter buffer
    (``n_extra`` entries after the tasks' ``n_par``), ``bindings`` one per task, and
    ``drift_frames`` the frames of the frame tasks (rows of ``D``).
    """

    def __init__(
        self,
        robot: Robot,
        tasks: list[Task],
        layouts: list[tuple[int, int, int, list[int]]],
        rows0: list[int],
        acceleration: bool,
        n_extra: int,
    ) -> None:
        model = robot.model
        idx: list[int] = []
        tab = np.zeros((len(tasks), _COLUMNS), dtype=np.int64)
        self.bindings: list[_Binding] = []
        per_row = 4 if acceleration else 2
        self.n_par = sum(per_row * m + 1 + size for _, m, size, _ in layouts)
        self.drift_frames: list[int] = []
        P = np.zeros(self.n_par + n_extra)
        par = 0
        for i, (t, (kind, m, target_size, picked), row0) in enumerate(zip(tasks, layouts, rows0)):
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
                tab[i, _DRIFT] = len(self.drift_frames)
                self.drift_frames.append(fid)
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
            self.bindings.append(_Binding(t, m, par, P, target_size, row0, kd))
            par += 1 + per_row * m + target_size
        base = _HEADER + tab.size  # positions in ``code`` of the selected rows and columns
        tab[:, _SEL] += base
        indexed = (tab[:, _KIND] <= _ORIENTATION) | (tab[:, _KIND] == _LIMIT)
        tab[indexed, _SUP] += base
        self.code = np.concatenate([tab.ravel(), np.asarray(idx, dtype=np.int64)])
        self.P = P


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
