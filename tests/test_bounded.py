r"""Bounds on task outputs (taskprio.tasks.bounded) against independent computations.

- The output y, its rate :math:`\dot y = J v` and its drift :math:`\dot J v` against Pinocchio
  on a separate data object and central finite differences along :math:`q \oplus t v`
  (constant v, so :math:`\ddot y = \dot J v`), at random, near-singular (the cone's axis on
  the world axis, an arm stretched) and degenerate states.
- The velocity and acceleration bound forms against their closed forms from those
  independent values, including open sides and the one-step rate cap.
- Support polygons against scipy's convex hull and Delaunay point location and the distance
  of a point to each edge's line by the cross product.
- Bad input is a TaskprioError naming the bad thing.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from scipy.spatial import ConvexHull, Delaunay

import taskprio as tp
from taskprio.errors import TaskprioError
from taskprio.robot import Robot
from taskprio.tasks.bounded import (
    DEFAULT_BOUND_GAIN,
    Bounded,
    OrientationCone,
    SupportPolygonCoM,
    polygon_halfplanes,
)

DT = 0.01
H = 1e-5  # finite-difference step along q + t v


def _fd(f, robot: Robot, q: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Central first and second differences of f(q) along q(t) = q (+) t v at t = 0."""
    qp = pin.integrate(robot.model, q, H * v)
    qm = pin.integrate(robot.model, q, -H * v)
    fp, f0, fm = f(qp), f(q), f(qm)
    return (fp - fm) / (2 * H), (fp - 2 * f0 + fm) / H**2


def _moving(robot: Robot, f, rng: np.random.Generator, configurations):
    """Per configuration: a random v, the robot updated at (q, v), and (v, y, ydot, yddot)."""
    for q in configurations:
        v = rng.normal(size=robot.nv)
        robot.update(q, v)
        yield (v, f(q), *_fd(f, robot, q, v))


def _frame(robot: Robot, frame: str, part: str):
    """q -> the frame's world ``translation`` or ``rotation`` on a separate Pinocchio data."""
    model = robot.model
    data = model.createData()
    fid = model.getFrameId(frame)

    def f(q: np.ndarray) -> np.ndarray:
        pin.framesForwardKinematics(model, data, q)
        return np.array(getattr(data.oMf[fid], part))

    return f


def _com(robot: Robot):
    model = robot.model
    data = model.createData()

    def f(q: np.ndarray) -> np.ndarray:
        return np.array(pin.centerOfMass(model, data, q))

    return f


# ----------------------------------------------------------------------------- Bounded
def test_position_box_rows_against_pinocchio(panda: Robot) -> None:
    """y = the hand position (target 0), J v = ydot and Jdot v = yddot by finite differences
    (random and near-singular states); the bound rows equal the closed forms built from those
    independent values."""
    rng = np.random.default_rng(0)
    pos = _frame(panda, "panda_hand", "translation")
    lower = np.array([0.2, -0.3, -np.inf])
    upper = np.array([0.6, np.inf, 0.8])
    gain = np.array([2.0, 5.0, 20.0])
    box = Bounded(tp.PositionTask("hand", "panda_hand"), lower=lower, upper=upper, gain=gain)
    # random states, then the arm almost stretched (joint 4 at its limit): J near singular
    stretched = np.array([0.0, 0.3, 0.0, -0.0698, 0.0, 0.2, 0.0, 0.0, 0.0])
    states = [panda.random_configuration(rng) for _ in range(15)]
    states += [stretched, stretched + 1e-6 * rng.normal(size=9)]
    for v, y, ydot, yddot in _moving(panda, pos, rng, states):
        np.testing.assert_allclose(box.output(panda), y, atol=1e-12)
        J, lo, hi = box.bounds(panda, dt=DT)
        np.testing.assert_allclose(J @ v, ydot, atol=1e-6)
        np.testing.assert_allclose(lo, gain * (lower - y), atol=1e-12)
        np.testing.assert_allclose(hi, gain * (upper - y), atol=1e-12)
        Ja, la, ha = box.acceleration_bounds(panda, dt=DT)
        np.testing.assert_allclose(Ja, J, atol=0)
        kp, kd = gain**2, 2 * gain
        want_lo = kp * (lower - y) - kd * ydot - yddot
        want_hi = kp * (upper - y) - kd * ydot - yddot
        fin = np.isfinite(lower)
        np.testing.assert_allclose(la[fin], want_lo[fin], rtol=1e-6, atol=1e-3)
        np.testing.assert_allclose(ha[np.isfinite(upper)], want_hi[np.isfinite(upper)], 1e-6, 1e-3)
        assert np.all(la[~fin] == -np.inf) and np.all(ha[~np.isfinite(upper)] == np.inf)


