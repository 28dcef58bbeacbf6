r"""Prototype of a lean Stack tick, to measure the assembly changes proposed for the Stack.

It computes exactly what ``Robot.update(q)`` + ``Stack.velocity(robot)`` compute for the task
types of the benchmark (world-axes, unmasked, unit-weight FrameTask / PositionTask, ComTask,
PostureTask), with the changes the benchmark measures:

1. one Pinocchio pass without velocities/accelerations at the velocity level
   (``computeJointJacobians(model, data, q)`` does the forward kinematics itself;
   ``updateFramePlacements``), the CoM Jacobian only when a CoM task asks for it;
2. frame ids resolved once, constant Jacobians (posture) built once, no per-tick validation
   of internal arrays, no intermediate dataclasses;
3. rows written into one preallocated buffer for all levels instead of
   ``np.concatenate``/``np.vstack`` per level and per tick;
4. the fast resolver on that buffer (:func:`taskprio.hierarchy.fast.resolve_velocity_stacked`).

:meth:`LeanTick.check` compares its joint velocity with the Stack's on the current state.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from taskprio.hierarchy.fast import resolve_velocity_stacked
from taskprio.robot import Robot
from taskprio.stack import Stack
from taskprio.tasks import ComTask, FrameTask, PositionTask, PostureTask, Task

Array = NDArray[np.float64]
_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


class LeanTick:
    """Velocity-level tick of a Stack of simple tasks, with preallocated level buffers.

    Args:
        robot: the robot (its model and a private data are used).
        stack: the stack (only the task types above, world axes, no masks, weight 1).
        dt: integration step [s].
    """

    def __init__(self, robot: Robot, stack: Stack, dt: float) -> None:
        self.model = robot.model
        self.data = robot.model.createData()
        self.dt = dt
        self.stack = stack
        self.floating = robot.floating_base
        n = robot.nv
        self._fills: list[Callable[[Array], None]] = []
        rows = [[self._rows(t, robot) for t in level] for level in stack.levels]
        self._sizes = tuple(sum(r) for r in rows)
        # One buffer for all levels: the resolver reads it without concatenation.
        self._J = np.zeros((sum(self._sizes), n))
        self._b = np.zeros(sum(self._sizes))
        r0 = 0
        for level, level_rows in zip(stack.levels, rows):
            for t, m_t in zip(level, level_rows):
                J, b = self._J[r0 : r0 + m_t], self._b[r0 : r0 + m_t]
                self._fills.append(self._filler(t, robot, J, b))
                r0 += m_t

    def _rows(self, task: Task, robot: Robot) -> int:
        if isinstance(task, FrameTask):
            return 6
        if isinstance(task, PositionTask | ComTask):
            return 3
        if isinstance(task, PostureTask):
            return robot.nv - (6 if robot.floating_base else 0)
        raise TypeError(f"LeanTick does not handle {type(task).__name__}")

    def _filler(self, task: Task, robot: Robot, J: Array, b: Array) -> Callable[[Array], None]:
        model, data = self.model, self.data
        kp = float(task.kp)
        if isinstance(task, FrameTask):
            fid = robot.frame_id(task.frame)
            p_d, R_d = task.target_position.copy(), task.target_rotation.copy()

            def fill_pose(q: Array) -> None:
                M = data.oMf[fid]
                b[:3] = kp * (p_d - M.translation)
                b[3:] = kp * pin.log3(R_d @ M.rotation.T)
                J[:] = pin.getFrameJacobian(model, data, fid, _LWA)

            return fill_pose
        if isinstance(task, PositionTask):
            fid = robot.frame_id(task.frame)
            p_t = task.target.copy()

            def fill_position(q: Array) -> None:
                b[:] = kp * (p_t - data.oMf[fid].translation)
                J[:] = pin.getFrameJacobian(model, data, fid, _LWA)[:3]

            return fill_position
        if isinstance(task, ComTask):
            c_t = task.target.copy()

            def fill_com(q: Array) -> None:
                J[:] = pin.jacobianCenterOfMass(model, data, True)
                b[:] = kp * (c_t - data.com[0])

            return fill_com
        assert isinstance(task, PostureTask)
        iv = 6 if robot.floating_base else 0
        J[:, iv:] = np.eye(robot.nv - iv)
        qd_full = task.target.size == robot.nq
        q_t = task.target.copy()
        iq = 7 if robot.floating_base else 0

        def fill_posture(q: Array) -> None:
            if qd_full:
                qd = q_t
            else:
                qd = q.copy()
                qd[iq:] = q_t
            b[:] = kp * pin.difference(model, q, qd)[iv:]

        return fill_posture

    def qdot(self, q: Array) -> Array:
        """Joint velocity for configuration q (one kinematics pass, fill, resolve)."""
        pin.computeJointJacobians(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)
        for fill in self._fills:
            fill(q)
        return resolve_velocity_stacked(self._J, self._b, self._sizes).qdot

    def step(self, q: Array) -> Array:
        """A full tick: the joint velocity at q, integrated for dt on the manifold."""
        return np.asarray(pin.integrate(self.model, q, self.qdot(q) * self.dt))

    def check(self, robot: Robot, q: Array) -> float:
        """Largest |qdot_lean - qdot_stack| at q (the Stack's own resolver)."""
        robot.update(q)
        ref = self.stack.velocity(robot).qdot
        return float(np.max(np.abs(self.qdot(q) - ref)))
