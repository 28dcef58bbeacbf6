r"""MuJoCo with its ellipsoid fluid model, as a plant independent of taskprio's model.

:func:`mjcf_from_model` writes an MJCF of the robot of an
:class:`~taskprio.underwater.model.UnderwaterModel`: one body per Pinocchio joint (a
``freejoint`` for a floating base, hinges for revolute joints), the rigid inertias of the
Pinocchio model, and for every link with a ``shape`` an ellipsoid geom with
``fluidshape="ellipsoid"``. The world is NED in MuJoCo too (``gravity="0 0 9.81"``): the
fluid model does not care where "down" is, so no frame conversion is needed.

MuJoCo's fluid model is *not* Fossen's, and its traps (reference page) are handled so:

- ``density`` adds no buoyancy: buoyancy is applied each step as an external force
  (``xfrc_applied``) at the centre of buoyancy.
- its added mass (virtual mass of the ellipsoid, Lamb's factors) enters only through the
  velocity (gyroscopic, Munk) terms, not :math:`-M_A \dot v`: transients differ, so compare
  steady states.
- its drag is along the velocity with a projected area, not a diagonal per-axis law; along
  a principal axis it is :math:`-d |v| v` with d from :func:`ellipsoid_axis_drag` (Kutta
  lift and Magnus force off), which is what a taskprio twin puts in :math:`D_Q`.

Thrusters and the base part of a generalized-force command are applied through
``xfrc_applied`` too, joint torques through ``qfrc_applied``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_vector, positive
from taskprio.errors import TaskprioError
from taskprio.sim.base import CommandKind
from taskprio.underwater.allocation import ThrustAllocator
from taskprio.underwater.model import UnderwaterModel

__all__ = ["MujocoFluidPlant", "ellipsoid_axis_drag", "mjcf_from_model"]

Array = NDArray[np.float64]

#: MuJoCo fluidcoef defaults are [C_blunt, C_slender, C_ang, C_Kutta, C_Magnus] =
#: [0.5, 0.25, 1.5, 1.0, 1.0]; Kutta lift and Magnus force have no counterpart in
#: Fossen's model, so they are off by default here.
DEFAULT_FLUIDCOEF = (0.5, 0.25, 1.5, 0.0, 0.0)

_HINGE_AXES = {"JointModelRX": "1 0 0", "JointModelRY": "0 1 0", "JointModelRZ": "0 0 1"}


def ellipsoid_axis_drag(
    semi_axes: Sequence[float],
    axis: int,
    *,
    rho: float,
    blunt: float = DEFAULT_FLUIDCOEF[0],
    slender: float = DEFAULT_FLUIDCOEF[1],
) -> float:
    r"""MuJoCo's quadratic drag coefficient for motion along a principal axis [kg/m].

    MuJoCo's ellipsoid model drags with
    :math:`f = -\rho\,[C_{blunt} A_{proj} + C_{slender}(A_{max} - A_{proj})]\,|v|\,v`
    (no factor 1/2: measured on ``qfrc_fluid``; MuJoCo's default :math:`C_{blunt} = 0.5`
    is a classical :math:`C_D = 1`), with :math:`A_{proj} = \pi \prod_{k \ne axis} s_k`
    and :math:`A_{max}` the largest projected area, :math:`\pi` times the two largest
    semi-axes. Returns d such that :math:`f = -d\,|v|\,v`.
    """
    s = [float(x) for x in semi_axes]
    if len(s) != 3 or axis not in (0, 1, 2):
        raise TaskprioError("semi_axes must have 3 entries and axis be 0, 1 or 2")
    others = [s[k] for k in range(3) if k != axis]
    largest = sorted(s)[1:]
    a_proj = math.pi * others[0] * others[1]
    a_max = math.pi * largest[0] * largest[1]
    return rho * (blunt * a_proj + slender * (a_max - a_proj))


def _fmt(a: ArrayLike) -> str:
    return " ".join(f"{float(x):.12g}" for x in np.ravel(a))


def _quat_wxyz(rot: Array) -> Array:
    q = pin.Quaternion(rot)
    return np.array([q.w, q.x, q.y, q.z])


def mjcf_from_model(
    model: UnderwaterModel,
    *,
    rho: float = 1025.0,
    timestep: float = 0.002,
    fluidcoef: Sequence[float] = DEFAULT_FLUIDCOEF,
) -> str:
    """The MJCF text of the robot of ``model`` with ellipsoid fluid geoms (see module doc)."""
    pm = model.robot.model
    geoms: dict[int, list[str]] = {j: [] for j in range(pm.njoints)}
    for link in model.links:
        if link.shape is None:
            continue
        frame = pm.frames[model.robot.frame_id(link.frame)]
        pose = frame.placement
        center = pose.act(np.asarray(link.shape.center, float))
        geoms[frame.parentJoint].append(
            f'<geom type="ellipsoid" size="{_fmt(link.shape.semi_axes)}" pos="{_fmt(center)}" '
            f'quat="{_fmt(_quat_wxyz(pose.rotation))}" fluidshape="ellipsoid" '
            f'fluidcoef="{_fmt(fluidcoef)}" contype="0" conaffinity="0" mass="0"/>'
        )
    children: dict[int, list[int]] = {j: [] for j in range(pm.njoints)}
    for j in range(1, pm.njoints):
        children[pm.parents[j]].append(j)

    def body(j: int, indent: str) -> str:
        jm = pm.joints[j]
        place = pm.jointPlacements[j]
        inertia = pm.inertias[j]
        name = pm.names[j]
        kind = jm.shortname()
        if kind == "JointModelFreeFlyer":
            joint = "<freejoint/>"
        elif kind in _HINGE_AXES:
            joint = f'<joint name="{name}" type="hinge" axis="{_HINGE_AXES[kind]}"/>'
        else:
            raise TaskprioError(f"joint {name!r} of type {kind} has no MJCF counterpart here")
        i = np.asarray(inertia.inertia)
        full = [i[0, 0], i[1, 1], i[2, 2], i[0, 1], i[0, 2], i[1, 2]]
        lines = [
            f'{indent}<body name="{name}" pos="{_fmt(place.translation)}" '
            f'quat="{_fmt(_quat_wxyz(place.rotation))}">',
            f"{indent}  {joint}",
            f'{indent}  <inertial pos="{_fmt(inertia.lever)}" mass="{inertia.mass:.12g}" '
            f'fullinertia="{_fmt(full)}"/>',
        ]
        lines += [f"{indent}  {g}" for g in geoms[j]]
        lines += [body(c, indent + "  ") for c in children[j]]
        lines.append(f"{indent}</body>")
        return "\n".join(lines)

    g = model.gravity_acceleration
    bodies = "\n".join(body(c, "    ") for c in children[0])
    return (
        f'<mujoco model="{model.name}">\n'
        f'  <option timestep="{timestep}" integrator="RK4" gravity="0 0 {g:.12g}" '
        f'density="{rho:.12g}" viscosity="0"/>\n'
        f"  <worldbody>\n{bodies}\n  </worldbody>\n</mujoco>\n"
    )


class MujocoFluidPlant:
    """A MuJoCo simulation of an underwater model's robot with MuJoCo's fluid forces.

    Implements :class:`taskprio.sim.base.Plant` with the state in Pinocchio's conventions
    (q = [p; quat xyzw; q_J], v = [body twist; qdot_J]), converted to MuJoCo's
    (quat wxyz, world-frame linear velocity) at the boundary.

    Args:
        model: the taskprio model whose robot, buoyancy, thrusters and current to use
            (its added mass and damping are *not* used: MuJoCo's own fluid model replaces
            them, from the links' ``shape`` ellipsoids).
        rho: fluid density [kg/m^3].
        timestep: MuJoCo time step [s].
        fluidcoef: MuJoCo's five ellipsoid-model coefficients.
        actuation: ``"generalized"`` or ``"thrusters"`` as for
            :class:`~taskprio.underwater.plant.UnderwaterPlant`.
        allocator: allocator for ``"thrusters"`` (default: the model's limits, one group).

    Attributes:
        last_tau: generalized force of the last step's loads at its start (thrusters and
            command; nv,), as :class:`~taskprio.underwater.plant.UnderwaterPlant` reports.
        last_thrust: thrusts of the last step (p,) [N].

    Raises:
        TaskprioError: the model has a current (MuJoCo's ``wind`` could carry a constant one,
            not implemented here) or thrusters are asked for without any.
    """

    input_kind: CommandKind = "torque"

    def __init__(
        self,
        model: UnderwaterModel,
        *,
        rho: float = 1025.0,
        timestep: float = 0.002,
        fluidcoef: Sequence[float] = DEFAULT_FLUIDCOEF,
        actuation: str = "generalized",
        allocator: ThrustAllocator | None = None,
    ) -> None:
        import mujoco

        if not model.current.is_constant:
            raise TaskprioError("MujocoFluidPlant supports a constant current only")
        if actuation not in ("generalized", "thrusters"):
            raise TaskprioError(
                f"actuation {actuation!r} unknown; actuations are: generalized, thrusters"
            )
        if actuation == "thrusters" and model.n_thrusters == 0:
            raise TaskprioError(f"model {model.name!r} has no thrusters")
        self._mj = mujoco
        self.model = model
        self.actuation = actuation
        self.xml = mjcf_from_model(model, rho=rho, timestep=timestep, fluidcoef=fluidcoef)
        try:
            self.mj_model = mujoco.MjModel.from_xml_string(self.xml)
        except ValueError as e:
            raise TaskprioError(f"MuJoCo rejected the generated MJCF: {e}") from e
        # A constant current is the wind of MuJoCo's fluid model (velocity of the medium).
        self.mj_model.opt.wind[:] = model.current.velocity(0.0)
        self.mj_data = mujoco.MjData(self.mj_model)
        self.allocator = allocator or (
            ThrustAllocator.for_model(model) if model.n_thrusters else None
        )
        pm = model.robot.model
        self._floating = model.floating_base
        self._body_of_joint = {
            j: mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, pm.names[j])
            for j in range(1, pm.njoints)
        }
        self._frames = {}
        for link in model.links:
            fr = pm.frames[model.robot.frame_id(link.frame)]
            self._frames[link.frame] = (self._body_of_joint[fr.parentJoint], fr.placement)
        for t in model.thrusters:
            fr = pm.frames[model.robot.frame_id(t.frame)]
            self._frames[t.frame] = (self._body_of_joint[fr.parentJoint], fr.placement)
        self.timestep = positive(timestep, "timestep")
        self.last_thrust = np.zeros(model.n_thrusters)
        self.last_tau = np.zeros(model.nv)

    @property
    def t(self) -> float:
        """Simulated time [s]."""
        return float(self.mj_data.time)

    def reset(self, q0: ArrayLike, v0: ArrayLike, t0: float | None = None) -> None:
        """Set the state from Pinocchio-convention (q, v) (and optionally the time [s])."""
        q = self.model.robot.check_configuration(q0)
        v = as_vector(v0, "v0", size=self.model.nv)
        d = self.mj_data
        self._mj.mj_resetData(self.mj_model, d)
        if self._floating:
            rot = pin.Quaternion(q[6], q[3], q[4], q[5]).toRotationMatrix()
            d.qpos[:3] = q[:3]
            d.qpos[3:7] = [q[6], q[3], q[4], q[5]]
            d.qpos[7:] = q[7:]
            d.qvel[:3] = rot @ v[:3]
            d.qvel[3:] = v[3:]
        else:
            d.qpos[:] = q
            d.qvel[:] = v
        if t0 is not None:
            d.time = float(t0)
        self._mj.mj_forward(self.mj_model, d)

    @property
    def q(self) -> Array:
        """Current configuration in Pinocchio's conventions (a new array)."""
        return self.state()[0]

    @property
    def v(self) -> Array:
        """Current velocity in Pinocchio's conventions (a new array)."""
        return self.state()[1]

    def state(self) -> tuple[Array, Array]:
        """The state in Pinocchio's conventions (q, v)."""
        d = self.mj_data
        q = np.array(d.qpos, dtype=float)
        v = np.array(d.qvel, dtype=float)
        if self._floating:
            w, x, y, z = q[3:7]
            q[3:7] = [x, y, z, w]
            rot = np.array(d.xmat[self._body_of_joint[1]]).reshape(3, 3)
            v[:3] = rot.T @ v[:3]
        return q, v

    def _world_pose(self, frame: str) -> tuple[int, Array, Array]:
        body, placement = self._frames[frame]
        d = self.mj_data
        rot_b = np.array(d.xmat[body]).reshape(3, 3)
        pos = np.array(d.xpos[body]) + rot_b @ placement.translation
        return body, pos, rot_b @ placement.rotation

    def _apply(self, body: int, point: Array, force: Array, torque: Array) -> None:
        d = self.mj_data
        com = np.array(d.xipos[body])
        d.xfrc_applied[body, :3] += force
        d.xfrc_applied[body, 3:] += torque + np.cross(point - com, force)

    def _loads(self, command: Array, thrust: Array | None) -> None:
        d = self.mj_data
        d.xfrc_applied[:] = 0.0
        d.qfrc_applied[:] = 0.0
        nb = 6 if self._floating else 0
        for link in self.model.links:
            if link.buoyancy:
                body, pos, rot = self._world_pose(link.frame)
                point = pos + rot @ link.center_of_buoyancy
                self._apply(body, point, np.array([0.0, 0.0, -link.buoyancy]), np.zeros(3))
        if thrust is not None:
            for t, u in zip(self.model.thrusters, thrust):
                body, pos, rot = self._world_pose(t.frame)
                self._apply(body, pos + rot @ t.position, rot @ t.direction * u, np.zeros(3))
        elif nb:
            body = self._body_of_joint[1]
            rot_b = np.array(d.xmat[body]).reshape(3, 3)
            self._apply(body, np.array(d.xpos[body]), rot_b @ command[:3], rot_b @ command[3:6])
        d.qfrc_applied[nb:] = command[nb:]

    def step(self, command: ArrayLike, dt: float) -> tuple[Array, Array]:
        """Advance by dt [s] (a whole number of MuJoCo steps) under the command."""
        cmd = as_vector(command, "command", size=self.model.nv).copy()
        dt = positive(dt, "dt")
        n = max(1, round(dt / self.timestep))
        thrust = None
        if self.actuation == "thrusters":
            assert self.allocator is not None
            q, _ = self.state()
            b = self.model.thruster_matrix(q)
            nb = 6 if self._floating else self.model.nv
            thrust = self.allocator.allocate(b[:nb], cmd[:nb]).thrust
            cmd[nb:] -= b[nb:] @ thrust
            # the base rows come from the thrusters alone (for a fixed base: all rows)
            cmd[:nb] = 0.0
            self.last_thrust = thrust
            self.last_tau = b @ thrust + cmd
        else:
            self.last_tau = cmd.copy()
        for _ in range(n):
            self._loads(cmd, thrust)
            self._mj.mj_step(self.mj_model, self.mj_data)
        q, v = self.state()
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(v))):
            raise TaskprioError(f"MuJoCo plant diverged at t = {self.t:.4f} s")
        return q, v

    def energy(self) -> float:
        """Rigid-body kinetic plus gravity and buoyancy potential energy [J].

        MuJoCo's fluid model has no energy of the fluid, so this is not conserved even ideally.
        """
        q, v = self.state()
        pm = self.model.robot.model
        pd = pm.createData()
        kinetic = float(pin.computeKineticEnergy(pm, pd, q, v))
        potential = self.model.potential_energy(q)
        return kinetic + potential
