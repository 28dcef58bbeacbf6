r"""Whole-body scenario files: a floating-base robot on its contacts, pushed, tasks scheduled.

A scenario file with ``[[contacts]]`` runs the
:class:`~taskprio.control.wholebody.WholeBodyController` (support-consistent torque control,
Sentis and Khatib 2005: the contacts above every level) on the MuJoCo floor plant
:class:`~taskprio.sim.mujoco_contact.ContactPlant`, built from the file alone:

- the robot (a floating-base URDF or example-robot-data humanoid) in ``[robot] q0`` or
  ``pose``, lowered so that its lowest sole point touches the floor (z = 0);
- each contact (:class:`~taskprio.control.wholebody.Contact`): frame, ``6d`` (flat foot) or
  ``point``, the sole's corners in the frame [m], the controller's friction coefficient;
- the levels of tasks, highest first, as in every scenario file; a task with a
  ``schedule`` starts off and is ramped on and off (smoothstep over ``ramp`` [s],
  :meth:`~taskprio.control.wholebody.WholeBodyController.switch`);
- each push: a world force [N] on a body from ``time`` for ``duration`` [s]
  (:meth:`~taskprio.sim.mujoco_contact.ContactPlant.apply_force`).

Control period ``simulation.dt`` (default 2 ms), MuJoCo step ``simulation.timestep``
(default 1 ms), as the whole-body case studies.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import Any

import numpy as np

from taskprio.control.wholebody import Contact, WholeBodyController
from taskprio.errors import UnknownNameError
from taskprio.robot import Robot
from taskprio.scenarios.build import build_stack
from taskprio.scenarios.loader import (
    RunOptions,
    RunResult,
    field_error,
    run_settings,
    simulate_run,
)
from taskprio.scenarios.schema import ScenarioSpec
from taskprio.sim.mujoco_contact import ContactPlant

__all__ = ["build_contacts", "build_wholebody", "run_wholebody"]


def build_contacts(spec: ScenarioSpec) -> list[Contact]:
    """The file's ``[[contacts]]`` as :class:`~taskprio.control.wholebody.Contact` objects."""
    out = []
    for c in spec.contacts:
        friction = {} if c.friction is None else {"friction": c.friction}
        out.append(Contact(c.name, c.frame, c.kind, np.asarray(c.points), **friction))  # type: ignore[arg-type]
    return out


def build_wholebody(
    spec: ScenarioSpec, robot: Robot, controller: Mapping[str, Any], simulation: Mapping[str, Any]
) -> tuple[WholeBodyController, ContactPlant, np.ndarray]:
    """The controller, the plant (pushes applied) and q0 of a whole-body file."""
    contacts = build_contacts(spec)
    stack, q0, _ = build_stack(spec, robot, controller, simulation)
    scheduled = [t for level in spec.levels for t in level.tasks if "schedule" in t.settings]
    options = {
        k: controller[k]
        for k in ("keep_forces_inside", "relax_levels", "contact_damping", "distribute_forces")
        if k in controller
    }
    ctrl = WholeBodyController(
        robot, stack, contacts, inactive=[t.name for t in scheduled], **options
    )
    for t in scheduled:
        sched = t.settings["schedule"]
        for time, weight in sched["events"]:
            ctrl.switch(t.name, weight > 0.5, start=time, duration=sched["ramp"])
    plant = ContactPlant(robot, contacts, timestep=simulation["timestep"])
    for p in spec.pushes:
        try:
            plant.apply_force(p.body, np.asarray(p.force), p.time, p.duration)
        except UnknownNameError as e:
            raise field_error(
                spec, f"{p.path}.body", f"{p.body!r} is not a body (link) of the robot: {e}"
            ) from e
    return ctrl, plant, q0


@contextmanager
def _one_blas_thread() -> Iterator[None]:
    """One BLAS thread while a whole-body file runs (threadpoolctl, when installed).

    Its matrices are small (38 x 38 for Talos): a threaded BLAS spends more time waking
    threads than computing on them.
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        yield
        return
    with threadpool_limits(limits=1, user_api="blas"):
        yield


def run_wholebody(
    spec: ScenarioSpec,
    robot: Robot,
    controller: Mapping[str, Any],
    simulation: Mapping[str, Any],
    opts: RunOptions,
) -> RunResult:
    """Simulate a whole-body file (its settings with the run's overrides applied)."""
    ctrl, plant, q0 = build_wholebody(spec, robot, controller, simulation)
    meta = {
        "scenario": spec.name,
        "robot": robot.name,
        "method": controller["method"],
        "inverse": controller["inverse"],
        "plant": "mujoco",
        "joint_names": robot.joint_names,
        "seed": simulation["seed"],
        "pushes": [
            {"body": p.body, "force": p.force, "time": p.time, "duration": p.duration}
            for p in spec.pushes
        ],
    }
    with _one_blas_thread():
        traj = simulate_run(
            robot, ctrl, q0, simulation, plant=plant, progress=opts.progress, meta=meta
        )
    return RunResult(traj, robot, {}, run_settings(spec, controller, simulation))
