"""
Where the stereo datasets keep their files, in their public layouts: `datasets.Dataset` records of file paths and
metadata, by dataset and split ([`load_stereo_records`]).

A record holds paths, not pixels: `left_path`, `right_path`, `disparity_path` (+ `disparity_format`), `noc_path`
(+ `noc_format`, or None where the dataset publishes no non-occlusion mask), `sparse`, `dataset`, `frame_id` and
`ndisp` (Middlebury / ETH3D `calib.txt`). [`~vitas_hf.data.transforms.StereoTransform`] decodes records into model
tensors.

Each dataset is a [`StereoLayout`]: a glob for its left images and how the right image, the disparity and the mask
are found from a left image's path. The paper's splits ([`load_stereo_records`]):

| name          | `"train"`                                    | `"eval"`                                    |
|---------------|----------------------------------------------|---------------------------------------------|
| `kitti`       | KITTI Train: 2012 + 2015 minus KITTI Eval    | KITTI Eval: every fifth frame (id % 5 == 0) |
| `kitti2012`   | as `kitti`, 2012 only                        | as `kitti`, 2012 only                       |
| `kitti2015`   | as `kitti`, 2015 only                        | as `kitti`, 2015 only                       |
| `sceneflow`   | FlyingThings3D TRAIN + Driving + Monkaa      | FlyingThings3D TEST ("Flying 3D test set")  |
| `vkitti2`     | every frame                                  | -                                           |
| `middlebury`  | Midd Train: 2005, 2006, 2014, 2021           | Midd Eval: MiddEval3 training set           |
| `eth3d`       | - (evaluation only, as in the paper)         | the 27 two-view training pairs              |

`"all"` is every frame of the dataset. The paper splits the KITTI training sets into "KITTI Train" and "KITTI Eval"
without publishing which frames went where; this library fixes the split to a documented rule: frames whose number
is a multiple of five (000000, 000005, ...) are KITTI Eval, 39 of 2012's 194 and 40 of 2015's 200 frames.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import datasets

from .synthetic import synthetic_records

SPLITS = ("train", "eval", "all")
KITTI_EVAL_EVERY = 5
KITTI_FOLDERS = {
    2012: ("colored_0", "colored_1", "disp_occ", "disp_noc"),
    2015: ("image_2", "image_3", "disp_occ_0", "disp_noc_0"),
}
"""KITTI's folders under `training/`, by year: left view, right view, disparity, non-occluded disparity."""
SCENE_VIEWS = ("im0.png", "im1.png")
"""Middlebury and ETH3D: the left and the right view in each scene's folder."""

RECORD_FEATURES = datasets.Features(
    {
        "left_path": datasets.Value("string"),
        "right_path": datasets.Value("string"),
        "disparity_path": datasets.Value("string"),
        "disparity_format": datasets.Value("string"),
        "noc_path": datasets.Value("string"),
        "noc_format": datasets.Value("string"),
        "sparse": datasets.Value("bool"),
        "dataset": datasets.Value("string"),
        "frame_id": datasets.Value("string"),
        "ndisp": datasets.Value("int32"),
        "synthetic_scene": datasets.Value("string"),
    }
)
"""The columns of every record dataset, so that records of different datasets can be mixed."""


def _swap_part(path: Path, old: str, new: str) -> Path:
    """`path` with its last component equal to `old` replaced by `new`."""
    parts = list(path.parts)
    index = len(parts) - 1 - parts[::-1].index(old)
    parts[index] = new
    return Path(*parts)


def _first_existing(*candidates: Path) -> Path:
    """The first candidate that exists, else the first one (so that a missing file is reported by its usual name)."""
    return next((path for path in candidates if path.exists()), candidates[0])


def read_calibration(path: str | os.PathLike) -> dict[str, str]:
    """
    Reads a Middlebury / ETH3D `calib.txt` (`key=value` lines: `cam0`, `cam1`, `doffs`, `baseline`, `width`,
    `height`, `ndisp`, `isint`, `vmin`, `vmax`, ...) into a dict of strings.
    """
    calibration = {}
    for line in Path(path).read_text().splitlines():
        key, separator, value = line.partition("=")
        if separator:
            calibration[key.strip()] = value.strip()
    return calibration


