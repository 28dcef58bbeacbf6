"""Reproducible experiments: the papers' case studies and the built-in scenario files.

:func:`run_to_folder` runs one scenario (a built-in name, a file, its text or a parsed
document, with dotted-key overrides) into an output folder: ``taskprio run`` and every run
of ``taskprio sweep`` go through it.
"""

from taskprio.scenarios.runner import FolderRun, WriteInterrupted, run_to_folder, scenario_for

__all__ = ["FolderRun", "WriteInterrupted", "run_to_folder", "scenario_for"]
