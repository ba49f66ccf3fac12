"""
The point cloud the app's 3D view shows: a bounded share of the points, written as a glTF binary (`.glb`) of points.

Gradio's `Model3D` renders with Babylon.js, whose glTF loader draws a primitive of mode 0 (`POINTS`) as a point
cloud. The file holds one mesh of one such primitive: `POSITION` (float32) and `COLOR_0` (float32 linear RGB, the
left view's colours), with an unlit material (`KHR_materials_unlit`) so that the colours show as they are, not lit.
glTF's frame is y up with the camera looking along -z, so the rectified camera's (x right, y down, z forward)
becomes (x, -y, -z).
"""

from __future__ import annotations

import json
import os
import struct

import numpy as np

MAX_VIEW_POINTS = 100_000
"""The 3D view shows at most this many points (a random share of the cloud), so that the page stays responsive."""
VIEW_DEPTH_PERCENTILE = 98.0
"""The 3D view leaves out the points beyond this percentile of depth: a few far outliers would shrink the scene."""

GLB_MAGIC, JSON_CHUNK, BIN_CHUNK = 0x46546C67, 0x4E4F534A, 0x004E4942
FLOAT, ARRAY_BUFFER, POINTS = 5126, 34962, 0


def view_points(
    points: np.ndarray, colors: np.ndarray, max_points: int = MAX_VIEW_POINTS, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """
    The points the 3D view shows: those up to [`VIEW_DEPTH_PERCENTILE`] of depth, at most `max_points` of them
    (a random choice, kept in their order).

    Args:
        points: (N, 3) float32 in the rectified left camera's frame (metres, z forward).
        colors: (N, 3) uint8.
    """
    if len(points):
        near = points[:, 2] <= np.percentile(points[:, 2], VIEW_DEPTH_PERCENTILE)
        points, colors = points[near], colors[near]
    if len(points) > max_points:
        chosen = np.sort(np.random.default_rng(seed).choice(len(points), max_points, replace=False))
        points, colors = points[chosen], colors[chosen]
    return points, colors


def srgb_to_linear(colors: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 sRGB colours as (N, 3) float32 linear RGB in [0, 1], as glTF's `COLOR_0` holds them."""
    values = colors.astype(np.float32) / 255
    return np.where(values <= 0.04045, values / 12.92, ((values + 0.055) / 1.055) ** 2.4).astype(np.float32)


def write_points_glb(path: str | os.PathLike, points: np.ndarray, colors: np.ndarray) -> None:
    """
    Writes points as a glTF 2.0 binary file of one `POINTS` primitive (see the module docstring).

    Args:
        path: the file to write.
        points: (N, 3) coordinates in the rectified left camera's frame (x right, y down, z forward).
        colors: (N, 3) uint8 sRGB colours.
    """
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 3 or colors.shape != points.shape:
        raise ValueError(f"points and colors must be (N, 3) each, got {points.shape} and {colors.shape}")
    positions = np.ascontiguousarray(points * np.array([1, -1, -1], dtype=np.float32))
    body = positions.tobytes() + srgb_to_linear(colors).tobytes()
    size = positions.nbytes
    count = len(points)
    bounds = (positions.min(axis=0), positions.max(axis=0)) if count else (np.zeros(3), np.zeros(3))
    document = {
        "asset": {"version": "2.0", "generator": "vitas-hf"},
        "extensionsUsed": ["KHR_materials_unlit"],
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0}],
        "materials": [{"pbrMetallicRoughness": {"baseColorFactor": [1, 1, 1, 1]}, "extensions": {"KHR_materials_unlit": {}}}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "COLOR_0": 1}, "material": 0, "mode": POINTS}]}],
        "buffers": [{"byteLength": len(body)}],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": size, "target": ARRAY_BUFFER},
            {"buffer": 0, "byteOffset": size, "byteLength": size, "target": ARRAY_BUFFER},
        ],
        "accessors": [
            {"bufferView": 0, "componentType": FLOAT, "count": count, "type": "VEC3",
             "min": [float(value) for value in bounds[0]], "max": [float(value) for value in bounds[1]]},
            {"bufferView": 1, "componentType": FLOAT, "count": count, "type": "VEC3"},
        ],
    }  # fmt: skip
    text = json.dumps(document, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)  # chunks are 4-byte aligned: JSON padded with spaces, the binary with zeros
    body += b"\0" * (-len(body) % 4)
    chunks = struct.pack("<II", len(text), JSON_CHUNK) + text + struct.pack("<II", len(body), BIN_CHUNK) + body
    with open(path, "wb") as file:
        file.write(struct.pack("<III", GLB_MAGIC, 2, 12 + len(chunks)) + chunks)


__all__ = ["MAX_VIEW_POINTS", "VIEW_DEPTH_PERCENTILE", "srgb_to_linear", "view_points", "write_points_glb"]
