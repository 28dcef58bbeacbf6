"""The compiled velocity tick (taskprio.compiled) equals the Python task fills + resolver.

For stacks of built-in tasks, ``Stack.velocity`` runs one numba ``Program``. Every test here
compares it with an independent computation: the Python path (task ``fill`` methods and the
plain NumPy reference resolver, on a twin stack sharing the same task objects), Pinocchio's
own frame Jacobians, placements, CoM and ``log3``.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import subprocess
import sys
import zlib
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from taskprio import models
from taskprio.compiled import Program, _log3, frame_placements_view
from taskprio.errors import TaskprioError
from taskprio.hierarchy import LOST_DIRECTION_TOL, Problem, resolve
from taskprio.inverses import Damped, Pinv, VariableDamping
from taskprio.robot import Robot
from taskprio.stack import CompiledVelocityResult, Stack, StackVelocityResult
from taskprio.tasks import (
    ComTask,
    FrameTask,
    JointLimitTask,
    JointTask,
    OrientationTask,
    PositionTask,
    PostureTask,
)
from taskprio.tasks.base import Task

Array = NDArray[np.float64]
T = TypeVar("T")
Pick = Callable[[Sequence[Any]], Any]

#: Agreement of the compiled tick with the Python path, relative to max(1, |value|).
RTOL = 1e-12
#: Agreement of the kernel's solve with the reference resolver on the same rows, relative to
#: max(1, |qdot|), on well-conditioned stacks; near-singular ones get the first-order bound
#: of :func:`_solve_tol` (the engine's Jacobi SVD and the reference's LAPACK SVD each give a
#: level's inverted directions to about n eps kappa relative).
SOLVE_RTOL = 5e-12
#: Constant of that bound (measured: differences stay below 2 n eps kappa).
KAPPA_FACTOR = 20.0
#: Agreement of the kernel's Jacobian rows and errors with Pinocchio (absolute).
ATOL_PIN = 1e-13
_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED

COMBOS = [("nakamura", "exact"), ("chiaverini", "exact"), ("chiaverini", "damped")]
INVERSES: dict[str, Any] = {
    "pinv": "pinv",
    "pinv_rcond": Pinv(rcond=1e-3),
    "damped": Damped(damping=0.05),
    "variable_on": VariableDamping(eps=50.0, lambda_max=0.3),  # always damping
    "variable": VariableDamping(eps=0.3, lambda_max=0.1),
    "per_level": None,  # one policy per level, see _per_level
}
POSE_MASKS: list[tuple[int, ...] | None] = [
    None,
    (1, 1, 1, 0, 0, 0),
    (0, 0, 0, 1, 1, 1),
    (1, 0, 1, 1, 0, 1),
    (0, 0, 1, 0, 0, 0),
]
AXIS_MASKS: list[tuple[int, ...] | None] = [None, (1, 0, 1), (0, 1, 0), (1, 1, 0)]
WEIGHTS = [1.0, 0.5, 3.0]


# --------------------------------------------------------------------------- robots
@functools.cache
def _robot(name: str) -> Robot:
    """One robot per name and worker (tests update it before every use)."""
    if name == "snake":
        return models.snake(10)
    if name == "snake_floating":
        return models.snake(6, floating_base=True)
    if name == "arm":
        return models.anthropomorphic7()
    return Robot.from_example_robot_data(name)


# --------------------------------------------------------------------------- comparisons
def _python_path(stack: Stack, robot: Robot, **kw: Any) -> StackVelocityResult:
    """The Python fills + reference resolver on a twin stack holding the same tasks."""
    twin = Stack(
        stack.levels,
        method=stack.method,
        inverse=stack.inverse,
        projector=stack.projector,
        backend="reference",
    )
    res = twin.velocity(robot, **kw)
    assert twin._program is None
    assert res.backend == "reference" and not res.handed_over
    return res


def _compiled(stack: Stack, robot: Robot) -> StackVelocityResult:
    """``stack.velocity`` asserting that the program was built for this stack and answered."""
    res = stack.velocity(robot)
    assert isinstance(stack._program, Program)
    assert res.backend == "compiled"
    return res


def _close(got: Any, ref: Any, what: str, rtol: float = RTOL, extra: float = 0.0) -> None:
    """|got - ref| <= rtol * max(1, |ref|) + extra, non-finite entries equal."""
    a = np.asarray(got, dtype=float)
    b = np.asarray(ref, dtype=float)
    assert a.shape == b.shape, f"{what}: shape {a.shape} != {b.shape}"
    if a.size == 0:
        return
    fin = np.isfinite(b)
    assert np.array_equal(np.isfinite(a), fin), f"{what}: {a} vs {b}"
    assert np.array_equal(a[~fin], b[~fin]), f"{what}: {a} vs {b}"
    scale = max(1.0, float(np.max(np.abs(b[fin]), initial=0.0)))
    err = float(np.max(np.abs(a[fin] - b[fin]), initial=0.0))
    tol = rtol * scale + extra
    assert err <= tol, f"{what}: |diff| = {err:.3g} > {rtol:.0e} * {scale:.3g} + {extra:.3g}"


def _assert_same(
    got: StackVelocityResult, ref: StackVelocityResult, rtol: float = RTOL, extra: float = 0.0
) -> None:
    """qdot, every level's sigma_min, damping, rank, residual and the errors agree (qdot and
    residuals to rtol relative to max(1, |qdot|), plus ``extra``)."""
    _close(got.qdot, ref.qdot, "qdot", rtol, extra)
    xs = max(1.0, float(np.max(np.abs(ref.qdot), initial=0.0)))
    assert len(got.levels) == len(ref.levels)
    assert len(got.errors) == len(ref.errors)
    for k, (a, b) in enumerate(zip(got.levels, ref.levels)):
        assert a.rank == b.rank, f"level {k}: rank {a.rank} != {b.rank}"
        _close(a.sigma_min, b.sigma_min, f"level {k} sigma_min", rtol)
        _close(a.damping, b.damping, f"level {k} damping", rtol)
        _close(a.residual, b.residual, f"level {k} residual", 0.0, rtol * xs + 10 * extra)
    for k, (a, b) in enumerate(zip(got.errors, ref.errors)):
        _close(a, b, f"level {k} errors", rtol)


def _python_rows(stack: Stack, robot: Robot) -> Problem:
    """The problem (stacked rows, targets, sizes, set-based modes) of the Python task fills."""
    return Stack(stack.levels, backend="reference").build(robot)


def _program_rows(prog: Program) -> tuple[Array, Array, tuple[int, ...], Any]:
    """The program's rows without those it marks as never kept (guarded joints outside
    their bands, which the Python fills do not write): (J, b, sizes, modes or None)."""
    M = prog.J.shape[0]
    modes = prog.Wi[:M]
    keep = modes != 2
    offs = prog.offs
    sizes = tuple(int(np.count_nonzero(keep[offs[k] : offs[k + 1]])) for k in range(len(offs) - 1))
    kept = modes[keep].astype(np.int8)
    return prog.J[keep], prog.b[keep], sizes, kept if kept.any() else None


def _reference_solve(
    stack: Stack, J: Array, b: Array, sizes: tuple[int, ...], modes: Any = None
) -> Any:
    """The reference resolver on given stacked rows: (qdot, level diagnostics)."""
    problem = Problem(J, b, sizes, stack.method, stack.projector, stack.policies(), None, modes)
    sol = resolve(problem, "reference")
    assert sol.backend == "reference"
    return sol.x, sol.levels


def _kappa(J: Array, sizes: tuple[int, ...]) -> float:
    """Largest condition number ||J_k||_F / sigma_min,kept(J_k N_{k-1}) over the levels, with
    N_{k-1} the exact projector of the stacked higher levels from NumPy's pseudo-inverse and
    singular values below the recursion's floor (LOST_DIRECTION_TOL ||J_k||_F) counted lost:
    an independent estimate of how much each implementation's round-off is amplified."""
    n = J.shape[1]
    offs = np.cumsum((0, *sizes))
    N = np.eye(n)
    kappa = 1.0
    for k in range(len(sizes)):
        Jk = J[offs[k] : offs[k + 1]]
        norm = float(np.linalg.norm(Jk))
        s = np.linalg.svd(Jk @ N, compute_uv=False)
        kept = s[s > LOST_DIRECTION_TOL * norm]
        if kept.size:
            kappa = max(kappa, norm / float(kept[-1]))
        top = J[: offs[k + 1]]
        N = np.eye(n) - np.linalg.pinv(top, rcond=LOST_DIRECTION_TOL) @ top
    return kappa


def _solve_tol(J: Array, sizes: tuple[int, ...], rtol: float) -> float:
    """Relative tolerance of the engine against the reference on the same rows: ``rtol``, or
    the first-order bound KAPPA_FACTOR n eps kappa when the stack is ill-conditioned."""
    return max(rtol, KAPPA_FACTOR * J.shape[1] * np.finfo(float).eps * _kappa(J, sizes))


