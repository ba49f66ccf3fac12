"""The scripts' `--help` prints their module docstring: its usage examples must read as written, with the backslash
that continues a long command on the next line."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(path for folder in ("examples", "scripts", "benchmarks") for path in (ROOT / folder).glob("*.py"))


@pytest.mark.parametrize("path", SCRIPTS, ids=lambda path: str(path.relative_to(ROOT)))
def test_usage_examples_keep_their_line_continuations(path):
    text = path.read_text()
    module = ast.parse(text)
    docstring = ast.get_docstring(module, clean=False)
    if docstring is None:
        pytest.skip("no module docstring")
    source = ast.get_source_segment(text, module.body[0])
    assert source.count("\\\n") == docstring.count("\\\n"), 'make the docstring raw (r"""): a \'\\\' ends its lines'
