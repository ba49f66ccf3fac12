"""Stereo sets as Hugging Face datasets: `to_hf_dataset` and back through `save_to_disk` / parquet / `--dataset hf` to
the same tensors, their splits, and the streaming path that resumes at the same sample."""

from __future__ import annotations

import itertools
import json
import shutil

import datasets
import pytest
import torch

from tests.helpers.dataset_writers import write_folder, write_kitti
from tests.test_folder_dataset import load_example
from vitas_hf import ViTAStereoModel
from vitas_hf.cli import UsageError
from vitas_hf.data import StreamingStereoDataset, to_hf_dataset
from vitas_hf.data.augmentation import StereoAugmentation
from vitas_hf.data.datasets import (
    StereoTransform,
    has_valid_ground_truth,
    load_stereo_records,
    mix_datasets,
    with_stereo_transform,
)

pytestmark = pytest.mark.usefixtures("one_thread")


def assert_same_examples(first: dict, second: dict) -> None:
    assert first.keys() == second.keys()
    for key, value in first.items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(value, second[key]), key
        else:
            assert value == second[key], key


@pytest.fixture(scope="module")
def kitti_records(tmp_path_factory):
    root = write_kitti(tmp_path_factory.mktemp("kitti"), num_frames=3, height=32, width=64)
    return load_stereo_records("kitti2015", root, "all")


def test_records_round_trip_through_save_to_disk_and_parquet_to_the_same_tensors(kitti_records, tmp_path):
    write_folder(tmp_path / "mine", stems=("a", "b"), disparity_suffix=".png", valid_masks=True, density=0.4)
    for records in (kitti_records, load_stereo_records("folder", tmp_path / "mine", "all")):
        pixels = to_hf_dataset(records)
        assert set(pixels.features) == {"left", "right", "disparity", "noc_mask", "sparse", "dataset", "frame_id"}
        pixels.save_to_disk(tmp_path / "saved")
        pixels.to_parquet(tmp_path / "parquet" / "train-00000.parquet")
        for folder in ("saved", "parquet"):
            loaded = load_stereo_records("hf", tmp_path / folder, "all")
            assert list(loaded["frame_id"]) == list(records["frame_id"])
            transform = StereoTransform(StereoAugmentation(crop_size=(32, 48)), seed=1)
            augmented, original = with_stereo_transform(loaded, transform), with_stereo_transform(records, transform)
            for index in range(len(records)):
                assert_same_examples(records.with_transform(StereoTransform())[index], loaded.with_transform(
                    StereoTransform())[index])  # fmt: skip
                assert_same_examples(original[index], augmented[index])  # sparse KITTI moved point by point alike
                assert has_valid_ground_truth(loaded[index], 64) == has_valid_ground_truth(records[index], 64)
        for path in (tmp_path / "saved", tmp_path / "parquet"):
            [item.unlink() for item in path.rglob("*") if item.is_file()]


def test_splits_of_a_dataset_dict_or_by_val_fraction(kitti_records, tmp_path):
    pixels = to_hf_dataset(kitti_records)
    datasets.DatasetDict({"train": pixels.select([0, 1]), "validation": pixels.select([2])}).save_to_disk(
        tmp_path / "dict"
    )
    assert list(load_stereo_records("hf", tmp_path / "dict", "train")["frame_id"]) == ["000000_10", "000001_10"]
    assert list(load_stereo_records("hf", tmp_path / "dict", "eval")["frame_id"]) == ["000002_10"]
    pixels.save_to_disk(tmp_path / "one")
    assert list(load_stereo_records("hf", tmp_path / "one", "eval", val_fraction=0.4)["frame_id"]) == ["000002_10"]
    with pytest.raises(ValueError, match="no val_fraction"):
        load_stereo_records("hf", tmp_path / "one", "eval")
    with pytest.raises(ValueError, match="cannot be mixed"):
        mix_datasets([pixels, kitti_records])
    pixels.remove_columns("noc_mask").save_to_disk(tmp_path / "other")
    with pytest.raises(ValueError, match=r"lacks the stereo columns \['noc_mask'\]"):
        load_stereo_records("hf", tmp_path / "other", "all")


def test_a_stream_resumes_at_the_same_sample_on_each_process(kitti_records, tmp_path, monkeypatch):
    # datasets sleeps 5 s after each shuffled pass over parquet files (an Arrow thread-shutdown workaround)
    monkeypatch.setattr(datasets.config, "SLEEP_TIME_ON_THREADS_SHUTDOWN", 0)
    to_hf_dataset(kitti_records).to_parquet(tmp_path / "stream" / "train-00000.parquet")
    stream = datasets.load_dataset("parquet", data_dir=str(tmp_path / "stream"), streaming=True)["train"]
    assert isinstance(stream, datasets.IterableDataset)

    def samples(rank: int, start: int, count: int) -> list[dict]:
        transform = StereoTransform(StereoAugmentation(crop_size=(32, 48)), seed=5)
        shard = StreamingStereoDataset(stream, transform, seed=2, buffer_size=2, rank=rank, world_size=2, start=start)
        return list(itertools.islice(shard, count))

    for rank in (0, 1):
        uninterrupted = samples(rank, start=0, count=5)  # more than the process's share: passes repeat, reshuffled
        for resumed, expected in zip(samples(rank, start=2, count=3), uninterrupted[2:], strict=True):
            assert_same_examples(resumed, expected)
    first_pass = [sample["frame_id"] for rank in (0, 1) for sample in samples(rank, 0, 2 - rank)]
    assert sorted(first_pass) == ["000000_10", "000001_10", "000002_10"]  # each frame on one process