def _check(stack: Stack, robot: Robot, rtol: float = SOLVE_RTOL) -> StackVelocityResult:
    """One compiled tick equal to the Python path; returns the compiled result.

    When the kernel answered, three comparisons: its rows (J, b) equal the Python fills'
    (to 1e-14), its solve equals the reference resolver on its own rows (to ``rtol``), and
    the whole tick equals the Python path + reference to ``rtol`` plus the amount by which
    the reference itself moves between the two sets of rows (their round-off difference
    amplified by the stack's conditioning, measured, not assumed).
    """
    got = _compiled(stack, robot)
    ref = _python_path(stack, robot)
    extra = 0.0
    if type(got) is CompiledVelocityResult:
        prog = stack._program
        assert prog is not None
        py = _python_rows(stack, robot)
        J, b, sizes, modes = _program_rows(prog)
        assert sizes == py.sizes
        _close(J, py.J, "kernel rows J", 1e-14)
        _close(b, py.b, "kernel targets b", 1e-14)
        if py.modes is not None or modes is not None:
            assert modes is not None and py.modes is not None
            assert np.array_equal(modes, py.modes)
        x_own, d_own = _reference_solve(stack, J, b, sizes, modes)
        tol = _solve_tol(J, sizes, rtol)
        _close(got.qdot, x_own, "kernel solve", tol)
        for k, (a, d) in enumerate(zip(got.levels, d_own)):
            assert a.rank == d.rank, f"kernel solve level {k}"
            _close(a.sigma_min, d.sigma_min, f"kernel solve level {k} sigma_min", rtol)
        rtol = tol
        extra = float(np.max(np.abs(x_own - ref.qdot)))
    _assert_same(got, ref, rtol, extra)
    return got


def _signature(res: StackVelocityResult) -> Array:
    return np.concatenate([res.qdot, *res.errors, *(lv.residual for lv in res.levels)])


# --------------------------------------------------------------------------- stack builders
def _near(robot: Robot, frame: str, rng: np.random.Generator, scale: float) -> pin.SE3:
    """The frame's placement moved by a random twist of size ~scale (rotation < 2.2 rad)."""
    d = rng.normal(scale=scale, size=6)
    d[3:] *= min(1.0, 2.2 / max(np.linalg.norm(d[3:]), 1e-300))
    return robot.frame_transform(frame) * pin.exp6(pin.Motion(d))


def _kp(pick: Pick, rng: np.random.Generator, rows: int) -> Any:
    return 2.0 if pick(("scalar", "vector")) == "scalar" else rng.uniform(0.5, 4.0, rows)


def _feedforward(
    pick: Pick, rng: np.random.Generator, task: Task, target: Any, size: int, rows: int
) -> None:
    """Maybe a feed-forward velocity of the full size or of the masked size."""
    mode = pick((None, "full", "masked"))
    if mode is not None:
        task.set_target(target, velocity=rng.normal(size=size if mode == "full" else rows))


def _frame_task(
    pick: Pick,
    rng: np.random.Generator,
    robot: Robot,
    name: str,
    frame: str,
    axes: Sequence[str],
    kind: str | None = None,
) -> Task:
    """A FrameTask, PositionTask or OrientationTask with drawn mask, axes, gains, weight."""
    kind = pick(("pose", "position", "orientation")) if kind is None else kind
    size = 6 if kind == "pose" else 3
    mask = pick(POSE_MASKS if size == 6 else AXIS_MASKS)
    rows = size if mask is None else int(np.count_nonzero(mask))
    opts: dict[str, Any] = {
        "axes": pick(axes),
        "mask": mask,
        "kp": _kp(pick, rng, rows),
        "weight": pick(WEIGHTS),
    }
    M = _near(robot, frame, rng, pick((0.05, 0.4)))
    task: Task
    target: Any
    if kind == "pose":
        task, target = FrameTask(name, frame, M, **opts), M
    elif kind == "position":
        target = M.translation.copy()
        task = PositionTask(name, frame, target, **opts)
    else:
        target = M.rotation.copy()
        task = OrientationTask(name, frame, target, **opts)
    _feedforward(pick, rng, task, target, size, rows)
    return task


def _com_task(pick: Pick, rng: np.random.Generator, robot: Robot) -> Task:
    mask = pick(AXIS_MASKS)
    rows = 3 if mask is None else int(np.count_nonzero(mask))
    target = robot.com + rng.normal(scale=0.05, size=3)
    task = ComTask("com", target, mask=mask, kp=_kp(pick, rng, rows), weight=pick(WEIGHTS))
    _feedforward(pick, rng, task, target, 3, rows)
    return task


def _posture_task(pick: Pick, rng: np.random.Generator, robot: Robot) -> Task:
    """A posture of size nq, or nq - 7 (the joints) on a floating base."""
    qd = robot.random_configuration(rng)
    if robot.floating_base and pick(("full", "joints")) == "joints":
        qd = qd[7:]
    m = robot.nv - (6 if robot.floating_base else 0)
    task = PostureTask("posture", qd, kp=_kp(pick, rng, m), weight=pick(WEIGHTS))
    if pick((False, True)):
        task.set_target(qd, velocity=rng.normal(size=m))
    return task


def _joint_task(pick: Pick, rng: np.random.Generator, name: str, joint: str) -> Task:
    task = JointTask(name, joint, rng.uniform(-1, 1), kp=_kp(pick, rng, 1), weight=pick(WEIGHTS))
    if pick((False, True)):
        task.set_target(task.target, velocity=rng.normal(size=1))
    return task


def _levels(pick: Pick, rng: np.random.Generator, robot_name: str) -> list[list[Task]]:
    """Levels with every task kind, several tasks per level, drawn options."""
    robot = _robot(robot_name)
    if robot_name == "panda":
        ax = ("world", "local", "panda_link0", "panda_link5")
        return [
            [_frame_task(pick, rng, robot, "hand", "panda_hand", ax)],
            [
                _frame_task(pick, rng, robot, "elbow", "panda_link4", ax),
                _joint_task(pick, rng, "j7", "panda_joint7"),
            ],
            [
                _com_task(pick, rng, robot),
                _frame_task(pick, rng, robot, "f", "panda_leftfinger", ax),
            ],
            [_posture_task(pick, rng, robot)],
        ]
    if robot_name in ("talos", "g1"):
        if robot_name == "talos":
            feet, hands = ("left_sole_link", "right_sole_link"), ("gripper_left_base_link",)
            ax, joint = ("world", "local", "torso_2_link", "base_link"), "head_1_joint"
        else:
            feet, hands = ("left_ankle_roll_link", "right_ankle_roll_link"), ("left_rubber_hand",)
            ax, joint = ("world", "local", "pelvis"), robot.joint_names[-1]
        return [
            [
                FrameTask(f, f, robot.frame_transform(f), axes=pick(ax), weight=pick(WEIGHTS))
                for f in feet
            ],
            [_com_task(pick, rng, robot)],
            [
                *(_frame_task(pick, rng, robot, h, h, ax) for h in hands),
                _joint_task(pick, rng, "head", joint),
            ],
            [_posture_task(pick, rng, robot)],
        ]
    ax = ("world", "local", "link2")
    return [
        [_frame_task(pick, rng, robot, "ee", "ee", ax)],
        [_frame_task(pick, rng, robot, "mid", "link5", ax), _joint_task(pick, rng, "j3", "joint3")],
        [_com_task(pick, rng, robot)],
        [_posture_task(pick, rng, robot)],
    ]


def _per_level(n: int) -> list[Any]:
    cycle = [Damped(damping=0.05), "pinv", VariableDamping(eps=0.5, lambda_max=0.2), Pinv(1e-4)]
    return [cycle[k % len(cycle)] for k in range(n)]


def _stack(levels: list[list[Task]], combo: tuple[str, str], inverse: str) -> Stack:
    inv = INVERSES[inverse]
    return Stack(
        levels,
        method=combo[0],
        projector=combo[1],
        inverse=_per_level(len(levels)) if inv is None else inv,
    )


def _ticks(
    stack: Stack, robot: Robot, rng: np.random.Generator, n: int = 2, rtol: float = SOLVE_RTOL
) -> int:
    """n ticks at states around the current one (with and without a velocity), each equal
    to the Python path; returns how many the kernel answered.

    The states stay within ~0.3 rad of the one the targets were made at, so orientation
    errors stay below ~2.9 rad: pin.log3 itself is accurate only to ~1e-11 at pi - 1e-2.
    """
    q0 = robot.q.copy()
    compiled = 0
    for i in range(n):
        q = robot.integrate(q0, rng.normal(scale=0.1, size=robot.nv))
        robot.update(q, rng.normal(size=robot.nv) if i % 2 else None)
        res = _check(stack, robot, rtol)
        compiled += type(res) is CompiledVelocityResult
    robot.update(q0)
    return compiled


# --------------------------------------------------------------------------- 1. equality
@pytest.mark.parametrize("robot_name", ["panda", "talos", "snake"])
@settings(max_examples=25)
@given(data=st.data(), seed=st.integers(0, 2**32 - 1))
def test_random_stacks_equal_the_python_path(
    robot_name: str, data: st.DataObject, seed: int
) -> None:
    """Any drawn stack of built-in tasks (masks, axes, gains, weights, feed-forward, posture
    sizes, methods, projectors, inverses) gives the Python path's result at random states."""
    rng = np.random.default_rng(seed)
    robot = _robot(robot_name)
    robot.update(robot.random_configuration(rng))

    def pick(options: Sequence[Any]) -> Any:
        return data.draw(st.sampled_from(list(options)))

    levels = _levels(pick, rng, robot_name)
    stack = _stack(levels, pick(COMBOS), pick(list(INVERSES)))
    _ticks(stack, robot, rng)


