"""
Synthetic stereo pairs with exact ground truth, rendered on the fly from a seed.

A scene is a stack of layers in the left view's image plane, each with a planar disparity
`d(x, y) = a * x + b * y + c` (fronto-parallel when `a = b = 0`, slanted otherwise): a background plane that covers
the view, in many scenes a ground plane below a horizon (a floor or a road: disparity growing towards the bottom of
the view, its texture foreshortened as perspective does), and many foreground objects (polygons, ellipses, rings,
blobs, thin bars and wires) at random depths.
Layers are painted far to near (painter's order), so occlusions, disocclusions and half-occluded regions are real.

Each layer's texture and mask live in left-view coordinates. The left view samples them at its pixel centres; the
right view at `x_left = (x_right + b * y + c) / (1 - a)`, the exact inverse of `x_right = x_left - d(x_left, y)`,
by bilinear sampling (sub-pixel, never rounded). The left-view disparity is that of the front-most layer with
coverage > 0.5 at each pixel; every pixel is valid. A pixel is non-occluded when its point lands inside the right
view on the same layer.

Textures come from real photographs (those scikit-image ships, `stereo_motorcycle` excluded: it is an evaluation
pair; plus any folder of images you give) and procedural ones (multi-scale noise, stripes, checkers, nearly
textureless patches). Each view then gets its own photometric change (gain, gamma, blur, noise).

    >>> generator = SyntheticStereoGenerator(SyntheticSceneConfig(height=256, width=512))
    >>> scene = generator.render(seed=0)
    >>> scene.left.shape, scene.disparity.max() <= 128
    ((256, 512, 3), True)
"""

from __future__ import annotations

import functools
import json
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import datasets
import numpy as np
from transformers.utils import logging

from .io import ImageFileError, read_image

logger = logging.get_logger(__name__)

PHOTO_TEXTURES = (
    "astronaut",
    "brick",
    "camera",
    "cell",
    "chelsea",
    "clock",
    "coffee",
    "coins",
    "grass",
    "gravel",
    "hubble_deep_field",
    "immunohistochemistry",
    "moon",
    "page",
    "retina",
    "rocket",
    "text",
)
"""scikit-image's bundled photographs used as textures. Never `stereo_motorcycle`: it is an evaluation pair."""

TEXTURE_KINDS = ("photo", "noise", "stripes", "checkers", "flat")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


@dataclass(frozen=True)
class SyntheticSceneConfig:
    """
    What synthetic scenes look like.

    Args:
        height, width: image size in pixels.
        max_disparity: the largest disparity in a scene (each scene draws its own range up to it).
        min_disparity_range: each scene's largest disparity is drawn from `[min_disparity_range, max_disparity]`.
        num_objects: (min, max) foreground objects per scene.
        object_size: (min, max) object size as a fraction of the image's shorter side (drawn log-uniformly).
        max_slant: largest disparity gradient `|a|`, `|b|` (pixels of disparity per pixel) of a slanted layer.
        slanted_prob: probability that a layer is slanted rather than fronto-parallel.
        ground_prob: probability that a scene has a ground plane below a horizon.
        max_ground_slope: largest vertical disparity gradient of the ground plane (pixels per row).
        texture_probs: probabilities of the texture kinds `photo`, `noise`, `stripes`, `checkers`, `flat`
            (photo falls back to noise when no photograph is available).
        photometric: give each view its own gain, gamma, blur and noise.
    """

    height: int = 320
    width: int = 640
    max_disparity: float = 128.0
    min_disparity_range: float = 24.0
    num_objects: tuple[int, int] = (10, 40)
    object_size: tuple[float, float] = (0.03, 0.6)
    max_slant: float = 0.15
    slanted_prob: float = 0.5
    ground_prob: float = 0.5
    max_ground_slope: float = 0.6
    texture_probs: tuple[float, ...] = (0.45, 0.25, 0.1, 0.08, 0.12)
    photometric: bool = True

    def __post_init__(self):
        if self.height < 16 or self.width < 16:
            raise ValueError(f"synthetic scenes need at least 16x16 pixels, got {self.height}x{self.width}")
        if not 0 < self.min_disparity_range <= self.max_disparity:
            raise ValueError(
                f"need 0 < min_disparity_range ({self.min_disparity_range}) <= max_disparity ({self.max_disparity})"
            )
        if (
            len(self.texture_probs) != len(TEXTURE_KINDS)
            or min(self.texture_probs) < 0
            or sum(self.texture_probs) <= 0
        ):
            raise ValueError(f"texture_probs needs {len(TEXTURE_KINDS)} non-negative weights for {TEXTURE_KINDS}")
        if not 0 <= self.max_slant < 0.5:
            raise ValueError(f"max_slant must be in [0, 0.5), got {self.max_slant}")
        if not 0 <= self.ground_prob <= 1 or self.max_ground_slope < 0:
            raise ValueError(
                f"need 0 <= ground_prob <= 1 and max_ground_slope >= 0, got {self.ground_prob}, {self.max_ground_slope}"
            )


