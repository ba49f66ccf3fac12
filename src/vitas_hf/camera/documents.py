"""
YAML, XML and JSON calibration files as plain trees (dicts, lists, numbers, strings), whichever tool wrote them.

An OpenCV `cv2.FileStorage` file and a PyYAML / yaml-cpp one (ROS `camera_info`, Kalibr `camchain.yaml`) read to the
same kind of tree: an `opencv-matrix` is a dict of `rows`, `cols`, `dt` and `data`, as ROS writes its matrices. JSON
is read with `json`; XML with OpenCV; YAML with OpenCV when it starts with OpenCV's `%YAML` line, else with PyYAML,
each falling back on the other (OpenCV's YAML parser rejects block lists, PyYAML rejects OpenCV's `%YAML:1.0`).
Failures are one line naming the file: OpenCV 5 raises `SystemError` (from the `cv2.error` it sets) for files it
cannot parse, with a two-line text; both are caught here and cut to the parser's line number and problem.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import cv2
import yaml

from .calibration import CalibrationError

DOCUMENT_SUFFIXES = (".yaml", ".yml", ".xml", ".json")


def opencv_error_text(error: BaseException) -> str:
    """
    One line of an OpenCV error: `"line 5: Invalid input"` for a parse error, else the failed check and function.
    A `SystemError` raised by OpenCV 5's bindings is described by the `cv2.error` it chains.
    """
    if isinstance(error, SystemError) and isinstance(error.__cause__ or error.__context__, cv2.error):
        error = error.__cause__ or error.__context__
    if not isinstance(error, cv2.error):
        return " ".join(str(error).split())
    where = re.search(r"\((\d+)\): (.*)$", error.func or "")
    if where:
        return f"line {where.group(1)}: {where.group(2).strip()}"
    return f"{' '.join(str(error.err).split())} failed in {error.func}"


def _node_value(node: cv2.FileNode) -> Any:
    if node.isMap():
        return {key: _node_value(node.getNode(key)) for key in node.keys()}
    if node.isSeq():
        return [_node_value(node.at(index)) for index in range(node.size())]
    if node.isInt():
        return int(node.real())
    if node.isReal():
        return node.real()
    if node.isString():
        return node.string()
    return None


def _read_with_opencv(path: Path) -> Any:
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as error:
        raise CalibrationError(
            f"{path}: not a readable OpenCV FileStorage file ({opencv_error_text(error)})"
        ) from None
    if not storage.isOpened():
        raise CalibrationError(f"{path}: not a readable OpenCV FileStorage file (YAML, XML or JSON)")
    try:
        return _node_value(storage.root())
    finally:
        storage.release()


def _read_with_pyyaml(path: Path, text: str) -> Any:
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        problem = getattr(error, "problem", None) or type(error).__name__
        where = f"line {mark.line + 1}: " if mark is not None else ""
        raise CalibrationError(f"{path}: not a readable YAML file ({where}{problem})") from None


def read_document(path: Path) -> dict[str, Any]:
    """
    The top-level entries of a `.yaml`, `.yml`, `.xml` or `.json` file.

    Raises:
        CalibrationError: one line naming the file: empty, not parseable (the parser's line and problem), not text,
            or not a mapping of named entries at the top (a JSON list, a YAML scalar).
    """
    if path.stat().st_size == 0:
        raise CalibrationError(f"{path}: the file is empty")
    suffix = path.suffix.lower()
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise CalibrationError(f"{path}: not a text file") from None
    if suffix == ".json":
        try:
            tree = json.loads(text)
        except json.JSONDecodeError as error:
            raise CalibrationError(f"{path}: not valid JSON ({error})") from None
    elif suffix == ".xml":
        tree = _read_with_opencv(path)
    else:
        readers = [lambda: _read_with_opencv(path), lambda: _read_with_pyyaml(path, text)]
        if not text.lstrip().startswith("%YAML"):
            readers.reverse()
        try:
            tree = readers[0]()
        except CalibrationError as first_error:
            try:
                tree = readers[1]()
            except CalibrationError:
                raise first_error from None
    if not isinstance(tree, dict):
        kind = "a list" if isinstance(tree, list) else "no entries" if tree is None else f"a {type(tree).__name__}"
        raise CalibrationError(f"{path}: not a mapping of named entries at the top (it holds {kind})")
    return tree


__all__ = ["DOCUMENT_SUFFIXES", "opencv_error_text", "read_document"]
