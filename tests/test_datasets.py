"""Dataset readers (public layouts, the paper's splits), the decoding transform, mixing and bad-file handling."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.helpers.dataset_writers import write_kitti, write_middlebury_scene, write_sceneflow, write_vkitti2
from vitas_hf.data.augmentation import StereoAugmentation
from vitas_hf.data.datasets import (
    StereoSampleError,
    StereoTransform,
    collate_stereo_batch,
    decode_record,
    load_stereo_records,
    mix_datasets,
    split_missing_files,
    with_stereo_transform,
)
from vitas_hf.data.io import read_kitti_disparity


def test_kitti2015_records_and_the_documented_split(tmp_path):
    write_kitti(tmp_path, year=2015, num_frames=11)
    everything = load_stereo_records("kitti2015", tmp_path, split="all")
    evaluation = load_stereo_records("kitti2015", tmp_path, split="eval")
    train = load_stereo_records("kitti2015", tmp_path, split="train")
    assert evaluation["frame_id"] == ["000000_10", "000005_10", "000010_10"]
    assert len(train) == 8 and not set(train["frame_id"]) & set(evaluation["frame_id"])
    record = everything[3]
    assert record["left_path"].endswith("training/image_2/000003_10.png")
    assert record["right_path"].endswith("training/image_3/000003_10.png")
    assert record["disparity_path"].endswith("training/disp_occ_0/000003_10.png")
    assert record["noc_path"].endswith("training/disp_noc_0/000003_10.png")
    assert record["sparse"] and record["dataset"] == "kitti2015"

    sample = decode_record(record)
    disparity, valid = read_kitti_disparity(record["disparity_path"])
    np.testing.assert_array_equal(sample.disparity, np.where(valid, disparity, 0))
    np.testing.assert_array_equal(sample.valid, valid)
    assert sample.noc_valid.sum() < valid.sum() and not (sample.noc_valid & ~valid).any()
    assert sample.left.shape == (96, 160, 3) and sample.left.dtype == np.uint8


def test_kitti_combines_2012_and_2015(tmp_path):
    write_kitti(tmp_path / "2012", year=2012, num_frames=2)
    write_kitti(tmp_path / "2015", year=2015, num_frames=3)
    records = load_stereo_records("kitti", tmp_path, split="all")
    assert records["dataset"] == ["kitti2012"] * 2 + ["kitti2015"] * 3
    assert records[0]["right_path"].endswith("2012/training/colored_1/000000_10.png")
    assert records[0]["noc_path"].endswith("2012/training/disp_noc/000000_10.png")


def test_sceneflow_splits_and_passes(tmp_path):
    write_sceneflow(tmp_path)
    train = load_stereo_records("sceneflow", tmp_path, split="train")
    test = load_stereo_records("sceneflow", tmp_path, split="eval")
    assert train["dataset"] == ["sceneflow/FlyingThings3D", "sceneflow/Driving", "sceneflow/Monkaa"]
    assert test["frame_id"] == ["TEST/B/0001/0006"]
    assert train[0]["left_path"].endswith("FlyingThings3D/frames_finalpass/TRAIN/A/0000/left/0006.png")
    assert train[0]["right_path"].endswith("FlyingThings3D/frames_finalpass/TRAIN/A/0000/right/0006.png")
    assert train[0]["disparity_path"].endswith("FlyingThings3D/disparity/TRAIN/A/0000/left/0006.pfm")
    assert train[0]["noc_path"] is None
    clean = load_stereo_records("sceneflow", tmp_path, split="train", pass_name="cleanpass")
    assert "frames_cleanpass" in clean[0]["left_path"] and clean[0]["disparity_path"] == train[0]["disparity_path"]
    sample = decode_record(train[1])
    assert sample.valid.all() and sample.noc_valid is None


def test_vkitti2_depth_becomes_disparity(tmp_path):
    _, depth_cm = write_vkitti2(tmp_path)
    (record,) = load_stereo_records("vkitti2", tmp_path, split="train")
    assert record["frame_id"] == "Scene01/clone/00007"
    assert record["right_path"].endswith("Scene01/clone/frames/rgb/Camera_1/rgb_00007.jpg")
    assert record["disparity_path"].endswith("Scene01/clone/frames/depth/Camera_0/depth_00007.png")
    sample = decode_record(record)
    expected = 725.0087 * 0.532725 / (np.maximum(depth_cm, 1) / 100)
    assert not sample.valid[0, 0] and sample.disparity[0, 0] == 0  # depth 0: unknown
    np.testing.assert_allclose(sample.disparity[sample.valid], expected[sample.valid], rtol=1e-6)
    with pytest.raises(ValueError, match="no evaluation split"):
        load_stereo_records("vkitti2", tmp_path, split="eval")


def test_middlebury_train_is_without_middeval3_and_eval_is_middeval3(tmp_path):
    write_middlebury_scene(tmp_path / "2014/Adirondack-perfect", "disp0.pfm")
    write_middlebury_scene(tmp_path / "2021/data/artroom1", "disp0.pfm")
    disparity, mask = write_middlebury_scene(tmp_path / "MiddEval3/trainingF/Motorcycle", "disp0GT.pfm")
    write_middlebury_scene(tmp_path / "MiddEval3/trainingH/Motorcycle", "disp0GT.pfm")
    train = load_stereo_records("middlebury", tmp_path, split="train")
    assert train["frame_id"] == ["2014/Adirondack-perfect", "2021/data/artroom1"]
    (record,) = load_stereo_records("middlebury", tmp_path, split="eval")
    assert record["frame_id"] == "MiddEval3/trainingF/Motorcycle" and record["ndisp"] == 64
    assert record["disparity_path"].endswith("disp0GT.pfm") and record["noc_path"].endswith("mask0nocc.png")
    sample = decode_record(record)
    assert not sample.valid[:4].any() and sample.valid[4:].all()  # inf is unknown
    assert np.isfinite(sample.disparity).all()
    np.testing.assert_array_equal(sample.noc_valid, (mask == 255) & sample.valid)
    half = load_stereo_records("middlebury", tmp_path, split="eval", resolution="H")
    assert half["frame_id"] == ["MiddEval3/trainingH/Motorcycle"]


def test_eth3d_ground_truth_in_its_own_folder_and_no_training_split(tmp_path):
    write_middlebury_scene(tmp_path / "two_view_training/delivery_area_1l", "unused.pfm")
    write_middlebury_scene(tmp_path / "two_view_training_gt/delivery_area_1l", "disp0GT.pfm")
    (record,) = load_stereo_records("eth3d", tmp_path, split="eval")
    assert record["disparity_path"].endswith("two_view_training_gt/delivery_area_1l/disp0GT.pfm")
    assert record["noc_path"].endswith("two_view_training_gt/delivery_area_1l/mask0nocc.png")
    assert decode_record(record).valid.any()
    with pytest.raises(ValueError, match="evaluation only"):
        load_stereo_records("eth3d", tmp_path, split="train")


def test_empty_or_unknown_datasets_fail_clearly(tmp_path):
    with pytest.raises(ValueError, match=r"no frames of split 'train' found under .*training/image_2"):
        load_stereo_records("kitti2015", tmp_path)
    with pytest.raises(ValueError, match="unknown dataset 'kitty'"):
        load_stereo_records("kitty", tmp_path)
    with pytest.raises(ValueError, match="is not a folder"):
        load_stereo_records("kitti2015", tmp_path / "absent")


def test_transform_gives_normalised_tensors_and_reproducible_augmentation(tmp_path):
    write_kitti(tmp_path, num_frames=2)
    records = load_stereo_records("kitti2015", tmp_path, split="all")
    plain = records.with_transform(StereoTransform())[0]
    sample = decode_record(records[0])
    assert plain["left"].shape == (3, 96, 160) and plain["left"].dtype == torch.float32
    expected_red = (sample.left[..., 0] / 255.0 - 0.485) / 0.229
    np.testing.assert_allclose(plain["left"][0].numpy(), expected_red, rtol=1e-5, atol=1e-6)
    assert plain["disparity"].dtype == torch.float32 and plain["valid"].dtype == torch.bool
    assert torch.equal(plain["valid"], plain["disparity"] > 0) and plain["noc_valid"] is not None

    transform = StereoTransform(StereoAugmentation(crop_size=(64, 128)), seed=3)
    augmented = with_stereo_transform(records, transform)
    first, again = augmented[1], augmented[1]
    assert first["left"].shape == (3, 64, 128) and first["disparity"].shape == (64, 128)
    assert torch.equal(first["left"], again["left"]) and torch.equal(first["disparity"], again["disparity"])
    transform.set_epoch(1)
    assert not torch.equal(augmented[1]["left"], first["left"])


def test_corrupt_file_is_named_or_skipped_and_counted(tmp_path):
    write_kitti(tmp_path, num_frames=2)
    records = load_stereo_records("kitti2015", tmp_path, split="all")
    corrupt = tmp_path / "training/disp_occ_0/000001_10.png"
    corrupt.write_bytes(b"not a png")
    with pytest.raises(StereoSampleError, match=r"kitti2015 000001_10: .*disp_occ_0/000001_10.png"):
        records.with_transform(StereoTransform())[1]
    skipping = records.with_transform(StereoTransform(skip_bad_samples=True))
    batch = collate_stereo_batch([skipping[0], skipping[1]])
    assert batch["frame_id"] == ["000000_10"] and batch["left"].shape == (1, 3, 96, 160)
    assert len(batch["bad_samples"]) == 1 and "disp_occ_0/000001_10.png" in batch["bad_samples"][0]
    assert collate_stereo_batch([skipping[1]])["left"] is None


def test_missing_files_are_listed_by_name(tmp_path):
    write_kitti(tmp_path, num_frames=3)
    (tmp_path / "training/image_3/000002_10.png").unlink()
    kept, missing = split_missing_files(load_stereo_records("kitti2015", tmp_path, split="all"))
    assert kept["frame_id"] == ["000000_10", "000001_10"]
    assert len(missing) == 1 and missing[0].startswith("kitti2015 000002_10: missing file")
    assert missing[0].endswith("training/image_3/000002_10.png")


def test_mixing_by_weight_and_by_concatenation(tmp_path):
    write_kitti(tmp_path / "a", num_frames=2)
    write_kitti(tmp_path / "b", num_frames=8)
    small = load_stereo_records("kitti2015", tmp_path / "a", split="all")
    large = load_stereo_records("kitti2015", tmp_path / "b", split="all")
    assert len(mix_datasets([small, large])) == 10
    mixed = mix_datasets([small, large], weights=[1, 1], seed=0)
    from_small = sum(path.startswith(str(tmp_path / "a")) for path in mixed["left_path"])
    assert from_small > len(small) and set(large["left_path"]) <= set(mixed["left_path"])  # the small one repeats
    assert mixed["left_path"] == mix_datasets([small, large], weights=[1, 1], seed=0)["left_path"]
    with pytest.raises(ValueError, match="one positive weight per dataset"):
        mix_datasets([small, large], weights=[1])
