"""
From a dataset record (see [`~vitas_hf.data.layouts`]) to model tensors: decoding its files
([`decode_record`]), the training augmentation and the image processor's normalisation ([`StereoTransform`], a
`Dataset.set_transform` / `with_transform` transform), and batching ([`collate_stereo_batch`]).
"""

from __future__ import annotations

from typing import Any

import datasets
import numpy as np
import torch
from PIL import Image

from ..disparity import depth_to_disparity, valid_disparity_mask
from ..errors import StereoSampleError
from ..image_processing_vitastereo import ViTAStereoImageProcessor
from .augmentation import StereoAugmentation, StereoSample
from .io import (
    KITTI_DISPARITY_SCALE,
    DisparityFileError,
    ImageFileError,
    read_float_disparity,
    read_image,
    read_kitti_disparity,
)
from .synthetic import render_synthetic_record

TENSOR_KEYS = ("left", "right", "disparity", "valid", "noc_valid")
VKITTI2_FOCAL_LENGTH = 725.0087  # pixels
VKITTI2_BASELINE = 0.532725  # metres
SPARSE_DENSITY = 0.5
"""A record whose `sparse` is None (a folder of one's own) is sparse where fewer pixels than this are known."""


def _read_disparity(path: str, file_format: str, scale: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """
    (disparity float32 (H, W), valid bool (H, W)); non-finite and non-positive values are invalid. `scale`: the
    factor of a `"png16"` file (disparity x scale).
    """
    if file_format == "kitti_png":
        disparity, valid = read_kitti_disparity(path)
    elif file_format == "png16":
        disparity, valid = read_kitti_disparity(path, scale)
    elif file_format in ("pfm", "npy", "exr"):
        disparity, valid = read_float_disparity(path)
    elif file_format == "vkitti2_depth":
        # The depth PNG holds centimetres in 16 bits, which read_kitti_disparity returns divided by 256.
        scaled_depth, valid = read_kitti_disparity(path)
        depth = scaled_depth.astype(np.float64) * KITTI_DISPARITY_SCALE / 100.0
        disparity = depth_to_disparity(depth, VKITTI2_FOCAL_LENGTH, VKITTI2_BASELINE)
    else:
        raise ValueError(f"unknown disparity format {file_format!r}")
    return np.where(valid, disparity, 0).astype(np.float32), valid


def _record_disparity(record: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """A record's ground truth and where it is known: its disparity file, and its validity mask where it has one."""
    disparity, valid = _read_disparity(
        record["disparity_path"], record["disparity_format"], record.get("disparity_scale")
    )
    if record.get("valid_path") is not None:
        mask = read_image(record["valid_path"])[..., 0] > 0
        if mask.shape != valid.shape:
            raise DisparityFileError(
                f"{record['valid_path']}: mask is {mask.shape[0]}x{mask.shape[1]} but the disparity "
                f"{disparity.shape[0]}x{disparity.shape[1]}"
            )
        valid &= mask
        disparity = np.where(valid, disparity, 0).astype(np.float32)
    return disparity, valid


def _rgb(image: Image.Image | np.ndarray) -> np.ndarray:
    array = np.asarray(image.convert("RGB") if isinstance(image, Image.Image) else image)
    return np.repeat(array[..., None], 3, axis=2) if array.ndim == 2 else array[..., :3]


def _pixel_disparity(record: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    disparity = np.asarray(record["disparity"], dtype=np.float32)
    valid = valid_disparity_mask(disparity)
    return np.where(valid, disparity, 0).astype(np.float32), valid


def _decode_pixel_record(record: dict[str, Any]) -> StereoSample:
    """A row of [`~vitas_hf.data.hf_datasets.to_hf_dataset`] (views as PIL images, disparity as rows of floats)."""
    left, right = _rgb(record["left"]), _rgb(record["right"])
    disparity, valid = _pixel_disparity(record)
    noc_valid = None if record.get("noc_mask") is None else (_rgb(record["noc_mask"])[..., 0] == 255) & valid
    shapes = {"left": left.shape[:2], "right": right.shape[:2], "disparity": disparity.shape}
    if noc_valid is not None:
        shapes["noc mask"] = noc_valid.shape
    if len(set(shapes.values())) > 1:
        raise StereoSampleError(f"{record['dataset']} {record['frame_id']}: sizes differ {shapes}")
    return StereoSample(left, right, disparity, valid, noc_valid, sparse=bool(record["sparse"]))


def decode_record(record: dict[str, Any]) -> StereoSample:
    """
    Reads one record's files.

    Raises:
        StereoSampleError: a file is missing or corrupt, or the files disagree in size; names the frame and file.
    """
    if "disparity" in record:
        return _decode_pixel_record(record)
    if record["disparity_format"] == "synthetic":
        scene = render_synthetic_record(record["synthetic_scene"])
        return StereoSample(scene.left, scene.right, scene.disparity, scene.valid, scene.noc_valid)
    try:
        left, right = read_image(record["left_path"]), read_image(record["right_path"])
        disparity, valid = _record_disparity(record)
        noc_valid = None
        if record["noc_format"] == "kitti_png":
            noc_valid = read_kitti_disparity(record["noc_path"])[1] & valid
        elif record["noc_format"] == "mask_png":
            noc_valid = (read_image(record["noc_path"])[..., 0] == 255) & valid
    except (ImageFileError, DisparityFileError) as error:
        raise StereoSampleError(f"{record['dataset']} {record['frame_id']}: {error}") from error
    shapes = {"left": left.shape[:2], "right": right.shape[:2], "disparity": disparity.shape}
    if noc_valid is not None:
        shapes["noc mask"] = noc_valid.shape
    if len(set(shapes.values())) > 1:
        raise StereoSampleError(f"{record['dataset']} {record['frame_id']}: file sizes differ {shapes}")
    sparse = record["sparse"] if record["sparse"] is not None else valid.mean() < SPARSE_DENSITY
    return StereoSample(left, right, disparity, valid, noc_valid, sparse=bool(sparse))


def has_valid_ground_truth(record: dict[str, Any], max_disparity: float | None) -> bool:
    """
    Whether a record's ground truth has a valid pixel (finite, `0 < gt < max_disparity`; None: no upper bound),
    reading its disparity file only. Rendered synthetic scenes have ground truth everywhere.

    Raises:
        StereoSampleError: the disparity file is missing or corrupt; names the frame and the file.
    """
    if "disparity" in record:
        disparity, valid = _pixel_disparity(record)
    elif record["disparity_format"] == "synthetic":
        return True
    else:
        disparity, valid = _record_ground_truth(record)
    return bool((valid & valid_disparity_mask(disparity, max_disparity)).any())


def _record_ground_truth(record: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    try:
        return _record_disparity(record)
    except (ImageFileError, DisparityFileError) as error:
        raise StereoSampleError(f"{record['dataset']} {record['frame_id']}: {error}") from error


class StereoTransform:
    """
    Decodes a batch of records into model tensors, for `Dataset.set_transform` / `with_transform`.

    Each example becomes `left`, `right` ((3, H, W) float32, normalised by the image processor exactly as the
    pipeline's inputs are, unpadded: [`~vitas_hf.ViTAStereoImageProcessor.pad`] pads batches), `disparity` ((H, W) float32,
    0 = unknown), `valid` ((H, W) bool), `noc_valid` ((H, W) bool, or None where the dataset has no mask), with
    `dataset`, `frame_id` and `error` (None, or what was wrong with a bad sample when `skip_bad_samples`).

    With an augmentation, example `index` of epoch `epoch` draws from `numpy.random.default_rng((seed, epoch,
    index))`, so a sample is augmented the same way on any process, in any order and after a resume. The records
    need an `index` column for it ([`with_stereo_transform`] adds one).

    Args:
        augmentation: the training augmentation, or None (evaluation) to keep samples as they are.
        seed: the augmentation seed.
        skip_bad_samples: turn a bad sample into an `error` message instead of raising [`StereoSampleError`].
        image_processor: rescales and normalises the views (its resize and padding are not applied); by default a
            [`~vitas_hf.ViTAStereoImageProcessor`] with the ImageNet mean and std, as the model expects.
    """

    def __init__(
        self,
        augmentation: StereoAugmentation | None = None,
        seed: int = 0,
        skip_bad_samples: bool = False,
        image_processor: ViTAStereoImageProcessor | None = None,
    ):
        self.augmentation = augmentation
        self.seed = seed
        self.skip_bad_samples = skip_bad_samples
        self.image_processor = image_processor or ViTAStereoImageProcessor()
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __call__(self, batch: dict[str, list]) -> dict[str, list]:
        records = [dict(zip(batch, values, strict=True)) for values in zip(*batch.values(), strict=True)]
        examples = [self.example(record) for record in records]
        return {key: [example[key] for example in examples] for key in examples[0]}

    def example(self, record: dict[str, Any]) -> dict[str, Any]:
        example = {"dataset": record["dataset"], "frame_id": record["frame_id"], "error": None}
        try:
            sample = decode_record(record)
            if self.augmentation is not None:
                if "index" not in record:
                    raise ValueError("augmented records need an 'index' column (see with_stereo_transform)")
                rng = np.random.default_rng((self.seed, self.epoch, record["index"]))
                sample = self.augmentation(sample, rng)
        except StereoSampleError as error:
            if not self.skip_bad_samples:
                raise
            return {**example, **dict.fromkeys(TENSOR_KEYS), "error": str(error)}
        # Samples are uint8 or (augmented) float32 in [0, 255]; 1/255 maps both to the values uint8 gives.
        views = self.image_processor(
            sample.left, sample.right, rescale_factor=1 / 255, do_resize=False, do_pad=False, return_tensors="pt"
        )
        return {
            **example,
            "left": views["pixel_values_left"][0],
            "right": views["pixel_values_right"][0],
            "disparity": torch.from_numpy(np.where(sample.valid, sample.disparity, 0).astype(np.float32)),
            "valid": torch.from_numpy(sample.valid.copy()),
            "noc_valid": None if sample.noc_valid is None else torch.from_numpy(sample.noc_valid.copy()),
        }


def with_stereo_transform(records: datasets.Dataset, transform: StereoTransform) -> datasets.Dataset:
    """The records with an `index` column (0..n-1, the augmentation's per-example key) and `transform` set."""
    if "index" not in records.column_names:
        records = records.add_column("index", list(range(len(records))))
    return records.with_transform(transform)


def collate_stereo_batch(examples: list[dict[str, Any]]) -> dict[str, Any]:
    """
    Stacks transformed examples into a batch: `left`, `right` (B, 3, H, W), `disparity` (B, H, W), `valid` and
    `noc_valid` (B, H, W) bool (`noc_valid` is None unless every example has one), `dataset` and `frame_id` lists.
    Bad examples (with an `error`) are left out and listed in `bad_samples`; if none is left, the tensors are None.
    """
    good = [example for example in examples if example["error"] is None]
    batch: dict[str, Any] = {
        "dataset": [example["dataset"] for example in good],
        "frame_id": [example["frame_id"] for example in good],
        "bad_samples": [example["error"] for example in examples if example["error"] is not None],
    }
    for key in TENSOR_KEYS:
        values = [example[key] for example in good]
        batch[key] = torch.stack(values) if values and all(v is not None for v in values) else None
    return batch


__all__ = [
    "TENSOR_KEYS",
    "StereoSampleError",
    "StereoTransform",
    "collate_stereo_batch",
    "decode_record",
    "has_valid_ground_truth",
    "with_stereo_transform",
]