@dataclass(frozen=True)
class StereoLayout:
    """
    Where one dataset keeps its files.

    Args:
        dataset: the records' `dataset` value.
        left_pattern: glob of the left images, relative to the dataset root.
        right: the right image's path from the left one's.
        disparity: the disparity file's path from the left image's.
        disparity_format: `"kitti_png"` (16-bit PNG / 256), `"pfm"` or `"vkitti2_depth"` (16-bit PNG depth in cm).
        frame_id: a frame's id from its left image's path and the root.
        noc: the non-occlusion file's path from the left image's, where the dataset has one.
        noc_format: `"kitti_png"` (a non-occluded disparity map) or `"mask_png"` (255 = non-occluded).
        sparse: whether the ground truth is sparse (LiDAR).
        calibration: the `calib.txt` path from the left image's, for the `ndisp` column.
    """

    dataset: str
    left_pattern: str
    right: Callable[[Path], Path]
    disparity: Callable[[Path], Path]
    disparity_format: str
    frame_id: Callable[[Path, Path], str]
    noc: Callable[[Path], Path] | None = None
    noc_format: str | None = None
    sparse: bool = False
    calibration: Callable[[Path], Path] | None = None

    def records(self, root: str | os.PathLike) -> list[dict[str, Any]]:
        """One record per left image found under `root`, sorted by path."""
        root = Path(root)
        records = []
        for left in sorted(root.glob(self.left_pattern)):
            calibration = None if self.calibration is None else self.calibration(left)
            ndisp = read_calibration(calibration).get("ndisp") if calibration and calibration.is_file() else None
            records.append(
                {
                    "left_path": str(left),
                    "right_path": str(self.right(left)),
                    "disparity_path": str(self.disparity(left)),
                    "disparity_format": self.disparity_format,
                    "noc_path": None if self.noc is None else str(self.noc(left)),
                    "noc_format": self.noc_format if self.noc is not None else None,
                    "sparse": self.sparse,
                    "dataset": self.dataset,
                    "frame_id": self.frame_id(left, root),
                    "ndisp": None if ndisp is None else int(float(ndisp)),
                    "synthetic_scene": None,
                }
            )
        return records


def _kitti_layout(year: int) -> StereoLayout:
    left, right, disparity, noc = KITTI_FOLDERS[year]
    return StereoLayout(
        dataset=f"kitti{year}",
        left_pattern=f"training/{left}/*_10.png",
        right=lambda path: _swap_part(path, left, right),
        disparity=lambda path: _swap_part(path, left, disparity),
        disparity_format="kitti_png",
        noc=lambda path: _swap_part(path, left, noc),
        noc_format="kitti_png",
        sparse=True,
        frame_id=lambda path, root: path.stem,
    )


def _sceneflow_layout(subset: str, pattern: str, pass_name: str) -> StereoLayout:
    frames = f"frames_{pass_name}"
    return StereoLayout(
        dataset=f"sceneflow/{subset}",
        left_pattern=f"{subset}/{frames}/{pattern}/left/*.png",
        right=lambda path: _swap_part(path, "left", "right"),
        disparity=lambda path: _swap_part(path, frames, "disparity").with_suffix(".pfm"),
        disparity_format="pfm",
        frame_id=lambda path, root: (path.parents[1].relative_to(root / subset / frames) / path.stem).as_posix(),
    )


VKITTI2_LAYOUT = StereoLayout(
    dataset="vkitti2",
    left_pattern="Scene*/*/frames/rgb/Camera_0/rgb_*.jpg",
    right=lambda path: _swap_part(path, "Camera_0", "Camera_1"),
    disparity=lambda path: _swap_part(path, "rgb", "depth").with_name(path.stem.replace("rgb_", "depth_") + ".png"),
    disparity_format="vkitti2_depth",
    frame_id=lambda path, root: f"{path.parents[3].relative_to(root).as_posix()}/{path.stem.removeprefix('rgb_')}",
)


def _middlebury_layout(dataset: str, left_pattern: str, ground_truth: Callable[[Path], Path]) -> StereoLayout:
    """Middlebury-style scene folders (also ETH3D): im0.png, im1.png, disp0GT.pfm or disp0.pfm, mask0nocc.png."""
    return StereoLayout(
        dataset=dataset,
        left_pattern=left_pattern,
        right=lambda path: path.with_name(SCENE_VIEWS[1]),
        disparity=lambda path: _first_existing(ground_truth(path) / "disp0GT.pfm", ground_truth(path) / "disp0.pfm"),
        disparity_format="pfm",
        noc=lambda path: ground_truth(path) / "mask0nocc.png",
        noc_format="mask_png",
        calibration=lambda path: path.with_name("calib.txt"),
        frame_id=lambda path, root: path.parent.relative_to(root).as_posix(),
    )


def _eth3d_ground_truth(left: Path) -> Path:
    """ETH3D ships its ground truth in `two_view_training_gt/<scene>/`, or extracted beside the images."""
    beside = left.parent
    separate = beside.parents[1] / "two_view_training_gt" / beside.name
    return beside if (beside / "disp0GT.pfm").exists() or not separate.exists() else separate


