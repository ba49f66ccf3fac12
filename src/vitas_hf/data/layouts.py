"""
Where the stereo datasets keep their files, in their public layouts: `datasets.Dataset` records of file paths and
metadata, by dataset and split ([`load_stereo_records`]).

A record holds paths, not pixels: `left_path`, `right_path`, `disparity_path` (+ `disparity_format`, and
`disparity_scale` for a `"png16"` file), `valid_path` (a mask of known ground truth, or None), `noc_path` (+
`noc_format`, or None where the dataset publishes no non-occlusion mask), `sparse` (None: decided from the ground
truth's density when decoded), `dataset`, `frame_id` and `ndisp` (Middlebury / ETH3D `calib.txt`). [`~vitas_hf.data.transforms.StereoTransform`] decodes records into model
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
| `folder`      | your own `left/`, `right/`, `disparity/`: `split.json`, else all but `val_fraction` | `split.json`'s or every 1/`val_fraction`-th stem |

`"all"` is every frame of the dataset. The paper splits the KITTI training sets into "KITTI Train" and "KITTI Eval"
without publishing which frames went where; this library fixes the split to a documented rule: frames whose number
is a multiple of five (000000, 000005, ...) are KITTI Eval, 39 of 2012's 194 and 40 of 2015's 200 frames.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import datasets

from ..camera.entries import read_key_values
from .hf_datasets import hf_stereo_records
from .io import IMAGE_SUFFIXES, KITTI_DISPARITY_SCALE, DisparityFileError, ImageFileError, file_size
from .splits import held_out_every
from .synthetic import synthetic_records
from .views import KITTI_FOLDERS, SCENE_VIEWS

SPLITS = ("train", "eval", "all")
KITTI_EVAL_EVERY = 5

RECORD_FEATURES = datasets.Features(
    {
        "left_path": datasets.Value("string"),
        "right_path": datasets.Value("string"),
        "disparity_path": datasets.Value("string"),
        "disparity_format": datasets.Value("string"),
        "disparity_scale": datasets.Value("float32"),
        "valid_path": datasets.Value("string"),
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
            ndisp = read_key_values(calibration).get("ndisp") if calibration and calibration.is_file() else None
            records.append(
                {
                    "left_path": str(left),
                    "right_path": str(self.right(left)),
                    "disparity_path": str(self.disparity(left)),
                    "disparity_format": self.disparity_format,
                    "disparity_scale": None,
                    "valid_path": None,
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
        raise ValueError(
            "ETH3D is used for evaluation only in the paper; ask for split 'eval' or 'all' (to train on it: --train_split all)"
        )
    return _middlebury_layout("eth3d", f"two_view_training/*/{SCENE_VIEWS[0]}", _eth3d_ground_truth).records(root)


FOLDER_VIEWS = ("left", "right")
FOLDER_DISPARITY_FORMATS = {".pfm": "pfm", ".png": "png16", ".npy": "npy", ".exr": "exr"}
"""A folder dataset's disparity files by suffix: PFM, 16-bit PNG of `disparity * disparity_scale`, `.npy`, OpenEXR."""
ANY_DISPARITY_SUFFIX = ".{" + ",".join(suffix[1:] for suffix in FOLDER_DISPARITY_FORMATS) + "}"
"""How a missing disparity file is named in messages: `<stem>.{pfm,png,npy,exr}`."""
FOLDER_SPLIT_FILE = "split.json"


def _by_stem(folder: Path, suffixes: Iterable[str]) -> dict[str, Path]:
    """The files of `folder` with one of `suffixes`, by stem; a stem with several such files is refused by name."""
    files: dict[str, list[Path]] = {}
    for path in sorted(folder.iterdir()) if folder.is_dir() else []:
        if path.is_file() and path.suffix.lower() in suffixes:
            files.setdefault(path.stem, []).append(path)
    repeated = [", ".join(path.name for path in paths) for paths in files.values() if len(paths) > 1]
    if repeated:
        raise ValueError(f"{folder}: several files for one stem, keep one: {'; '.join(repeated[:5])}")
    return {stem: paths[0] for stem, paths in files.items()}


