r"""Case studies of inequalities inside the hierarchy.

:func:`panda_collision_reach`: the Franka Panda reaches from its ready pose to a point low
behind a vertical pole, just above a table, with the strict hierarchy

1. joint position limits (:math:`\gamma = 0.5`), joint speed limits and collision avoidance
   (the velocity damper of Faverjon and Tournassoud between the hand, the fingers and links
   5-7 and the two obstacles), all as bounds;
2. the hand pose, following a straight line to the target (which passes through the pole)
   in half the run, then held;
3. the posture of the start,

solved at velocity level by :func:`taskprio.hierarchy.resolve_hqp` through
:meth:`taskprio.Stack.velocity` on a kinematic plant. The straight path would hit the pole
and the fingers would touch the table: the top level bends the hand around the pole and
keeps every pair at least ``d_safe`` apart.

The same reach is then run with pink's and mink's differential IK when they are installed
(the ``bench`` extra): the same targets and task gains (their task gain is :math:`k_p\,dt`),
the same joint limits (configuration limits with gain 0.5, velocity limits) and collision
avoidance of the same pairs (pink: its ``SelfCollisionBarrier`` on the same coal geometry,
a barrier :math:`\dot h \ge -\kappa h` with :math:`\kappa = \xi/(d_i - d_s)`, over every
geometry pair of the collision model; mink: its ``CollisionAvoidanceLimit`` on the MuJoCo
twin with the obstacles added, its gain :math:`\xi\,dt/(d_i - d_s)`), each one weighted QP
solved by daqp. Their distances are measured on their configurations with the same coal
geometry as ours.

Recorded series (``Trajectory.extras``, one row per tick): ``pair_distance`` (P,) the
smallest distance [m] of each named pair (``meta["pairs"]``), ``limit_margin`` (nv,) the
distance [rad, m] of each joint to its nearer position limit, ``path_actual`` and
``path_desired`` (3,) the hand position and its reference [m, world]; for each peer
``<peer>_q``, ``<peer>_pair_distance``, ``<peer>_limit_margin`` and ``<peer>_path`` on the
same ticks.
"""

from __future__ import annotations

import importlib.util
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from taskprio.errors import TaskprioError
from taskprio.robot import Robot
from taskprio.sim import CommandKind, Trajectory, simulate
from taskprio.sim.base import ControlOutput
from taskprio.sim.plants import KinematicPlant
from taskprio.stack import BoundTask, Stack
from taskprio.tasks import (
    CollisionAvoidance,
    FrameTask,
    JointPositionLimits,
    JointVelocityLimits,
    Obstacle,
    PostureTask,
)
from taskprio.trajectories import Waypoints

Array = NDArray[np.float64]
Progress = Callable[[float, float], None]

#: The Panda's ready pose (the hand 0.51 m ahead of the base, 0.55 m up, pointing down).
PANDA_Q0 = np.array([0.0, -0.2, 0.0, -2.0, 0.0, 1.9, 0.785, 0.02, 0.02])

#: A table whose top is 0.2 m above the floor, under the target (full side lengths [m]).
TABLE = Obstacle("table", "box", (0.6, 1.0, 0.2), (0.45, 0.2, 0.1))

#: A vertical pole of radius 4 cm between the start and the target (axis 0..0.8 m up).
POLE = Obstacle("pole", "capsule", (0.04, 0.8), (0.5, 0.22, 0.4))

#: Hand target [m, world]: behind the pole, the fingertips a few cm above the table.
TARGET = np.array([0.40, 0.45, 0.32])

#: Robot bodies kept away from each obstacle (named pairs: body x obstacle).
POLE_BODIES = ("panda_hand", "panda_link7", "panda_link6", "panda_link5")
TABLE_BODIES = ("panda_hand", "panda_leftfinger", "panda_rightfinger")

#: Collision avoidance: safety distance d_s [m], influence distance d_i [m], approach
#: speed xi at d_i [m/s] (about the hand's reference speed).
D_SAFE = 0.02
D_INFLUENCE = 0.1
DAMPER_GAIN = 0.2

#: Gains: hand pose kp [1/s], posture kp [1/s]; position-limit fraction per step.
HAND_GAIN = 10.0
POSTURE_GAIN = 1.0
POSITION_LIMIT_GAIN = 0.5

#: Cost of the posture task beside the hand's (1) in the peers' single weighted QP.
PEER_POSTURE_COST = 1e-3

#: The peers compared, each needing these modules.
PEERS: dict[str, tuple[str, ...]] = {
    "pink": ("pink", "qpsolvers", "daqp"),
    "mink": ("mink", "mujoco", "daqp"),
}


