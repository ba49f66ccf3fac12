"""
Training pieces in one process: checkpoint discovery and atomic saves, the NaN guard, sampling, bad data, ground
truth without a valid pixel, how the script starts afresh over an earlier run, and how it refuses bad input
(tests/test_script_refusals.py runs it as a script).
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import stat
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from accelerate import PartialState
from accelerate.tracking import get_available_trackers
from transformers import AutoImageProcessor

from tests.helpers import load_script, tiny_model
from tests.helpers.dataset_writers import write_kitti
from tests.helpers.training import guarded_step, make_batch, stack_batches
from vitas_hf import ViTAStereoImageProcessor
from vitas_hf.cli import UsageError, run_script
from vitas_hf.data.io import write_kitti_disparity
from vitas_hf.evaluation import evaluate_stereo
from vitas_hf.image_processing_vitastereo import pad_to_multiple
from vitas_hf.metrics import StereoMetrics
from vitas_hf.training import (
    EpochSampler,
    NonFiniteLossError,
    TrainingState,
    find_latest_checkpoint,
    parameter_groups,
    resolve_checkpoint,
    save_checkpoint,
    save_pretrained_atomically,
)

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


pytestmark = pytest.mark.usefixtures("one_thread")


def load_finetune_script():
    return load_script(EXAMPLES / "finetune_kitti.py")


def make_checkpoint(path: Path, step: int, complete: bool = True) -> Path:
    path.mkdir(parents=True)
    (path / "model.safetensors").write_bytes(b"weights")
    if complete:
        TrainingState(global_step=step).save(path / "training_state.json")
    return path


def test_latest_checkpoint_ignores_half_written_folders(tmp_path):
    assert find_latest_checkpoint(tmp_path) is None
    make_checkpoint(tmp_path / "checkpoint-3", 3)
    make_checkpoint(tmp_path / "checkpoint-20", 20)
    make_checkpoint(tmp_path / "checkpoint-30", 30, complete=False)  # e.g. copied in part
    make_checkpoint(tmp_path / ".partial-checkpoint-40", 40)  # a crash before the rename
    make_checkpoint(tmp_path / "checkpoint-50-old", 50)
    assert find_latest_checkpoint(tmp_path) == tmp_path / "checkpoint-20"  # 20 > 3: numeric, not by name
    assert resolve_checkpoint(tmp_path, "latest") == tmp_path / "checkpoint-20"
    assert resolve_checkpoint(tmp_path, str(tmp_path / "checkpoint-3")) == tmp_path / "checkpoint-3"
    with pytest.raises(FileNotFoundError, match="not a complete checkpoint"):
        resolve_checkpoint(tmp_path, str(tmp_path / "checkpoint-30"))


def test_a_crash_while_saving_leaves_no_checkpoint_behind(tmp_path, accelerator, monkeypatch):
    model = accelerator.prepare(torch.nn.Linear(2, 2))
    first = save_checkpoint(accelerator, tmp_path, TrainingState(global_step=1))
    assert first == tmp_path / "checkpoint-1" and (first / "training_state.json").is_file()
    assert json.loads((first / "training_state.json").read_text())["global_step"] == 1
    assert any(first.glob("model*.safetensors")) or any(first.glob("pytorch_model*.bin"))

    def crash(output_dir, **kwargs):
        Path(output_dir).mkdir(parents=True)
        (Path(output_dir) / "model.safetensors").write_bytes(b"half")
        raise OSError("disk full")

    monkeypatch.setattr(accelerator, "save_state", crash)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(accelerator, tmp_path, TrainingState(global_step=2))
    assert not (tmp_path / "checkpoint-2").exists() and (tmp_path / ".partial-checkpoint-2").exists()
    assert find_latest_checkpoint(tmp_path) == first
    del model


@pytest.fixture
def umask_022():
    previous = os.umask(0o022)
    yield
    os.umask(previous)


def test_a_run_saves_the_processor_with_the_model_and_files_in_the_umask_mode(tmp_path, accelerator, umask_022):
    """What a training run writes (`best/`, `final/`, checkpoints): `AutoImageProcessor.from_pretrained` works on a
    model folder, and every file is 0644 under umask 022 (safetensors alone writes its files 0600)."""
    model = accelerator.prepare(tiny_model())
    folder = save_pretrained_atomically(accelerator, model, tmp_path / "final")
    processor = AutoImageProcessor.from_pretrained(folder)
    assert isinstance(processor, ViTAStereoImageProcessor) and processor.pad_multiple == model.config.padding_multiple
    checkpoint = save_checkpoint(accelerator, tmp_path, TrainingState(global_step=1))
    files = [*folder.iterdir(), *checkpoint.iterdir()]
    assert {"model.safetensors", "preprocessor_config.json"} <= {path.name for path in files}
    modes = {str(path.relative_to(tmp_path)): oct(stat.S_IMODE(path.stat().st_mode)) for path in files}
    assert modes == dict.fromkeys(modes, "0o644")


def test_epoch_sampler_is_seeded_per_epoch():
    sampler = EpochSampler(10, seed=4)
    first = list(sampler)
    assert sorted(first) == list(range(10)) and list(sampler) == first
    sampler.set_epoch(1)
    assert list(sampler) != first
    assert list(EpochSampler(10, seed=5)) != first


def test_pad_to_multiple_pads_bottom_and_right_with_zeros():
    padded = pad_to_multiple(torch.ones(1, 3, 70, 130), 64)
    assert padded.shape == (1, 3, 128, 192)
    assert padded[..., :70, :130].eq(1).all() and padded[..., 70:, :].eq(0).all() and padded[..., 130:].eq(0).all()
    assert pad_to_multiple(torch.ones(2, 64, 128), 64).shape == (2, 64, 128)


def test_a_nan_loss_is_skipped_loudly_and_never_reaches_the_weights(accelerator, caplog):
    model, step = guarded_step(accelerator, "skip")
    before = {name: p.detach().clone() for name, p in model.named_parameters()}
    with caplog.at_level("WARNING"):
        result = step.micro_batch(make_batch(nan=True), step=1)
    assert result.skipped and result.loss is None and "non-finite training loss" in result.reason
    assert "skipping the optimisation step" in caplog.text and "step 1" in caplog.text
    for name, parameter in model.named_parameters():
        assert torch.equal(parameter, before[name]), name
        assert parameter.grad is None
    result = step.micro_batch(make_batch(), step=2)
    assert not result.skipped and result.loss is not None and result.frame_ids == ["frame"]
    assert all(torch.isfinite(p).all() for p in model.parameters())
    assert any(not torch.equal(p, before[name]) for name, p in model.named_parameters())


def test_a_nan_loss_stops_training_under_the_stop_policy(accelerator):
    _, step = guarded_step(accelerator, "stop")
    with pytest.raises(NonFiniteLossError, match=r"step 7: non-finite training loss .*frames \['frame'\]"):
        step.micro_batch(make_batch(nan=True), step=7)


UNINSTALLED_TRACKER = next(name for name in ("mlflow", "aim", "clearml", "dvclive", "swanlab", "trackio")
                           if name not in get_available_trackers())  # fmt: skip


def finetune_args(data_root, model_dir, output_dir, *extra):
    return ["--model_name_or_path", str(model_dir), "--dataset", "kitti2015", "--data_root", str(data_root),
            "--output_dir", str(output_dir), "--crop_size", "64", "128", "--per_device_train_batch_size", "1",
            "--eval_steps", "0", "--report_to", "none", *extra]  # fmt: skip


@pytest.fixture(scope="module")
def tiny_model_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("model")
    tiny_model(pafm_drop_path=0.0).save_pretrained(path)
    return path


def test_script_fails_at_start_on_an_empty_dataset_or_a_missing_file(tmp_path, tiny_model_dir, fresh_accelerate_state):
    script = load_finetune_script()
    (tmp_path / "empty").mkdir()
    with pytest.raises(UsageError, match="no frames of split 'train' found"):
        script.main(finetune_args(tmp_path / "empty", tiny_model_dir, tmp_path / "out"))
    write_kitti(tmp_path / "kitti", num_frames=3)
    (tmp_path / "kitti/training/disp_occ_0/000002_10.png").unlink()
    with pytest.raises(
        UsageError, match=r"1 bad training sample\(s\): kitti2015 000002_10: missing file .*disp_occ_0"
    ):
        script.main(finetune_args(tmp_path / "kitti", tiny_model_dir, tmp_path / "out"))


def test_a_missing_model_or_checkpoint_is_refused_in_one_line(
    tmp_path, tiny_model_dir, fresh_accelerate_state, capsys
):
    write_kitti(tmp_path / "kitti", num_frames=3)
    script = load_finetune_script()
    with pytest.raises(SystemExit) as stopped:
        run_script(lambda: script.main(finetune_args(tmp_path / "kitti", tmp_path / "no_model", tmp_path / "out")))
    assert stopped.value.code == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.endswith(
        f"error: --model_name_or_path {tmp_path / 'no_model'}: no such local folder (and not a Hub id, 'name' or "
        "'namespace/name')"
    )
    with pytest.raises(UsageError, match=re.escape(f"{tmp_path / 'kitti'} is not a model folder (no config.json)")):
        script.main(finetune_args(tmp_path / "kitti", tmp_path / "kitti", tmp_path / "out"))  # a folder, no model
    (tmp_path / "config_only").mkdir()
    (tmp_path / "config_only" / "config.json").write_text((tiny_model_dir / "config.json").read_text())
    with pytest.raises(
        UsageError, match=re.escape(f"cannot load a model from {tmp_path / 'config_only'}: ")
    ) as refused:
        script.main(finetune_args(tmp_path / "kitti", tmp_path / "config_only", tmp_path / "out"))  # no weights
    assert "\n" not in str(refused.value)
    (tmp_path / "half").mkdir()
    arguments = finetune_args(tmp_path / "kitti", tiny_model_dir, tmp_path / "out", "--resume_from_checkpoint")
    with pytest.raises(
        UsageError, match=re.escape(f"--resume_from_checkpoint: {tmp_path / 'half'} is not a complete checkpoint")
    ):
        script.main([*arguments, str(tmp_path / "half")])
    with pytest.raises(UsageError, match=r"--resume_from_checkpoint: last: no such checkpoint folder \(give 'latest'"):
        script.main([*arguments, "last"])
    assert not (tmp_path / "out").exists()


def test_a_crop_larger_than_the_images_is_warned_about_once(tmp_path, tiny_model_dir, fresh_accelerate_state, caplog):
    kitti = write_kitti(tmp_path / "kitti", num_frames=3)  # 96 x 160 views
    arguments = finetune_args(kitti, tiny_model_dir, tmp_path / "out", "--max_steps", "1", "--num_iterations", "1")
    arguments[arguments.index("--crop_size") + 1 : arguments.index("--crop_size") + 3] = ["128", "192"]
    with caplog.at_level("WARNING"):
        load_finetune_script().main(arguments)
    warned = [record.message for record in caplog.records if "smaller than --crop_size" in record.message]
    assert (
        len(warned) == 1
        and "is 96x160, smaller than --crop_size 128 192: samples that size are enlarged (up to 1.33x)" in warned[0]
    )
    caplog.clear()
    with caplog.at_level("WARNING"):  # within the images: nothing to say
        load_finetune_script().main([*finetune_args(kitti, tiny_model_dir, tmp_path / "fits", "--max_steps", "1")])
    assert "smaller than --crop_size" not in caplog.text


def test_script_skips_and_counts_bad_samples(tmp_path, tiny_model_dir, fresh_accelerate_state, caplog):
    write_kitti(tmp_path / "kitti", num_frames=4)
    (tmp_path / "kitti/training/image_3/000001_10.png").unlink()  # missing: dropped at start
    corrupt = tmp_path / "kitti/training/disp_occ_0/000002_10.png"
    corrupt.write_bytes(corrupt.read_bytes()[:200])  # its header reads: found while training
    script = load_finetune_script()
    arguments = finetune_args(tmp_path / "kitti", tiny_model_dir, tmp_path / "out", "--skip_bad_samples",
                              "--max_steps", "2", "--num_iterations", "1")  # fmt: skip
    with caplog.at_level("WARNING"):
        script.main(arguments)
    state = json.loads((tmp_path / "out/checkpoint-2/training_state.json").read_text())
    assert state["global_step"] == 2 and state["bad_samples"] == 2 and state["skipped_steps"] == 1
    assert "missing file" in caplog.text and "disp_occ_0/000002_10.png" in caplog.text
    assert (tmp_path / "out/final/config.json").is_file()
    with pytest.raises(UsageError, match="holds an earlier run"):  # a second run never overwrites the first
        script.main(arguments)


def test_samples_without_valid_ground_truth_are_left_out_of_the_loss(accelerator):
    model, step = guarded_step(accelerator, "skip")
    before = {name: p.detach().clone() for name, p in model.named_parameters()}
    result = step.micro_batch(make_batch(ground_truth=0.0), step=1)  # nothing known: no step, not a loss of 0
    assert result.skipped and result.loss is None and "without valid ground truth" in result.reason
    assert result.no_ground_truth == [("test", "frame")]
    assert all(torch.equal(p, before[name]) for name, p in model.named_parameters())
    beyond = make_batch(ground_truth=100.0, frame_id="far")  # all at or above the tiny model's max_disparity, 64
    result = step.micro_batch(stack_batches(make_batch(), beyond), step=2)
    assert not result.skipped and result.frame_ids == ["frame"] and result.no_ground_truth == [("test", "far")]
    assert math.isfinite(result.loss) and result.loss > 0


def test_evaluation_leaves_out_images_without_valid_ground_truth(accelerator):
    model = accelerator.prepare(tiny_model())
    metrics = StereoMetrics(max_disparity=64)
    batches = [make_batch(), make_batch(ground_truth=0.0, frame_id="empty")]
    rows = evaluate_stereo(model, batches, accelerator, metrics, num_iterations=1)
    assert [row["no_ground_truth"] for row in rows] == [False, True] and "epe_all" not in rows[1]
    results = metrics.compute()
    assert results["num_images"] == 1 and math.isfinite(results["epe_all"])


def write_ground_truth(kitti: Path, frame: str, value: float) -> None:
    """Replaces a KITTI 2015 frame's ground truth by `value` everywhere (0: nothing known)."""
    disparity = np.full((96, 160), value)
    for folder in ("disp_occ_0", "disp_noc_0"):
        write_kitti_disparity(kitti / "training" / folder / f"{frame}.png", disparity)


