"""
The inputs the documentation's blocks need, by the names their `docs-test` markers give (`fixtures: ...`): each
writes tiny files into the block's folder and returns the `{placeholders}` the marker's substitutions may use.
Every block also finds the repository's `examples/`, `benchmarks/` and `scripts/` in its folder ([`workspace`]).
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from tests.helpers import official_fixture, tiny_model, write_lightning_checkpoint
from tests.helpers.dataset_writers import write_folder, write_kitti, write_pair
from tests.helpers.docs import REPOSITORY

__all__ = ["FIXTURES", "LINKED", "prepare", "workspace", "write_opencv_calibration"]

HEIGHT, WIDTH = 96, 160
"""The size of the fixtures' image pairs: small, and not a multiple of 64, as users' pairs are not."""

LINKED = ("examples", "benchmarks", "scripts")
"""The repository folders every block finds in its own folder (linked, read as written in the docs)."""


def workspace(folder: Path) -> Path:
    """`folder` with the repository's [`LINKED`] folders linked into it, for a block to run in."""
    for name in LINKED:
        (folder / name).symlink_to(REPOSITORY / name, target_is_directory=True)
    return folder


def _tiny_model(folder: Path) -> dict[str, str]:
    """The tiny random-init model (`tests.helpers.tiny_model`) with its image processor, in `tiny_model/`."""
    from vitas_hf import ViTAStereoImageProcessor

    tiny_model(seed=0).save_pretrained(folder / "tiny_model")
    ViTAStereoImageProcessor().save_pretrained(folder / "tiny_model")
    return {"tiny_model": "tiny_model"}


def _fine_tuned_tiny_model(folder: Path) -> dict[str, str]:
    """Another tiny model of the same architecture (seed 1), as a fine-tuned run's `fine_tuned/`."""
    tiny_model(seed=1).save_pretrained(folder / "fine_tuned")
    return {"fine_tuned_tiny_model": "fine_tuned"}


def _pair(folder: Path) -> dict[str, str]:
    """`left.png` / `right.png`, and two more pairs `a_left.png` ... `b_right.png` (96 x 160)."""
    rng = np.random.default_rng(0)
    for prefix in ("", "a_", "b_"):
        write_pair(folder / f"{prefix}left.png", folder / f"{prefix}right.png", HEIGHT, WIDTH, rng)
    return {}


def _stereo_folders(folder: Path) -> dict[str, str]:
    """Two pairs as `data/left/<stem>.png` + `data/right/<stem>.png`, and as `data/<stem>_L.png` + `_R.png`."""
    rng = np.random.default_rng(1)
    for stem in ("a", "b"):
        write_pair(folder / f"data/left/{stem}.png", folder / f"data/right/{stem}.png", HEIGHT, WIDTH, rng)
        write_pair(folder / f"data/{stem}_L.png", folder / f"data/{stem}_R.png", HEIGHT, WIDTH, rng)
    return {}


def _kitti2015_testing(folder: Path) -> dict[str, str]:
    """Two frames of a KITTI 2015 test folder, `kitti2015/testing/image_2/`, `image_3/`."""
    rng = np.random.default_rng(2)
    testing = folder / "kitti2015" / "testing"
    for frame in range(2):
        name = f"{frame:06d}_10.png"
        write_pair(testing / "image_2" / name, testing / "image_3" / name, HEIGHT, WIDTH, rng)
    return {"kitti2015_testing": "kitti2015/testing"}


def _kitti(folder: Path) -> dict[str, str]:
    """A KITTI root (`kitti/2015/training/...`) of 2 frames: 000000 is KITTI Eval, 000001 KITTI Train."""
    write_kitti(folder / "kitti" / "2015", num_frames=2, height=HEIGHT, width=WIDTH)
    return {"kitti": "kitti"}


def _folder_dataset(folder: Path) -> dict[str, str]:
    """A dataset of one's own, `mine/` (`left/`, `right/`, `disparity/`; 10 stems: `--val_fraction 0.1` holds out 1)."""
    write_folder(folder / "mine", stems=tuple("abcdefghij"), height=HEIGHT, width=WIDTH)
    return {"folder_dataset": "mine"}


