"""MuJoCo twins of the benchmark robots, for mink (``mujoco`` is imported on first call).

The twins carry the same joint ranges as the Pinocchio models (the URDF ``<limit>`` tags, or
the snake's +-90 degrees), so that a configuration limit means the same on both sides.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import pinocchio as pin

from taskprio.robot import example_robot_data_share, example_robot_path
from taskprio.tasks.collision import Obstacle


def mjcf_from_example_robot(
    name: str, *, floating: bool, obstacles: Sequence[Obstacle] = ()
) -> Any:
    """MuJoCo model of an example-robot-data URDF (visual meshes dropped, static bodies kept).

    Args:
        name: example-robot-data robot (``"panda"``, ``"talos"``, ``"g1"``, ...).
        floating: add a free joint to the root body.
        obstacles: static obstacles added to the world as geoms of the same name, shape, size
            and pose (a box's size is given to MuJoCo as half sides, a capsule's as radius and
            half length; both have their axis along the obstacle's z).

    Returns:
        The compiled ``mujoco.MjModel``.
    """
    import mujoco

    path, _ = example_robot_path(name)
    share = example_robot_data_share()
    urdf = path.read_text()
    urdf = urdf.replace("package://", f"{share}/")
    head = '<mujoco><compiler discardvisual="true" fusestatic="false"/></mujoco>'
    i = urdf.index("<robot")
    j = urdf.index(">", i) + 1
    urdf = urdf[:j] + head + urdf[j:]
    spec = mujoco.MjSpec.from_string(urdf)
    if floating:
        spec.worldbody.first_body().add_freejoint()
    kinds = {"sphere": mujoco.mjtGeom.mjGEOM_SPHERE, "box": mujoco.mjtGeom.mjGEOM_BOX}
    kinds["capsule"] = mujoco.mjtGeom.mjGEOM_CAPSULE
    for ob in obstacles:
        T = ob.placement()
        size = [0.5 * v for v in ob.size] if ob.shape == "box" else list(ob.size)
        if ob.shape == "capsule":
            size[1] *= 0.5
        q = pin.Quaternion(T.rotation)
        spec.worldbody.add_geom(
            name=ob.name,
            type=kinds[ob.shape],
            size=[*size, 0.0, 0.0][:3],
            pos=T.translation.tolist(),
            quat=[q.w, q.x, q.y, q.z],
        )
    return spec.compile()


def mjcf_snake(n: int, link_length: float = 0.2, radius: float = 0.05) -> Any:
    """MuJoCo twin of :func:`taskprio.models.snake`: yaw/pitch hinges, links along x.

    Args:
        n: number of joints.
        link_length: length of a link [m].
        radius: capsule radius [m].

    Returns:
        The compiled ``mujoco.MjModel`` (joints ``joint1..n`` limited to +-90 degrees, an
        ``ee`` site at the tip).
    """
    import mujoco

    inner = f'<site name="ee" pos="{link_length} 0 0"/>'
    for k in range(n, 0, -1):
        axis = "0 0 1" if (k - 1) % 2 == 0 else "0 1 0"
        pos = "0 0 0" if k == 1 else f"{link_length} 0 0"
        inner = (
            f'<body name="link{k}" pos="{pos}">'
            f'<joint name="joint{k}" type="hinge" axis="{axis}" range="-90 90"/>'
            f'<geom type="capsule" fromto="0 0 0 {link_length} 0 0" size="{radius}" mass="1"/>'
            f"{inner}</body>"
        )
    xml = f'<mujoco><compiler angle="degree"/><worldbody>{inner}</worldbody></mujoco>'
    return mujoco.MjModel.from_xml_string(xml)
