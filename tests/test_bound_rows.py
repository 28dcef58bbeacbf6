"""The compiled rows of a bound stack (taskprio.compiled.RowWriter) equal the Python fills.

``Stack.velocity`` of a stack with bound tasks writes the equality rows of its built-in tasks
and the rows of its joint limits in one numba call, straight into the HQP warm start's
buffers; user tasks and other bound tasks keep their own fills. Every test compares it with
an independent computation: each task's own ``evaluate`` (Pinocchio's Jacobians and
placements) with its velocity target, each limit's own ``bounds``, and the whole tick with a
twin stack on ``backend="reference"`` (the Python fills), the compiled path asserted.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pinocchio as pin
import pytest
from numpy.typing import NDArray

from taskprio.compiled import RowWriter
from taskprio.hierarchy import HQPWarmStart, Level, resolve_hqp
from taskprio.hierarchy.hqp import resolve_hqp_cascade, resolve_hqp_stacked
from taskprio.robot import Robot
from taskprio.stack import BoundVelocityResult, Stack, StackVelocityResult
from taskprio.tasks import (
    Bounded,
    ComTask,
    FrameTask,
    GazeTask,
    JointAccelerationLimits,
    JointPositionLimits,
    JointTask,
    JointVelocityLimits,
    OrientationTask,
    PositionTask,
    PostureTask,
)
from taskprio.tasks.base import Task
from taskprio.tasks.collision import CollisionAvoidance, Obstacle

Array = NDArray[np.float64]

#: Agreement of the compiled rows and ticks with the Python path, relative to max(1, |value|).
RTOL = 1e-12
DT = 0.01
#: Agreement of two cascades of daqp QPs on rows equal to 1e-12 [rad/s].
CASCADE_ATOL = 1e-8
#: Agreement of the compiled equality tick with the reference recursion on the Panda stack
#: of every kind, relative (its CoM level is ill-conditioned: a few 1e-10 measured).
SOLVE_RTOL = 1e-8
#: A Panda configuration away from its limits and singularities.
HOME = np.array([0.0, -0.4, 0.0, -2.0, 0.0, 1.6, 0.8, 0.02, 0.02])


@pytest.fixture(scope="module")
def panda() -> Robot:
    return Robot.from_example_robot_data("panda")


@pytest.fixture(scope="module")
def talos() -> Robot:
    return Robot.from_example_robot_data("talos")


def _close(a: Array, b: Array, what: str) -> None:
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape, what
    finite = np.isfinite(b)
    np.testing.assert_array_equal(np.isfinite(a), finite, err_msg=what)
    np.testing.assert_array_equal(a[~finite], b[~finite], err_msg=what)
    scale = np.maximum(1.0, np.abs(b[finite]))
    assert np.all(np.abs(a[finite] - b[finite]) <= RTOL * scale), what


def _near(robot: Robot, frame: str, rng: np.random.Generator, size: float) -> pin.SE3:
    M = robot.frame_transform(frame)
    return pin.SE3(M.rotation @ pin.exp3(size * rng.normal(size=3)), M.translation + size * 0.3)


def _panda_tasks(robot: Robot, rng: np.random.Generator, size: float = 0.2) -> list[Task]:
    """Every built-in kind of the writer, with masks, axes, weights, vector gains and a
    feed-forward velocity; targets ``size`` away from the robot's state."""
    pose = FrameTask(
        "pose", "panda_hand", _near(robot, "panda_hand", rng, size), kp=1.5, weight=2.0,
        axes="local",
    )  # fmt: skip
    pose.set_target(
        pin.SE3(pose.target_rotation, pose.target_position), velocity=rng.normal(size=6)
    )
    return [
        pose,
        PositionTask(
            "pos",
            "panda_link4",
            robot.frame_position("panda_link4") + 0.05,
            kp=[1.0, 2.0],
            mask=(1, 0, 1),
        ),
        OrientationTask(
            "ori",
            "panda_link6",
            _near(robot, "panda_link6", rng, 0.3).rotation,
            mask=(1, 0, 1),
            axes="panda_link2",
        ),
        ComTask("com", robot.com + size / 8, mask=(1, 1, 0), weight=0.5),
        JointTask("joint", "panda_finger_joint1", 0.02, kp=3.0),
        PostureTask("posture", robot.q + size * rng.normal(size=robot.nq), kp=0.5),
    ]


