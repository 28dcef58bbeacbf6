r"""Peer ticks: pink (Pinocchio) and mink (MuJoCo) on the same robot and tasks, when installed.

Both peers solve one weighted QP per tick (daqp); a strict level of ours becomes a cost
``PEER_COSTS[level]``, and position tasks are frame tasks with a zero orientation cost. Their
limits are set explicitly on every row, never left to the library's default (pink's default
adds velocity limits, which our stacks do not have):

* a row without limits: ``limits=[]`` for both (no inequality at all);
* a ``+limits`` row: pink ``[pink.limits.ConfigurationLimit(model)]`` (its default gain 0.5)
  and mink ``[mink.ConfigurationLimit(model)]`` (its default gain 0.95), which guard every
  joint with finite position limits: the joints our ``JointLimitTask`` guards (the MuJoCo
  twins carry the same ranges);
* a ``+hard limits`` row: pink ``ConfigurationLimit(model, config_limit_gain=0.5)`` +
  ``VelocityLimit(model)``, mink ``ConfigurationLimit(mj, gain=0.5)`` +
  ``VelocityLimit(mj, {joint: v_max})``, with our position gain
  (:data:`~taskprio.bench.scenarios.HARD_LIMIT_GAIN`) and the Pinocchio model's velocity
  limits of every 1-DoF joint: the bounds of our ``JointPositionLimits`` and
  ``JointVelocityLimits``;
* a collision row: mink ``CollisionAvoidanceLimit`` on the same geometry pairs (the twin
  carries the obstacles) with ``minimum_distance_from_collisions = d_safe``,
  ``collision_detection_distance = d_influence`` and ``gain = xi dt / (d_i - d_s)``, so that
  its bound :math:`\dot d \ge -\text{gain} (d - d_s) / dt` is our damper; pink has no
  collision *limit*, its equivalent is the barrier ``SelfCollisionBarrier`` on a collision
  model holding the same pairs (ours, obstacles included), with ``d_min = d_safe`` and
  ``gain = xi / (d_i - d_s)`` (:math:`\dot d \ge -\text{gain}(d - d_s)`, the same rate; it
  binds at every distance, not only below d_influence) and no safe-displacement cost.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from taskprio.bench.scenarios import DT, HARD_LIMIT_GAIN, PEER_COSTS, Scenario

Array = NDArray[np.float64]

#: QP solver given to both peers.
QP_SOLVER = "daqp"

#: The peers, in the order of the rows.
PEERS = ("pink", "mink")


@dataclass(frozen=True)
class PeerTick:
    """A peer's control tick on one scenario.

    Attributes:
        peer: ``"pink"`` or ``"mink"``.
        step: one tick (update the configuration, solve, integrate).
        limits: the limit objects given to the peer's ``solve_ik`` (empty: none).
        tasks: the peer's task objects.
    """

    peer: str
    step: Callable[[], None]
    limits: tuple[Any, ...]
    tasks: tuple[Any, ...]

    @property
    def limited_dofs(self) -> int:
        """Number of velocity coordinates the joint limits bound (0 without limits).

        Collision limits and barriers bound no coordinate of their own and count 0.
        """
        return sum(len(getattr(lim, "indices", ())) for lim in self.limits)


def available(peer: str) -> str | None:
    """None if ``peer`` can run, else why not (the row is then marked absent)."""
    modules = {"pink": ("pink", "qpsolvers", "daqp"), "mink": ("mink", "mujoco", "daqp")}
    for mod in modules[peer]:
        if importlib.util.find_spec(mod) is None:
            return f"{mod} not installed (pip install taskprio[bench])"
    return None


def build(peer: str, sc: Scenario) -> PeerTick:
    """The tick of ``peer`` (one of :data:`PEERS`) on ``sc``."""
    return pink_tick(sc) if peer == "pink" else mink_tick(sc)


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


def _mink_velocity_limits(sc: Scenario, mj: Any) -> dict[str, float]:
    """The Pinocchio model's velocity limit of every 1-DoF joint, by MuJoCo joint name."""
    import mujoco

    model = sc.robot.model
    out: dict[str, float] = {}
    for jid in range(1, model.njoints):
        joint = model.joints[jid]
        name = str(model.names[jid])
        limit = float(model.velocityLimit[int(joint.idx_v)])
        found = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, name) >= 0
        if joint.nq == 1 and joint.nv == 1 and np.isfinite(limit) and found:
            out[name] = limit
    return out


