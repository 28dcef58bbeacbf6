r"""Torque controllers: a stack at torque level, and operational-space control of a frame.

:class:`TorqueStackController` runs any :class:`taskprio.Stack` at torque level each tick:
:meth:`taskprio.Robot.update` with the measured (q, v), the tasks' references sampled at t,
then :meth:`taskprio.stack.Stack.torque`, i.e. the dynamically consistent hierarchy

.. math:: \tau = h(q, v) + \sum_k J_{k|p}^T F_k = M \ddot q^\star + h

(Khatib 2004, Sentis 2005): gravity and Coriolis forces are compensated through the model
(``compensation="full"``; ``"gravity"`` compensates g(q) only, the classical simplified OSC).

:class:`OperationalSpaceController` is the two-level case of Khatib (1987/2004): the pose
(or position) of a frame at the top, a joint posture in its dynamically consistent null space,

.. math:: \tau = J^T(\Lambda \ddot x^* + \mu + p) + N^T \Gamma_0 .

**Torque limits.** The torque sent is :math:`\mathrm{clip}(\tau, -\tau_{max}, \tau_{max})`
per joint. Saturation is never silent: every tick reports ``extras["tau_desired"]`` (the
unsaturated torque), ``extras["saturated"]`` (1.0 for each clipped joint) and
:attr:`TorqueStackController.saturated_ticks` counts the ticks with any clipping.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Literal

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_vector
from taskprio.errors import TaskprioError
from taskprio.hierarchy.velocity import InverseSpec
from taskprio.robot import Robot
from taskprio.sim.base import CommandKind, ControlOutput
from taskprio.stack import Stack
from taskprio.tasks import FrameTask, PositionTask, PostureTask

__all__ = ["OperationalSpaceController", "TorqueStackController"]

Array = NDArray[np.float64]
Compensation = Literal["full", "gravity"]
PoseReference = Callable[[float], tuple[ArrayLike, ArrayLike, ArrayLike]]

#: Compensation modes of :class:`TorqueStackController`.
COMPENSATIONS = ("full", "gravity")


def _limits(robot: Robot, torque_limits: ArrayLike | str | None) -> Array:
    if torque_limits is None:
        return np.full(robot.nv, np.inf)
    if isinstance(torque_limits, str):
        if torque_limits != "model":
            raise TaskprioError(
                f"torque_limits {torque_limits!r} unknown: use 'model', None or an array"
            )
        return robot.torque_limits.copy()
    lim = np.broadcast_to(np.asarray(torque_limits, dtype=float), (robot.nv,)).copy()
    if np.any(np.isnan(lim)) or np.any(lim <= 0):
        raise TaskprioError(f"torque_limits must be > 0 (inf for none), got {torque_limits!r}")
    return lim


class TorqueStackController:
    """A :class:`taskprio.Stack` resolved at torque level, with torque limits.

    Args:
        robot: the controller's model (updated in place every tick).
        stack: the priority levels (references followed through ``Task.follow``).
        torque_limits: ``"model"`` (the robot's effort limits, default), None (no limits) or
            an array/scalar of limits [N m, N].
        compensation: ``"full"`` (h = C v + g, default) or ``"gravity"`` (g only).
        dt: the control period [s], passed to every solve; required when the stack holds
            bound tasks (e.g. :class:`~taskprio.tasks.JointPositionLimits`,
            :class:`~taskprio.tasks.TorqueLimits`).

    Raises:
        TaskprioError: an unknown ``compensation``, bad limits, a bad ``dt`` or none for a
            stack with bound tasks.
    """

    command_kind: CommandKind = "torque"

    def __init__(
        self,
        robot: Robot,
        stack: Stack,
        *,
        torque_limits: ArrayLike | str | None = "model",
        compensation: Compensation = "full",
        dt: float | None = None,
    ) -> None:
        if compensation not in COMPENSATIONS:
            raise TaskprioError(
                f"compensation {compensation!r} unknown; modes are: {', '.join(COMPENSATIONS)}"
            )
        stack.check(robot)
        self.dt = stack.check_period(dt, type(self).__name__)
        self.robot = robot
        self.stack = stack
        self.compensation = compensation
        self.limits = _limits(robot, torque_limits)
        self.level_names = stack.level_names
        self.saturated_ticks = 0

    def _extras(self) -> dict[str, Array]:
        return {}

    def __call__(self, t: float, q: Array, v: Array) -> ControlOutput:
        """Torque command for the measured state at time t [s]."""
        robot = self.robot
        robot.update(q, v)
        self.stack.update_references(t)
        res = self.stack.torque(robot, dt=self.dt)
        tau = res.tau
        if self.compensation == "gravity":
            # The hierarchy compensated h; keep only its gravity part.
            tau = tau - (robot.nonlinear_effects - robot.gravity)
        sent = np.clip(tau, -self.limits, self.limits)
        clipped = sent != tau
        if clipped.any():
            self.saturated_ticks += 1
        extras = {"tau_desired": tau.copy(), "saturated": clipped.astype(float)}
        extras.update(self._extras())
        return ControlOutput(
            command=sent,
            level_error=res.error_norms,
            sigma_min=res.sigma_mins,
            damping=res.dampings,
            extras=extras,
        )


class OperationalSpaceController(TorqueStackController):
    r"""Operational-space control of a frame with a posture in the null space (Khatib 1987).

    Level 1: the frame's pose (:class:`~taskprio.tasks.FrameTask`, 6 rows [linear; angular],
    world-aligned) or position only; level 2: the joint posture
    (:class:`~taskprio.tasks.PostureTask`) acting through the dynamically consistent null
    space. Gravity and Coriolis forces are compensated through the model.

    Args:
        robot: the robot.
        frame: controlled frame.
        reference: ``reference(t) -> (target, velocity, acceleration)``: a ``pin.SE3`` (or
            4 x 4 matrix) and 6-vector twist/acceleration [m/s, rad/s; m/s^2, rad/s^2] for a
            pose, or 3-vectors [m, m/s, m/s^2] with ``position_only``. None holds the
            frame's current pose at the first tick.
        posture: desired configuration (nq); default the configuration of the first tick.
        kp, kd: frame-task gains [1/s^2, 1/s] (kd default critical, 2 sqrt(kp)).
        posture_kp, posture_kd: posture gains.
        position_only: control the frame position only (3 rows).
        torque_limits, compensation: as for :class:`TorqueStackController`.
        inverse: inverse policy, one for both levels or a pair (see
            :func:`taskprio.hierarchy.torque.resolve_torque`).

    Extras recorded per tick: ``frame_position`` and ``frame_target`` (3,) [m] in the world,
    besides ``tau_desired`` and ``saturated``.
    """

    def __init__(
        self,
        robot: Robot,
        frame: str,
        reference: PoseReference | None = None,
        *,
        posture: ArrayLike | None = None,
        kp: float = 100.0,
        kd: float | None = None,
        posture_kp: float = 25.0,
        posture_kd: float | None = None,
        position_only: bool = False,
        torque_limits: ArrayLike | str | None = "model",
        compensation: Compensation = "full",
        inverse: InverseSpec | Sequence[InverseSpec] = "pinv",
    ) -> None:
        robot.frame_id(frame)
        self.frame = frame
        self._hold = reference is None
        self._posture_given = posture is not None
        # Critical damping by default, as the tasks' own default.
        kd_ = 2.0 * float(np.sqrt(kp)) if kd is None else float(kd)
        pkd_ = 2.0 * float(np.sqrt(posture_kp)) if posture_kd is None else float(posture_kd)
        task: FrameTask | PositionTask
        if position_only:
            task = PositionTask("frame", frame, robot.frame_position(frame), kp=kp, kd=kd_)
        else:
            task = FrameTask("frame", frame, robot.frame_transform(frame), kp=kp, kd=kd_)
        q_post = robot.neutral() if posture is None else robot.check_configuration(posture)
        self.posture = PostureTask("posture", q_post, kp=posture_kp, kd=pkd_)
        self.task = task
        if reference is not None:
            task.follow(reference)  # type: ignore[arg-type]
        stack = Stack([task, self.posture], inverse=inverse)
        super().__init__(robot, stack, torque_limits=torque_limits, compensation=compensation)
        self._started = False

    def _extras(self) -> dict[str, Array]:
        target = (
            self.task.target if isinstance(self.task, PositionTask) else self.task.target_position
        )
        return {
            "frame_position": self.robot.frame_position(self.frame),
            "frame_target": np.array(target, dtype=float),
        }

    def __call__(self, t: float, q: Array, v: Array) -> ControlOutput:
        """Torque command for the measured state at time t [s]."""
        if not self._started:
            self._started = True
            if self._hold or not self._posture_given:
                self.robot.update(q, v)
                if self._hold:
                    if isinstance(self.task, PositionTask):
                        self.task.set_target(self.robot.frame_position(self.frame))
                    else:
                        self.task.set_target(self.robot.frame_transform(self.frame))
                if not self._posture_given:
                    self.posture.set_target(as_vector(q, "q").copy())
        return super().__call__(t, q, v)


def constant_orientation_reference(
    position: Callable[[float], tuple[Array, Array, Array]], rotation: ArrayLike
) -> PoseReference:
    """A pose reference: a position trajectory with a fixed orientation (zero angular terms).

    Args:
        position: ``position(t) -> (p, pdot, pddot)`` in the world [m, m/s, m/s^2].
        rotation: the fixed world_R_frame (3 x 3).
    """
    R = np.array(rotation, dtype=float)

    def reference(t: float) -> tuple[ArrayLike, ArrayLike, ArrayLike]:
        p, pd, pdd = position(t)
        z = np.zeros(3)
        return pin.SE3(R, np.asarray(p)), np.concatenate([pd, z]), np.concatenate([pdd, z])

    return reference
