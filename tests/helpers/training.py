"""
Helpers for the training tests: a stereo batch and a guarded optimisation step on a tiny model, and the launcher of
the example scripts on one or more CPU processes ([`run`]).

Run as a script under `accelerate launch --cpu --num_processes 2 tests/helpers/training.py OUTPUT_DIR POLICY`, it
checks the NaN guard across processes: process 1 alone sees a NaN loss, and every process must skip (or stop)
alike, then take the next step alike. Each process writes what it saw to `OUTPUT_DIR/rank<i>.json`.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import psutil
import torch
from accelerate import Accelerator

from tests.helpers import tiny_model
from vitas_hf.training import GuardedOptimizationStep, NonFiniteLossError

REPO = Path(__file__).resolve().parents[2]
FINETUNE = REPO / "examples/finetune_kitti.py"
EVALUATE = REPO / "examples/evaluate.py"


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def command(script: Path, *arguments: str, num_processes: int = 1) -> list[str]:
    """The command line that runs `script` on `num_processes` CPU processes."""
    if num_processes == 1:
        return [sys.executable, str(script), *arguments]
    # `accelerate launch --cpu --num_processes 2` starts ONE process (multi-CPU there means mpirun): launch like
    # multi-GPU, with ACCELERATE_USE_CPU set (see environment()), which gives 2 gloo processes on the CPU.
    launch = ["-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", str(num_processes)]
    launch += ["--num_machines", "1", "--mixed_precision", "no", "--dynamo_backend", "no"]
    return [sys.executable, *launch, "--main_process_port", str(free_port()), str(script), *arguments]


def environment() -> dict:
    """One thread per process (the machine's cores are shared by both processes and by other test runs), and this
    checkout's `vitas_hf` and `tests` importable."""
    path = os.pathsep.join([str(REPO / "src"), str(REPO)])
    return {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": path, "ACCELERATE_USE_CPU": "true"}


def run(script: Path, *arguments: str, num_processes: int = 1) -> subprocess.CompletedProcess:
    """Runs `script` to completion (5 minutes at most); fails the test, with the output's end, on a non-zero exit."""
    result = subprocess.run(
        command(script, *arguments, num_processes=num_processes),
        env=environment(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-6000:]
    return result


def kill_when(process: subprocess.Popen, ready: Callable[[], bool], what: str, timeout: float = 240) -> None:
    """Waits until `ready()` (failing the test if `process` ends first or `timeout` seconds pass without `what`),
    then kills `process` and all its children with SIGKILL: a hard crash of the whole run (torchrun starts each
    worker in its own session)."""
    try:
        deadline = time.monotonic() + timeout
        while not ready():
            assert process.poll() is None, f"the run ended before {what}"
            assert time.monotonic() < deadline, f"no {what} within the time limit"
            time.sleep(0.02)
    finally:
        tree = [process.pid, *(child.pid for child in psutil.Process(process.pid).children(recursive=True))]
        for pid in tree:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        process.wait()


def make_batch(nan: bool = False, ground_truth: float = 10.0, frame_id: str = "frame") -> dict:
    """
    A collated batch of one 64 x 128 pair with dense ground truth `ground_truth` (0: none known); `nan` puts a NaN
    into the left image.
    """
    left = torch.randn(1, 3, 64, 128, generator=torch.Generator().manual_seed(0))
    if nan:
        left[0, 0, 0, 0] = float("nan")
    disparity = torch.full((1, 64, 128), ground_truth)
    return {
        "left": left,
        "right": left.roll(-3, -1),
        "disparity": disparity,
        "valid": disparity > 0,
        "noc_valid": None,
        "frame_id": [frame_id],
        "dataset": ["test"],
        "bad_samples": [],
    }


def stack_batches(*batches: dict) -> dict:
    """Batches of [`make_batch`] as one: tensors concatenated, lists joined (`noc_valid` stays None)."""
    stacked = {}
    for key, value in batches[0].items():
        if isinstance(value, torch.Tensor):
            stacked[key] = torch.cat([batch[key] for batch in batches])
        else:
            stacked[key] = None if value is None else [item for batch in batches for item in batch[key]]
    return stacked


def guarded_step(accelerator: Accelerator, nan_policy: str) -> tuple[torch.nn.Module, GuardedOptimizationStep]:
    """A prepared tiny model (BatchNorm frozen) with AdamW at a constant lr, wrapped in a guarded step."""
    model = tiny_model(pafm_drop_path=0.0)
    model.freeze_batch_norm()
    model.train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1.0)
    model, optimizer, scheduler = accelerator.prepare(model, optimizer, scheduler)
    return model, GuardedOptimizationStep(accelerator, model, optimizer, scheduler, nan_policy=nan_policy)


def parameter_sum(model: torch.nn.Module) -> float:
    return float(sum(p.detach().double().sum() for p in model.parameters()))


def check_nan_guard_across_processes(output_dir: Path, nan_policy: str) -> None:
    accelerator = Accelerator(cpu=True)
    model, step = guarded_step(accelerator, nan_policy)
    seen = {"before": parameter_sum(model)}
    try:
        result = step.micro_batch(make_batch(nan=accelerator.process_index == 1), step=1)
        seen["skipped"] = result.skipped
    except NonFiniteLossError as error:
        seen["raised"] = str(error)
    else:
        seen["after_skip"] = parameter_sum(model)
        result = step.micro_batch(make_batch(), step=2)
        seen["after_step"] = parameter_sum(model)
        seen["finite"] = all(bool(torch.isfinite(p).all()) for p in model.parameters())
    (output_dir / f"rank{accelerator.process_index}.json").write_text(json.dumps(seen))
    # Every collective has completed on both processes by now. Leave without tearing gloo down: at interpreter exit
    # its threads abort now and then ("terminate called without an active exception", SIGABRT), and
    # destroy_process_group was seen to hang under load.
    os._exit(0)


if __name__ == "__main__":
    check_nan_guard_across_processes(Path(sys.argv[1]), sys.argv[2])
