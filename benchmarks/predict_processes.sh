#!/usr/bin/env bash
# vitas-hf predict on one process with 2 threads against 2 processes with 1 thread each, over the same 16 pairs, on
# the CPU; prints each run's summary line (pairs written, time, pairs/s):
#
#     bash benchmarks/predict_processes.sh [MODEL] [HEIGHT WIDTH]     # defaults: the shipped model, 384 x 1280
#
# Run it on a quiet machine (nothing else using the cores): both runs share the machine's cores with anything else.
set -euo pipefail
cd "$(dirname "$0")/.."
model=${1:-models/vitastereo-small-synthetic}
height=${2:-384}
width=${3:-1280}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
python - "$work" "$height" "$width" <<'PY'
import sys
from pathlib import Path

import cv2
import numpy as np

work, height, width = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
rng = np.random.default_rng(0)
for folder in ("left", "right"):
    (work / folder).mkdir()
for index in range(16):
    image = cv2.GaussianBlur(rng.integers(0, 256, (height, width, 3), dtype=np.uint8), (5, 5), 0)
    cv2.imwrite(str(work / "left" / f"pair{index:02d}.png"), image)
    cv2.imwrite(str(work / "right" / f"pair{index:02d}.png"), np.roll(image, -8, axis=1))
PY
flags=(--model "$model" --left "$work/left" --right "$work/right" --dtype float32)
echo "1 process x 2 threads:"
OMP_NUM_THREADS=2 python -m vitas_hf.cli predict "${flags[@]}" --output "$work/one" | tail -n 1
echo "2 processes x 1 thread:"
ACCELERATE_USE_CPU=1 OMP_NUM_THREADS=1 accelerate launch --multi_gpu --num_processes 2 --num_machines 1 \
    --mixed_precision no --dynamo_backend no -m vitas_hf.cli predict "${flags[@]}" --output "$work/two" | tail -n 1
