"""The documentation site builds with warnings as errors, and holds what it promises.

``sphinx-build -W -b html docs docs/_build/html``: furo, MyST pages, autodoc + napoleon for
the API (one ``automodule`` per public module, written when the build starts), the scenario
schema probed from the validator and the case figures generated from short runs.
"""

from __future__ import annotations

import html
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
#: Pages the issue asks for, relative to docs/.
PAGES = (
    "start/getting-started",
    "start/examples",
    "papers/nakamura1987",
    "papers/chiaverini1997",
    "papers/khatib1987",
    "papers/khatib2004",
    "papers/schmidt2018",
    "guide/concepts",
    "guide/tasks-and-stacks",
    "guide/controllers-and-plants",
    "guide/scenario-files",
    "guide/cli",
    "guide/reports",
    "guide/benchmarks",
)


def text_of(page: str) -> str:
    """The text of an HTML page: tags removed, entities decoded."""
    return html.unescape(re.sub(r"<[^>]+>", "", page))


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("site")
    res = subprocess.run(
        [sys.executable, "-m", "sphinx", "-W", "-b", "html", "-q", str(DOCS), str(out)],
        capture_output=True,
        text=True,
        timeout=900,
        check=False,
        cwd=ROOT,
    )
    assert res.returncode == 0, (res.stdout + res.stderr)[-5000:]
    return out


def test_every_page_is_built_and_linked_from_the_index(site: Path) -> None:
    index = (site / "index.html").read_text()
    for page in PAGES:
        assert (site / f"{page}.html").is_file(), page
        assert f'href="{page}.html"' in index, f"{page} is not in the table of contents"
    for other in sorted(DOCS.glob("*.md")):
        if other.stem != "index":
            assert f'href="{other.stem}.html"' in index, f"{other.name} is not in the toctree"


def test_every_public_module_has_an_api_page(site: Path) -> None:
    import pkgutil

    import taskprio

    text = "".join(p.read_text() for p in (site / "api").glob("*.html"))
    for info in pkgutil.walk_packages(taskprio.__path__, "taskprio."):
        if not any(part.startswith("_") for part in info.name.split(".")):
            assert f'id="module-{info.name}"' in text, f"{info.name} has no API section"
    # The re-exported public names are documented where they are defined.
    for name in ("Stack", "Robot", "VariableDamping", "FrameTask", "simulate"):
        assert re.search(rf'id="taskprio\.[a-z_.]+\.{name}"', text), name


def test_schema_table_matches_the_validator(site: Path) -> None:
    from taskprio.scenarios import schema

    page = (site / "guide" / "scenario-files.html").read_text()
    text = text_of(page)
    for kind in (*schema.TASK_TYPES, *schema.TRAJECTORY_TYPES):
        assert f'type = "{kind}"' in text, kind
    for field in ("lambda_max", "velocity_limit", "floating_base", "target_rpy"):
        assert f">{field}<" in page, field
    for value in schema.INVERSES:
        assert value in text


def test_paper_pages_show_their_generated_figures(site: Path) -> None:
    for page, case in (
        ("nakamura1987", "planar-singularity"),
        ("chiaverini1997", "planar-singularity"),
        ("khatib1987", "panda-figure-eight"),
        ("khatib2004", "g1-push"),
        ("schmidt2018", "vms-current"),
    ):
        html = (site / "papers" / f"{page}.html").read_text()
        assert f"{case}.png" in html, page
        assert "<table" in html and "paper" in html, f"{page}: no notation table"
        assert (site / "_images" / f"{case}.png").stat().st_size > 10_000, case


def test_examples_page_includes_every_example(site: Path) -> None:
    text = text_of((site / "start" / "examples.html").read_text())
    for script in sorted((ROOT / "examples").glob("*.py")):
        first = script.read_text().splitlines()[0].strip('"')
        assert first in text, script.name


def test_docs_cite_no_document_outside_the_repository() -> None:
    for page in DOCS.rglob("*.md"):
        text = page.read_text()
        assert "notes Eq" not in text, page
        assert not re.search(r"/work/|/tmp/|/home/", text), page


def test_the_first_scenario_file_of_getting_started_is_valid() -> None:
    import tomllib

    from taskprio.scenarios.schema import validate

    text = (DOCS / "start" / "getting-started.md").read_text()
    block = re.search(r"```toml\n(.*?)```", text, re.S)
    assert block is not None
    spec = validate(tomllib.loads(block.group(1)))
    assert spec.name == "my-circle" and len(spec.levels) == 2