def _light_levels(robot_name: str, rng: np.random.Generator) -> list[list[Task]]:
    """Every kind with few rows per level: levels keep well-separated singular values, so
    the kernel itself answers (no hand-over to the reference)."""
    robot = _robot(robot_name)
    if robot_name == "panda":
        hand, wrist, other, joint = "panda_hand", "panda_link7", "panda_link5", "panda_joint1"
    elif robot_name == "g1":
        hand, wrist, other, joint = "left_rubber_hand", "right_rubber_hand", "pelvis", None
    else:
        hand, wrist, other, joint = "ee", "link6", "link2", "joint1"
    M = _near(robot, hand, rng, 0.2)
    W = _near(robot, wrist, rng, 0.3)
    first: list[Task] = [PositionTask("hand", hand, M.translation, kp=[1.0, 2.0, 3.0])]
    if robot.floating_base:
        feet = ("left_ankle_roll_link", "right_ankle_roll_link")
        first = [FrameTask(f, f, _near(robot, f, rng, 0.01), weight=2.0) for f in feet]
    pose = FrameTask("wrist", wrist, W, axes=other, mask=(0, 1, 0, 1, 0, 0), weight=0.5)
    pose.set_target(W, velocity=[0.2, -0.1])  # masked size
    ori = OrientationTask("ori", hand, M.rotation, axes="local", mask=(0, 0, 1), kp=3.0)
    com = ComTask("com", robot.com + 0.02, mask=(1, 0, 0))
    com.set_target(com.target, velocity=[0.1, 0.2, 0.3])  # full size
    jt = JointTask("joint", joint or robot.joint_names[-1], 0.3, kp=2.0, weight=3.0)
    qd = robot.random_configuration(rng)
    posture = PostureTask("posture", qd[7:] if robot.floating_base else qd, kp=0.5)
    return [first, [pose, jt], [ori, com], [posture]]


@pytest.mark.parametrize("inverse", list(INVERSES))
@pytest.mark.parametrize("combo", COMBOS, ids=["nakamura", "chiaverini", "chiaverini-damped"])
@pytest.mark.parametrize("robot_name", ["panda", "g1", "snake"])
def test_every_option_equals_the_python_path(
    robot_name: str, combo: tuple[str, str], inverse: str
) -> None:
    """Every method x projector x inverse on a stack of every kind; the kernel itself
    answers these well-conditioned ticks (not a hand-over to the Python path)."""
    rng = np.random.default_rng(zlib.crc32(f"{robot_name}{combo}{inverse}".encode()))
    robot = _robot(robot_name)
    robot.update(robot.random_configuration(rng))
    stack = _stack(_light_levels(robot_name, rng), combo, inverse)
    _ticks(stack, robot, rng, n=3)


@pytest.mark.parametrize("inverse", list(INVERSES))
@pytest.mark.parametrize("combo", COMBOS, ids=["nakamura", "chiaverini", "chiaverini-damped"])
def test_kernel_answers_well_conditioned_stacks(
    combo: tuple[str, str], inverse: str, panda: Robot
) -> None:
    """On a well-conditioned stack the kernel itself answers every option (no hand-over
    on any of three ticks), equal to the Python path +
    reference to 1e-12."""
    rng = np.random.default_rng(zlib.crc32(f"{combo}{inverse}".encode()))
    panda.update(panda.random_configuration(rng))
    hand = _near(panda, "panda_hand", rng, 0.1)
    levels: list[list[Task]] = [
        [PositionTask("hand", "panda_hand", hand.translation, kp=[1.0, 2.0, 3.0])],
        [JointTask("j1", "panda_joint1", 0.3, weight=2.0)],
        # no posture: after damped projectors its projected rows keep tiny singular values
        # (lambda^2 / (sigma^2 + lambda^2)), which the kernel hands to the reference
        [OrientationTask("wrist", "panda_link7", hand.rotation, mask=(0, 1, 1), kp=0.5)],
    ]
    stack = _stack(levels, combo, inverse)
    assert _ticks(stack, panda, rng, n=3, rtol=RTOL) == 3


def test_every_kind_alone_and_both_posture_sizes(rng: np.random.Generator) -> None:
    """Each kind as the only task of a one-level and a two-level stack (Talos: posture of
    size nq and nq - 7, local and foreign axes, masked feed-forward)."""
    robot = _robot("talos")
    robot.update(robot.random_configuration(rng))
    hand = "gripper_left_base_link"
    M = _near(robot, hand, rng, 0.3)
    kinds: list[Callable[[], Task]] = [
        lambda: FrameTask("t", hand, M, axes="local", mask=(1, 0, 1, 0, 1, 1), kp=[1, 2, 3, 4]),
        lambda: PositionTask("t", hand, M.translation, axes="torso_2_link", mask=(1, 0, 1)),
        lambda: OrientationTask("t", hand, M.rotation, axes="local", weight=2.0, kp=3.0),
        lambda: ComTask("t", robot.com + 0.02, mask=(1, 1, 0), weight=0.5),
        lambda: PostureTask("t", robot.random_configuration(rng), kp=0.7),
        lambda: PostureTask("t", robot.random_configuration(rng)[7:], weight=2.0),
        lambda: JointTask("t", "arm_left_4_joint", -0.5, kp=4.0),
    ]
    for make in kinds:
        task = make()
        _check(Stack([task]), robot)
        second = make()
        second.name = "u"
        if isinstance(second, FrameTask):
            second.set_target(M, velocity=rng.normal(size=4))  # masked size
        elif isinstance(second, PositionTask | ComTask):
            second.set_target(second.target, velocity=rng.normal(size=3))  # full size
        stack = Stack(
            [FrameTask("foot", "left_sole_link", robot.frame_transform("left_sole_link")), second]
        )
        _check(stack, robot)


# --------------------------------------------------------------------------- 2. singular
def _singular_case(name: str) -> tuple[Robot, Array, list[list[Task]]]:
    """(robot, configuration, levels) of stretched, aligned or conflicting setups."""
    rng = np.random.default_rng(7)
    if name.startswith("panda"):
        robot = _robot("panda")
        q = robot.neutral()  # upright: joints 1, 3, 5 (and 7) aligned, elbow stretched
        if name == "panda_near":
            q = q + 1e-7 * rng.normal(size=robot.nq)
        if name == "panda_wrist":
            q = robot.random_configuration(rng)
            q[5] = 0.0  # joint 6 aligns joints 5 and 7
        robot.update(q)
        hand = "panda_hand"
        far = robot.frame_transform(hand)
        far.translation = far.translation + np.array([0.0, 0.0, 0.5])  # out of reach, upwards
        if name == "panda_conflict":
            return (
                robot,
                q,
                [
                    [PositionTask("a", hand, far.translation)],
                    [PositionTask("b", hand, far.translation - 0.8, kp=3.0)],  # fully conflicting
                    [OrientationTask("c", hand, pin.exp3(np.array([0.3, 0.0, 0.0])))],
                    [PostureTask("p", robot.random_configuration(rng))],
                ],
            )
        if name == "panda_duplicate":
            return (
                robot,
                q,
                [
                    [
                        PositionTask("a", hand, far.translation),
                        FrameTask("b", hand, far, weight=2.0),
                    ],
                    [PostureTask("p", robot.random_configuration(rng))],
                ],
            )
        return (
            robot,
            q,
            [
                [FrameTask("hand", hand, far)],
                [PositionTask("elbow", "panda_link4", robot.frame_position("panda_link4") + 0.1)],
                [PostureTask("p", robot.random_configuration(rng))],
            ],
        )
    if name.startswith("snake"):
        robot = _robot("snake")
        q = np.zeros(robot.nq) if name == "snake" else 1e-6 * rng.normal(size=robot.nq)
        robot.update(q)
        tip = robot.frame_position("ee")
        return (
            robot,
            q,
            [
                [
                    PositionTask("ee", "ee", tip + np.array([0.3, 0.0, 0.0]))
                ],  # straight and pulled outward
                [OrientationTask("o", "ee", pin.exp3(np.array([0.0, 0.0, 0.4])), axes="local")],
                [JointTask("j", "joint2", 0.2), ComTask("com", robot.com + 0.1, mask=(0, 1, 1))],
                [PostureTask("p", np.zeros(robot.nq))],
            ],
        )
    if name == "arm":
        robot = _robot("arm")
        q = np.zeros(robot.nq)
        robot.update(q)
        ee = robot.frame_names[-1]
        return (
            robot,
            q,
            [
                [FrameTask("ee", ee, _near(robot, ee, rng, 0.3))],
                [PostureTask("p", np.full(robot.nq, 0.2))],
            ],
        )
    robot = _robot("talos")
    q = robot.neutral()  # straight legs, arms down
    robot.update(q)
    feet = ["left_sole_link", "right_sole_link"]
    far = [
        robot.frame_position(h) + np.array([1.0, s, 0.5])
        for h, s in (("arm_left_7_link", 1), ("arm_right_7_link", -1))
    ]
    return (
        robot,
        q,
        [
            [FrameTask(f, f, robot.frame_transform(f)) for f in feet],
            [
                ComTask("com", robot.com + np.array([0.4, 0.0, 0.3]))
            ],  # outside the support, above reach
            [
                PositionTask("lh", "arm_left_7_link", far[0]),
                PositionTask("rh", "arm_right_7_link", far[1]),
            ],
            [
                PositionTask("lh2", "arm_left_7_link", far[0] - 1.0)
            ],  # conflicts with the level above
            [PostureTask("p", robot.neutral()[7:])],
        ],
    )


