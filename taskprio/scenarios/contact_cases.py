r"""Case studies of contact and actuation constraints as levels of the hierarchy.

:func:`talos_friction_reach`: Talos (example-robot-data) stands on both feet (6-D flat-foot
contacts, MuJoCo floor) and reaches forward with the left hand, beyond its toes, on a floor
the controller believes slippery (friction coefficient ``friction``) and with joint torques
limited to a fraction of the robot's (``torque_scale``).

Measured with mu = 0.05: without the constraint levels (2 s, 60 % of the torques, clipped)
the controller's forces reach 1.60 mu f_n (12.9 N outside the cone); with them (1.2 s, the
robot's torque limits) the largest ratio is 1.0000 (the cone binds), the smallest normal
force 376 N, the largest torque 0.60 of its limit, foot slip 0.35 mm, the hand within 32 mm
of its target, 2 of 601 ticks retried. With
60 % of the torques and the constraints on top of the balance, more than 10 % of the solves
hit the degenerate vertices of ``solve_constrained`` and the robot falls; see
``docs/wholebody.md``. The hierarchy of
:class:`~taskprio.control.wholebody.WholeBodyController` (highest first):

1. set-based joint limits;
2. the contact level: unilateral normal forces (at least
   :data:`~taskprio.control.wholebody.MIN_NORMAL_FORCE` per foot), friction pyramids of
   ``facets`` faces inscribed in the cones :math:`\|f_t\| \le \mu f_n`, the centre of pressure
   inside each sole (:func:`~taskprio.control.wholebody.force_constraints`);
3. the torque level :math:`|\Gamma_i| \le \Gamma_{max,i}`;
4. balance (CoM over the feet, pelvis orientation); 5. the hand; 6. the posture.

Levels 2 and 3 are inequalities in the torques solved with the tasks by
:func:`~taskprio.hierarchy.resolve_hqp` (:mod:`taskprio.control.wholebody.constrained`): a
task gives way only where keeping the forces in the cones or the torques within their limits
requires it. With ``constraints = false`` the same stack runs on the recursion alone (the
forces are only reported, the torques clipped), for comparison.

Metrics (SI) besides those of :func:`~taskprio.scenarios.wholebody_cases.case_metrics`:
``friction_ratio_max`` :math:`\max \|f_t\| / (\mu f_n)` over the ticks and feet (of the
controller's contact forces; <= 1 inside the cone), ``normal_force_min`` [N],
``torque_ratio_max`` :math:`\max |\tau_i| / \tau_{max,i}` of the commanded torques before
clipping (<= 1 within the limits), ``hand_error_min`` [m], ``retry_ticks`` (ticks the
constrained hierarchy needed a retry, see
:func:`~taskprio.control.wholebody.constrained.solve_constrained`). The trajectory's extras
get ``friction_ratio`` (n_c,) and ``torque_ratio`` (1,) per tick for the figures.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from taskprio.control.wholebody import WholeBodyController, foot_contacts
from taskprio.errors import TaskprioError
from taskprio.scenarios.wholebody_cases import (
    HAND_KP,
    MUJOCO_DT,
    case_metrics,
    humanoid,
    run_case,
    standing_stack,
)
from taskprio.sim import Trajectory
from taskprio.sim.mujoco_contact import ContactPlant
from taskprio.tasks import PositionTask

__all__ = ["friction_ratios", "talos_friction_reach"]

Array = NDArray[np.float64]


def friction_ratios(wrench: Array, normal: Array, friction: float) -> Array:
    r""":math:`\|f_t\| / (\mu f_n)` per tick and contact (inf where :math:`f_n \le 0`).

    Args:
        wrench: (T, n_c, 6) contact wrenches [force; moment], world axes [N; N m].
        normal: the floor normal (3,), world axes (unit).
        friction: :math:`\mu`.
    """
    force = wrench[..., :3]
    fn = force @ normal
    ft = np.linalg.norm(force - fn[..., None] * normal, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(fn > 0.0, ft / (friction * np.maximum(fn, 1e-300)), np.inf)
    return np.asarray(out, dtype=np.float64)


def talos_friction_reach(
    robot: str = "talos",
    duration: float = 3.0,
    *,
    friction: float = 0.05,
    facets: int = 4,
    torque_scale: float = 1.0,
    reach_forward: float = 0.35,
    switch_on: float = 0.3,
    ramp: float = 0.6,
    constraints: bool = True,
    relax_levels: int | None = None,
    progress: Any = None,
) -> tuple[Trajectory, dict[str, Any]]:
    r"""Talos reaches beyond its toes with friction cones and torque limits as levels.

    Args:
        robot: ``"talos"`` (the study's robot).
        duration: simulated time [s] (control at 2 ms, MuJoCo at 1 ms).
        friction: the controller's friction coefficient :math:`\mu` (the plant's stays 1).
        facets: faces of each linearised friction cone (>= 3).
        torque_scale: the torque limits as a fraction of the robot's (0 < s <= 1).
        reach_forward: the hand target's distance ahead of the hand's start [m] (5 cm up).
        switch_on: the hand task is ramped on from this time [s].
        ramp: over this long [s].
        constraints: the contact and torque levels (False: forces only reported, torques
            clipped).
        relax_levels: task levels below the constraint levels (None: every level but the
            joint limits; 3: hand and posture, the balance above the constraints).
        progress: ``progress(t, duration)`` after every tick, or None.

    Returns:
        The trajectory and the metrics of the module docstring.

    Raises:
        TaskprioError: a robot other than Talos, a torque scale outside (0, 1].
    """
    if robot != "talos":
        raise TaskprioError(f"talos_friction_reach runs on 'talos', got {robot!r}")
    if not 0.0 < torque_scale <= 1.0:
        raise TaskprioError(f"torque_scale must be in (0, 1], got {torque_scale!r}")
    rb, spec, _, q0 = humanoid(robot)
    contacts = foot_contacts(robot, friction=friction)
    rb.update(q0)
    stack, com = standing_stack(rb, spec, contacts, q0, com_height=float(rb.com[2]))
    hand0 = rb.frame_position(spec.left_hand)
    target = hand0 + np.array([reach_forward, 0.0, 0.05])
    stack.add_level([PositionTask("left_hand", spec.left_hand, target, kp=HAND_KP)], index=2)
    limits = np.zeros(rb.nv)  # the base entries are not used
    limits[6:] = torque_scale * rb.torque_limits[6:]
    ctrl = WholeBodyController(
        rb,
        stack,
        contacts,
        inactive=["left_hand"],
        torque_limits=limits,
        keep_forces_inside=constraints,
        limit_torques=constraints,
        friction_facets=facets,
        relax_levels=len(stack) - 1 if relax_levels is None else relax_levels,
    )
    ctrl.switch("left_hand", True, start=switch_on, duration=ramp)
    plant = ContactPlant(rb, contacts, timestep=MUJOCO_DT)
    meta = {
        "scenario": "talos_friction_reach",
        "hand_target": target.tolist(),
        "friction": friction,
        "facets": facets,
        "torque_scale": torque_scale,
        "constraints": constraints,
    }
    traj = run_case(rb, ctrl, q0, plant, duration, meta, progress=progress)
    m = case_metrics(rb, traj, contacts, com.target)
    ex = traj.extras
    wrench = ex["contact_wrench"].reshape(len(traj.t), len(contacts), 6)
    ratio = friction_ratios(wrench, contacts[0].normal, friction)
    unclipped = ex["torque_ratio"][:, 0]
    ex["friction_ratio"] = ratio
    model, data = rb.model, rb.model.createData()
    fid = rb.frame_id(spec.left_hand)
    err = []
    for q in traj.q:
        pin.framesForwardKinematics(model, data, q)
        err.append(float(np.linalg.norm(data.oMf[fid].translation - target)))
    m.update(
        {
            "friction": friction,
            "facets": facets,
            "torque_scale": torque_scale,
            "constraints": constraints,
            "friction_ratio_max": float(ratio.max()),
            "normal_force_min": float(ex["normal_force"].min()),
            "torque_ratio_max": float(unclipped.max()),
            "hand_error_min": float(min(err)),
            "hand_error_final": err[-1],
            "retry_ticks": int(np.count_nonzero(ex["constraint_retry"][:, 0] > 0)),
        }
    )
    return traj, m
