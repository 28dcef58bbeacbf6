r"""Built-in robot builders: planar n-R arms, a 7-DoF anthropomorphic arm, serial snakes.

Every builder returns a :class:`taskprio.Robot` whose frames are named for what they are:
``joint{i}`` (the joints, 1-based), ``link{i}`` (the body frames) and ``ee`` (the tip).
Links are uniform rods or cylinders, so inertias follow closed forms:
a rod of mass m and length L about its centre has :math:`I = m L^2 / 12` about the axes
normal to it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike

from taskprio._validation import as_vector
from taskprio.errors import TaskprioError
from taskprio.robot import Robot

__all__ = ["BUILTIN_ROBOTS", "anthropomorphic7", "load", "planar", "snake"]

_AXIS_JOINTS = {"x": pin.JointModelRX, "y": pin.JointModelRY, "z": pin.JointModelRZ}


def _rod_inertia(mass: float, length: float, radius: float, axis: str) -> pin.Inertia:
    """Uniform solid cylinder along ``axis`` ('x' or 'z') starting at the body origin."""
    axial = 0.5 * mass * radius**2
    normal = mass * (3.0 * radius**2 + length**2) / 12.0
    if axis == "x":
        com, diag = np.array([length / 2, 0.0, 0.0]), [axial, normal, normal]
    else:
        com, diag = np.array([0.0, 0.0, length / 2]), [normal, normal, axial]
    return pin.Inertia(mass, com, np.diag(diag))


def _add_chain(
    model: pin.Model,
    parent: int,
    axes: Sequence[str],
    offsets: Sequence[np.ndarray],
    inertias: Sequence[pin.Inertia],
    tip: np.ndarray,
    limits: Sequence[tuple[float, float]] | None = None,
    first_index: int = 1,
) -> None:
    """Append revolute joints; joint i sits at offsets[i] in its parent's frame."""
    for i, (axis, off, inertia) in enumerate(zip(axes, offsets, inertias)):
        k = first_index + i
        lo, hi = limits[i] if limits is not None else (-math.pi, math.pi)
        jid = model.addJoint(
            parent,
            _AXIS_JOINTS[axis](),
            pin.SE3(np.eye(3), np.asarray(off, float)),
            f"joint{k}",
            np.array([50.0]),
            np.array([5.0]),
            np.array([lo]),
            np.array([hi]),
        )
        model.appendBodyToJoint(jid, inertia, pin.SE3.Identity())
        model.addJointFrame(jid)
        model.addBodyFrame(f"link{k}", jid, pin.SE3.Identity(), -1)
        parent = jid
    model.addFrame(
        pin.Frame("ee", parent, pin.SE3(np.eye(3), np.asarray(tip, float)), pin.FrameType.OP_FRAME)
    )


def planar(
    lengths: ArrayLike,
    masses: ArrayLike | None = None,
    *,
    gravity: Sequence[float] = (0.0, -9.81, 0.0),
    name: str | None = None,
) -> Robot:
    r"""A planar n-R arm in the x-y plane, joints about z, links along their x axes.

    Args:
        lengths: link lengths [m], all > 0.
        masses: link masses [kg]; each link is then a uniform thin rod (radius 1 cm) with its
            centre of mass at mid-length. Without masses the arm is kinematic only (dynamic
            quantities raise).
        gravity: gravity vector in the world [m/s^2]; by default along -y (a vertical plane).
        name: robot name (default ``planar{n}``).
    """
    ls = as_vector(lengths, "lengths")
    if ls.size == 0 or np.any(ls <= 0):
        raise TaskprioError(
            f"lengths must be a non-empty list of positive lengths, got {lengths!r}"
        )
    if masses is None:
        ms = np.zeros(ls.size)
    else:
        ms = as_vector(masses, "masses", size=ls.size)
        if np.any(ms <= 0):
            raise TaskprioError(f"masses must be positive, got {masses!r}")
    model = pin.Model()
    model.name = name or f"planar{ls.size}"
    offsets = [np.zeros(3)] + [np.array([float(length), 0.0, 0.0]) for length in ls[:-1]]
    inertias = [
        _rod_inertia(float(m), float(length), 0.01, "x") if m > 0 else pin.Inertia.Zero()
        for m, length in zip(ms, ls)
    ]
    _add_chain(model, 0, ["z"] * ls.size, offsets, inertias, np.array([ls[-1], 0.0, 0.0]))
    model.gravity = pin.Motion(np.asarray(gravity, float), np.zeros(3))
    return Robot(model, name=model.name)


#: Link lengths of the anthropomorphic arm [m]: base to shoulder, upper arm, forearm, hand.
ANTHROPOMORPHIC_LENGTHS = (0.34, 0.40, 0.40, 0.126)