SINGULAR = [
    "panda",
    "panda_near",
    "panda_wrist",
    "panda_conflict",
    "panda_duplicate",
    "snake",
    "snake_near",
    "arm",
    "talos",
]


@pytest.mark.parametrize("inverse", ["pinv", "damped", "variable", "per_level"])
@pytest.mark.parametrize("combo", COMBOS, ids=["nakamura", "chiaverini", "chiaverini-damped"])
@pytest.mark.parametrize("case", SINGULAR)
def test_singular_configurations_equal_the_python_path(
    case: str, combo: tuple[str, str], inverse: str
) -> None:
    """Stretched, aligned and conflicting stacks whose levels lose rank still give the Python
    path's result (rank, sigma_min 0 included)."""
    robot, q, levels = _singular_case(case)
    robot.update(q)
    stack = _stack(levels, combo, inverse)
    res = _check(stack, robot)
    if inverse == "pinv" and case != "panda_near":
        assert any(lv.rank < lv.residual.size for lv in res.levels)  # really singular


def test_guard_admitted_near_singular_stack() -> None:
    """Talos at neutral (straight legs), feet + CoM + hands pulled away, Nakamura + pinv: the
    engine answers it itself (no hand-over) and equals the reference on its own rows within
    the conditioning bound of :func:`_solve_tol`."""
    robot, q, levels = _singular_case("talos")
    robot.update(q)
    stack = Stack(levels)
    got = _compiled(stack, robot)
    assert type(got) is CompiledVelocityResult
    assert stack._program is not None
    sizes = tuple(len(lv.residual) for lv in got.levels)
    x_own, _ = _reference_solve(stack, stack._program.J, stack._program.b, sizes)
    _close(got.qdot, x_own, "kernel solve", _solve_tol(stack._program.J, sizes, RTOL))


# --------------------------------------------------------------------------- 3. path taken
def test_program_is_built_for_built_in_tasks(panda: Robot) -> None:
    """A stack of built-in tasks runs a Program; the kernel's result type is the lazy one."""
    panda.update(panda.neutral() + 0.3)
    stack = Stack(
        [PositionTask("p", "panda_hand", [0.3, 0.2, 0.5]), PostureTask("q", panda.neutral())]
    )
    assert stack._program is None
    res = stack.velocity(panda)
    assert isinstance(stack._program, Program)
    assert isinstance(res, CompiledVelocityResult)
    prog = stack._program
    panda.update(panda.neutral() + 0.2)
    _check(stack, panda)
    assert stack._program is prog  # reused while the structure holds


class _SumTask(Task):
    """A user task: the sum of the first joints' positions."""

    def __init__(self, name: str, n: int, target: float = 0.3) -> None:
        super().__init__(name, kp=2.0)
        self.n = n
        self._set_value(target)

    def _set_value(self, target: Any) -> None:
        self.target = float(target)

    def compute(self, robot: Robot) -> tuple[Array, Array, Array]:
        J = np.zeros((1, robot.nv))
        J[0, : self.n] = 1.0
        return np.array([self.target - robot.q[: self.n].sum()]), J, np.zeros(1)


class _MyPosition(PositionTask):
    """A user subclass of a built-in kind."""


class _Halved(Pinv):
    """A user inverse policy (a subclass of a built-in one)."""

    def filter(self, s: Array) -> tuple[Array, float]:
        f, lam2 = super().filter(s)
        return 0.5 * f, lam2


def _unsupported(kind: str, robot: Robot) -> tuple[Stack, dict[str, Any]]:
    hand = PositionTask("hand", "panda_hand", [0.3, 0.1, 0.6])
    posture = PostureTask("posture", robot.neutral() + 0.1)
    if kind == "joint_limits":
        return Stack([hand, JointLimitTask("limits", robot), posture]), {}
    if kind == "user_task":
        return Stack([hand, _SumTask("sum", 3), posture]), {}
    if kind == "user_subclass":
        return Stack([_MyPosition("mine", "panda_link4", [0.1, 0.0, 0.4]), posture]), {}
    if kind == "user_inverse":
        return Stack([hand, posture], inverse=_Halved()), {}
    if kind == "user_inverse_per_level":
        return Stack([hand, posture], inverse=["pinv", _Halved()]), {}
    a = np.random.default_rng(3).normal(size=(robot.nv, robot.nv))
    return Stack([hand, posture]), {"weight": a @ a.T + robot.nv * np.eye(robot.nv)}


#: What answers each stack the compiled tick does not write: the engine, after the Python
#: fills, except for a user inverse policy, which only the reference can apply.
_PYTHON_FILLED = {
    "user_task": ("compiled", False),
    "user_subclass": ("compiled", False),
    "user_inverse": ("reference", True),
    "user_inverse_per_level": ("reference", True),
    "weight": ("compiled", False),
}


@pytest.mark.parametrize("kind", list(_PYTHON_FILLED))
def test_python_filled_stacks_are_solved_by_the_engine(kind: str, panda: Robot) -> None:
    """User tasks and a weighted solve build no program: their rows are filled in Python and
    the engine solves them; a user policy is handed to the reference. Each equals the
    reference path (backend asserted on both sides)."""
    q = panda.neutral()
    q[:7] = [0.1, -0.3, 0.2, -2.0, 0.1, 1.8, 0.7]
    q[3] = panda.position_limits[1][3] - 0.01  # joint 4 in its upper band: a limit activates
    panda.update(q)
    stack, kw = _unsupported(kind, panda)
    backend, handed_over = _PYTHON_FILLED[kind]
    for _ in range(2):
        got = stack.velocity(panda, **kw)
        assert stack._program is None
        assert type(got) is StackVelocityResult
        assert (got.backend, got.handed_over) == (backend, handed_over)
        _assert_same(got, _python_path(stack, panda, **kw))


def test_joint_limits_compile_and_activate_in_the_kernel(panda: Robot) -> None:
    """A set-based joint-limit level on top compiles: the kernel marks the joints inside
    their bands, activates the ones the solution would drive outward and equals the Python
    fills + reference (active rows, qdot, every level's diagnostics)."""
    q = panda.neutral()
    q[:7] = [0.1, -0.3, 0.2, -2.0, 0.1, 1.8, 0.7]
    q[3] = panda.position_limits[1][3] - 0.01  # joint 4 in its upper band
    panda.update(q)
    stack, _ = _unsupported("joint_limits", panda)
    got = _check(stack, panda)
    assert isinstance(got, CompiledVelocityResult)
    assert got.levels[0].residual.size >= 1  # a row is active


def test_weighted_solve_after_a_compiled_tick(panda: Robot) -> None:
    """A weighted call on a stack that has a program still solves the weighted problem."""
    panda.update(panda.neutral() + 0.4)
    stack = Stack(
        [PositionTask("p", "panda_hand", [0.3, 0.2, 0.5]), JointTask("j", "panda_joint2")]
    )
    _check(stack, panda)
    W = np.diag(np.linspace(1.0, 5.0, panda.nv))
    got = stack.velocity(panda, weight=W)
    ref = _python_path(stack, panda, weight=W)
    _assert_same(got, ref)
    assert np.max(np.abs(got.qdot - stack.velocity(panda).qdot)) > 1e-3  # the weight matters


def test_unsupported_robot_features_take_the_python_path() -> None:
    """A posture on continuous joints (nq != nv) and a CoM without masses build no program;
    a frame task on the same robot does."""
    kinova = _robot("kinova")
    rng = np.random.default_rng(5)
    kinova.update(kinova.random_configuration(rng))
    ee = kinova.frame_names[-1]
    posture = Stack([PositionTask("ee", ee, [0.3, 0.1, 0.4]), PostureTask("p", kinova.neutral())])
    _assert_same(posture.velocity(kinova), _python_path(posture, kinova))
    assert posture._program is None
    _check(Stack([FrameTask("ee", ee, _near(kinova, ee, rng, 0.2))]), kinova)
    planar = models.planar([0.5, 0.4, 0.3])
    planar.update(np.array([0.1, 0.2, 0.3]))
    com = Stack([ComTask("com", [0.1, 0.2, 0.0], mask=(1, 1, 0))])
    with pytest.raises(TaskprioError) as ref:
        _python_path(com, planar)
    with pytest.raises(TaskprioError) as got:
        com.velocity(planar)
    assert str(got.value) == str(ref.value)
    assert com._program is None