def test_output_is_measured_from_the_target(panda: Robot) -> None:
    """y = x - x_d: moving the target shifts the output by it and the rows not at all."""
    rng = np.random.default_rng(1)
    q = panda.random_configuration(rng)
    panda.update(q)
    shift = np.array([0.1, -0.2, 0.3])
    at0 = Bounded(tp.ComTask("c"), upper=1.0)
    moved = Bounded(tp.ComTask("c2", shift), upper=1.0)
    np.testing.assert_allclose(moved.output(panda), at0.output(panda) - shift, atol=1e-14)
    np.testing.assert_allclose(at0.output(panda), _com(panda)(q), atol=1e-12)
    np.testing.assert_allclose(moved.bounds(panda, dt=DT)[0], at0.bounds(panda, dt=DT)[0])


def test_joint_box_one_step_never_crosses(panda: Robot) -> None:
    """Joint values in a box: any velocity inside the rows keeps one Euler step inside the box
    (Pinocchio integrates), with the rate capped at 1/dt when the gain is larger."""
    rng = np.random.default_rng(2)
    lo_q, hi_q = -0.5, 0.7
    for gain in (5.0, 500.0):
        bound = tp.JointTask("j4", "panda_joint4").within(lo_q - 1.5, hi_q - 1.5, gain=gain)
        iv = panda.joint_v_index("panda_joint4")
        for _ in range(20):
            q = panda.random_configuration(rng)
            q[iv] = rng.uniform(lo_q - 1.5, hi_q - 1.5)
            panda.update(q)
            J, lo, hi = bound.bounds(panda, dt=DT)
            np.testing.assert_allclose(J[0], np.eye(panda.nv)[iv])
            rate = min(gain, 1 / DT)
            np.testing.assert_allclose(lo, rate * (lo_q - 1.5 - q[iv]), atol=1e-12)
            for t in (0.0, 1.0, rng.uniform()):
                v = np.zeros(panda.nv)
                v[iv] = lo[0] + t * (hi[0] - lo[0])
                q1 = pin.integrate(panda.model, q, v * DT)
                assert lo_q - 1.5 - 1e-12 <= q1[iv] <= hi_q - 1.5 + 1e-12


def test_within_is_bounded_with_the_default_gain(panda: Robot) -> None:
    task = tp.PositionTask("p", "panda_hand")
    b = task.within(upper=[1.0, 1.0, 1.0])
    assert isinstance(b, tp.Bounded) and b.task is task
    assert float(b.gain) == DEFAULT_BOUND_GAIN and np.all(b.lower == -np.inf)
    assert tp.tasks.Bounded is tp.Bounded


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"lower": 1.0, "upper": 0.0}, "above upper"),
        ({"lower": [0.0, np.nan, 0.0]}, r"lower\[1\] is NaN"),
        ({"lower": np.inf}, "lower \\+inf"),
        ({"gain": 0.0}, "gain must be finite and > 0"),
        ({"gain": [1.0, -1.0, 1.0]}, "gain must be finite and > 0"),
        ({"lower": [0.0, 0.0], "upper": [1.0, 1.0, 1.0]}, r"\[2, 3\] entries"),
        ({"lower": [[0.0]]}, "1-D array"),
    ],
)
def test_bad_bounds_are_named(kwargs: dict, match: str) -> None:
    with pytest.raises(TaskprioError, match=match):
        Bounded(tp.PositionTask("p", "panda_hand"), **kwargs)


def test_bad_shapes_and_tasks_are_named(panda: Robot) -> None:
    panda.update(panda.neutral())
    b = Bounded(tp.PositionTask("p", "panda_hand"), upper=[1.0, 1.0])
    with pytest.raises(TaskprioError, match="'p': upper has 2 entries, the task has 3 rows"):
        b.bounds(panda, dt=DT)
    with pytest.raises(TaskprioError, match="dt"):
        Bounded(tp.PositionTask("p", "panda_hand"), upper=1.0).bounds(panda, dt=0.0)
    with pytest.raises(TaskprioError, match="wraps a Task"):
        Bounded(object())  # type: ignore[arg-type]
    with pytest.raises(TaskprioError, match="set-based"):
        Bounded(tp.JointLimitTask("jl", panda))


# ----------------------------------------------------------------------------- the cone
def _cone_value(robot: Robot, frame: str, a_b: np.ndarray, c: np.ndarray):
    rot = _frame(robot, frame, "rotation")
    return lambda q: np.array([c @ rot(q) @ a_b])