def _records(layouts: Iterable[tuple[StereoLayout, Path]]) -> list[dict[str, Any]]:
    return [record for layout, root in layouts for record in layout.records(root)]


def _kitti_records(root: Path, split: str, years: Sequence[int], eval_every: int = KITTI_EVAL_EVERY) -> list[dict]:
    layouts = [(_kitti_layout(year), root if len(years) == 1 else root / str(year)) for year in years]
    records = _records(layouts)
    if split == "all":
        return records
    held_out = split == "eval"
    return [record for record in records if (int(record["frame_id"].split("_")[0]) % eval_every == 0) == held_out]


def _sceneflow_records(root: Path, split: str, pass_name: str = "finalpass") -> list[dict]:
    if pass_name not in ("finalpass", "cleanpass"):
        raise ValueError(f"SceneFlow pass_name must be 'finalpass' or 'cleanpass', got {pass_name!r}")
    train = [("FlyingThings3D", "TRAIN/*/*"), ("Driving", "*/*/*"), ("Monkaa", "*")]
    test = [("FlyingThings3D", "TEST/*/*")]
    subsets = {"train": train, "eval": test, "all": train + test}[split]
    return _records((_sceneflow_layout(subset, pattern, pass_name), root) for subset, pattern in subsets)


def _vkitti2_records(root: Path, split: str) -> list[dict]:
    if split == "eval":
        raise ValueError("Virtual KITTI 2 has no evaluation split in the paper (it is pre-training data); use 'all'")
    return VKITTI2_LAYOUT.records(root)


MIDDLEBURY_TRAIN_SUBSETS = ("2005", "2006", "2014", "2021")


def _middlebury_records(root: Path, split: str, resolution: str = "F") -> list[dict]:
    if resolution not in ("F", "H", "Q"):
        raise ValueError(f"MiddEval3 resolution must be 'F', 'H' or 'Q', got {resolution!r}")
    train = [(f"middlebury/{subset}", f"{subset}/**/{SCENE_VIEWS[0]}") for subset in MIDDLEBURY_TRAIN_SUBSETS]
    evaluation = [("middlebury/MiddEval3", f"MiddEval3/training{resolution}/*/{SCENE_VIEWS[0]}")]
    subsets = {"train": train, "eval": evaluation, "all": train + evaluation}[split]
    return _records((_middlebury_layout(name, pattern, lambda path: path.parent), root) for name, pattern in subsets)


def _eth3d_records(root: Path, split: str) -> list[dict]:
    if split == "train":
        raise ValueError("ETH3D is used for evaluation only in the paper; ask for split 'eval' (or 'all')")
    return _middlebury_layout("eth3d", f"two_view_training/*/{SCENE_VIEWS[0]}", _eth3d_ground_truth).records(root)


DATASET_READERS: dict[str, Callable[..., list[dict]]] = {
    "kitti": lambda root, split, **options: _kitti_records(root, split, (2012, 2015), **options),
    "kitti2012": lambda root, split, **options: _kitti_records(root, split, (2012,), **options),
    "kitti2015": lambda root, split, **options: _kitti_records(root, split, (2015,), **options),
    "sceneflow": _sceneflow_records,
    "vkitti2": _vkitti2_records,
    "middlebury": _middlebury_records,
    "eth3d": _eth3d_records,
    "synthetic": synthetic_records,
}
"""Dataset name -> reader `(root, split, **options) -> records`. Options: `eval_every` (KITTI), `pass_name`
(SceneFlow: `"finalpass"` or `"cleanpass"`), `resolution` (Middlebury's MiddEval3: `"F"`, `"H"` or `"Q"`),
`num_samples`, `height`, `width`, `max_disparity`, `scene_mix` (synthetic scenes, rendered on the fly; the root,
which may be None, is an optional folder of extra texture photographs)."""


def reader_options(
    name: str,
    sceneflow_pass: str = "finalpass",
    middlebury_resolution: str = "F",
    synthetic_size: tuple[int, int] = (320, 640),
    synthetic_num_samples: int | None = None,
    synthetic_max_disparity: float = 128.0,
    synthetic_scene_mix: str = "layers",
) -> dict[str, Any]:
    """The options of [`DATASET_READERS`] that dataset `name` takes, from the scripts' common flags."""
    synthetic = {
        "height": synthetic_size[0],
        "width": synthetic_size[1],
        "num_samples": synthetic_num_samples,
        "max_disparity": synthetic_max_disparity,
        "scene_mix": synthetic_scene_mix,
    }
    return {
        "sceneflow": {"pass_name": sceneflow_pass},
        "middlebury": {"resolution": middlebury_resolution},
        "synthetic": synthetic,
    }.get(name, {})


