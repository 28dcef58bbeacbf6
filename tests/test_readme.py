"""The README: its Python examples run as written; its two set-up commands are in place."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parent.parent / "README.md"
BLOCKS = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_readme_python_examples_run(index):
    namespace: dict[str, object] = {}
    exec(compile(BLOCKS[index], f"README.md python block {index}", "exec"), namespace)


def test_readme_has_exactly_two_setup_commands():
    text = README.read_text()
    for marker, must in (("demo-command", "taskprio demo"), ("test-command", "pytest")):
        after = text.split(f"<!-- {marker} -->", 1)[1]
        block = re.search(r"```bash\n(.*?)\n```", after, re.S)
        assert block is not None and "\n" not in block.group(1).strip()
        assert must in block.group(1)