def _cone_states(panda: Robot, rng: np.random.Generator):
    """Random states, then states with the axis almost on the world axis and opposite."""
    for _ in range(12):
        yield panda.random_configuration(rng)
    # the hand's z axis points down at this configuration: near theta = pi for world +z,
    # near theta = 0 for world -z (both near-singular rows)
    q = np.array([0.0, 0.0, 0.0, -1.5708, 0.0, 1.5708, 0.785, 0.02, 0.02])
    yield q
    yield q + 1e-4 * rng.normal(size=q.size)


@pytest.mark.parametrize("world_axis", [(0.0, 0.0, 1.0), (0.0, 0.0, -1.0), (1.0, 2.0, -0.5)])
def test_cone_row_against_finite_differences(panda: Robot, world_axis: tuple) -> None:
    rng = np.random.default_rng(3)
    a_b = np.array([0.0, 0.0, 1.0])
    c = np.asarray(world_axis) / np.linalg.norm(world_axis)
    alpha = 0.4
    cone = OrientationCone("panda_hand", a_b, alpha, world_axis=world_axis, gain=3.0)
    f = _cone_value(panda, "panda_hand", a_b, c)
    for v, y, ydot, yddot in _moving(panda, f, rng, _cone_states(panda, rng)):
        np.testing.assert_allclose(cone.output(panda), y, atol=1e-12)
        assert cone.angle(panda) == pytest.approx(np.arccos(np.clip(y[0], -1, 1)), abs=1e-9)
        J, lo, hi = cone.bounds(panda, dt=DT)
        assert J.shape == (1, panda.nv) and hi[0] == np.inf
        np.testing.assert_allclose(J @ v, ydot, atol=1e-6)
        np.testing.assert_allclose(lo, 3.0 * (np.cos(alpha) - y), atol=1e-12)
        _, la, _ = cone.acceleration_bounds(panda, dt=DT)
        want = 9.0 * (np.cos(alpha) - y) - 6.0 * ydot - yddot
        np.testing.assert_allclose(la, want, rtol=1e-6, atol=2e-3)


def test_cone_row_vanishes_on_its_axis(panda: Robot) -> None:
    """At theta = 0 no motion leaves the cone to first order: the exact Jacobian is zero."""
    panda.update(np.array([0.0, 0.0, 0.0, -1.5708, 0.0, 1.5708, 0.785, 0.02, 0.02]))
    down = panda.frame_rotation("panda_hand")[:, 2]
    cone = OrientationCone("panda_hand", (0, 0, 1), 0.3, world_axis=down)
    J, lo, _ = cone.bounds(panda, dt=DT)
    np.testing.assert_allclose(J, 0.0, atol=1e-12)
    assert lo[0] < 0.0  # inside: the row 0 >= negative holds


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (((0, 0, 1), 0.0), "half_angle"),
        (((0, 0, 1), np.pi), "below pi"),
        (((0, 0, 0), 0.3), "axis must be a nonzero"),
        (((0, 0), 0.3), "axis"),
    ],
)
def test_bad_cones_are_named(args: tuple, match: str) -> None:
    with pytest.raises(TaskprioError, match=match):
        OrientationCone("panda_hand", *args)


# ----------------------------------------------------------------------------- polygons
def _random_convex(rng: np.random.Generator, k: int, scale: float = 0.3) -> np.ndarray:
    pts = rng.normal(size=(k, 2)) * scale * rng.uniform(0.1, 3.0, size=2)
    hull = ConvexHull(pts)
    return pts[hull.vertices]


def _same_set(N: np.ndarray, b: np.ndarray, hull: np.ndarray, pts: np.ndarray) -> None:
    """{p : N p <= b} holds the points scipy's Delaunay locates in the hull (off the edges)."""
    inside = Delaunay(hull).find_simplex(pts) >= 0
    margin = N @ pts.T - b[:, None]
    clear = np.min(np.abs(margin), axis=0) > 1e-9
    assert np.array_equal(np.all(margin <= 0, axis=0)[clear], inside[clear])


def test_halfplanes_against_scipy(rng: np.random.Generator) -> None:
    """N p <= b exactly for the points Delaunay locates inside the hull; b - N p is each
    edge line's distance by the cross product; either vertex order gives the same set."""
    for trial in range(30):
        P = _random_convex(rng, int(rng.integers(3, 12)))
        if trial % 2:
            P = P[::-1]  # clockwise
        if trial % 5 == 0:  # a sliver: nearly degenerate
            P = P * np.array([1.0, 1e-3])
        N, b = polygon_halfplanes(P)
        np.testing.assert_allclose(np.linalg.norm(N, axis=1), 1.0)
        pts = P.mean(axis=0) + rng.normal(size=(200, 2)) * np.ptp(P, axis=0)
        _same_set(N, b, P, pts)
        for i in range(P.shape[0]):
            a, e = P[i], P[(i + 1) % P.shape[0]] - P[i]
            rel = pts - a
            dist = np.abs(e[0] * rel[:, 1] - e[1] * rel[:, 0]) / np.linalg.norm(e)
            np.testing.assert_allclose(np.abs(b[i] - pts @ N[i]), dist, atol=1e-12)


