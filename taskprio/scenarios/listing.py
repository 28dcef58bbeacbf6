"""``taskprio list``: the built-in scenarios and sweeps as a table or as JSON.

Each row gives the name ``taskprio run`` (or ``taskprio sweep``) takes, the robot, the kind of
experiment (fixed base, whole body, underwater, sweep), the control level, the scenario file
and a one-line description. On a terminal the table is drawn with rich; piped or redirected
it is plain text with columns separated by two spaces, and ``--json`` prints a JSON array of
objects with the keys :data:`COLUMNS`.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import TextIO

from taskprio.scenarios.loader import builtin_scenarios

#: The keys of each row, in the order of the table's columns.
COLUMNS = ("name", "robot", "kind", "level", "file", "description")


def rows() -> list[dict[str, str]]:
    """One row per built-in scenario and sweep, sorted by name, with the keys :data:`COLUMNS`."""
    from taskprio.sweep.spec import builtin_sweeps

    out = [
        {
            "name": s.name,
            "robot": s.robot,
            "kind": s.kind,
            "level": s.level,
            "file": s.source,
            "description": s.description,
        }
        for s in builtin_scenarios().values()
    ]
    out.extend(
        {
            "name": w.name,
            "robot": w.robot,
            "kind": "sweep",
            "level": w.level,
            "file": str(w.source),
            "description": w.description,
        }
        for w in builtin_sweeps()
    )
    return sorted(out, key=lambda r: (r["kind"] == "sweep", r["name"]))


def plain_table(table: list[dict[str, str]]) -> str:
    """The rows as plain text: a header line, then one line per row, columns padded.

    The description, last, is not padded, so no line ends in spaces.
    """
    lines = [list(COLUMNS), *([r[c] for c in COLUMNS] for r in table)]
    widths = [max(len(line[i]) for line in lines) for i in range(len(COLUMNS) - 1)]
    return "".join(
        "  ".join([*(cell.ljust(w) for cell, w in zip(line, widths)), line[-1]]).rstrip() + "\n"
        for line in lines
    )


def _rich_table(table: list[dict[str, str]], stream: TextIO) -> None:
    from rich.console import Console
    from rich.table import Table

    view = Table(title="Built-in scenarios and sweeps", title_justify="left")
    for c in COLUMNS:
        name = c == "name"
        view.add_column(c, style="bold" if name else None, overflow="fold", no_wrap=name)
    for r in table:
        view.add_row(*(r[c] for c in COLUMNS))
    view.caption = "taskprio run NAME_OR_FILE · taskprio sweep FILE · copy a file to edit it"
    view.caption_justify = "left"
    Console(file=stream, highlight=False).print(view)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``taskprio list`` to ``parser``."""
    parser.add_argument(
        "--json",
        action="store_true",
        help="print a JSON array of {name, robot, kind, level, file, description}",
    )


def run(args: argparse.Namespace) -> int:
    """Print the built-in scenarios and sweeps; returns the exit status (0)."""
    table = rows()
    stream = sys.stdout
    if args.json:
        stream.write(json.dumps(table, indent=2) + "\n")
    elif stream.isatty():
        _rich_table(table, stream)
    else:
        stream.write(plain_table(table))
    return 0
