#!/usr/bin/env bash
# Creates ./.venv and installs vitas-hf into it: the CPU build of torch first (see README), then the package.
# Usage: bash scripts/install.sh [EXTRAS]   e.g. `bash scripts/install.sh dev`
#
# Installs only when .venv is missing or stale: .venv/.install-stamp records a checksum of what decides the
# installation (pyproject.toml, setup.py, this script) and the extras installed with it. A second run with nothing
# changed reaches no package index, so it works offline; the package is installed editable, so code changes need
# no reinstall.
set -euo pipefail
cd "$(dirname "$0")/.."
extras=${1:-}
stamp=.venv/.install-stamp
checksum=$(cat pyproject.toml setup.py scripts/install.sh | cksum | cut -d ' ' -f 1)
# a stamp line is "<checksum>" or "<checksum> <extras>": the plain package is in every installation of the checksum
if [ -n "$extras" ]; then installed="^$checksum $extras\$"; else installed="^$checksum( |\$)"; fi
if [ -x .venv/bin/python ] && grep -qE "$installed" "$stamp" 2>/dev/null; then
    echo "scripts/install.sh: .venv is up to date${extras:+ (with [$extras])}; not reinstalling"
    exit 0
fi
python3 -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet torch==2.13.0
.venv/bin/python -m pip install --quiet -e ".${extras:+[$extras]}"
if ! grep -qE "^$checksum( |\$)" "$stamp" 2>/dev/null; then
    : >"$stamp"  # an installation of other files: its extras no longer count
fi
echo "$checksum${extras:+ $extras}" >>"$stamp"