def anthropomorphic7(*, name: str = "anthropomorphic7") -> Robot:
    r"""A 7-DoF anthropomorphic arm: spherical shoulder (z-y-z), elbow (y), spherical wrist (z-y-z).

    The kinematic layout of the KUKA LBR / Robotics Research arms that Chiaverini (1997) used:
    shoulder and wrist are spherical. With the elbow stretched (``joint4 = 0``) the wrist
    cannot move along the shoulder-wrist line: the 6 x 7 end-effector Jacobian drops to rank 5
    and the position Jacobian of ``wrist`` to rank 2. With ``joint2 = 0`` (or ``joint6 = 0``)
    the axes of joints 1 and 3 (5 and 7) coincide; either alone only removes the redundancy
    (six independent columns remain, rank 6), both together give rank 5. The arm is stretched
    along the world z axis at the neutral configuration. Links are aluminium-like cylinders
    (radius 5 cm) with masses 4, 4, 3, 2.7, 1.7, 1.8, 0.3 kg; joint limits +-170 deg (+-120 deg
    on joints 2, 4, 6). Frames ``elbow`` (at joint 4) and ``wrist`` (at joints 5-7) are added
    for elbow and wrist tasks.
    """
    d0, d1, d2, d3 = ANTHROPOMORPHIC_LENGTHS
    model = pin.Model()
    model.name = name
    axes = ["z", "y", "z", "y", "z", "y", "z"]
    offsets = [
        np.array([0.0, 0.0, d0]),
        np.zeros(3),
        np.array([0.0, 0.0, d1 / 2]),
        np.array([0.0, 0.0, d1 / 2]),
        np.array([0.0, 0.0, d2 / 2]),
        np.array([0.0, 0.0, d2 / 2]),
        np.zeros(3),
    ]
    seg = [d1 / 2, d1 / 2, d2 / 2, d2 / 2, 0.05, 0.05, d3]
    masses = [4.0, 4.0, 3.0, 2.7, 1.7, 1.8, 0.3]
    inertias = [_rod_inertia(m, s, 0.05, "z") for m, s in zip(masses, seg)]
    wide, narrow = math.radians(170), math.radians(120)
    limits = [(-wide, wide), (-narrow, narrow)] * 3 + [(-wide, wide)]
    _add_chain(model, 0, axes, offsets, inertias, np.array([0.0, 0.0, d3]), limits)
    model.addFrame(
        pin.Frame("elbow", model.getJointId("joint4"), pin.SE3.Identity(), pin.FrameType.OP_FRAME)
    )
    model.addFrame(
        pin.Frame("wrist", model.getJointId("joint6"), pin.SE3.Identity(), pin.FrameType.OP_FRAME)
    )
    return Robot(model, name=name)


def snake(
    n: int,
    *,
    link_length: float = 0.2,
    link_mass: float = 1.0,
    radius: float = 0.05,
    floating_base: bool = False,
    name: str | None = None,
) -> Robot:
    r"""A serial snake of n revolute joints alternating yaw (z) and pitch (y), links along x.

    Args:
        n: number of joints (>= 1).
        link_length: length of every link [m].
        link_mass: mass of every link [kg] (uniform cylinders of ``radius``).
        radius: radius of every link's cylinder [m] (for its inertia).
        floating_base: give the head link a free-flyer joint (a swimming snake); the head is
            then a body of its own, carried by the free flyer.
        name: robot name (default ``snake{n}``).
    """
    if int(n) != n or n < 1:
        raise TaskprioError(f"n must be a positive integer, got {n!r}")
    n = int(n)
    model = pin.Model()
    model.name = name or f"snake{n}"
    parent = 0
    head_offset = np.zeros(3)
    if floating_base:
        parent = model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "base")
        model.appendBodyToJoint(
            parent, _rod_inertia(link_mass, link_length, radius, "x"), pin.SE3.Identity()
        )
        model.addJointFrame(parent)
        model.addBodyFrame("head", parent, pin.SE3.Identity(), -1)
        head_offset = np.array([link_length, 0.0, 0.0])
    axes = ["z" if i % 2 == 0 else "y" for i in range(n)]
    offsets = [head_offset] + [np.array([link_length, 0.0, 0.0])] * (n - 1)
    inertias = [_rod_inertia(link_mass, link_length, radius, "x") for _ in range(n)]
    limits = [(-math.radians(90), math.radians(90))] * n
    _add_chain(model, parent, axes, offsets, inertias, np.array([link_length, 0.0, 0.0]), limits)
    model.gravity = pin.Motion(np.array([0.0, 0.0, -9.81]), np.zeros(3))
    return Robot(model, name=model.name)


#: Built-in robots loadable by name with :func:`load`, with a one-line description.
BUILTIN_ROBOTS = {
    "planar3": "planar 3-R arm, links 0.50/0.43/0.35 m, masses 30/25/20 kg (Nakamura 1987 setting)",
    "anthropomorphic7": "7-DoF anthropomorphic arm with spherical shoulder and wrist",
}


def load(name: str) -> Robot:
    """Load a robot by name.

    A built-in one (``planar3``, ``anthropomorphic7``, ``snake{n}``) or an example-robot-data
    robot (``panda``, ``ur5``, ``talos``, ``g1``, ...).
    """
    from taskprio.robot import EXAMPLE_ROBOTS

    if name == "planar3":
        return planar([0.50, 0.43, 0.35], [30.0, 25.0, 20.0], name="planar3")
    if name == "anthropomorphic7":
        return anthropomorphic7()
    if name.startswith("snake") and name[5:].isdigit():
        return snake(int(name[5:]))
    if name in EXAMPLE_ROBOTS:
        return Robot.from_example_robot_data(name)
    from taskprio.errors import UnknownNameError

    raise UnknownNameError("robot", name, [*BUILTIN_ROBOTS, "snake<n>", *EXAMPLE_ROBOTS])