def _python_rows(stack: Stack, robot: Robot) -> tuple[Array, Array, Array]:
    """The stacked HQP rows assembled independently: per level, each task's evaluate() rows
    with their velocity targets, then each bound task's own bounds()."""
    Js, los, his = [], [], []
    for level, bounded in zip(stack.levels, stack._bounds):
        for t in level:
            terms = t.evaluate(robot)
            target = t.velocity_target(terms)
            Js.append(terms.jacobian), los.append(target), his.append(target)
        for b in bounded:
            J, lo, hi = b.bounds(robot, dt=DT)
            Js.append(J), los.append(lo), his.append(hi)
    return np.vstack(Js), np.concatenate(los), np.concatenate(his)


def _written_rows(stack: Stack, robot: Robot) -> tuple[Array, Array, Array]:
    """The rows the compiled tick resolved (the warm start's buffers), the path asserted."""
    rows = stack._bound_rows
    assert rows is not None and isinstance(rows.writer, RowWriter)
    ws = stack._warm.active
    assert ws is not None and ws.sizes == rows.sizes
    return ws.A.copy(), ws.lo.copy(), ws.hi.copy()


def _tick(stack: Stack, twin: Stack, robot: Robot) -> BoundVelocityResult:
    """One tick of both stacks: the compiled rows and the Python fills give the same answer."""
    got = stack.velocity(robot, dt=DT)
    ref = twin.velocity(robot, dt=DT)
    assert isinstance(got, BoundVelocityResult) and twin._bound_rows is None
    assert got.backend == ref.backend and got.backend.startswith("hqp:")
    if got.backend == "hqp:active-set":
        _close(got.qdot, ref.qdot, "qdot")
    else:  # daqp's cascade: its iterations move round-off of the rows to its own accuracy
        np.testing.assert_allclose(got.qdot, ref.qdot, rtol=0, atol=CASCADE_ATOL)
    assert len(got.errors) == len(ref.errors) == len(got.levels) == len(ref.levels)
    for k, (e, r) in enumerate(zip(got.errors, ref.errors)):
        _close(e, r, f"errors of level {k}")
    for k, (d, r) in enumerate(zip(got.levels, ref.levels)):
        if got.backend == "hqp:active-set":
            _close(d.residual, r.residual, f"slack of level {k}")
        else:
            np.testing.assert_allclose(d.residual, r.residual, rtol=0, atol=CASCADE_ATOL)
        assert d.rank == r.rank, k
    return got


def _signature(res: StackVelocityResult) -> Array:
    """qdot and every level's (weighted) task errors: what an edit may change."""
    return np.concatenate([res.qdot, *res.errors])


def _twins(levels: Callable[[], list]) -> tuple[Stack, Stack]:
    shared = levels()
    return Stack(shared), Stack(shared, backend="reference")


@pytest.mark.parametrize("seed", range(6))
def test_rows_equal_each_tasks_own_evaluate_and_bounds(panda: Robot, seed: int) -> None:
    """On random configurations (joints at, beyond and near their limits included) the rows
    written by the compiled writer are each task's evaluate() rows and velocity targets and
    each limit's bounds() to 1e-12, and the tick equals the Python fills' tick."""
    rng = np.random.default_rng(seed)
    panda.update(panda.random_configuration(rng))
    tasks = _panda_tasks(panda, rng)
    stack, twin = _twins(
        lambda: [
            [JointPositionLimits(panda, gain=0.3), JointVelocityLimits(panda)],
            [tasks[0], JointAccelerationLimits(panda, 4.0)],
            tasks[1:3],
            [tasks[3], tasks[4]],
            [tasks[5]],
        ]
    )
    lo_q, hi_q = panda.position_limits
    for q in (
        panda.random_configuration(rng),
        np.clip(panda.random_configuration(rng), lo_q + 1e-3, hi_q - 1e-3),
        np.where(rng.random(panda.nq) < 0.5, lo_q, hi_q),  # every joint at a limit
        hi_q + 0.05,  # beyond the upper limits: the rows ask to come back
    ):
        panda.update(q, rng.normal(size=panda.nv))
        _tick(stack, twin, panda)
        J, lo, hi = _written_rows(stack, panda)
        J_ref, lo_ref, hi_ref = _python_rows(stack, panda)
        _close(J, J_ref, "J")
        _close(lo, lo_ref, "lower")
        _close(hi, hi_ref, "upper")


