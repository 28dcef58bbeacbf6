"""Case studies of inequalities inside the hierarchy (hard limits, collision avoidance).

Each :class:`~taskprio.scenarios.study.Study` in :data:`STUDIES` joins the registry of
:mod:`taskprio.scenarios.studies`, so a scenario file can name it.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from taskprio.robot import Robot
from taskprio.scenarios.study import CaseOutput, Field, Study


def _collision_reach(robot: str, values: Mapping[str, Any], progress: Any) -> CaseOutput:
    from taskprio.scenarios import hqp_cases

    return hqp_cases.panda_collision_reach(
        duration=values["simulation.duration"],
        dt=values["simulation.dt"],
        peers=values["comparison.peers"],
        progress=progress,
    )


def _panda(robot: str, values: Mapping[str, Any]) -> Robot:
    return Robot.from_example_robot_data("panda")


def _meta(robot: str, values: Mapping[str, Any]) -> dict[str, Any]:
    return {"robot": robot, "method": "hqp", "inverse": "lexicographic", "plant": "kinematic"}


#: The studies this module contributes, in the order ``taskprio list`` shows them.
STUDIES: tuple[Study, ...] = (
    Study(
        "panda_collision_reach",
        "fixed-base",
        "velocity",
        ("panda",),
        (
            Field("simulation.duration", "positive", 4.0, help="simulated time [s]"),
            Field("simulation.dt", "positive", 0.01, help="control period [s]"),
            Field(
                "comparison.peers",
                "bool",
                True,
                help="also run pink and mink on the same reach (when installed)",
            ),
        ),
        {"duration": "simulation.duration", "dt": "simulation.dt"},
        _collision_reach,
        _panda,
        _meta,
    ),
)