def training_log(output_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (output_dir / "train_log.jsonl").read_text().splitlines()]


def test_script_warns_about_and_leaves_out_samples_without_valid_ground_truth(
    tmp_path, tiny_model_dir, fresh_accelerate_state, caplog
):
    kitti = write_kitti(tmp_path / "kitti", num_frames=6)  # KITTI Train: 000001-000004, KITTI Eval: 000000, 000005
    write_ground_truth(kitti, "000002_10", 0.0)
    write_ground_truth(kitti, "000003_10", 100.0)  # all beyond the tiny model's max_disparity, 64
    write_ground_truth(kitti, "000005_10", 0.0)
    arguments = finetune_args(kitti, tiny_model_dir, tmp_path / "out", "--max_steps", "2", "--eval_steps", "2",
                              "--num_iterations", "1", "--eval_iterations", "1")  # fmt: skip
    with caplog.at_level("WARNING"):
        load_finetune_script().main(arguments)
    assert (
        "kitti2015: 2 of 4 samples have no valid ground-truth pixel (0 < disparity < 64); left out of training, "
        "e.g. 000002_10, 000003_10" in caplog.text
    )
    assert "kitti2015: 1 of 2 samples have no valid ground-truth pixel" in caplog.text
    assert "left out of evaluation, e.g. 000005_10" in caplog.text
    log = training_log(tmp_path / "out")
    steps = [entry for entry in log if "eval" not in entry]
    assert {frame for entry in steps for frame in entry["frames"]} == {"000001_10", "000004_10"}
    assert all(math.isfinite(entry["loss"]) and entry["loss"] > 0 for entry in steps)
    (evaluation,) = [entry["eval"] for entry in log if "eval" in entry]
    assert evaluation["num_images"] == 1 and math.isfinite(evaluation["epe_all"])
    assert (tmp_path / "out/best/config.json").is_file()
    state = json.loads((tmp_path / "out/checkpoint-2/training_state.json").read_text())
    assert state["no_ground_truth_samples"] == 2

    for frame in ("000001_10", "000004_10"):
        write_ground_truth(kitti, frame, 0.0)
    with pytest.raises(UsageError, match="no training sample of \\['kitti2015'\\] has a valid ground-truth pixel"):
        load_finetune_script().main([*arguments, "--overwrite_output_dir"])