@dataclass
class SyntheticStereoScene:
    """
    One rendered pair.

    Attributes:
        left, right: (H, W, 3) uint8 RGB views.
        disparity: (H, W) float32 left-view disparity in pixels (>= 0).
        valid: (H, W) bool, everywhere True.
        noc_valid: (H, W) bool, True where the left pixel's point is seen, on the same layer, in the right view.
        left_layers, right_layers: (H, W) int16 index of the front-most layer (0 = background, higher = nearer).
    """

    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray
    valid: np.ndarray
    noc_valid: np.ndarray
    left_layers: np.ndarray
    right_layers: np.ndarray


@dataclass
class _Layer:
    """A layer in left-view coordinates: a box `[y0, y0 + h) x [x0, x0 + w)`, its mask, texture and plane."""

    y0: int
    x0: int
    mask: np.ndarray  # (h, w) float32 coverage in [0, 1]
    texture: np.ndarray  # (h, w, 3) float32 in [0, 255]
    plane: tuple[float, float, float]  # (a, b, c): d = a * x + b * y + c in global left coordinates


@functools.lru_cache(maxsize=8)
def load_texture_photos(texture_dir: str | None = None) -> tuple[np.ndarray, ...]:
    """
    The photographs used as textures, (H, W, 3) uint8 each: scikit-image's bundled ones ([`PHOTO_TEXTURES`], when
    scikit-image is installed) and every image in `texture_dir`. Empty when neither gives any.
    """
    photos = []
    try:
        from skimage import data as skimage_data
    except ImportError:
        skimage_data = None
        logger.warning(
            "scikit-image is not installed: synthetic scenes get no photographic textures (procedural ones only); "
            "`pip install vitas-hf[train]` brings them"
        )
    if skimage_data is not None:
        for name in PHOTO_TEXTURES:
            image = np.asarray(getattr(skimage_data, name)())
            photos.append(np.repeat(image[..., None], 3, axis=2) if image.ndim == 2 else image[..., :3])
    if texture_dir is not None:
        folder = Path(texture_dir)
        if not folder.is_dir():
            raise ValueError(f"texture folder {texture_dir!r} does not exist")
        for path in sorted(p for p in folder.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES):
            if "motorcycle" in path.name.lower():
                raise ValueError(f"{path} looks like the Motorcycle evaluation pair; it must not be a texture")
            try:
                photos.append(read_image(path))
            except ImageFileError as error:
                raise ValueError(f"texture folder {texture_dir!r}: {error}") from error
    return tuple(np.ascontiguousarray(photo, dtype=np.uint8) for photo in photos)


