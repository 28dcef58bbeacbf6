"""Case studies of contact and actuation constraints as levels of the hierarchy.

Friction cones, centre of pressure, torque and thruster limits.

Each :class:`~taskprio.scenarios.study.Study` in :data:`STUDIES` joins the registry of
:mod:`taskprio.scenarios.studies`, so a scenario file can name it.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from taskprio.robot import Robot
from taskprio.scenarios.study import CaseOutput, Field, Study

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
)