def named_pairs() -> list[tuple[str, str]]:
    """The (body, obstacle) pairs of the case, pole pairs first."""
    return [(b, POLE.name) for b in POLE_BODIES] + [(b, TABLE.name) for b in TABLE_BODIES]


def peer_missing(peer: str) -> str | None:
    """None if ``peer`` can run, else why not."""
    for mod in PEERS[peer]:
        if importlib.util.find_spec(mod) is None:
            return f"{mod} is not installed (pip install taskprio[bench])"
    return None


class PairDistances:
    """Smallest distance of each named pair at a configuration, from coal through the task.

    Args:
        robot: the robot (its own data is left untouched).
        avoidance: the collision task whose geometry (obstacles, pairs) is measured.
    """

    def __init__(self, robot: Robot, avoidance: CollisionAvoidance) -> None:
        self._robot = robot.copy()
        # a task of its own: the stack's keeps its geometry data and states for the ticks
        self._avoidance = CollisionAvoidance(
            avoidance.pairs,
            avoidance.d_safe,
            avoidance.d_influence,
            avoidance.gain,
            obstacles=avoidance.obstacles,
        )
        gmodel, _ = self._avoidance.geometry(self._robot)
        labels = [f"{a}|{b}" for a, b in avoidance.pairs]
        frames = self._robot.model.frames
        owner = []
        for pair in gmodel.collisionPairs:
            names = []
            for idx in (pair.first, pair.second):
                g = gmodel.geometryObjects[idx]
                names.append(g.name if g.parentJoint == 0 else frames[g.parentFrame].name)
            owner.append(labels.index("|".join(names)))
        self.labels = labels
        self._owner = np.array(owner, dtype=np.intp)

    def __call__(self, q: Array) -> Array:
        """(P,) smallest distance [m] of each named pair at q."""
        self._robot.update(q)
        self._avoidance.bounds(self._robot, dt=1.0)
        d = np.array([s.distance for s in self._avoidance.states])
        out = np.full(len(self.labels), np.inf)
        np.minimum.at(out, self._owner, d)
        return out


def limit_margin(robot: Robot, q: Array) -> Array:
    """Distance of each 1-DoF joint to its nearer finite position limit (nv,) [rad, m]."""
    lo, hi = robot.position_limits
    margin = np.minimum(q - lo, hi - q)
    return np.asarray(np.where(np.isfinite(margin), margin, np.inf), dtype=np.float64)


def _reference(start: pin.SE3, duration: float) -> Callable[[float], tuple[Array, Array, Array]]:
    """The hand's pose reference: a straight line to :data:`TARGET` in T/2, then held."""
    line = Waypoints(np.array([start.translation, TARGET]), [0.0, duration / 2])
    rotation = start.rotation.copy()

    def reference(t: float) -> tuple[Array, Array, Array]:
        p, v, a = line(min(t, duration / 2))
        if t >= duration / 2:
            v, a = np.zeros(3), np.zeros(3)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = rotation, p
        return T, np.concatenate([v, np.zeros(3)]), np.concatenate([a, np.zeros(3)])

    return reference


class _BoundsController:
    """The velocity-level controller of the case: the stack with bounds, solved at dt."""

    command_kind: CommandKind = "velocity"

    def __init__(
        self, robot: Robot, stack: Stack, hand: FrameTask, dt: float, distances: PairDistances
    ) -> None:
        self.robot = robot
        self.stack = stack
        self.hand = hand
        self.dt = dt
        self.distances = distances
        self.level_names = ["limits+collision", *stack.level_names[1:]]

    def __call__(self, t: float, q: Array, v: Array) -> ControlOutput:
        robot = self.robot
        robot.update(q)
        self.stack.update_references(t)
        res = self.stack.velocity(robot, dt=self.dt)
        extras = {
            "pair_distance": self.distances(q),
            "limit_margin": limit_margin(robot, q),
            "path_actual": robot.frame_position(self.hand.frame),
            "path_desired": np.array(self.hand.target_position, dtype=float),
        }
        L = len(res.levels)
        return ControlOutput(res.qdot, res.error_norms, np.full(L, np.nan), np.zeros(L), extras)


