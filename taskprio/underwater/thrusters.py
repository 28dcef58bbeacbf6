r"""Thrusters attached to links and the configuration-dependent thruster map B(q).

Thruster j sits on the robot frame ``frame`` at :math:`r_j`, pushes along the unit
:math:`e_j` (both in that frame) with thrust :math:`u_j \in [u_{min}, u_{max}]` [N]. Its
wrench in the frame is :math:`t_j u_j`, :math:`t_j = [e_j; r_j \times e_j]`, and its
generalized force :math:`J_{k(j)}(q)^T t_j u_j` with the frame's LOCAL Jacobian, so

.. math:: \tau_{ctrl} = [0_6; \tau_J] + B(q) u, \qquad
          B(q) = [J_{k(1)}^T t_1, \dots, J_{k(p)}^T t_p]

depends on the joint angles when thrusters sit on the links of an arm or a snake.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_matrix, as_vector
from taskprio.errors import TaskprioError

__all__ = ["Thruster", "thrusters_from_matrix"]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Thruster:
    """One thruster.

    Attributes:
        frame: robot frame it is mounted on.
        position: :math:`r_j` in the frame [m].
        direction: thrust direction :math:`e_j` in the frame (normalised on construction).
        min_thrust: lower thrust limit [N] (negative: reverse thrust).
        max_thrust: upper thrust limit [N].
        name: label.
    """

    frame: str
    position: Array = field(default_factory=lambda: np.zeros(3))
    direction: Array = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))
    min_thrust: float = -40.0
    max_thrust: float = 40.0
    name: str = ""

    def __post_init__(self) -> None:
        r = as_vector(self.position, "position", size=3).copy()
        e = as_vector(self.direction, "direction", size=3).copy()
        n = float(np.linalg.norm(e))
        if n < 1e-12:
            raise TaskprioError("thruster direction must be a nonzero vector")
        e /= n
        if not self.min_thrust <= self.max_thrust:
            raise TaskprioError(
                "thruster limits must satisfy min <= max, got "
                f"[{self.min_thrust}, {self.max_thrust}]"
            )
        r.flags.writeable = False
        e.flags.writeable = False
        object.__setattr__(self, "position", r)
        object.__setattr__(self, "direction", e)
        object.__setattr__(self, "min_thrust", float(self.min_thrust))
        object.__setattr__(self, "max_thrust", float(self.max_thrust))

    @property
    def wrench(self) -> Array:
        r"""Unit-thrust wrench :math:`t_j = [e_j; r_j \times e_j]` in the frame, shape (6,)."""
        return np.concatenate([self.direction, np.cross(self.position, self.direction)])


def thrusters_from_matrix(
    frame: str,
    matrix: ArrayLike,
    *,
    min_thrust: float | Sequence[float] = -40.0,
    max_thrust: float | Sequence[float] = 40.0,
    names: Sequence[str] | None = None,
) -> list[Thruster]:
    r"""Thrusters on one frame from a 6 x p thruster configuration matrix [e_j; r_j x e_j].

    A column gives e_j (its force part, normalised) and the moment :math:`m_j`; the mounting
    point returned is the one nearest the origin on the line of action,
    :math:`r_j = e_j \times m_j` (any point on that line gives the same wrench).

    Raises:
        TaskprioError: a column whose moment is not orthogonal to its force (not a pure
            thrust) or has a zero force.
    """
    t = as_matrix(matrix, "matrix")
    if t.shape[0] != 6:
        raise TaskprioError(f"thruster matrix must have 6 rows, got shape {t.shape}")
    p = t.shape[1]
    lo = np.broadcast_to(np.asarray(min_thrust, float), (p,))
    hi = np.broadcast_to(np.asarray(max_thrust, float), (p,))
    out = []
    for j in range(p):
        f, m = t[:3, j], t[3:, j]
        n = float(np.linalg.norm(f))
        if n < 1e-12:
            raise TaskprioError(f"thruster column {j} has no force part")
        e = f / n
        m = m / n
        if abs(float(e @ m)) > 1e-2 * max(float(np.linalg.norm(m)), 1.0):
            raise TaskprioError(f"thruster column {j}: moment not orthogonal to the force")
        label = names[j] if names is not None else f"T{j + 1}"
        out.append(Thruster(frame, np.cross(e, m), e, float(lo[j]), float(hi[j]), label))
    return out
