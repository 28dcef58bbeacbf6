"""Sphinx configuration of the taskprio documentation (furo, MyST, autodoc + napoleon).

Build: ``sphinx-build -W -b html docs docs/_build/html`` (offline; MathJax is loaded by the
browser when a page is viewed).
"""

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "_ext"))

project = "taskprio"
author = "taskprio developers"
copyright = "taskprio developers, BSD-3-Clause"

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "taskprio_docs",
]
source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
root_doc = "index"
exclude_patterns = ["_build", "_generated", "Thumbs.db", ".DS_Store"]

myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence", "deflist"]
myst_heading_anchors = 3

html_theme = "furo"
html_title = "taskprio"

# autodoc: documented members only, in source order, signatures with their type hints.
autodoc_default_options = {"members": True, "undoc-members": False, "show-inheritance": True}
autodoc_member_order = "bysource"
autodoc_typehints = "signature"
autodoc_preserve_defaults = True
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False
# "Attributes:" sections as :ivar: fields: as attribute directives they would describe the
# dataclass fields a second time beside autodoc's own entries (duplicate descriptions).
napoleon_use_ivar = True

# Docstrings cite names that autodoc does not resolve as cross-references (numpy types,
# private helpers): nitpicky stays off, so such references render as text.
nitpicky = False

# Pages that other pages link to but that are still being written (metrics.md links to
# reliability.md): until the page exists, its missing links are not errors.
suppress_warnings: list[str] = []
if not (HERE / "reliability.md").is_file():
    suppress_warnings.append("myst.xref_missing")

#: Objects documented without their docstring until the docstring is fixed in its module
#: (each breaks the -W build): dotted name -> what is wrong.
DOCSTRING_WORKAROUNDS = {
    "taskprio.inverses": "module docstring: the RST table's row ':class:`LowIsotropic` "
    "(Eq.23)' runs into the column gap (malformed table)",
}


def _drop_broken_docstrings(
    app: object, what: str, name: str, obj: object, options: object, lines: list[str]
) -> None:
    if name in DOCSTRING_WORKAROUNDS:
        lines.clear()


def _napoleon_except_data(
    app: object, what: str, name: str, obj: object, options: object, lines: list[str]
) -> None:
    """Napoleon for everything but constants and attributes.

    Napoleon reads the first line of a data or attribute docstring as ``type: description``
    and splits it at the first colon: ``#: Default bound [J] beyond which ...: far above ...``
    would render "Default bound [J] beyond which ..." as the type (each word a cross-reference).
    The constants' ``#:`` comments are prose, so they are left to autodoc as written.
    """
    from sphinx.ext import napoleon

    if what not in ("data", "attribute"):
        napoleon._process_docstring(app, what, name, obj, options, lines)  # type: ignore[arg-type]


def setup(app: object) -> None:
    """Connect the docstring workarounds; napoleon skips constants and attributes."""
    from sphinx.ext import napoleon

    listeners = app.events.listeners["autodoc-process-docstring"]  # type: ignore[attr-defined]
    for listener in list(listeners):
        if listener.handler is napoleon._process_docstring:
            app.disconnect(listener.id)  # type: ignore[attr-defined]
    app.connect("autodoc-process-docstring", _napoleon_except_data)  # type: ignore[attr-defined]
    app.connect("autodoc-process-docstring", _drop_broken_docstrings)  # type: ignore[attr-defined]
