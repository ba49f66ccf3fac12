"""
`accelerate launch -m vitas_hf predict` on 2 CPU processes: every pair predicted exactly once, one summary, and a
run killed half-way resumed with `--skip-existing` without redoing the finished pairs or leaving half-written files.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.helpers.dataset_writers import write_image
from tests.helpers.training import environment, free_port, kill_when
from vitas_hf.data import read_pfm

NUM_PAIRS = 6


def launch(*arguments: str) -> list[str]:
    # As tests.helpers.training.command: `--multi_gpu` with ACCELERATE_USE_CPU (environment()) gives 2 gloo processes.
    launcher = ["-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", "2", "--num_machines", "1"]
    launcher += ["--mixed_precision", "no", "--dynamo_backend", "no", "--main_process_port", str(free_port())]
    return [sys.executable, *launcher, "-m", "vitas_hf", "predict", *arguments]


@pytest.fixture(scope="module")
def workspace(tmp_path_factory, model):
    root = tmp_path_factory.mktemp("processes")
    model.save_pretrained(root / "model")
    rng = np.random.default_rng(0)
    for index in range(NUM_PAIRS):
        image = rng.integers(0, 256, (64, 128, 3), dtype=np.uint8)
        write_image(root / "left" / f"pair{index}.png", image)
        write_image(root / "right" / f"pair{index}.png", np.roll(image, -3, axis=1))
    return root


def arguments(workspace: Path, output: Path, *extra: str) -> list[str]:
    return ["--model", str(workspace / "model"), "--left", str(workspace / "left"), "--right",
            str(workspace / "right"), "--output", str(output), "--dtype", "float32", *extra]  # fmt: skip


def finished(output: Path) -> dict[str, int]:
    """The pairs whose three files are all there, with the time their disparity PFM was last written."""
    names = [f"pair{index}" for index in range(NUM_PAIRS)]
    done = [
        name
        for name in names
        if all((output / f"{name}{s}").exists() for s in ("_color.png", "_disp.png", "_disp.pfm"))
    ]
    return {name: (output / f"{name}_disp.pfm").stat().st_mtime_ns for name in done}


def test_two_processes_predict_each_pair_once_and_resume_after_a_kill(workspace):
    """A run on 2 processes killed after its first pair, resumed on 2 processes with --skip-existing."""
    killed = workspace / "killed"
    process = subprocess.Popen(launch(*arguments(workspace, killed)), env=environment(),
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    kill_when(process, lambda: len(finished(killed)) >= 1, "first pair")
    done_before = finished(killed)
    assert len(done_before) < NUM_PAIRS, "the run finished before it was killed"
    for path in killed.glob("pair*_disp.pfm"):  # a file under its final name is whole
        assert read_pfm(path).shape == (64, 128)

    result = subprocess.run(launch(*arguments(workspace, killed, "--skip-existing")),
                            env=environment(), capture_output=True, text=True, timeout=300)  # fmt: skip
    assert result.returncode == 0, result.stderr[-4000:]
    redone = NUM_PAIRS - len(done_before)
    summaries = re.findall(r"(\d+) written, (\d+) failed, (\d+) skipped \(done before\) in [\d.]+ s \([\d.]+ pairs/s on "
                           r"2 processes\)", result.stdout)  # fmt: skip
    # One summary; each pair not done before written once (not twice: once per process), the others skipped.
    assert summaries == [(str(redone), "0", str(len(done_before)))], result.stdout
    after = finished(killed)
    assert len(after) == NUM_PAIRS and not list(killed.glob(".*"))  # the killed run's temporary files removed
    assert all(after[name] == written for name, written in done_before.items())  # finished pairs not redone


def test_python_m_vitas_hf_cli_refuses_in_one_line_with_exit_code_2(workspace):
    """The entry point `accelerate launch -m vitas_hf.cli` runs: its refusals are the console script's."""
    flags = ["--model", str(workspace / "model"), "--submission", "eth3d", "--input", str(workspace), "--output",
             str(workspace / "none")]  # fmt: skip
    result = subprocess.run([sys.executable, "-m", "vitas_hf.cli", "predict", *flags], env=environment(),
                            capture_output=True, text=True, timeout=120)  # fmt: skip
    assert result.returncode == 2, result.stderr[-2000:]
    assert result.stderr.startswith("vitas-hf predict: error: eth3d: 20 of the 20 test frames are missing")
    assert len(result.stderr.strip().splitlines()) == 1
