"""
End to end on CPU: `examples/finetune_kitti.py` on two CPU processes scales like one process with the global batch
(as one batch or accumulated), resumes a killed run exactly (from any step, in any epoch, under the recipe's own
settings), stops its workers when the launcher is killed, and `examples/evaluate.py` agrees with its evaluation; the
NaN guard decides alike on every process.

The scaling tests use a tiny KITTI 2015 folder with dense ground truth and crop only (`--no_augmentation`): the loss
is a mean over valid pixels, so one process with batch 2 equals two processes with batch 1 (gradients averaged) only
when every sample has as many valid pixels. Adam's epsilon is set far above the gradients there, which makes its
update proportional to the gradient (lr * g / eps), and clipping is off: with the default epsilon, or with clipping,
the update is scale-free, and a gradient off by the process count would go unnoticed. The resume tests use the
recipe's defaults instead (augmentation, learning rate, Adam epsilon, clipping, the model's stochastic depth).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import time
from pathlib import Path

import psutil
import pytest
import torch
from safetensors.torch import load_file

from tests.helpers import tiny_model
from tests.helpers.dataset_writers import write_kitti
from tests.helpers.training import EVALUATE, FINETUNE, REPO, command, environment, kill_when, run
from vitas_hf import ViTAStereoModel

pytestmark = pytest.mark.slow  # every test starts Accelerate / torchrun subprocesses

MAX_STEPS = 3
STEPS_PER_EPOCH = 3  # 6 KITTI Train frames, 2 processes x batch 1 (or 1 process x batch 1 x 2 accumulated)


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    root = tmp_path_factory.mktemp("finetune")
    # with a learned confidence head, as the shipped model has: the loss never reaches it, which DDP refuses unless
    # it is frozen
    tiny_model(pafm_drop_path=0.0, igev_confidence_head=True).save_pretrained(root / "model")
    tiny_model().save_pretrained(root / "recipe_model")  # the config's stochastic depth, as users train
    # KITTI Train: 000001-000004, 000006, 000007; KITTI Eval: 000000, 000005
    write_kitti(root / "kitti", num_frames=8, density=1.0)
    return root


def training_arguments(workspace: Path, output_dir: Path, batch_size: int, max_steps: int = MAX_STEPS) -> list[str]:
    return [
        "--model_name_or_path", str(workspace / "model"), "--dataset", "kitti2015",
        "--data_root", str(workspace / "kitti"), "--output_dir", str(output_dir), "--max_steps", str(max_steps),
        "--per_device_train_batch_size", str(batch_size), "--crop_size", "64", "128", "--no_augmentation",
        "--checkpointing_steps", "1", "--eval_steps", str(max_steps), "--learning_rate", "0.3",
        "--adam_epsilon", "1e3", "--max_grad_norm", "0",
        "--report_to", "none", "--seed", "3",
    ]  # fmt: skip


@pytest.fixture(scope="module")
def two_processes(workspace):
    """The reference run: 2 processes x batch 1, uninterrupted."""
    output_dir = workspace / "two_processes"
    run(FINETUNE, *training_arguments(workspace, output_dir, 1), num_processes=2)
    return output_dir


def weights(path: Path) -> dict[str, torch.Tensor]:
    """The parameters of a `save_pretrained` folder or of an Accelerate checkpoint, by their names in the model."""
    if (path / "config.json").is_file():
        return ViTAStereoModel.from_pretrained(path).state_dict()
    return load_file(path / "model.safetensors")


def assert_same_weights(first: Path, second: Path, initial: Path) -> None:
    """
    The same training updates from `initial`: per tensor within 10% of its largest update, and within 1% for the
    median tensor. (float32 sums in another order differ slightly and the GRU iterations amplify that: a few tensors
    differ by ~3% after one step; a gradient off by the process count differs by 50-100%.)
    """
    a, b, start = weights(first), weights(second), weights(initial)
    assert a.keys() == b.keys() == start.keys()
    relative = {}
    for name in a:
        if name.endswith("k_proj.bias"):  # softmax ignores a key bias: its true gradient is 0, its update noise
            continue
        update = (a[name] - start[name]).abs().max().item()
        if update > 0:
            relative[name] = (a[name] - b[name]).abs().max().item() / update
    assert relative, "no parameter was updated"
    worst = max(relative, key=relative.get)
    assert relative[worst] <= 0.1, f"{worst}: updates differ by {relative[worst]:.1%}"
    assert sorted(relative.values())[len(relative) // 2] <= 0.01


def training_log(output_dir: Path) -> dict[int, dict]:
    entries = [json.loads(line) for line in (output_dir / "train_log.jsonl").read_text().splitlines()]
    return {entry["step"]: entry for entry in entries if "eval" not in entry}


def exited(process: psutil.Process) -> bool:
    """Whether a process (not necessarily our child: it may be a zombie nobody reaps yet) has ended."""
    try:
        return process.status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


def assert_resumed_exactly(reference_dir: Path, resumed_dir: Path, max_steps: int) -> None:
    """The resumed run ends with the same weights, bit for bit, having trained every step on the same frames."""
    reference_weights, resumed_weights = weights(reference_dir / "final"), weights(resumed_dir / "final")
    for name, value in reference_weights.items():  # the same computation: the same bits
        assert torch.equal(value, resumed_weights[name]), name
    resumed, reference = training_log(resumed_dir), training_log(reference_dir)
    assert sorted(resumed) == list(range(1, max_steps + 1))
    for step in reference:
        assert resumed[step]["frames"] == reference[step]["frames"], step
        assert resumed[step]["learning_rate"] == pytest.approx(reference[step]["learning_rate"]), step
    final_state = json.loads((resumed_dir / f"checkpoint-{max_steps}/training_state.json").read_text())
    assert final_state["global_step"] == max_steps
    assert not list(resumed_dir.glob(".partial-*"))


@pytest.mark.parametrize(
    ("batch_size", "accumulation"), [(2, 1), (1, 2)], ids=["one_process_batch_2", "one_process_accumulating_2"]
)
def test_two_processes_with_batch_1_match_one_process_with_the_global_batch(
    workspace, two_processes, batch_size, accumulation
):
    one_process = workspace / f"one_process_{batch_size}x{accumulation}"
    arguments = training_arguments(workspace, one_process, batch_size)
    run(FINETUNE, *arguments, "--gradient_accumulation_steps", str(accumulation))
    two, one = training_log(two_processes), training_log(one_process)
    assert all(len(entry["frames"]) == 2 for entry in two.values())  # both processes took part in each step
    assert [two[s]["frames"] for s in two] == [one[s]["frames"] for s in one]
    assert [two[s]["learning_rate"] for s in two] == pytest.approx([one[s]["learning_rate"] for s in one])
    # The first update is the same; afterwards float32 noise grows through the GRU iterations, so the rest of the
    # trajectory is compared through its losses.
    assert_same_weights(two_processes / "checkpoint-1", one_process / "checkpoint-1", workspace / "model")
    assert [two[s]["loss"] for s in two] == pytest.approx([one[s]["loss"] for s in one], rel=2e-2)


def test_a_killed_run_resumes_with_the_same_steps_schedule_and_data(workspace, two_processes):
    output_dir = workspace / "killed"
    arguments = training_arguments(workspace, output_dir, 1)
    process = subprocess.Popen(
        command(FINETUNE, *arguments, num_processes=2),
        env=environment(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    kill_when(process, (output_dir / "checkpoint-1/training_state.json").exists, "first checkpoint")
    assert not (output_dir / "final").exists(), "the run finished before it was killed"

    resumed_run = run(FINETUNE, *arguments, "--resume_from_checkpoint", "latest", num_processes=2)
    resumed_at = re.search(r"resumed from \S*checkpoint-(\d+) at step (\d+)", resumed_run.stderr)
    assert resumed_at and resumed_at[1] == resumed_at[2] and int(resumed_at[2]) < MAX_STEPS, resumed_run.stderr[-3000:]
    assert_resumed_exactly(two_processes, output_dir, MAX_STEPS)


RECIPE_STEPS = 2 * STEPS_PER_EPOCH - 1  # into epoch 1, far enough for a resume inside it


def recipe_arguments(workspace: Path, output_dir: Path, accumulation: int) -> list[str]:
    """The recipe's defaults (augmentation, learning rate, Adam epsilon, clipping) into epoch 1, tiny crops."""
    return [
        "--model_name_or_path", str(workspace / "recipe_model"), "--dataset", "kitti2015",
        "--data_root", str(workspace / "kitti"), "--output_dir", str(output_dir),
        "--max_steps", str(RECIPE_STEPS), "--per_device_train_batch_size", "1",
        "--gradient_accumulation_steps", str(accumulation), "--crop_size", "64", "128", "--num_iterations", "2",
        "--checkpointing_steps", "1", "--eval_steps", str(STEPS_PER_EPOCH), "--report_to", "none", "--seed", "5",
    ]  # fmt: skip


