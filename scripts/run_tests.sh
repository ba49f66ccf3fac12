#!/usr/bin/env bash
# Installs vitas-hf with its test tools into ./.venv, lints, and runs the test suite. Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh dev
.venv/bin/ruff check src tests examples benchmarks scripts
.venv/bin/python -m pytest -q "$@"
