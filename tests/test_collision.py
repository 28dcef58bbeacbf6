r"""Collision avoidance rows (taskprio.tasks.collision) against independent computations.

- Spheres on the arm's links and a sphere obstacle: distance, witness points and the rate
  :math:`\dot d` in closed form (centres' Jacobians from the robot, never from the module).
- Panda's collision meshes (convex hulls) and box/capsule obstacles: each row against central
  finite differences of coal's distance along :math:`q \oplus h e_i`.
- The damper's bound in closed form, rows beyond the influence distance free, and a closed
  loop on the Panda reaching through an obstacle: the distance never goes below d_safe.
"""

from __future__ import annotations

import coal
import numpy as np
import pinocchio as pin
import pytest

from taskprio.errors import TaskprioError, UnknownNameError
from taskprio.hierarchy.hqp import Level, resolve_hqp
from taskprio.robot import Robot
from taskprio.tasks.collision import CollisionAvoidance, Obstacle
from taskprio.tasks.limits import JointVelocityLimits

D_SAFE, D_INFLUENCE, GAIN = 0.02, 0.3, 0.4


def _ball_model(robot: Robot, frames: dict[str, float]) -> pin.GeometryModel:
    """Spheres of the given radii centred on the origins of the given frames."""
    gmodel = pin.GeometryModel()
    for name, radius in frames.items():
        fid = robot.frame_id(name)
        frame = robot.model.frames[fid]
        obj = pin.GeometryObject(
            f"{name}_ball",
            int(frame.parentJoint),
            fid,
            pin.SE3(frame.placement),
            coal.Sphere(radius),
        )
        gmodel.addGeometryObject(obj)
    return gmodel


def test_spheres_closed_form(arm: Robot) -> None:
    rng = np.random.default_rng(0)
    links = {f: 0.03 for f in arm.frame_names[-1:]}
    ee = next(iter(links))
    centre = np.array([0.3, 0.2, 0.4])
    ca = CollisionAvoidance(
        [(ee, "ball")],
        D_SAFE,
        D_INFLUENCE,
        GAIN,
        obstacles=[Obstacle("ball", "sphere", (0.1,), centre)],
        geometry_model=_ball_model(arm, links),
    )
    checked = 0
    for _ in range(30):
        q = arm.random_configuration(rng)
        arm.update(q)
        J, lower, upper = ca.bounds(arm, dt=0.01)
        c = arm.frame_position(ee)
        gap = float(np.linalg.norm(c - centre))
        d = gap - 0.03 - 0.1
        if d <= 1e-3:
            continue  # penetration: witness points are not the closed-form ones
        n = (c - centre) / gap
        np.testing.assert_allclose(ca.states[0].distance, d, atol=1e-9)
        np.testing.assert_allclose(ca.states[0].point1, c - 0.03 * n, atol=1e-8)
        np.testing.assert_allclose(ca.states[0].point2, centre + 0.1 * n, atol=1e-8)
        # d_dot = n^T v_c: the ball's centre moves with the frame origin, the obstacle is still.
        np.testing.assert_allclose(J[0], n @ arm.frame_jacobian(ee)[:3], atol=1e-9)
        want = -GAIN * (d - D_SAFE) / (D_INFLUENCE - D_SAFE) if d < D_INFLUENCE else -np.inf
        assert lower[0] == pytest.approx(want, abs=1e-12)
        assert upper[0] == np.inf
        checked += 1
    assert checked >= 10


def _fd_rows(robot: Robot, ca: CollisionAvoidance, q: np.ndarray, h: float = 1e-5) -> np.ndarray:
    """Central differences of coal's distances (the states of the rows) along q (+) h e_i."""
    out = np.zeros((len(ca.states), robot.nv))
    for i in range(robot.nv):
        e = np.zeros(robot.nv)
        e[i] = h
        robot.update(pin.integrate(robot.model, q, e))
        ca.bounds(robot, dt=0.01)
        plus = np.array([s.distance for s in ca.states])
        robot.update(pin.integrate(robot.model, q, -e))
        ca.bounds(robot, dt=0.01)
        minus = np.array([s.distance for s in ca.states])
        out[:, i] = (plus - minus) / (2 * h)
    robot.update(q)
    return out


