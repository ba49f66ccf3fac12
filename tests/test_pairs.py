"""Pairing image files: one set of image suffixes for `vitas-hf predict`'s folders and the folder dataset."""

from __future__ import annotations

from vitas_hf.data.datasets import load_stereo_records
from vitas_hf.pairs import pair_folders


def test_predict_folders_and_the_folder_dataset_take_the_same_image_files(tmp_path):
    names = ["a.png", "b.PGM", "c.webp", "d.jpeg", "e.txt", "f.npy"]
    for view in ("left", "right", "disparity"):
        (tmp_path / view).mkdir()
        for name in names:
            (tmp_path / view / name).write_bytes(b"")
    paired = [pair.name for pair in pair_folders(tmp_path / "left", tmp_path / "right")]
    records = load_stereo_records("folder", tmp_path, split="all")
    assert paired == ["a", "b", "c", "d"]
    assert sorted(records["frame_id"]) == paired