def test_evaluating_a_split_with_nothing_measurable_is_refused_in_one_line(
    tmp_path, tiny_model_dir, fresh_accelerate_state
):
    kitti = write_kitti(tmp_path / "kitti", num_frames=6)
    for frame in ("000000_10", "000005_10"):  # KITTI Eval
        write_ground_truth(kitti, frame, 0.0)
    arguments = ["--model_name_or_path", str(tiny_model_dir), "--dataset", "kitti2015", "--data_root", str(kitti),
                 "--num_iterations", "1", "--output_dir", str(tmp_path / "eval")]  # fmt: skip
    with pytest.raises(UsageError, match=r"^none of the 2 pairs can be measured: .* \(0 < disparity < 64\)$"):
        load_script(EXAMPLES / "evaluate.py").main(arguments)
    assert not (tmp_path / "eval").exists()


def test_evaluating_keeps_earlier_results_unless_told_and_refuses_before_it_runs(
    tmp_path, tiny_model_dir, fresh_accelerate_state
):
    kitti = write_kitti(tmp_path / "kitti", num_frames=6)
    evaluate = load_script(EXAMPLES / "evaluate.py")
    output_dir = tmp_path / "eval"
    arguments = ["--model_name_or_path", str(tiny_model_dir), "--dataset", "kitti2015", "--data_root", str(kitti),
                 "--num_iterations", "1", "--output_dir", str(output_dir)]  # fmt: skip
    evaluate.main(arguments)
    first = (output_dir / "metrics.json").read_text()
    with pytest.raises(UsageError, match=r"holds an earlier evaluation \(metrics.json, metrics.md, per_image.jsonl\)"):
        evaluate.parse_args(arguments)  # refused by the arguments, before the model or the data load
    assert (output_dir / "metrics.json").read_text() == first
    evaluate.main([*arguments, "--overwrite"])
    (tmp_path / "afile").write_text("mine")
    with pytest.raises(UsageError, match="--output_dir .*afile is a file"):
        evaluate.parse_args([*arguments[:-1], str(tmp_path / "afile")])
    assert (tmp_path / "afile").read_text() == "mine"
    checkpoint = tmp_path / "run" / "checkpoint-2"
    checkpoint.mkdir(parents=True)
    with pytest.raises(UsageError, match=r"checkpoint-2 is not a model folder \(no config.json\); .* best/ or final/"):
        evaluate.parse_args(["--model_name_or_path", str(checkpoint), *arguments[2:]])
    for flag, value in (("--max_disparity", "0"), ("--num_iterations", "0"), ("--max_samples", "-1")):
        with pytest.raises(UsageError, match=f"argument {flag}: must be positive, got {value}"):
            evaluate.parse_args([*arguments, flag, value])