def _pink_run(
    robot: Robot,
    avoidance: CollisionAvoidance,
    reference: Callable[[float], tuple[Array, Array, Array]],
    times: Array,
    dt: float,
) -> Array:
    """The IK of pink on the same reach: its configurations at ``times`` (T, nq)."""
    import pink
    from pink.barriers import SelfCollisionBarrier
    from pink.limits import ConfigurationLimit, VelocityLimit
    from pink.tasks import FrameTask as PinkFrame
    from pink.tasks import PostureTask as PinkPosture

    gmodel, _ = avoidance.geometry(robot)
    model = robot.model
    config = pink.Configuration(
        model,
        model.createData(),
        PANDA_Q0.copy(),
        collision_model=gmodel,
        collision_data=gmodel.createData(),
    )
    hand = PinkFrame("panda_hand", position_cost=1.0, orientation_cost=1.0, gain=HAND_GAIN * dt)
    posture = PinkPosture(cost=PEER_POSTURE_COST, gain=POSTURE_GAIN * dt)
    posture.set_target(PANDA_Q0)
    limits = [
        ConfigurationLimit(model, config_limit_gain=POSITION_LIMIT_GAIN),
        VelocityLimit(model),
    ]
    barrier = SelfCollisionBarrier(
        n_collision_pairs=len(gmodel.collisionPairs),
        gain=DAMPER_GAIN / (D_INFLUENCE - D_SAFE),
        d_min=D_SAFE,
    )
    out = np.empty((times.size, robot.nq))
    for i, t in enumerate(times):
        out[i] = config.q
        hand.set_target(pin.SE3(reference(float(t))[0]))
        v = pink.solve_ik(
            config,
            [hand, posture],
            dt,
            solver="daqp",
            limits=limits,
            barriers=[barrier],
            safety_break=False,
        )
        config.integrate_inplace(v, dt)
    return out


def mujoco_twin(robot: Robot, obstacles: tuple[Obstacle, ...]) -> Any:
    """The robot's URDF as a MuJoCo model with the obstacles added as static geoms.

    Visual meshes dropped, fixed links kept as bodies (so a frame is a body of its name);
    a box's size is MuJoCo's half sides, a capsule's its radius and half length.
    """
    import mujoco

    if robot.urdf_path is None:
        raise TaskprioError(f"robot {robot.name!r} has no URDF for a MuJoCo twin")
    share = robot.package_dirs[0] if robot.package_dirs else ""
    text = Path(robot.urdf_path).read_text().replace("package://", f"{share}/")
    options = '<mujoco><compiler discardvisual="true" fusestatic="false"/></mujoco>'
    text = re.sub(r"(<robot\b[^>]*>)", lambda m: m.group(1) + options, text, count=1)
    spec = mujoco.MjSpec.from_string(text)
    kinds = {"sphere": mujoco.mjtGeom.mjGEOM_SPHERE, "box": mujoco.mjtGeom.mjGEOM_BOX}
    kinds["capsule"] = mujoco.mjtGeom.mjGEOM_CAPSULE
    for o in obstacles:
        M = o.placement()
        size = np.zeros(3)
        if o.shape == "box":
            size[:] = np.asarray(o.size) / 2
        elif o.shape == "capsule":
            size[:2] = o.size[0], o.size[1] / 2
        else:
            size[0] = o.size[0]
        quat = pin.Quaternion(M.rotation)
        spec.worldbody.add_geom(
            name=o.name,
            type=kinds[o.shape],
            size=size,
            pos=M.translation,
            quat=[quat.w, quat.x, quat.y, quat.z],
        )
    return spec.compile()


def _mink_run(
    robot: Robot,
    reference: Callable[[float], tuple[Array, Array, Array]],
    times: Array,
    dt: float,
) -> Array:
    """The IK of mink on the same reach (MuJoCo twin): its configurations at ``times`` (T, nq)."""
    import mink

    mj = mujoco_twin(robot, (TABLE, POLE))
    names = [n for n in robot.joint_names if robot.model.joints[robot.model.getJointId(n)].nq]
    pin_q = np.array([robot.joint_q_index(n) for n in names])
    mj_q = np.array([mj.joint(n).qposadr[0] for n in names])
    q_mj = np.zeros(mj.nq)
    q_mj[mj_q] = PANDA_Q0[pin_q]
    config = mink.Configuration(mj, q_mj)
    hand = mink.FrameTask(
        "panda_hand", "body", position_cost=1.0, orientation_cost=1.0, gain=HAND_GAIN * dt
    )
    posture = mink.PostureTask(mj, cost=PEER_POSTURE_COST, gain=POSTURE_GAIN * dt)
    posture.set_target(q_mj)
    vmax = robot.velocity_limits
    pairs = []
    for body, obstacle in named_pairs():
        pairs.append((mink.get_body_geom_ids(mj, mj.body(body).id), [obstacle]))
    limits = [
        mink.ConfigurationLimit(mj, gain=POSITION_LIMIT_GAIN),
        mink.VelocityLimit(mj, {n: float(vmax[robot.joint_v_index(n)]) for n in names}),
        mink.CollisionAvoidanceLimit(
            mj,
            pairs,
            gain=min(1.0, DAMPER_GAIN * dt / (D_INFLUENCE - D_SAFE)),
            minimum_distance_from_collisions=D_SAFE,
            collision_detection_distance=D_INFLUENCE,
        ),
    ]
    out = np.empty((times.size, robot.nq))
    for i, t in enumerate(times):
        q = PANDA_Q0.copy()
        q[pin_q] = config.q[mj_q]
        out[i] = q
        hand.set_target(mink.SE3.from_matrix(reference(float(t))[0]))
        v = mink.solve_ik(config, [hand, posture], dt, "daqp", limits=limits)
        config.integrate_inplace(v, dt)
    return out


