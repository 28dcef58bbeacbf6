"""Forward kinematics of a recorded motion for drawing: joint origins and link segments."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

Array = NDArray[np.float64]

#: Extras keys holding the actual and desired tool path (T, 3) [m], in order of preference.
ACTUAL_PATH_KEYS = ("path_actual",)
DESIRED_PATH_KEYS = ("path_desired",)

#: Below this spread [m] of every joint origin along z, an arm is drawn as planar (x-y).
PLANAR_TOL = 1e-9


@dataclass(frozen=True)
class Skeleton:
    """Points of the kinematic tree over time and the segments joining them.

    Attributes:
        points: (T, P, 3) positions [m]: the world origin, every joint origin, then the tips
            (operational frames on leaf joints).
        segments: pairs of point indices, parent first.
    """

    points: Array
    segments: list[tuple[int, int]]

    @property
    def planar(self) -> bool:
        """Whether every point stays in one plane z = const (a planar arm in x-y)."""
        z = self.points[..., 2]
        return bool(np.ptp(z) < PLANAR_TOL) if z.size else False


def _tips(model: pin.Model) -> list[tuple[int, int]]:
    """(frame id, parent joint) of one operational frame per leaf joint, the farthest one."""
    has_child = {int(p) for p in model.parents[1:]}
    best: dict[int, tuple[float, int]] = {}
    for fid, f in enumerate(model.frames):
        j = int(f.parentJoint)
        if f.type != pin.FrameType.OP_FRAME or j == 0 or j in has_child:
            continue
        d = float(np.linalg.norm(f.placement.translation))
        if d > best.get(j, (-1.0, 0))[0]:
            best[j] = (d, fid)
    return [(fid, j) for j, (_, fid) in sorted(best.items())]


def skeleton(model: pin.Model, qs: Array) -> Skeleton:
    """Joint origins and tips for every configuration in ``qs`` (T, nq)."""
    data = model.createData()
    tips = _tips(model)
    n_pts = model.njoints + len(tips)
    pts = np.zeros((len(qs), n_pts, 3))
    for i, q in enumerate(qs):
        pin.forwardKinematics(model, data, q)
        for j in range(1, model.njoints):
            pts[i, j] = data.oMi[j].translation
        if tips:
            pin.updateFramePlacements(model, data)
            for k, (fid, _) in enumerate(tips):
                pts[i, model.njoints + k] = data.oMf[fid].translation
    segs = [(int(model.parents[j]), j) for j in range(1, model.njoints)]
    segs += [(j, model.njoints + k) for k, (_, j) in enumerate(tips)]
    return Skeleton(pts, segs)


def extras_path(extras: dict[str, Array], keys: tuple[str, ...]) -> Array | None:
    """The first (T, 3) series among ``keys`` in a trajectory's extras, or None."""
    for k in keys:
        a = extras.get(k)
        if a is not None and np.asarray(a).ndim == 2 and np.asarray(a).shape[1] >= 2:
            return np.asarray(a, dtype=float)
    return None