def test_evaluating_the_synthetic_split_needs_no_data_folder(tmp_path, tiny_model_dir, fresh_accelerate_state):
    evaluate = load_script(EXAMPLES / "evaluate.py")
    results = evaluate.main(
        ["--model_name_or_path", str(tiny_model_dir), "--dataset", "synthetic", "--synthetic_size", "64", "128",
         "--synthetic_max_disparity", "24", "--synthetic_scene_mix", "kinds", "--max_samples", "2",
         "--num_iterations", "1", "--output_dir", str(tmp_path / "eval")]
    )  # fmt: skip
    assert results["num_images"] == 2 and math.isfinite(results["epe_all"])
    with pytest.raises(UsageError, match="--data_root is required for datasets other than 'synthetic'"):
        evaluate.parse_args(["--model_name_or_path", str(tiny_model_dir), "--dataset", "kitti2015",
                             "--output_dir", str(tmp_path / "other")])  # fmt: skip


def test_best_is_chosen_on_a_finite_evaluation_epe_only(
    tmp_path, tiny_model_dir, fresh_accelerate_state, caplog, monkeypatch
):
    kitti = write_kitti(tmp_path / "kitti", num_frames=3)
    script = load_finetune_script()
    monkeypatch.setattr(script, "evaluate", lambda *args: {"epe_all": math.nan, "num_images": 1})
    arguments = finetune_args(kitti, tiny_model_dir, tmp_path / "out", "--max_steps", "1", "--eval_steps", "1",
                              "--num_iterations", "1")  # fmt: skip
    with caplog.at_level("WARNING"):
        script.main(arguments)
    assert "step 1: evaluation EPE is nan; best/ is chosen on finite EPEs only" in caplog.text
    assert not (tmp_path / "out/best").exists() and (tmp_path / "out/final").is_dir()


