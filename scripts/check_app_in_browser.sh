#!/usr/bin/env bash
# The browser app in a real browser: installs headless Chromium and its driver (Debian's chromium and
# chromium-driver, as root) and selenium where missing, starts `python -m vitas_hf.app` with the shipped model (or
# MODEL=folder) on a free port, runs scripts/check_app_in_browser.py (the Motorcycle example, the disparity, a 3D
# canvas that is not empty) and saves the page's screenshot. Run it before each change to the app; commit the
# screenshot (docs/images/app.png) when the page changed.
#
#   bash scripts/check_app_in_browser.sh                    # screenshot: docs/images/app.png
#   SCREENSHOT=/tmp/app.png bash scripts/check_app_in_browser.sh
#
# Not run in CI: the browser's install and the shipped model's run on the example take minutes on a 2-core CPU.
set -euo pipefail
cd "$(dirname "$0")/.."
python=${PYTHON:-.venv/bin/python}
if ! command -v chromium > /dev/null || ! command -v chromedriver > /dev/null; then
    apt-get update && apt-get install -y chromium chromium-driver
fi
"$python" -c "import selenium" 2> /dev/null || "$python" -m pip install selenium
port=$("$python" -c "import socket; s = socket.socket(); s.bind(('127.0.0.1', 0)); print(s.getsockname()[1])")
PYTHONPATH=$PWD/src${PYTHONPATH:+:$PYTHONPATH} "$python" -m vitas_hf.app --port "$port" ${MODEL:+--model "$MODEL"} &
server=$!
trap 'kill "$server" 2> /dev/null || true; wait "$server" 2> /dev/null || true' EXIT
for _ in $(seq 120); do
    "$python" -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:$port')" 2> /dev/null && break
    kill -0 "$server" || { echo "check_app_in_browser: the app did not start" >&2; exit 1; }
    sleep 1
done
screenshot=${SCREENSHOT:-docs/images/app.png}
mkdir -p "$(dirname "$screenshot")"
"$python" scripts/check_app_in_browser.py --url "http://127.0.0.1:$port" --screenshot "$screenshot"
