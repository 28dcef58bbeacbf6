"""Peer ticks: pink (Pinocchio) and mink (MuJoCo) on the same robot and tasks, when installed.

Both peers solve one weighted QP per tick (daqp), with their default configuration limits; a
strict level of ours becomes a cost ``PEER_COSTS[level]``. Position tasks are frame tasks with
a zero orientation cost.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from taskprio.bench.scenarios import DT, PEER_COSTS, Scenario
from taskprio.robot import example_robot_data_share, example_robot_path

Array = NDArray[np.float64]
Tick = Callable[[], None]

#: QP solver given to both peers.
QP_SOLVER = "daqp"


def available(peer: str) -> str | None:
    """None if ``peer`` can run, else why not (the row is then marked absent)."""
    modules = {"pink": ("pink", "qpsolvers", "daqp"), "mink": ("mink", "mujoco", "daqp")}
    for mod in modules[peer]:
        if importlib.util.find_spec(mod) is None:
            return f"{mod} not installed (pip install taskprio[bench])"
    return None


def mjcf_from_example_robot(name: str, *, floating: bool) -> object:
    """MuJoCo model of an example-robot-data URDF (visual meshes dropped, static bodies kept)."""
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
    return spec.compile()


def mjcf_snake(n: int, link_length: float = 0.2, radius: float = 0.05) -> object:
    """MuJoCo twin of :func:`taskprio.models.snake`: yaw/pitch hinges, links along x."""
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


def _mujoco_q(sc: Scenario, mj: Any) -> Array:
    """Our start configuration in MuJoCo's qpos order (joints matched by name)."""
    import mujoco

    model = sc.robot.model
    qpos = np.array(mj.qpos0, dtype=float)
    for jid in range(1, model.njoints):
        joint = model.joints[jid]
        iq = int(joint.idx_q)
        if joint.shortname() == "JointModelFreeFlyer":
            free = [j for j in range(mj.njnt) if mj.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
            a = int(mj.jnt_qposadr[free[0]])
            x, y, z, w = sc.q0[iq + 3 : iq + 7]
            qpos[a : a + 7] = [*sc.q0[iq : iq + 3], w, x, y, z]
            continue
        j = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, str(model.names[jid]))
        if j >= 0 and joint.nq == 1:
            qpos[int(mj.jnt_qposadr[j])] = sc.q0[iq]
    return qpos


def pink_tick(sc: Scenario) -> tuple[Tick, Callable[[], Array]]:
    """A pink control tick on the scenario (update configuration, solve, integrate)."""
    import pink
    import pinocchio as pin
    from pink.tasks import ComTask, FrameTask, PostureTask

    model = sc.robot.model
    data = model.createData()
    tasks: list[Any] = []
    for s in sc.tasks:
        cost = PEER_COSTS[s.level]
        t: Any
        if s.kind in ("pose", "position"):
            t = FrameTask(
                s.frame, position_cost=cost, orientation_cost=cost if s.kind == "pose" else 0.0
            )
            t.set_target(pin.SE3(s.target_rotation, s.target_position))
        elif s.kind == "com":
            t = ComTask(cost=cost)
            t.set_target(s.target_position)
        else:
            t = PostureTask(cost=cost)
            t.set_target(sc.q0)
        tasks.append(t)
    conf = pink.Configuration(model, data, sc.q0.copy())
    state = {"q": sc.q0.copy()}

    def tick() -> None:
        conf.update(state["q"])
        v = pink.solve_ik(conf, tasks, DT, solver=QP_SOLVER, safety_break=False)
        state["q"] = conf.integrate(v, DT)

    return tick, lambda: state["q"]


def mink_tick(sc: Scenario) -> tuple[Tick, Callable[[], Array]]:
    """A mink control tick on the scenario's MuJoCo twin."""
    import mink
    import mujoco

    if sc.mjcf is None:
        raise RuntimeError("no MuJoCo model for this row")
    mj = sc.mjcf()
    assert isinstance(mj, mujoco.MjModel)
    conf = mink.Configuration(mj, _mujoco_q(sc, mj))
    tasks: list[Any] = []
    for s in sc.tasks:
        cost = PEER_COSTS[s.level]
        t: Any
        if s.kind in ("pose", "position"):
            ftype = (
                "site" if mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, s.frame) >= 0 else "body"
            )
            t = mink.FrameTask(
                s.frame,
                ftype,
                position_cost=cost,
                orientation_cost=cost if s.kind == "pose" else 0.0,
            )
            t.set_target(
                mink.SE3.from_rotation_and_translation(
                    mink.SO3.from_matrix(s.target_rotation), s.target_position
                )
            )
        elif s.kind == "com":
            t = mink.ComTask(cost=cost)
            t.set_target(s.target_position)
        else:
            t = mink.PostureTask(mj, cost=cost)
            t.set_target(conf.q.copy())
        tasks.append(t)
    limits = [mink.ConfigurationLimit(mj)]
    state = {"q": conf.q.copy()}

    def tick() -> None:
        conf.update(state["q"])
        v = mink.solve_ik(conf, tasks, DT, solver=QP_SOLVER, limits=limits)
        conf.integrate_inplace(v, DT)
        state["q"] = conf.q

    return tick, lambda: state["q"]
