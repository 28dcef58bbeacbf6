r"""Bounds on the output of any task instead of a target: boxes, cones, support polygons.

A bound task keeps a task's output :math:`y(q) \in \mathbb{R}^m` inside
:math:`[y_{lo}, y_{hi}]` (per row; ``-inf``/``inf`` for an open side) rather than driving it to
a point. The output of a wrapped :class:`~taskprio.tasks.base.Task` is its negated error,
:math:`y = -e = x \ominus x_d` (the task's value measured from its target, in the task's rows,
axes and units), so that :math:`\dot y = J v`. A task whose target is the origin (the default
of :class:`~taskprio.tasks.PositionTask`, :class:`~taskprio.tasks.ComTask` and
:class:`~taskprio.tasks.JointTask`) has :math:`y = x`: a frame position [m] in the task axes,
the CoM [m] in the world, a joint value [rad]. J, the drift and the output are the task's
own: for an orientation (the SO(3) log) :math:`\dot y = J v` holds at the target and to first
order near it.

**Velocity level** (x = v, the rows given by :meth:`Bounded.bounds`): the first-order
approach of the bound at rate :math:`\gamma` [1/s] (the ``gain``),

.. math:: \gamma (y_{lo} - y) \le J v \le \gamma (y_{hi} - y).

Inside the bounds each side allows any motion away from it and an approach at most at
:math:`\gamma` times the remaining distance [units of y per s]: with the distance
:math:`s = y_{hi} - y \ge 0`, :math:`\dot s \ge -\gamma s`, so :math:`s(t) \ge s(0)
e^{-\gamma t} \ge 0` (the same law as the velocity damper of Faverjon and Tournassoud 1987
and the position limits of Kanoun 2012). Outside, the row asks to return at that rate. A
control period dt gives one Euler step :math:`y + \dot y\,dt`; the rate used is
:math:`\min(\gamma, 1/dt)`, so one step never carries y past the bound (exactly so for an
output linear in q, to first order otherwise).

**Acceleration level** (x = :math:`\dot v`, :meth:`Bounded.acceleration_bounds`): the PD
analogue, critically damped at the same rate (:math:`k_p = \gamma^2`, :math:`k_d = 2\gamma`),
with :math:`\ddot y = J \dot v + \dot J v`:

.. math:: k_p (y_{lo} - y) - k_d \dot y - \dot J v \le J \dot v
          \le k_p (y_{hi} - y) - k_d \dot y - \dot J v,

so the distance obeys :math:`\ddot s + k_d \dot s + k_p s \ge 0` [units of y per s^2]:
its solution with equality, :math:`s(t) = (s_0 + (\dot s_0 + \gamma s_0) t) e^{-\gamma t}`,
never crosses zero from :math:`s_0 \ge 0` unless the bound is approached faster than
:math:`\gamma s_0` already.

Two bound tasks built on it:

- :class:`OrientationCone`: a body axis :math:`a = R a_b` within the cone of half-angle
  :math:`\alpha` around a world axis c, the one row :math:`y = c^T R a_b = \cos\theta \ge
  \cos\alpha` with its exact Jacobian :math:`\dot y = (a \times c)^T \omega`,
  :math:`\omega = J_\omega v` (world axes; the row vanishes on the axis, :math:`\theta = 0`,
  where no motion can leave the cone to first order, and at :math:`\theta = \pi`).
- :class:`SupportPolygonCoM`: the ground projection :math:`c_{xy}` of the centre of mass
  inside a convex polygon of world vertices :math:`p_i` (x, y) [m], one row per edge:
  :math:`n_i^T c_{xy} \le n_i^T p_i - \text{margin}` with :math:`n_i` the edge's outward unit
  normal. The caller computes the polygon (e.g.
  :func:`taskprio.control.wholebody.support_polygon`) and updates it with
  :meth:`SupportPolygonCoM.set_polygon`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_vector, positive
from taskprio.errors import TaskprioError
from taskprio.robot import Robot
from taskprio.tasks.base import Task

Array = NDArray[np.float64]

#: Default approach rate of a bound [1/s] (the default ``kp`` of a task): a bound 10 cm
#: away may be approached at 1 m/s, 1 cm away at 0.1 m/s.
DEFAULT_BOUND_GAIN = 10.0

#: Smallest length of a given axis (before normalising) and of a polygon edge [m]; shorter
#: ones have no direction.
MIN_LENGTH = 1e-9


def _side(value: ArrayLike | None, default: float, what: str) -> Array:
    """One side of the bounds: a 0-d or 1-d float array (None: ``default``, open)."""
    if value is None:
        return np.array(default)
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise TaskprioError(f"{what} must be a number or a real vector: {e}") from e
    if a.ndim > 1:
        raise TaskprioError(f"{what} must be a number or a 1-D array, got shape {a.shape}")
    bad = np.flatnonzero(np.isnan(a.reshape(-1)))
    if bad.size:
        raise TaskprioError(f"{what}[{bad[0]}] is NaN (use -inf/inf, or None, for no bound)")
    return a


class Bounded:
    r"""Bounds :math:`y_{lo} \le y \le y_{hi}` on a task's output (see the module docstring).

    A stack level may hold it beside tasks and other bound tasks; the stack then resolves
    through :func:`taskprio.hierarchy.resolve_hqp`.

    Args:
        task: the task whose output :math:`y = -e` is bounded (its gains, weight, target
            velocity and feed-forward are not used; its target is the origin of y).
        lower: :math:`y_{lo}`, a number for every row or one per row (``-inf`` or None: no
            lower bound).
        upper: :math:`y_{hi}` (``inf`` or None: no upper bound).
        gain: :math:`\gamma` [1/s] > 0, the approach rate; a number or one per row.
        name: name used in messages (default: the task's).

    Raises:
        TaskprioError: not a task, a set-based task, NaN bounds, a lower above an upper
            bound, a gain that is not finite and > 0.
    """

    def __init__(
        self,
        task: Task,
        *,
        lower: ArrayLike | None = None,
        upper: ArrayLike | None = None,
        gain: ArrayLike = DEFAULT_BOUND_GAIN,
        name: str | None = None,
    ) -> None:
        if not isinstance(task, Task):
            raise TaskprioError(f"Bounded wraps a Task, got {type(task).__name__}")
        if task.set_based:
            raise TaskprioError(
                f"task {task.name!r} is set-based: it already is a bound (give its rows as "
                "bounds with taskprio.tasks.JointPositionLimits instead)"
            )
        self.task = task
        self.name = task.name if name is None else str(name)
        self.lower = _side(lower, -np.inf, f"bound {self.name!r} lower")
        self.upper = _side(upper, np.inf, f"bound {self.name!r} upper")
        g = np.array(gain, dtype=np.float64)
        if g.ndim > 1 or not np.all(np.isfinite(g)) or np.any(g <= 0.0):
            raise TaskprioError(f"bound {self.name!r}: gain must be finite and > 0, got {gain!r}")
        self.gain = g
        sizes = {a.size for a in (self.lower, self.upper, g) if a.ndim == 1}
        if len(sizes) > 1:
            raise TaskprioError(
                f"bound {self.name!r}: lower, upper and gain have {sorted(sizes)} entries"
            )
        self._sides(sizes.pop() if sizes else 1)  # lower <= upper, checked now

    def __repr__(self) -> str:
        return f"Bounded({self.task!r}, lower={self.lower}, upper={self.upper})"

    def _sides(self, m: int) -> tuple[Array, Array, Array]:
        """(lower, upper, gain) broadcast to m rows, checked."""
        out = []
        for what, a in (("lower", self.lower), ("upper", self.upper), ("gain", self.gain)):
            if a.ndim == 1 and a.shape != (m,):
                raise TaskprioError(
                    f"bound {self.name!r}: {what} has {a.size} entries, the task has {m} rows"
                )
            out.append(np.broadcast_to(a, (m,)))
        lo, hi, g = out
        bad = np.flatnonzero((lo > hi) | (lo == np.inf) | (hi == -np.inf))
        if bad.size:
            i = int(bad[0])
            raise TaskprioError(
                f"bound {self.name!r} row {i}: lower = {lo[i]} above upper = {hi[i]}"
                if lo[i] > hi[i]
                else f"bound {self.name!r} row {i}: lower +inf or upper -inf"
            )
        return lo, hi, g

    def update_reference(self, t: float) -> None:
        """Sample the wrapped task's followed reference at time t [s]: the origin of y moves."""
        self.task.update_reference(t)

    def check(self, robot: Robot) -> None:
        """Raise if the wrapped task names a frame or joint the robot lacks."""
        check = getattr(self.task, "check", None)
        if check is not None:
            check(robot)

    def output(self, robot: Robot) -> Array:
        """The bounded output :math:`y = -e` at the robot's cached state, shape (m,)."""
        e, _, _ = self.task.compute(robot)
        return np.asarray(-e, dtype=np.float64)

    def bounds(self, robot: Robot, *, dt: float) -> tuple[Array, Array, Array]:
        r"""Velocity rows :math:`\gamma' (y_{lo} - y) \le J v \le \gamma' (y_{hi} - y)`.

        Args:
            robot: the robot at its cached state.
            dt: the control period [s] (> 0); :math:`\gamma' = \min(\gamma, 1/dt)`.

        Returns:
            (J (m, nv), lower (m,), upper (m,)) [units of y per s]; open sides stay infinite.
        """
        step = positive(dt, "dt")
        e, J, _ = self.task.compute(robot)
        lo, hi, g = self._sides(e.shape[0])
        rate = np.minimum(g, 1.0 / step)
        # y = -e: lo - y = lo + e
        return np.array(J, dtype=np.float64), rate * (lo + e), rate * (hi + e)

    def acceleration_bounds(self, robot: Robot, *, dt: float) -> tuple[Array, Array, Array]:
        r"""Acceleration rows on x = :math:`\dot v` (the PD analogue, module docstring).

        :math:`k_p (y_{lo} - y) - k_d J v - \dot J v \le J \dot v \le k_p (y_{hi} - y) - k_d J v
        - \dot J v` with :math:`k_p = \gamma^2`, :math:`k_d = 2\gamma` at the cached (q, v).

        Args:
            robot: the robot at its cached (q, v).
            dt: the control period [s] (> 0), checked only.

        Returns:
            (J (m, nv), lower (m,), upper (m,)) [units of y per s^2].
        """
        positive(dt, "dt")
        e, J, drift = self.task.compute(robot)
        lo, hi, g = self._sides(e.shape[0])
        J = np.array(J, dtype=np.float64)
        common = -2.0 * g * (J @ robot.v) - drift
        kp = g * g
        return J, kp * (lo + e) + common, kp * (hi + e) + common


class _AxisCosine(Task):
    r"""The output :math:`y = c^T R a_b` (one row) of :class:`OrientationCone`: e = -y."""

    def __init__(self, name: str, frame: str, body_axis: Array, world_axis: Array) -> None:
        super().__init__(name)
        self.frame = frame
        self.body_axis = body_axis
        self.world_axis = world_axis

    def _set_value(self, target: ArrayLike) -> None:
        raise TaskprioError(f"{self.name!r} is a bound: it has no target")

    def compute(self, robot: Robot) -> tuple[Array, Array, Array]:
        r"""(:math:`-\cos\theta`, J (1, nv), drift (1,)): the output's rows with e = -y."""
        R = robot.frame_rotation(self.frame)
        a = R @ self.body_axis
        c = self.world_axis
        Jw = robot.frame_jacobian(self.frame)[3:]
        g = np.cross(a, c)
        w = Jw @ robot.v
        # d/dt (a x c)^T w = ((w x a) x c)^T w + (a x c)^T wdot, wdot = Jw vdot + (Jdot v)_w
        drift = float(np.cross(np.cross(w, a), c) @ w + g @ robot.frame_drift(self.frame)[3:])
        return np.array([-(c @ a)]), (g @ Jw).reshape(1, -1), np.array([drift])

    def check(self, robot: Robot) -> None:
        """Raise if the frame is unknown."""
        robot.frame_id(self.frame)


def _unit(value: ArrayLike, what: str) -> Array:
    a = as_vector(value, what, size=3)
    size = float(np.linalg.norm(a))
    if size < MIN_LENGTH:
        raise TaskprioError(f"{what} must be a nonzero 3-vector, got {a}")
    return np.asarray(a / size, dtype=np.float64)


class OrientationCone(Bounded):
    r"""A body axis within a cone around a world axis: :math:`\cos\theta \ge \cos\alpha`.

    :math:`\theta` is the angle between :math:`a = R a_b` (the frame's axis ``axis``, in
    world coordinates) and the world axis ``world_axis`` (module docstring).

    Args:
        frame: the frame whose axis is kept in the cone.
        axis: :math:`a_b`, the axis in the frame's own coordinates (normalised).
        half_angle: :math:`\alpha` [rad], in (0, pi).
        world_axis: c, the cone's axis in the world (normalised); default +z.
        gain: approach rate [1/s] (see :class:`Bounded`).
        name: name in messages (default ``cone_<frame>``).
    """

    def __init__(
        self,
        frame: str,
        axis: ArrayLike,
        half_angle: float,
        *,
        world_axis: ArrayLike = (0.0, 0.0, 1.0),
        gain: ArrayLike = DEFAULT_BOUND_GAIN,
        name: str | None = None,
    ) -> None:
        label = f"cone_{frame}" if name is None else name
        alpha = positive(half_angle, f"cone {label!r} half_angle")
        if alpha >= np.pi:
            raise TaskprioError(f"cone {label!r} half_angle must be below pi, got {half_angle!r}")
        self.half_angle = alpha
        inner = _AxisCosine(
            label, frame, _unit(axis, f"cone {label!r} axis"), _unit(world_axis, "world_axis")
        )
        super().__init__(inner, lower=float(np.cos(alpha)), gain=gain, name=label)

    def angle(self, robot: Robot) -> float:
        r""":math:`\theta` [rad] at the cached state (from the output, clipped to [-1, 1])."""
        return float(np.arccos(np.clip(self.output(robot)[0], -1.0, 1.0)))


def polygon_halfplanes(polygon: ArrayLike, margin: float = 0.0) -> tuple[Array, Array]:
    r"""Outward unit normals N (k, 2) and offsets b (k,) with the polygon = {p : N p <= b}.

    Args:
        polygon: the vertices (k >= 3, 2) [m] of a convex polygon in order (either sense);
            a (k, 3) array has its z dropped.
        margin: distance [m] >= 0 the edges are moved inward (b_i - margin).

    Raises:
        TaskprioError: fewer than 3 vertices, NaN/inf, a repeated vertex, a polygon that is
            not convex (or not simple) or of no area, a margin that empties it.
    """
    try:
        P = np.array(polygon, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise TaskprioError(f"polygon must be a (k, 2) array of vertices: {e}") from e
    if P.ndim != 2 or P.shape[0] < 3 or P.shape[1] not in (2, 3):
        raise TaskprioError(f"polygon must be a (k >= 3, 2) array of vertices, got {P.shape}")
    P = P[:, :2]
    if not np.all(np.isfinite(P)):
        raise TaskprioError("polygon vertices must be finite")
    edges = np.roll(P, -1, axis=0) - P
    lengths = np.linalg.norm(edges, axis=1)
    short = np.flatnonzero(lengths < MIN_LENGTH)
    if short.size:
        raise TaskprioError(f"polygon vertices {short[0]} and the next one coincide")
    after = np.roll(edges, -1, axis=0)
    cross = edges[:, 0] * after[:, 1] - edges[:, 1] * after[:, 0]
    area = 0.5 * float(np.sum(P[:, 0] * np.roll(P[:, 1], -1) - np.roll(P[:, 0], -1) * P[:, 1]))
    sense = float(np.sign(area))
    # A convex simple polygon turns one way only, by one full turn in all (a star turns more).
    turning = float(np.sum(np.arctan2(cross, np.sum(edges * after, axis=1))))
    if (
        sense == 0.0
        or np.any(cross * sense < -(MIN_LENGTH**2))
        or abs(turning - sense * 2.0 * np.pi) > 1e-6
    ):
        raise TaskprioError("polygon must be convex and simple, with its vertices in order")
    u = edges / lengths[:, None]
    # outward normal: the edge direction turned by -90 degrees for a counter-clockwise polygon
    N = sense * np.column_stack([u[:, 1], -u[:, 0]])
    m = positive(margin, "margin", allow_zero=True)
    b = np.einsum("ij,ij->i", N, P) - m
    inside = np.mean(P, axis=0)
    if np.any(N @ inside >= b):
        raise TaskprioError(f"margin {margin!r} m leaves nothing of the polygon")
    return np.asarray(N, dtype=np.float64), np.asarray(b, dtype=np.float64)


class _EdgeProjections(Task):
    r"""The output :math:`y = N c_{xy}` (one row per edge) of :class:`SupportPolygonCoM`."""

    def __init__(self, name: str) -> None:
        super().__init__(name)
        self.normals = np.zeros((0, 2))

    def _set_value(self, target: ArrayLike) -> None:
        raise TaskprioError(f"{self.name!r} is a bound: it has no target")

    def compute(self, robot: Robot) -> tuple[Array, Array, Array]:
        """(-N c_xy, N J_com,xy, N (Jdot_com v)_xy)."""
        N = self.normals
        return -(N @ robot.com[:2]), N @ robot.com_jacobian[:2], N @ robot.com_drift[:2]


class SupportPolygonCoM(Bounded):
    r"""CoM ground projection inside a convex polygon: :math:`N c_{xy} \le b` (one row per edge).

    Args:
        polygon: (k, 2) world vertices [m] of the convex support polygon, in order.
        margin: distance [m] >= 0 kept from every edge.
        gain: approach rate [1/s] (see :class:`Bounded`).
        name: name in messages.

    Attributes:
        normals: outward unit normals (k, 2) of the edges, world x-y.
        offsets: b (k,) [m], the edges moved in by the margin.
    """

    def __init__(
        self,
        polygon: ArrayLike,
        *,
        margin: float = 0.0,
        gain: ArrayLike = DEFAULT_BOUND_GAIN,
        name: str = "support_polygon",
    ) -> None:
        super().__init__(_EdgeProjections(name), gain=gain, name=name)
        self.margin = positive(margin, "margin", allow_zero=True)
        self.set_polygon(polygon)

    @property
    def normals(self) -> Array:
        """Outward unit normals of the edges (k, 2) (a copy)."""
        return np.array(self.task.normals)  # type: ignore[attr-defined]

    @property
    def offsets(self) -> Array:
        """Edge offsets b (k,) [m] (a copy)."""
        return np.array(self.upper)

    def set_polygon(self, polygon: ArrayLike, *, margin: float | None = None) -> None:
        """Replace the polygon (its vertex count may change); ``margin`` defaults to the last."""
        if margin is not None:
            self.margin = positive(margin, "margin", allow_zero=True)
        N, b = polygon_halfplanes(polygon, self.margin)
        self.task.normals = N  # type: ignore[attr-defined]
        self.upper = b

    def distances(self, robot: Robot) -> Array:
        """Signed distance [m] of the CoM projection inside each (moved) edge, b - N c_xy."""
        return np.asarray(self.upper - self.output(robot), dtype=np.float64)