def _primitive_panda(robot: Robot) -> pin.GeometryModel:
    """Capsules, a box and a sphere on the Panda's links (coal's analytic support functions)."""
    gmodel = pin.GeometryModel()
    shapes = {
        "panda_link1": coal.Capsule(0.06, 0.2),
        "panda_link3": coal.Capsule(0.05, 0.15),
        "panda_link5": coal.Box(0.08, 0.1, 0.2),
        "panda_hand": coal.Sphere(0.05),
    }
    for name, shape in shapes.items():
        fid = robot.frame_id(name)
        frame = robot.model.frames[fid]
        offset = pin.SE3(pin.utils.rpyToMatrix(0.2, -0.1, 0.3), np.array([0.01, -0.02, 0.03]))
        placement = pin.SE3(frame.placement) * offset
        gmodel.addGeometryObject(
            pin.GeometryObject(f"{name}_shape", int(frame.parentJoint), fid, placement, shape)
        )
    return gmodel


def test_panda_rows_are_the_distance_rate(panda: Robot) -> None:
    """Self-collision and robot-obstacle rows (capsule, box, sphere) vs finite differences."""
    rng = np.random.default_rng(1)
    tilted = pin.SE3(pin.utils.rpyToMatrix(0.3, 0.2, 0.0), np.array([0.45, 0.35, 0.5]))
    ca = CollisionAvoidance(
        [
            ("panda_hand", "table"),
            ("panda_link5", "pole"),
            ("panda_hand", "panda_link1"),
            ("panda_link5", "panda_link1"),
            ("panda_link3", "ball"),
        ],
        D_SAFE,
        D_INFLUENCE,
        GAIN,
        obstacles=[
            Obstacle("table", "box", (1.0, 1.0, 0.05), [0.5, 0.0, -0.05]),
            Obstacle("pole", "capsule", (0.04, 1.0), tilted),
            Obstacle("ball", "sphere", (0.1,), [0.3, -0.3, 0.6]),
        ],
        geometry_model=_primitive_panda(panda),
    )
    checked = 0
    for _ in range(12):
        q = panda.random_configuration(rng)
        panda.update(q)
        J, _, _ = ca.bounds(panda, dt=0.01)
        dist = np.array([s.distance for s in ca.states])
        fd = _fd_rows(panda, ca, q)
        for k in np.flatnonzero(dist > 1e-3):  # separated pairs: d is differentiable
            np.testing.assert_allclose(J[k], fd[k], atol=1e-6, err_msg=str(ca.states[k].names))
            checked += 1
    assert checked >= 30


def test_panda_meshes_give_rows(panda: Robot) -> None:
    """The URDF's collision meshes (as convex hulls): one row per geometry pair, rates of
    separated pairs equal to finite differences at a fixed configuration."""
    ca = CollisionAvoidance(
        [("panda_hand", "panda_link1"), ("panda_link7", "table")],
        D_SAFE,
        D_INFLUENCE,
        GAIN,
        obstacles=[Obstacle("table", "box", (1.0, 1.0, 0.05), [0.5, 0.0, -0.05])],
    )
    q = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8, 0.02, 0.02])
    panda.update(q)
    J, _, upper = ca.bounds(panda, dt=0.01)
    assert J.shape == (2, panda.nv) and np.all(upper == np.inf)
    np.testing.assert_allclose(J, _fd_rows(panda, ca, q), atol=1e-6)


def test_closed_loop_never_below_d_safe(panda: Robot) -> None:
    """The hand driven straight through a ball: the damper on top stops it at d_safe.

    A ball, not a box: between two polytopes with parallel faces d is only directionally
    differentiable (a rotation brings a corner forward at first order), which a first-order
    damper cannot see; a point-to-convex distance is smooth.
    """
    q = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8, 0.02, 0.02])
    panda.update(q)
    ahead = panda.frame_position("panda_hand") + np.array([0.4, 0.0, 0.0])
    box = Obstacle("block", "sphere", (0.1,), ahead)
    ca = CollisionAvoidance([("panda_hand", "block")], D_SAFE, 0.15, 0.5, obstacles=[box])
    limits = JointVelocityLimits(panda)  # the model's joint speeds, hard, on top
    ca.bounds(panda, dt=0.005)
    assert ca.states[0].distance > 0.15  # starts outside the influence distance
    dt, closest = 0.005, np.inf
    for _ in range(400):
        panda.update(q)
        J, lower, upper = ca.bounds(panda, dt=dt)
        closest = min(closest, min(s.distance for s in ca.states))
        Jh = panda.frame_jacobian("panda_hand")[:3]
        speed = Level(*limits.bounds(panda, dt=dt))
        res = resolve_hqp([speed, Level(J, lower, upper), Level(Jh, [0.5, 0.0, 0.0])])
        assert res.levels[0].slack_norm == 0.0 and res.levels[1].slack_norm == 0.0
        q = pin.integrate(panda.model, q, res.x * dt)
    assert closest >= D_SAFE - 1e-3  # first-order damper in discrete time: within a mm
    assert closest <= D_SAFE + 0.01  # and it did get there


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({"pairs": []}, TaskprioError, "at least one pair"),
        ({"d_influence": 0.01}, TaskprioError, "larger than d_safe"),
        ({"gain": 0.0}, TaskprioError, "gain"),
        ({"obstacles": [Obstacle("o", "cone", (1.0,), [0, 0, 0])]}, UnknownNameError, "cone"),
        ({"obstacles": [Obstacle("o", "box", (1.0,), [0, 0, 0])]}, TaskprioError, "3 sizes"),
    ],
)
def test_bad_arguments(kwargs: dict, error: type, message: str) -> None:
    args = {"pairs": [("panda_hand", "o")], "d_safe": 0.02, "d_influence": 0.2, "gain": 0.5}
    args.update(kwargs)
    with pytest.raises(error, match=message):
        CollisionAvoidance(**args)


