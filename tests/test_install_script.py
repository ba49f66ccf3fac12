"""`scripts/install.sh` (run by `scripts/demo.sh` and `scripts/run_tests.sh`) installs only when `.venv` is missing or
stale, so that a second `bash scripts/demo.sh` reaches no package index and runs offline. Run on a copy of the files
it reads, with a fake `python3` whose venv's `python` logs the pip commands instead of running them."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

FAKE_PYTHON3 = """#!/usr/bin/env bash
# `python3 -m venv DIR`: a venv whose python appends its arguments to $PIP_LOG
[ "$1 $2" = "-m venv" ] || exit 64
mkdir -p "$3/bin"
cat >"$3/bin/python" <<EOF
#!/usr/bin/env bash
echo "\\$*" >>"$PIP_LOG"
EOF
chmod +x "$3/bin/python"
"""


@pytest.fixture
def checkout(tmp_path) -> Path:
    """The files `install.sh` reads, in a folder of their own, and a `bin/python3` that fakes the venv."""
    root = tmp_path / "checkout"
    (root / "scripts").mkdir(parents=True)
    for name in ("pyproject.toml", "setup.py", "scripts/install.sh"):
        shutil.copy(REPO / name, root / name)
    (tmp_path / "bin").mkdir()
    (tmp_path / "bin" / "python3").write_text(FAKE_PYTHON3)
    (tmp_path / "bin" / "python3").chmod(0o755)
    return root


def install(checkout: Path, *extras: str) -> tuple[list[str], str]:
    """Runs `bash scripts/install.sh [EXTRAS]` in `checkout`; the pip commands it ran, and what it printed."""
    log = checkout.parent / "pip.log"
    before = log.read_text().splitlines() if log.exists() else []
    path = f"{checkout.parent / 'bin'}{os.pathsep}{os.environ['PATH']}"
    result = subprocess.run(
        ["bash", "scripts/install.sh", *extras],
        cwd=checkout,
        env={**os.environ, "PATH": path, "PIP_LOG": str(log)},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    after = log.read_text().splitlines() if log.exists() else []
    return after[len(before) :], result.stdout


def test_it_installs_only_what_is_missing_or_stale(checkout):
    commands, _ = install(checkout)
    assert commands == [
        "-m pip install --quiet --upgrade pip",
        "-m pip install --quiet torch==2.13.0",
        "-m pip install --quiet -e .",
    ]
    commands, printed = install(checkout)
    assert commands == [] and "up to date" in printed  # the second demo run: nothing reaches an index

    assert install(checkout, "dev")[0][-1] == "-m pip install --quiet -e .[dev]"  # extras not installed yet
    assert install(checkout, "dev")[0] == [] and install(checkout)[0] == []  # the dev installation has the package

    with open(checkout / "pyproject.toml", "a") as file:  # a new dependency, say
        file.write("\n# changed\n")
    assert install(checkout)[0][-1] == "-m pip install --quiet -e ."
    assert install(checkout, "dev")[0][-1] == "-m pip install --quiet -e .[dev]"  # the old [dev] is stale too

    shutil.rmtree(checkout / ".venv")
    assert len(install(checkout)[0]) == 3