DATASET_LAYOUTS = {
    "kitti": "<root>/2012/training/colored_0/*_10.png and/or <root>/2015/training/image_2/*_10.png",
    "kitti2012": "<root>/training/colored_0/*_10.png",
    "kitti2015": "<root>/training/image_2/*_10.png",
    "sceneflow": "<root>/{FlyingThings3D,Driving,Monkaa}/frames_<pass>/.../left/*.png",
    "vkitti2": "<root>/SceneXX/<variation>/frames/rgb/Camera_0/rgb_*.jpg",
    "middlebury": "<root>/{2005,2006,2014,2021}/**/im0.png and <root>/MiddEval3/training<F|H|Q>/*/im0.png",
    "eth3d": "<root>/two_view_training/*/im0.png",
    "synthetic": "no files: scenes are rendered from their seeds (<root>: optional texture photographs)",
}


def load_stereo_records(
    name: str, root: str | os.PathLike | None, split: str = "train", **options
) -> datasets.Dataset:
    """
    The records of one dataset split.

    Args:
        name: a key of [`DATASET_READERS`] (`"kitti"`, `"kitti2012"`, `"kitti2015"`, `"sceneflow"`, `"vkitti2"`,
            `"middlebury"`, `"eth3d"`, `"synthetic"`).
        root: the dataset's folder (layouts in `docs/training.md`); None for `"synthetic"` with its own textures.
        split: `"train"`, `"eval"` or `"all"` (the paper's splits, see the module docstring).
        options: dataset options, see [`DATASET_READERS`].

    Raises:
        ValueError: an unknown name or split, or no frame found (the message says where it looked).
    """
    if name not in DATASET_READERS:
        raise ValueError(f"unknown dataset {name!r}; choose from {sorted(DATASET_READERS)}")
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choose from {SPLITS}")
    if (root is not None or name != "synthetic") and not (root is not None and Path(root).is_dir()):
        raise ValueError(f"{name}: data root {None if root is None else os.fspath(root)!r} is not a folder")
    records = DATASET_READERS[name](None if root is None else Path(root), split, **options)
    if not records:
        raise ValueError(
            f"{name}: no frames of split {split!r} found under {os.fspath(root)!r} (expected {DATASET_LAYOUTS[name]})"
        )
    return datasets.Dataset.from_list(records, features=RECORD_FEATURES)


def mix_datasets(
    records: Sequence[datasets.Dataset], weights: Sequence[float] | None = None, seed: int = 0
) -> datasets.Dataset:
    """
    Mixes record datasets for pre-training.

    Without weights the datasets are concatenated, each at its own size (the paper's "combined training set").
    With weights, `datasets.interleave_datasets` draws each record's source with probability proportional to its
    weight (seeded) until every dataset has been used up at least once, so smaller datasets repeat.
    """
    if weights is None:
        return datasets.concatenate_datasets(list(records))
    if len(weights) != len(records) or any(w <= 0 for w in weights):
        raise ValueError(f"need one positive weight per dataset ({len(records)}), got {list(weights)}")
    total = float(sum(weights))
    return datasets.interleave_datasets(
        list(records), probabilities=[w / total for w in weights], seed=seed, stopping_strategy="all_exhausted"
    )


def split_missing_files(records: datasets.Dataset) -> tuple[datasets.Dataset, list[str]]:
    """
    Checks that every record's files exist; returns the records whose files all exist and, for each of the others,
    a message naming the frame and its first missing file.
    """
    columns = ["left_path", "right_path", "disparity_path", "noc_path"]
    absent = [
        next((path for path in paths if path is not None and not os.path.isfile(path)), None)
        for paths in zip(*(records[column] for column in columns), strict=True)
    ]
    named = zip(records["dataset"], records["frame_id"], absent, strict=True)
    missing = [f"{dataset} {frame_id}: missing file {path}" for dataset, frame_id, path in named if path is not None]
    if not missing:
        return records, []
    return records.filter(lambda _, index: absent[index] is None, with_indices=True), missing


__all__ = [
    "DATASET_LAYOUTS",
    "DATASET_READERS",
    "KITTI_FOLDERS",
    "RECORD_FEATURES",
    "SCENE_VIEWS",
    "SPLITS",
    "StereoLayout",
    "load_stereo_records",
    "mix_datasets",
    "read_calibration",
    "reader_options",
    "split_missing_files",
]
