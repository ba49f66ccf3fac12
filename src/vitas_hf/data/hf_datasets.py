"""
Stereo samples as Hugging Face datasets with their pixels in them, to `save_to_disk`, `to_parquet` or
`push_to_hub` and to train from ([`to_hf_dataset`], read back by `load_stereo_records("hf", folder, split)`), and
the streaming path for sets too large to download ([`StreamingStereoDataset`]).

The columns ([`STEREO_FEATURES`]): `left`, `right` (`datasets.Image`, lossless PNG), `disparity` (float32 rows of
columns, any height and width; 0 = unknown), `noc_mask` (`datasets.Image`, 255 = non-occluded, None where the
dataset has no mask), `sparse`, `dataset`, `frame_id`. [`~vitas_hf.data.transforms.StereoTransform`] decodes these
rows as it decodes file records, to the same tensors.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import datasets
import numpy as np
import torch
from datasets.distributed import split_dataset_by_node

from .splits import held_out_every
from .transforms import StereoTransform, decode_record

STEREO_FEATURES = datasets.Features(
    {
        "left": datasets.Image(),
        "right": datasets.Image(),
        "disparity": datasets.List(datasets.List(datasets.Value("float32"))),
        "noc_mask": datasets.Image(),
        "sparse": datasets.Value("bool"),
        "dataset": datasets.Value("string"),
        "frame_id": datasets.Value("string"),
    }
)
EVAL_SPLIT_NAMES = ("eval", "validation", "test")
"""A `DatasetDict`'s split that `split="eval"` reads, the first one present (parquet files named `eval-*` or
`test-*` load as `test`)."""


def _png(image: np.ndarray) -> dict[str, Any]:
    """An `Image` feature value: the lossless PNG of an RGB (H, W, 3) or grey (H, W) uint8 array."""
    ok, data = cv2.imencode(".png", image[..., ::-1] if image.ndim == 3 else image)
    if not ok:
        raise OSError("PNG encoding failed")
    return {"bytes": data.tobytes(), "path": None}


def _pixel_columns(record: dict[str, Any]) -> dict[str, Any]:
    sample = decode_record(record)
    noc = None if sample.noc_valid is None else _png(np.where(sample.noc_valid, 255, 0).astype(np.uint8))
    return {
        "left": _png(sample.left),
        "right": _png(sample.right),
        "disparity": np.where(sample.valid, sample.disparity, 0).astype(np.float32),
        "noc_mask": noc,
        "sparse": bool(sample.sparse),
        "dataset": record["dataset"],
        "frame_id": record["frame_id"],
    }


def to_hf_dataset(records: datasets.Dataset, num_proc: int | None = None) -> datasets.Dataset:
    """
    The samples of file records (see [`~vitas_hf.data.layouts`]) with their pixels: each record's files are read
    (as training reads them: validity masks applied, sparse decided) into [`STEREO_FEATURES`] columns.

    Raises:
        StereoSampleError: a record's files are missing, corrupt or of different sizes (run
            `split_missing_files` / `split_mismatched_files` first to drop those).
    """
    return records.map(
        _pixel_columns, features=STEREO_FEATURES, remove_columns=records.column_names, num_proc=num_proc
    )


def _is_saved_dataset(folder: Path) -> bool:
    return any((folder / name).is_file() for name in ("dataset_info.json", "state.json", "dataset_dict.json"))


def _pick_split(loaded, split: str, source: str):
    """A (streamed) dataset dict's split for `split` (`"all"`: all of them), or a single dataset as it is."""
    if isinstance(loaded, datasets.Dataset | datasets.IterableDataset):
        return loaded
    if split == "all":
        return datasets.concatenate_datasets(list(loaded.values()))  # also for streams
    names = EVAL_SPLIT_NAMES if split == "eval" else ("train",)
    name = next((name for name in names if name in loaded), None)
    if name is None:
        raise ValueError(f"hf: {source} has splits {sorted(loaded)}, none of {list(names)} for split {split!r}")
    return loaded[name]