def test_bad_pairs(panda: Robot) -> None:
    with pytest.raises(UnknownNameError, match="nowhere"):
        CollisionAvoidance([("panda_hand", "nowhere")], 0.0, 0.1, 0.1).bounds(panda, dt=0.01)
    with pytest.raises(TaskprioError, match="same joint"):
        CollisionAvoidance([("panda_hand", "panda_link7")], 0.0, 0.1, 0.1).bounds(panda, dt=0.01)


# ----------------------------------------------------------------------------- the case study
def _case_distances(robot: Robot, qs: np.ndarray) -> np.ndarray:
    """(T, P) smallest distance of each named pair of the case at each configuration, from
    Pinocchio's computeDistances on a collision model built here (the URDF's meshes as their
    convex hulls, the case's obstacles as coal shapes), never through the task."""
    from taskprio.scenarios import hqp_cases as hc

    model = robot.model
    gmodel = pin.buildGeomFromUrdf(
        model, str(robot.urdf_path), pin.COLLISION, package_dirs=robot.package_dirs
    )
    for obj in gmodel.geometryObjects:
        if isinstance(obj.geometry, coal.BVHModelBase):
            obj.geometry.buildConvexRepresentation(False)
            obj.geometry = obj.geometry.convex
    shapes = {
        "table": coal.Box(*hc.TABLE.size),
        "pole": coal.Capsule(hc.POLE.size[0], hc.POLE.size[1]),
    }
    for o in (hc.TABLE, hc.POLE):
        placement = pin.SE3(np.eye(3), np.asarray(o.pose, dtype=float))
        gmodel.addGeometryObject(pin.GeometryObject(o.name, 0, 0, placement, shapes[o.name]))
    owner = []
    for p, (body, obstacle) in enumerate(hc.named_pairs()):
        j = gmodel.getGeometryId(obstacle)
        for i, g in enumerate(gmodel.geometryObjects):
            if g.parentFrame == model.getFrameId(body) and g.name not in shapes:
                gmodel.addCollisionPair(pin.CollisionPair(i, j))
                owner.append(p)
    gdata = gmodel.createData()
    data = model.createData()
    out = np.full((qs.shape[0], len(hc.named_pairs())), np.inf)
    for t, q in enumerate(qs):
        pin.computeDistances(model, data, gmodel, gdata, q)
        for k, p in enumerate(owner):
            out[t, p] = min(out[t, p], gdata.distanceResults[k].min_distance)
    return out


def test_case_never_goes_below_d_safe_nor_past_a_limit(panda: Robot) -> None:
    """panda_collision_reach: every named pair stays at least d_safe apart at every recorded
    state (independent distances), every joint inside its limits, and the recorded distance
    series is those distances; the hand passes the pole and ends near the target."""
    from taskprio.scenarios import hqp_cases as hc

    traj, metrics = hc.panda_collision_reach(duration=2.0, peers=False)
    assert traj.meta["pairs"] == [f"{a}|{b}" for a, b in hc.named_pairs()]
    dist = _case_distances(panda, traj.q)
    assert np.min(dist) >= hc.D_SAFE
    assert np.min(dist) < hc.D_SAFE + 0.01  # a bound was reached: the damper did the work
    np.testing.assert_allclose(traj.extras["pair_distance"], dist, rtol=0, atol=1e-5)
    lo, hi = panda.position_limits
    assert np.all(traj.q >= lo - 1e-9) and np.all(traj.q <= hi + 1e-9)
    assert np.all(np.abs(traj.command) <= panda.velocity_limits + 1e-9)
    assert metrics["below_d_safe_ticks"] == 0
    assert metrics["min_distance"] == pytest.approx(np.min(traj.extras["pair_distance"]))
    hand = traj.extras["path_actual"]
    assert hand[-1, 1] > hc.POLE.pose[1] + 0.1  # it went past the pole
    assert metrics["final_hand_error"] < 0.05
    assert traj.level_names == ["limits+collision", "hand", "posture"]


