"""
The documentation runs as written: every Python block and shell block of README.md, docs/*.md and the model card is
run here (Python in this process; a shell block as one `bash` script, whose `vitas-hf` and `python SCRIPT` commands
are processes forked from a Python that imported the package already, `tests/helpers/warm_python.py`), in a folder
of its own, on the inputs and with the substitutions its `docs-test` marker declares (`tests/helpers/docs.py`); a
block that cannot run here says why in its marker. The tests the docs name as evidence must exist.
"""

from __future__ import annotations

import os
import re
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
from tests.helpers.warm_python import write_client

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


def _environment() -> dict[str, str]:
    """The environment of a shell block: this checkout's package importable, the Hub offline, no progress bars."""
    python_path = [str(REPOSITORY / "src"), str(REPOSITORY), os.environ.get("PYTHONPATH", "")]
    return {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(filter(None, python_path)),
        "HF_HUB_OFFLINE": "1",
        "TQDM_DISABLE": "1",
    }


@pytest.fixture(scope="module")
def warm_python(tmp_path_factory) -> Path:
    """
    A folder whose `vitas-hf` and `python` run each command in a process forked from a server that has imported the
    package (`tests/helpers/warm_python.py`): 3-4 s of imports less per command.
    """
    folder = tmp_path_factory.mktemp("warm_python")
    socket_path = folder / "socket"
    server = subprocess.Popen(
        [sys.executable, "-m", "tests.helpers.warm_python", str(socket_path)],
        cwd=REPOSITORY,
        env=_environment(),
        stdout=subprocess.PIPE,
        text=True,
    )
    assert server.stdout.readline().strip() == "ready", "the warm Python server did not start"
    write_client(folder, socket_path)
    yield folder
    server.kill()
    server.wait()


def _run_shell(block: Block, code: str, folder: Path, bin_dir: Path) -> str:
    """Runs `code` as one bash script that stops at the first failing command; returns what it printed."""
    environment = _environment()
    environment["PATH"] = os.pathsep.join([str(bin_dir), str(Path(sys.executable).parent), environment["PATH"]])
    result = subprocess.run(
        ["bash", "-e", "-o", "pipefail", "-c", code],
        cwd=folder,
        env=environment,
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
def test_the_block_runs_as_written(block: Block, tmp_path, monkeypatch, warm_python):
    placeholders = prepare(tmp_path, block.marker.fixtures, block.id)
    code = block.substituted(placeholders)
    monkeypatch.chdir(tmp_path)
    if block.language in SHELL_LANGUAGES:
        output = _run_shell(block, code, tmp_path, warm_python)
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


TEST_REFERENCE = re.compile(r"(tests/[\w/]+\.py)(?:::(\w+))?|`(test_\w+)`")


def test_the_tests_the_docs_name_exist():
    """Every `tests/FILE.py`, `tests/FILE.py::NAME` and `` `test_NAME` `` the docs give as evidence is there."""
    sources = "\n".join(path.read_text() for path in (REPOSITORY / "tests").rglob("*.py"))
    missing = []
    for path in documents():
        for match in TEST_REFERENCE.finditer(path.read_text()):
            file, name, bare = match.groups()
            if file and not (REPOSITORY / file).is_file():
                missing.append(file)
            elif (file and name and f"def {name}(" not in (REPOSITORY / file).read_text()) or (
                bare and f"def {bare}(" not in sources
            ):
                missing.append(match.group(0))
    assert not missing, f"the docs name tests that do not exist: {missing}"