# --------------------------------------------------------------------------- 4. edits
def _edit_stack(robot: Robot) -> tuple[Stack, dict[str, Task]]:
    """A well-conditioned Panda stack with every kind (the kernel answers its ticks)."""
    rng = np.random.default_rng(11)
    hand, elbow = "panda_hand", "panda_link4"
    tasks: dict[str, Task] = {
        "pose": FrameTask(
            "pose", hand, _near(robot, hand, rng, 0.2), kp=1.5, mask=(1, 1, 1, 0, 0, 1)
        ),
        "ori": OrientationTask(
            "ori", "panda_link6", _near(robot, "panda_link6", rng, 0.3).rotation, mask=(1, 0, 0)
        ),
        "pos": PositionTask(
            "pos", elbow, robot.frame_position(elbow) + 0.05, kp=[1.0, 2.0], mask=(1, 0, 1)
        ),
        "com": ComTask("com", robot.com + 0.03, mask=(1, 1, 0)),
        "joint": JointTask("joint", "panda_finger_joint1", 0.02),
        "posture": PostureTask("posture", robot.random_configuration(rng), kp=0.5),
    }
    levels = [
        [tasks["pose"]],
        [tasks["pos"], tasks["joint"]],
        [tasks["ori"]],
        [tasks["com"]],
        [tasks["posture"]],
    ]
    return Stack(levels), tasks


Edit = Callable[[Stack, dict[str, Any]], None]
#: (name, edit, whether it changes the program's structure), applied in this order.
EDITS: list[tuple[str, Edit, bool]] = []


def _edit(name: str, structural: bool = False) -> Callable[[Edit], Edit]:
    def register(f: Edit) -> Edit:
        EDITS.append((name, f, structural))
        return f

    return register


@_edit("PositionTask target[0] += 0.1")
def _(s: Stack, k: dict[str, Any]) -> None:
    k["pos"].target[0] += 0.1


@_edit("ComTask target[0] += 0.1")
def _(s: Stack, k: dict[str, Any]) -> None:
    k["com"].target[0] += 0.1


@_edit("FrameTask target_position[:] = ...")
def _(s: Stack, k: dict[str, Any]) -> None:
    k["pose"].target_position[:] = [0.4, 0.1, 0.5]


@_edit("FrameTask target_rotation[...] = ...")
def _(s: Stack, k: dict[str, Any]) -> None:
    k["pose"].target_rotation[...] = pin.exp3(np.array([0.2, -0.1, 0.3]))


@_edit("OrientationTask target[...] = ...")
def _(s: Stack, k: dict[str, Any]) -> None:
    k["ori"].target[...] = pin.exp3(np.array([-0.4, 0.1, 0.2]))


@_edit("PostureTask target[:3] = ...")
def _(s: Stack, k: dict[str, Any]) -> None:
    k["posture"].target[:3] = 0.7


@_edit("JointTask target[0] = ...")
def _(s: Stack, k: dict[str, Any]) -> None:
    k["joint"].target[0] = -0.9


@_edit("kp[...] = 2.0 (0-d array)")
def _(s: Stack, k: dict[str, Any]) -> None:
    assert k["pose"].kp.ndim == 0
    k["pose"].kp[...] = 2.0


@_edit("kp = np.float64(3.0)")
def _(s: Stack, k: dict[str, Any]) -> None:
    k["pose"].kp = np.float64(3.0)


@_edit("kp = np.asarray(7.0)")
def _(s: Stack, k: dict[str, Any]) -> None:
    k["joint"].kp = np.asarray(7.0)


@_edit("vector kp[1] = 9.0")
def _(s: Stack, k: dict[str, Any]) -> None:
    k["pos"].kp[1] = 9.0


@_edit("scalar kp -> vector kp")
def _(s: Stack, k: dict[str, Any]) -> None:
    k["com"].kp = np.array([1.0, 4.0])


@_edit("weight = 2.0")
def _(s: Stack, k: dict[str, Any]) -> None:
    k["pos"].weight = 2.0


@_edit("posture weight = 0.25")
def _(s: Stack, k: dict[str, Any]) -> None:
    k["posture"].weight = 0.25


@_edit("set_target with a feed-forward")
def _(s: Stack, k: dict[str, Any]) -> None:
    k["pose"].set_target(
        pin.SE3(pin.exp3(np.array([0.1, 0.2, 0.3])), np.ones(3) * 0.3), velocity=np.arange(6.0)
    )


@_edit("set_target without feed-forward")
def _(s: Stack, k: dict[str, Any]) -> None:
    k["pose"].set_target(pin.SE3(pin.exp3(np.array([0.1, 0.2, 0.3])), np.ones(3) * 0.3))


@_edit("set_target with a masked-size feed-forward")
def _(s: Stack, k: dict[str, Any]) -> None:
    k["com"].set_target(k["com"].target, velocity=[0.3, -0.2])


@_edit("feed-forward back to None")
def _(s: Stack, k: dict[str, Any]) -> None:
    k["com"].set_target(k["com"].target)


@_edit("posture feed-forward")
def _(s: Stack, k: dict[str, Any]) -> None:
    k["posture"].set_target(
        k["posture"].target, velocity=np.linspace(-1, 1, k["posture"].target.size)
    )


@_edit("frame = another frame", structural=True)
def _(s: Stack, k: dict[str, Any]) -> None:
    k["pos"].frame = "panda_link5"


@_edit("axes = local", structural=True)
def _(s: Stack, k: dict[str, Any]) -> None:
    k["ori"].axes = "local"


@_edit("axes = another frame", structural=True)
def _(s: Stack, k: dict[str, Any]) -> None:
    k["pose"].axes = "panda_link2"


@_edit("joint = another joint", structural=True)
def _(s: Stack, k: dict[str, Any]) -> None:
    k["joint"].joint = "panda_joint5"


@_edit("stack.method = chiaverini", structural=True)
def _(s: Stack, k: dict[str, Any]) -> None:
    s.method = "chiaverini"


@_edit("stack.inverse = Damped", structural=True)
def _(s: Stack, k: dict[str, Any]) -> None:
    s.inverse = Damped(damping=0.1)


@_edit("stack.projector = damped", structural=True)
def _(s: Stack, k: dict[str, Any]) -> None:
    s.projector = "damped"


@_edit("stack.inverse = one per level", structural=True)
def _(s: Stack, k: dict[str, Any]) -> None:
    s.inverse = _per_level(len(s))


@_edit("add a level", structural=True)
def _(s: Stack, k: dict[str, Any]) -> None:
    s.inverse = "pinv"
    s.add_level([PositionTask("extra", "panda_link3", [0.0, 0.1, 0.4])], index=1)


@_edit("remove a task", structural=True)
def _(s: Stack, k: dict[str, Any]) -> None:
    s.remove("ori")


@_edit("add a task to a level", structural=True)
def _(s: Stack, k: dict[str, Any]) -> None:
    s.add(JointTask("j2", "panda_joint2", 0.3), level=0)


@_edit("remove a level", structural=True)
def _(s: Stack, k: dict[str, Any]) -> None:
    s.remove("extra")


def test_edits_take_effect_on_the_next_tick(panda: Robot) -> None:
    """Every in-place edit, retarget and setting change alters the next compiled tick exactly
    as it alters the Python path's; structure changes rebuild the program."""
    q = panda.random_configuration(np.random.default_rng(2))
    panda.update(q)
    stack, tasks = _edit_stack(panda)
    before = _signature(_check(stack, panda))
    for name, edit, structural in EDITS:
        prog = stack._program
        edit(stack, tasks)
        got = _check(stack, panda)
        after = _signature(got)
        assert after.shape != before.shape or np.max(np.abs(after - before)) > 1e-9, name
        if not structural:
            assert stack._program is prog, name
        else:
            assert stack._program is not prog, name
        before = after


def test_posture_target_size_change_on_a_floating_base() -> None:
    """Retargeting a posture between sizes nq - 7 and nq rebuilds the program and matches."""
    robot = _robot("talos")
    rng = np.random.default_rng(4)
    robot.update(robot.random_configuration(rng))
    posture = PostureTask("p", robot.random_configuration(rng)[7:])
    stack = Stack(
        [FrameTask("f", "left_sole_link", robot.frame_transform("left_sole_link")), posture]
    )
    _check(stack, robot)
    prog = stack._program
    posture.set_target(robot.random_configuration(rng))
    _check(stack, robot)
    assert stack._program is not prog
    posture.target[7:] += 0.1
    _check(stack, robot)
    posture.set_target(posture.target[7:])
    _check(stack, robot)


def test_one_stack_on_two_robots(panda: Robot) -> None:
    """Alternating robots (same model, own data) rebuilds the program for each and matches."""
    other = panda.copy()
    rng = np.random.default_rng(8)
    stack = Stack(
        [FrameTask("h", "panda_hand", _near_home(panda)), PostureTask("p", panda.neutral())]
    )
    for robot in (panda, other, panda, other):
        robot.update(robot.random_configuration(rng))
        _check(stack, robot)
        assert stack._program is not None and stack._program.robot is robot


def _near_home(robot: Robot) -> pin.SE3:
    robot.update(robot.neutral() + 0.2)
    return robot.frame_transform("panda_hand")


