r"""The robot model layer: :class:`Robot` over a Pinocchio model and data.

One call of :meth:`Robot.update` per control tick runs one Pinocchio kinematics pass
(placements, joint Jacobians, the drift :math:`\dot J v` through the accelerations at
:math:`\ddot q = 0`); the dynamic quantities (mass matrix, nonlinear effects, gravity, centre
of mass) are computed on first access after an update and cached until the next one, so
several tasks reading the same quantity never recompute it and a kinematic tick pays for no
dynamics.

Conventions: twists are [linear; angular]. ``frame`` arguments choose the coordinates:
``"local_world_aligned"`` (origin at the frame, axes of the world; the default for tracking),
``"local"`` (the frame's own axes: a body twist) or ``"world"`` (spatial twist at the world
origin). Units SI.
"""

from __future__ import annotations

import importlib.metadata
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray
from scipy.linalg.lapack import dpotrf

from taskprio._validation import as_vector, positive
from taskprio.errors import TaskprioError, UnknownNameError

Array = NDArray[np.float64]
FrameName = Literal["local_world_aligned", "local", "world"]

_REFERENCE_FRAMES: dict[str, pin.ReferenceFrame] = {
    "local_world_aligned": pin.LOCAL_WORLD_ALIGNED,
    "local": pin.LOCAL,
    "world": pin.WORLD,
}

#: Tolerance on the norm of a free-flyer quaternion in a configuration.
QUATERNION_NORM_TOL = 1e-6

#: Joints whose configuration holds a unit-norm block: shortname -> (offset in the joint's q,
#: length, what it is). Pinocchio builds a non-rigid transform from a non-unit block.
_UNIT_BLOCKS: dict[str, tuple[int, int, str]] = {
    "JointModelFreeFlyer": (3, 4, "quaternion"),
    "JointModelSpherical": (0, 4, "quaternion"),
    "JointModelPlanar": (2, 2, "(cos, sin) pair"),
    "JointModelRUBX": (0, 2, "(cos, sin) pair"),
    "JointModelRUBY": (0, 2, "(cos, sin) pair"),
    "JointModelRUBZ": (0, 2, "(cos, sin) pair"),
    "JointModelRevoluteUnboundedUnaligned": (0, 2, "(cos, sin) pair"),
}


@dataclass(frozen=True)
class _UnitBlock:
    start: int
    stop: int
    joint: str
    kind: str
    root_free_flyer: bool


def _unit_blocks(model: pin.Model) -> list[_UnitBlock]:
    blocks = []
    for jid in range(1, model.njoints):
        joint = model.joints[jid]
        spec = _UNIT_BLOCKS.get(joint.shortname())
        if spec is None:
            continue
        offset, length, kind = spec
        start = int(joint.idx_q) + offset
        root_ff = jid == 1 and joint.shortname() == "JointModelFreeFlyer"
        blocks.append(_UnitBlock(start, start + length, str(model.names[jid]), kind, root_ff))
    return blocks


def _crba_fills_both_triangles(model: pin.Model) -> bool:
    """Whether ``pinocchio.crba`` returns the whole symmetric M (else only its upper part)."""
    data = model.createData()
    q = pin.randomConfiguration(model, -np.ones(model.nq), np.ones(model.nq))
    M = np.asarray(pin.crba(model, data, q))
    return bool(np.array_equal(M, M.T))


def _read_only(a: Array) -> Array:
    a.flags.writeable = False
    return a


@dataclass(frozen=True)
class _ErdEntry:
    path: str
    floating_base: bool
    description: str


