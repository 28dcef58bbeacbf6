r"""Collision avoidance as velocity inequalities: the velocity damper of Faverjon and Tournassoud.

For a pair of bodies at distance d (coal's distance between their convex collision shapes,
placed by Pinocchio's ``GeometryModel``; meshes are replaced by their convex hulls), with
witness points :math:`p_1` on body 1 and :math:`p_2` on body 2 and the unit normal
:math:`n = (p_1 - p_2)/\|p_1 - p_2\|` (from body 2 to body 1), the distance changes at

.. math:: \dot d = n^T (J_{p_1} - J_{p_2})\, v

(:math:`J_p` the linear Jacobian of the body's material point at p, world axes), the
first-order rate of the distance between convex bodies. The velocity damper (Faverjon and
Tournassoud 1987; Kanoun, Lamiraux and Wieber 2011, Eq. 15) bounds it once the pair is closer
than the influence distance :math:`d_i`:

.. math:: \dot d \ge -\xi \frac{d - d_s}{d_i - d_s} \quad (d < d_i),

so the bodies approach at most at speed :math:`\xi` [m/s] at :math:`d_i`, ever slower, and
in continuous time never come closer than :math:`d_s`. Beyond :math:`d_i` the row stays with
``lower = -inf`` (always satisfied), so the number of rows never changes. For penetrating
shapes (d < 0) coal's normal gives n and the bound asks them to separate.

Pairs name robot bodies (a frame name: every collision geometry attached to it), collision
geometry objects by name, or static obstacles (:class:`Obstacle`: a sphere, box or capsule at
a pose in the world). Each pair of geometry objects gives one row.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_vector, positive
from taskprio.errors import TaskprioError, UnknownNameError
from taskprio.jit import njit
from taskprio.robot import Robot

Array = NDArray[np.float64]

#: Below this distance [m] the witness points are too close to give a direction: the normal
#: then comes from coal (contact or penetration).
NORMAL_FROM_POINTS_MIN = 1e-9

#: coal's GJK/EPA tolerance [m], an absolute duality-gap criterion (its default is 1e-6,
#: relative, started from the previous call's guess, which makes d depend on the call history
#: by ~1e-5 m): the distance, and so the bound, is exact to about this and the same for the
#: same configuration.
GJK_TOLERANCE = 1e-10

#: GJK iteration cap (coal's default, 128, can stop short at the tolerance above).
GJK_MAX_ITERATIONS = 1000

SHAPES = ("sphere", "box", "capsule")


@dataclass(frozen=True)
class Obstacle:
    r"""A static obstacle of primitive shape.

    Attributes:
        name: name used in collision pairs.
        shape: ``"sphere"`` (size = (radius,)), ``"box"`` (size = full side lengths
            (lx, ly, lz)) or ``"capsule"`` (size = (radius, length of the axis segment),
            axis along the obstacle's z).
        size: dimensions [m], all > 0.
        pose: world_T_obstacle, a ``pin.SE3`` or a (3,) position (identity rotation).
    """

    name: str
    shape: str
    size: tuple[float, ...]
    pose: pin.SE3 | ArrayLike

    def geometry(self) -> coal.ShapeBase:
        """The coal shape, checked."""
        expected = {"sphere": 1, "box": 3, "capsule": 2}
        if self.shape not in expected:
            raise UnknownNameError("obstacle shape", self.shape, SHAPES)
        size = [positive(s, f"obstacle {self.name!r} size") for s in self.size]
        if len(size) != expected[self.shape]:
            raise TaskprioError(
                f"obstacle {self.name!r}: a {self.shape} has {expected[self.shape]} sizes, "
                f"got {len(size)}"
            )
        if self.shape == "sphere":
            return coal.Sphere(size[0])
        if self.shape == "box":
            return coal.Box(*size)
        return coal.Capsule(size[0], size[1])

    def placement(self) -> pin.SE3:
        """world_T_obstacle as a ``pin.SE3``."""
        if isinstance(self.pose, pin.SE3):
            return pin.SE3(self.pose)
        p = as_vector(self.pose, f"obstacle {self.name!r} pose", size=3)
        return pin.SE3(np.eye(3), p)


@dataclass(frozen=True)
class PairState:
    """Distance data of one row at the last :meth:`CollisionAvoidance.bounds` call.

    Attributes:
        names: the two geometry objects.
        distance: signed distance [m] (negative when penetrating).
        point1: witness point on the first object, world frame [m].
        point2: witness point on the second object, world frame [m].
        normal: unit vector from the second object to the first, world frame.
    """

    names: tuple[str, str]
    distance: float
    point1: Array
    point2: Array
    normal: Array


class CollisionAvoidance:
    r"""Velocity-damper rows :math:`\dot d \ge -\xi (d - d_s)/(d_i - d_s)` for body pairs.

    Args:
        pairs: (a, b) name pairs; a name is an obstacle, a collision geometry object, or a
            robot frame (all collision geometry attached to that frame).
        d_safe: :math:`d_s` [m], the distance never to go below (>= 0).
        d_influence: :math:`d_i` [m] > d_safe, below which the row binds.
        gain: :math:`\xi` [m/s] > 0, the approach speed allowed at :math:`d_i`.
        obstacles: static :class:`Obstacle` objects the pairs may name.
        geometry_model: the robot's collision geometry; by default it is read from the
            robot's URDF (collision elements) at the first :meth:`bounds` call.
    """

    def __init__(
        self,
        pairs: Sequence[tuple[str, str]],
        d_safe: float,
        d_influence: float,
        gain: float,
        *,
        obstacles: Sequence[Obstacle] = (),
        geometry_model: pin.GeometryModel | None = None,
    ) -> None:
        self.pairs = [(str(a), str(b)) for a, b in pairs]
        if not self.pairs:
            raise TaskprioError("CollisionAvoidance needs at least one pair")
        self.d_safe = positive(d_safe, "d_safe", allow_zero=True)
        self.d_influence = positive(d_influence, "d_influence")
        if self.d_influence <= self.d_safe:
            raise TaskprioError(
                f"d_influence ({d_influence}) must be larger than d_safe ({d_safe})"
            )
        self.gain = positive(gain, "gain")
        self.obstacles = list(obstacles)
        names = [o.name for o in self.obstacles]
        if len(set(names)) != len(names):
            raise TaskprioError(f"obstacle names must be unique, got {names}")
        for o in self.obstacles:
            o.geometry()  # checks shape and size now, not at the first tick
            o.placement()
        self._given_model = geometry_model
        self._built: tuple[pin.Model, pin.GeometryModel, pin.GeometryData] | None = None
        self._row_data: _Rows | None = None
        #: (names, d, witness points (2 rows, 3), normals) of the last bounds() call.
        self._last: tuple[list[tuple[str, str]], Array, Array, Array] | None = None

    @property
    def states(self) -> list[PairState]:
        """Per row, the :class:`PairState` of the last :meth:`bounds` call (empty before one)."""
        if self._last is None:
            return []
        names, d, points, n = self._last
        m = d.shape[0]
        return [
            PairState(names[k], float(d[k]), points[k].copy(), points[m + k].copy(), n[k].copy())
            for k in range(m)
        ]

    # ------------------------------------------------------------------ geometry
    def geometry(self, robot: Robot) -> tuple[pin.GeometryModel, pin.GeometryData]:
        """The collision model with the obstacles and pairs (built once per robot model)."""
        built = self._built
        if built is not None and built[0] is robot.model:
            return built[1], built[2]
        gmodel = self._robot_geometry(robot)
        for o in self.obstacles:
            if gmodel.existGeometryName(o.name):
                raise TaskprioError(f"obstacle {o.name!r}: the robot has a geometry of that name")
            gmodel.addGeometryObject(pin.GeometryObject(o.name, 0, 0, o.placement(), o.geometry()))
        for a, b in self.pairs:
            for i in self._objects(robot, gmodel, a):
                for j in self._objects(robot, gmodel, b):
                    self._add_pair(gmodel, a, b, i, j)
        gdata = gmodel.createData()
        self._built = (robot.model, gmodel, gdata)
        return gmodel, gdata

    def _robot_geometry(self, robot: Robot) -> pin.GeometryModel:
        """The robot's collision geometry, meshes replaced by their convex hulls."""
        if self._given_model is not None:
            gmodel = self._given_model.copy()
        elif robot.urdf_path is None:
            raise TaskprioError(
                f"robot {robot.name!r} has no URDF: pass geometry_model= to CollisionAvoidance"
            )
        else:
            try:
                gmodel = pin.buildGeomFromUrdf(
                    robot.model,
                    str(robot.urdf_path),
                    pin.COLLISION,
                    package_dirs=robot.package_dirs,
                )
            except (RuntimeError, ValueError) as e:
                raise TaskprioError(
                    f"cannot read the collision geometry of {robot.name!r}: {e}"
                ) from e
        # The damper's rate is exact for convex shapes (and GJK on a hull is faster than a
        # mesh's bounding-volume tree): keep the hull of every mesh.
        for obj in gmodel.geometryObjects:
            shape = obj.geometry
            if isinstance(shape, coal.BVHModelBase):
                shape.buildConvexRepresentation(False)
                obj.geometry = shape.convex
        return gmodel

    @staticmethod
    def _objects(robot: Robot, gmodel: pin.GeometryModel, name: str) -> list[int]:
        if gmodel.existGeometryName(name):
            return [int(gmodel.getGeometryId(name))]
        if name in robot.frame_names:
            fid = robot.frame_id(name)
            found = [i for i, g in enumerate(gmodel.geometryObjects) if g.parentFrame == fid]
            if found:
                return found
            raise TaskprioError(f"collision pair: frame {name!r} carries no collision geometry")
        valid = [g.name for g in gmodel.geometryObjects] + robot.frame_names
        raise UnknownNameError("collision body", name, valid)

    @staticmethod
    def _add_pair(gmodel: pin.GeometryModel, a: str, b: str, i: int, j: int) -> None:
        gi, gj = gmodel.geometryObjects[i], gmodel.geometryObjects[j]
        if gi.parentJoint == gj.parentJoint:
            raise TaskprioError(
                f"collision pair ({a!r}, {b!r}): {gi.name!r} and {gj.name!r} move together "
                "(same joint), their distance never changes"
            )
        pair = pin.CollisionPair(i, j)
        if not gmodel.existCollisionPair(pair):
            gmodel.addCollisionPair(pair)

    # ------------------------------------------------------------------ rows
    def _rows(self, robot: Robot) -> _Rows:
        """The per-row constants of the built model (names, joint masks), built once.

        Every pair's distance request gets the module's GJK settings (default initial guess,
        absolute duality gap ``GJK_TOLERANCE``), so d depends on the configuration only.
        """
        gmodel, gdata = self.geometry(robot)
        rows = self._row_data
        if rows is not None and rows.gdata is gdata:
            return rows
        for request in gdata.distanceRequests:
            request.gjk_initial_guess = coal.GJKInitialGuess.DefaultGuess
            request.gjk_convergence_criterion = coal.GJKConvergenceCriterion.DualityGap
            request.gjk_convergence_criterion_type = coal.GJKConvergenceCriterionType.Absolute
            request.gjk_tolerance = GJK_TOLERANCE
            request.gjk_max_iterations = GJK_MAX_ITERATIONS
            request.epa_tolerance = GJK_TOLERANCE
        pairs = list(gmodel.collisionPairs)
        objects = gmodel.geometryObjects
        names = [(objects[p.first].name, objects[p.second].name) for p in pairs]
        first = [_support_mask(robot, objects[p.first].parentJoint) for p in pairs]
        second = [-_support_mask(robot, objects[p.second].parentJoint) for p in pairs]
        results = [gdata.distanceResults[k] for k in range(len(pairs))]
        rows = _Rows(gmodel, gdata, names, np.stack(first + second), results)
        self._row_data = rows
        return rows

    def bounds(self, robot: Robot, *, dt: float) -> tuple[Array, Array, Array]:
        r"""Rows :math:`-\xi (d - d_s)/(d_i - d_s) \le n^T (J_{p_1} - J_{p_2}) v \le \infty`.

        The point Jacobians come from the joint Jacobians of the robot's last update
        (world frame, ``data.J``: linear part the velocity of the body point at the world
        origin), :math:`J_p = (J_v - [p]_\times J_\omega) S_j` with :math:`S_j` the 0/1 mask of
        the columns supporting joint j, so that :math:`n^T J_p = (n^T J_v + (p \times n)^T
        J_\omega) S_j`; the distances come from ``pin.computeDistances`` on the placements of one
        ``pin.updateGeometryPlacements`` (the geometry data keeps its requests and results).

        Args:
            robot: the robot at its cached configuration (placements and joint Jacobians from
                its last update).
            dt: the control period [s] (> 0), checked only: the damper is a continuous-time
                bound on :math:`\dot d` [m/s].

        Returns:
            (J, lower, upper), J of shape (pairs of geometry objects, nv); ``lower = -inf``
            on the rows farther apart than ``d_influence``.
        """
        m = self.rows(robot)
        J, lower, upper = np.empty((m, robot.nv)), np.empty(m), np.empty(m)
        self.write_bounds(robot, J, lower, upper, dt=dt)
        return J, lower, upper

    def rows(self, robot: Robot) -> int:
        """The number of rows of :meth:`bounds` on ``robot`` (one per pair of objects)."""
        return len(self._rows(robot).names)

    def write_bounds(
        self, robot: Robot, J: Array, lower: Array, upper: Array, *, dt: float
    ) -> None:
        """:meth:`bounds` written into J (m, nv), lower and upper (m,) (C-contiguous float64).

        For a caller that stacks the rows of several tasks in one buffer (a
        :class:`~taskprio.Stack`): nothing is allocated for them.
        """
        positive(dt, "dt")
        rows = self._rows(robot)
        gmodel, gdata, results = rows.gmodel, rows.gdata, rows.results
        pin.updateGeometryPlacements(robot.model, robot.data, gmodel, gdata)
        pin.computeDistances(gmodel, gdata)  # every pair, into the results of ``rows``
        m = len(results)
        distances = [res.min_distance for res in results]
        d = np.array(distances)
        # The witness points, both points of every row stacked: (2m, 3).
        first = [res.getNearestPoint1() for res in results]
        points = np.array(first + [res.getNearestPoint2() for res in results])
        n = np.zeros((m, 3))
        if min(distances) <= NORMAL_FROM_POINTS_MIN:
            for k, res in enumerate(results):
                if distances[k] <= NORMAL_FROM_POINTS_MIN:
                    n[k] = -res.normal  # coal's normal points from the first object to the second
        _damper_rows(
            robot.data.J,
            points,
            d,
            rows.masks,
            (self.d_safe, self.d_influence, self.gain),
            n,
            J,
            lower,
            upper,
        )
        self._last = (rows.names, d, points, n)


@dataclass(frozen=True)
class _Rows:
    """Per-row constants of a built collision model.

    Attributes:
        gmodel: the collision model with the obstacles and pairs.
        gdata: its data, whose distance requests carry the module's GJK settings.
        names: per row, the two geometry objects.
        masks: (2 rows, nv): on row k the 0/1 columns supporting the first object's joint,
            on row rows + k minus those of the second object's joint.
        results: per row, coal's distance result of its pair in ``gdata`` (a live reference:
            ``pin.computeDistances`` writes it).
    """

    gmodel: pin.GeometryModel
    gdata: pin.GeometryData
    names: list[tuple[str, str]]
    masks: Array
    results: list[coal.DistanceResult]


def _damper_rows(
    Jw: Array,
    points: Array,
    d: Array,
    masks: Array,
    damper: tuple[float, float, float],
    n: Array,
    J: Array,
    lower: Array,
    upper: Array,
) -> None:
    r"""The velocity-damper rows of :meth:`CollisionAvoidance.bounds`, written into J and bounds.

    ``damper`` = (:math:`d_s`, :math:`d_i`, :math:`\xi`); ``upper`` is :math:`+\infty`.

    Per row k with witness points :math:`p_1` = ``points[k]``, :math:`p_2` =
    ``points[m + k]`` (world frame [m]) and distance :math:`d_k`: the normal
    :math:`n = (p_1 - p_2)/\|p_1 - p_2\|` when :math:`d_k >` :data:`NORMAL_FROM_POINTS_MIN`
    (written into ``n[k]``; else ``n[k]`` holds coal's, given), the row
    :math:`J_k = \sum_{s=1,2} ((n^T J_v + (p_s \times n)^T J_\omega) \circ \mathrm{mask}_s)`
    on the joint Jacobians ``Jw`` = ``data.J`` (6, nv) (``masks`` row k: the first point's
    supporting columns, row m + k minus the second's), and the bound
    :math:`-\xi (d_k - d_s)/(d_i - d_s)` below :math:`d_i`, else :math:`-\infty`.
    """
    d_safe, d_influence, gain = damper
    m = d.shape[0]
    nv = Jw.shape[1]
    for k in range(m):
        upper[k] = math.inf
        if d[k] > NORMAL_FROM_POINTS_MIN:
            nx = points[k, 0] - points[m + k, 0]
            ny = points[k, 1] - points[m + k, 1]
            nz = points[k, 2] - points[m + k, 2]
            size = math.sqrt(nx * nx + ny * ny + nz * nz)
            n[k, 0] = nx / size
            n[k, 1] = ny / size
            n[k, 2] = nz / size
        nx, ny, nz = n[k, 0], n[k, 1], n[k, 2]
        for j in range(nv):
            J[k, j] = 0.0
        for side in range(2):
            r = side * m + k
            px, py, pz = points[r, 0], points[r, 1], points[r, 2]
            cx = py * nz - pz * ny  # p x n
            cy = pz * nx - px * nz
            cz = px * ny - py * nx
            for j in range(nv):
                lin = nx * Jw[0, j] + ny * Jw[1, j] + nz * Jw[2, j]
                ang = cx * Jw[3, j] + cy * Jw[4, j] + cz * Jw[5, j]
                J[k, j] += (lin + ang) * masks[r, j]
        if d[k] < d_influence:
            lower[k] = -gain * (d[k] - d_safe) / (d_influence - d_safe)
        else:
            lower[k] = -math.inf


def _support_mask(robot: Robot, joint: int) -> Array:
    """0/1 (nv,) mask of the velocity columns of the joints from the root to ``joint``."""
    mask = np.zeros(robot.nv)
    model = robot.model
    while joint > 0:
        jm = model.joints[joint]
        mask[jm.idx_v : jm.idx_v + jm.nv] = 1.0
        joint = model.parents[joint]
    return mask


_damper_rows = njit(_damper_rows)