def test_overwrite_output_dir_removes_everything_of_the_earlier_run(
    tmp_path, tiny_model_dir, fresh_accelerate_state, caplog
):
    kitti = write_kitti(tmp_path / "kitti", num_frames=3)
    output_dir = tmp_path / "out"
    script = load_finetune_script()
    first = finetune_args(kitti, tiny_model_dir, output_dir, "--max_steps", "2", "--eval_steps", "2",
                          "--checkpointing_steps", "1", "--num_iterations", "1", "--eval_iterations", "1")  # fmt: skip
    script.main(first)
    (output_dir / ".partial-checkpoint-3").mkdir()  # a crash while saving
    assert (output_dir / "best").is_dir() and (output_dir / "checkpoint-2").is_dir()

    second = finetune_args(kitti, tiny_model_dir, output_dir, "--max_steps", "1", "--overwrite_output_dir",
                           "--num_iterations", "1")  # fmt: skip
    with caplog.at_level("WARNING"):
        script.main(second)
    assert (
        "--overwrite_output_dir: starting afresh; removed the earlier run's .partial-checkpoint-3, best, "
        "checkpoint-1, checkpoint-2, final, train_log.jsonl, training_args.json" in caplog.text
    )
    assert sorted(path.name for path in output_dir.iterdir()) == [
        "checkpoint-1", "final", "train_log.jsonl", "training_args.json"
    ]  # fmt: skip
    assert [entry["step"] for entry in training_log(output_dir)] == [1]
    assert json.loads((output_dir / "training_args.json").read_text())["max_steps"] == 1
    assert find_latest_checkpoint(output_dir) == output_dir / "checkpoint-1"  # what `latest` now resumes