def hf_stereo_records(root: Path, split: str, val_fraction: float | None = None) -> datasets.Dataset:
    """
    The rows of a folder written by `save_to_disk` (a `Dataset` or a `DatasetDict`) or of a folder of parquet files,
    for split `split`. A `DatasetDict` gives its own splits (`train`; `eval`, `validation` or `test`); a single
    dataset is held out by `val_fraction` as a folder dataset is (every (1/f)-th `frame_id`), else all of it trains.
    """
    if _is_saved_dataset(root):
        loaded = datasets.load_from_disk(os.fspath(root))
    elif any(root.rglob("*.parquet")):
        loaded = datasets.load_dataset("parquet", data_dir=os.fspath(root))
        loaded = loaded["train"] if list(loaded) == ["train"] else loaded  # one split: one dataset, like a folder
    else:
        raise ValueError(f"hf: {root} holds neither a save_to_disk dataset nor parquet files")
    missing = sorted(set(STEREO_FEATURES) - set(_pick_split(loaded, "all", os.fspath(root)).column_names))
    if missing:
        raise ValueError(f"hf: {root} lacks the stereo columns {missing} (see vitas_hf.data.to_hf_dataset)")
    if isinstance(loaded, datasets.DatasetDict):
        return _pick_split(loaded, split, os.fspath(root))
    if split == "all" or (val_fraction is None and split == "train"):
        return loaded
    if val_fraction is None:
        raise ValueError(f"hf: {root} is one dataset and no val_fraction (--val_fraction) was given: no eval split")
    held_out = held_out_every(loaded["frame_id"], val_fraction)
    return loaded.filter(lambda frame_id: (frame_id in held_out) == (split == "eval"), input_columns="frame_id")


def stream_stereo_rows(source: str | os.PathLike, split: str = "train") -> datasets.IterableDataset:
    """
    The rows of split `split` as a stream (`datasets.IterableDataset`), without loading them all: from a
    `save_to_disk` folder (`to_iterable_dataset`), a folder of parquet files or a Hub dataset id
    (`load_dataset(..., streaming=True)`).
    """
    folder = Path(source)
    if folder.is_dir() and _is_saved_dataset(folder):
        loaded = _pick_split(datasets.load_from_disk(os.fspath(folder)), split, os.fspath(folder))
        return loaded.to_iterable_dataset(num_shards=min(len(loaded), 64))
    if folder.is_dir():
        streams = datasets.load_dataset("parquet", data_dir=os.fspath(folder), streaming=True)
    else:
        streams = datasets.load_dataset(os.fspath(source), streaming=True)
    return _pick_split(streams, split, os.fspath(source)) if len(streams) > 1 else next(iter(streams.values()))


class StreamingStereoDataset(torch.utils.data.IterableDataset):
    """
    Transformed samples of a streamed `datasets.IterableDataset` of [`STEREO_FEATURES`] rows (e.g.
    `load_dataset("parquet", data_dir=..., streaming=True)["train"]`, or a Hub id), for one training process:
    process `rank` of `world_size` reads its shard (`split_dataset_by_node`), shuffled with a seeded buffer per
    pass, and passes repeat without end. Sample `n` of this process is its `n`-th sample since the start of
    training, whatever the pass: `start=n` resumes exactly there (the samples before it are read and dropped).

    The augmentation of sample `n` draws from `(transform.seed, pass, n * world_size + rank)`, so a resumed run
    augments it the same way.

    Args:
        stream: the rows.
        transform: decodes and augments a row (its `set_epoch` is given the pass).
        seed: the shuffle seed.
        buffer_size: the shuffle buffer (`IterableDataset.shuffle`); 0: no shuffling.
        rank, world_size: this process and the number of processes.
        start: samples of this process already used (`global_step * batch size * accumulation steps`).
    """

    def __init__(
        self,
        stream: datasets.IterableDataset,
        transform: StereoTransform,
        seed: int = 0,
        buffer_size: int = 1000,
        rank: int = 0,
        world_size: int = 1,
        start: int = 0,
    ):
        self.stream = split_dataset_by_node(stream, rank=rank, world_size=world_size)
        self.transform, self.seed, self.buffer_size = transform, seed, buffer_size
        self.rank, self.world_size, self.start = rank, world_size, start

    def __iter__(self) -> Iterator[dict[str, Any]]:
        position, epoch = 0, 0
        stream = self.stream.shuffle(seed=self.seed, buffer_size=self.buffer_size) if self.buffer_size else self.stream
        while True:
            stream.set_epoch(epoch)
            self.transform.set_epoch(epoch)
            rows = 0
            for row in stream:
                rows += 1
                if position >= self.start:
                    yield self.transform.example({**row, "index": position * self.world_size + self.rank})
                position += 1
            if rows == 0:
                raise ValueError(f"process {self.rank} of {self.world_size}: its share of the stream is empty")
            epoch += 1


__all__ = ["STEREO_FEATURES", "StreamingStereoDataset", "hf_stereo_records", "stream_stereo_rows", "to_hf_dataset"]