def _peer_summary(
    robot: Robot, qs: Array, distances: PairDistances, desired: Array
) -> tuple[dict[str, Array], dict[str, Any]]:
    """A peer's recorded series and figures, measured on its configurations."""
    data = robot.model.createData()
    fid = robot.model.getFrameId("panda_hand")
    path = np.empty((qs.shape[0], 3))
    for i, q in enumerate(qs):
        pin.framesForwardKinematics(robot.model, data, q)
        path[i] = data.oMf[fid].translation
    dist = np.array([distances(q) for q in qs])
    margin = np.array([limit_margin(robot, q) for q in qs])
    series = {"q": qs, "pair_distance": dist, "limit_margin": margin, "path": path}
    return series, _summary(dist, margin, path, desired)


def _summary(dist: Array, margin: Array, path: Array, desired: Array) -> dict[str, Any]:
    return {
        "min_distance": float(np.min(dist)),
        "min_distance_per_pair": [float(x) for x in np.min(dist, axis=0)],
        "below_d_safe_ticks": int(np.count_nonzero(np.min(dist, axis=1) < D_SAFE)),
        "min_limit_margin": float(np.min(margin)),
        "final_hand_error": float(np.linalg.norm(path[-1] - desired[-1])),
    }


def panda_collision_reach(
    *,
    duration: float = 4.0,
    dt: float = 0.01,
    peers: bool = True,
    progress: Progress | None = None,
) -> tuple[Trajectory, dict[str, Any]]:
    """The Panda reaching past a table and a pole with collision avoidance and hard limits.

    Args:
        duration: simulated time [s]; the reference reaches the target at half of it.
        dt: control period [s].
        peers: also run pink and mink on the same reach (those installed).
        progress: called as ``progress(t, duration)`` after every tick of our run.

    Returns:
        (trajectory, metrics): the metrics give, for us and each peer, the smallest distance
        over all pairs and per pair [m], the ticks below ``d_safe``, the smallest distance to
        a joint limit and the final hand error [m]; ``peers`` holds a peer's figures or why it
        did not run.
    """
    robot = Robot.from_example_robot_data("panda")
    robot.update(PANDA_Q0)
    start = robot.frame_transform("panda_hand")
    reference = _reference(start, duration)
    avoidance = CollisionAvoidance(
        named_pairs(), D_SAFE, D_INFLUENCE, DAMPER_GAIN, obstacles=[TABLE, POLE]
    )
    hand = FrameTask("hand", "panda_hand", start, kp=HAND_GAIN)
    hand.follow(reference)
    posture = PostureTask("posture", PANDA_Q0, kp=POSTURE_GAIN)
    top: list[BoundTask] = [
        JointPositionLimits(robot, gain=POSITION_LIMIT_GAIN),
        JointVelocityLimits(robot),
        avoidance,
    ]
    stack = Stack([top, hand, posture])
    distances = PairDistances(robot, avoidance)
    ctrl = _BoundsController(robot, stack, hand, dt, distances)
    meta = {
        "case": "panda_collision_reach",
        "robot": "panda",
        "method": "hqp",
        "inverse": "lexicographic",
        "pairs": distances.labels,
        "d_safe": D_SAFE,
        "d_influence": D_INFLUENCE,
    }
    traj = simulate(
        robot,
        ctrl,
        PANDA_Q0,
        dt=dt,
        duration=duration,
        plant=KinematicPlant(robot),
        progress=progress,
        meta=meta,
    )
    desired = traj.extras["path_desired"]
    ours = _summary(
        traj.extras["pair_distance"],
        traj.extras["limit_margin"],
        traj.extras["path_actual"],
        desired,
    )
    metrics: dict[str, Any] = {**ours, "d_safe": D_SAFE, "pairs": distances.labels, "peers": {}}
    if peers:
        for peer in PEERS:
            missing = peer_missing(peer)
            if missing is not None:
                metrics["peers"][peer] = {"unavailable": missing}
                continue
            if peer == "pink":
                qs = _pink_run(robot, avoidance, reference, traj.t, dt)
            else:
                qs = _mink_run(robot, reference, traj.t, dt)
            series, summary = _peer_summary(robot, qs, distances, desired)
            for key, value in series.items():
                traj.extras[f"{peer}_{key}"] = value
            metrics["peers"][peer] = summary
    return traj, metrics