def test_resume_latest_without_a_checkpoint_starts_afresh(tmp_path, tiny_model_dir, fresh_accelerate_state, caplog):
    """A run that failed before its first checkpoint left its log: `latest` has nothing to resume and starts afresh."""
    kitti = write_kitti(tmp_path / "kitti", num_frames=3)
    output_dir = tmp_path / "out"
    output_dir.mkdir()
    (output_dir / "train_log.jsonl").write_text(json.dumps({"step": 1, "loss": 1.0, "frames": ["old"]}) + "\n")
    (output_dir / "training_args.json").write_text("{}\n")
    script = load_finetune_script()
    arguments = finetune_args(kitti, tiny_model_dir, output_dir, "--max_steps", "1", "--num_iterations", "1")
    with pytest.raises(UsageError) as refused:  # without the flag: says what to pass
        script.main(arguments)
    assert "no complete checkpoint to continue from; pass --overwrite_output_dir" in str(refused.value)
    assert "--resume_from_checkpoint latest" not in str(refused.value)

    with caplog.at_level("WARNING"):
        script.main([*arguments, "--resume_from_checkpoint", "latest"])
    assert "--resume_from_checkpoint latest found no checkpoint: starting afresh" in caplog.text
    assert [entry["frames"] for entry in training_log(output_dir)] == [["000001_10"]]

    # a resume continues the run: the loss, the optimiser, the data and what trains must be that run's; every
    # changed flag is named in one line, before anything loads
    resume = [*arguments, "--resume_from_checkpoint", "latest"]
    with pytest.raises(
        UsageError, match=r"other flags: without --loss_robust_scale \(now --loss_robust_scale 3.0\); resume"
    ):
        script.main([*resume, "--loss_robust_scale", "3"])
    with pytest.raises(UsageError) as refused:
        script.main([*resume, "--learning_rate", "1e-3", "--crop_size", "32", "64", "--train_refinement_only"])
    message = str(refused.value)
    assert "\n" not in message and "--crop_size 64 128 (now --crop_size 32 64)" in message
    assert (
        "(now --learning_rate 0.001)" in message
        and "without --train_refinement_only (now --train_refinement_only)" in message
    )
    with pytest.raises(UsageError, match=r"--learning_rate_scale backend.cnet.=0.5\)"):
        script.main([*resume, "--learning_rate_scale", "backend.cnet.=0.5"])
    # where and how often it saves and evaluates, and its time budget, may change
    script.main([*resume, "--checkpointing_steps", "7", "--max_train_minutes", "5", "--eval_steps", "3"])

    (output_dir / "checkpoint-1" / "training_state.json").unlink()  # now incomplete, beside a model in final/
    with pytest.raises(UsageError, match="no complete checkpoint to continue from; pass --overwrite_output_dir"):
        script.main([*arguments, "--resume_from_checkpoint", "latest"])


def test_loss_flags_reach_the_model_and_the_config_it_saves(tmp_path, tiny_model_dir):
    script = load_finetune_script()
    arguments = finetune_args(tmp_path, tiny_model_dir, tmp_path / "out")
    model = script.load_model(script.parse_args(arguments))
    assert model.backend.loss_options == {"edge_weight": 1.0, "thin_weight": 1.0, "robust_scale": None}  # released
    flags = ["--loss_thin_weight", "5", "--loss_edge_weight", "2", "--loss_robust_scale", "3"]
    weighted = script.load_model(script.parse_args([*arguments, *flags]))
    assert weighted.backend.loss_options == {"edge_weight": 2.0, "thin_weight": 5.0, "robust_scale": 3.0}
    weighted.save_pretrained(tmp_path / "saved")
    config = json.loads((tmp_path / "saved" / "config.json").read_text())
    assert (config["loss_edge_weight"], config["loss_thin_weight"], config["loss_robust_scale"]) == (2.0, 5.0, 3.0)
    # a model saved with them keeps them when training continues from it without the flags; 'none' is the released L1
    continued = finetune_args(tmp_path, tmp_path / "saved", tmp_path / "again")
    assert script.load_model(script.parse_args(continued)).backend.loss_options == weighted.backend.loss_options
    released = script.load_model(script.parse_args([*continued, "--loss_robust_scale", "none"]))
    assert released.backend.loss_options == {"edge_weight": 2.0, "thin_weight": 5.0, "robust_scale": None}


