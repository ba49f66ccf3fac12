"""
Point clouds from disparity: 3D points in the rectified left camera's frame, and PLY files.

[`disparity_to_points`] reprojects a disparity map through the rectified camera's `Q` (OpenCV's convention: x right,
y down, z forward, metres). [`write_ply`] writes binary little-endian PLY (`x y z` float32, `red green blue` uchar,
as in Paul Bourke's PLY specification), which Open3D, MeshLab and CloudCompare open; [`read_ply`] reads such vertex
files back.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from ..errors import PlyFileError
from .calibration import RectifiedCalibration

PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
"""PLY scalar types (the specification's names and their sized aliases) as numpy type codes, without byte order."""
PLY_FORMATS = {"binary_little_endian": "<", "binary_big_endian": ">"}


def disparity_to_points(
    disparity: np.ndarray | torch.Tensor,
    calibration: RectifiedCalibration | np.ndarray,
    valid_mask: np.ndarray | torch.Tensor | None = None,
    colors: np.ndarray | None = None,
    max_depth: float | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """
    The 3D points of a disparity map, in metres in the rectified left camera's frame.

    Args:
        disparity: (H, W) disparity in pixels of the rectified left view.
        calibration: the [`RectifiedCalibration`] of the pair, or its (4, 4) reprojection matrix `Q`
            (`Q @ [x, y, d, 1]` is the homogeneous point).
        valid_mask: (H, W) bool, pixels to keep (e.g. the pipeline's `valid_mask`); default all.
        colors: (H, W, 3) uint8 colours of the left view, one per kept point.
        max_depth: drop points farther than this (metres, along z).

    Returns:
        `(points, colours)`: float32 (N, 3) and uint8 (N, 3) (None without `colors`), in row-major pixel order.
        Pixels without a finite point in front of the camera (`d + doffs <= 0`) are dropped.
    """
    if isinstance(disparity, torch.Tensor):
        disparity = disparity.detach().float().cpu().numpy()
    disparity = np.asarray(disparity, dtype=np.float64)
    if disparity.ndim != 2:
        raise ValueError(f"disparity must be (H, W), got shape {disparity.shape}")
    height, width = disparity.shape
    q = calibration.Q if isinstance(calibration, RectifiedCalibration) else np.asarray(calibration, np.float64)
    if q.shape != (4, 4):
        raise ValueError(f"Q must be a 4x4 matrix, got shape {q.shape}")
    keep = np.isfinite(disparity)
    if valid_mask is not None:
        valid_mask = valid_mask.cpu().numpy() if isinstance(valid_mask, torch.Tensor) else np.asarray(valid_mask)
        if valid_mask.shape != disparity.shape:
            raise ValueError(f"valid_mask has shape {valid_mask.shape}, the disparity {disparity.shape}")
        keep &= valid_mask.astype(bool)
    rows, columns = np.nonzero(keep)
    pixels = np.stack([columns, rows, disparity[rows, columns], np.ones(rows.size)], axis=1)  # (N, 4)
    homogeneous = pixels @ q.T
    scale = homogeneous[:, 3]
    in_front = scale > 0
    points = homogeneous[in_front, :3] / scale[in_front, None]
    rows, columns = rows[in_front], columns[in_front]
    if max_depth is not None:
        near = points[:, 2] <= max_depth
        points, rows, columns = points[near], rows[near], columns[near]
    if colors is None:
        return points.astype(np.float32), None
    colors = np.asarray(colors)
    if colors.shape[:2] != (height, width) or colors.ndim != 3 or colors.shape[2] < 3 or colors.dtype != np.uint8:
        raise ValueError(
            f"colors must be (H, W, 3) uint8 of the disparity's {height}x{width}, got {colors.shape} {colors.dtype}"
        )
    return points.astype(np.float32), colors[rows, columns, :3]


def _vertex_dtype(with_colours: bool) -> np.dtype:
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    return np.dtype(fields + ([("red", "u1"), ("green", "u1"), ("blue", "u1")] if with_colours else []))


def write_ply(path: str | os.PathLike, points: np.ndarray, colors: np.ndarray | None = None) -> None:
    """
    Writes points as a binary little-endian PLY vertex list: `x y z` float32 and, with `colors`, `red green blue`
    uchar per vertex.

    Args:
        path: the file to write (replaced if it exists; the command line checks `--overwrite` first).
        points: (N, 3) coordinates.
        colors: (N, 3) uint8 colours, or None.
    """
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got shape {points.shape}")
    vertices = np.empty(len(points), dtype=_vertex_dtype(colors is not None))
    vertices["x"], vertices["y"], vertices["z"] = points.T
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != points.shape or colors.dtype != np.uint8:
            raise ValueError(f"colors must be (N, 3) uint8 like the points, got {colors.shape} {colors.dtype}")
        vertices["red"], vertices["green"], vertices["blue"] = colors.T
    properties = "".join(
        f"property {'float' if vertices.dtype[name].kind == 'f' else 'uchar'} {name}\n"
        for name in vertices.dtype.names
    )
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        "comment vitas-hf point cloud: metres, rectified left camera frame (x right, y down, z forward)\n"
        f"element vertex {len(vertices)}\n{properties}end_header\n"
    )
    with open(path, "wb") as file:
        file.write(header.encode("ascii"))
        file.write(vertices.tobytes())


def read_ply(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """
    Reads the vertices of a binary PLY file (little- or big-endian, scalar properties only, as [`write_ply`] writes
    and as most point clouds are): a dict from property name to a (N,) array.
    """
    data = Path(path).read_bytes()
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise PlyFileError(f"{path}: not a PLY file (no 'ply' magic or no end_header)")
    body_start = data.index(b"\n", end) + 1
    lines = [line.strip() for line in data[:end].decode("ascii", errors="replace").splitlines()]
    byte_order, elements = None, []
    for line in lines[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            if words[1] not in PLY_FORMATS:
                raise PlyFileError(f"{path}: format {words[1]} is not supported (binary PLY only)")
            byte_order = PLY_FORMATS[words[1]]
        elif words[0] == "element":
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property":
            if words[1] == "list" or words[1] not in PLY_TYPES or not elements:
                raise PlyFileError(f"{path}: property {' '.join(words[1:])} is not supported (scalars only)")
            elements[-1][2].append((words[2], byte_order + PLY_TYPES[words[1]]))
    if byte_order is None or not elements or elements[0][0] != "vertex":
        raise PlyFileError(f"{path}: no format line or no vertex element first")
    _, count, fields = elements[0]
    dtype = np.dtype(fields)
    if len(data) - body_start < count * dtype.itemsize:
        raise PlyFileError(f"{path}: truncated ({count} vertices of {dtype.itemsize} bytes announced)")
    vertices = np.frombuffer(data, dtype=dtype, count=count, offset=body_start)
    return {name: vertices[name].copy() for name in dtype.names}


__all__ = ["PlyFileError", "disparity_to_points", "read_ply", "write_ply"]