def _hf_dataset(folder: Path) -> dict[str, str]:
    """[`_folder_dataset`]'s pairs as a `save_to_disk` Hugging Face dataset, `mine_hf/`."""
    from vitas_hf.data import to_hf_dataset
    from vitas_hf.data.datasets import load_stereo_records

    _folder_dataset(folder)
    to_hf_dataset(load_stereo_records("folder", str(folder / "mine"), "all")).save_to_disk(folder / "mine_hf")
    return {"hf_dataset": "mine_hf"}


def _released_checkpoint(folder: Path) -> dict[str, str]:
    """The parity fixture's weights as a released Lightning checkpoint, `ViTAS_IGEV_tiny.ckpt` (a pickle)."""
    write_lightning_checkpoint(official_fixture()[1], folder / "ViTAS_IGEV_tiny.ckpt")
    return {"released_checkpoint": "ViTAS_IGEV_tiny.ckpt"}


def _stereo_rig(folder: Path) -> dict[str, str]:
    """
    An unrectified rig: `stereo.yaml` (OpenCV, T in mm, cameras turned by about 1 degree) and a pair of its views as
    `raw/left/a.png` + `raw/right/a.png` and as `raw/a_L.png` + `raw/a_R.png`.
    """
    matrix = np.array([[150.0, 0, WIDTH / 2], [0, 150.0, HEIGHT / 2], [0, 0, 1]])
    storage = cv2.FileStorage(str(folder / "stereo.yaml"), cv2.FILE_STORAGE_WRITE)
    for key, value in (("K1", matrix), ("D1", np.zeros((1, 5))), ("K2", matrix), ("D2", np.zeros((1, 5)))):
        storage.write(key, value)
    storage.write("R", cv2.Rodrigues(np.array([0.0, 0.02, 0.0]))[0])
    storage.write("T", np.array([[-60.0], [0.0], [0.0]]))
    storage.write("image_size", np.array([[WIDTH, HEIGHT]], dtype=np.float64))
    storage.release()
    rng = np.random.default_rng(3)
    write_pair(folder / "raw/left/a.png", folder / "raw/right/a.png", HEIGHT, WIDTH, rng)
    for side in ("left", "right"):
        shutil.copy(folder / f"raw/{side}/a.png", folder / f"raw/a_{side[0].upper()}.png")
    return {}


def _write_video(path: Path, frames: list[np.ndarray]) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 5, frames[0].shape[1::-1])
    for frame in frames:
        writer.write(frame)
    writer.release()


def _videos(folder: Path) -> dict[str, str]:
    """`left.mp4` and `right.mp4` (2 frames, 96 x 160) and `rig.mp4`, the two side by side."""
    rng = np.random.default_rng(4)
    lefts = [rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8) for _ in range(2)]
    rights = [np.roll(frame, -4, axis=1) for frame in lefts]
    _write_video(folder / "left.mp4", lefts)
    _write_video(folder / "right.mp4", rights)
    _write_video(folder / "rig.mp4", [np.concatenate(views, axis=1) for views in zip(lefts, rights, strict=True)])
    return {}


def _bad_inputs(folder: Path) -> dict[str, str]:
    """
    The bad inputs of docs/troubleshooting.md's table: checkpoints that are not (random bytes, a text file, an empty
    file, a damaged pickle, a cut zip and pickle, random `.safetensors`, a Lightning file with Python objects), a model
    folder with cut weights, a BERT folder, an existing export, an empty calibration file and Motorcycle's `calib.txt`,
    a 300 x 400 pair, a folder with an unreadable view.
    """
    import argparse

    import torch
    from transformers import BertConfig, BertModel

    rng = np.random.default_rng(5)
    noise = rng.integers(0, 256, 4096, dtype=np.uint8).tobytes()
    (folder / "random.bin").write_bytes(noise)
    (folder / "notes.txt").write_text("not a checkpoint\n")
    (folder / "empty.pth").write_bytes(b"")
    (folder / "damaged.pth").write_bytes(b"\x80\x02%" + noise)  # a pickle's protocol opcode, then no opcode
    (folder / "random.safetensors").write_bytes(noise)
    weights = {"weight": torch.arange(4096.0)}
    torch.save(weights, folder / "zip.pth")
    (folder / "short_zip.pth").write_bytes((folder / "zip.pth").read_bytes()[:300])
    torch.save(weights, folder / "pickle.pth", _use_new_zipfile_serialization=False)
    (folder / "short_pickle.pth").write_bytes((folder / "pickle.pth").read_bytes()[:300])
    torch.save({"state_dict": weights, "hyper_parameters": argparse.Namespace(lr=1e-4)}, folder / "lightning.ckpt")
    _tiny_model(folder)
    shutil.copytree(folder / "tiny_model", folder / "truncated")
    weights_file = folder / "truncated" / "model.safetensors"
    weights_file.write_bytes(weights_file.read_bytes()[:100])
    BertModel(
        BertConfig(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64)
    ).save_pretrained(folder / "bert")
    (folder / "existing.onnx").write_bytes(b"")
    (folder / "empty.yaml").write_bytes(b"")
    shutil.copy(REPOSITORY / "examples/data/motorcycle/calib.txt", folder / "calib.txt")
    write_pair(folder / "large_left.png", folder / "large_right.png", 300, 400, rng)
    write_pair(folder / "unreadable/left/a.png", folder / "unreadable/right/a.png", HEIGHT, WIDTH, rng)
    write_pair(folder / "unreadable/left/b.png", folder / "unreadable/right/b.png", HEIGHT, WIDTH, rng)
    (folder / "unreadable/right/b.png").write_bytes(b"not a png")
    return {"tiny_model": "tiny_model"}


