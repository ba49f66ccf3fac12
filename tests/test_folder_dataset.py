"""`--dataset folder`: a dataset of one's own (`left/`, `right/`, `disparity/`, `valid/`, `split.json`), its formats, its
splits and its bad samples; the training script trains on it and the evaluation script evaluates it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import load_script
from tests.helpers.dataset_writers import write_folder, write_image
from vitas_hf.cli import UsageError
from vitas_hf.data.datasets import (
    decode_record,
    load_stereo_records,
    split_mismatched_files,
    split_missing_files,
)
from vitas_hf.data.io import DisparityFileError, read_float_disparity

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
pytestmark = pytest.mark.usefixtures("one_thread")


def load_example(name: str):
    return load_script(EXAMPLES / f"{name}.py")


@pytest.mark.parametrize(
    ("suffix", "scale", "tolerance"), [(".pfm", 256, 0), (".npy", 256, 0), (".png", 100, 0.5 / 100 + 1e-5)]
)
def test_each_disparity_format_decodes_to_the_map_written(tmp_path, suffix, scale, tolerance):
    written = write_folder(tmp_path, disparity_suffix=suffix, disparity_scale=scale, density=0.3)
    records = load_stereo_records("folder", tmp_path, "all", disparity_scale=scale)
    assert records["frame_id"] == ["a", "b", "c", "d"] and set(records["dataset"]) == {"folder"}
    for record in records:
        sample = decode_record(record)
        expected = written[record["frame_id"]]
        np.testing.assert_array_equal(sample.valid, expected > 0)  # 0 = unknown
        np.testing.assert_allclose(sample.disparity, expected, atol=tolerance, rtol=0)
        assert sample.sparse  # 30% known: moved point by point by the augmentation, as KITTI's
        assert sample.left.shape == (32, 48, 3)


def test_valid_masks_and_infinite_values_mark_unknown_ground_truth(tmp_path):
    written = write_folder(tmp_path, stems=("x",), valid_masks=True)
    disparity = written["x"].copy()
    disparity[0, :] = np.inf
    np.save(tmp_path / "disparity/x.npy", disparity)
    (tmp_path / "disparity/x.pfm").unlink()
    sample = decode_record(load_stereo_records("folder", tmp_path, "all")[0])
    expected = np.ones_like(sample.valid)
    expected[:, ::4] = expected[0] = False  # the mask's unknown columns, and the infinite row
    np.testing.assert_array_equal(sample.valid, expected)
    assert (sample.disparity[~expected] == 0).all() and not sample.sparse  # 72% known: dense


def test_exr_disparity_is_read_by_opencv_or_refused_with_what_to_do(tmp_path):
    path = tmp_path / "d.exr"
    path.write_bytes(b"v/1\x01 not an OpenEXR file")
    with pytest.raises(DisparityFileError, match=r"d\.exr: OpenCV cannot decode it .*OPENCV_IO_ENABLE_OPENEXR"):
        read_float_disparity(path)


def test_splits_from_split_json_or_every_nth_stem(tmp_path):
    stems = tuple(f"{index:02d}" for index in range(10))
    write_folder(tmp_path, stems=stems, height=8, width=8)
    held_out = list(load_stereo_records("folder", tmp_path, "eval", val_fraction=0.2)["frame_id"])
    train = list(load_stereo_records("folder", tmp_path, "train", val_fraction=0.2)["frame_id"])
    assert held_out == ["04", "09"] and sorted(train + held_out) == list(stems)
    with pytest.raises(ValueError, match="no split.json and no val_fraction"):
        load_stereo_records("folder", tmp_path, "eval")
    assert len(load_stereo_records("folder", tmp_path, "train")) == 10  # no split asked for: everything trains

    (tmp_path / "split.json").write_text(json.dumps({"train": ["00", "01"], "eval": ["02", "absent"]}))
    assert load_stereo_records("folder", tmp_path, "train")["frame_id"] == ["00", "01"]
    kept, missing = split_missing_files(load_stereo_records("folder", tmp_path, "eval"))
    assert kept["frame_id"] == ["02"] and missing == [f"folder absent: missing file {tmp_path / 'left/absent.png'}"]
    with pytest.raises(ValueError, match="split.json fixes the split"):
        load_stereo_records("folder", tmp_path, "eval", val_fraction=0.5)


def test_bad_samples_are_named(tmp_path):
    write_folder(tmp_path, stems=("good", "no_right", "no_disparity", "smaller", "unreadable"))
    (tmp_path / "right/no_right.png").unlink()
    (tmp_path / "disparity/no_disparity.pfm").unlink()
    write_image(tmp_path / "right/smaller.png", np.zeros((16, 48, 3), np.uint8))
    (tmp_path / "left/unreadable.png").write_bytes(b"not a png")
    records, missing = split_missing_files(load_stereo_records("folder", tmp_path, "all"))
    assert sorted(missing) == [
        f"folder no_disparity: missing file {tmp_path / 'disparity/no_disparity.{pfm,png,npy,exr}'}",
        f"folder no_right: missing file {tmp_path / 'right/no_right.png'}",
    ]
    records, mismatched = split_mismatched_files(records)
    assert records["frame_id"] == ["good"] and len(mismatched) == 2
    smaller, unreadable = sorted(mismatched)
    assert smaller.startswith("folder smaller: sizes differ: left 32x48") and "right 16x48" in smaller
    assert unreadable.startswith("folder unreadable: ") and "left/unreadable.png: not a readable image" in unreadable


def test_training_two_steps_and_evaluating_a_folder_dataset(tmp_path, model, fresh_accelerate_state):
    model.save_pretrained(tmp_path / "model")
    write_folder(tmp_path / "data", stems=tuple("abcde"), height=64, width=128, density=0.5, disparity_suffix=".png")
    arguments = [
        "--model_name_or_path", str(tmp_path / "model"), "--dataset", "folder", "--data_root", str(tmp_path / "data"),
        "--val_fraction", "0.4", "--crop_size", "64", "128", "--per_device_train_batch_size", "1", "--max_steps", "2",
        "--num_iterations", "1", "--eval_steps", "0", "--report_to", "none",
    ]  # fmt: skip
    write_image(tmp_path / "data/right/b.png", np.zeros((32, 128, 3), np.uint8))
    with pytest.raises(UsageError, match=r"1 bad training sample\(s\): folder b: sizes differ"):
        load_example("finetune_kitti").main([*arguments, "--output_dir", str(tmp_path / "refused")])
    assert not (tmp_path / "refused").exists()  # stopped before anything was written

    load_example("finetune_kitti").main([*arguments, "--output_dir", str(tmp_path / "run"), "--skip_bad_samples"])
    log = [json.loads(line) for line in (tmp_path / "run/train_log.jsonl").read_text().splitlines()]
    assert [entry["step"] for entry in log] == [1, 2] and all(np.isfinite(entry["loss"]) for entry in log)
    assert {frame for entry in log for frame in entry["frames"]} <= {"a", "d"}  # b skipped, c and e held out

    results = load_example("evaluate").main(
        ["--model_name_or_path", str(tmp_path / "run/final"), "--dataset", "folder", "--data_root",
         str(tmp_path / "data"), "--val_fraction", "0.4", "--output_dir", str(tmp_path / "eval")]
    )  # fmt: skip
    assert results["num_images"] == 2 and np.isfinite(results["epe_all"])  # c and e: every 1/0.4-th stem
    per_image = [json.loads(line) for line in (tmp_path / "eval/per_image.jsonl").read_text().splitlines()]
    assert [row["frame_id"] for row in per_image] == ["c", "e"]
