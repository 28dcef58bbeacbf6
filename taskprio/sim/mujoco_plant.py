r"""A MuJoCo plant: the same robot simulated by an independent engine.

The robot is loaded into MuJoCo from its URDF (``Robot.urdf_path``) with the recipe of the
project's FACTS (``package://`` resolved to the example-robot-data ``share`` folder,
``<compiler discardvisual="true" fusestatic="false" inertiafromgeom="false"/>``; a free joint
added to the root body for a floating base), or, for a model built in code (the
:mod:`taskprio.models` builders), from an MJCF generated from the Pinocchio model
(:func:`mjcf_from_model`).

Joints are mapped **by name** (MuJoCo's order need not match Pinocchio's) and checked at
construction: joint types, joint anchors and axes in the world at a random configuration, and
the mass matrix and gravity torques against Pinocchio's, so a mismatched import fails loudly
instead of simulating another robot. The controller sees only (q, v) read back from MuJoCo,
converted to Pinocchio's conventions.

**Free-flyer conventions.** Pinocchio: :math:`q = [p;\ x, y, z, w]`,
:math:`v = [{}^B v;\ {}^B\omega]` (linear and angular velocity of the base in the *base*
frame), generalized force :math:`[{}^B f;\ {}^B m]`. MuJoCo: ``qpos = [p; w, x, y, z]``,
``qvel = [{}^W v;\ {}^B\omega]`` (linear velocity in the *world* frame), so
:math:`{}^W v = R\,{}^B v` and :math:`{}^W f = R\,{}^B f` with R the base orientation.

Torques are applied as generalized forces (``qfrc_applied``), held over the control period,
which is split into MuJoCo steps of at most ``timestep``. Contacts are disabled by default
(the rigid-body plant has none); joint damping, armature and friction loss are MuJoCo's own
(from the URDF) unless overridden.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from taskprio.errors import TaskprioError
from taskprio.robot import Robot, example_robot_data_share
from taskprio.sim.base import CommandKind

__all__ = ["MujocoPlant", "mjcf_from_model", "urdf_for_mujoco"]

Array = NDArray[np.float64]

#: Relative tolerance of the construction check (mass matrix, gravity torques, anchors).
MODEL_CHECK_RTOL = 1e-6

#: Integrators of MuJoCo accepted by name.
MUJOCO_INTEGRATORS = {
    "rk4": mujoco.mjtIntegrator.mjINT_RK4,
    "euler": mujoco.mjtIntegrator.mjINT_EULER,
    "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT,
    "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
}

_HINGE = {"JointModelRX": "1 0 0", "JointModelRY": "0 1 0", "JointModelRZ": "0 0 1"}
_SLIDE = {"JointModelPX": "1 0 0", "JointModelPY": "0 1 0", "JointModelPZ": "0 0 1"}
_FREE = "JointModelFreeFlyer"


def urdf_for_mujoco(path: str | Path) -> str:
    """A URDF's text prepared for MuJoCo's importer (meshes resolved, visuals discarded).

    ``package://`` becomes the example-robot-data ``share`` folder, and a ``<mujoco>``
    compiler block is inserted right inside ``<robot>``: ``discardvisual`` (MuJoCo cannot
    read the ``.dae`` visual meshes), ``fusestatic="false"`` (keep every link a body, so
    frames map one to one) and ``inertiafromgeom="false"`` (inertias from the URDF only,
    as Pinocchio reads them).
    """
    text = Path(path).read_text()
    if "package://" in text:
        share = example_robot_data_share()
        text = text.replace("package://", f"{share.as_posix()}/")
    block = (
        '<mujoco><compiler discardvisual="true" fusestatic="false" '
        'inertiafromgeom="false" angle="radian"/></mujoco>'
    )
    text, count = re.subn(r"(<robot\b[^>]*>)", lambda mt: mt.group(1) + block, text, count=1)
    if count != 1:
        raise TaskprioError(f"{str(path)!r} has no <robot> element")
    return text


def _fmt(values: ArrayLike) -> str:
    return " ".join(f"{float(x):.17g}" for x in np.ravel(np.asarray(values, dtype=float)))


def mjcf_from_model(model: pin.Model) -> str:
    """Generate an MJCF equivalent to a Pinocchio model (bodies, inertias, joints, gravity).

    Each Pinocchio joint becomes a MuJoCo body at the joint placement, holding a joint of the
    same name and the joint's total inertia (all bodies appended to it). Supported joints:
    revolute (about x, y, z or an unaligned axis), prismatic (likewise) and a free-flyer root.

    Raises:
        TaskprioError: a joint type MuJoCo has no one-to-one equivalent for here.
    """
    children: dict[int, list[int]] = {}
    for j in range(1, model.njoints):
        children.setdefault(int(model.parents[j]), []).append(j)

    def body(j: int, indent: str) -> list[str]:
        jm = model.joints[j]
        kind = jm.shortname()
        name = str(model.names[j])
        M = model.jointPlacements[j]
        quat = pin.Quaternion(M.rotation)
        lines = [
            f'{indent}<body name="{name}" pos="{_fmt(M.translation)}" '
            f'quat="{quat.w:.17g} {quat.x:.17g} {quat.y:.17g} {quat.z:.17g}">'
        ]
        lo = float(model.lowerPositionLimit[jm.idx_q]) if jm.nq == 1 else -math.inf
        hi = float(model.upperPositionLimit[jm.idx_q]) if jm.nq == 1 else math.inf
        rng = ""
        if math.isfinite(lo) and math.isfinite(hi) and abs(lo) < 1e10 and abs(hi) < 1e10:
            rng = f' limited="true" range="{lo:.17g} {hi:.17g}"'
        if kind == _FREE:
            if model.parents[j] != 0:
                raise TaskprioError(f"free flyer {name!r} must be the root joint for MuJoCo")
            lines.append(f'{indent}  <freejoint name="{name}"/>')
        elif kind in _HINGE:
            lines.append(
                f'{indent}  <joint name="{name}" type="hinge" axis="{_HINGE[kind]}"{rng}/>'
            )
        elif kind in _SLIDE:
            lines.append(
                f'{indent}  <joint name="{name}" type="slide" axis="{_SLIDE[kind]}"{rng}/>'
            )
        elif kind in ("JointModelRevoluteUnaligned", "JointModelPrismaticUnaligned"):
            jtype = "hinge" if "Revolute" in kind else "slide"
            axis = _fmt(jm.extract().axis)
            lines.append(f'{indent}  <joint name="{name}" type="{jtype}" axis="{axis}"{rng}/>')
        else:
            raise TaskprioError(
                f"joint {name!r} of type {kind} has no MuJoCo equivalent here; supported: "
                "revolute and prismatic (x, y, z, unaligned) and a free-flyer root"
            )
        inertia = model.inertias[j]
        if inertia.mass > 0.0:
            I = np.asarray(inertia.inertia)
            full = [I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]
            lines.append(
                f'{indent}  <inertial pos="{_fmt(inertia.lever)}" '
                f'mass="{inertia.mass:.17g}" fullinertia="{_fmt(full)}"/>'
            )
        for c in children.get(j, []):
            lines.extend(body(c, indent + "  "))
        lines.append(f"{indent}</body>")
        return lines

    g = np.asarray(model.gravity.linear)
    out = [
        f'<mujoco model="{model.name or "robot"}">',
        '  <compiler angle="radian" autolimits="true"/>',
        f'  <option gravity="{_fmt(g)}"/>',
        "  <worldbody>",
    ]
    for c in children.get(0, []):
        out.extend(body(c, "    "))
    out += ["  </worldbody>", "</mujoco>"]
    return "\n".join(out)


def _quat_wxyz_to_matrix(wxyz: Array) -> Array:
    w, x, y, z = wxyz
    return np.asarray(pin.Quaternion(w, x, y, z).normalized().toRotationMatrix())


class MujocoPlant:
    r"""The robot simulated by MuJoCo, with joints mapped by name to Pinocchio's order.

    Args:
        robot: the robot; loaded from ``robot.urdf_path`` if it has one, else from the MJCF
            generated by :func:`mjcf_from_model`.
        xml: an MJCF or URDF string to use instead (joints must carry the robot's names).
        timestep: largest MuJoCo step [s]; each control period is split into equal steps.
        integrator: ``"rk4"`` (default), ``"euler"``, ``"implicit"`` or ``"implicitfast"``.
        contacts: keep MuJoCo's contacts (default False: the rigid-body plant has none).
        joint_limits: keep MuJoCo's joint-limit constraints (default True).
        equality_constraints: keep the model file's equality constraints (default False;
            the URDF importer makes one of each ``<mimic>``, which Pinocchio ignores).
        damping, armature, frictionloss: override MuJoCo's per-dof values (scalar or (nv,) in
            Pinocchio order); None keeps those of the model file.
        check: verify the mapped model against Pinocchio's at construction.

    Raises:
        TaskprioError: the model does not compile, a joint is missing or of another type, or
            the check finds another robot (kinematics, mass matrix or gravity differ).
    """

    name = "mujoco"
    input_kind: CommandKind = "torque"

    def __init__(
        self,
        robot: Robot,
        *,
        xml: str | None = None,
        timestep: float = 1e-3,
        integrator: str = "rk4",
        contacts: bool = False,
        joint_limits: bool = True,
        equality_constraints: bool = False,
        damping: ArrayLike | None = None,
        armature: ArrayLike | None = None,
        frictionloss: ArrayLike | None = None,
        check: bool = True,
    ) -> None:
        if integrator not in MUJOCO_INTEGRATORS:
            raise TaskprioError(
                f"integrator {integrator!r} unknown; integrators are: "
                f"{', '.join(MUJOCO_INTEGRATORS)}"
            )
        if not (timestep > 0 and math.isfinite(timestep)):
            raise TaskprioError(f"timestep must be finite and > 0, got {timestep!r}")
        self.robot_model = robot.model
        self._pin_data = robot.model.createData()
        self.timestep = float(timestep)
        self.mj_model = self._load(robot, xml)
        m = self.mj_model
        m.opt.integrator = MUJOCO_INTEGRATORS[integrator]
        m.opt.gravity[:] = np.asarray(robot.model.gravity.linear)
        m.opt.enableflags |= int(mujoco.mjtEnableBit.mjENBL_ENERGY)
        if not contacts:
            m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
        if not joint_limits:
            m.jnt_limited[:] = 0
        if not equality_constraints:
            # MuJoCo's URDF importer turns <mimic> into an equality; Pinocchio (and so the
            # controller's model) keeps such joints independent.
            m.eq_active0[:] = 0
        self.mj_data = mujoco.MjData(m)
        self._map_joints(robot)
        for field, value in (
            ("dof_damping", damping),
            ("dof_armature", armature),
            ("dof_frictionloss", frictionloss),
        ):
            if value is not None:
                vals = np.broadcast_to(np.asarray(value, dtype=float), (robot.nv,))
                getattr(m, field)[self._dof_index] = vals
        if check:
            self.check(np.random.default_rng(0), robot)

    # ------------------------------------------------------------------ loading and mapping
    @staticmethod
    def _load(robot: Robot, xml: str | None) -> mujoco.MjModel:
        try:
            if xml is not None:
                text = xml
            elif robot.urdf_path is not None:
                text = urdf_for_mujoco(robot.urdf_path)
            else:
                text = mjcf_from_model(robot.model)
            spec = mujoco.MjSpec.from_string(text)
            is_urdf = "<robot" in text[:2000] and "<mujoco" not in text.split("<robot")[0]
            if robot.floating_base and is_urdf:
                spec.worldbody.first_body().add_freejoint()
            return spec.compile()
        except ValueError as e:
            raise TaskprioError(f"MuJoCo cannot load robot {robot.name!r}: {e}") from e

    def _map_joints(self, robot: Robot) -> None:
        m, model = self.mj_model, robot.model
        qadr: list[int] = []
        dadr: list[int] = []
        self._free: tuple[int, int] | None = None  # (MuJoCo qpos address, dof address)
        mj_names = [m.joint(i).name for i in range(m.njnt)]
        for j in range(1, model.njoints):
            jm = model.joints[j]
            name = str(model.names[j])
            kind = jm.shortname()
            if kind == _FREE:
                free = [i for i in range(m.njnt) if m.jnt_type[i] == mujoco.mjtJoint.mjJNT_FREE]
                if len(free) != 1:
                    raise TaskprioError(f"MuJoCo model has {len(free)} free joints, expected 1")
                self._free = (int(m.jnt_qposadr[free[0]]), int(m.jnt_dofadr[free[0]]))
                qa, da = self._free
                qadr += list(range(qa, qa + 7))
                dadr += list(range(da, da + 6))
                continue
            jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
            if jid < 0:
                raise TaskprioError(
                    f"joint {name!r} not in the MuJoCo model; its joints are: "
                    f"{', '.join(n for n in mj_names if n)}"
                )
            want = (
                mujoco.mjtJoint.mjJNT_HINGE
                if "JointModelR" in kind
                else mujoco.mjtJoint.mjJNT_SLIDE
                if "JointModelP" in kind
                else None
            )
            if want is None or jm.nq != 1 or m.jnt_type[jid] != want:
                raise TaskprioError(
                    f"joint {name!r}: Pinocchio {kind} does not match MuJoCo type "
                    f"{mujoco.mjtJoint(m.jnt_type[jid]).name}"
                )
            qadr.append(int(m.jnt_qposadr[jid]))
            dadr.append(int(m.jnt_dofadr[jid]))
        if len(dadr) != m.nv or len(qadr) != m.nq:
            raise TaskprioError(
                f"MuJoCo model has nq={m.nq}, nv={m.nv}; the robot maps {len(qadr)}, {len(dadr)}"
            )
        self._qpos_index = np.array(qadr, dtype=int)
        self._dof_index = np.array(dadr, dtype=int)

    # ------------------------------------------------------------------ state conversion
    def _set_state(self, q: Array, v: Array) -> None:
        d = self.mj_data
        qpos = q.copy()
        qvel = v.copy()
        if self._free is not None:
            x, y, z, w = q[3:7]
            qpos[3:7] = (w, x, y, z)
            R = np.asarray(pin.Quaternion(w, x, y, z).normalized().toRotationMatrix())
            qvel[:3] = R @ v[:3]
        d.qpos[self._qpos_index] = qpos
        d.qvel[self._dof_index] = qvel

    def _get_state(self) -> tuple[Array, Array]:
        d = self.mj_data
        q = np.array(d.qpos[self._qpos_index])
        v = np.array(d.qvel[self._dof_index])
        if self._free is not None:
            w, x, y, z = q[3:7] / np.linalg.norm(q[3:7])
            q[3:7] = (x, y, z, w)
            R = _quat_wxyz_to_matrix(np.array([w, x, y, z]))
            v[:3] = R.T @ v[:3]
        return q, v

    def _set_force(self, tau: Array) -> None:
        f = np.array(tau, dtype=float)
        if self._free is not None:
            q, _ = self._get_state()
            R = np.asarray(pin.Quaternion(q[6], q[3], q[4], q[5]).toRotationMatrix())
            f[:3] = R @ f[:3]
        self.mj_data.qfrc_applied[:] = 0.0
        self.mj_data.qfrc_applied[self._dof_index] = f

    # ------------------------------------------------------------------ the check
    def check(self, rng: np.random.Generator, robot: Robot) -> None:
        """Compare the mapped MuJoCo model with Pinocchio's at a random configuration.

        Checks, to :data:`MODEL_CHECK_RTOL` relative: the world position and axis of every
        1-DoF joint, the joint-space inertia (MuJoCo's armature removed) and the gravity
        torques. Leaves the MuJoCo state at that configuration.

        Raises:
            TaskprioError: naming the first mismatch.
        """
        model, data = robot.model, self._pin_data
        q = robot.random_configuration(rng)
        v = np.zeros(robot.nv)
        self._set_state(q, v)
        m, d = self.mj_model, self.mj_data
        mujoco.mj_forward(m, d)
        pin.forwardKinematics(model, data, q)
        pin.computeJointJacobians(model, data, q)
        scale = 1.0 + max(float(np.max(np.abs(d.xanchor))), 1.0)
        for j in range(1, model.njoints):
            jm = model.joints[j]
            if jm.shortname() == _FREE:
                continue
            name = str(model.names[j])
            jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
            col = np.asarray(pin.getJointJacobian(model, data, j, pin.LOCAL_WORLD_ALIGNED))[
                :, jm.idx_v
            ]
            hinge = m.jnt_type[jid] == mujoco.mjtJoint.mjJNT_HINGE
            axis = col[3:] if hinge else col[:3]
            pos = np.asarray(data.oMi[j].translation)
            if not hinge:
                # MuJoCo's anchor of a slide joint is where it sits at zero displacement.
                pos = pos - q[jm.idx_q] * axis
            if np.linalg.norm(pos - d.xanchor[jid]) > MODEL_CHECK_RTOL * scale:
                raise TaskprioError(
                    f"joint {name!r} is at {d.xanchor[jid]} in MuJoCo, {pos} in "
                    "Pinocchio: the models differ"
                )
            if np.linalg.norm(axis - d.xaxis[jid]) > MODEL_CHECK_RTOL:
                raise TaskprioError(
                    f"joint {name!r} has axis {d.xaxis[jid]} in MuJoCo, {axis} "
                    "in Pinocchio: the models differ"
                )
        full = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, full)
        Mmj = full[np.ix_(self._dof_index, self._dof_index)] - np.diag(
            m.dof_armature[self._dof_index]
        )
        Mpin = pin.crba(model, data, q)
        Mpin = np.triu(Mpin) + np.triu(Mpin, 1).T - np.diag(np.asarray(model.armature))
        gmj = np.array(d.qfrc_bias[self._dof_index])
        gpin = np.asarray(pin.computeGeneralizedGravity(model, data, q))
        if self._free is not None:
            # MuJoCo's free-joint rows/columns are [world linear; body angular]: map to body.
            R = np.asarray(data.oMi[1].rotation)
            T = np.eye(robot.nv)
            T[:3, :3] = R
            Mmj = T.T @ Mmj @ T
            gmj = T.T @ gmj
        err_m = float(np.max(np.abs(Mmj - Mpin)))
        if err_m > MODEL_CHECK_RTOL * max(float(np.max(np.abs(Mpin))), 1e-12):
            raise TaskprioError(
                f"mass matrices differ by {err_m:.3g} between MuJoCo and "
                "Pinocchio: the models differ"
            )
        err_g = float(np.max(np.abs(gmj - gpin)))
        if err_g > MODEL_CHECK_RTOL * max(float(np.max(np.abs(gpin))), 1.0):
            raise TaskprioError(
                f"gravity torques differ by {err_g:.3g} between MuJoCo and "
                "Pinocchio: the models differ"
            )

    # ------------------------------------------------------------------ Plant protocol
    def reset(self, q0: Array, v0: Array) -> None:
        """Set the state (Pinocchio conventions) and clear MuJoCo's warm starts."""
        mujoco.mj_resetData(self.mj_model, self.mj_data)
        self._set_state(np.asarray(q0, dtype=float), np.asarray(v0, dtype=float))
        mujoco.mj_forward(self.mj_model, self.mj_data)

    @property
    def state(self) -> tuple[Array, Array]:
        """Current (q, v) in Pinocchio's order and conventions (copies)."""
        return self._get_state()

    def step(self, command: Array, dt: float) -> tuple[Array, Array]:
        """Advance by dt [s] under the generalized force ``command`` (Pinocchio order, held)."""
        steps = max(1, math.ceil(dt / self.timestep - 1e-9))
        self.mj_model.opt.timestep = dt / steps
        for _ in range(steps):
            self._set_force(np.asarray(command, dtype=float))
            mujoco.mj_step(self.mj_model, self.mj_data)
        return self._get_state()

    def energy(self) -> float:
        """MuJoCo's kinetic plus potential energy of the current state [J]."""
        mujoco.mj_forward(self.mj_model, self.mj_data)
        return float(self.mj_data.energy[0] + self.mj_data.energy[1])
