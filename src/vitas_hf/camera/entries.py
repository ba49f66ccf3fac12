"""
The entries of calibration files: the one parser of `key=value` and `key: value` text files (Middlebury and ETH3D
`calib.txt`, KITTI's `calib*.txt`), and numbers read from text entries or from the trees of YAML / XML / JSON files
([`~vitas_hf.camera.documents.read_document`]) with one-line errors naming the file and the key.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .calibration import CalibrationError


def read_key_values(path: str | os.PathLike, separator: str = "=") -> dict[str, str]:
    """
    The `key<separator>value` lines of a text file as a dict of stripped strings; other lines are skipped.

    `"="` reads Middlebury / ETH3D `calib.txt` (`cam0`, `cam1`, `doffs`, `baseline`, `width`, `height`, `ndisp`,
    ...), `":"` KITTI's calibration files (`P0`..`P3`, `P_rect_02`, `S_rect_02`, ...).
    """
    entries = {}
    for line in Path(path).read_text().splitlines():
        key, found, value = line.partition(separator)
        if found:
            entries[key.strip()] = value.strip()
    return entries


def parse_numbers(text: str, source: str, key: str, count: int | None = None) -> np.ndarray:
    """
    The numbers of an entry's text (separated by spaces, commas, semicolons or brackets) as float64, `count` of them
    when given.

    Raises:
        CalibrationError: `"<source>: <key> is malformed (not numbers): ..."` or `"... needs <count> numbers, got N"`.
    """
    try:
        values = np.array([float(value) for value in re.split(r"[\s,;\[\]]+", text.strip()) if value], np.float64)
    except ValueError:
        raise CalibrationError(f"{source}: {key} is malformed (not numbers): {text.strip()[:60]!r}") from None
    if count is not None and values.size != count:
        raise CalibrationError(f"{source}: {key} needs {count} numbers, got {values.size}")
    return values


def number_entry(entries: Mapping[str, str], key: str, source: str, count: int | None = None) -> np.ndarray:
    """[`parse_numbers`] of `entries[key]`; `"<source>: no <key> entry"` when it is missing."""
    if key not in entries:
        raise CalibrationError(f"{source}: no {key} entry")
    return parse_numbers(entries[key], source, key, count)


def _tree_numbers(value: Any) -> np.ndarray:
    """A tree value as float64: a number, a (nested) list of numbers, or a matrix dict (`data`, `rows`, `cols`)."""
    if isinstance(value, dict):
        if "data" not in value:
            raise ValueError("a mapping without data")
        data = _tree_numbers(value["data"]).reshape(-1)
        if "rows" in value and "cols" in value:
            data = data.reshape(int(value["rows"]), int(value["cols"]))
        return data
    if isinstance(value, bool) or value is None:
        raise ValueError(f"{value!r} is not a number")
    # Numbers as strings too: PyYAML (YAML 1.1) reads yaml-cpp's "1e-05" as one.
    return np.atleast_1d(np.array(value, dtype=np.float64))


def array_entry(
    tree: Mapping[str, Any], keys: str | tuple[str, ...], source: str, count: int | None = None, optional: bool = False
) -> np.ndarray | None:
    """
    The first of `keys` found in a file's tree as a float64 array ([`_tree_numbers`]'s forms), with `count` values
    when given; None for a missing `optional` entry.

    Raises:
        CalibrationError: `"<source>: no K1, M1 or cameraMatrix1 entry"`, `"<source>: K1 is malformed (...)"` or
            `"<source>: K1 needs 9 numbers, got 6"`.
    """
    keys = (keys,) if isinstance(keys, str) else keys
    for key in keys:
        if tree.get(key) is not None:
            try:
                values = _tree_numbers(tree[key])
            except (TypeError, ValueError) as error:
                message = " ".join(str(error).split())[:80]
                raise CalibrationError(f"{source}: {key} is malformed ({message})") from None
            if count is not None and values.size != count:
                raise CalibrationError(f"{source}: {key} needs {count} numbers, got {values.size}")
            return values
    if optional:
        return None
    names = ", ".join(keys[:-1]) + f" or {keys[-1]}" if len(keys) > 1 else keys[0]
    raise CalibrationError(f"{source}: no {names} entry")


__all__ = ["array_entry", "number_entry", "parse_numbers", "read_key_values"]
