r"""A floating-base MuJoCo plant with a floor, foot collision geometry and external pushes.

The plant of :mod:`taskprio.sim.mujoco_plant` simulates the robot without a floor; a humanoid
standing on its feet needs one. This plant loads the same URDF into MuJoCo (the recipe of
:func:`~taskprio.sim.mujoco_plant.urdf_for_mujoco`: ``package://`` resolved, visuals
discarded, every link a body, inertias from the URDF only), adds a free joint to the root
body, a floor plane at z = 0 and, for every :class:`~taskprio.control.wholebody.Contact`, a
collision box under the contact's sole (the bounding box of its points, bottom face on them)
or small spheres at the points. The robot's own collision meshes are switched off (contype =
conaffinity = 0): only feet touch the floor, feet never touch each other.

Joints are mapped **by name**. **Free-flyer conventions:** Pinocchio
:math:`q = [p;\ x, y, z, w]`, :math:`v = [{}^B v;\ {}^B \omega]` (base frame); MuJoCo
``qpos = [p;\ w, x, y, z]``, ``qvel = [{}^W v;\ {}^B\omega]`` (linear velocity in the
*world* frame), so :math:`{}^W v = R\,{}^B v` and a base force maps as :math:`{}^W f = R\,{}^B f`.
The construction checks the mapped mass matrix and gravity torques against Pinocchio's.

Pushes: :meth:`ContactPlant.apply_force` adds a world-frame force [N] on a body's centre of
mass over a time window (MuJoCo's ``xfrc_applied``); the plant keeps its own clock from
:meth:`reset`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_vector, positive
from taskprio.errors import TaskprioError, UnknownNameError
from taskprio.robot import Robot
from taskprio.sim.base import CommandKind
from taskprio.sim.mujoco_plant import urdf_for_mujoco

__all__ = ["ContactPlant", "Push"]

Array = NDArray[np.float64]

#: Relative tolerance of the construction check (mass matrix, gravity torques).
MODEL_CHECK_RTOL = 1e-6

#: Thickness of the foot collision boxes [m] (only their bottom face touches the floor).
FOOT_BOX_THICKNESS = 0.02

#: Radius of the point-contact spheres [m] (the G1 URDF's own foot spheres are 5 mm).
FOOT_SPHERE_RADIUS = 0.005

_INTEGRATORS = {
    "euler": mujoco.mjtIntegrator.mjINT_EULER,
    "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
    "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT,
    "rk4": mujoco.mjtIntegrator.mjINT_RK4,
}


@dataclass(frozen=True)
class Push:
    """An external force on a body's centre of mass, world axes.

    Attributes:
        body: MuJoCo body (URDF link) name.
        force: (3,) force [N], world axes.
        start: start time [s] (plant clock).
        duration: how long it acts [s].
    """

    body: str
    force: Array
    start: float
    duration: float

    def active(self, t: float) -> bool:
        """Whether the push acts at time t [s] (start <= t < start + duration)."""
        return self.start <= t < self.start + self.duration


class ContactPlant:
    r"""A floating-base robot on a floor in MuJoCo, controlled by joint torques.

    Args:
        robot: the robot (floating base, loaded from a URDF: ``robot.urdf_path``).
        contacts: the foot contacts (frames must be URDF links: MuJoCo bodies); their points
            give the collision geometry.
        geometry: ``"box"`` (a box under each sole) or ``"spheres"`` (one sphere per point).
        timestep: largest MuJoCo step [s]; each control period is split into equal steps.
        integrator: ``"implicitfast"`` (default), ``"euler"``, ``"implicit"`` or ``"rk4"``.
        friction: sliding friction coefficient of the foot-floor contacts.
        solref: MuJoCo contact softness (time constant [s], damping ratio).
        joint_damping: viscous damping per actuated joint [N m s/rad] (default 0: the
            controller's model has none).

    Raises:
        TaskprioError: a fixed-base robot or one without a URDF, an unknown contact body, a
            model that does not compile, or a mapped model that differs from Pinocchio's.
    """

    name = "mujoco_contact"
    input_kind: CommandKind = "torque"

    def __init__(
        self,
        robot: Robot,
        contacts: Sequence[object],
        *,
        geometry: str = "box",
        timestep: float = 1e-3,
        integrator: str = "implicitfast",
        friction: float = 1.0,
        solref: tuple[float, float] = (0.005, 1.0),
        joint_damping: float = 0.0,
    ) -> None:
        if not robot.floating_base:
            raise TaskprioError(f"robot {robot.name!r} has a fixed base; ContactPlant needs one")
        if robot.urdf_path is None:
            raise TaskprioError(f"robot {robot.name!r} has no URDF; ContactPlant loads one")
        if geometry not in ("box", "spheres"):
            raise TaskprioError(f"geometry {geometry!r} unknown; geometries are: box, spheres")
        if integrator not in _INTEGRATORS:
            raise TaskprioError(
                f"integrator {integrator!r} unknown; integrators are: {', '.join(_INTEGRATORS)}"
            )
        self.timestep = positive(timestep, "timestep")
        friction = positive(friction, "friction")
        self.robot_model = robot.model
        self._pin_data = robot.model.createData()
        spec = mujoco.MjSpec.from_string(urdf_for_mujoco(robot.urdf_path))
        spec.worldbody.first_body().add_freejoint()
        for g in spec.geoms:
            g.contype = 0
            g.conaffinity = 0
        floor = spec.worldbody.add_geom()
        floor.name = "floor"
        floor.type = mujoco.mjtGeom.mjGEOM_PLANE
        floor.size = [0.0, 0.0, 1.0]
        floor.contype = 0
        floor.conaffinity = 1
        floor.friction = [friction, 0.005, 0.0001]
        floor.solref = list(solref)
        bodies = {b.name: b for b in spec.bodies}
        for c in contacts:
            frame = str(getattr(c, "frame", ""))
            points = np.asarray(getattr(c, "points", np.zeros((0, 3))), dtype=float)
            body = bodies.get(frame)
            if body is None:
                raise UnknownNameError("contact body", frame, [b for b in bodies if b])
            for geom in self._foot_geoms(body, points, geometry):
                geom.contype = 1
                geom.conaffinity = 0
                geom.friction = [friction, 0.005, 0.0001]
                geom.solref = list(solref)
                geom.condim = 3
        try:
            self.mj_model = spec.compile()
        except ValueError as e:
            raise TaskprioError(f"MuJoCo cannot compile robot {robot.name!r}: {e}") from e
        m = self.mj_model
        m.opt.integrator = _INTEGRATORS[integrator]
        m.opt.gravity[:] = np.asarray(robot.model.gravity.linear)
        m.opt.enableflags |= int(mujoco.mjtEnableBit.mjENBL_ENERGY)
        m.eq_active0[:] = 0  # <mimic> equalities: Pinocchio keeps those joints independent
        self.mj_data = mujoco.MjData(m)
        self._map_joints(robot)
        m.dof_damping[self._dof_index[6:]] = joint_damping
        self._pushes: list[Push] = []
        self.time = 0.0
        self.check(robot)

    @staticmethod
    def _foot_geoms(body: mujoco.MjsBody, points: Array, geometry: str) -> list[mujoco.MjsGeom]:
        if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] == 0:
            raise TaskprioError("a contact needs (k, 3) points for its collision geometry")
        out = []
        if geometry == "spheres":
            for p in points:
                g = body.add_geom()
                g.type = mujoco.mjtGeom.mjGEOM_SPHERE
                g.size = [FOOT_SPHERE_RADIUS, 0.0, 0.0]
                g.pos = list(p + np.array([0.0, 0.0, FOOT_SPHERE_RADIUS]))
                out.append(g)
            return out
        lo, hi = points.min(axis=0), points.max(axis=0)
        half = np.maximum((hi - lo) / 2.0, 1e-3)
        g = body.add_geom()
        g.type = mujoco.mjtGeom.mjGEOM_BOX
        g.size = [float(half[0]), float(half[1]), FOOT_BOX_THICKNESS / 2.0]
        centre = (lo + hi) / 2.0
        g.pos = [float(centre[0]), float(centre[1]), float(lo[2] + FOOT_BOX_THICKNESS / 2.0)]
        out.append(g)
        return out

    def _map_joints(self, robot: Robot) -> None:
        m, model = self.mj_model, robot.model
        free = [i for i in range(m.njnt) if m.jnt_type[i] == mujoco.mjtJoint.mjJNT_FREE]
        if len(free) != 1:
            raise TaskprioError(f"MuJoCo model has {len(free)} free joints, expected 1")
        qa, da = int(m.jnt_qposadr[free[0]]), int(m.jnt_dofadr[free[0]])
        qadr = list(range(qa, qa + 7))
        dadr = list(range(da, da + 6))
        for j in range(2, model.njoints):
            name = str(model.names[j])
            jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
            if jid < 0 or model.joints[j].nq != 1:
                raise TaskprioError(f"joint {name!r} has no 1-DoF match in the MuJoCo model")
            qadr.append(int(m.jnt_qposadr[jid]))
            dadr.append(int(m.jnt_dofadr[jid]))
        if len(dadr) != m.nv or len(qadr) != m.nq:
            raise TaskprioError(
                f"MuJoCo model has nq={m.nq}, nv={m.nv}; the robot maps {len(qadr)}, {len(dadr)}"
            )
        self._qpos_index = np.array(qadr, dtype=int)
        self._dof_index = np.array(dadr, dtype=int)

    # ------------------------------------------------------------------ conventions
    def _set_state(self, q: Array, v: Array) -> None:
        qpos, qvel = q.copy(), v.copy()
        x, y, z, w = q[3:7]
        qpos[3:7] = (w, x, y, z)
        R = np.asarray(pin.Quaternion(w, x, y, z).normalized().toRotationMatrix())
        qvel[:3] = R @ v[:3]
        self.mj_data.qpos[self._qpos_index] = qpos
        self.mj_data.qvel[self._dof_index] = qvel

    def _get_state(self) -> tuple[Array, Array]:
        d = self.mj_data
        q = np.array(d.qpos[self._qpos_index])
        v = np.array(d.qvel[self._dof_index])
        w, x, y, z = q[3:7] / np.linalg.norm(q[3:7])
        q[3:7] = (x, y, z, w)
        R = np.asarray(pin.Quaternion(w, x, y, z).toRotationMatrix())
        v[:3] = R.T @ v[:3]
        return q, v

    def check(self, robot: Robot) -> None:
        """Compare the mapped mass matrix and gravity torques with Pinocchio's (random q).

        Raises:
            TaskprioError: they differ by more than :data:`MODEL_CHECK_RTOL` (relative).
        """
        q = robot.random_configuration(np.random.default_rng(0))
        self._set_state(q, np.zeros(robot.nv))
        m, d = self.mj_model, self.mj_data
        mujoco.mj_forward(m, d)
        full = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, full)
        idx = self._dof_index
        Mmj = full[np.ix_(idx, idx)] - np.diag(m.dof_armature[idx])
        gmj = np.array(d.qfrc_bias[idx])
        R = np.asarray(pin.Quaternion(q[6], q[3], q[4], q[5]).toRotationMatrix())
        T = np.eye(robot.nv)
        T[:3, :3] = R
        Mmj, gmj = T.T @ Mmj @ T, T.T @ gmj
        data = self._pin_data
        Mp = pin.crba(robot.model, data, q)
        Mp = np.triu(Mp) + np.triu(Mp, 1).T - np.diag(np.asarray(robot.model.armature))
        gp = np.asarray(pin.computeGeneralizedGravity(robot.model, data, q))
        if np.max(np.abs(Mmj - Mp)) > MODEL_CHECK_RTOL * np.max(np.abs(Mp)):
            raise TaskprioError("MuJoCo and Pinocchio mass matrices differ: the models differ")
        if np.max(np.abs(gmj - gp)) > MODEL_CHECK_RTOL * max(float(np.max(np.abs(gp))), 1.0):
            raise TaskprioError("MuJoCo and Pinocchio gravity torques differ: the models differ")

    # ------------------------------------------------------------------ pushes
    def apply_force(self, body: str, force: ArrayLike, t_start: float, duration: float) -> Push:
        """Schedule a world-frame force [N] on ``body``'s centre of mass for ``duration`` [s].

        Args:
            body: MuJoCo body name (the URDF link, e.g. ``"base_link"`` or ``"pelvis"``).
            force: (3,) [N] in world axes.
            t_start: start time [s] on the plant clock (0 at :meth:`reset`).
            duration: [s] (> 0).
        """
        if mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, body) < 0:
            names = [self.mj_model.body(i).name for i in range(self.mj_model.nbody)]
            raise UnknownNameError("body", body, names)
        push = Push(
            body,
            as_vector(force, "force", size=3).copy(),
            float(t_start),
            positive(duration, "duration"),
        )
        self._pushes.append(push)
        return push

    def _apply_pushes(self) -> None:
        d = self.mj_data
        d.xfrc_applied[:] = 0.0
        for p in self._pushes:
            if p.active(self.time):
                bid = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, p.body)
                d.xfrc_applied[bid, :3] += p.force

    # ------------------------------------------------------------------ Plant protocol
    def reset(self, q0: Array, v0: Array) -> None:
        """Set the state (Pinocchio conventions) and the clock to 0; pushes are kept."""
        mujoco.mj_resetData(self.mj_model, self.mj_data)
        self._set_state(np.asarray(q0, dtype=float), np.asarray(v0, dtype=float))
        mujoco.mj_forward(self.mj_model, self.mj_data)
        self.time = 0.0

    @property
    def state(self) -> tuple[Array, Array]:
        """Current (q, v) in Pinocchio's order and conventions (copies)."""
        return self._get_state()

    def step(self, command: Array, dt: float) -> tuple[Array, Array]:
        """Advance by dt [s] under the generalized force ``command`` (Pinocchio order, held).

        The base components of ``command`` (a body-frame force and moment) are applied too,
        mapped to MuJoCo's world-frame linear coordinates; a whole-body controller sends zeros.
        """
        steps = max(1, math.ceil(dt / self.timestep - 1e-9))
        h = dt / steps
        self.mj_model.opt.timestep = h
        tau = np.asarray(command, dtype=float)
        for _ in range(steps):
            f = tau.copy()
            q = self.mj_data.qpos[self._qpos_index[3:7]]
            R = np.asarray(pin.Quaternion(q[0], q[1], q[2], q[3]).normalized().toRotationMatrix())
            f[:3] = R @ f[:3]
            self.mj_data.qfrc_applied[:] = 0.0
            self.mj_data.qfrc_applied[self._dof_index] = f
            self._apply_pushes()
            mujoco.mj_step(self.mj_model, self.mj_data)
            self.time += h
        return self._get_state()

    def energy(self) -> float:
        """MuJoCo's kinetic plus potential energy [J] (floor contacts dissipate it)."""
        return float(self.mj_data.energy[0] + self.mj_data.energy[1])
