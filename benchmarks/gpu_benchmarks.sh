#!/usr/bin/env bash
# Every GPU number of the speed work in one run, on a machine whose `python` has a CUDA build of torch (the device
# machines' image has torch, transformers, accelerate, safetensors, huggingface-hub, opencv and pillow; `datasets`, if
# missing there, travels as a wheel):
#
#     bash benchmarks/gpu_benchmarks.sh [OUTPUT_DIR]            # default OUTPUT_DIR: gpu-benchmarks
#
# 1. benchmark_speed.py at 256x512 and 384x1280 (released ViT-L sizes, random init), float32 / bfloat16 / float16
#    autocast, 32 iterations, 5 runs after a warm-up, peak memory and the stage split: OUTPUT_DIR/speed.json.
# 2. The same at 384x1280 in float32 and bfloat16 with the repeated blocks (DINOv2 layers, the update step) compiled
#    as CUDA graphs (`--compile reduce-overhead`): OUTPUT_DIR/speed_compiled.json.
# The released code is timed on the same card outside this repository (docs/performance.md says how).
# VITAS_BENCHMARK_ARGS is appended to both runs: e.g. "--device cpu --config tiny.json --repeats 1" tries the script on
# a machine without a GPU.
set -euo pipefail
cd "$(dirname "$0")/.."
output=${1:-gpu-benchmarks}
mkdir -p "$output"
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
python - <<'PY'
import importlib.util
import sys

needed = ("torch", "transformers", "accelerate", "safetensors", "huggingface_hub", "datasets", "cv2", "PIL", "tqdm")
missing = [name for name in needed if importlib.util.find_spec(name) is None]
if missing:
    sys.exit(f"gpu_benchmarks.sh: missing Python packages {missing}: install them (or carry their wheels) first")
import torch

print(f"torch {torch.__version__}, CUDA device: {torch.cuda.get_device_name() if torch.cuda.is_available() else None}")
PY
read -r -a extra <<<"${VITAS_BENCHMARK_ARGS:-}"
python benchmarks/benchmark_speed.py --device cuda --sizes 256x512 384x1280 --dtypes float32 bfloat16 float16 \
    --output "$output/speed.json" "${extra[@]}"
python benchmarks/benchmark_speed.py --device cuda --sizes 384x1280 --dtypes float32 bfloat16 \
    --compile reduce-overhead --output "$output/speed_compiled.json" "${extra[@]}"
echo "gpu_benchmarks.sh: results in $output/speed.json and $output/speed_compiled.json"
