"""Case studies of contact and actuation constraints as levels of the hierarchy.

Friction cones, centre of pressure, torque and thruster limits.

Each :class:`~taskprio.scenarios.study.Study` in :data:`STUDIES` joins the registry of
:mod:`taskprio.scenarios.studies`, so a scenario file can name it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from taskprio.robot import Robot
from taskprio.scenarios.study import CaseOutput, Field, Study
from taskprio.underwater.vehicles import BLUEROV2_THRUST_LIMITS

#: Scenario field -> keyword of :func:`~taskprio.scenarios.contact_cases.talos_friction_reach`.
_FRICTION_REACH_KEYWORDS = {
    "contacts.friction": "friction",
    "contacts.facets": "facets",
    "controller.torque_scale": "torque_scale",
    "controller.constraints": "constraints",
    "reach.forward": "reach_forward",
    "schedule.switch_on": "switch_on",
    "schedule.ramp": "ramp",
}


def _friction_reach(robot: str, values: Mapping[str, Any], progress: Any) -> CaseOutput:
    from taskprio.scenarios import contact_cases

    kwargs = {kw: values[p] for p, kw in _FRICTION_REACH_KEYWORDS.items() if p in values}
    return contact_cases.talos_friction_reach(
        robot, values["simulation.duration"], progress=progress, **kwargs
    )


def _humanoid(robot: str, values: Mapping[str, Any]) -> Robot:
    from taskprio.scenarios import wholebody_cases

    return wholebody_cases.humanoid(robot)[0]


def _meta(robot: str, values: Mapping[str, Any]) -> dict[str, Any]:
    return {"robot": robot, "plant": "mujoco", "method": "hqp", "inverse": "lexicographic"}


def _thruster_limits(robot: str, values: Mapping[str, Any], progress: Any) -> CaseOutput:
    from taskprio.scenarios import vms_cases

    optional = {"reach": "reach.offset", "current": "current.velocity"}
    return vms_cases.vms_thruster_limits(
        duration=values["simulation.duration"],
        thrust_limits=values["controller.thrust_limits"],
        thrust_min=values["thrust.min"],
        thrust_max=values["thrust.max"],
        compare=values["comparison.unbounded"],
        **{kw: values[p] for kw, p in optional.items() if p in values},
    )


def _check_thrust_limits(values: Mapping[str, Any], error: Callable[[str, str], Exception]) -> None:
    """``thrust.min <= thrust.max``, located at ``thrust.min``."""
    lo, hi = values["thrust.min"], values["thrust.max"]
    if lo > hi:
        raise error("thrust.min", f"must be <= thrust.max = {hi!r} N, got {lo!r} N")


def _vehicle_manipulator(robot: str, values: Mapping[str, Any]) -> Robot:
    from taskprio.underwater.vehicles import bluerov2_manipulator

    return bluerov2_manipulator().robot


def _vms_meta(robot: str, values: Mapping[str, Any]) -> dict[str, Any]:
    return {"robot": robot, "plant": "underwater", "method": "hqp", "inverse": "lexicographic"}


#: The studies this module contributes, in the order ``taskprio list`` shows them.
STUDIES: tuple[Study, ...] = (
    Study(
        "talos_friction_reach",
        "whole-body",
        "torque",
        ("talos",),
        (
            Field("simulation.duration", "positive", 3.0, help="simulated time [s]"),
            Field("contacts.friction", "positive", 0.05, help="the controller's friction"),
            Field("contacts.facets", "count", 4, help="faces of each friction pyramid (>= 3)"),
            Field(
                "controller.torque_scale",
                "positive",
                1.0,
                help="torque limits as a fraction of the robot's (<= 1)",
            ),
            Field(
                "controller.constraints",
                "bool",
                True,
                help="contact and torque levels (false: forces reported, torques clipped)",
            ),
            Field("reach.forward", "positive", 0.35, help="hand target ahead of the hand [m]"),
            Field("schedule.switch_on", "positive", 0.3, help="hand task ramped on at [s]"),
            Field("schedule.ramp", "positive", 0.6, help="ramp length [s]"),
        ),
        {"duration": "simulation.duration"},
        _friction_reach,
        _humanoid,
        _meta,
    ),
    Study(
        "vms_thruster_limits",
        "underwater",
        "torque",
        ("bluerov2_manipulator",),
        (
            Field("simulation.duration", "positive", 10.0, help="simulated time [s]"),
            Field(
                "controller.thrust_limits",
                "bool",
                True,
                help="the thrust level on top (false: the same stack without it)",
            ),
            Field(
                "thrust.min",
                "number",
                BLUEROV2_THRUST_LIMITS[0],
                help="lower thrust limit of every thruster [N]",
            ),
            Field(
                "thrust.max",
                "number",
                BLUEROV2_THRUST_LIMITS[1],
                help="upper thrust limit of every thruster [N]",
            ),
            Field(
                "reach.offset",
                "vector3",
                help="end-effector target from the tip's start, NED world [m]",
            ),
            Field("current.velocity", "vector3", help="current, NED world [m/s]"),
            Field(
                "comparison.unbounded",
                "bool",
                True,
                help="also run the other variant (with or without the thrust level)",
            ),
        ),
        {"duration": "simulation.duration"},
        _thruster_limits,
        _vehicle_manipulator,
        _vms_meta,
        _check_thrust_limits,
    ),
)
