"""
Samples without a valid ground-truth pixel (finite, `0 < disparity < max_disparity`, by
[`~vitas_hf.disparity.valid_disparity_mask`]; e.g. an all-zero KITTI PNG, or a training crop of sparse LiDAR ground
truth that holds no point) hold nothing to learn from or to measure. The training loop leaves them out at two
places, both here: the records at start ([`records_with_ground_truth`]) and the samples of each batch
([`drop_samples_without_ground_truth`], warned about once per dataset by [`CropWarnings`]).
"""

from __future__ import annotations

from typing import Any

import datasets
from accelerate import Accelerator
from accelerate.logging import get_logger
from accelerate.utils import gather_object

from .data.transforms import TENSOR_KEYS, StereoSampleError, has_valid_ground_truth
from .disparity import valid_disparity_mask

logger = get_logger(__name__)


def records_with_ground_truth(
    records: datasets.Dataset, max_disparity: float, use: str, accelerator: Accelerator
) -> tuple[datasets.Dataset, int]:
    """
    The records whose ground truth has a valid pixel below `max_disparity`, and how many were left out of `use`
    ("training", "evaluation"; warned about once per dataset). Each process reads the disparity files of its share
    of the records. A corrupt file is kept here for the transform to report (or skip, with --skip_bad_samples).
    """

    def is_empty(index: int) -> bool:
        try:
            return not has_valid_ground_truth(records[index], max_disparity)
        except StereoSampleError:
            return False

    # rendered scenes have ground truth everywhere: only the other records are read (200,000 synthetic records
    # took 8 s of row reads at every start)
    formats = (
        records.select_columns(["disparity_format"]).to_dict()["disparity_format"]  # one read, not one per row
        if "disparity_format" in records.column_names
        else [None] * len(records)
    )
    shard = range(accelerator.process_index, len(records), accelerator.num_processes)
    empty = set(gather_object([index for index in shard if formats[index] != "synthetic" and is_empty(index)]))
    if not empty:
        return records, 0
    names, frame_ids = records["dataset"], records["frame_id"]
    for name in sorted({names[index] for index in empty}):
        left_out = sorted(frame_ids[index] for index in empty if names[index] == name)
        logger.warning(
            f"{name}: {len(left_out)} of {names.count(name)} samples have no valid ground-truth pixel "
            f"(0 < disparity < {max_disparity}); left out of {use}, e.g. {', '.join(left_out[:3])}",
            main_process_only=True,
        )
    return records.filter(lambda _, index: index not in empty, with_indices=True), len(empty)


def drop_samples_without_ground_truth(
    batch: dict[str, Any], max_disparity: float
) -> tuple[dict[str, Any], list[tuple[str, str]]]:
    """
    A collated batch without its samples that have no valid ground-truth pixel (finite, `0 < gt < max_disparity` and
    in `valid`; e.g. a training crop of sparse LiDAR ground truth that holds no point), which carry nothing to learn
    from. Returns the batch (its tensors None if no sample is left, as
    [`~vitas_hf.data.datasets.collate_stereo_batch`] leaves them) and the `(dataset, frame_id)` of each sample dropped.
    """
    if batch["left"] is None:
        return batch, []
    keep = (valid_disparity_mask(batch["disparity"], max_disparity) & batch["valid"]).flatten(1).any(dim=1)
    if keep.all():
        return batch, []
    kept = dict(batch)
    for key in ("dataset", "frame_id"):
        kept[key] = [value for value, use in zip(batch[key], keep.tolist(), strict=True) if use]
    for key in TENSOR_KEYS:
        kept[key] = batch[key][keep] if batch[key] is not None and keep.any() else None
    samples = zip(batch["dataset"], batch["frame_id"], strict=True)
    return kept, [sample for sample, use in zip(samples, keep.tolist(), strict=True) if not use]


class CropWarnings:
    """Warns about the first training crop without valid ground truth of each dataset; later ones only count."""

    def __init__(self):
        self.warned: set[str] = set()

    def __call__(self, no_ground_truth: list[tuple[str, str]]) -> None:
        for name, frame_id in no_ground_truth:
            if name not in self.warned:
                self.warned.add(name)
                logger.warning(
                    f"{name} {frame_id}: no valid ground-truth pixel in its training crop; left out of the loss "
                    "(said once per dataset; the count is in the summary)",
                    main_process_only=True,
                )


__all__ = ["CropWarnings", "drop_samples_without_ground_truth", "records_with_ground_truth"]