RECIPE_RUNS = {"two_processes": (2, 1), "one_process_accumulating_2": (1, 2)}  # (processes, accumulation)


@pytest.fixture(scope="module")
def recipe_runs(workspace):
    """One uninterrupted run per layout of `RECIPE_RUNS`, made when first asked for, then shared."""
    made = {}

    def uninterrupted(layout: str) -> Path:
        if layout not in made:
            num_processes, accumulation = RECIPE_RUNS[layout]
            output_dir = workspace / f"recipe_{layout}"
            run(FINETUNE, *recipe_arguments(workspace, output_dir, accumulation), num_processes=num_processes)
            made[layout] = output_dir
        return made[layout]

    return uninterrupted


@pytest.mark.parametrize(
    ("layout", "resume_step"),
    [("two_processes", 1), ("two_processes", 4), ("one_process_accumulating_2", 4)],
    ids=["two_processes-mid_epoch_0", "two_processes-mid_epoch_1", "one_process_accumulating_2-mid_epoch_1"],
)
def test_a_run_resumed_at_any_step_is_bit_identical(workspace, recipe_runs, layout, resume_step):
    """
    The run as a kill after checkpoint `resume_step` leaves it (later checkpoints, models and log lines are the
    resumed run's to write) continues exactly: every later checkpoint and the final model bit for bit, every step on
    the same frames. Resuming mid-epoch 0 tests the epoch after it too; mid-epoch 1 that the skip goes into epoch 1's
    own order.
    """
    reference = recipe_runs(layout)
    num_processes, accumulation = RECIPE_RUNS[layout]
    max_steps = RECIPE_STEPS
    output_dir = workspace / f"resumed_{layout}_at_{resume_step}"
    shutil.copytree(reference, output_dir)
    for path in output_dir.iterdir():
        step = re.fullmatch(r"checkpoint-(\d+)", path.name)
        if path.name in ("best", "final") or (step and int(step[1]) > resume_step):
            shutil.rmtree(path)
    arguments = [*recipe_arguments(workspace, output_dir, accumulation), "--resume_from_checkpoint", "latest"]
    resumed_run = run(FINETUNE, *arguments, num_processes=num_processes)
    assert f"at step {resume_step}" in resumed_run.stderr
    for step in range(resume_step + 1, max_steps + 1):
        reference_weights = weights(reference / f"checkpoint-{step}")
        resumed_weights = weights(output_dir / f"checkpoint-{step}")
        for name, value in reference_weights.items():
            assert torch.equal(value, resumed_weights[name]), f"checkpoint-{step}: {name}"
    assert_resumed_exactly(reference, output_dir, max_steps)