@pytest.mark.slow  # a training step and an evaluation of the script; its folder-dataset twin stays in the fast loop
def test_the_training_script_trains_from_a_saved_dataset(tmp_path, model, fresh_accelerate_state):
    write_folder(tmp_path / "mine", stems=tuple("abc"), height=64, width=128, density=0.5)
    to_hf_dataset(load_stereo_records("folder", tmp_path / "mine", "all")).save_to_disk(tmp_path / "saved")
    model.save_pretrained(tmp_path / "model")
    load_example("finetune_kitti").main(
        ["--model_name_or_path", str(tmp_path / "model"), "--dataset", "hf", "--data_root", str(tmp_path / "saved"),
         "--val_fraction", "0.34", "--crop_size", "64", "128", "--per_device_train_batch_size", "1", "--max_steps",
         "1", "--num_iterations", "1", "--eval_steps", "1", "--report_to", "none", "--output_dir", str(tmp_path / "run")]
    )  # fmt: skip
    log = [json.loads(line) for line in (tmp_path / "run/train_log.jsonl").read_text().splitlines()]
    assert log[0]["step"] == 1 and set(log[0]["frames"]) <= {"a", "b"} and log[1]["eval"]["num_images"] == 1


def test_the_training_script_refuses_pixels_mixed_with_files_in_one_line(tmp_path, model, fresh_accelerate_state):
    write_folder(tmp_path / "mine", stems=tuple("ab"), height=64, width=128, density=0.5)
    to_hf_dataset(load_stereo_records("folder", tmp_path / "mine", "all")).save_to_disk(tmp_path / "saved")
    model.save_pretrained(tmp_path / "model")
    with pytest.raises(UsageError, match=r"^datasets of pixels \(hf\) and of files cannot be mixed; convert"):
        load_example("finetune_kitti").main(
            ["--model_name_or_path", str(tmp_path / "model"), "--dataset", "hf", "folder", "--data_root",
             str(tmp_path / "saved"), str(tmp_path / "mine"), "--crop_size", "64", "128", "--max_steps", "1",
             "--eval_steps", "0", "--report_to", "none", "--output_dir", str(tmp_path / "run")]
        )  # fmt: skip


@pytest.mark.slow  # a streamed training run and its resumed run, with checkpoints
def test_a_streamed_training_run_resumes_at_the_same_sample(tmp_path, model, fresh_accelerate_state, monkeypatch):
    monkeypatch.setattr(datasets.config, "SLEEP_TIME_ON_THREADS_SHUTDOWN", 0)
    write_folder(tmp_path / "mine", stems=tuple("abcde"), height=64, width=128, density=0.5)
    to_hf_dataset(load_stereo_records("folder", tmp_path / "mine", "all")).to_parquet(tmp_path / "pq/train-0.parquet")
    model.save_pretrained(tmp_path / "model")
    arguments = ["--model_name_or_path", str(tmp_path / "model"), "--dataset", "hf", "--data_root", str(tmp_path / "pq"),
                 "--streaming", "--shuffle_buffer", "3", "--crop_size", "64", "128", "--per_device_train_batch_size",
                 "2", "--max_steps", "2", "--checkpointing_steps", "1", "--num_iterations", "1", "--eval_steps", "0",
                 "--report_to", "none"]  # fmt: skip
    script = load_example("finetune_kitti")
    script.main([*arguments, "--output_dir", str(tmp_path / "whole")])
    shutil.copytree(tmp_path / "whole", tmp_path / "resumed")
    for name in ("checkpoint-2", "final"):
        shutil.rmtree(tmp_path / "resumed" / name)
    script.main([*arguments, "--output_dir", str(tmp_path / "resumed"), "--resume_from_checkpoint", "latest"])

    def log(run: str) -> list[dict]:
        return [json.loads(line) for line in (tmp_path / run / "train_log.jsonl").read_text().splitlines()]

    assert [entry["frames"] for entry in log("resumed")] == [entry["frames"] for entry in log("whole")]
    assert len({frame for entry in log("whole") for frame in entry["frames"]}) == 4  # a 4-frame window of the stream
    whole, resumed = (
        ViTAStereoModel.from_pretrained(tmp_path / run / "final").state_dict() for run in ("whole", "resumed")
    )
    assert all(torch.equal(value, resumed[name]) for name, value in whole.items())
