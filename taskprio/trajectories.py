r"""Reference trajectories for task targets: value, velocity and acceleration at time t.

Each trajectory is a callable ``traj(t) -> (x, xdot, xddot)`` with arrays of the
trajectory's dimension, twice differentiable so acceleration-level controllers get a
consistent feed-forward. Times in [s], positions in [m] (or the task's unit).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_matrix, as_vector, positive
from taskprio.errors import TaskprioError

Array = NDArray[np.float64]
Sample = tuple[Array, Array, Array]

__all__ = ["Circle", "Constant", "FigureEight", "Linear", "Waypoints", "cosine_blend"]


def cosine_blend(t: float, duration: float) -> tuple[float, float, float]:
    r"""Cosine time-law s(t) = (1 - cos(pi t / T)) / 2 on [0, T], clamped outside.

    Returns:
        (s, ds/dt, d2s/dt2).
    """
    if t <= 0.0:
        return 0.0, 0.0, 0.0
    if t >= duration:
        return 1.0, 0.0, 0.0
    w = math.pi / duration
    return 0.5 * (1 - math.cos(w * t)), 0.5 * w * math.sin(w * t), 0.5 * w * w * math.cos(w * t)


@dataclass(frozen=True)
class Constant:
    """A fixed target."""

    value: Array

    def __init__(self, value: ArrayLike) -> None:
        object.__setattr__(self, "value", as_vector(value, "value"))

    def __call__(self, t: float) -> Sample:
        """Return (value, zero velocity, zero acceleration) at any t [s]."""
        z = np.zeros_like(self.value)
        return self.value.copy(), z, z.copy()


@dataclass(frozen=True)
class Linear:
    """From ``start`` to ``end`` over ``duration`` seconds with a cosine time-law, then still."""

    start: Array
    end: Array
    duration: float
    t0: float = 0.0

    def __init__(self, start: ArrayLike, end: ArrayLike, duration: float, t0: float = 0.0) -> None:
        a = as_vector(start, "start")
        object.__setattr__(self, "start", a)
        object.__setattr__(self, "end", as_vector(end, "end", size=a.size))
        object.__setattr__(self, "duration", positive(duration, "duration"))
        object.__setattr__(self, "t0", float(t0))

    def __call__(self, t: float) -> Sample:
        """Return (position, velocity, acceleration) at t [s] on the cosine-blended segment."""
        s, ds, dds = cosine_blend(t - self.t0, self.duration)
        d = self.end - self.start
        return self.start + s * d, ds * d, dds * d


def _plane_axes(normal: ArrayLike) -> tuple[Array, Array]:
    n = as_vector(normal, "normal", size=3)
    norm = float(np.linalg.norm(n))
    if norm == 0.0:
        raise TaskprioError("normal must be a nonzero 3-vector")
    n = n / norm
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(n, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n, e1)


class _PlanarCurve:
    r"""A periodic curve :math:`c + a\,(f_1(\theta) e_1 + f_2(\theta) e_2)`.

    :math:`\theta = 2\pi t / T`, in the plane through c normal to ``normal``.
    """

    def __init__(
        self, center: ArrayLike, size: float, period: float, normal: ArrayLike, size_name: str
    ) -> None:
        self.center = as_vector(center, "center", size=3)
        self.size = positive(size, size_name)
        self.period = positive(period, "period")
        self.e1, self.e2 = _plane_axes(normal)

    @staticmethod
    def _shape(theta: float) -> tuple[float, float, float, float, float, float]:
        """(f1, f2, f1', f2', f1'', f2'') at theta."""
        raise NotImplementedError

    def __call__(self, t: float) -> Sample:
        w = 2 * math.pi / self.period
        f1, f2, d1, d2, dd1, dd2 = self._shape(w * t)
        a, e1, e2 = self.size, self.e1, self.e2
        return (
            self.center + a * (f1 * e1 + f2 * e2),
            a * w * (d1 * e1 + d2 * e2),
            a * w * w * (dd1 * e1 + dd2 * e2),
        )


class Circle(_PlanarCurve):
    r"""A circle :math:`c + r(\cos\omega t\, e_1 + \sin\omega t\, e_2)`.

    In the plane normal to ``normal``, starting at phase 0 (the point c + r e_1).

    Args:
        center: centre [m]. radius: radius [m]. period: time of one turn [s].
        normal: normal of the plane.
    """

    def __init__(
        self, center: ArrayLike, radius: float, period: float, normal: ArrayLike = (0, 0, 1)
    ) -> None:
        super().__init__(center, radius, period, normal, "radius")

    @property
    def radius(self) -> float:
        """Radius [m]."""
        return self.size

    @staticmethod
    def _shape(theta: float) -> tuple[float, float, float, float, float, float]:
        c, s = math.cos(theta), math.sin(theta)
        return c, s, -s, c, -c, -s


class FigureEight(_PlanarCurve):
    r"""A Gerono lemniscate :math:`c + a \sin\omega t\, e_1 + (a/2) \sin 2\omega t\, e_2`.

    Passing through the centre at t = 0.

    Args:
        center: centre [m]. size: half-width a [m]. period: time of one figure [s].
        normal: normal of the plane.
    """

    def __init__(
        self, center: ArrayLike, size: float, period: float, normal: ArrayLike = (1, 0, 0)
    ) -> None:
        super().__init__(center, size, period, normal, "size")

    @staticmethod
    def _shape(theta: float) -> tuple[float, float, float, float, float, float]:
        s1, c1 = math.sin(theta), math.cos(theta)
        s2, c2 = math.sin(2 * theta), math.cos(2 * theta)
        return s1, 0.5 * s2, c1, c2, -s1, -2 * s2


@dataclass(frozen=True)
class Waypoints:
    """Through ``points`` at ``times``, a cosine-blended segment between consecutive points.

    Zero velocity at every waypoint, holding the last point afterwards.
    """

    points: Array
    times: Array

    def __init__(self, points: ArrayLike, times: ArrayLike) -> None:
        p = as_matrix(points, "points")
        ts = as_vector(times, "times", size=p.shape[0])
        if p.shape[0] < 2:
            raise TaskprioError("points must hold at least two waypoints")
        if np.any(np.diff(ts) <= 0):
            raise TaskprioError("times must be strictly increasing")
        object.__setattr__(self, "points", p)
        object.__setattr__(self, "times", ts)

    def __call__(self, t: float) -> Sample:
        """Return (position, velocity, acceleration) at t [s] (held at the ends)."""
        ts, p = self.times, self.points
        if t <= ts[0]:
            z = np.zeros(p.shape[1])
            return p[0].copy(), z, z.copy()
        i = min(int(np.searchsorted(ts, t, side="right")) - 1, len(ts) - 2)
        s, ds, dds = cosine_blend(t - ts[i], float(ts[i + 1] - ts[i]))
        d = p[i + 1] - p[i]
        return p[i] + s * d, ds * d, dds * d