def test_the_refinement_start_noise_flag_reaches_the_back_end_and_the_saved_config(tmp_path, tiny_model_dir):
    script = load_finetune_script()
    arguments = finetune_args(tmp_path, tiny_model_dir, tmp_path / "out")
    assert script.load_model(script.parse_args(arguments)).backend.start_noise == 0.0  # released
    noisy = script.load_model(script.parse_args([*arguments, "--igev_refinement_start_noise", "6"]))
    assert noisy.backend.start_noise == 6.0
    noisy.save_pretrained(tmp_path / "saved")
    assert json.loads((tmp_path / "saved" / "config.json").read_text())["igev_refinement_start_noise"] == 6.0
    # training that continues from it keeps the noise unless told otherwise, and 0 switches it off
    continued = finetune_args(tmp_path, tmp_path / "saved", tmp_path / "again")
    assert script.load_model(script.parse_args(continued)).backend.start_noise == 6.0
    quiet = script.load_model(script.parse_args([*continued, "--igev_refinement_start_noise", "0"]))
    assert quiet.backend.start_noise == 0.0 and quiet.config.igev_refinement_start_noise == 0.0
    assert script.load_model(script.parse_args(arguments)).backend.volume_dropout == 0.0  # released
    dropping = script.load_model(script.parse_args([*arguments, "--igev_lookup_volume_dropout", "0.5"]))
    assert dropping.backend.volume_dropout == 0.5 and dropping.config.igev_lookup_volume_dropout == 0.5


@pytest.mark.parametrize(
    ("flag", "value", "expected"),
    [("--loss_robust_scale", "0", "must be a positive number of px or 'none', got '0'"),
     ("--loss_robust_scale", "px", "must be a positive number of px or 'none', got 'px'"),
     ("--loss_edge_weight", "-1", "must be positive, got -1"), ("--loss_thin_weight", "nan", "must be positive, got nan"),
     ("--max_train_minutes", "0", "must be positive, got 0"),
     ("--igev_refinement_start_noise", "-2", "must be non-negative, got -2"),
     ("--igev_refinement_start_noise", "inf", "must be non-negative, got inf"),
     ("--max_steps", "-1", "must be positive, got -1"), ("--max_steps", "ten", "invalid int value: 'ten'"),
     ("--per_device_train_batch_size", "0", "must be positive, got 0"),
     ("--learning_rate", "-1", "must be positive, got -1"),
     ("--gradient_accumulation_steps", "0", "must be positive, got 0"),
     ("--warmup_fraction", "2", "must be a probability in [0, 1), got '2'"),
     ("--num_iterations", "0", "must be positive, got 0"), ("--max_eval_samples", "0", "must be positive, got 0"),
     ("--eval_steps", "-5", "must be non-negative, got -5"), ("--synthetic_num_samples", "0", "must be positive, got 0"),
     ("--report_to", "tensorbord", "must be one of none, all, aim, tensorboard"),
     ("--report_to", UNINSTALLED_TRACKER, f"{UNINSTALLED_TRACKER} is not installed here (pip install"),
     ("--learning_rate_scale", "backend.cnet.=-1", "must be PREFIX=SCALE with SCALE > 0")],
)  # fmt: skip
def test_a_bad_number_or_name_is_refused_before_anything_runs(tmp_path, tiny_model_dir, flag, value, expected):
    script = load_finetune_script()
    with pytest.raises(UsageError) as refused:
        script.parse_args([*finetune_args(tmp_path, tiny_model_dir, tmp_path / "out"), flag, value])
    assert f"argument {flag}: {expected}" in str(refused.value)


def test_a_refused_flag_is_one_line_on_the_command_line(tmp_path, tiny_model_dir, capsys):
    script = load_finetune_script()
    arguments = [*finetune_args(tmp_path, tiny_model_dir, tmp_path / "out"), "--max_steps", "ten"]
    with pytest.raises(SystemExit) as stopped:
        run_script(lambda: script.main(arguments))
    assert stopped.value.code == 2
    assert capsys.readouterr().err.splitlines() == [
        f"{Path(sys.argv[0]).name}: error: argument --max_steps: invalid int value: 'ten'"
    ]  # not argparse's usage block before it


