#!/usr/bin/env bash
# Creates ./.venv and installs vitas-hf into it: the CPU build of torch first (see README), then the package.
# Usage: bash scripts/install.sh [EXTRAS]   e.g. `bash scripts/install.sh dev`
set -euo pipefail
cd "$(dirname "$0")/.."
extras=${1:+[$1]}
python3 -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet torch==2.13.0
.venv/bin/python -m pip install --quiet -e ".${extras}"