def _folder_split(root: Path, stems: list[str], split: str, val_fraction: float | None) -> list[str]:
    """The stems of `split`: from `<root>/split.json` (`{"train": [...], "eval": [...]}`), else by `val_fraction`."""
    split_file = root / FOLDER_SPLIT_FILE
    if split_file.is_file():
        if val_fraction is not None:
            raise ValueError(f"{split_file} fixes the split; drop val_fraction (--val_fraction)")
        try:
            splits = json.loads(split_file.read_text())
            listed = {name: [str(stem) for stem in splits[name]] for name in ("train", "eval") if name in splits}
        except (ValueError, TypeError) as error:
            raise ValueError(f'{split_file}: expected {{"train": [stems], "eval": [stems]}} ({error})') from None
        if not listed:
            raise ValueError(f"{split_file}: has neither a 'train' nor an 'eval' list of stems")
        if split == "all":
            return sorted(set().union(*listed.values()))
        if split not in listed:
            raise ValueError(f"{split_file}: has no {split!r} list of stems")
        return listed[split]
    if split == "all":
        return stems
    if val_fraction is None:
        if split == "eval":
            raise ValueError(f"{root}: no {FOLDER_SPLIT_FILE} and no val_fraction (--val_fraction): no eval split")
        return stems
    held_out = held_out_every(stems, val_fraction)
    return [stem for stem in stems if (stem in held_out) == (split == "eval")]


def _folder_records(
    root: Path, split: str, val_fraction: float | None = None, disparity_scale: float = KITTI_DISPARITY_SCALE
) -> list[dict]:
    """
    Your own data: `<root>/left/`, `<root>/right/`, `<root>/disparity/`, optional `<root>/valid/` (nonzero = known
    ground truth), paired by file stem. A stem that lacks a file gets the path it was looked for at, so that
    [`split_missing_files`] names it.
    """
    if disparity_scale <= 0:
        raise ValueError(f"disparity_scale must be positive, got {disparity_scale}")
    lefts, rights = (_by_stem(root / view, IMAGE_SUFFIXES) for view in FOLDER_VIEWS)
    disparities = _by_stem(root / "disparity", FOLDER_DISPARITY_FORMATS)
    masks = _by_stem(root / "valid", (".png",)) if (root / "valid").is_dir() else None
    records = []
    for stem in _folder_split(root, sorted(lefts), split, val_fraction):
        left = lefts.get(stem, root / "left" / f"{stem}.png")
        disparity = disparities.get(stem, root / "disparity" / f"{stem}{ANY_DISPARITY_SUFFIX}")
        disparity_format = FOLDER_DISPARITY_FORMATS.get(disparity.suffix.lower())  # None: missing, dropped later
        records.append(
            {
                "left_path": str(left),
                "right_path": str(rights.get(stem, root / "right" / left.name)),
                "disparity_path": str(disparity),
                "disparity_format": disparity_format,
                "disparity_scale": disparity_scale if disparity_format == "png16" else None,
                "valid_path": None if masks is None else str(masks.get(stem, root / "valid" / f"{stem}.png")),
                "noc_path": None,
                "noc_format": None,
                "sparse": None,
                "dataset": "folder",
                "frame_id": stem,
                "ndisp": None,
                "synthetic_scene": None,
            }
        )
    return records


def _hf_records(root: Path, split: str, val_fraction: float | None = None) -> datasets.Dataset:

    return hf_stereo_records(root, split, val_fraction)


DATASET_READERS: dict[str, Callable[..., list[dict] | datasets.Dataset]] = {
    "kitti": lambda root, split, **options: _kitti_records(root, split, (2012, 2015), **options),
    "kitti2012": lambda root, split, **options: _kitti_records(root, split, (2012,), **options),
    "kitti2015": lambda root, split, **options: _kitti_records(root, split, (2015,), **options),
    "sceneflow": _sceneflow_records,
    "vkitti2": _vkitti2_records,
    "middlebury": _middlebury_records,
    "eth3d": _eth3d_records,
    "synthetic": synthetic_records,
    "folder": _folder_records,
    "hf": _hf_records,
}
"""Dataset name -> reader `(root, split, **options) -> records`. Options: `eval_every` (KITTI), `pass_name`
(SceneFlow: `"finalpass"` or `"cleanpass"`), `resolution` (Middlebury's MiddEval3: `"F"`, `"H"` or `"Q"`),
`num_samples`, `height`, `width`, `max_disparity`, `scene_mix` (synthetic scenes, rendered on the fly; the root,
which may be None, is an optional folder of extra texture photographs), `val_fraction`, `disparity_scale` (a folder
of your own: the share held out for evaluation where there is no `split.json`, the factor of 16-bit PNG disparities;
`hf` takes `val_fraction` too). `hf` returns a `datasets.Dataset` of pixels (see [`~vitas_hf.data.hf_datasets`]), the
others lists of file records."""