def test_assigning_a_float_gain(panda: Robot) -> None:
    """``task.kp = 3.0`` takes effect on the next tick, as on the Python path."""
    panda.update(panda.neutral() + 0.3)
    task = PositionTask("p", "panda_hand", [0.3, 0.2, 0.5])
    stack = Stack([task, PostureTask("q", panda.neutral())])
    _check(stack, panda)
    task.kp = 3.0  # type: ignore[assignment]
    _check(stack, panda)


# --------------------------------------------------------------------------- 5. vs Pinocchio
FRAME_CASES = [
    ("panda", "panda_hand"),
    ("panda", "panda_leftfinger"),  # prismatic joint along y
    ("panda", "panda_rightfinger"),  # prismatic joint, unaligned axis
    ("panda", "universe"),  # no joint: zero Jacobian
    ("talos", "left_sole_link"),  # free flyer + leg
    ("talos", "base_link"),  # on the free flyer only
    ("talos", "gripper_right_base_link"),  # free flyer + torso + arm
    ("kinova", None),  # continuous joints (nq = 2, nv = 1)
    ("anymal", None),  # free flyer + unaligned revolute joints
    ("snake", "ee"),
    ("snake_floating", "ee"),
]


def _fresh_kinematics(robot: Robot, q: Array) -> pin.Data:
    """Pinocchio's own kinematics at q in a new Data (independent of the robot's cache)."""
    data = robot.model.createData()
    pin.computeJointJacobians(robot.model, data, q)
    pin.updateFramePlacements(robot.model, data)
    return data


@pytest.mark.parametrize(("robot_name", "frame"), FRAME_CASES)
def test_frame_rows_equal_pinocchio(robot_name: str, frame: str | None) -> None:
    """For one FrameTask (w = 1, kp = 1), the kernel's rows are getFrameJacobian(LWA), its
    errors [p_d - p, log3(R_d R^T)] and the residual J qdot - e."""
    robot = _robot(robot_name)
    frame = robot.frame_names[-1] if frame is None else frame
    rng = np.random.default_rng(len(frame))
    for _ in range(3):
        q = robot.random_configuration(rng)
        robot.update(q)
        target = _near(robot, frame, rng, 0.5)
        stack = Stack([FrameTask("f", frame, target, kp=1.0)])
        res = _compiled(stack, robot)
        data = _fresh_kinematics(robot, q)
        fid = robot.model.getFrameId(frame)
        J = pin.getFrameJacobian(robot.model, data, fid, _LWA)
        M = data.oMf[fid]
        e = np.concatenate(
            [target.translation - M.translation, pin.log3(target.rotation @ M.rotation.T)]
        )
        assert stack._program is not None
        np.testing.assert_allclose(stack._program.J, J, rtol=0, atol=ATOL_PIN)
        np.testing.assert_allclose(res.errors[0], e, rtol=0, atol=ATOL_PIN)
        scale = max(1.0, float(np.max(np.abs(res.qdot))))
        np.testing.assert_allclose(
            res.levels[0].residual, J @ res.qdot - e, rtol=0, atol=1e-12 * scale
        )


@pytest.mark.parametrize(
    ("kind", "axes", "mask"),
    [
        ("pose", "local", (1, 0, 1, 0, 1, 1)),
        ("pose", "torso_2_link", None),
        ("position", "local", (0, 1, 1)),
        ("position", "arm_left_2_link", None),
        ("orientation", "local", None),
        ("orientation", "base_link", (1, 1, 0)),
    ],
)
def test_rotated_masked_rows_equal_pinocchio(
    kind: str, axes: str, mask: tuple[int, ...] | None
) -> None:
    """Rows in another frame's axes are (blockdiag(R_a^T) J_LWA)[mask], errors likewise."""
    robot = _robot("talos")
    frame = "gripper_left_base_link"
    rng = np.random.default_rng(13)
    q = robot.random_configuration(rng)
    robot.update(q)
    target = _near(robot, frame, rng, 0.5)
    weight = 1.0
    if kind == "pose":
        task: Task = FrameTask("t", frame, target, axes=axes, mask=mask, kp=1.0)
    elif kind == "position":
        task = PositionTask("t", frame, target.translation, axes=axes, mask=mask, kp=1.0)
    else:
        task = OrientationTask("t", frame, target.rotation, axes=axes, mask=mask, kp=1.0)
    stack = Stack([task])
    res = _compiled(stack, robot)
    data = _fresh_kinematics(robot, q)
    fid = robot.model.getFrameId(frame)
    Ra = data.oMf[fid if axes == "local" else robot.model.getFrameId(axes)].rotation
    M = data.oMf[fid]
    J = pin.getFrameJacobian(robot.model, data, fid, _LWA)
    e = np.concatenate(
        [target.translation - M.translation, pin.log3(target.rotation @ M.rotation.T)]
    )
    B = np.kron(np.eye(2), Ra.T)
    J, e = B @ J, B @ e
    if kind == "position":
        J, e = J[:3], e[:3]
    elif kind == "orientation":
        J, e = J[3:], e[3:]
    rows = slice(None) if mask is None else np.flatnonzero(mask)
    assert stack._program is not None
    np.testing.assert_allclose(stack._program.J, weight * J[rows], rtol=0, atol=ATOL_PIN)
    np.testing.assert_allclose(res.errors[0], e[rows], rtol=0, atol=ATOL_PIN)


def test_com_posture_joint_rows_equal_pinocchio() -> None:
    """CoM rows are jacobianCenterOfMass, posture rows [0 I] with e = q_d - q on the joints,
    a joint row the unit vector, each scaled by its weight."""
    robot = _robot("talos")
    rng = np.random.default_rng(17)
    q = robot.random_configuration(rng)
    robot.update(q)
    c_d = robot.com + rng.normal(scale=0.1, size=3)
    qd = robot.random_configuration(rng)
    stack = Stack(
        [
            [ComTask("com", c_d, weight=2.0, kp=1.0)],
            [PostureTask("p", qd, weight=0.5)],
            [JointTask("j", "arm_left_3_joint", 0.3, weight=3.0)],
        ]
    )
    res = _compiled(stack, robot)
    data = robot.model.createData()
    Jc = pin.jacobianCenterOfMass(robot.model, data, q, False)
    nv = robot.nv
    S = np.zeros((nv - 6, nv))
    S[:, 6:] = np.eye(nv - 6)
    unit = np.zeros((1, nv))
    iv = robot.model.joints[robot.model.getJointId("arm_left_3_joint")].idx_v
    iq = robot.model.joints[robot.model.getJointId("arm_left_3_joint")].idx_q
    unit[0, iv] = 1.0
    assert stack._program is not None
    np.testing.assert_allclose(
        stack._program.J, np.vstack([2.0 * Jc, 0.5 * S, 3.0 * unit]), rtol=0, atol=ATOL_PIN
    )
    np.testing.assert_allclose(res.errors[0], 2.0 * (c_d - data.com[0]), rtol=0, atol=ATOL_PIN)
    np.testing.assert_allclose(res.errors[1], 0.5 * (qd[7:] - q[7:]), rtol=0, atol=ATOL_PIN)
    np.testing.assert_allclose(res.errors[2], [3.0 * (0.3 - q[iq])], rtol=0, atol=ATOL_PIN)


# --------------------------------------------------------------------------- 6. log3
def _log(R: Array) -> Array:
    out = np.empty(3)
    _log3(np.ascontiguousarray(R, dtype=float), out)
    return out


