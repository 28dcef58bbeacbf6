r"""Criterion task for the lowest level: gradient projection (Hanafusa 1981, Nakamura 1987).

The level is :math:`I \dot q = k \nabla p(q)` over the joints after the base: resolved
through what remains of the null space it gives
:math:`\dot q = \dots + N (k \nabla p - \dot q_{prev})`, i.e. the classical
:math:`N k \nabla p` of gradient projection (the higher-level solution has no component in the
null space). The error reported is the gradient itself (zero at a stationary point of p).

Criteria:

- ``"manipulability"`` of a frame: :math:`p = \sqrt{\det(J J^T)}` with J the frame's 6-row
  (or position-only, ``rows=3``) Jacobian; gradient by central differences on the manifold
  with a private Pinocchio data (the robot's cache is untouched).
- ``"joint_limits"``: distance from the mid-range, Liegeois (1977),
  :math:`p = -\frac{1}{2n}\sum_i \left(\frac{q_i - \bar q_i}{q_{max,i} - q_{min,i}}\right)^2`,
  gradient in closed form.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import positive
from taskprio.errors import TaskprioError
from taskprio.robot import Robot
from taskprio.tasks.base import Task, TaskTerms

Array = NDArray[np.float64]

CRITERIA = ("manipulability", "joint_limits")

#: Step of the central differences of the manipulability gradient [rad]: balances truncation
#: (h^2 ~ 1e-10) against round-off (eps / h ~ 1e-11).
GRADIENT_STEP = 1e-5


def manipulability(J: Array) -> float:
    r"""Yoshikawa's measure :math:`\sqrt{\det(J J^T)}` (product of the singular values)."""
    return float(np.prod(np.linalg.svd(J, compute_uv=False)))


class CriterionTask(Task):
    """Gradient ascent of a criterion in the remaining null space; see the module docstring.

    Args:
        name: task name.
        criterion: ``"manipulability"`` or ``"joint_limits"``.
        gain: step k of the gradient ascent [1/s] (> 0).
        frame: the frame whose manipulability is maximised (manipulability only).
        rows: 6 (full twist) or 3 (position only) rows of the frame Jacobian.
    """

    def __init__(
        self,
        name: str,
        criterion: str,
        *,
        gain: float = 1.0,
        frame: str | None = None,
        rows: int = 6,
    ) -> None:
        super().__init__(name, kp=0.0)
        if criterion not in CRITERIA:
            raise TaskprioError(
                f"criterion {criterion!r} unknown; criteria are: {', '.join(CRITERIA)}"
            )
        if criterion == "manipulability" and frame is None:
            raise TaskprioError(f"task {name!r}: the manipulability criterion needs a frame")
        if rows not in (3, 6):
            raise TaskprioError(f"task {name!r}: rows must be 3 or 6, got {rows}")
        self.criterion = criterion
        self.gain = positive(gain, f"task {name!r} gain")
        self.frame = frame
        self.rows = rows
        self._data: pin.Data | None = None

    def _set_value(self, target: ArrayLike) -> None:
        raise TaskprioError(f"task {self.name!r}: a criterion has no target to set")

    def check(self, robot: Robot) -> None:
        """Raise if the frame is unknown."""
        if self.frame is not None:
            robot.frame_id(self.frame)

    def value(self, robot: Robot, q: Array | None = None) -> float:
        """The criterion p(q) at q (default: the robot's current configuration)."""
        qq = robot.q if q is None else q
        if self.criterion == "joint_limits":
            lo, hi, idx = self._limits(robot)
            r = (qq[idx] - 0.5 * (lo + hi)) / (hi - lo)
            return float(-0.5 * np.mean(r * r)) if idx.size else 0.0
        assert self.frame is not None
        if self._data is None:
            self._data = robot.model.createData()
        fid = robot.frame_id(self.frame)
        pin.computeJointJacobians(robot.model, self._data, qq)
        pin.updateFramePlacements(robot.model, self._data)
        J = pin.getFrameJacobian(robot.model, self._data, fid, pin.LOCAL_WORLD_ALIGNED)
        return manipulability(J[: self.rows])

    @staticmethod
    def _limits(robot: Robot) -> tuple[Array, Array, Array]:
        lo, hi = robot.position_limits
        start = 7 if robot.floating_base else 0
        idx = np.array(
            [i for i in range(start, robot.nq) if np.isfinite(lo[i]) and np.isfinite(hi[i])],
            dtype=int,
        )
        return lo[idx], hi[idx], idx

    def gradient(self, robot: Robot) -> Array:
        r"""Gradient of p in the tangent space, shape (nv,)."""
        if self.criterion == "joint_limits":
            lo, hi, idx = self._limits(robot)
            g = np.zeros(robot.nv)
            q = robot.q
            mid = 0.5 * (lo + hi)
            # q index -> v index for 1-DoF joints (identical on fixed-base revolute chains;
            # after a free flyer the joint part is shifted by one).
            shift = 1 if robot.floating_base else 0
            g[idx - shift] = -(q[idx] - mid) / ((hi - lo) ** 2 * max(idx.size, 1))
            return g
        q = robot.q.copy()
        g = np.zeros(robot.nv)
        for i in range(robot.nv):
            dv = np.zeros(robot.nv)
            dv[i] = GRADIENT_STEP
            plus = self.value(robot, pin.integrate(robot.model, q, dv))
            minus = self.value(robot, pin.integrate(robot.model, q, -dv))
            g[i] = (plus - minus) / (2 * GRADIENT_STEP)
        return g

    def compute(self, robot: Robot) -> tuple[Array, Array, Array]:
        """Return (criterion gradient, selection of the actuated velocities, zero drift)."""
        iv = 6 if robot.floating_base else 0
        grad = self.gradient(robot)[iv:]
        J = np.zeros((robot.nv - iv, robot.nv))
        J[:, iv:] = np.eye(robot.nv - iv)
        return grad, J, np.zeros(robot.nv - iv)

    def velocity_target(self, terms: TaskTerms) -> Array:
        r""":math:`k \nabla p` (the gradient, scaled by the gain)."""
        return self.gain * terms.error

    def acceleration_target(self, terms: TaskTerms, v: Array) -> Array:
        r""":math:`k \nabla p - K_d \dot q` on the joints: a damped gradient ascent."""
        return self.gain * terms.error - 2.0 * np.sqrt(self.gain) * (terms.jacobian @ v)