def reader_options(
    name: str,
    sceneflow_pass: str = "finalpass",
    middlebury_resolution: str = "F",
    synthetic_size: tuple[int, int] = (320, 640),
    synthetic_num_samples: int | None = None,
    synthetic_max_disparity: float = 128.0,
    synthetic_scene_mix: str = "layers",
    val_fraction: float | None = None,
    disparity_scale: float = KITTI_DISPARITY_SCALE,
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
        "folder": {"val_fraction": val_fraction, "disparity_scale": disparity_scale},
        "hf": {"val_fraction": val_fraction},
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
    "folder": "<root>/left/<stem>.png, <root>/right/<stem>.png, <root>/disparity/<stem>.{pfm,png,npy,exr}",
    "hf": "a save_to_disk folder of vitas_hf.data.to_hf_dataset rows, or a folder of their parquet files",
}


def load_stereo_records(
    name: str, root: str | os.PathLike | None, split: str = "train", **options
) -> datasets.Dataset:
    """
    The records of one dataset split.

    Args:
        name: a key of [`DATASET_READERS`] (`"kitti"`, `"kitti2012"`, `"kitti2015"`, `"sceneflow"`, `"vkitti2"`,
            `"middlebury"`, `"eth3d"`, `"synthetic"`, `"folder"`, `"hf"`).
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
    if not len(records):
        raise ValueError(
            f"{name}: no frames of split {split!r} found under {os.fspath(root)!r} (expected {DATASET_LAYOUTS[name]})"
        )
    if isinstance(records, datasets.Dataset):
        return records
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
    if len({tuple(sorted(part.column_names)) for part in records}) > 1:
        raise ValueError("datasets of pixels (hf) and of files cannot be mixed; convert the files with to_hf_dataset")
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
    columns = ["left_path", "right_path", "disparity_path", "valid_path", "noc_path"]
    if "left_path" not in records.column_names:  # pixels, not files
        return records, []
    absent = [
        next((path for path in paths if path is not None and not os.path.isfile(path)), None)
        for paths in zip(*(records[column] for column in columns), strict=True)
    ]
    named = zip(records["dataset"], records["frame_id"], absent, strict=True)
    missing = [f"{dataset} {frame_id}: missing file {path}" for dataset, frame_id, path in named if path is not None]
    if not missing:
        return records, []
    return records.filter(lambda _, index: absent[index] is None, with_indices=True), missing


def _size_problem(paths: dict[str, str]) -> str | None:
    """What is wrong with one record's files, read from their headers: an unreadable file, or sizes that differ."""
    sizes = {}
    for kind, path in paths.items():
        try:
            sizes[kind] = file_size(path)
        except (ImageFileError, DisparityFileError) as error:
            return str(error)
    if len(set(sizes.values())) > 1:
        return "sizes differ: " + ", ".join(f"{kind} {h}x{w} ({paths[kind]})" for kind, (h, w) in sizes.items())
    return None


def split_mismatched_files(records: datasets.Dataset) -> tuple[datasets.Dataset, list[str]]:
    """
    Reads the headers of every record's files (sizes, not pixels; see [`~vitas_hf.data.io.file_size`]); returns the
    records whose files are readable and of one size and, for each of the others, a message naming the frame and the
    file (or the sizes). Run after [`split_missing_files`]; rendered records have no files and pass.
    """
    columns = {"left": "left_path", "right": "right_path", "disparity": "disparity_path", "valid mask": "valid_path"}
    columns |= {"noc mask": "noc_path"}
    if "left_path" not in records.column_names:  # pixels, not files
        return records, []
    problems = [
        _size_problem({kind: path for kind, path in zip(columns, paths, strict=True) if path is not None})
        for paths in zip(*(records[column] for column in columns.values()), strict=True)
    ]
    named = zip(records["dataset"], records["frame_id"], problems, strict=True)
    bad = [f"{dataset} {frame_id}: {problem}" for dataset, frame_id, problem in named if problem is not None]
    if not bad:
        return records, []
    return records.filter(lambda _, index: problems[index] is None, with_indices=True), bad


__all__ = [
    "DATASET_LAYOUTS",
    "DATASET_READERS",
    "FOLDER_DISPARITY_FORMATS",
    "KITTI_FOLDERS",
    "RECORD_FEATURES",
    "SCENE_VIEWS",
    "SPLITS",
    "StereoLayout",
    "held_out_every",
    "load_stereo_records",
    "mix_datasets",
    "reader_options",
    "split_mismatched_files",
    "split_missing_files",
]