def _axes(rng: np.random.Generator, n: int) -> Array:
    a = rng.normal(size=(n, 3))
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def test_log3_equals_pinocchio_on_random_and_small_rotations() -> None:
    """Random rotations (angle <= 3 rad, where pin.log3 is accurate), angles around the
    branch switch (cos = -0.95) and tiny angles 1e-12 .. 1e-3 rad: _log3 = pin.log3."""
    rng = np.random.default_rng(0)
    angles = np.concatenate(
        [
            rng.uniform(0.0, 3.0, 300),
            math.acos(-0.95) + np.linspace(-1e-6, 1e-6, 21),
            np.logspace(-12, -3, 40),
            [0.0, 1e-4 - 1e-12, 1e-4, 1e-4 + 1e-12],
        ]
    )
    for theta, a in zip(angles, _axes(rng, angles.size)):
        R = pin.exp3(theta * a)
        np.testing.assert_allclose(_log(R), pin.log3(R), rtol=0, atol=1e-12, err_msg=f"{theta}")
        np.testing.assert_allclose(pin.exp3(_log(R)), R, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(_log(np.eye(3)), np.zeros(3))


def test_log3_near_pi_is_a_logarithm() -> None:
    """Angles pi - 1e-2 .. pi - 1e-9 and exactly pi (random and coordinate axes, ties of the
    diagonal): exp3(_log3(R)) = R and |_log3(R)| = the angle (axis sign free at pi)."""
    rng = np.random.default_rng(1)
    deltas = np.concatenate([np.logspace(-9, -2, 15), np.zeros(5)])
    for delta in deltas:
        for a in _axes(rng, 20):
            R = pin.exp3((math.pi - delta) * a)
            w = _log(R)
            np.testing.assert_allclose(pin.exp3(w), R, rtol=0, atol=1e-10)
            assert abs(np.linalg.norm(w) - (math.pi - delta)) <= 1e-10
            if delta >= 1e-6:  # the axis is determined: it is a (not -a)
                np.testing.assert_allclose(w / np.linalg.norm(w), a, rtol=0, atol=1e-6)
    special = [np.eye(3)[i] for i in range(3)]
    special += [np.array([1.0, 1.0, 0.0]), np.array([0.0, -1.0, 1.0]), np.array([1.0, 1.0, 1.0])]
    for a in [*special, *_axes(rng, 50)]:
        a = a / np.linalg.norm(a)
        R = 2.0 * np.outer(a, a) - np.eye(3)  # exactly pi about a
        w = _log(R)
        np.testing.assert_allclose(pin.exp3(w), R, rtol=0, atol=1e-10)
        assert abs(np.linalg.norm(w) - math.pi) <= 1e-10
        np.testing.assert_allclose(np.abs(w), math.pi * np.abs(a), rtol=0, atol=1e-10)


def test_orientation_error_near_pi_equals_the_python_path(panda: Robot) -> None:
    """An orientation error of pi - 1e-3 .. pi - 1e-9 rad gives the Python path's result."""
    rng = np.random.default_rng(3)
    panda.update(panda.random_configuration(rng))
    R = panda.frame_rotation("panda_hand")
    for delta in (1e-3, 1e-6, 1e-9):
        a = _axes(rng, 1)[0]
        task = OrientationTask("o", "panda_hand", pin.exp3((math.pi - delta) * a) @ R)
        res = _check(Stack([task, PostureTask("p", panda.neutral())]), panda)
        assert abs(np.linalg.norm(res.errors[0]) - (math.pi - delta)) < 1e-9


# --------------------------------------------------------------------------- 7. placements view
@pytest.mark.parametrize("robot_name", ["panda", "talos"])
def test_frame_placements_view_is_live(robot_name: str) -> None:
    """The view equals data.oMf[i] (rotation column-major, translation) for every frame
    after every update, without being rebuilt, and is read only."""
    robot = _robot(robot_name)
    view = frame_placements_view(robot.data)
    assert view is not None and view.shape == (len(robot.data.oMf), 12)
    assert not view.flags.writeable
    rng = np.random.default_rng(9)
    for _ in range(3):
        robot.update(robot.random_configuration(rng))
        for i, M in enumerate(robot.data.oMf):
            np.testing.assert_array_equal(view[i, :9], np.asarray(M.rotation).ravel(order="F"))
            np.testing.assert_array_equal(view[i, 9:], M.translation)
    assert np.any(view[-1] != view[0])


# --------------------------------------------------------------------------- 8. bad input
def _raises_like_python(stack: Stack, robot: Robot) -> None:
    """Both paths raise a TaskprioError with the same message; the compiled one no result."""
    with pytest.raises(TaskprioError) as ref:
        _python_path(stack, robot)
    with pytest.raises(TaskprioError) as got:
        stack.velocity(robot)
    assert type(got.value) is type(ref.value)
    assert str(got.value) == str(ref.value)


def test_non_unit_base_quaternion_in_a_posture_target() -> None:
    """A full-size posture target with a non-unit base quaternion raises as on the Python
    path; after normalising it the compiled tick works again."""
    robot = _robot("talos")
    rng = np.random.default_rng(6)
    robot.update(robot.random_configuration(rng))
    posture = PostureTask("p", robot.random_configuration(rng))
    stack = Stack(
        [FrameTask("f", "left_sole_link", robot.frame_transform("left_sole_link")), posture]
    )
    _check(stack, robot)
    posture.target[3:7] *= 1.1
    _raises_like_python(stack, robot)
    posture.target[3:7] /= np.linalg.norm(posture.target[3:7])
    assert type(_check(stack, robot)) is CompiledVelocityResult


NAN_EDITS: list[Any] = [
    ("position", lambda k: k["pos"].target.__setitem__(2, np.nan)),  # type: ignore[attr-defined]
    ("com", lambda k: k["com"].target.__setitem__(0, np.inf)),  # type: ignore[attr-defined]
    ("pose position", lambda k: k["pose"].target_position.__setitem__(2, np.nan)),  # type: ignore[attr-defined]
    ("pose rotation", lambda k: k["pose"].target_rotation.__setitem__((1, 1), np.nan)),  # type: ignore[attr-defined]
    ("rotation all NaN", lambda k: k["ori"].target.__setitem__(Ellipsis, np.nan)),  # type: ignore[attr-defined]
    pytest.param(
        "rotation inf",
        lambda k: k["ori"].target.__setitem__((2, 2), np.inf),  # type: ignore[attr-defined]
        id="rotation inf",
    ),
    ("posture", lambda k: k["posture"].target.__setitem__(4, np.nan)),  # type: ignore[attr-defined]
    ("joint", lambda k: k["joint"].target.__setitem__(0, np.nan)),  # type: ignore[attr-defined]
    ("kp", lambda k: k["pose"].kp.__setitem__(Ellipsis, np.nan)),
]


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
@pytest.mark.parametrize(
    ("what", "edit"),
    [pytest.param(*e, id=e[0]) if type(e) is tuple else e for e in NAN_EDITS],
)
def test_non_finite_target_raises_then_recovers(
    what: str, edit: Callable[[dict[str, Task]], None], panda: Robot
) -> None:
    """NaN or inf written in place into a task raises the Python path's TaskprioError (no
    result); the next tick after restoring the value is compiled and correct again."""
    panda.update(panda.random_configuration(np.random.default_rng(1)))
    stack, tasks = _edit_stack(panda)
    _check(stack, panda)
    saved = {
        n: [
            np.array(getattr(t, a))
            for a in ("target", "target_position", "target_rotation", "kp")
            if hasattr(t, a)
        ]
        for n, t in tasks.items()
    }
    edit(tasks)
    _raises_like_python(stack, panda)
    for n, t in tasks.items():
        names = [a for a in ("target", "target_position", "target_rotation", "kp") if hasattr(t, a)]
        for a, v in zip(names, saved[n]):
            getattr(t, a)[...] = v
    assert type(_check(stack, panda)) is CompiledVelocityResult


# --------------------------------------------------------------------------- 9. the result
def test_lazy_result_equals_and_is_frozen(panda: Robot) -> None:
    """The compiled result is a frozen StackVelocityResult whose levels, errors and
    error_norms equal the Python path's."""
    rng = np.random.default_rng(12)
    panda.update(panda.random_configuration(rng))
    stack, _ = _edit_stack(panda)
    got = _compiled(stack, panda)
    ref = _python_path(stack, panda)
    assert isinstance(got, StackVelocityResult) and type(got) is CompiledVelocityResult
    _assert_same(got, ref)
    assert got.levels is got.levels and got.errors is got.errors  # built once
    _close(got.error_norms, ref.error_norms, "error_norms")
    _close(got.error_norms, [np.linalg.norm(e) for e in ref.errors], "error_norms")
    for name in ("qdot", "levels", "errors"):
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(got, name, None)
    _assert_same(got, ref)


def test_lazy_result_rejects_new_attributes(panda: Robot) -> None:
    """Assigning any attribute on the compiled result raises FrozenInstanceError."""
    panda.update(panda.neutral() + 0.3)
    got = Stack([PositionTask("p", "panda_hand", [0.3, 0.2, 0.5])]).velocity(panda)
    with pytest.raises(dataclasses.FrozenInstanceError):
        _python_path(Stack([PositionTask("p", "panda_hand", [0.3, 0.2, 0.5])]), panda).note = 1  # type: ignore[attr-defined]
    with pytest.raises(dataclasses.FrozenInstanceError):
        got.note = 1  # type: ignore[attr-defined]


def test_lazy_result_supports_dataclasses_replace(panda: Robot) -> None:
    """dataclasses.replace works on the compiled result as on the Python path's."""
    panda.update(panda.neutral() + 0.3)
    stack = Stack([PositionTask("p", "panda_hand", [0.3, 0.2, 0.5])])
    ref = dataclasses.replace(_python_path(stack, panda), qdot=np.zeros(panda.nv))
    got = dataclasses.replace(stack.velocity(panda), qdot=np.zeros(panda.nv))
    _assert_same(got, ref)


def test_earlier_results_keep_their_values(panda: Robot) -> None:
    """Results of earlier ticks (read lazily only after later ticks) keep their qdot,
    errors and residuals."""
    rng = np.random.default_rng(21)
    stack, tasks = _edit_stack(panda)
    kept: list[tuple[StackVelocityResult, StackVelocityResult, Array]] = []
    for i in range(4):
        panda.update(panda.random_configuration(rng))
        tasks["pos"].target[0] += 0.05  # type: ignore[attr-defined]
        got = stack.velocity(panda)
        assert type(got) is CompiledVelocityResult
        kept.append((got, _python_path(stack, panda), got.qdot.copy()))
        if i == 3:
            stack.method = "chiaverini"  # a rebuilt program after the last kept result
            stack.velocity(panda)
    for got, ref, qdot in kept:
        np.testing.assert_array_equal(got.qdot, qdot)
        _assert_same(got, ref)


def test_without_numba_the_stack_takes_the_python_path(panda: Robot) -> None:
    """Without numba no program is built (warm_up is a no-op) and the Python path gives the
    compiled tick's answer."""
    q = panda.neutral() + 0.3
    panda.update(q)
    stack = Stack([PositionTask("p", "panda_hand", [0.3, 0.2, 0.5]), PostureTask("q", q - 0.1)])
    compiled_qdot = stack.velocity(panda).qdot
    assert isinstance(stack._program, Program)
    code = (
        "import sys; sys.modules['numba'] = None\n"
        "import json\n"
        "from taskprio import compiled\n"
        "from taskprio.robot import Robot\n"
        "from taskprio.stack import Stack\n"
        "from taskprio.tasks import PositionTask, PostureTask\n"
        "assert compiled._program_numba is None\n"
        "compiled.warm_up()\n"
        "r = Robot.from_example_robot_data('panda'); q = r.neutral() + 0.3; r.update(q)\n"
        "s = Stack([PositionTask('p', 'panda_hand', [0.3, 0.2, 0.5]), PostureTask('q', q - 0.1)])\n"
        "x = s.velocity(r).qdot\n"
        "assert s._program is None\n"
        "print(json.dumps(x.tolist()))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], check=True, timeout=120, capture_output=True, text=True
    )
    python_qdot = np.array(json.loads(out.stdout.strip().splitlines()[-1]))
    _close(compiled_qdot, python_qdot, "qdot without numba")


def test_copies_rebuild_the_compiled_tick_for_their_own_robot(panda: Robot) -> None:
    """A deep copy (or pickle) of a robot and its stack after a tick does not keep a program
    reading the original's memory: the copy's tick equals the Python path on the copy, and
    the original's tick at the same state."""
    import copy
    import pickle

    q = panda.neutral() + 0.3
    panda.update(q)
    stack = Stack([PositionTask("p", "panda_hand", [0.3, 0.2, 0.5]), PostureTask("q", q - 0.1)])
    stack.velocity(panda)
    for robot2, stack2 in (
        copy.deepcopy((panda, stack)),
        pickle.loads(pickle.dumps((panda, stack))),
    ):
        assert stack2._program is None
        q2 = q + 0.2
        robot2.update(q2)
        panda.update(q2)
        got = stack2.velocity(robot2)
        assert isinstance(stack2._program, Program) and stack2._program.robot is robot2
        _assert_same(got, _python_path(stack2, robot2))  # the copy's own state
        np.testing.assert_allclose(got.qdot, stack.velocity(panda).qdot, rtol=0, atol=1e-12)


def test_one_joint_robot_takes_the_python_path() -> None:
    """nv = 1 (Pinocchio hands the Jacobians back as vectors): no program, the Python answer."""
    robot = models.snake(1)
    robot.update(robot.neutral() + 0.3)
    stack = Stack([FrameTask("p", "ee", pin.SE3.Identity())])
    got = stack.velocity(robot)
    assert stack._program is None
    _assert_same(got, _python_path(stack, robot))


def test_a_level_without_rows_is_inactive_on_both_paths() -> None:
    """A posture of no joints (a free flyer alone) leaves its level without rows: the
    compiled tick and the reference both report it inactive (sigma_min inf, rank 0)."""
    model = pin.Model()
    jid = model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "root")
    model.appendBodyToJoint(jid, pin.Inertia.Random(), pin.SE3.Identity())
    placement = pin.SE3(np.eye(3), np.array([0.1, 0.0, 0.0]))
    model.addFrame(pin.Frame("f", jid, 0, placement, pin.FrameType.OP_FRAME))
    robot = Robot(model)
    q = robot.neutral()
    q[:3] = [0.1, 0.2, 0.3]
    robot.update(q)
    stack = Stack([PositionTask("a", "f", [0.5, 0.0, 0.0]), PostureTask("p", robot.neutral())])
    got = _compiled(stack, robot)
    assert got.levels[1].sigma_min == math.inf and got.levels[1].rank == 0
    _assert_same(got, _python_path(stack, robot))