@pytest.mark.parametrize("value", ["1", "-0.5", "half"])
def test_a_bad_lookup_volume_dropout_is_one_line(tmp_path, tiny_model_dir, value):
    script = load_finetune_script()
    with pytest.raises(UsageError) as refused:
        script.parse_args(
            [*finetune_args(tmp_path, tiny_model_dir, tmp_path / "out"), "--igev_lookup_volume_dropout", value]
        )
    assert (
        str(refused.value) == f"argument --igev_lookup_volume_dropout: must be a probability in [0, 1), got {value!r}"
    )


def test_learning_rate_scales_give_a_part_its_own_peak_rate(tmp_path, tiny_model_dir):
    script = load_finetune_script()
    arguments = finetune_args(tmp_path, tiny_model_dir, tmp_path / "out")
    scales = ["--learning_rate", "1e-3", "--learning_rate_scale", "backend.cnet.=0.02", "backend.update_block.=0.5"]
    model, optimizer, scheduler = script.build_model_and_optimizer(script.parse_args([*arguments, *scales]), 10)
    groups = {group["name"]: group for group in optimizer.param_groups}
    assert list(groups) == ["rest", "backend.cnet.", "backend.update_block."]  # the reported rate is the first's
    names = {id(p): name for name, p in model.named_parameters()}
    assert all(names[id(p)].startswith("backend.cnet.") for p in groups["backend.cnet."]["params"])
    trainable = [p for p in model.parameters() if p.requires_grad]
    assert sum(len(group["params"]) for group in optimizer.param_groups) == len(trainable)
    for _ in range(3):  # past the warm-up: each group at its own share of the schedule
        optimizer.step()
        scheduler.step()
    rates = {name: group["lr"] for name, group in groups.items()}
    assert rates["backend.cnet."] == pytest.approx(0.02 * rates["rest"])
    assert rates["backend.update_block."] == pytest.approx(0.5 * rates["rest"])
    with pytest.raises(UsageError, match="no trainable parameter's name starts with 'backbone.nothing'"):
        script.build_model_and_optimizer(
            script.parse_args([*arguments, "--learning_rate_scale", "backbone.nothing=2"]), 10
        )


def test_a_prefix_named_like_the_unscaled_group_gets_its_own_rate():
    module = torch.nn.ModuleDict({"rest": torch.nn.Linear(2, 2), "other": torch.nn.Linear(2, 2)})
    groups = parameter_groups(module, 1e-3, {"rest": 0.1})
    assert [(group["name"], group["lr"], len(group["params"])) for group in groups] == [
        ("rest", 1e-3, 2),  # the unscaled group: other.weight, other.bias
        ("rest", pytest.approx(1e-4), 2),
    ]
    assert groups[1]["params"][0] is module["rest"].weight


def test_a_learned_confidence_head_is_left_out_of_training_and_named_for_refitting(
    tmp_path, fresh_accelerate_state, caplog
):
    tiny_model(igev_confidence_head=True).save_pretrained(tmp_path / "model")
    PartialState(cpu=True)  # the script's logger needs it, as main() creates its Accelerator first
    script = load_finetune_script()
    arguments = finetune_args(tmp_path, tmp_path / "model", tmp_path / "out")
    with caplog.at_level(logging.WARNING):
        model, optimizer, _ = script.build_model_and_optimizer(script.parse_args(arguments), max_steps=2)
    head = {id(parameter) for parameter in model.backend.confidence_head.parameters()}
    optimised = {id(parameter) for group in optimizer.param_groups for parameter in group["params"]}
    assert head and not head & optimised  # under DDP a trainable parameter without a gradient fails the step
    assert f"train_confidence_head.py --model {tmp_path / 'out' / 'final'} --overwrite" in caplog.text


def test_train_refinement_only_gives_the_optimiser_the_refinement_alone(tmp_path, tiny_model_dir):
    script = load_finetune_script()
    arguments = finetune_args(tmp_path, tiny_model_dir, tmp_path / "out")
    model, optimizer, _ = script.build_model_and_optimizer(script.parse_args(arguments), max_steps=2)
    everything = sum(len(group["params"]) for group in optimizer.param_groups)
    model, optimizer, _ = script.build_model_and_optimizer(
        script.parse_args([*arguments, "--train_refinement_only"]), max_steps=2
    )
    optimised = {id(parameter) for group in optimizer.param_groups for parameter in group["params"]}
    refinement = {id(p) for module in model.backend.refinement_modules().values() for p in module.parameters()}
    assert optimised == refinement and len(optimised) < everything
    assert model.training and not model.backend.cnet.norm1.training  # BatchNorm stays frozen