def _mink_collision(sc: Scenario, mj: Any) -> Any:
    """The mink CollisionAvoidanceLimit of the row's pairs (module docstring).

    The geoms of each robot body against the obstacle geom of the same name, with our
    distances and rate.
    """
    import mink
    import mujoco

    spec = sc.collision
    assert spec is not None
    pairs = []
    for body, obstacle in spec.pairs:
        bid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, body)
        geoms = [g for g in range(mj.ngeom) if mj.geom_bodyid[g] == bid]
        pairs.append((geoms, [obstacle]))
    return mink.CollisionAvoidanceLimit(
        mj,
        pairs,
        gain=spec.gain * DT / (spec.d_influence - spec.d_safe),
        minimum_distance_from_collisions=spec.d_safe,
        collision_detection_distance=spec.d_influence,
    )


def pink_tick(sc: Scenario) -> PeerTick:
    """A pink control tick on the scenario (update configuration, solve, integrate)."""
    import pink
    import pinocchio as pin
    from pink.barriers import SelfCollisionBarrier
    from pink.limits import ConfigurationLimit, VelocityLimit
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
    limits: list[Any] = [ConfigurationLimit(model)] if sc.limits else []
    if sc.hard_limits:
        limits = [ConfigurationLimit(model, HARD_LIMIT_GAIN), VelocityLimit(model)]
    barriers: list[Any] = []
    collision: dict[str, Any] = {}
    if sc.collision is not None:
        spec = sc.collision
        gmodel, gdata = spec.task().geometry(sc.robot)
        collision = {"collision_model": gmodel, "collision_data": gdata}
        rate = spec.gain / (spec.d_influence - spec.d_safe)
        barriers = [
            SelfCollisionBarrier(
                len(gmodel.collisionPairs), gain=rate, safe_displacement_gain=0.0, d_min=spec.d_safe
            )
        ]
    conf = pink.Configuration(model, data, sc.q0.copy(), **collision)
    state = {"q": sc.q0.copy()}

    def step() -> None:
        conf.update(state["q"])
        v = pink.solve_ik(
            conf,
            tasks,
            DT,
            solver=QP_SOLVER,
            limits=limits,
            barriers=barriers or None,
            safety_break=False,
        )
        state["q"] = conf.integrate(v, DT)

    return PeerTick("pink", step, (*limits, *barriers), tuple(tasks))


def mink_tick(sc: Scenario) -> PeerTick:
    """A mink control tick on the scenario's MuJoCo twin.

    Raises:
        RuntimeError: the scenario has no MuJoCo twin.
    """
    import mink
    import mujoco

    if sc.twin is None:
        raise RuntimeError("no MuJoCo model for this row")
    mj = sc.twin()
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
    limits: list[Any] = [mink.ConfigurationLimit(mj)] if sc.limits else []
    if sc.hard_limits:
        limits = [
            mink.ConfigurationLimit(mj, gain=HARD_LIMIT_GAIN),
            mink.VelocityLimit(mj, _mink_velocity_limits(sc, mj)),
        ]
    if sc.collision is not None:
        limits.append(_mink_collision(sc, mj))
    state = {"q": conf.q.copy()}

    def step() -> None:
        conf.update(state["q"])
        v = mink.solve_ik(conf, tasks, DT, solver=QP_SOLVER, limits=limits, safety_break=False)
        conf.integrate_inplace(v, DT)
        state["q"] = conf.q

    return PeerTick("mink", step, tuple(limits), tuple(tasks))