def test_per_level_inverses_change_only_through_the_setter(panda: Robot) -> None:
    """The per-level inverses are kept as a tuple (an in-place edit cannot bypass the
    compiled tick); assigning a new sequence takes effect on the next tick."""
    panda.update(panda.neutral() + 0.3)
    stack = Stack(
        [PositionTask("p", "panda_hand", [0.3, 0.2, 0.5]), PostureTask("q", panda.neutral())],
        inverse=[Pinv(), Pinv()],
    )
    before = stack.velocity(panda)
    with pytest.raises(TypeError):
        stack.inverse[0] = Damped(damping=0.5)  # type: ignore[index]
    stack.inverse = [Damped(damping=0.5), Pinv()]
    after = _check(stack, panda)
    assert np.max(np.abs(after.qdot - before.qdot)) > 1e-3


def test_a_fixed_posture_target_compiles_again(panda: Robot) -> None:
    """A posture target of the wrong size raises the Python path's error; once fixed, the
    next tick compiles (the failure is not remembered)."""
    panda.update(panda.neutral() + 0.3)
    posture = PostureTask("q", np.zeros(4))
    stack = Stack([PositionTask("p", "panda_hand", [0.3, 0.2, 0.5]), posture])
    twin = Stack(
        [PositionTask("p2", "panda_hand", [0.3, 0.2, 0.5]), PostureTask("q2", np.zeros(4))]
    )
    twin._no_program = panda
    with pytest.raises(TaskprioError) as python_error:
        twin.velocity(panda)
    with pytest.raises(TaskprioError) as compiled_error:
        stack.velocity(panda)
    assert str(compiled_error.value) == str(python_error.value).replace("q2", "q")
    posture.set_target(panda.neutral())
    stack.velocity(panda)
    assert isinstance(stack._program, Program)


def test_only_targets_no_one_can_write_are_held_between_ticks(panda: Robot) -> None:
    """The tick skips copying a target only when it is an array no one can write (read-only
    and owning its data, as a joint limit's band edges); a read-only *view* whose base is
    edited between ticks is copied again, and the tick equals the Python path after each."""
    rng = np.random.default_rng(31)
    q = panda.random_configuration(rng)
    panda.update(q)
    limits = JointLimitTask("limits", panda, band=0.3)
    base = _near_home(panda).translation.copy()
    view = base[:]
    view.flags.writeable = False
    pose = FrameTask("pose", "panda_hand", _near_home(panda))
    pose.target_position = view  # a read-only view: its base stays writable
    stack = Stack([limits, pose, PostureTask("posture", panda.neutral())])
    first = _check(stack, panda)
    prog = stack._program
    assert prog is not None
    held = {name for b in prog.bindings for (_, name), h in zip(b.copies, b.held) if h is not None}
    assert held == {"lower_edges", "upper_edges"}
    base[0] += 0.05  # seen through the view only
    second = _check(stack, panda)
    assert stack._program is prog
    assert np.max(np.abs(second.qdot - first.qdot)) > 1e-6


@pytest.mark.parametrize("seed", range(5))
def test_pose_targets_are_validated_rotations_stored_as_copies(seed: int) -> None:
    """A pose or orientation target is accepted when it is a rotation (pin.exp3 of a random
    vector, checked by Pinocchio's own log/exp round trip) and refused when R^T R differs
    from I by more than 1e-6 or det R < 0 (a reflection), or when it holds NaN; the stored
    target is a copy of the caller's array."""
    rng = np.random.default_rng(seed)
    R = pin.exp3(rng.normal(size=3) * 2.0)
    np.testing.assert_allclose(pin.exp3(pin.log3(R)), R, atol=1e-12)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, rng.normal(size=3)
    pose = FrameTask("pose", "ee", T)
    ori = OrientationTask("ori", "ee", R)
    T[:3, :3] = np.eye(3)  # the caller reuses its arrays
    R[...] = np.eye(3)
    assert not np.array_equal(pose.target_rotation, np.eye(3))
    assert not np.array_equal(ori.target, np.eye(3))
    np.testing.assert_array_equal(pose.target_rotation, ori.target)
    near = pin.exp3(rng.normal(size=3)) + 1e-8 * rng.normal(size=(3, 3))
    OrientationTask("near", "ee", near)  # within the tolerance
    skewed = pin.exp3(rng.normal(size=3))
    skewed[rng.integers(3), rng.integers(3)] += 1e-4
    reflection = pin.exp3(rng.normal(size=3)) @ np.diag([1.0, 1.0, -1.0])
    assert np.linalg.det(reflection) < 0
    for bad in (skewed, reflection):
        with pytest.raises(TaskprioError, match="is not a rotation matrix"):
            OrientationTask("bad", "ee", bad)
        Tb = np.eye(4)
        Tb[:3, :3] = bad
        with pytest.raises(TaskprioError, match="is not a rotation matrix"):
            FrameTask("bad", "ee", Tb)
    nan = np.eye(3)
    nan[1, 2] = np.nan
    with pytest.raises(TaskprioError, match="NaN or infinite"):
        OrientationTask("nan", "ee", nan)
    Tn = np.eye(4)
    Tn[0, 3] = np.inf
    with pytest.raises(TaskprioError, match="NaN or infinite"):
        FrameTask("inf", "ee", Tn)