#: example-robot-data robots known by a short name: path under ``robots/``, default base.
EXAMPLE_ROBOTS: dict[str, _ErdEntry] = {
    "panda": _ErdEntry("panda_description/urdf/panda.urdf", False, "Franka Emika Panda, 7 + 2"),
    "ur3": _ErdEntry("ur_description/urdf/ur3_robot.urdf", False, "Universal Robots UR3"),
    "ur5": _ErdEntry("ur_description/urdf/ur5_robot.urdf", False, "Universal Robots UR5"),
    "ur10": _ErdEntry("ur_description/urdf/ur10_robot.urdf", False, "Universal Robots UR10"),
    "xarm7": _ErdEntry("xarm_description/urdf/xarm7.urdf", False, "UFactory xArm 7"),
    "kinova": _ErdEntry("kinova_description/robots/kinova.urdf", False, "Kinova arm"),
    "z1": _ErdEntry("z1_description/urdf/z1.urdf", False, "Unitree Z1 arm"),
    "talos": _ErdEntry("talos_data/robots/talos_reduced.urdf", True, "PAL Talos humanoid"),
    "g1": _ErdEntry("g1_description/urdf/g1_29dof_rev_1_0.urdf", True, "Unitree G1 humanoid"),
    "icub": _ErdEntry("icub_description/robots/icub_reduced.urdf", True, "iCub humanoid"),
    "romeo": _ErdEntry("romeo_description/urdf/romeo_small.urdf", True, "Aldebaran Romeo"),
    "solo12": _ErdEntry("solo_description/robots/solo12.urdf", True, "Solo-12 quadruped"),
    "go2": _ErdEntry("go2_description/urdf/go2.urdf", True, "Unitree Go2 quadruped"),
    "anymal": _ErdEntry("anymal_c_simple_description/urdf/anymal.urdf", True, "ANYmal C"),
}


def example_robot_data_share() -> Path:
    """The ``share`` folder of the installed example-robot-data wheel (package:// root).

    Raises:
        TaskprioError: the distribution is not installed.
    """
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError as e:
        raise TaskprioError(
            "example-robot-data is not installed: pip install example-robot-data"
        ) from e
    for f in dist.files or ():
        if f.name == "package.xml" and f.parent.name == "example-robot-data":
            return Path(str(dist.locate_file(f))).parent.parent
    raise TaskprioError("example-robot-data is installed but its robots folder was not found")


def example_robot_path(name: str) -> tuple[Path, bool]:
    """Path of an example-robot-data URDF and whether the robot has a floating base by default."""
    if name not in EXAMPLE_ROBOTS:
        raise UnknownNameError("robot", name, EXAMPLE_ROBOTS)
    entry = EXAMPLE_ROBOTS[name]
    return (
        example_robot_data_share() / "example-robot-data" / "robots" / entry.path,
        entry.floating_base,
    )