def test_case_runs_the_peers_on_the_same_reach(panda: Robot, monkeypatch) -> None:
    """Each installed peer's series are measured on its own configurations (independent
    distances); a peer whose modules are missing is reported as such, not run."""
    from taskprio.scenarios import hqp_cases as hc

    traj, metrics = hc.panda_collision_reach(duration=0.2, peers=True)
    ran = [p for p in hc.PEERS if hc.peer_missing(p) is None]
    for peer in hc.PEERS:
        got = metrics["peers"][peer]
        if peer not in ran:
            assert "not installed" in got["unavailable"]
            continue
        qs = traj.extras[f"{peer}_q"]
        assert qs.shape == traj.q.shape
        np.testing.assert_allclose(qs[0], hc.PANDA_Q0)
        assert np.max(np.abs(qs[-1] - qs[0])) > 1e-3  # it moved
        dist = _case_distances(panda, qs)
        np.testing.assert_allclose(traj.extras[f"{peer}_pair_distance"], dist, atol=1e-5)
        assert got["min_distance"] == pytest.approx(float(np.min(dist)), abs=1e-5)
    for peer in list(hc.PEERS):
        monkeypatch.setitem(hc.PEERS, peer, ("no_such_module_for_this_test",))
    _, metrics = hc.panda_collision_reach(duration=0.05, peers=True)
    for peer in hc.PEERS:
        missing = metrics["peers"][peer]["unavailable"]
        assert "no_such_module_for_this_test is not installed" in missing


def test_case_study_is_registered_and_its_file_runs() -> None:
    """The shipped file is the study's entry; run from the file it gives the case's run (same
    configurations as calling the case function with the file's settings)."""
    from taskprio.scenarios import hqp_cases as hc
    from taskprio.scenarios.loader import RunOptions, builtin_scenarios
    from taskprio.scenarios.studies import STUDIES

    assert STUDIES["panda_collision_reach"].level == "velocity"
    entry = builtin_scenarios()["panda-collision-reach"]
    assert entry.study == "panda_collision_reach" and entry.robot == "panda"
    result = entry.run(RunOptions(duration=0.2))
    direct, _ = hc.panda_collision_reach(duration=0.2, dt=0.01, peers=True)
    assert result.trajectory.meta["scenario"] == "panda-collision-reach"
    np.testing.assert_array_equal(result.trajectory.q, direct.q)
    assert set(result.extra["peers"]) == set(hc.PEERS)


def _per_pair_rows(
    robot: Robot, ca: CollisionAvoidance
) -> tuple[np.ndarray, np.ndarray, list[tuple[float, np.ndarray, np.ndarray, np.ndarray]]]:
    """The rows pair by pair, independently of the module's batched pass: a fresh coal
    ``distance`` call per pair on placements from ``pin.updateGeometryPlacements``, and point
    Jacobians from ``pin.getJointJacobian`` (local-world-aligned) transported to the witness
    point, :math:`J_p = J_v - [p - o_j]_\\times J_\\omega`."""
    gmodel, _ = ca.geometry(robot)
    gdata = gmodel.createData()
    pin.updateGeometryPlacements(robot.model, robot.data, gmodel, gdata)
    request = coal.DistanceRequest()
    request.gjk_initial_guess = coal.GJKInitialGuess.DefaultGuess
    request.gjk_convergence_criterion = coal.GJKConvergenceCriterion.DualityGap
    request.gjk_convergence_criterion_type = coal.GJKConvergenceCriterionType.Absolute
    request.gjk_tolerance = 1e-10
    request.gjk_max_iterations = 1000
    request.epa_tolerance = 1e-10

    def point_jacobian(joint: int, p: np.ndarray) -> np.ndarray:
        if joint == 0:
            return np.zeros((3, robot.nv))
        Jj = pin.getJointJacobian(robot.model, robot.data, joint, pin.LOCAL_WORLD_ALIGNED)
        r = p - robot.data.oMi[joint].translation
        return Jj[:3] - pin.skew(r) @ Jj[3:]

    rows, lower, states = [], [], []
    for pair in gmodel.collisionPairs:
        g1, g2 = gmodel.geometryObjects[pair.first], gmodel.geometryObjects[pair.second]
        M1, M2 = gdata.oMg[pair.first], gdata.oMg[pair.second]
        res = coal.DistanceResult()
        coal.distance(
            g1.geometry,
            coal.Transform3s(M1.rotation, M1.translation),
            g2.geometry,
            coal.Transform3s(M2.rotation, M2.translation),
            request,
            res,
        )
        d = float(res.min_distance)
        p1, p2 = np.array(res.getNearestPoint1()), np.array(res.getNearestPoint2())
        n = (p1 - p2) / np.linalg.norm(p1 - p2) if d > 1e-9 else -np.array(res.normal)
        rows.append(n @ (point_jacobian(g1.parentJoint, p1) - point_jacobian(g2.parentJoint, p2)))
        span = ca.d_influence - ca.d_safe
        lower.append(-ca.gain * (d - ca.d_safe) / span if d < ca.d_influence else -np.inf)
        states.append((d, p1, p2, n))
    return np.array(rows), np.array(lower), states


