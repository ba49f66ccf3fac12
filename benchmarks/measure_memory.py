"""
The memory estimate of each back end against the measured peak of one inference pass, at two sizes.

Each (back end, size) runs in a fresh process, as the pipeline's check runs before a first pass: the peak
resident-set rise of one `torch.inference_mode()` forward pass of the tiny test model (`tests/helpers`) at the
model's default iterations, float32, measured with Linux's resettable high-water mark (`/proc/self/clear_refs`, then
`VmHWM - VmRSS` before the pass). A peak in memory (not a time) does not depend on the machine's load.

    PYTHONPATH=src python benchmarks/measure_memory.py [--sizes 256x512 512x1024] [--backends igev gmstereo]

Prints one JSON line per pass: back end, size, estimate and measured peak in MiB, and their ratio.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

MEASURE = """
import sys, torch
from pathlib import Path
from tests.helpers import random_pair, tiny_config, tiny_model
from vitas_hf.memory import estimate_inference_memory
backend, height, width = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
model = tiny_model(backend=backend)
left, right = random_pair(1, height, width)
def status(field):
    line = next(l for l in Path("/proc/self/status").read_text().splitlines() if l.startswith(field + ":"))
    return int(line.split()[1]) * 1024
Path("/proc/self/clear_refs").write_text("5")
before = status("VmRSS")
with torch.inference_mode():
    model(left, right)
print(status("VmHWM") - before, estimate_inference_memory(tiny_config(backend=backend), (height, width)))
"""


def measure(backend: str, height: int, width: int) -> tuple[int, int]:
    """(measured peak rise, estimate) in bytes for one pass in a fresh process."""
    command = [sys.executable, "-c", MEASURE, backend, str(height), str(width)]
    run = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, check=True)
    measured, estimate = map(int, run.stdout.split()[-2:])
    return measured, estimate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("--backends", nargs="+", default=["igev", "gmstereo", "crestereo"])
    parser.add_argument("--sizes", nargs="+", default=["256x512", "512x1024"], help="padded HxW, multiples of 64")
    args = parser.parse_args()
    for backend in args.backends:
        for size in args.sizes:
            height, width = map(int, size.split("x"))
            measured, estimate = measure(backend, height, width)
            row = dict(backend=backend, size=size, estimate_mib=round(estimate / 2**20, 1))
            row.update(measured_mib=round(measured / 2**20, 1), ratio=round(estimate / measured, 2))
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
