"""What a case study declares to scenario files: its fields, its run and its metadata.

The definitions of :mod:`taskprio.scenarios.studies` (the registry and the file validation)
and of the modules that contribute studies to it (:mod:`taskprio.scenarios.hqp_studies`,
:mod:`taskprio.scenarios.contact_studies`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from taskprio.errors import SimulationDiverged
from taskprio.robot import Robot
from taskprio.sim.trajectory import Trajectory

__all__ = ["CaseOutput", "Field", "Locate", "Study", "StudyRun"]

CaseOutput = tuple[Trajectory, dict[str, Any]]
Locate = Callable[[str], int | None]


@dataclass(frozen=True)
class Field:
    """One setting of a study file.

    Attributes:
        path: dotted path in the file (``controller.eps``).
        type: ``number``, ``positive``, ``fraction`` (> -1), ``count`` (integer >= 1),
            ``index`` (integer >= 0), ``bool``, ``vector3`` or ``choice``.
        default: the value when the file does not give it (None: the case's own default).
        choices: allowed values of a ``choice``.
        help: one line for the docs.
    """

    path: str
    type: str
    default: Any = None
    choices: tuple[str, ...] = ()
    help: str = ""


@dataclass(frozen=True)
class StudyRun:
    """A validated study file: the study and the value of every field it gives or defaults."""

    study: Study
    robot: str
    values: dict[str, Any]


@dataclass(frozen=True)
class Study:
    """A case study that scenario files can name.

    Attributes:
        name: the ``[scenario] study`` value (the case function's name).
        kind: ``fixed-base``, ``whole-body`` or ``underwater``.
        level: ``velocity``, ``acceleration`` or ``torque``.
        robots: the allowed ``[robot] name`` (or ``[vehicle] name``) values.
        fields: the settings it takes.
        options: ``taskprio run`` option -> field path it overrides.
        call: ``call(robot, values, progress) -> (Trajectory, metrics)``.
        model: ``model(robot, values) -> Robot`` for figures and the replay.
        meta: ``meta(robot, values) -> dict`` recorded in the trajectory's metadata.
        check: ``check(values, error)``, the study's own checks across fields (e.g. a lower
            limit above an upper one), run after the fields are validated; it raises
            ``error(field_path, problem)``, located like every other error. None: none.
    """

    name: str
    kind: str
    level: str
    robots: tuple[str, ...]
    fields: tuple[Field, ...]
    options: Mapping[str, str]
    call: Callable[[str, Mapping[str, Any], Any], CaseOutput]
    model: Callable[[str, Mapping[str, Any]], Robot]
    meta: Callable[[str, Mapping[str, Any]], dict[str, Any]]
    check: Callable[[Mapping[str, Any], Callable[[str, str], Exception]], None] | None = None

    @property
    def robot_table(self) -> str:
        """``vehicle`` for underwater studies, ``robot`` otherwise."""
        return "vehicle" if self.kind == "underwater" else "robot"

    def choices(self) -> dict[str, tuple[str, ...]]:
        """Allowed values of the choice options, by ``taskprio run`` option name."""
        by_path = {f.path: f for f in self.fields}
        return {o: by_path[p].choices for o, p in self.options.items() if by_path[p].choices}

    def run(self, run: StudyRun, progress: Any = None) -> CaseOutput:
        """Run the case; a divergence gives its partial trajectory (marked) and the reason."""
        try:
            traj, extra = self.call(run.robot, run.values, progress)
        except SimulationDiverged as e:
            if not isinstance(e.trajectory, Trajectory) or len(e.trajectory) == 0:
                raise
            traj, extra = e.trajectory, {"diverged_at": e.time, "diverged": e.reason}
        # The case's own metadata wins: these only fill in what it does not record.
        for key, value in self.meta(run.robot, run.values).items():
            traj.meta.setdefault(key, value)
        return traj, dict(extra)