def test_polygon_margin_moves_edges_in(rng: np.random.Generator) -> None:
    P = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    N, b = polygon_halfplanes(P, margin=0.1)
    inner = np.array([[0.1, 0.1], [0.9, 0.1], [0.9, 0.9], [0.1, 0.9]])
    np.testing.assert_allclose(np.max(N @ inner.T - b[:, None], axis=0), 0.0, atol=1e-15)
    with pytest.raises(TaskprioError, match="leaves nothing"):
        polygon_halfplanes(P, margin=0.5)


@pytest.mark.parametrize(
    ("polygon", "match"),
    [
        ([[0, 0], [1, 0]], "k >= 3"),
        ([[0, 0], [1, 0], [1, 1], [0.2, 0.2], [0, 1]], "convex"),
        ([[0, 0], [1, 1], [1, 0], [0, 1]], "convex"),  # self-intersecting
        ([[0, 0], [2, 0], [2, 2], [0, 2], [2, 0], [0, 0]], "coincide|convex"),
        ([[0, 0], [1, 0], [2, 0]], "convex"),
        ([[0, 0], [1, 0], [0, np.nan]], "finite"),
        ([[0, 0], [0, 0], [1, 1]], "coincide"),
    ],
)
def test_bad_polygons_are_named(polygon: list, match: str) -> None:
    with pytest.raises(TaskprioError, match=match):
        polygon_halfplanes(polygon)


def test_star_polygon_is_refused() -> None:
    """A pentagram turns one way at every vertex but twice around: not simple."""
    ang = np.arange(5) * 4 * np.pi / 5
    with pytest.raises(TaskprioError, match="convex and simple"):
        polygon_halfplanes(np.column_stack([np.cos(ang), np.sin(ang)]))


def test_com_polygon_rows_against_pinocchio(panda: Robot) -> None:
    rng = np.random.default_rng(4)
    P = np.array([[-0.2, -0.2], [0.3, -0.1], [0.25, 0.2], [-0.1, 0.25]])
    poly = SupportPolygonCoM(P, margin=0.01, gain=4.0)
    N, b = polygon_halfplanes(P, 0.01)
    com = _com(panda)
    states = (panda.random_configuration(rng) for _ in range(10))
    for v, c, cdot, cddot in _moving(panda, com, rng, states):
        J, lo, hi = poly.bounds(panda, dt=DT)
        assert np.all(lo == -np.inf)
        np.testing.assert_allclose(hi, 4.0 * (b - N @ c[:2]), atol=1e-12)
        np.testing.assert_allclose(J @ v, N @ cdot[:2], atol=1e-6)
        np.testing.assert_allclose(poly.distances(panda), b - N @ c[:2], atol=1e-12)
        _, _, ha = poly.acceleration_bounds(panda, dt=DT)
        want = 16.0 * (b - N @ c[:2]) - 8.0 * N @ cdot[:2] - N @ cddot[:2]
        np.testing.assert_allclose(ha, want, rtol=1e-6, atol=1e-3)
    tri = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    poly.set_polygon(tri, margin=0.0)
    N3, b3 = polygon_halfplanes(tri)
    np.testing.assert_allclose(poly.normals, N3)
    np.testing.assert_allclose(poly.offsets, b3)
    assert poly.bounds(panda, dt=DT)[0].shape == (3, panda.nv)


def test_polygon_accepts_the_whole_body_support_polygon(rng: np.random.Generator) -> None:
    """The hull taskprio.control.wholebody computes (its convex_hull, behind support_polygon)
    of contact-like point clouds is accepted and gives the same set as scipy's hull."""
    from taskprio.control.wholebody import convex_hull

    for _ in range(20):
        feet = np.vstack([c + rng.uniform(-0.1, 0.1, size=(4, 2)) for c in rng.normal(size=(2, 2))])
        N, b = polygon_halfplanes(convex_hull(feet))
        pts = feet.mean(axis=0) + rng.normal(size=(100, 2)) * np.ptp(feet, axis=0)
        _same_set(N, b, feet[ConvexHull(feet).vertices], pts)