def write_opencv_calibration(path: str | Path, unit: str | None = "mm", **entries) -> Path:
    """An OpenCV `stereoCalibrate` file of a side-by-side rig 60 mm wide; `entries` replace its keys (None: left out)."""
    matrix = np.array([[500.0, 0, 80], [0, 500.0, 48], [0, 0, 1]])
    values = {"K1": matrix, "D1": np.zeros(5), "K2": matrix, "D2": np.zeros(5), "R": np.eye(3)}
    values |= {"T": np.array([[-60.0], [0], [0]]), **entries}
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key, value in values.items():
        if value is not None:
            storage.write(key, value)
    if unit:
        storage.write("baseline_unit", unit)
    storage.release()
    return Path(path)


def _camera_inputs(folder: Path) -> dict[str, str]:
    """
    The bad inputs of docs/camera.md's table: a 48 x 32 pair (`small_left.png`), Motorcycle's `calib.txt`, videos of
    120 and 118 frames (`left.mp4`, `right.mp4`), a file that is no video (`clip.mp4`), an existing `out/im0.ply`;
    the producers write the calibration files ([`write_opencv_calibration`]).
    """
    rng = np.random.default_rng(6)
    write_pair(folder / "small_left.png", folder / "small_right.png", 32, 48, rng)
    frame = rng.integers(0, 256, (32, 48, 3), dtype=np.uint8)
    _write_video(folder / "left.mp4", [frame] * 120)
    _write_video(folder / "right.mp4", [frame] * 118)
    shutil.copy(REPOSITORY / "examples/data/motorcycle/calib.txt", folder / "calib.txt")
    (folder / "clip.mp4").write_bytes(b"not a video")
    (folder / "out").mkdir()
    (folder / "out" / "im0.ply").write_bytes(b"ply\n")
    return {}


FIXTURES: dict[str, Callable[[Path], dict[str, str]]] = {
    "tiny_model": _tiny_model,
    "fine_tuned_tiny_model": _fine_tuned_tiny_model,
    "pair": _pair,
    "stereo_folders": _stereo_folders,
    "kitti2015_testing": _kitti2015_testing,
    "kitti": _kitti,
    "folder_dataset": _folder_dataset,
    "hf_dataset": _hf_dataset,
    "released_checkpoint": _released_checkpoint,
    "stereo_rig": _stereo_rig,
    "videos": _videos,
    "bad_inputs": _bad_inputs,
    "camera_inputs": _camera_inputs,
}
"""Each fixture a marker may name, with the function that writes it into a folder and returns its placeholders."""


def prepare(folder: Path, names: list[str], where: str) -> dict[str, str]:
    """Writes the fixtures `names` into `folder` (made a [`workspace`]); returns their placeholders together."""
    workspace(folder)
    placeholders = {}
    for name in names:
        if name not in FIXTURES:
            raise AssertionError(f"{where}: unknown docs-test fixture {name!r} (known: {', '.join(FIXTURES)})")
        placeholders.update(FIXTURES[name](folder))
    return placeholders
