#!/usr/bin/env bash
# Installs vitas-hf with its test tools into ./.venv (CPU torch first) and runs the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet torch==2.13.0
.venv/bin/python -m pip install --quiet -e ".[dev]"
.venv/bin/ruff check src tests examples benchmarks
.venv/bin/python -m pytest -q "$@"
