"""Case studies of inequalities inside the hierarchy (hard limits, collision avoidance).

Each :class:`~taskprio.scenarios.study.Study` in :data:`STUDIES` joins the registry of
:mod:`taskprio.scenarios.studies`, so a scenario file can name it.
"""

from __future__ import annotations

from taskprio.scenarios.study import Study

#: The studies this module contributes, in the order ``taskprio list`` shows them.
STUDIES: tuple[Study, ...] = ()