class SyntheticStereoGenerator:
    """
    Renders [`SyntheticStereoScene`]s; the same seed gives the same scene.

    Args:
        config: what the scenes look like.
        texture_photos: photographs to texture with (default: [`load_texture_photos`]).
    """

    def __init__(
        self, config: SyntheticSceneConfig | None = None, texture_photos: tuple[np.ndarray, ...] | None = None
    ):
        self.config = config or SyntheticSceneConfig()
        self.photos = load_texture_photos() if texture_photos is None else tuple(texture_photos)

    def render(self, seed: int | tuple[int, ...], photometric: bool | None = None) -> SyntheticStereoScene:
        """
        The scene of `seed` (an int or a tuple of ints). `photometric=False` gives the same scene without the
        per-view photometric change (the geometry and textures do not depend on it).
        """
        config = self.config
        geometry_seed, photometric_seed = np.random.SeedSequence(seed).spawn(2)
        rng = np.random.default_rng(geometry_seed)
        layers = self._scene_layers(rng)
        height, width = config.height, config.width
        left, left_disparity, left_layers = self._composite_left(layers)
        right, right_layers = self._composite_right(layers)

        xs = np.arange(width, dtype=np.float32)[None, :]
        right_x = np.rint(xs - left_disparity).astype(np.int64)
        inside = right_x >= 0
        rows = np.arange(height)[:, None]
        seen_layer = right_layers[rows, np.clip(right_x, 0, width - 1)]
        noc_valid = inside & (seen_layer == left_layers)

        if config.photometric if photometric is None else photometric:
            photo_rng = np.random.default_rng(photometric_seed)
            left, right = _photometric_change(left, photo_rng), _photometric_change(right, photo_rng)
        return SyntheticStereoScene(
            left=np.clip(np.rint(left), 0, 255).astype(np.uint8),
            right=np.clip(np.rint(right), 0, 255).astype(np.uint8),
            disparity=left_disparity,
            valid=np.ones((height, width), dtype=bool),
            noc_valid=noc_valid,
            left_layers=left_layers,
            right_layers=right_layers,
        )

    # Scene layout ---------------------------------------------------------------------------------------------------

    def _scene_layers(self, rng: np.random.Generator) -> list[_Layer]:
        config = self.config
        height, width = config.height, config.width
        scene_max = rng.uniform(config.min_disparity_range, config.max_disparity)
        # Background: a plane over the whole canvas (the right view sees up to `scene_max` px beyond the left's edge).
        canvas_width = width + math.ceil(scene_max) + 2
        background_disparity = rng.uniform(0.0, 0.35) * scene_max
        background_plane = self._plane(rng, (height / 2, width / 2), background_disparity, (0, 0.5 * scene_max))
        layers = [_Layer(0, 0, np.ones((height, canvas_width), np.float32), None, background_plane)]
        layers[0].texture = self._texture(rng, (height, canvas_width))
        if rng.random() < config.ground_prob:
            layers.append(self._ground_layer(rng, background_plane, scene_max, canvas_width))
        support = [layer.plane for layer in layers]

        objects = []
        short_side = min(height, width)
        for _ in range(rng.integers(config.num_objects[0], config.num_objects[1] + 1)):
            low, high = np.log(config.object_size)
            size = short_side * np.exp(rng.uniform(low, high)) * rng.uniform(0.6, 1.4, size=2)
            box_h, box_w = max(3, int(size[0])), max(3, int(size[1]))
            y0 = int(rng.integers(-box_h // 2, height - box_h // 2))
            x0 = int(rng.integers(-box_w // 2, canvas_width - box_w // 2))
            centre = (y0 + box_h / 2, x0 + box_w / 2)
            floor = min(max(self._plane_value(plane, centre) for plane in support), scene_max)
            disparity = rng.uniform(floor, scene_max)
            objects.append((disparity, y0, x0, box_h, box_w, centre))
        for disparity, y0, x0, box_h, box_w, centre in sorted(objects):  # far to near: the painter's order
            mask = _object_mask(rng, box_h, box_w)
            y1, x1 = min(y0 + box_h, height), min(x0 + box_w, canvas_width)
            mask = mask[max(0, -y0) : y1 - y0, max(0, -x0) : x1 - x0]
            y0, x0 = max(0, y0), max(0, x0)
            if mask.size == 0 or mask.max() < 0.5:
                continue
            plane = self._plane(rng, centre, disparity, (0, scene_max))
            layers.append(_Layer(y0, x0, mask, self._texture(rng, mask.shape), plane))
        return layers

    def _ground_layer(
        self, rng: np.random.Generator, background: tuple[float, float, float], scene_max: float, canvas_width: int
    ) -> _Layer:
        """A floor or road: a plane from the background's disparity at a horizon row to up to `scene_max` at the
        bottom, over the canvas' width, its texture compressed towards the horizon as `1 / disparity` (depth)."""
        height, width = self.config.height, self.config.width
        horizon = rng.uniform(0.15, 0.7) * height
        horizon_disparity = max(0.0, self._plane_value(background, (horizon, width / 2)))
        bottom_disparity = rng.uniform(max(horizon_disparity, 0.5 * scene_max), scene_max)
        slope = min((bottom_disparity - horizon_disparity) / (height - horizon), self.config.max_ground_slope)
        tilt_limit = min(horizon_disparity, scene_max - horizon_disparity - slope * (height - horizon))
        tilt = rng.uniform(-1, 1) * min(0.03, max(0.0, tilt_limit) / canvas_width)
        plane = (tilt, slope, horizon_disparity - tilt * width / 2 - slope * horizon)

        y0 = int(horizon)
        rows = np.arange(y0, height, dtype=np.float32)
        mask = np.ones((height - y0, canvas_width), np.float32)
        mask[0] = y0 + 1 - horizon  # the horizon row is partly covered
        # Texture rows at equal steps of depth (1 / disparity): far rows are squeezed, near rows stretched.
        texture_height = 2 * (height - y0)
        inverse = 1.0 / np.maximum(horizon_disparity + slope * (rows + 0.5 - horizon), 1.0)
        span = max(inverse.max() - inverse.min(), 1e-6)
        map_y = ((inverse.max() - inverse) / span * (texture_height - 1)).astype(np.float32)
        texture = self._texture(rng, (texture_height, canvas_width))
        map_x = np.broadcast_to(np.arange(canvas_width, dtype=np.float32)[None, :], mask.shape)
        map_y = np.ascontiguousarray(np.broadcast_to(map_y[:, None], mask.shape))
        texture = cv2.remap(
            texture, np.ascontiguousarray(map_x), map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
        )
        return _Layer(y0, 0, mask, texture, plane)

    def _plane(
        self, rng: np.random.Generator, centre: tuple[float, float], disparity: float, limits: tuple[float, float]
    ) -> tuple[float, float, float]:
        """A plane through `disparity` at `centre` (y, x), slanted with probability `slanted_prob`, kept within
        `limits` over the image by shrinking the slant."""
        a = b = 0.0
        if rng.random() < self.config.slanted_prob:
            a, b = rng.uniform(-self.config.max_slant, self.config.max_slant, size=2)
            corners = [(y, x) for y in (0, self.config.height) for x in (0, self.config.width)]
            for _ in range(8):
                values = [disparity + a * (x - centre[1]) + b * (y - centre[0]) for y, x in corners]
                if limits[0] <= min(values) and max(values) <= limits[1]:
                    break
                a, b = a / 2, b / 2
            else:
                a = b = 0.0
        return float(a), float(b), float(disparity - a * centre[1] - b * centre[0])

    @staticmethod
    def _plane_value(plane: tuple[float, float, float], point: tuple[float, float]) -> float:
        a, b, c = plane
        return a * point[1] + b * point[0] + c

    # Textures -------------------------------------------------------------------------------------------------------

    def _texture(self, rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
        """A (h, w, 3) float32 texture in [0, 255], band-limited a little so that bilinear resampling is faithful."""
        probs = np.asarray(self.config.texture_probs, dtype=np.float64)
        kind = TEXTURE_KINDS[rng.choice(len(TEXTURE_KINDS), p=probs / probs.sum())]
        if kind == "photo" and not self.photos:
            kind = "noise"
        height, width = shape
        if kind == "photo":
            texture = _photo_texture(rng, self.photos[rng.integers(len(self.photos))], shape)
        elif kind == "noise":
            texture = _noise_texture(rng, shape)
        elif kind in ("stripes", "checkers"):
            yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
            angle = rng.uniform(0, np.pi)
            u = xx * math.cos(angle) + yy * math.sin(angle)
            v = -xx * math.sin(angle) + yy * math.cos(angle)
            period = rng.uniform(3, 40)
            if kind == "stripes":
                pattern = 0.5 + 0.5 * np.sin(2 * np.pi * u / period)
            else:
                pattern = ((np.floor(u / period) + np.floor(v / period)) % 2).astype(np.float32)
            colors = rng.uniform(0, 255, size=(2, 3)).astype(np.float32)
            texture = colors[0] + pattern[..., None] * (colors[1] - colors[0])
        else:  # nearly textureless: a colour, a faint gradient and faint noise
            yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
            gradient = rng.uniform(-0.1, 0.1) * xx + rng.uniform(-0.1, 0.1) * yy
            texture = rng.uniform(20, 235, size=3).astype(np.float32) + gradient[..., None]
            texture = texture + rng.normal(0, rng.uniform(0, 1.5), size=(height, width, 1)).astype(np.float32)
        if rng.random() < 0.5:  # smooth shading across the surface, the same in both views
            yy, xx = np.mgrid[-1 : 1 : height * 1j, -1 : 1 : width * 1j].astype(np.float32)
            texture = texture * (1 + rng.uniform(-0.3, 0.3) * xx + rng.uniform(-0.3, 0.3) * yy)[..., None]
        texture = cv2.GaussianBlur(np.ascontiguousarray(texture, dtype=np.float32), (0, 0), 0.6)
        return np.clip(texture, 0, 255).reshape(height, width, 3)

    # Compositing ----------------------------------------------------------------------------------------------------

    def _composite_left(self, layers: list[_Layer]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        height, width = self.config.height, self.config.width
        image = np.zeros((height, width, 3), np.float32)
        disparity = np.zeros((height, width), np.float32)
        layer_index = np.zeros((height, width), np.int16)
        ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
        for index, layer in enumerate(layers):
            h, w = layer.mask.shape
            x1 = min(layer.x0 + w, width)
            if x1 <= layer.x0:
                continue
            window = np.s_[layer.y0 : layer.y0 + h, layer.x0 : x1]
            mask, texture = layer.mask[:, : x1 - layer.x0], layer.texture[:, : x1 - layer.x0]
            image[window] += mask[..., None] * (texture - image[window])
            front = mask > 0.5
            a, b, c = layer.plane
            disparity[window] = np.where(front, a * xs[window] + b * ys[window] + c, disparity[window])
            layer_index[window] = np.where(front, index, layer_index[window])
        return image, disparity, layer_index

    def _composite_right(self, layers: list[_Layer]) -> tuple[np.ndarray, np.ndarray]:
        height, width = self.config.height, self.config.width
        image = np.zeros((height, width, 3), np.float32)
        layer_index = np.zeros((height, width), np.int16)
        for index, layer in enumerate(layers):
            h, w = layer.mask.shape
            a, b, c = layer.plane
            rows = np.arange(layer.y0, layer.y0 + h, dtype=np.float32)
            # The box's right-view columns: x_right = x_left - d, with d over the box's corners.
            corner_d = [a * x + b * y + c for x in (layer.x0, layer.x0 + w) for y in (rows[0], rows[-1])]
            xr0 = max(0, math.floor(layer.x0 - max(corner_d)) - 1)
            xr1 = min(width, math.ceil(layer.x0 + w - min(corner_d)) + 1)
            if xr1 <= xr0:
                continue
            right_x = np.arange(xr0, xr1, dtype=np.float32)[None, :]
            left_x = (right_x + b * rows[:, None] + c) / (1 - a)
            map_x = np.ascontiguousarray(left_x - layer.x0, dtype=np.float32)
            map_y = np.ascontiguousarray(np.broadcast_to((rows - layer.y0)[:, None], map_x.shape), dtype=np.float32)
            mask = cv2.remap(layer.mask, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            texture = cv2.remap(layer.texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            window = np.s_[layer.y0 : layer.y0 + h, xr0:xr1]
            image[window] += mask[..., None] * (texture - image[window])
            layer_index[window] = np.where(mask > 0.5, index, layer_index[window])
        return image, layer_index


def _photo_texture(rng: np.random.Generator, photo: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """A random crop of `photo`, rescaled (and tiled when needed) to `shape`, with a random tint for gray ones."""
    height, width = shape
    scale = 2.0 ** rng.uniform(-1.5, 1.0)
    crop_h = max(2, min(photo.shape[0], round(height / scale)))
    crop_w = max(2, min(photo.shape[1], round(width / scale)))
    y = rng.integers(0, photo.shape[0] - crop_h + 1)
    x = rng.integers(0, photo.shape[1] - crop_w + 1)
    crop = photo[y : y + crop_h, x : x + crop_w].astype(np.float32)
    if rng.random() < 0.5:
        crop = crop[:, ::-1]
    texture = cv2.resize(np.ascontiguousarray(crop), (width, height), interpolation=cv2.INTER_LINEAR)
    if np.ptp(photo.reshape(-1, 3).std(0)) < 1e-3 or rng.random() < 0.3:  # gray photo, or a tint for variety
        texture = texture * rng.uniform(0.5, 1.3, size=3).astype(np.float32)
    return texture.reshape(height, width, 3)


def _noise_texture(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """Multi-scale value noise in 3 colour channels, from coarse blobs to pixel-level grain."""
    height, width = shape
    texture = np.zeros((height, width, 3), np.float32)
    amplitude = 1.0
    for cell in (64, 24, 8, 3, 1.5)[rng.integers(0, 3) :]:
        grid = rng.uniform(-1, 1, size=(max(2, int(height / cell) + 2), max(2, int(width / cell) + 2), 3))
        texture += amplitude * cv2.resize(grid.astype(np.float32), (width, height), interpolation=cv2.INTER_CUBIC)
        amplitude *= rng.uniform(0.4, 0.9)
    texture = texture / (np.abs(texture).max() + 1e-6)
    return rng.uniform(60, 200, size=3).astype(np.float32) + rng.uniform(30, 110) * texture


def _object_mask(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """A (height, width) float32 coverage mask of a random shape, anti-aliased at its edges."""
    mask = np.zeros((height, width), np.uint8)
    shape = rng.choice(["polygon", "ellipse", "ring", "blob", "bar", "wire"], p=[0.3, 0.2, 0.08, 0.2, 0.12, 0.1])
    centre = (width / 2, height / 2)
    shift = 4  # cv2 drawing with 4 fractional bits, for sub-pixel vertices
    if shape == "polygon":
        count = rng.integers(3, 9)
        angles = np.sort(rng.uniform(0, 2 * np.pi, size=count))
        radii = rng.uniform(0.3, 0.5, size=count)
        points = np.stack([centre[0] + radii * width * np.cos(angles), centre[1] + radii * height * np.sin(angles)], 1)
        cv2.fillPoly(mask, [np.rint(points * 2**shift).astype(np.int32)], 255, cv2.LINE_AA, shift)
    elif shape in ("ellipse", "ring"):
        axes = (int(width * 0.5 * 2**shift) - 2**shift, int(height * 0.5 * 2**shift) - 2**shift)
        origin = (int(centre[0] * 2**shift), int(centre[1] * 2**shift))
        cv2.ellipse(mask, origin, axes, 0, 0, 360, 255, -1, cv2.LINE_AA, shift)
        if shape == "ring":
            inner = rng.uniform(0.3, 0.8)
            cv2.ellipse(
                mask, origin, (int(axes[0] * inner), int(axes[1] * inner)), 0, 0, 360, 0, -1, cv2.LINE_AA, shift
            )
    elif shape == "blob":
        grid = rng.normal(size=(rng.integers(3, 7), rng.integers(3, 7))).astype(np.float32)
        field = cv2.resize(grid, (width, height), interpolation=cv2.INTER_CUBIC)
        yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
        falloff = ((xx - centre[0]) / (width / 2)) ** 2 + ((yy - centre[1]) / (height / 2)) ** 2
        level = field - 2.0 * falloff
        return np.clip(level / 0.15 + 0.5, 0, 1).astype(np.float32)  # a soft threshold: about a pixel of edge
    else:  # thin structures: a straight bar or a wandering wire, 1-4 px thick
        thickness = int(rng.integers(1, 5))
        if shape == "bar":
            points = np.array([[rng.uniform(0, width), 0], [rng.uniform(0, width), height]])
            if rng.random() < 0.5:
                points = np.array([[0, rng.uniform(0, height)], [width, rng.uniform(0, height)]])
        else:
            steps = rng.integers(3, 8)
            points = np.stack([np.linspace(0, width, steps), rng.uniform(0, height, size=steps)], 1)
        cv2.polylines(mask, [np.rint(points * 2**shift).astype(np.int32)], False, 255, thickness, cv2.LINE_AA, shift)
    return mask.astype(np.float32) / 255.0


def _photometric_change(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One view's camera: per-channel gain, gamma, optional blur, sensor noise; float32 in [0, 255]."""
    image = np.clip(image * rng.uniform(0.8, 1.2) * rng.uniform(0.95, 1.05, size=3), 0, 255)
    image = 255.0 * (image / 255.0) ** rng.uniform(0.8, 1.25)
    if rng.random() < 0.3:
        image = cv2.GaussianBlur(image.astype(np.float32), (0, 0), rng.uniform(0.3, 1.0))
    return image + rng.normal(0, rng.uniform(0, 4), size=image.shape)


# Records for the dataset readers ------------------------------------------------------------------------------------

SYNTHETIC_SPLIT_KEYS = {"train": 0, "eval": 1}
"""Seeds of split `s`, example `i` are `(key[s], i)`: the splits never share a scene."""
DEFAULT_SPLIT_SIZES = {"train": 200_000, "eval": 48}
"""Scenes per split when `num_samples` is not given (training scenes are rendered on the fly: no storage)."""


def synthetic_records(
    root: str | os.PathLike | None,
    split: str,
    num_samples: int | None = None,
    height: int = 320,
    width: int = 640,
    max_disparity: float = 128.0,
) -> list[dict]:
    """
    Records of synthetic scenes for [`~vitas_hf.data.datasets.load_stereo_records`]: `num_samples` scenes of
    `split` ("train", "eval" or "all" = both), rendered when decoded. `root`, if not None, is a folder of extra
    texture photographs.
    """
    splits = ("train", "eval") if split == "all" else (split,)
    records = []
    for name in splits:
        count = num_samples if num_samples is not None else DEFAULT_SPLIT_SIZES[name]
        for index in range(count):
            scene = {
                "seed": [SYNTHETIC_SPLIT_KEYS[name], index],
                "config": {
                    "height": height,
                    "width": width,
                    "max_disparity": float(max_disparity),
                    "min_disparity_range": min(SyntheticSceneConfig.min_disparity_range, float(max_disparity)),
                },
                "texture_dir": None if root is None else os.fspath(root),
            }
            records.append(
                {
                    **dict.fromkeys(("left_path", "right_path", "disparity_path", "noc_path", "noc_format")),
                    **dict.fromkeys(("disparity_scale", "valid_path")),
                    "disparity_format": "synthetic",
                    "sparse": False,
                    "dataset": "synthetic",
                    "frame_id": f"{name}/{index:06d}",
                    "ndisp": int(math.ceil(max_disparity)),
                    "synthetic_scene": json.dumps(scene),
                }
            )
    return records


@functools.lru_cache(maxsize=8)
def _cached_generator(config_json: str, texture_dir: str | None) -> SyntheticStereoGenerator:
    config = SyntheticSceneConfig(**json.loads(config_json))
    return SyntheticStereoGenerator(config, load_texture_photos(texture_dir))


def render_synthetic_record(scene_json: str) -> SyntheticStereoScene:
    """The scene a synthetic record describes (its `synthetic_scene` column)."""
    scene = json.loads(scene_json)
    generator = _cached_generator(json.dumps(scene["config"], sort_keys=True), scene["texture_dir"])
    return generator.render(tuple(scene["seed"]))


def synthetic_iterable_dataset(
    config: SyntheticSceneConfig | None = None, num_samples: int = 1000, split: str = "train"
) -> datasets.IterableDataset:
    """
    A `datasets.IterableDataset` of `num_samples` rendered scenes of `split` with columns `left`, `right` (uint8
    (H, W, 3)), `disparity` (float32 (H, W)), `valid`, `noc_valid` (bool (H, W)) and `frame_id`.
    """
    config = config or SyntheticSceneConfig()

    def scenes() -> Iterator[dict]:
        generator = SyntheticStereoGenerator(config)
        for index in range(num_samples):
            scene = generator.render((SYNTHETIC_SPLIT_KEYS[split], index))
            yield {
                "left": scene.left,
                "right": scene.right,
                "disparity": scene.disparity,
                "valid": scene.valid,
                "noc_valid": scene.noc_valid,
                "frame_id": f"{split}/{index:06d}",
            }

    return datasets.IterableDataset.from_generator(scenes).with_format("numpy")


__all__ = [
    "PHOTO_TEXTURES",
    "SyntheticSceneConfig",
    "SyntheticStereoGenerator",
    "SyntheticStereoScene",
    "load_texture_photos",
    "render_synthetic_record",
    "synthetic_iterable_dataset",
    "synthetic_records",
]
