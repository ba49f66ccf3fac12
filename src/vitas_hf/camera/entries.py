"""
The entries of calibration files: the one parser of `key=value` and `key: value` text files (Middlebury and ETH3D
`calib.txt`, KITTI's `calib*.txt`), and numbers read from entries with one-line errors naming the file and the key.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from pathlib import Path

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


__all__ = ["number_entry", "parse_numbers", "read_key_values"]