def test_floating_base_rows_and_tick(talos: Robot) -> None:
    """Talos: feet, CoM and posture (full-size and joint-size targets) under hard limits."""
    rng = np.random.default_rng(3)
    q0 = talos.neutral()
    q0[2] = 1.0
    near = q0.copy()
    near[7:] += 0.1 * rng.normal(size=talos.nq - 7)
    for size in (talos.nq, talos.nq - 7):
        talos.update(q0)
        levels = [
            [JointPositionLimits(talos), JointVelocityLimits(talos)],
            [FrameTask("lf", "left_sole_link", _near(talos, "left_sole_link", rng, 0.02))],
            [FrameTask("rf", "right_sole_link", _near(talos, "right_sole_link", rng, 0.02))],
            [ComTask("com", talos.com + 0.02)],
            [PostureTask("posture", near[talos.nq - size :])],
        ]
        stack, twin = Stack(levels), Stack(levels, backend="reference")
        q = q0.copy()
        for _ in range(5):
            talos.update(q)
            got = _tick(stack, twin, talos)
            for name, a, b in zip(("J", "lower", "upper"), _written_rows(stack, talos),
                                  _python_rows(stack, talos)):  # fmt: skip
                _close(a, b, name)
            q = pin.integrate(talos.model, q, got.qdot * DT)


class _Shifted(Task):
    """A user task (no compiled form): a joint pair's difference, filled in Python."""

    def __init__(self, name: str, target: float) -> None:
        super().__init__(name, kp=2.0)
        self._set_value(target)

    def _set_value(self, target: object) -> None:
        self.target = np.array([float(target)])  # type: ignore[arg-type]

    def compute(self, robot: Robot) -> tuple[Array, Array, Array]:
        J = np.zeros((1, robot.nv))
        J[0, 1], J[0, 3] = 1.0, -1.0
        return self.target - (robot.q[1] - robot.q[3]), J, np.zeros(1)


def test_python_parts_between_compiled_ones(panda: Robot) -> None:
    """User tasks, a gaze task, a collision task and a bounded output keep their own fills in
    the same buffers, between compiled rows: the rows and the tick equal the Python path."""
    rng = np.random.default_rng(5)
    panda.update(panda.random_configuration(rng))
    tasks = _panda_tasks(panda, rng)
    box = Bounded(
        PositionTask("box", "panda_hand"),
        lower=panda.frame_position("panda_hand") - 0.1,
        upper=panda.frame_position("panda_hand") + 0.02,
    )
    avoid = CollisionAvoidance(
        [("panda_hand", "ball")], 0.02, 0.5, 0.3,
        obstacles=[Obstacle("ball", "sphere", (0.05,), panda.frame_position("panda_hand") + 0.2)],
    )  # fmt: skip
    gaze = GazeTask("gaze", "panda_link7", panda.frame_position("panda_hand") + 1.0)
    stack, twin = _twins(
        lambda: [
            [avoid, JointPositionLimits(panda)],
            [tasks[0], _Shifted("user", 0.3), box],
            [gaze, tasks[1]],
            [tasks[5]],
        ]
    )
    q = panda.random_configuration(rng)
    for _ in range(5):
        panda.update(q)
        got = _tick(stack, twin, panda)
        rows = stack._bound_rows
        assert rows is not None
        assert [t.name for t, _ in rows.tasks] == ["user", "gaze"]
        assert [type(b) for b, _ in rows.bounds] == [CollisionAvoidance, Bounded]
        for name, a, b in zip(("J", "lower", "upper"), _written_rows(stack, panda),
                              _python_rows(stack, panda)):  # fmt: skip
            _close(a, b, name)
        q = pin.integrate(panda.model, q, got.qdot * DT)


Edit = Callable[[dict[str, Task], list], None]

