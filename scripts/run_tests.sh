#!/usr/bin/env bash
# Installs vitas-hf with its test tools into ./.venv, lints, and runs the test suite on one worker per CPU core
# (pytest-xdist; each test file stays on one worker, so a file's module fixtures are built once, and the files are
# handed out in collection order, the longest first: tests/conftest.py:LONGEST_FIRST). Extra arguments go to pytest
# (`-n 0` runs in this process). The 20 slowest tests are listed at the end, to see where CI's time goes.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh dev
.venv/bin/ruff check src tests examples benchmarks scripts
.venv/bin/python -m pytest -q -n auto --dist loadfile --no-loadscope-reorder --durations 20 "$@"