def _penetrating_panda(robot: Robot) -> CollisionAvoidance:
    """Primitive links, static obstacles and a ball around link 4 (always penetrating)."""
    tilted = pin.SE3(pin.utils.rpyToMatrix(0.3, 0.2, 0.0), np.array([0.45, 0.35, 0.5]))
    return CollisionAvoidance(
        [
            ("panda_hand", "table"),
            ("panda_link5", "pole"),
            ("panda_hand", "panda_link1"),
            ("panda_link5", "panda_link1"),
            ("panda_link3", "ball"),
            ("panda_hand", "big"),
        ],
        D_SAFE,
        0.5,
        GAIN,
        obstacles=[
            Obstacle("table", "box", (1.0, 1.0, 0.05), [0.5, 0.0, -0.05]),
            Obstacle("pole", "capsule", (0.04, 1.0), tilted),
            Obstacle("ball", "sphere", (0.1,), [0.3, -0.3, 0.6]),
            Obstacle("big", "sphere", (2.0,), [0.0, 0.0, 0.3]),  # holds the whole arm
        ],
        geometry_model=_primitive_panda(robot),
    )


@pytest.mark.parametrize("model", ["primitives", "meshes"])
def test_rows_equal_the_per_pair_computation(panda: Robot, model: str) -> None:
    """The batched pass (one computeDistances, joint Jacobians masked) gives the rows, bounds
    and states of a per-pair computation to 1e-12, separated, touching and penetrating pairs
    alike, on random configurations and on the same configuration twice."""
    if model == "primitives":
        ca = _penetrating_panda(panda)
    else:
        ca = CollisionAvoidance(
            [("panda_hand", "panda_link1"), ("panda_link7", "table"), ("panda_link5", "pole")],
            D_SAFE,
            0.5,
            GAIN,
            obstacles=[
                Obstacle("table", "box", (1.0, 1.0, 0.05), [0.5, 0.0, -0.05]),
                Obstacle("pole", "capsule", (0.03, 0.8), [0.4, 0.2, 0.4]),
            ],
        )
    rng = np.random.default_rng(7)
    signs = set()
    for _ in range(25):
        q = panda.random_configuration(rng)
        panda.update(q)
        for _ in range(2):  # a repeated call gives the same rows (no history in GJK)
            J, lower, upper = ca.bounds(panda, dt=0.01)
            J_ref, lower_ref, states_ref = _per_pair_rows(panda, ca)
            np.testing.assert_allclose(J, J_ref, rtol=0, atol=1e-12)
            np.testing.assert_array_equal(np.isinf(lower), np.isinf(lower_ref))
            finite = np.isfinite(lower)
            np.testing.assert_allclose(lower[finite], lower_ref[finite], rtol=0, atol=1e-12)
            assert np.all(upper == np.inf)
            for s, (d, p1, p2, n) in zip(ca.states, states_ref, strict=True):
                np.testing.assert_allclose(s.distance, d, rtol=0, atol=1e-12)
                np.testing.assert_allclose(s.point1, p1, rtol=0, atol=1e-12)
                np.testing.assert_allclose(s.point2, p2, rtol=0, atol=1e-12)
                np.testing.assert_allclose(s.normal, n, rtol=0, atol=1e-12)
                signs.add(bool(np.sign(d) > 0))
    assert signs == {True, False} if model == "primitives" else True in signs