def test_workers_stop_when_their_launcher_is_killed(workspace):
    """`kill -9` of the launcher's process group (the workers run in sessions of their own) stops the workers too."""
    output_dir = workspace / "orphaned"
    arguments = [*training_arguments(workspace, output_dir, 1, max_steps=1000), "--checkpoints_total_limit", "1"]
    launcher = subprocess.Popen(
        command(FINETUNE, *arguments, num_processes=2),
        env=environment(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    workers = []
    try:
        deadline = time.monotonic() + 240
        while not list(output_dir.glob("checkpoint-*/training_state.json")):  # the workers are training
            assert launcher.poll() is None, "the run ended before its first checkpoint"
            assert time.monotonic() < deadline, "no checkpoint within the time limit"
            time.sleep(0.05)
        workers = psutil.Process(launcher.pid).children(recursive=True)
        assert len(workers) == 2
        os.killpg(launcher.pid, signal.SIGKILL)  # the launcher's own group: the launcher alone
        launcher.wait()
        deadline = time.monotonic() + 120  # a step and its checkpoint on a busy machine; else 1000 steps
        while not all(map(exited, workers)):
            assert time.monotonic() < deadline, "the workers outlived their launcher by two minutes"
            time.sleep(0.2)
    finally:
        for process in (launcher, *workers):
            with contextlib.suppress(ProcessLookupError, psutil.NoSuchProcess):
                process.kill()
        launcher.wait()
    assert not (output_dir / "final").exists()


def test_evaluate_script_matches_the_evaluation_during_training(workspace, two_processes):
    output_dir = workspace / "evaluation"
    result = run(
        EVALUATE, "--model_name_or_path", str(two_processes / "best"), "--dataset", "kitti2015",
        "--data_root", str(workspace / "kitti"), "--output_dir", str(output_dir),
    )  # fmt: skip
    metrics = json.loads((output_dir / "metrics.json").read_text())
    logged = [json.loads(line) for line in (two_processes / "train_log.jsonl").read_text().splitlines()]
    during_training = next(entry["eval"] for entry in logged if "eval" in entry)  # 2 processes, 1 image each
    assert metrics["num_images"] == during_training["num_images"] == 2
    for name in ("epe_all", "d1_all", "bad_2_noc", "bad_3_all", "image_mean_epe_all"):
        assert metrics[name] == pytest.approx(during_training[name], rel=1e-5), name
    table = (output_dir / "metrics.md").read_text()
    assert "EPE (px)" in table and "bad-2 noc (%)" in table and "Time (s/pair)" in table and table in result.stdout
    per_image = [json.loads(line) for line in (output_dir / "per_image.jsonl").read_text().splitlines()]
    assert [row["frame_id"] for row in per_image] == ["000000_10", "000005_10"]


@pytest.mark.parametrize("nan_policy", ["skip", "stop"])
def test_a_nan_on_one_process_is_handled_alike_on_every_process(tmp_path, nan_policy):
    run(REPO / "tests/helpers/training.py", str(tmp_path), nan_policy, num_processes=2)
    ranks = [json.loads((tmp_path / f"rank{rank}.json").read_text()) for rank in (0, 1)]
    assert ranks[0]["before"] == ranks[1]["before"]
    if nan_policy == "stop":
        assert all("non-finite training loss" in rank["raised"] for rank in ranks)
        return
    for rank in ranks:
        assert rank["skipped"] and rank["after_skip"] == rank["before"] and rank["finite"]
        assert rank["after_step"] != rank["before"]
    assert ranks[0]["after_step"] == pytest.approx(ranks[1]["after_step"], rel=1e-9)


def test_a_wall_clock_budget_ends_the_run_like_its_last_step(workspace):
    output_dir = workspace / "out_of_time"
    arguments = training_arguments(workspace, output_dir, 1, max_steps=50)
    run(FINETUNE, *arguments, "--max_train_minutes", "0.0001")
    steps = [json.loads(line)["step"] for line in (output_dir / "train_log.jsonl").read_text().splitlines()]
    assert steps[0] == 1 and max(steps) == 1  # stopped at the first step past the budget, evaluated there
    assert (output_dir / "final" / "config.json").is_file() and (output_dir / "checkpoint-1").is_dir()