class Robot:
    r"""A robot model with the per-tick cache that tasks and controllers read.

    Build one with :meth:`from_urdf`, :meth:`from_mjcf`, :meth:`from_example_robot_data` or
    the builders of :mod:`taskprio.models`; or wrap an existing ``pin.Model``.

    Attributes:
        model: the Pinocchio model (read it, do not modify it after construction).
        data: the Pinocchio data holding the last :meth:`update`.
        name: a human-readable name.
        floating_base: whether the first joint is a free flyer (nq = nv + 1 for it).
        urdf_path: the file the model came from, if any (used by MuJoCo and the 3-D replay).
    """

    def __init__(
        self,
        model: pin.Model,
        *,
        name: str = "robot",
        urdf_path: Path | None = None,
        package_dirs: Sequence[str] = (),
        geometry_model: pin.GeometryModel | None = None,
    ) -> None:
        self.model = model
        self.data = model.createData()
        self.name = name
        self.urdf_path = urdf_path
        self.package_dirs = list(package_dirs)
        self.visual_model = geometry_model
        self.floating_base = (
            model.njoints > 1 and model.joints[1].shortname() == "JointModelFreeFlyer"
        )
        self._frame_ids = {f.name: i for i, f in enumerate(model.frames)}
        self._unit_blocks = _unit_blocks(model)
        self._unit_spans = [(block.start, block.stop) for block in self._unit_blocks]
        self._nq = int(model.nq)
        self._nv = int(model.nv)
        # Whether data.v / data.a (drift accelerations) match the last update.
        self._motion_ready = False
        self._zero_v = np.zeros(model.nv)
        self._zero_v.flags.writeable = False
        self._q = self.neutral()
        self._v = np.zeros(model.nv)
        self._cache: dict[str, object] = {}
        self._has_mass = bool(sum(inertia.mass for inertia in model.inertias) > 0.0)
        # Pinocchio 3 fills the upper triangle of M in crba, newer releases all of it.
        self._crba_symmetric = _crba_fills_both_triangles(model)
        self.update(self._q)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_urdf(
        cls,
        path: str | Path,
        *,
        floating_base: bool = False,
        package_dirs: Sequence[str | Path] = (),
        name: str | None = None,
    ) -> Robot:
        """Load a URDF file; ``floating_base=True`` adds a free-flyer root joint."""
        p = Path(path)
        if not p.is_file():
            raise TaskprioError(f"URDF file {str(p)!r} does not exist")
        try:
            if floating_base:
                model = pin.buildModelFromUrdf(str(p), pin.JointModelFreeFlyer())
            else:
                model = pin.buildModelFromUrdf(str(p))
        except (RuntimeError, ValueError) as e:
            raise TaskprioError(f"cannot parse URDF {str(p)!r}: {e}") from e
        return cls(
            model, name=name or p.stem, urdf_path=p, package_dirs=[str(d) for d in package_dirs]
        )

    @classmethod
    def from_mjcf(cls, path: str | Path, *, name: str | None = None) -> Robot:
        """Load an MJCF file (a ``freejoint`` in it gives a floating base)."""
        p = Path(path)
        if not p.is_file():
            raise TaskprioError(f"MJCF file {str(p)!r} does not exist")
        try:
            model = pin.buildModelFromMJCF(str(p))
        except (RuntimeError, ValueError) as e:
            raise TaskprioError(f"cannot parse MJCF {str(p)!r}: {e}") from e
        return cls(model, name=name or p.stem)

    @classmethod
    def from_example_robot_data(cls, name: str, *, floating_base: bool | None = None) -> Robot:
        """Load a robot of the installed example-robot-data wheel, offline.

        Args:
            name: short name, one of :data:`EXAMPLE_ROBOTS` (``panda``, ``ur5``, ``talos``,
                ``g1``, ...).
            floating_base: override the robot's default (humanoids and quadrupeds float).
        """
        path, default_floating = example_robot_path(name)
        share = example_robot_data_share()
        floating = default_floating if floating_base is None else floating_base
        return cls.from_urdf(path, floating_base=floating, package_dirs=[str(share)], name=name)

    def copy(self) -> Robot:
        """A robot on the same model with its own data (for a plant beside a controller)."""
        return Robot(
            self.model.copy(),
            name=self.name,
            urdf_path=self.urdf_path,
            package_dirs=self.package_dirs,
            geometry_model=self.visual_model,
        )

    # ------------------------------------------------------------------ sizes and names
    @property
    def nq(self) -> int:
        """Size of the configuration vector."""
        return int(self.model.nq)

    @property
    def nv(self) -> int:
        """Size of the velocity (tangent) vector."""
        return int(self.model.nv)

    @property
    def frame_names(self) -> list[str]:
        """Names of all frames (bodies, joints, fixed frames) of the model."""
        return list(self._frame_ids)

    @property
    def joint_names(self) -> list[str]:
        """Names of the joints, excluding Pinocchio's "universe" (and the free flyer root)."""
        start = 2 if self.floating_base else 1
        return [str(n) for n in self.model.names[start:]]

    def frame_id(self, name: str) -> int:
        """Index of a frame; raises :class:`UnknownNameError` listing the valid names."""
        try:
            return self._frame_ids[name]
        except KeyError:
            raise UnknownNameError("frame", name, self._frame_ids) from None

    def joint_id(self, name: str) -> int:
        """Pinocchio index of a joint; raises :class:`UnknownNameError` listing the valid names."""
        if name not in self.joint_names:
            raise UnknownNameError("joint", name, self.joint_names)
        return int(self.model.getJointId(name))

    def joint_v_index(self, name: str) -> int:
        """Index of a 1-DoF joint in the velocity vector."""
        jid = self.joint_id(name)
        if self.model.joints[jid].nv != 1:
            raise TaskprioError(f"joint {name!r} has {self.model.joints[jid].nv} DoF, expected 1")
        return int(self.model.joints[jid].idx_v)

    def joint_q_index(self, name: str) -> int:
        """Index of a 1-DoF joint in the configuration vector."""
        jid = self.joint_id(name)
        if self.model.joints[jid].nq != 1:
            raise TaskprioError(f"joint {name!r} has {self.model.joints[jid].nq} coordinates")
        return int(self.model.joints[jid].idx_q)

    # ------------------------------------------------------------------ configurations
    def neutral(self) -> Array:
        """The neutral configuration (zero angles, identity base orientation)."""
        return np.asarray(pin.neutral(self.model), dtype=float).copy()

    def random_configuration(self, rng: np.random.Generator) -> Array:
        """A configuration drawn uniformly within the joint limits (base position in [-1, 1]^3).

        Unbounded coordinates are drawn in [-pi, pi]; quaternions (free flyers, spherical
        joints) uniformly on SO(3), unbounded revolute joints uniformly on the circle.
        """
        lo = np.array(self.model.lowerPositionLimit, dtype=float)
        hi = np.array(self.model.upperPositionLimit, dtype=float)
        lo = np.where(np.isfinite(lo) & (np.abs(lo) < 1e10), lo, -math.pi)
        hi = np.where(np.isfinite(hi) & (np.abs(hi) < 1e10), hi, math.pi)
        q = rng.uniform(lo, hi)
        if self.floating_base:
            q[:3] = rng.uniform(-1.0, 1.0, 3)
        for block in self._unit_blocks:
            if block.stop - block.start == 4:
                quat = rng.normal(size=4)  # isotropic on S^3: uniform rotation
                q[block.start : block.stop] = quat / np.linalg.norm(quat)
            else:
                angle = rng.uniform(-math.pi, math.pi)
                q[block.start : block.stop] = (math.cos(angle), math.sin(angle))
        return q

    def integrate(self, q: ArrayLike, v: ArrayLike, dt: float = 1.0) -> Array:
        r"""Move from q along the tangent vector v for dt seconds: :math:`q \oplus v\,dt`.

        Args:
            q: configuration (nq).
            v: tangent vector (nv) [rad/s, m/s].
            dt: time [s], finite and >= 0 (0 returns q).

        Raises:
            TaskprioError: a bad q, v or dt, or a step that leaves the finite numbers.
        """
        qq = self.check_configuration(q)
        vv = as_vector(v, "v", size=self.nv)
        step = positive(dt, "dt", allow_zero=True)
        dq = vv * step
        if not np.all(np.isfinite(dq)):
            raise TaskprioError(f"v * dt overflows (dt = {step!r} s)")
        return np.asarray(pin.integrate(self.model, qq, dq), dtype=float)

    def difference(self, q0: ArrayLike, q1: ArrayLike) -> Array:
        r"""Tangent vector from q0 to q1: :math:`q_1 \ominus q_0` (shape nv)."""
        a = self.check_configuration(q0, "q0")
        b = self.check_configuration(q1, "q1")
        return np.asarray(pin.difference(self.model, a, b), dtype=float)

    def check_configuration(self, q: ArrayLike, name: str = "q") -> Array:
        """Validate a configuration: length nq, finite, unit quaternions and (cos, sin) pairs.

        Raises:
            TaskprioError: naming ``name`` and, for a unit-norm block, its slice and joint.
        """
        if (
            type(q) is np.ndarray
            and q.dtype == np.float64
            and q.ndim == 1
            and q.shape[0] == self._nq
            and math.isfinite(q.dot(q))  # inf/NaN (or overflow: then the slow path)
        ):
            for start, stop in self._unit_spans:
                part = q[start:stop]
                if abs(math.sqrt(part.dot(part)) - 1.0) > QUATERNION_NORM_TOL:
                    break
            else:
                return q
        qq = as_vector(q, name, size=self.nq)
        for block in self._unit_blocks:
            norm = float(np.linalg.norm(qq[block.start : block.stop]))
            if abs(norm - 1.0) > QUATERNION_NORM_TOL:
                where = f"{name}[{block.start}:{block.stop}]"
                what = (
                    "the base quaternion"
                    if block.root_free_flyer
                    else f"the {block.kind} of joint {block.joint!r}"
                )
                raise TaskprioError(f"{where} is {what} and must have unit norm, got {norm:.9g}")
        return qq

    # ------------------------------------------------------------------ limits
    @property
    def position_limits(self) -> tuple[Array, Array]:
        """Lower and upper joint position limits (shape nq; +-inf where unbounded).

        The coordinates of free flyers, quaternions and the (cos, sin) pairs of unbounded
        revolute joints are unbounded.
        """
        lo = np.array(self.model.lowerPositionLimit, dtype=float)
        hi = np.array(self.model.upperPositionLimit, dtype=float)
        lo[np.abs(lo) >= 1e10] = -np.inf
        hi[np.abs(hi) >= 1e10] = np.inf
        if self.floating_base:
            lo[:7], hi[:7] = -np.inf, np.inf
        for block in self._unit_blocks:
            lo[block.start : block.stop] = -np.inf
            hi[block.start : block.stop] = np.inf
        return lo, hi

    @property
    def velocity_limits(self) -> Array:
        """Joint speed limits (shape nv; inf where none is given)."""
        v = np.array(self.model.velocityLimit, dtype=float)
        v[(v <= 0) | (v >= 1e10)] = np.inf
        if self.floating_base:
            v[:6] = np.inf
        return v

    @property
    def torque_limits(self) -> Array:
        """Joint torque limits (shape nv; inf where none is given, and on the free flyer)."""
        t = np.array(self.model.effortLimit, dtype=float)
        t[(t <= 0) | (t >= 1e10)] = np.inf
        if self.floating_base:
            t[:6] = np.inf
        return t

    # ------------------------------------------------------------------ the per-tick pass
    def update(self, q: ArrayLike, v: ArrayLike | None = None) -> None:
        r"""Run the kinematics pass for state (q, v) and invalidate the dynamics cache.

        Fills frame placements, joint Jacobians, twists and the drift accelerations
        (:math:`\ddot q = 0`). Inputs are validated first; on error nothing changes.
        Without ``v`` (zero velocity) the twists and drifts are computed on their first
        read (:meth:`frame_velocity`, :meth:`frame_drift`, :attr:`com_drift`): a
        velocity-level tick pays for the placements and Jacobians only.
        """
        qq = self.check_configuration(q)
        if v is None:
            self._q = qq.copy()
            self._v = self._zero_v  # never written: a shared zero velocity
            pin.computeJointJacobians(self.model, self.data, self._q)
            pin.updateFramePlacements(self.model, self.data)
            self._motion_ready = False
        else:
            vv = as_vector(v, "v", size=self.nv)
            self._q = qq.copy()
            self._v = vv.copy()
            model, data = self.model, self.data
            pin.forwardKinematics(model, data, self._q, self._v, self._zero_v)
            pin.computeJointJacobians(model, data)
            pin.updateFramePlacements(model, data)
            self._motion_ready = True
        self._cache.clear()

    def _ensure_motion(self) -> None:
        """Run the velocity/acceleration pass of the last update if it was deferred."""
        if not self._motion_ready:
            pin.forwardKinematics(self.model, self.data, self._q, self._v, self._zero_v)
            self._motion_ready = True

    @property
    def q(self) -> Array:
        """Configuration of the last update (read-only view)."""
        out = self._q.view()
        out.flags.writeable = False
        return out

    @property
    def has_mass(self) -> bool:
        """Whether the model has inertial parameters (dynamics and the CoM need them)."""
        return self._has_mass

    @property
    def v(self) -> Array:
        """Velocity of the last update (read-only view)."""
        out = self._v.view()
        out.flags.writeable = False
        return out

    # ------------------------------------------------------------------ frame quantities
    def frame_position(self, name: str) -> Array:
        """Origin of a frame in the world [m], shape (3,)."""
        return np.array(self.data.oMf[self.frame_id(name)].translation)

    def frame_rotation(self, name: str) -> Array:
        """Rotation world_R_frame (columns: the frame's axes in the world), shape (3, 3)."""
        return np.array(self.data.oMf[self.frame_id(name)].rotation)

    def frame_transform(self, name: str) -> pin.SE3:
        """Placement world_T_frame as a ``pin.SE3`` copy."""
        return pin.SE3(self.data.oMf[self.frame_id(name)])

    def frame_jacobian(self, name: str, frame: FrameName = "local_world_aligned") -> Array:
        """Frame Jacobian (6, nv) mapping v to the frame's twist [linear; angular] in ``frame``."""
        rf = _reference(frame)
        jac = pin.getFrameJacobian(self.model, self.data, self.frame_id(name), rf)
        # Pinocchio hands a 6 x 1 Jacobian back as a vector: keep the matrix shape
        return np.asarray(jac, dtype=float).reshape(6, self.nv)

    def frame_velocity(self, name: str, frame: FrameName = "local_world_aligned") -> Array:
        """Twist of a frame [linear; angular] in ``frame``, shape (6,)."""
        rf = _reference(frame)
        self._ensure_motion()
        return np.array(pin.getFrameVelocity(self.model, self.data, self.frame_id(name), rf).vector)

    def frame_drift(self, name: str, frame: FrameName = "local_world_aligned") -> Array:
        r"""Drift :math:`\dot J v` of :meth:`frame_jacobian` in the same coordinates, shape (6,).

        It is the time derivative of ``frame_jacobian(name, frame) @ v`` at
        :math:`\ddot q = 0`: in ``local_world_aligned`` the classical acceleration of the
        frame origin and the angular acceleration; in ``local`` and ``world`` the spatial
        acceleration in those coordinates.
        """
        rf = _reference(frame)
        fid = self.frame_id(name)
        self._ensure_motion()
        if frame == "local_world_aligned":
            acc = pin.getFrameClassicalAcceleration(self.model, self.data, fid, rf)
        else:
            acc = pin.getFrameAcceleration(self.model, self.data, fid, rf)
        return np.array(acc.vector)

    def frame_drift_by_id(self, fid: int) -> Array:
        r""":meth:`frame_drift` in ``local_world_aligned`` by frame id, shape (6,).

        The classical acceleration of the frame origin [m/s^2] and the angular acceleration
        [rad/s^2] at :math:`\ddot q = 0`, world-aligned axes (the tasks' per-tick path).
        """
        self._ensure_motion()
        return np.array(
            pin.getFrameClassicalAcceleration(
                self.model, self.data, fid, pin.LOCAL_WORLD_ALIGNED
            ).vector
        )

    # ------------------------------------------------------------------ dynamics (lazy)
    def _require_mass(self) -> None:
        if not self._has_mass:
            raise TaskprioError(
                f"robot {self.name!r} has no inertial parameters (massless links); "
                "build it with masses for dynamics"
            )

    @property
    def mass_matrix(self) -> Array:
        """Joint-space inertia M(q) (nv, nv), symmetric positive definite (CRBA).

        The cached dynamic quantities (this, :attr:`nonlinear_effects`, :attr:`gravity` and the
        centre-of-mass terms) are read-only arrays shared by every reader until the next
        :meth:`update`; copy one before modifying it.
        """
        if "M" not in self._cache:
            self._require_mass()
            m = np.array(pin.crba(self.model, self.data, self._q)).reshape(self.nv, self.nv)
            if not self._crba_symmetric:
                m = np.triu(m) + np.triu(m, 1).T
            self._cache["M"] = _read_only(m)
        return self._cache["M"]  # type: ignore[return-value]

    @property
    def mass_cholesky(self) -> Array:
        """Lower Cholesky factor L of :attr:`mass_matrix` (M = L L^T), (nv, nv), read-only.

        LAPACK ``potrf`` on M (upper triangle zero); cached until the next :meth:`update`.

        Raises:
            TaskprioError: a robot without masses, or M not positive definite.
        """
        got = self._cache.get("L")
        if got is None:
            c, info = dpotrf(self.mass_matrix, lower=1, clean=1)
            if info != 0:
                raise TaskprioError(f"mass matrix of {self.name!r} is not positive definite")
            got = _read_only(np.asarray(c, dtype=np.float64))
            self._cache["L"] = got
        return got  # type: ignore[return-value]

    @property
    def nonlinear_effects(self) -> Array:
        r"""h(q, v) = C(q, v) v + g(q) (RNEA at zero acceleration), shape (nv,)."""
        if "h" not in self._cache:
            self._require_mass()
            self._cache["h"] = _read_only(
                np.array(pin.nonLinearEffects(self.model, self.data, self._q, self._v))
            )
        return self._cache["h"]  # type: ignore[return-value]

    @property
    def gravity(self) -> Array:
        """Generalized gravity g(q), shape (nv,)."""
        if "g" not in self._cache:
            self._require_mass()
            self._cache["g"] = _read_only(
                np.array(pin.computeGeneralizedGravity(self.model, self.data, self._q))
            )
        return self._cache["g"]  # type: ignore[return-value]

    def _com_terms(self) -> tuple[Array, Array]:
        """CoM position and Jacobian (from the joint Jacobians of the update, no drift)."""
        got = self._cache.get("com")
        if got is None:
            self._require_mass()
            jac = np.array(pin.jacobianCenterOfMass(self.model, self.data, False), dtype=float)
            jac = jac.reshape(3, self._nv)  # a 3 x 1 Jacobian comes back as a vector
            c = np.array(self.data.com[0])
            got = (_read_only(c), _read_only(jac))
            self._cache["com"] = got
        return got  # type: ignore[return-value]

    @property
    def com(self) -> Array:
        """Centre of mass in the world [m], shape (3,)."""
        return self._com_terms()[0]

    @property
    def com_jacobian(self) -> Array:
        """Jacobian of the centre of mass (3, nv), world axes."""
        return self._com_terms()[1]

    @property
    def com_drift(self) -> Array:
        r"""Drift :math:`\dot J_{com} v` of the centre of mass, shape (3,)."""
        got = self._cache.get("acom")
        if got is None:
            self._require_mass()
            self._ensure_motion()
            data = self.data
            pin.centerOfMass(self.model, data, pin.ACCELERATION, True)
            got = _read_only(np.array(data.acom[0]))
            self._cache["acom"] = got
        return got  # type: ignore[return-value]

    @property
    def total_mass(self) -> float:
        """Total mass of the robot [kg]."""
        return float(pin.computeTotalMass(self.model))

    def __repr__(self) -> str:
        base = "floating" if self.floating_base else "fixed"
        return f"Robot({self.name!r}, nq={self.nq}, nv={self.nv}, {base} base)"


def _reference(frame: str) -> pin.ReferenceFrame:
    try:
        return _REFERENCE_FRAMES[frame]
    except KeyError:
        raise UnknownNameError("reference frame", frame, _REFERENCE_FRAMES) from None