#: Changes a user makes between ticks through the public setters or in place (small ones:
#: the tasks stay inside the limits).
EDITS: list[tuple[str, Edit]] = [
    ("FrameTask set_target", lambda k, b: k["pose"].set_target(
        pin.SE3(pin.exp3(np.array([0.01, 0.02, -0.03])) @ k["pose"].target_rotation,
                k["pose"].target_position + 0.01))),
    ("FrameTask target_position[:] += ...", lambda k, b: k["pose"].target_position.__iadd__(
        np.array([0.01, -0.01, 0.02]))),
    ("feed-forward velocity", lambda k, b: k["pose"].set_target(
        pin.SE3(k["pose"].target_rotation, k["pose"].target_position),
        velocity=[0.01, -0.02, 0.03, 0.0, 0.02, 0.01])),
    ("feed-forward removed", lambda k, b: k["pose"].set_target(
        pin.SE3(k["pose"].target_rotation, k["pose"].target_position))),
    ("kp = 2.5", lambda k, b: setattr(k["pose"], "kp", 2.5)),
    ("kp[...] = 0.7 (in place)", lambda k, b: k["pose"].kp.__setitem__(Ellipsis, 0.7)),
    ("kp per row", lambda k, b: setattr(k["pose"], "kp", [3.0, 0.5, 1.0, 1.0, 2.0, 1.0])),
    ("weight = 3.0", lambda k, b: setattr(k["com"], "weight", 3.0)),
    ("posture target[:3] += ...", lambda k, b: k["posture"].target.__setitem__(
        slice(0, 3), k["posture"].target[:3] + 0.05)),
    ("JointTask set_target", lambda k, b: k["joint"].set_target(0.03)),
    ("position-limit gain", lambda k, b: setattr(b[0], "gain", 0.001)),
    ("frame of a task (structure)", lambda k, b: setattr(k["pose"], "frame", "panda_link7")),
]  # fmt: skip


def test_edits_between_ticks_take_effect(panda: Robot) -> None:
    """Every change between ticks (targets, gains, weights, feed-forward, a limit's gain, a
    task's frame) alters the compiled bound tick exactly as the Python fills' tick."""
    rng = np.random.default_rng(9)
    panda.update(HOME)
    tasks = _panda_tasks(panda, rng, 0.02)
    k = {t.name: t for t in tasks}
    bounds = [JointPositionLimits(panda, gain=0.2), JointVelocityLimits(panda)]
    levels = [bounds, [k["pose"]], [k["pos"], k["joint"]], [k["com"]], [k["posture"]]]
    stack, twin = Stack(levels), Stack(levels, backend="reference")
    before = _signature(_tick(stack, twin, panda))
    for name, edit in EDITS:
        edit(k, bounds)
        after = _signature(_tick(stack, twin, panda))
        assert np.max(np.abs(after - before)) > 1e-9, name
        before = after


def test_eq_tick_edits_between_ticks_take_effect(panda: Robot) -> None:
    """The same changes on the compiled equality tick (its gather is the writer's): each
    tick equals backend="reference", the compiled path asserted."""
    rng = np.random.default_rng(10)
    panda.update(HOME)
    tasks = _panda_tasks(panda, rng, 0.02)
    k = {t.name: t for t in tasks}
    levels = [[k["pose"]], [k["pos"], k["joint"]], [k["com"]], [k["posture"]]]
    stack, twin = Stack(levels), Stack(levels, backend="reference")
    before = None
    for name, edit in [("none", lambda k, b: None), *EDITS[:-2], EDITS[-1]]:
        edit(k, [])
        got, ref = stack.velocity(panda), twin.velocity(panda)
        assert got.backend == "compiled" and ref.backend == "reference", name
        scale = np.maximum(1.0, np.abs(ref.qdot))
        assert np.all(np.abs(got.qdot - ref.qdot) <= SOLVE_RTOL * scale), name
        for e, r in zip(got.errors, ref.errors):
            _close(e, r, name)
        after = _signature(got)
        assert before is None or np.max(np.abs(after - before)) > 1e-6, name
        before = after


def test_limit_descriptions_are_read_only(panda: Robot) -> None:
    """The arrays the writer reads at its build cannot be edited behind its back."""
    pos, vel = JointPositionLimits(panda), JointVelocityLimits(panda)
    acc = JointAccelerationLimits(panda, 2.0)
    for a in (pos.q_indices, pos.q_min, pos.q_max, vel.v_max, acc.a_max):
        with pytest.raises(ValueError):
            a[0] = 0.0
    lo, hi = panda.position_limits
    np.testing.assert_array_equal(pos.q_min, lo[pos.q_indices])
    np.testing.assert_array_equal(pos.q_max, hi[pos.q_indices])


