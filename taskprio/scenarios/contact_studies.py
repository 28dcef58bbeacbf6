"""Case studies of contact and actuation constraints as levels of the hierarchy.

Friction cones, centre of pressure, torque and thruster limits.

Each :class:`~taskprio.scenarios.study.Study` in :data:`STUDIES` joins the registry of
:mod:`taskprio.scenarios.studies`, so a scenario file can name it.
"""

from __future__ import annotations

from taskprio.scenarios.study import Study

#: The studies this module contributes, in the order ``taskprio list`` shows them.
STUDIES: tuple[Study, ...] = ()
