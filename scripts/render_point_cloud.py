"""
Renders a PLY point cloud written by `vitas-hf predict --save-ply` to a PNG, with OpenCV only (for the docs; not part
of the library): the points seen by a virtual camera turned `--yaw` degrees about the cloud's centre, drawn far to
near as small squares in their colours.

    python scripts/render_point_cloud.py predictions/Motorcycle.ply docs/images/motorcycle_point_cloud.png
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np

from vitas_hf.pointcloud import read_ply


def render(points: np.ndarray, colours: np.ndarray, size: tuple[int, int], yaw: float, pitch: float) -> np.ndarray:
    """An (H, W, 3) uint8 RGB picture of (N, 3) points in camera coordinates (x right, y down, z forward)."""
    centre = np.median(points, axis=0)
    turn = cv2.Rodrigues(np.radians([pitch, yaw, 0.0]))[0]
    seen = (points - centre) @ turn.T
    seen[:, 2] += 1.5 * np.percentile(np.linalg.norm(seen, axis=1), 95)  # the virtual camera, in front of the cloud
    projected = seen[:, :2] / seen[:, 2:]
    low, high = np.percentile(projected, [0.5, 99.5], axis=0)  # fit the cloud (but a few stray points) in the frame
    scale = 0.92 * min(size[0] / (high[0] - low[0]), size[1] / (high[1] - low[1]))
    pixels = (projected - (low + high) / 2) * scale + np.array(size) / 2
    picture = np.full((size[1], size[0], 3), 255, np.uint8)
    order = np.argsort(-seen[:, 2])  # far first: near points cover them
    columns, rows = np.round(pixels[order]).astype(int).T
    inside = (columns >= 1) & (columns < size[0] - 1) & (rows >= 1) & (rows < size[1] - 1) & (seen[order, 2] > 0)
    columns, rows, drawn = columns[inside], rows[inside], colours[order][inside]
    for row_offset in (-1, 0, 1):  # 3 x 3 squares
        for column_offset in (-1, 0, 1):
            picture[rows + row_offset, columns + column_offset] = drawn
    return picture


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("ply")
    parser.add_argument("png")
    parser.add_argument("--width", type=int, default=720)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--yaw", type=float, default=-25.0, help="degrees, turning the view about the vertical axis")
    parser.add_argument("--pitch", type=float, default=20.0, help="degrees, looking down from above (positive) or up")
    args = parser.parse_args()
    vertices = read_ply(args.ply)
    points = np.stack([vertices[name] for name in "xyz"], axis=1).astype(np.float64)
    colours = np.stack([vertices[name] for name in ("red", "green", "blue")], axis=1)
    picture = render(points, colours, (args.width, args.height), args.yaw, args.pitch)
    cv2.imwrite(args.png, cv2.cvtColor(picture, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"{len(points)} points -> {args.png}")


if __name__ == "__main__":
    main()
