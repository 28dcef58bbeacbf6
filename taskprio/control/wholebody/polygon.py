"""Planar convex geometry of supports: convex hull and signed distance to a polygon [m]."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["convex_hull", "polygon_margin", "support_margin"]

Array = NDArray[np.float64]


def convex_hull(points: ArrayLike) -> Array:
    """Convex hull of 2-D points, counter-clockwise, shape (k, 2) (Andrew's monotone chain)."""
    # Python floats: a few points, for which NumPy's per-call cost dominates.
    pts = sorted(set(map(tuple, np.asarray(points, dtype=float).reshape(-1, 2).tolist())))
    if len(pts) <= 2:
        return np.array(pts, dtype=float).reshape(-1, 2)

    def cross(o: tuple[float, ...], a: tuple[float, ...], b: tuple[float, ...]) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple[float, ...]] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list[tuple[float, ...]] = []
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def support_margin(point: ArrayLike, polygon: ArrayLike) -> float:
    """Signed distance [m] of a 2-D point to a convex CCW polygon: > 0 inside, < 0 outside."""
    p = np.asarray(point, dtype=float)[:2]
    poly = np.asarray(polygon, dtype=float)
    if len(poly) < 3:
        return -math.inf
    return polygon_margin(float(p[0]), float(p[1]), poly.tolist())


def polygon_margin(px: float, py: float, polygon: list[list[float]]) -> float:
    """:func:`support_margin` on Python floats (a polygon of at least 3 vertices)."""
    margin = math.inf
    outside2 = 0.0  # the largest squared distance to an edge segment the point is outside of
    ax, ay = polygon[-1]
    for bx, by in polygon:
        ex, ey = bx - ax, by - ay
        length2 = ex * ex + ey * ey
        rx, ry = px - ax, py - ay
        # CCW: the interior is on the left of every edge.
        d = (ex * ry - ey * rx) / math.sqrt(length2)
        margin = min(margin, d)
        if d < 0:
            s = min(max((rx * ex + ry * ey) / length2, 0.0), 1.0)
            gx, gy = rx - s * ex, ry - s * ey
            outside2 = max(outside2, gx * gx + gy * gy)
        ax, ay = bx, by
    return margin if margin >= 0 else -math.sqrt(outside2)
