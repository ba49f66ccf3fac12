"""
The documentation runs as written: every Python block and shell block of README.md, docs/*.md and the model card is
run here (Python in this process, shell commands in a `bash` subprocess, as a user types them), in a folder of its
own, on the inputs and with the substitutions its `docs-test` marker declares (`tests/helpers/docs.py`); a block that
cannot run here says why in its marker, and a runnable block that is neither run nor marked fails.
"""

from __future__ import annotations

import os
import re
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers.docs import (
    REPOSITORY,
    SHELL_LANGUAGES,
    Block,
    document_blocks,
    documents,
    message_pattern,
)
from tests.helpers.docs_fixtures import prepare

TEXT_LANGUAGES = frozenset({"", "text"})
"""Fences that hold no code (folder layouts, printed output)."""

SHELL_TIMEOUT = 240
"""Seconds a shell block may take: every block's inputs are tiny; one that hangs fails instead of stalling CI."""

BLOCKS = [block for path in documents() for block in document_blocks(path)]


def _runs() -> list:
    """One test per distinct block that runs (a block repeated word for word elsewhere runs once), slow ones marked."""
    seen: dict[tuple, Block] = {}
    for block in BLOCKS:
        if block.runnable and block.marker.skip is None:
            seen.setdefault((block.language, block.code, block.marker), block)
    return [
        pytest.param(block, id=block.id, marks=[pytest.mark.slow] if block.marker.value("slow") else [])
        for block in seen.values()
    ]


def _shell_environment(folder: Path) -> dict[str, str]:
    """
    The environment of a shell block: this interpreter's `python`, `accelerate` and a `vitas-hf` of this checkout first
    on PATH, this checkout's package importable, the Hub offline.
    """
    bin_dir = folder / ".bin"
    bin_dir.mkdir()
    entry_point = bin_dir / "vitas-hf"  # the console script of pyproject.toml, on whichever interpreter runs the tests
    entry_point.write_text(
        f'#!/bin/sh\nexec "{sys.executable}" -c "import sys; from vitas_hf.cli import main; sys.exit(main())" "$@"\n'
    )
    entry_point.chmod(entry_point.stat().st_mode | stat.S_IXUSR)
    paths = [str(bin_dir), str(Path(sys.executable).parent), os.environ.get("PATH", "")]
    python_path = [str(REPOSITORY / "src"), os.environ.get("PYTHONPATH", "")]
    return {
        **os.environ,
        "PATH": os.pathsep.join(paths),
        "PYTHONPATH": os.pathsep.join(filter(None, python_path)),
        "HF_HUB_OFFLINE": "1",
        "TQDM_DISABLE": "1",
    }


def _run_shell(block: Block, code: str, folder: Path) -> str:
    """Runs `code` as one bash script that stops at the first failing command; returns what it printed."""
    result = subprocess.run(
        ["bash", "-e", "-o", "pipefail", "-c", code],
        cwd=folder,
        env=_shell_environment(folder),
        capture_output=True,
        text=True,
        timeout=SHELL_TIMEOUT,
    )
    output = result.stdout + result.stderr
    assert result.returncode == 0, f"{block.id} exited with {result.returncode}:\n{code}\n{output[-4000:]}"
    return output


def _run_python(block: Block, code: str) -> None:
    """Runs the marker's `setup:` lines, then the block, in one fresh namespace, as a script would."""
    namespace = {"__name__": "__main__"}
    setup = "\n".join(block.marker.values("setup"))
    if setup:
        exec(compile(setup + "\n", f"{block.id} (docs-test setup)", "exec"), namespace)
    exec(compile(code, block.id, "exec"), namespace)


@pytest.mark.parametrize("block", _runs())
def test_the_block_runs_as_written(block: Block, tmp_path, monkeypatch):
    placeholders = prepare(tmp_path, block.marker.fixtures, block.id)
    code = block.substituted(placeholders)
    monkeypatch.chdir(tmp_path)
    if block.language in SHELL_LANGUAGES:
        output = _run_shell(block, code, tmp_path)
        for expected in block.marker.values("expect"):
            assert message_pattern(expected).search(output), f"{block.id} did not print {expected!r}:\n{output}"
    else:
        assert not block.marker.values("expect"), f"{block.id}: expect: applies to shell blocks"
        _run_python(block, code)


def test_every_code_block_runs_or_says_why_not():
    unmarked = [
        block.id
        for block in BLOCKS
        if not block.runnable and block.language not in TEXT_LANGUAGES and block.marker.skip is None
    ]
    assert not unmarked, f"code blocks the runner cannot run, without a docs-test skip reason: {unmarked}"
    empty = [block.id for block in BLOCKS if block.marker.skip == ""]
    assert not empty, f"docs-test skips without a reason: {empty}"
    assert len([block for block in BLOCKS if block.runnable]) > 40  # the parser still finds the docs' blocks


INDENTED_COMMAND = re.compile(r"\n\n(?: {4}|\t)(?:python|vitas-hf|accelerate|bash|pip) ")


@pytest.mark.parametrize("path", documents(), ids=lambda path: path.relative_to(REPOSITORY).as_posix())
def test_commands_are_in_fenced_blocks(path: Path):
    """An indented code block is invisible to the runner: commands go in fenced blocks."""
    text = path.read_text()
    for block in document_blocks(path):
        text = text.replace(block.code, "")
    assert not INDENTED_COMMAND.search(text), f"{path.name}: a command in an indented block; fence it (```bash)"
