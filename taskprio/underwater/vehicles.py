r"""Underwater robots: Fossen single-hull vehicles, a vehicle-manipulator and a swimming snake.

All are :class:`~taskprio.underwater.model.UnderwaterModel` on a :class:`taskprio.Robot`
whose Pinocchio world is NED (gravity :math:`[0, 0, +g]`) and whose vehicle bodies use
Fossen's FRD axes (x forward, y starboard, z down). The free-flyer base is the frame
``base``; links of an arm or a snake are ``link{i}`` with joints ``joint{i}``; the tip of an
arm is ``ee``.

Parameter sources: REMUS 100 from Fossen's open-source simulator (``remus100``) with Lamb's
k-factors; BlueROV2 from Wu (2018, MSc thesis, Flinders University) as used by open
BlueROV2 models; the arm and the snake dimensions are ours (see each builder).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike

from taskprio._validation import as_matrix, as_vector, positive
from taskprio.errors import TaskprioError
from taskprio.robot import Robot
from taskprio.underwater.current import Current
from taskprio.underwater.model import UnderwaterModel, skew
from taskprio.underwater.parameters import (
    SEAWATER_DENSITY,
    Ellipsoid,
    LinkHydro,
    cylinder_link,
    spheroid_added_mass,
)
from taskprio.underwater.thrusters import Thruster, thrusters_from_matrix

__all__ = [
    "BLUEROV2_THRUSTER_MATRIX",
    "bluerov2_heavy",
    "bluerov2_manipulator",
    "eelume_snake",
    "fossen_vehicle",
    "mount_arm",
    "remus100",
]

#: Tolerance [m] on the agreement of r_g with the centre of mass implied by M_RB.
CG_TOL = 1e-6

#: BlueROV2 Heavy thruster configuration matrix, columns T1..T8, rows X Y Z K M N
#: (FRD body axes, moments about the body origin [m]).
BLUEROV2_THRUSTER_MATRIX = np.array(
    [
        [0.707, 0.707, -0.707, -0.707, 0.0, 0.0, 0.0, 0.0],
        [-0.707, 0.707, -0.707, 0.707, 0.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, 0.0, -1.0, 1.0, 1.0, -1.0],
        [0.06, -0.06, 0.06, -0.06, -0.218, -0.218, 0.218, 0.218],
        [0.06, 0.06, -0.06, -0.06, 0.120, -0.120, 0.120, -0.120],
        [-0.1888, 0.1888, 0.1888, -0.1888, 0.0, 0.0, 0.0, 0.0],
    ]
)
#: T200 thrust limits at 16 V, rounded [N]: reverse and forward.
BLUEROV2_THRUST_LIMITS = (-40.0, 50.0)
#: BlueROV2 Heavy outer dimensions 0.457 x 0.575 x 0.254 m, as an ellipsoid (MuJoCo plant).
BLUEROV2_SHAPE = Ellipsoid((0.2285, 0.2875, 0.127))


def _vehicle_model(name: str, inertia: pin.Inertia, gravity: float) -> pin.Model:
    model = pin.Model()
    model.name = name
    jid = model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "base_joint")
    model.appendBodyToJoint(jid, inertia, pin.SE3.Identity())
    model.addJointFrame(jid)
    model.addBodyFrame("base", jid, pin.SE3.Identity(), -1)
    model.gravity = pin.Motion(np.array([0.0, 0.0, gravity]), np.zeros(3))
    return model


def _inertia_from_mrb(M_RB: ArrayLike, r_g: ArrayLike) -> pin.Inertia:
    mrb = as_matrix(M_RB, "M_RB")
    if mrb.shape != (6, 6):
        raise TaskprioError(f"M_RB must be 6 x 6, got shape {mrb.shape}")
    if np.max(np.abs(mrb - mrb.T)) > 1e-9 * max(1.0, float(np.max(np.abs(mrb)))):
        raise TaskprioError("M_RB must be symmetric")
    m = float(mrb[0, 0])
    if m <= 0 or np.max(np.abs(mrb[:3, :3] - m * np.eye(3))) > 1e-9 * m:
        raise TaskprioError("M_RB[:3, :3] must be m * I with m > 0")
    msc = mrb[3:, :3]
    com = np.array([msc[2, 1], msc[0, 2], msc[1, 0]]) / m
    rg = as_vector(r_g, "r_g", size=3)
    if np.linalg.norm(com - rg) > CG_TOL:
        raise TaskprioError(
            f"M_RB implies the centre of gravity {com.tolist()} but r_g = {rg.tolist()}; build "
            "M_RB = pin.Inertia(m, r_g, I_g).matrix() (Fossen 2011 Eq. 3.44)"
        )
    sc = skew(com)
    inertia_g = mrb[3:, 3:] + m * sc @ sc
    if np.min(np.linalg.eigvalsh(0.5 * (inertia_g + inertia_g.T))) <= 0.0:
        raise TaskprioError("M_RB gives a rotational inertia about the CG that is not positive")
    return pin.Inertia(m, com, 0.5 * (inertia_g + inertia_g.T))


def fossen_vehicle(
    *,
    M_RB: ArrayLike,
    M_A: ArrayLike,
    D_linear: ArrayLike,
    D_quadratic: ArrayLike,
    weight: float,
    buoyancy: float,
    r_g: ArrayLike,
    r_b: ArrayLike,
    thrusters: Sequence[Thruster] = (),
    current: Current | None = None,
    shape: Ellipsoid | None = None,
    name: str = "vehicle",
) -> UnderwaterModel:
    r"""A single rigid hull from Fossen's coefficient matrices.

    The equations of motion (Fossen 2011, Eq. 10.1), body frame about the body origin, NED
    world, FRD axes:

    .. math::
        M_{RB}\dot\nu + C_{RB}(\nu)\nu + M_A \dot\nu_r + C_A(\nu_r)\nu_r
        + D_L \nu_r + D_Q (|\nu_r| \circ \nu_r) + g(\eta) = \tau

    with :math:`C_{RB}(\nu)\nu = \mathrm{crf}(\nu) M_{RB}\nu`,
    :math:`C_A(\nu_r)\nu_r = \mathrm{crf}(\nu_r) M_A \nu_r`,
    :math:`g = -[f_g + f_b; r_g \times f_g + r_b \times f_b]`,
    :math:`f_g = R^T[0, 0, W]`, :math:`f_b = -R^T[0, 0, B]`.

    Args:
        M_RB: rigid-body inertia (6, 6) about the body origin, consistent with ``r_g``
            (``pin.Inertia(m, r_g, I_g).matrix()``) [kg, kg m, kg m^2].
        M_A: added mass (6, 6), symmetric positive semidefinite (:math:`-X_{\dot u}, \dots`).
        D_linear: :math:`D_L` (6, 6), positive semidefinite.
        D_quadratic: :math:`D_Q` (6, 6), positive semidefinite, times :math:`|\nu_r|\circ\nu_r`.
        weight: W [N]; the model's gravity is W / m so the weight acts at r_g.
        buoyancy: B [N].
        r_g: centre of gravity in the body frame [m].
        r_b: centre of buoyancy in the body frame [m].
        thrusters: optional thrusters on frame ``base``.
        current: optional current.
        shape: optional hull ellipsoid (for the MuJoCo plant).
        name: robot name.

    Returns:
        an :class:`UnderwaterModel` with a free-flyer robot (frame ``base``, q = [p; quat],
        v = nu).
    """
    if not isinstance(name, str) or not name:
        raise TaskprioError(f"name must be a non-empty string, got {name!r}")
    inertia = _inertia_from_mrb(M_RB, r_g)
    w = positive(weight, "weight")
    model = _vehicle_model(name, inertia, w / inertia.mass)
    robot = Robot(model, name=name)
    hull = LinkHydro(
        "base",
        as_matrix(M_A, "M_A"),
        as_matrix(D_linear, "D_linear"),
        as_matrix(D_quadratic, "D_quadratic"),
        positive(buoyancy, "buoyancy", allow_zero=True),
        as_vector(r_b, "r_b", size=3),
        shape=shape,
        name="hull",
    )
    return UnderwaterModel(robot, [hull], thrusters, current=current, name=name)


#: REMUS 100 (Fossen's ``remus100``): length, diameter [m], sea-water density [kg/m^3].
REMUS_LENGTH, REMUS_DIAMETER, REMUS_RHO = 1.6, 0.19, 1026.0


def remus100(*, current: Current | None = None, gravity: float = 9.81) -> UnderwaterModel:
    r"""REMUS 100 as a neutrally buoyant prolate spheroid (Fossen's ``remus100`` parameters).

    :math:`m = \tfrac43 \pi \rho a b^2 = 31.03` kg (a = 0.8, b = 0.095 m),
    :math:`r_g = [0, 0, 0.02]`, :math:`r_b = 0`, W = B; added mass from Lamb's k-factors with
    :math:`r_{44} = 0.3`, diag(0.8389, 29.4376, 29.4376, 0.0336, 3.4262, 3.4262).
    Damping (ours, order of magnitude): axial drag :math:`\tfrac12\rho C_d\pi b^2`
    (:math:`C_d = 0.2`), cross-flow :math:`\tfrac12\rho C_{dc} 2b\,L` and
    :math:`\tfrac12\rho C_{dc} 2b\, a^4/2` in pitch and yaw (:math:`C_{dc} = 1`). One
    propeller along x at the tail (thrust in [-20, 40] N); fins are not modelled.
    """
    a, b, rho = 0.5 * REMUS_LENGTH, 0.5 * REMUS_DIAMETER, REMUS_RHO
    m = 4.0 / 3.0 * math.pi * rho * a * b * b
    inertia_g = np.diag([0.4 * m * b * b, 0.2 * m * (a * a + b * b), 0.2 * m * (a * a + b * b)])
    r_g = np.array([0.0, 0.0, 0.02])
    mrb = pin.Inertia(m, r_g, inertia_g).matrix()
    ma = spheroid_added_mass(REMUS_LENGTH, REMUS_DIAMETER, rho=rho, roll_factor=0.3)
    cross = 0.5 * rho * 1.0 * 2.0 * b
    dq = np.diag(
        [
            0.5 * rho * 0.2 * math.pi * b * b,
            cross * 2 * a,
            cross * 2 * a,
            0.0,
            cross * a**4 / 2,
            cross * a**4 / 2,
        ]
    )
    dl = np.diag([1.0, 5.0, 5.0, 0.5, 2.0, 2.0])
    prop = Thruster(
        "base", np.array([-a, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]), -20.0, 40.0, "propeller"
    )
    w = m * gravity
    return fossen_vehicle(
        M_RB=mrb,
        M_A=ma,
        D_linear=dl,
        D_quadratic=dq,
        weight=w,
        buoyancy=w,
        r_g=r_g,
        r_b=np.zeros(3),
        thrusters=[prop],
        current=current,
        shape=Ellipsoid((a, b, b)),
        name="remus100",
    )


#: BlueROV2 parameters (Wu 2018): mass [kg], weight and buoyancy [N], CG [m], inertia.
BLUEROV2_MASS, BLUEROV2_WEIGHT, BLUEROV2_BUOYANCY = 11.5, 112.8, 114.8
BLUEROV2_RG = (0.0, 0.0, 0.02)
BLUEROV2_INERTIA = (0.16, 0.16, 0.16)
#: SNAME derivatives of the BlueROV2 (Wu 2018): added mass, linear and quadratic damping.
BLUEROV2_ADDED = (-5.5, -12.7, -14.57, -0.12, -0.12, -0.12)
BLUEROV2_LINEAR = (-4.03, -6.22, -5.18, -0.07, -0.07, -0.07)
BLUEROV2_QUADRATIC = (-18.18, -21.66, -36.99, -1.55, -1.55, -1.55)


def _bluerov2_thrusters(frame: str = "base") -> list[Thruster]:
    lo, hi = BLUEROV2_THRUST_LIMITS
    return thrusters_from_matrix(frame, BLUEROV2_THRUSTER_MATRIX, min_thrust=lo, max_thrust=hi)


def _bluerov2_inertia() -> pin.Inertia:
    return pin.Inertia(BLUEROV2_MASS, np.asarray(BLUEROV2_RG), np.diag(BLUEROV2_INERTIA))


def bluerov2_heavy(*, current: Current | None = None) -> UnderwaterModel:
    """BlueROV2 Heavy (Wu 2018 parameters) with its eight thrusters (limits [-40, 50] N)."""
    mrb = _bluerov2_inertia().matrix()
    return fossen_vehicle(
        M_RB=mrb,
        M_A=-np.diag(BLUEROV2_ADDED),
        D_linear=-np.diag(BLUEROV2_LINEAR),
        D_quadratic=-np.diag(BLUEROV2_QUADRATIC),
        weight=BLUEROV2_WEIGHT,
        buoyancy=BLUEROV2_BUOYANCY,
        r_g=BLUEROV2_RG,
        r_b=np.zeros(3),
        thrusters=_bluerov2_thrusters(),
        current=current,
        shape=BLUEROV2_SHAPE,
        name="bluerov2_heavy",
    )


def _add_revolute(
    model: pin.Model,
    parent: int,
    axis: str,
    placement: pin.SE3,
    index: int,
    inertia: pin.Inertia,
    limit: float,
    effort: float,
    speed: float,
) -> int:
    joint = {"x": pin.JointModelRX, "y": pin.JointModelRY, "z": pin.JointModelRZ}[axis]()
    jid = model.addJoint(
        parent,
        joint,
        placement,
        f"joint{index}",
        np.array([effort]),
        np.array([speed]),
        np.array([-limit]),
        np.array([limit]),
    )
    model.appendBodyToJoint(jid, inertia, pin.SE3.Identity())
    model.addJointFrame(jid)
    model.addBodyFrame(f"link{index}", jid, pin.SE3.Identity(), -1)
    return jid


#: Arm of the vehicle-manipulator (ours, Reach-Alpha-like): joint axes, link lengths [m],
#: link radius [m], link mass [kg] (aluminium tubes, about 1.5x their displaced mass).
ARM_AXES = ("z", "y", "y", "x")
ARM_LENGTHS = (0.10, 0.25, 0.20, 0.10)
ARM_RADIUS = 0.025
ARM_MASS_RATIO = 1.5
#: Arm mount on the vehicle (front, under the hull) in the base frame [m].
ARM_MOUNT = (0.20, 0.0, 0.15)


def _add_arm(model: pin.Model, rho: float, gravity: float) -> list[LinkHydro]:
    """Append the arm of :func:`bluerov2_manipulator` to the free-flyer body of ``model``.

    Adds ``joint1`` .. ``joint4``, ``link1`` .. ``link4`` and the tip frame ``ee``, and
    returns the links' hydrodynamics (weights and buoyancies with ``gravity`` [m/s^2]).
    """
    parent = 1
    placement = pin.SE3(np.eye(3), np.asarray(ARM_MOUNT, float))
    links: list[LinkHydro] = []
    for i, (axis, length) in enumerate(zip(ARM_AXES, ARM_LENGTHS), start=1):
        hydro = cylinder_link(
            f"link{i}", radius=ARM_RADIUS, length=length, rho=rho, gravity=gravity, n_strips=4
        )
        mass = ARM_MASS_RATIO * hydro.buoyancy / gravity
        inertia = _tube_inertia(mass, ARM_RADIUS, length)
        parent = _add_revolute(
            model, parent, axis, placement, i, inertia, math.radians(170), 20.0, 2.0
        )
        placement = pin.SE3(np.eye(3), np.array([length, 0.0, 0.0]))
        links.append(hydro)
    model.addFrame(
        pin.Frame(
            "ee",
            parent,
            pin.SE3(np.eye(3), np.array([ARM_LENGTHS[-1], 0, 0])),
            pin.FrameType.OP_FRAME,
        )
    )
    return links


def bluerov2_manipulator(
    *, current: Current | None = None, rho: float = SEAWATER_DENSITY, gravity: float = 9.81
) -> UnderwaterModel:
    r"""BlueROV2 Heavy carrying a 4-DoF arm of cylinder links (nq = 11, nv = 10).

    The arm (ours, like a Reach Alpha 5 without its jaws) is mounted at
    :data:`ARM_MOUNT` under the front of the hull: joint 1 about the body z axis (yaw),
    joints 2 and 3 about y (pitch), joint 4 about x (wrist roll), links along x of radius
    2.5 cm and lengths 0.10, 0.25, 0.20, 0.10 m, each 1.5 times as heavy as the water it
    displaces, with strip-theory added mass and drag (:func:`cylinder_link`). Joint limits
    +-170 deg, torque limits 20 N m. The vehicle is the BlueROV2 of :func:`bluerov2_heavy`
    (its Fossen table on frame ``base``) with its eight thrusters; its weight is
    :math:`m g` (one gravity for every body). :func:`mount_arm` puts the same arm on
    another hull.
    """
    rho, gravity = positive(rho, "rho"), positive(gravity, "gravity")
    model = _vehicle_model("bluerov2_manipulator", _bluerov2_inertia(), gravity)
    hull = LinkHydro.from_sname(
        "base",
        added_mass=BLUEROV2_ADDED,
        linear=BLUEROV2_LINEAR,
        quadratic=BLUEROV2_QUADRATIC,
        buoyancy=BLUEROV2_BUOYANCY,
        shape=BLUEROV2_SHAPE,
        name="hull",
    )
    links = [hull, *_add_arm(model, rho, gravity)]
    robot = Robot(model, name="bluerov2_manipulator")
    return UnderwaterModel(
        robot, links, _bluerov2_thrusters(), current=current, name="bluerov2_manipulator"
    )


def mount_arm(
    vehicle: UnderwaterModel, *, rho: float = SEAWATER_DENSITY, name: str | None = None
) -> UnderwaterModel:
    r"""The arm of :func:`bluerov2_manipulator` mounted on a single-hull vehicle.

    ``vehicle`` is one rigid hull on a free flyer (frame ``base``), e.g. from
    :func:`fossen_vehicle`; the result keeps its inertia, its hydrodynamics (Fossen table),
    its thrusters and its current, and adds the 4-DoF arm at :data:`ARM_MOUNT` in the
    hull's body frame (nq = 11, nv = 10, tip frame ``ee``). Pinocchio has one gravity for
    every body, so the arm's weights and buoyancies use the hull's :math:`g = W / m`
    (:func:`fossen_vehicle`); with :math:`W = m \cdot 9.81` N and the BlueROV2's
    coefficients it is :func:`bluerov2_manipulator`.

    Args:
        vehicle: the hull (one free-flyer body, one :class:`LinkHydro` on ``base``).
        rho: water density for the arm's buoyancy and added mass [kg/m^3].
        name: robot name (default the vehicle's).

    Raises:
        TaskprioError: ``vehicle`` is not a single hull on a free flyer.
    """
    if not isinstance(vehicle, UnderwaterModel):
        raise TaskprioError(f"vehicle must be an UnderwaterModel, got {type(vehicle).__name__}")
    hull_model = vehicle.robot.model
    if (
        hull_model.njoints != 2
        or hull_model.nq != 7
        or [link.frame for link in vehicle.links] != ["base"]
    ):
        raise TaskprioError(
            f"vehicle {vehicle.name!r} must be a single hull on a free flyer (frame 'base', "
            f"one hydrodynamic link), got nq = {hull_model.nq} and links "
            f"{[link.frame for link in vehicle.links]}"
        )
    label = vehicle.name if name is None else name
    if not isinstance(label, str) or not label:
        raise TaskprioError(f"name must be a non-empty string, got {label!r}")
    rho = positive(rho, "rho")
    gravity = float(hull_model.gravity.linear[2])
    model = _vehicle_model(label, hull_model.inertias[1], gravity)
    links = [vehicle.links[0], *_add_arm(model, rho, gravity)]
    return UnderwaterModel(
        Robot(model, name=label), links, vehicle.thrusters, current=vehicle.current, name=label
    )


def _tube_inertia(mass: float, radius: float, length: float, drop: float = 0.0) -> pin.Inertia:
    """Uniform cylinder along x from 0 to ``length``, centre of mass lowered by ``drop``."""
    axial = 0.5 * mass * radius**2
    normal = mass * (3.0 * radius**2 + length**2) / 12.0
    return pin.Inertia(mass, np.array([0.5 * length, 0.0, drop]), np.diag([axial, normal, normal]))


#: Snake links (ours, Eelume-like): radius, length [m]; centre of gravity below the centre
#: of buoyancy by SNAKE_CG_DROP [m] (passive roll and pitch stability).
SNAKE_RADIUS, SNAKE_LENGTH, SNAKE_CG_DROP = 0.1, 0.6, 0.01
#: Snake thrust limits [N].
SNAKE_THRUST = 50.0
#: Snake joint torque limit [N m].
SNAKE_JOINT_TORQUE = 500.0


def eelume_snake(
    n_links: int = 9,
    *,
    current: Current | None = None,
    rho: float = SEAWATER_DENSITY,
    gravity: float = 9.81,
) -> UnderwaterModel:
    r"""An Eelume-like swimming snake: n_links neutrally buoyant cylinder links, thrusters.

    Link 1 (frame ``base``, the head) carries the free flyer; joints ``joint1`` ..
    ``joint{n-1}`` alternate yaw (z) and pitch (y); every link is a cylinder of radius
    0.1 m and length 0.6 m along x, of mass equal to its displaced mass (19.3 kg) with the
    centre of gravity 1 cm below the centre of buoyancy, strip-theory added mass and drag.
    Thrusters (Eelume places them on a middle "thruster module" and at the ends), limits
    +-50 N: on the head a sway and a heave thruster; on the middle link two surge thrusters
    (at y = +-0.1 m) and a heave thruster (at y = 0.1 m); on the tail link a sway and a
    heave thruster. The head wrench map has full rank 6 in the straight configuration.
    Joint torque limits 500 N m (the links are 19 kg plus as much added mass), joint
    limits +-90 deg.
    """
    if (
        isinstance(n_links, bool)
        or not isinstance(n_links, int | np.integer)
        or not 2 <= n_links <= 20
    ):
        raise TaskprioError(f"n_links must be an integer in [2, 20], got {n_links!r}")
    n = int(n_links)
    rho, gravity = positive(rho, "rho"), positive(gravity, "gravity")
    r, L = SNAKE_RADIUS, SNAKE_LENGTH
    hydro0 = cylinder_link("base", radius=r, length=L, rho=rho, gravity=gravity)
    mass = hydro0.buoyancy / gravity
    inertia = _tube_inertia(mass, r, L, SNAKE_CG_DROP)
    model = _vehicle_model("eelume_snake", inertia, gravity)
    links = [hydro0]
    parent = 1
    for i in range(1, n):
        axis = "z" if i % 2 == 1 else "y"
        parent = _add_revolute(
            model,
            parent,
            axis,
            pin.SE3(np.eye(3), np.array([L, 0.0, 0.0])),
            i,
            inertia,
            math.radians(90),
            SNAKE_JOINT_TORQUE,
            3.0,
        )
        links.append(cylinder_link(f"link{i}", radius=r, length=L, rho=rho, gravity=gravity))
    model.addFrame(
        pin.Frame(
            "tail_tip", parent, pin.SE3(np.eye(3), np.array([L, 0.0, 0.0])), pin.FrameType.OP_FRAME
        )
    )
    mid, tail = f"link{n // 2}", f"link{n - 1}"
    x = 0.5 * L
    lim = SNAKE_THRUST
    thrusters = [
        Thruster(
            "base", np.array([0.1, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), -lim, lim, "head_sway"
        ),
        Thruster(
            "base", np.array([0.1, r, 0.0]), np.array([0.0, 0.0, 1.0]), -lim, lim, "head_heave"
        ),
        Thruster(mid, np.array([x, r, 0.0]), np.array([1.0, 0.0, 0.0]), -lim, lim, "surge_port"),
        Thruster(
            mid, np.array([x, -r, 0.0]), np.array([1.0, 0.0, 0.0]), -lim, lim, "surge_starboard"
        ),
        Thruster(mid, np.array([x, r, 0.0]), np.array([0.0, 0.0, 1.0]), -lim, lim, "mid_heave"),
        Thruster(
            tail, np.array([0.5, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), -lim, lim, "tail_sway"
        ),
        Thruster(
            tail, np.array([0.5, -r, 0.0]), np.array([0.0, 0.0, 1.0]), -lim, lim, "tail_heave"
        ),
    ]
    robot = Robot(model, name="eelume_snake")
    return UnderwaterModel(robot, links, thrusters, current=current, name="eelume_snake")