def test_bad_values_are_named_by_the_python_path(panda: Robot) -> None:
    """A NaN written into a target reaches the Python path's error; a bad dt is named."""
    panda.update(panda.neutral())
    pose = FrameTask("pose", "panda_hand", panda.frame_transform("panda_hand"))
    stack = Stack([JointPositionLimits(panda), pose])
    stack.velocity(panda, dt=DT)
    with pytest.raises(ValueError, match="dt"):
        stack.velocity(panda, dt=0.0)
    pose.target_position[0] = np.nan
    with pytest.raises(ValueError):
        stack.velocity(panda, dt=DT)
    pose.target_position[0] = 0.3
    assert isinstance(stack.velocity(panda, dt=DT), BoundVelocityResult)


def test_results_keep_their_values_and_are_frozen(panda: Robot) -> None:
    """A tick's result is not changed by the next tick, and cannot be assigned to."""
    rng = np.random.default_rng(12)
    panda.update(panda.random_configuration(rng))
    pose = FrameTask("pose", "panda_hand", _near(panda, "panda_hand", rng, 0.1))
    stack = Stack([JointPositionLimits(panda), pose, PostureTask("p", panda.neutral())])
    first = stack.velocity(panda, dt=DT)
    kept = (first.qdot.copy(), [e.copy() for e in first.errors],
            [d.residual.copy() for d in first.levels])  # fmt: skip
    panda.update(panda.random_configuration(rng))
    stack.velocity(panda, dt=DT)
    np.testing.assert_array_equal(first.qdot, kept[0])
    for a, b in zip(first.errors, kept[1]):
        np.testing.assert_array_equal(a, b)
    for d, r in zip(first.levels, kept[2]):
        np.testing.assert_array_equal(d.residual, r)
    with pytest.raises(AttributeError):
        first.qdot = np.zeros(panda.nv)  # type: ignore[misc]


def test_stacked_warm_buffers_equal_resolve_hqp() -> None:
    """resolve_hqp_stacked on the warm start's own buffers (no copy, no check) gives the
    levels of resolve_hqp on the same Level objects, feasible and infeasible, and its result
    keeps its values after the next call."""
    rng = np.random.default_rng(13)
    warm = HQPWarmStart()
    sizes = (5, 3, 4)
    n = 6
    kept = []
    backends: set[str] = set()
    for trial in range(20):
        A, lo, hi = warm.rows(sizes, n)
        A[...] = rng.normal(size=A.shape)
        x0 = rng.normal(size=n)
        mid = A @ x0 + (rng.normal(size=A.shape[0]) if trial % 2 else 0.0)
        width = rng.random(A.shape[0])
        lo[...], hi[...] = mid - width, mid + width
        lo[5:8] = hi[5:8] = mid[5:8]  # an equality level
        levels = [Level(A[a:b].copy(), lo[a:b].copy(), hi[a:b].copy())
                  for a, b in ((0, 5), (5, 8), (8, 12))]  # fmt: skip
        got = resolve_hqp_stacked(A, lo, hi, sizes, warm_start=warm)
        ref = resolve_hqp(levels)
        cascade = resolve_hqp_cascade(levels)
        backends.add(got.backend)
        assert got.backend == ref.backend and cascade.backend != "active-set"
        np.testing.assert_allclose(got.x, ref.x, rtol=0, atol=1e-12)
        for g, r, c in zip(got.levels, ref.levels, cascade.levels):
            np.testing.assert_allclose(g.slack, r.slack, rtol=0, atol=1e-12)
            np.testing.assert_array_equal(g.active, r.active)
            assert abs(g.slack_norm - c.slack_norm) <= 1e-6 * (1.0 + c.slack_norm)
        kept.append((got, got.x.copy(), [lv.slack.copy() for lv in got.levels]))
    assert "active-set" in backends
    for got, x, slacks in kept:
        np.testing.assert_array_equal(got.x, x)
        for lv, s in zip(got.levels, slacks):
            np.testing.assert_array_equal(lv.slack, s)
