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

from .io import IMAGE_SUFFIXES, ImageFileError, read_image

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
SCENE_KINDS = ("layers", "curved", "thin", "edges", "untextured")
"""What a scene is made of: `layers`, planar objects of every shape (the generator of the first model); `curved`,
spheres, cylinders and tilted paraboloids with per-pixel disparity, on a background that may curve too; `thin`,
rods, wires, grids, fences and wheels of spokes 1-5 px wide in front of a far background; `edges`, large objects
whose texture continues the background's, so that only the depth jumps at their edges; `untextured`, flat,
striped and checkered surfaces (no unique match, or repeated ones)."""
UNTEXTURED_TEXTURE_PROBS = (0.05, 0.1, 0.25, 0.2, 0.4)
"""`texture_probs` of the `untextured` scenes."""
THIN_KINDS = ("rod", "wire", "grid", "fence", "spokes")
CURVED_KINDS = ("sphere", "cylinder", "paraboloid")
MAX_RELIEF_GRADIENT = 0.45
"""Largest horizontal disparity gradient of a curved surface's relief (px per px): with a slant up to 0.5 the
right view's inverse mapping `x_left = x_right + d(x_left, y)` stays a contraction, solved by fixed-point steps."""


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
        scene_kinds: weights of the [`SCENE_KINDS`] a scene is drawn from (default: `layers` only, the scenes of
            the first model, seed for seed).
        camera_effects: give each view its own camera on top of `photometric`: exposure, vignetting, blur (also
            motion blur), signal-dependent noise and JPEG compression, each drawn per view.
        disparity_fraction: (min, max) of a scene's largest disparity as a fraction of the width, drawn
            log-uniformly and clipped to `[min_disparity_range, max_disparity]` (Middlebury at quarter size reaches
            about 0.08 of its width, KITTI about 0.15); None: uniform in `[min_disparity_range, max_disparity]`.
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
    scene_kinds: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0, 0.0)
    camera_effects: bool = False
    disparity_fraction: tuple[float, float] | None = None

    def __post_init__(self):
        for name in ("num_objects", "object_size", "texture_probs", "scene_kinds", "disparity_fraction"):
            value = getattr(self, name)
            if value is not None:  # records carry configs as JSON, where tuples come back as lists
                object.__setattr__(self, name, tuple(value))
        if len(self.scene_kinds) != len(SCENE_KINDS) or min(self.scene_kinds) < 0 or sum(self.scene_kinds) <= 0:
            raise ValueError(f"scene_kinds needs {len(SCENE_KINDS)} non-negative weights for {SCENE_KINDS}")
        if self.disparity_fraction is not None and not 0 < self.disparity_fraction[0] <= self.disparity_fraction[1]:
            raise ValueError(f"disparity_fraction needs 0 < min <= max, got {self.disparity_fraction}")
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
        thin_structure: (H, W) bool, True where the left view's front-most layer is a thin structure (1-5 px).
        kind: the scene's kind, one of [`SCENE_KINDS`].
    """

    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray
    valid: np.ndarray
    noc_valid: np.ndarray
    left_layers: np.ndarray
    right_layers: np.ndarray
    thin_structure: np.ndarray
    kind: str


@dataclass
class _Layer:
    """
    A layer in left-view coordinates: a box `[y0, y0 + h) x [x0, x0 + w)`, its mask, texture and disparity, a plane
    plus (curved surfaces) a relief: `d = a * x + b * y + c + relief[y - y0, x - x0]`.
    """

    y0: int
    x0: int
    mask: np.ndarray  # (h, w) float32 coverage in [0, 1]
    texture: np.ndarray  # (h, w, 3) float32 in [0, 255]
    plane: tuple[float, float, float]  # (a, b, c): d = a * x + b * y + c in global left coordinates
    relief: np.ndarray | None = None  # (h, w) float32 disparity added to the plane's; None: planar
    thin: bool = False  # a thin structure (rod, wire, grid, fence, spokes)

    def disparity(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """The disparity at global left coordinates `rows` (h, 1) and `cols` (1, w') of the box (w' <= w)."""
        a, b, c = self.plane
        planar = a * cols + b * rows + c
        if self.relief is None:
            return planar
        return planar + self.relief[:, : cols.shape[1]]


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
        self._gray_photos: dict[int, bool] = {}  # photo index -> _is_gray, measured the first time it is drawn

    def _photo_is_gray(self, index: int) -> bool:
        """[`_is_gray`] of photo `index`, measured once, when it is first drawn (a whole photo's std takes 10-60 ms,
        so neither every texture nor building the generator measures all of them)."""
        if index not in self._gray_photos:
            self._gray_photos[index] = _is_gray(self.photos[index])
        return self._gray_photos[index]

    def render(self, seed: int | tuple[int, ...], photometric: bool | None = None) -> SyntheticStereoScene:
        """
        The scene of `seed` (an int or a tuple of ints). `photometric=False` gives the same scene without the
        per-view photometric change (the geometry and textures do not depend on it).
        """
        config = self.config
        geometry_seed, photometric_seed, _, camera_seed = np.random.SeedSequence(seed).spawn(4)
        rng = np.random.default_rng(geometry_seed)
        kind = self.scene_kind(seed)
        layers = self._scene_layers(rng, kind)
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
            if config.camera_effects:
                camera_rng = np.random.default_rng(camera_seed)
                left, right = _camera_effects(left, camera_rng), _camera_effects(right, camera_rng)
        thin_layers = np.array([layer.thin for layer in layers])
        return SyntheticStereoScene(
            left=np.clip(np.rint(left), 0, 255).astype(np.uint8),
            right=np.clip(np.rint(right), 0, 255).astype(np.uint8),
            disparity=left_disparity,
            valid=np.ones((height, width), dtype=bool),
            noc_valid=noc_valid,
            left_layers=left_layers,
            right_layers=right_layers,
            thin_structure=thin_layers[left_layers],
            kind=kind,
        )

    def scene_kind(self, seed: int | tuple[int, ...]) -> str:
        """The kind of the scene of `seed` (drawn from its own stream: `layers` alone draws nothing)."""
        weights = np.asarray(self.config.scene_kinds, dtype=np.float64)
        if not weights[1:].any():
            return SCENE_KINDS[0]
        kind_seed = np.random.SeedSequence(seed).spawn(4)[2]
        return SCENE_KINDS[np.random.default_rng(kind_seed).choice(len(SCENE_KINDS), p=weights / weights.sum())]

    # Scene layout ---------------------------------------------------------------------------------------------------

    def _scene_layers(self, rng: np.random.Generator, kind: str = "layers") -> list[_Layer]:
        """The layers of a scene of `kind`, far to near. The `layers` kind draws exactly what the first model's
        generator drew (the same seed gives the same scene); the others change what is drawn after the sizes."""
        config = self.config
        height, width = config.height, config.width
        if config.disparity_fraction is None:
            scene_max = rng.uniform(config.min_disparity_range, config.max_disparity)
        else:
            fraction = np.exp(rng.uniform(*np.log(config.disparity_fraction)))
            scene_max = float(np.clip(fraction * width, config.min_disparity_range, config.max_disparity))
        # Background: a plane over the whole canvas (the right view sees up to `scene_max` px beyond the left's edge).
        canvas_width = width + math.ceil(scene_max) + 2
        far = 0.12 if kind == "thin" else 0.35  # thin structures stand in front of a far background
        background_disparity = rng.uniform(0.0, far) * scene_max
        background_plane = self._plane(rng, (height / 2, width / 2), background_disparity, (0, 0.5 * scene_max))
        texture_probs = UNTEXTURED_TEXTURE_PROBS if kind == "untextured" else None
        layers = [_Layer(0, 0, np.ones((height, canvas_width), np.float32), None, background_plane)]
        layers[0].texture = self._texture(rng, (height, canvas_width), texture_probs)
        if kind == "curved" and rng.random() < 0.5:
            layers[0] = self._curved_background(rng, layers[0], (0, 0.5 * scene_max))
        # No ground under thin structures (a far background only) or under edges (their texture is the background's).
        if rng.random() < config.ground_prob and kind in ("layers", "curved", "untextured"):
            layers.append(self._ground_layer(rng, background_plane, scene_max, canvas_width))
        if kind == "layers":
            return layers + self._planar_objects(rng, layers, scene_max, canvas_width)
        if kind == "edges":
            objects = self._edge_objects(rng, layers, scene_max, canvas_width)
        else:
            count = {"curved": (4, 16), "thin": (2, 8), "untextured": (8, 25)}[kind]
            objects = self._planar_objects(rng, layers, scene_max, canvas_width, count, texture_probs)
        if kind == "curved":
            objects += self._curved_objects(rng, layers, scene_max, canvas_width)
        elif kind == "thin":
            objects += self._thin_objects(rng, layers, scene_max, canvas_width)
        # Far to near (the painter's order) by each layer's median disparity.
        return layers + sorted(objects, key=lambda layer: float(np.median(self._layer_disparity(layer))))

    def _planar_objects(
        self,
        rng: np.random.Generator,
        support_layers: list[_Layer],
        scene_max: float,
        canvas_width: int,
        count: tuple[int, int] | None = None,
        texture_probs: tuple[float, ...] | None = None,
    ) -> list[_Layer]:
        """`config.num_objects` (or `count`) planar objects of every shape in front of `support_layers`, far to
        near."""
        config = self.config
        height, width = config.height, config.width
        support = [layer.plane for layer in support_layers]
        objects = []
        short_side = min(height, width)
        count = config.num_objects if count is None else count
        for _ in range(rng.integers(count[0], count[1] + 1)):
            low, high = np.log(config.object_size)
            size = short_side * np.exp(rng.uniform(low, high)) * rng.uniform(0.6, 1.4, size=2)
            box_h, box_w = max(3, int(size[0])), max(3, int(size[1]))
            y0 = int(rng.integers(-box_h // 2, height - box_h // 2))
            x0 = int(rng.integers(-box_w // 2, canvas_width - box_w // 2))
            centre = (y0 + box_h / 2, x0 + box_w / 2)
            floor = min(max(self._plane_value(plane, centre) for plane in support), scene_max)
            disparity = rng.uniform(floor, scene_max)
            objects.append((disparity, y0, x0, box_h, box_w, centre))
        layers = []
        for disparity, y0, x0, box_h, box_w, centre in sorted(objects):  # far to near: the painter's order
            mask = _object_mask(rng, box_h, box_w)
            y1, x1 = min(y0 + box_h, height), min(x0 + box_w, canvas_width)
            mask = mask[max(0, -y0) : y1 - y0, max(0, -x0) : x1 - x0]
            y0, x0 = max(0, y0), max(0, x0)
            if mask.size == 0 or mask.max() < 0.5:
                continue
            plane = self._plane(rng, centre, disparity, (0, scene_max))
            layers.append(_Layer(y0, x0, mask, self._texture(rng, mask.shape, texture_probs), plane))
        return layers

    def _place(
        self, rng: np.random.Generator, size: tuple[int, int], canvas_width: int
    ) -> tuple[int, int, tuple[float, float]]:
        """A random box of `size` (h, w) overlapping the canvas: its corner (y0, x0) and centre."""
        box_h, box_w = size
        y0 = int(rng.integers(-box_h // 2, self.config.height - box_h // 2))
        x0 = int(rng.integers(-box_w // 2, canvas_width - box_w // 2))
        return y0, x0, (y0 + box_h / 2, x0 + box_w / 2)

    def _clipped(
        self, y0: int, x0: int, arrays: list[np.ndarray], canvas_width: int
    ) -> tuple[int, int, list[np.ndarray]] | None:
        """A box's arrays (its mask first) cut to the canvas, or None when the mask covers nothing there."""
        box_h, box_w = arrays[0].shape[:2]
        y1, x1 = min(y0 + box_h, self.config.height), min(x0 + box_w, canvas_width)
        window = np.s_[max(0, -y0) : y1 - y0, max(0, -x0) : x1 - x0]
        arrays = [np.ascontiguousarray(array[window]) for array in arrays]
        if arrays[0].size == 0 or arrays[0].max() < 0.5:
            return None
        return max(0, y0), max(0, x0), arrays

    def _support_disparity(self, support_layers: list[_Layer], centre: tuple[float, float], scene_max: float) -> float:
        """The largest disparity of the support planes (background, ground) at `centre`, at most `scene_max`."""
        return min(max(self._plane_value(layer.plane, centre) for layer in support_layers), scene_max)

    def _curved_objects(
        self, rng: np.random.Generator, support_layers: list[_Layer], scene_max: float, canvas_width: int
    ) -> list[_Layer]:
        """Spheres, cylinders and tilted paraboloids (per-pixel disparity) in front of the support layers."""
        short_side = min(self.config.height, self.config.width)
        layers = []
        for _ in range(rng.integers(3, 10)):
            shape = CURVED_KINDS[rng.integers(len(CURVED_KINDS))]
            size = short_side * np.exp(rng.uniform(np.log(0.12), np.log(0.7))) * rng.uniform(0.7, 1.3, size=2)
            box_h, box_w = max(8, int(size[0])), max(8, int(size[1]))
            y0, x0, centre = self._place(rng, (box_h, box_w), canvas_width)
            ys, xs = np.mgrid[-1 : 1 : box_h * 1j, -1 : 1 : box_w * 1j].astype(np.float32)
            if shape == "sphere":
                mask = _object_mask(rng, box_h, box_w, "ellipse")
                profile = np.sqrt(1 - np.minimum(xs**2 + ys**2, 0.95))
            elif shape == "cylinder":
                mask, across = _band_mask(rng, box_h, box_w)
                profile = np.sqrt(1 - np.minimum(across**2, 0.95))
            else:
                mask = _object_mask(rng, box_h, box_w, ("polygon", "ellipse", "blob")[rng.integers(3)])
                profile = _paraboloid(rng, xs, ys)
            relief = _relief(rng, profile, 0.5 * min(box_h, box_w))
            texture = self._texture(rng, (box_h, box_w))
            disparity = rng.uniform(self._support_disparity(support_layers, centre, scene_max), scene_max)
            plane = self._plane(rng, centre, disparity, (0, scene_max))
            clipped = self._clipped(y0, x0, [mask, texture, relief], canvas_width)
            if clipped is not None:
                (y0, x0, (mask, texture, relief)) = clipped
                layers.append(self._within_range(_Layer(y0, x0, mask, texture, plane, relief), (0, scene_max)))
        return layers

    def _curved_background(self, rng: np.random.Generator, layer: _Layer, limits: tuple[float, float]) -> _Layer:
        """The background `layer` bent into a tilted paraboloid (a bowl, a dome or a saddle)."""
        height, width = layer.mask.shape
        ys, xs = np.mgrid[-1 : 1 : height * 1j, -1 : 1 : width * 1j].astype(np.float32)
        layer.relief = _relief(rng, _paraboloid(rng, xs, ys), 0.5 * (limits[1] - limits[0]))
        return self._within_range(layer, limits)

    def _within_range(self, layer: _Layer, limits: tuple[float, float]) -> _Layer:
        """`layer` with its curved disparity moved (and flattened, when deeper than the range) into `limits`."""
        planar = _Layer(layer.y0, layer.x0, layer.mask, layer.texture, layer.plane)
        planar_span = float(np.ptp(self._layer_disparity(planar)))
        span = float(np.ptp(self._layer_disparity(layer)))
        if span > limits[1] - limits[0] and layer.relief is not None:
            layer.relief = layer.relief * max(0.0, limits[1] - limits[0] - planar_span) / max(span, 1e-6)
        disparity = self._layer_disparity(layer)
        shift = max(0.0, limits[0] - float(disparity.min())) + min(0.0, limits[1] - float(disparity.max()))
        a, b, c = layer.plane
        layer.plane = (a, b, c + shift)
        return layer

    @staticmethod
    def _layer_disparity(layer: _Layer) -> np.ndarray:
        """`layer`'s (h, w) disparity over its box."""
        height, width = layer.mask.shape
        rows = np.arange(layer.y0, layer.y0 + height, dtype=np.float32)[:, None]
        cols = np.arange(layer.x0, layer.x0 + width, dtype=np.float32)[None, :]
        return layer.disparity(rows, cols)

    def _thin_objects(
        self, rng: np.random.Generator, support_layers: list[_Layer], scene_max: float, canvas_width: int
    ) -> list[_Layer]:
        """Rods, wires, grids, fences and wheels of spokes, 1-5 px wide, at the nearer half of the range."""
        height, width = self.config.height, self.config.width
        layers = []
        for _ in range(rng.integers(4, 14)):
            shape = THIN_KINDS[rng.integers(len(THIN_KINDS))]
            scale = rng.uniform(0.3, 1.0) if shape in ("grid", "fence", "spokes") else rng.uniform(0.5, 1.2)
            box_h = max(8, int(height * scale * rng.uniform(0.6, 1.2)))
            box_w = max(8, int(min(width, canvas_width) * scale * rng.uniform(0.3, 0.9)))
            y0, x0, centre = self._place(rng, (box_h, box_w), canvas_width)
            mask = _thin_mask(rng, box_h, box_w, shape)
            texture = self._texture(rng, (box_h, box_w))
            floor = self._support_disparity(support_layers, centre, scene_max)
            disparity = rng.uniform(max(floor, 0.4 * scene_max), scene_max) if floor < scene_max else scene_max
            plane = self._plane(rng, centre, disparity, (0, scene_max))
            clipped = self._clipped(y0, x0, [mask, texture], canvas_width)
            if clipped is not None:
                (y0, x0, (mask, texture)) = clipped
                layers.append(_Layer(y0, x0, mask, texture, plane, thin=True))
        return layers

    def _edge_objects(
        self, rng: np.random.Generator, support_layers: list[_Layer], scene_max: float, canvas_width: int
    ) -> list[_Layer]:
        """Large straight-edged objects cut out of the background's own texture at their place in the left view:
        the texture continues across their edges there, and only the disparity jumps."""
        short_side = min(self.config.height, self.config.width)
        background = support_layers[0].texture
        layers = []
        for _ in range(rng.integers(3, 9)):
            size = short_side * rng.uniform(0.2, 0.8, size=2)
            box_h, box_w = max(8, int(size[0])), max(8, int(size[1]))
            y0, x0, centre = self._place(rng, (box_h, box_w), canvas_width)
            mask = _object_mask(rng, box_h, box_w, "polygon")
            floor = self._support_disparity(support_layers, centre, scene_max)
            disparity = rng.uniform(floor + 0.3 * (scene_max - floor), scene_max)
            plane = self._plane(rng, centre, disparity, (0, scene_max))
            shade = rng.uniform(0.9, 1.1) if rng.random() < 0.5 else 1.0  # a slight shade, or none: the edge
            clipped = self._clipped(y0, x0, [mask], canvas_width)  # barely shows in the left view, or not at all
            if clipped is not None:
                (y0, x0, (mask,)) = clipped
                texture = background[y0 : y0 + mask.shape[0], x0 : x0 + mask.shape[1]]
                layers.append(_Layer(y0, x0, mask, np.clip(texture * shade, 0, 255), plane))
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

    def _texture(
        self, rng: np.random.Generator, shape: tuple[int, int], texture_probs: tuple[float, ...] | None = None
    ) -> np.ndarray:
        """A (h, w, 3) float32 texture in [0, 255], band-limited a little so that bilinear resampling is faithful;
        its kind drawn with `texture_probs` (default: the config's)."""
        probs = np.asarray(texture_probs or self.config.texture_probs, dtype=np.float64)
        kind = TEXTURE_KINDS[rng.choice(len(TEXTURE_KINDS), p=probs / probs.sum())]
        if kind == "photo" and not self.photos:
            kind = "noise"
        height, width = shape
        if kind == "photo":
            index = int(rng.integers(len(self.photos)))
            texture = _photo_texture(rng, self.photos[index], shape, self._photo_is_gray(index))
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
            layer_disparity = layer.disparity(ys[window][:, :1], xs[window][:1])
            disparity[window] = np.where(front, layer_disparity, disparity[window])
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
            # The box's right-view columns: x_right = x_left - d, with d over the box's corners (its range when curved).
            if layer.relief is None:
                corner_d = [a * x + b * y + c for x in (layer.x0, layer.x0 + w) for y in (rows[0], rows[-1])]
            else:
                corner_d = [float(d) for d in _extremes(self._layer_disparity(layer))]
            xr0 = max(0, math.floor(layer.x0 - max(corner_d)) - 1)
            xr1 = min(width, math.ceil(layer.x0 + w - min(corner_d)) + 1)
            if xr1 <= xr0:
                continue
            right_x = np.arange(xr0, xr1, dtype=np.float32)[None, :]
            left_x = (right_x + b * rows[:, None] + c) / (1 - a)
            if layer.relief is not None:
                left_x = _solve_curved_inverse(layer, right_x, rows[:, None], left_x)
            map_x = np.ascontiguousarray(left_x - layer.x0, dtype=np.float32)
            map_y = np.ascontiguousarray(np.broadcast_to((rows - layer.y0)[:, None], map_x.shape), dtype=np.float32)
            mask = cv2.remap(layer.mask, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            texture = cv2.remap(layer.texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            window = np.s_[layer.y0 : layer.y0 + h, xr0:xr1]
            image[window] += mask[..., None] * (texture - image[window])
            layer_index[window] = np.where(mask > 0.5, index, layer_index[window])
        return image, layer_index


def _is_gray(photo: np.ndarray) -> bool:
    """The (H, W, 3) photo's channels spread alike: a gray photo, which [`_photo_texture`] always tints."""
    return bool(np.ptp(photo.reshape(-1, 3).std(0)) < 1e-3)


def _photo_texture(rng: np.random.Generator, photo: np.ndarray, shape: tuple[int, int], gray: bool) -> np.ndarray:
    """A random crop of `photo`, rescaled (and tiled when needed) to `shape`, with a random tint for `gray` ones
    ([`_is_gray`]) and for some others."""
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
    if gray or rng.random() < 0.3:  # a gray photo, or a tint for variety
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


def _extremes(array: np.ndarray) -> tuple[float, float]:
    return float(array.min()), float(array.max())


def _solve_curved_inverse(layer: _Layer, right_x: np.ndarray, rows: np.ndarray, left_x: np.ndarray) -> np.ndarray:
    """
    The left-view columns `x_left` (h, w') of a curved `layer` seen at right-view columns `right_x` (1, w') on
    `rows` (h, 1): the solution of `x_left = x_right + d(x_left, y)`, by fixed-point steps from the planar
    solution `left_x` (a contraction: the disparity's horizontal gradient stays below 0.6 in magnitude, see
    [`MAX_RELIEF_GRADIENT`]). Outside the box the relief continues its edge values.
    """
    a, b, c = layer.plane
    map_y = np.ascontiguousarray(np.broadcast_to(rows - layer.y0, left_x.shape), dtype=np.float32)
    for _ in range(40):
        relief = cv2.remap(
            layer.relief,
            np.ascontiguousarray(left_x - layer.x0, dtype=np.float32),
            map_y,
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
        updated = right_x + a * left_x + b * rows + c + relief
        converged = np.abs(updated - left_x).max() < 1e-4
        left_x = updated
        if converged:
            break
    return left_x


def _relief(rng: np.random.Generator, profile: np.ndarray, max_depth: float) -> np.ndarray:
    """`profile` (h, w) scaled to a bulge of up to `max_depth` px, then flattened until its horizontal gradient is
    at most [`MAX_RELIEF_GRADIENT`]; float32, its smallest value 0."""
    relief = (rng.uniform(0.2, 1.0) * max_depth * (profile - profile.min())).astype(np.float32)
    gradient = float(np.abs(np.diff(relief, axis=1)).max()) if relief.shape[1] > 1 else 0.0
    if gradient > MAX_RELIEF_GRADIENT:
        relief *= MAX_RELIEF_GRADIENT / gradient
    return relief


def _paraboloid(rng: np.random.Generator, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """A paraboloid over normalised coordinates `xs`, `ys` in [-1, 1]: a bowl, a dome or a saddle, rotated."""
    angle = rng.uniform(0, np.pi)
    u = xs * math.cos(angle) + ys * math.sin(angle)
    v = -xs * math.sin(angle) + ys * math.cos(angle)
    return rng.uniform(-1, 1) * u**2 + rng.uniform(-1, 1) * v**2


def _band_mask(rng: np.random.Generator, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """A cylinder's outline: a band through the box's centre at a random angle, and the signed distance across it
    as a fraction of its half-width ((h, w) each, float32; |across| <= 1 inside the band)."""
    angle = rng.uniform(0, np.pi)
    half_width = rng.uniform(0.2, 0.45) * min(height, width)
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    across = ((xs - width / 2) * -math.sin(angle) + (ys - height / 2) * math.cos(angle)) / half_width
    mask = np.clip((1 - np.abs(across)) * half_width + 0.5, 0, 1)  # anti-aliased over about a pixel
    return mask.astype(np.float32), across.astype(np.float32)


def _thin_mask(rng: np.random.Generator, height: int, width: int, shape: str) -> np.ndarray:
    """
    A (height, width) float32 coverage mask of a thin structure, its strokes 1, 3 or 5 px wide (cv2's anti-aliased
    strokes of thickness 1, 2, 3), with gaps of at least 2 px between strokes: a `rod`
    (a straight bar), a `wire` (a sagging curve), a `grid` (two sets of parallel bars), a `fence` (slats and a rail
    or two) or `spokes` (a wheel's spokes from a hub to a rim; no solid hub).
    """
    mask = np.zeros((height, width), np.uint8)
    shift, scale = 4, 2**4  # cv2 drawing with 4 fractional bits, for sub-pixel vertices

    def stroke(points: np.ndarray, thickness: int, closed: bool = False) -> None:
        cv2.polylines(mask, [np.rint(points * scale).astype(np.int32)], closed, 255, thickness, cv2.LINE_AA, shift)

    if shape == "rod":
        angle = rng.uniform(0, np.pi)
        direction = np.array([math.cos(angle), math.sin(angle)]) * (height + width)
        centre = np.array([width / 2, height / 2])
        stroke(np.stack([centre - direction, centre + direction]), int(rng.integers(1, 4)))
    elif shape == "wire":
        xs = np.linspace(0, width, 24)
        sag = rng.uniform(0.05, 0.6) * height
        ys = rng.uniform(0.1, 0.4) * height + sag * (1 - ((xs - width / 2) / (width / 2)) ** 2)
        stroke(np.stack([xs, ys], 1), int(rng.integers(1, 3)))
    elif shape in ("grid", "fence"):
        angle = rng.uniform(-0.3, 0.3)  # slats (or the grid's first bars) near vertical
        thickness = int(rng.integers(1, 3))
        reach = height + width

        def parallel_bars(angle: float, spacing: float) -> None:
            direction = np.array([math.sin(angle), math.cos(angle)]) * reach
            for offset in np.arange(-reach, reach, spacing) + rng.uniform(0, spacing):
                foot = np.array([width / 2 + offset * math.cos(angle), height / 2 - offset * math.sin(angle)])
                stroke(np.stack([foot - direction, foot + direction]), thickness)

        # Gaps of at least 2 px between bars, so that anti-aliasing never closes them.
        parallel_bars(angle, rng.uniform(2 * thickness + 3, 30))
        if shape == "grid":
            parallel_bars(angle + np.pi / 2, rng.uniform(2 * thickness + 3, 30))
        else:  # a rail or two across the slats
            for row in rng.uniform(0.1, 0.9, size=int(rng.integers(1, 3))) * height:
                stroke(np.array([[-width, row], [2 * width, row + rng.uniform(-0.1, 0.1) * height]]), thickness)
    else:  # spokes
        centre = np.array([width / 2, height / 2])
        radius = np.array([width / 2, height / 2]) * 0.95
        # The spokes start on a hub wide enough for gaps between them (5 px per spoke round it), at most half-way.
        count = int(np.clip(rng.integers(8, 37), 3, np.pi * radius.min() / 5))
        hub = max(rng.uniform(0.08, 0.2), 5 * count / (2 * np.pi * max(radius.min(), 1.0)))
        angles = rng.uniform(0, 2 * np.pi) + np.arange(count) * 2 * np.pi / count
        for angle in angles:
            unit = np.array([math.cos(angle), math.sin(angle)]) * radius
            stroke(np.stack([centre + min(hub, 0.9) * unit, centre + unit]), int(rng.integers(1, 3)))
        circle = np.stack([np.cos(t := np.linspace(0, 2 * np.pi, 90)), np.sin(t)], 1) * radius + centre
        stroke(circle, int(rng.integers(1, 3)), closed=True)
    return mask.astype(np.float32) / 255.0


def _object_mask(rng: np.random.Generator, height: int, width: int, shape: str | None = None) -> np.ndarray:
    """A (height, width) float32 coverage mask of a random shape (or of `shape`), anti-aliased at its edges."""
    mask = np.zeros((height, width), np.uint8)
    if shape is None:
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


def _camera_effects(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """
    One view's camera beyond [`_photometric_change`], each effect drawn for this view alone: exposure (with
    clipping), vignetting, Gaussian or motion blur, signal-dependent noise and JPEG compression. (H, W, 3) float32
    in [0, 255] in and out.
    """
    height, width = image.shape[:2]
    image = np.clip(image, 0, 255).astype(np.float32)
    if rng.random() < 0.5:
        image = np.clip(image * 2.0 ** rng.uniform(-0.6, 0.6), 0, 255)
    if rng.random() < 0.5:
        ys, xs = np.mgrid[-1 : 1 : height * 1j, -1 : 1 : width * 1j].astype(np.float32)
        cy, cx = rng.uniform(-0.2, 0.2, size=2)
        image = image * (1 - rng.uniform(0.1, 0.5) * ((xs - cx) ** 2 + (ys - cy) ** 2) / 2)[..., None]
    blur = rng.random()
    if blur < 0.2:
        image = cv2.GaussianBlur(image, (0, 0), rng.uniform(0.4, 1.5))
    elif blur < 0.3:
        length = int(rng.integers(3, 6))
        kernel = np.zeros((length, length), np.float32)
        kernel[length // 2] = 1.0 / length
        if rng.random() < 0.5:
            kernel = kernel.T
        image = cv2.filter2D(image, -1, kernel)
    if rng.random() < 0.5:  # shot noise: larger in brighter pixels
        image = image + rng.normal(size=image.shape).astype(np.float32) * np.sqrt(image * rng.uniform(0.05, 0.5))
    if rng.random() < 0.4:
        quality = int(rng.integers(30, 96))
        encoded = cv2.imencode(
            ".jpg", np.clip(np.rint(image), 0, 255).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, quality]
        )[1]
        image = cv2.imdecode(encoded, cv2.IMREAD_UNCHANGED).astype(np.float32)
    return image


# Records for the dataset readers ------------------------------------------------------------------------------------

SYNTHETIC_SPLIT_KEYS = {"train": 0, "eval": 1}
"""Seeds of split `s`, example `i` are `(key[s], i)`: the splits never share a scene."""
KIND_EVAL_KEY = 2
"""Seeds of the evaluation scenes of a new kind `k` (an index of [`SCENE_KINDS`] > 0), example `i`: `(2, k, i)`."""
DEFAULT_SPLIT_SIZES = {"train": 200_000, "eval": 48}
"""Scenes per split when `num_samples` is not given (training scenes are rendered on the fly: no storage)."""
SCENE_MIXES = {
    "layers": {},
    "kinds": {
        "scene_kinds": (0.25, 0.2, 0.25, 0.15, 0.15),
        "camera_effects": True,
        "disparity_fraction": (0.05, 0.22),
    },
}
"""What `synthetic_records(scene_mix=...)` renders, as [`SyntheticSceneConfig`] fields: `layers`, the planar layered
scenes of the first model (its validation scenes seed for seed); `kinds`, every [`SCENE_KINDS`] with per-view camera
effects and a disparity range drawn as a fraction of the width. The `kinds` evaluation split interleaves, for each
example `i`, the `layers` scene `(1, i)` (the first model's validation scene) with one scene of each new kind
`(2, k, i)`, so that its first `5 n` records hold `n` scenes of each kind."""


def synthetic_records(
    root: str | os.PathLike | None,
    split: str,
    num_samples: int | None = None,
    height: int = 320,
    width: int = 640,
    max_disparity: float = 128.0,
    scene_mix: str = "layers",
) -> list[dict]:
    """
    Records of synthetic scenes for [`~vitas_hf.data.datasets.load_stereo_records`]: `num_samples` scenes of
    `split` ("train", "eval" or "all" = both) of [`SCENE_MIXES`] `scene_mix`, rendered when decoded. `root`, if not
    None, is a folder of extra texture photographs.
    """
    if scene_mix not in SCENE_MIXES:
        raise ValueError(f"unknown synthetic scene mix {scene_mix!r}; choose from {sorted(SCENE_MIXES)}")
    base = {
        "height": height,
        "width": width,
        "max_disparity": float(max_disparity),
        "min_disparity_range": min(SyntheticSceneConfig.min_disparity_range, float(max_disparity)),
    }
    mixed = base | {k: list(v) if isinstance(v, tuple) else v for k, v in SCENE_MIXES[scene_mix].items()}
    splits = ("train", "eval") if split == "all" else (split,)
    records = []

    def record(seed: list[int], config: dict, frame_id: str) -> dict:
        scene = {"seed": seed, "config": config, "texture_dir": None if root is None else os.fspath(root)}
        return {
            **dict.fromkeys(("left_path", "right_path", "disparity_path", "noc_path", "noc_format")),
            **dict.fromkeys(("disparity_scale", "valid_path")),
            "disparity_format": "synthetic",
            "sparse": False,
            "dataset": "synthetic",
            "frame_id": frame_id,
            "ndisp": int(math.ceil(max_disparity)),
            "synthetic_scene": json.dumps(scene),
        }

    for name in splits:
        count = num_samples if num_samples is not None else DEFAULT_SPLIT_SIZES[name]
        if name == "train" or scene_mix == "layers":
            config = base if name == "eval" else mixed
            records += [record([SYNTHETIC_SPLIT_KEYS[name], i], config, f"{name}/{i:06d}") for i in range(count)]
            continue
        for i in range(count):  # the kinds' evaluation split: the first model's scene i, then each new kind's
            kind = i % len(SCENE_KINDS)
            index = i // len(SCENE_KINDS)
            if kind == 0:
                records.append(record([SYNTHETIC_SPLIT_KEYS[name], index], base, f"{name}/layers/{index:06d}"))
            else:
                weights = [float(k == kind) for k in range(len(SCENE_KINDS))]
                seed = [KIND_EVAL_KEY, kind, index]
                frame_id = f"{name}/{SCENE_KINDS[kind]}/{index:06d}"
                records.append(record(seed, mixed | {"scene_kinds": weights}, frame_id))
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
    "SCENE_KINDS",
    "SCENE_MIXES",
    "SyntheticSceneConfig",
    "SyntheticStereoGenerator",
    "SyntheticStereoScene",
    "load_texture_photos",
    "render_synthetic_record",
    "synthetic_iterable_dataset",
    "synthetic_records",
]
