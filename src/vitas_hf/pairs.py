"""
Stereo pairs of image files, and the names their outputs get: from two files, two folders (paired by file name), two
glob patterns (paired in sorted order), or a dataset folder in a known layout: KITTI 2015 (`image_2/`, `image_3/`),
KITTI 2012 (`colored_0/`, `colored_1/`), Middlebury or ETH3D (`<scene>/im0.png`, `<scene>/im1.png`, named by scene).
"""

from __future__ import annotations

import glob
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from .data.io import IMAGE_SUFFIXES
from .data.views import KITTI_FOLDERS, SCENE_VIEWS
from .errors import ImagePairingError, OutputFileError
from .outputs import OVERWRITE_REMEDY, listing, plan_outputs

GLOB_CHARACTERS = frozenset("*?[")


@dataclass(frozen=True)
class StereoPairFiles:
    """One stereo pair on disk and the name its outputs get."""

    name: str
    left: Path
    right: Path


def images_in(folder: Path) -> list[Path]:
    """The image files of `folder` (by [`IMAGE_SUFFIXES`], any case), sorted."""
    return sorted(path for path in folder.iterdir() if path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES)


def output_names(lefts: list[Path]) -> list[str]:
    """File stems, or, where stems repeat, the paths below the common folder joined by `_` (`a/im0.png` -> `a_im0`)."""
    stems = [path.stem for path in lefts]
    if len(set(stems)) == len(stems):
        return stems
    common = Path(os.path.commonpath([path.resolve().parent for path in lefts]))
    return ["_".join(path.resolve().relative_to(common).with_suffix("").parts) for path in lefts]


def pair_folders(left_folder: Path, right_folder: Path) -> list[StereoPairFiles]:
    """Pairs the images of two folders by file name; every left image needs its right image."""
    lefts = images_in(left_folder)
    if not lefts:
        raise ImagePairingError(f"No images ({', '.join(IMAGE_SUFFIXES)}) in {left_folder}")
    unmatched = [path.name for path in lefts if not (right_folder / path.name).is_file()]
    if unmatched:
        raise ImagePairingError(f"No right image in {right_folder} for {listing(unmatched)}")
    return [StereoPairFiles(left.stem, left, right_folder / left.name) for left in lefts]


def pair_globs(left_pattern: str, right_pattern: str) -> list[StereoPairFiles]:
    """Pairs the files two glob patterns match, in sorted order; both must match equally many."""
    lefts, rights = (
        sorted(Path(path) for path in glob.glob(pattern) if os.path.isfile(path))
        for pattern in (left_pattern, right_pattern)
    )
    if not lefts:
        raise ImagePairingError(f"No files match {left_pattern}")
    if len(lefts) != len(rights):
        raise ImagePairingError(f"{left_pattern} matches {len(lefts)} files but {right_pattern} matches {len(rights)}")
    names = output_names(lefts)
    return [StereoPairFiles(name, left, right) for name, left, right in zip(names, lefts, rights, strict=True)]


def pair_arguments(left: str, right: str) -> list[StereoPairFiles]:
    """Pairs from `--left` and `--right`: two files, two folders or two glob patterns."""
    if GLOB_CHARACTERS & set(left) or GLOB_CHARACTERS & set(right):
        return pair_globs(left, right)
    left_path, right_path = Path(left), Path(right)
    for path in (left_path, right_path):
        if not path.exists():
            raise ImagePairingError(f"{path} does not exist")
    if left_path.is_dir() and right_path.is_dir():
        return pair_folders(left_path, right_path)
    if left_path.is_file() and right_path.is_file():
        return [StereoPairFiles(left_path.stem, left_path, right_path)]
    raise ImagePairingError(f"--left and --right must both be files, both folders or both globs ({left}, {right})")


def scene_pairs(folder: Path, prefix: str = "") -> dict[str, StereoPairFiles]:
    """The scene folders `<folder>/<scene>/im0.png` (+ `im1.png`, not checked), by name `<prefix><scene>`."""
    scenes = sorted(path.parent for path in folder.glob(f"*/{SCENE_VIEWS[0]}"))
    return {
        prefix + scene.name: StereoPairFiles(prefix + scene.name, scene / SCENE_VIEWS[0], scene / SCENE_VIEWS[1])
        for scene in scenes
    }


def pair_dataset(folder: Path) -> list[StereoPairFiles]:
    """Pairs of a dataset folder in a known layout (see the module docstring), as the dataset layouts name them."""
    if not folder.is_dir():
        raise ImagePairingError(f"{folder} is not a folder")
    folder_layouts = [KITTI_FOLDERS[year][:2] for year in (2015, 2012)]  # one folder per view, paired by file name
    for left_name, right_name in folder_layouts:
        if (folder / left_name).is_dir() and (folder / right_name).is_dir():
            return pair_folders(folder / left_name, folder / right_name)
    if (folder / SCENE_VIEWS[0]).is_file():  # one scene
        name = folder.resolve().name
        pairs = [StereoPairFiles(name, folder / SCENE_VIEWS[0], folder / SCENE_VIEWS[1])]
    else:
        pairs = list(scene_pairs(folder).values())
    if not pairs:
        layouts = ", ".join(f"{left}/ + {right}/" for left, right in folder_layouts)
        raise ImagePairingError(
            f"No known stereo layout in {folder} (looked for {layouts}, */{' + */'.join(SCENE_VIEWS)})"
        )
    unmatched = [pair.right for pair in pairs if not pair.right.is_file()]
    if unmatched:
        raise ImagePairingError(f"Missing right views: {listing(unmatched)}")
    return pairs


def plan_pair_outputs(
    pairs: list[StereoPairFiles],
    files: Callable[[str, int], dict[str, Path]],
    overwrite: bool,
    extra: Sequence[Path] = (),
    remedy: str = OVERWRITE_REMEDY,
) -> dict[StereoPairFiles, dict[str, Path]]:
    """
    Each pair's output files by kind, `files(name, index)`: refused ([`OutputFileError`]) where two pairs share a
    name, or (see [`~vitas_hf.outputs.plan_outputs`]) where a file would replace an input image or an existing file.
    """
    check_unique_names(pairs)
    inputs = [path for pair in pairs for path in (pair.left, pair.right)]
    planned = plan_outputs([pair.name for pair in pairs], files, inputs, overwrite, extra, remedy)
    return dict(zip(pairs, planned, strict=True))


def check_unique_names(pairs: list[StereoPairFiles]) -> None:
    """Refuses pairs whose outputs would have the same name (the one rule for every command that writes pairs)."""
    names = [pair.name for pair in pairs]
    repeated = sorted({name for name in names if names.count(name) > 1})
    if repeated:
        raise OutputFileError(f"Pairs would write to the same output names: {listing(repeated)}")


__all__ = [
    "GLOB_CHARACTERS",
    "StereoPairFiles",
    "check_unique_names",
    "images_in",
    "output_names",
    "pair_arguments",
    "pair_dataset",
    "pair_folders",
    "pair_globs",
    "plan_pair_outputs",
    "scene_pairs",
]
