"""
Stereo datasets for training and evaluation, in one import: where each dataset keeps its files
([`~vitas_hf.data.layouts`]: records by dataset and split) and how a record becomes model tensors
([`~vitas_hf.data.transforms`]: decoding, augmentation, normalisation, batching).
"""

from .layouts import (
    DATASET_LAYOUTS,
    DATASET_READERS,
    RECORD_FEATURES,
    SPLITS,
    StereoLayout,
    load_stereo_records,
    mix_datasets,
    reader_options,
    split_mismatched_files,
    split_missing_files,
)
from .transforms import (
    TENSOR_KEYS,
    StereoSampleError,
    StereoTransform,
    collate_stereo_batch,
    decode_record,
    has_valid_ground_truth,
    with_stereo_transform,
)

__all__ = [
    "DATASET_LAYOUTS",
    "DATASET_READERS",
    "RECORD_FEATURES",
    "SPLITS",
    "TENSOR_KEYS",
    "StereoLayout",
    "StereoSampleError",
    "StereoTransform",
    "collate_stereo_batch",
    "decode_record",
    "has_valid_ground_truth",
    "load_stereo_records",
    "mix_datasets",
    "reader_options",
    "split_mismatched_files",
    "split_missing_files",
    "with_stereo_transform",
]
