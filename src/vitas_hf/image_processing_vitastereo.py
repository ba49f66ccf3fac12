"""Image processor for ViTAStereo: stereo pairs in, padded normalised tensors out, and disparity back at full size."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, TypedDict

import numpy as np
import PIL.Image
import torch
import torch.nn.functional as F
from huggingface_hub.dataclasses import validate_typed_dict
from transformers.image_processing_utils import BaseImageProcessor, BatchFeature
from transformers.image_utils import IMAGENET_DEFAULT_MEAN, IMAGENET_DEFAULT_STD
from transformers.processing_utils import Unpack
from transformers.utils import ModelOutput, TensorType, logging

from .backends.base import working_size
from .configuration_vitastereo import BACKBONE_STRIDE, ViTAStereoConfig

logger = logging.get_logger(__name__)

StereoImage = PIL.Image.Image | np.ndarray | torch.Tensor
"""One view: a PIL image, a (H, W) or (H, W, C) array, or a (H, W) or (C, H, W) tensor; C is 1, 3 or 4."""

DISPARITY_RESAMPLING_MODES = {"bilinear": "bilinear", "nearest": "nearest-exact"}
MIN_SENSIBLE_SIZE = 256
"""A `max_size` below this leaves the DINOv2 backbone fewer than 16 patches (one per `BACKBONE_STRIDE` input pixels)
along the longer side, too few tokens for a useful disparity: such a `max_size`, or a `resize_scale` that shrinks a
pair below it, is warned about."""


class ViTAStereoImageProcessorKwargs(TypedDict, total=False):
    """The options of [`ViTAStereoImageProcessor`], settable at construction and per call."""

    rescale_factor: float | None
    do_resize: bool | None
    resize_scale: float | int | None
    max_size: int | None
    do_normalize: bool | None
    image_mean: float | list[float] | tuple[float, ...] | None
    image_std: float | list[float] | tuple[float, ...] | None
    do_pad: bool | None
    pad_multiple: int | None
    return_tensors: str | TensorType | None


def _image_to_tensor(image: Any, name: str, rescale_factor: float | None = None) -> torch.Tensor:
    """
    Converts one view to a float32 RGB tensor of shape (3, H, W) with values in [0, 1].

    Pixel values are multiplied by `rescale_factor` (e.g. `1 / 255` for float images in [0, 255]); without it,
    integer images are divided by their type's maximum (uint8: 255, uint16: 65535) and float images must already be
    in [0, 1]. One channel is repeated to three and a fourth (alpha) channel is dropped.
    """
    if isinstance(image, PIL.Image.Image):
        image = (
            np.asarray(image, dtype=np.uint16) if image.mode.startswith("I;16") else np.asarray(image.convert("RGB"))
        )
    if isinstance(image, np.ndarray):
        if image.ndim not in (2, 3):
            raise ValueError(f"{name}: a numpy image must have shape (H, W) or (H, W, C), got {image.shape}")
        tensor = torch.tensor(image)
        tensor = tensor[None] if tensor.ndim == 2 else tensor.permute(2, 0, 1)
    elif isinstance(image, torch.Tensor):
        if image.ndim not in (2, 3):
            raise ValueError(f"{name}: an image tensor must have shape (H, W) or (C, H, W), got {tuple(image.shape)}")
        tensor = image.detach().cpu()
        tensor = tensor[None] if tensor.ndim == 2 else tensor
    else:
        raise ValueError(f"{name}: expected a PIL image, numpy array or torch tensor, got {type(image).__name__}")

    channels, height, width = tensor.shape
    if channels not in (1, 3, 4):
        raise ValueError(f"{name}: expected 1, 3 or 4 channels (grayscale, RGB, RGBA), got {channels}")
    if height == 0 or width == 0:
        raise ValueError(f"{name}: the image is empty ({height}x{width})")

    if tensor.dtype not in (torch.uint8, torch.uint16) and not tensor.is_floating_point():
        raise ValueError(f"{name}: unsupported pixel type {tensor.dtype} (expected uint8, uint16 or float)")
    if rescale_factor is None and not tensor.is_floating_point():
        rescale_factor = 1.0 / torch.iinfo(tensor.dtype).max
    # In float64, so that uint8 pixels and the same pixels as floats in [0, 255] give the same float32 values.
    tensor = (tensor.to(torch.float64) * rescale_factor).to(torch.float32) if rescale_factor else tensor.float()
    low, high = tensor.min().item(), tensor.max().item()
    if not (low >= 0.0 and high <= 1.0):
        kind = "float images" if rescale_factor is None else f"pixel values times rescale_factor={rescale_factor:g}"
        raise ValueError(
            f"{name}: {kind} must have values in [0, 1], got [{low:g}, {high:g}] "
            "(pass uint8 images, or floats in [0, 255] with rescale_factor=1/255)"
        )

    if channels == 1:
        return tensor.expand(3, height, width)
    return tensor[:3]


def _as_image_list(images: Any, name: str) -> list[Any]:
    """One view or a batch of views (a list, or a 4-D array/tensor) as a list of single views."""
    if isinstance(images, list | tuple):
        return list(images)
    if isinstance(images, np.ndarray | torch.Tensor) and images.ndim == 4:
        return list(images)
    if isinstance(images, StereoImage):
        return [images]
    raise ValueError(f"{name}: expected an image or a list of images, got {type(images).__name__}")


def _resize(tensor: torch.Tensor, size: tuple[int, int], mode: str) -> torch.Tensor:
    """Resizes a (N, C, H, W) tensor; bilinear resizing is antialiased when it shrinks."""
    if tuple(tensor.shape[-2:]) == tuple(size):
        return tensor
    if mode == "bilinear":
        return F.interpolate(tensor, size=size, mode="bilinear", align_corners=False, antialias=True)
    return F.interpolate(tensor, size=size, mode=mode)


def _as_size_list(sizes: Any, name: str, batch_size: int) -> list[tuple[int, int]]:
    sizes = [(int(height), int(width)) for height, width in torch.as_tensor(sizes).reshape(-1, 2).tolist()]
    if len(sizes) != batch_size:
        raise ValueError(f"{name} has {len(sizes)} sizes for a batch of {batch_size} disparity maps")
    return sizes


def pad_to_size(tensor: torch.Tensor, size: tuple[int, int], value: float | bool = 0) -> torch.Tensor:
    """
    Pads the last two dims of `tensor` (..., h, w) at the bottom and on the right with `value` to `size` (H, W);
    the tensor keeps its place at the top-left. Any dtype (images, disparity, bool masks).
    """
    height, width = tensor.shape[-2:]
    if (height, width) == tuple(size):
        return tensor
    if height > size[0] or width > size[1]:
        raise ValueError(f"cannot pad a {height}x{width} map to the smaller size {size[0]}x{size[1]}")
    padded = tensor.new_full((*tensor.shape[:-2], *size), value)
    padded[..., :height, :width] = tensor
    return padded


def padded_size(sizes: Sequence[tuple[int, int]], multiple: int) -> tuple[int, int]:
    """The smallest (H, W), multiples of `multiple`, that holds every (h, w) of `sizes`."""
    return (
        math.ceil(max(height for height, _ in sizes) / multiple) * multiple,
        math.ceil(max(width for _, width in sizes) / multiple) * multiple,
    )


def pad_to_multiple(tensor: torch.Tensor, multiple: int, value: float | bool = 0) -> torch.Tensor:
    """Pads the last two dims (H, W) at the bottom and on the right with `value` to multiples of `multiple`."""
    return pad_to_size(tensor, padded_size([tuple(tensor.shape[-2:])], multiple), value)


class ViTAStereoImageProcessor(BaseImageProcessor):
    r"""
    Prepares stereo pairs for [`ViTAStereoModel`] and brings its disparity back to the input images.

    Each view is converted to RGB in [0, 1] (rescaled), optionally resized (both views of a pair alike, bilinear),
    normalised with `image_mean` and `image_std`, then padded at the bottom and on the right with zeros (in
    normalised space, as the released code does) to a multiple of `pad_multiple`. Pairs of different sizes in one
    batch are padded to one shared size, the largest in the batch rounded up to the multiple; each keeps its own valid
    region. This is the one implementation of these steps in the library: the pipeline, the dataset transform,
    training and evaluation all go through it ([`~ViTAStereoImageProcessor.pad`] pads already normalised views).

    ```python
    >>> inputs = processor(left, right, return_tensors="pt")
    >>> outputs = model(**inputs)
    >>> disparity = processor.post_process_disparity(
    ...     outputs, target_sizes=inputs["original_sizes"], resized_sizes=inputs["resized_sizes"]
    ... )[0]["predicted_disparity"]  # (H, W) at the size of `left`
    ```

    Args:
        rescale_factor (`float`, *optional*):
            Multiply pixel values by this (e.g. `1 / 255` for float images in [0, 255]). By default integer images
            are divided by their type's maximum (uint8: 255, uint16: 65535) and float images are taken as in [0, 1].
        do_resize (`bool`, *optional*, defaults to `True`):
            Apply `resize_scale` or `max_size`; `False` ignores them.
        resize_scale (`float`, *optional*):
            Resize both views by this factor (`round(H * s)`, `round(W * s)`) before padding.
        max_size (`int`, *optional*):
            Shrink pairs whose longer side exceeds `max_size` so that it equals `max_size` (aspect ratio kept). Pairs
            that already fit are left alone. Cannot be combined with `resize_scale`. It must be at least
            `pad_multiple`; below 256 it warns (too few backbone patches for a useful disparity).
        do_normalize (`bool`, *optional*, defaults to `True`):
            Subtract `image_mean` and divide by `image_std`.
        image_mean (`float` or `list[float]`, *optional*, defaults to the ImageNet mean `(0.485, 0.456, 0.406)`):
            Per-channel mean subtracted after rescaling to [0, 1].
        image_std (`float` or `list[float]`, *optional*, defaults to the ImageNet std `(0.229, 0.224, 0.225)`):
            Per-channel standard deviation divided by after subtracting the mean.
        do_pad (`bool`, *optional*, defaults to `True`):
            Pad to multiples of `pad_multiple`; without it, the pairs of a batch must share one size.
        pad_multiple (`int`, *optional*, defaults to 64):
            Padded height and width are multiples of this; it must be the model's `config.padding_multiple`.
    """

    model_input_names = ["pixel_values_left", "pixel_values_right"]
    valid_kwargs = ViTAStereoImageProcessorKwargs

    rescale_factor = None
    do_resize = True
    resize_scale = None
    max_size = None
    do_normalize = True
    image_mean = IMAGENET_DEFAULT_MEAN
    image_std = IMAGENET_DEFAULT_STD
    do_pad = True
    pad_multiple = 64

    def __init__(self, **kwargs: Unpack[ViTAStereoImageProcessorKwargs]):
        super().__init__(**kwargs)
        self._set_attributes(**kwargs)
        self._validate_preprocess_kwargs(**{name: getattr(self, name) for name in self._valid_kwargs_names})

    @classmethod
    def for_model(cls, config: ViTAStereoConfig) -> ViTAStereoImageProcessor:
        """The processor of a model of `config`: padding to its `config.padding_multiple`, the rest the defaults. The
        one that training, evaluation and the pipeline use by default, and that every saved model folder holds."""
        return cls(pad_multiple=config.padding_multiple)

    def _standardize_kwargs(self, image_mean=None, image_std=None, **kwargs) -> dict:
        """Mean and std as tuples (they may come as lists from JSON); this processor has no size options."""
        image_mean = tuple(image_mean) if isinstance(image_mean, list) else image_mean
        image_std = tuple(image_std) if isinstance(image_std, list) else image_std
        return {**kwargs, "image_mean": image_mean, "image_std": image_std}

    def _validate_preprocess_kwargs(
        self, rescale_factor=None, resize_scale=None, max_size=None, pad_multiple=None, **kwargs
    ) -> None:
        if rescale_factor is not None and not rescale_factor > 0:
            raise ValueError(f"rescale_factor must be positive, got {rescale_factor}")
        if resize_scale is not None and max_size is not None:
            raise ValueError(f"Give resize_scale ({resize_scale}) or max_size ({max_size}), not both")
        if resize_scale is not None and not resize_scale > 0:
            raise ValueError(f"resize_scale must be positive, got {resize_scale}")
        if pad_multiple is None or pad_multiple < 1:
            raise ValueError(f"pad_multiple must be a positive integer, got {pad_multiple}")
        if max_size is not None and max_size < pad_multiple:
            raise ValueError(
                f"max_size={max_size} is below pad_multiple={pad_multiple}, the smallest input of the model: the pair "
                "would be shrunk only to be padded back up"
            )
        if max_size is not None and max_size < MIN_SENSIBLE_SIZE:
            logger.warning_once(
                f"max_size={max_size} leaves the backbone fewer than {MIN_SENSIBLE_SIZE // BACKBONE_STRIDE} patches "
                f"along the longer side; expect a coarse, unreliable disparity (at least {MIN_SENSIBLE_SIZE} is "
                "sensible)"
            )

    def check_resize_options(self, resize_scale: float | None = None, max_size: int | None = None) -> None:
        """
        Raises a `ValueError` for resize options this processor refuses (both at once, a non-positive scale, a
        `max_size` below `pad_multiple`) and warns for a `max_size` below 256, before any image is processed.
        """
        self._validate_preprocess_kwargs(resize_scale=resize_scale, max_size=max_size, pad_multiple=self.pad_multiple)

    @staticmethod
    def _resized_size(height: int, width: int, resize_scale: float | None, max_size: int | None) -> tuple[int, int]:
        scale = resize_scale if resize_scale is not None else 1.0
        if max_size is not None and max(height, width) > max_size:
            scale = max_size / max(height, width)
        return max(1, round(height * scale)), max(1, round(width * scale))

    def preprocess(
        self,
        left_images: StereoImage | Sequence[StereoImage],
        right_images: StereoImage | Sequence[StereoImage],
        return_tensors: str | TensorType | None = None,
        **kwargs: Unpack[ViTAStereoImageProcessorKwargs],
    ) -> BatchFeature:
        """
        Prepares one stereo pair or a batch of pairs; the options override the processor's for this call.

        Args:
            left_images, right_images: one view each, or equally long lists of views (or (B, ...) arrays/tensors).
                A view is a PIL image, a (H, W) or (H, W, C) numpy array, or a (H, W) or (C, H, W) tensor, uint8,
                uint16 or float in [0, 1] (or any range that `rescale_factor` maps to [0, 1]). Both views of a pair
                must have the same size.
            return_tensors (`str` or [`~utils.TensorType`], *optional*):
                `"pt"` (or None) for torch tensors, `"np"` for numpy arrays.

        Returns:
            [`BatchFeature`] with
            - `pixel_values_left`, `pixel_values_right`: float32 (B, 3, Hp, Wp), Hp and Wp multiples of `pad_multiple`
              (with `do_pad=False`: the pairs' own size);
            - `original_sizes`: int64 (B, 2), each pair's (height, width) as given;
            - `resized_sizes`: int64 (B, 2), each pair's (height, width) after resizing, its valid region in the
              padded tensors (top-left corner).
            `model(**inputs)` takes it as it is; pass `original_sizes` (as `target_sizes`) and `resized_sizes` to
            [`~ViTAStereoImageProcessor.post_process_disparity`].
        """
        validate_typed_dict(self.valid_kwargs, kwargs)
        options = self._merge_and_standardize_kwargs(**kwargs)
        self._validate_preprocess_kwargs(**options)

        lefts, rights = _as_image_list(left_images, "left_images"), _as_image_list(right_images, "right_images")
        if len(lefts) != len(rights):
            raise ValueError(f"Got {len(lefts)} left images but {len(rights)} right images")
        if not lefts:
            raise ValueError("Got no images: pass at least one stereo pair")

        mean = torch.tensor(options["image_mean"], dtype=torch.float32).reshape(-1, 1, 1)
        std = torch.tensor(options["image_std"], dtype=torch.float32).reshape(-1, 1, 1)
        resize_scale, max_size = (
            (options["resize_scale"], options["max_size"]) if options["do_resize"] else (None,) * 2
        )
        pairs, original_sizes = [], []
        for index, (left, right) in enumerate(zip(lefts, rights, strict=True)):
            name = f"pair {index}" if len(lefts) > 1 else "pair"
            left, right = (
                _image_to_tensor(left, f"{name}, left image", options["rescale_factor"]),
                _image_to_tensor(right, f"{name}, right image", options["rescale_factor"]),
            )
            if left.shape != right.shape:
                raise ValueError(
                    f"{name}: the left image is {left.shape[1]}x{left.shape[2]} (HxW) but the right image is "
                    f"{right.shape[1]}x{right.shape[2]}; both views must have the same size"
                )
            original_sizes.append(tuple(left.shape[1:]))
            size = self._resized_size(*original_sizes[-1], resize_scale, max_size)
            if resize_scale is not None and max(size) < MIN_SENSIBLE_SIZE <= max(original_sizes[-1]):
                logger.warning_once(
                    f"resize_scale={resize_scale} shrinks a {left.shape[1]}x{left.shape[2]} pair to {size[0]}x{size[1]}, "
                    f"fewer than {MIN_SENSIBLE_SIZE // BACKBONE_STRIDE} backbone patches along the longer side; "
                    "expect a coarse, unreliable disparity"
                )
            pair = _resize(torch.stack([left, right]), size, "bilinear")
            pairs.append((pair - mean) / std if options["do_normalize"] else pair)

        inputs = self.pad(
            [left for left, _ in pairs],
            [right for _, right in pairs],
            do_pad=options["do_pad"],
            pad_multiple=options["pad_multiple"],
        )
        inputs["original_sizes"] = torch.tensor(original_sizes, dtype=torch.int64)
        return BatchFeature(data=dict(inputs), tensor_type=return_tensors)

    def pad(
        self,
        pixel_values_left: torch.Tensor | Sequence[torch.Tensor],
        pixel_values_right: torch.Tensor | Sequence[torch.Tensor],
        labels: torch.Tensor | Sequence[torch.Tensor] | None = None,
        do_pad: bool | None = None,
        pad_multiple: int | None = None,
        return_tensors: str | TensorType | None = None,
    ) -> BatchFeature:
        """
        Pads normalised views (and their ground-truth disparity) at the bottom and on the right with zeros to one
        shared size, a multiple of `pad_multiple`: the padding of [`~ViTAStereoImageProcessor.preprocess`], for
        views that are normalised already (the dataset transform's).

        Args:
            pixel_values_left, pixel_values_right: (B, 3, H, W) tensors, or lists of (3, h_i, w_i) tensors.
            labels: (B, H, W) or a list of (h_i, w_i) disparity maps, 0 where unknown; padded with 0 (unknown).
            do_pad, pad_multiple: default to the processor's; with `do_pad=False` the views are only stacked (they
                must share one size).
            return_tensors: `"pt"` (or None) for torch tensors, `"np"` for numpy arrays.

        Returns:
            [`BatchFeature`] with `pixel_values_left`, `pixel_values_right` (B, 3, Hp, Wp), `labels` (B, Hp, Wp)
            when given, and `resized_sizes` (B, 2): each pair's (h, w), its valid region, as
            [`~ViTAStereoImageProcessor.post_process_disparity`] takes it to crop the padding off again.
        """
        do_pad = self.do_pad if do_pad is None else do_pad
        pad_multiple = self.pad_multiple if pad_multiple is None else pad_multiple
        maps = {"pixel_values_left": list(pixel_values_left), "pixel_values_right": list(pixel_values_right)}
        if labels is not None:
            maps["labels"] = list(labels)
        sizes = [tuple(view.shape[-2:]) for view in maps["pixel_values_left"]]
        for name, values in maps.items():
            if [tuple(value.shape[-2:]) for value in values] != sizes:
                raise ValueError(
                    f"{name} has sizes {[tuple(value.shape[-2:]) for value in values]}, pixel_values_left {sizes}"
                )
        if not do_pad and len(set(sizes)) > 1:
            raise ValueError(f"Pairs of different sizes {sorted(set(sizes))} in one batch need do_pad=True")
        size = padded_size(sizes, pad_multiple if do_pad else 1)
        data = {name: torch.stack([pad_to_size(value, size) for value in values]) for name, values in maps.items()}
        data["resized_sizes"] = torch.tensor(sizes, dtype=torch.int64)
        return BatchFeature(data=data, tensor_type=return_tensors)

    def prepare_initial_disparity(
        self,
        disparities: Sequence[torch.Tensor | np.ndarray],
        original_sizes: torch.Tensor | Sequence[Sequence[int]],
        resized_sizes: torch.Tensor | Sequence[Sequence[int]],
        pad_size: tuple[int, int],
        working_scale: int | None = None,
    ) -> torch.Tensor:
        """
        The inverse of [`~ViTAStereoImageProcessor.post_process_disparity`] for a warm start: disparity maps at the
        original image sizes, resized as [`~ViTAStereoImageProcessor.preprocess`] resized their pairs (values scaled
        by the change of width) and padded by repeating their last row and column, as the model's
        `initial_disparity` takes them. With `working_scale` s, a map may instead be a previous pass's
        `working_disparity` of the same resized size, (ceil(h / s), ceil(w / s)) in pixels of that scale: each of its
        pixels is repeated over the s x s input pixels it stands for (values times s), so that the back end's
        average over them gives it back unchanged.

        Args:
            disparities: per pair, an (H, W) map in pixels of the original image, or a working-scale map.
            original_sizes, resized_sizes: `preprocess`'s sizes of the batch.
            pad_size: (Hp, Wp) of its `pixel_values_left`.
            working_scale: the back end's `working_scale`, to take working-scale maps; `None`: original sizes only.

        Returns:
            (B, Hp, Wp) float32.
        """
        originals = _as_size_list(original_sizes, "original_sizes", len(disparities))
        resized = _as_size_list(resized_sizes, "resized_sizes", len(disparities))
        maps = []
        for index, (disparity, original, size) in enumerate(zip(disparities, originals, resized, strict=True)):
            disparity = torch.as_tensor(disparity, dtype=torch.float32)
            working = None if working_scale is None else working_size(size, working_scale)
            if tuple(disparity.shape) == original:
                disparity = _resize(disparity[None, None], size, "bilinear") * (size[1] / original[1])
            elif tuple(disparity.shape) == working:
                disparity = disparity.repeat_interleave(working_scale, 0).repeat_interleave(working_scale, 1)
                disparity = disparity[None, None, : pad_size[0], : pad_size[1]] * working_scale
            else:
                also = "" if working is None else f", or {working[0]}x{working[1]} (a previous working_disparity)"
                raise ValueError(
                    f"initial_disparity {index} has shape {tuple(disparity.shape)}, its pair is "
                    f"{original[0]}x{original[1]}{also}"
                )
            padding = (0, pad_size[1] - disparity.shape[-1], 0, pad_size[0] - disparity.shape[-2])
            maps.append(F.pad(disparity, padding, mode="replicate")[0, 0])
        return torch.stack(maps)

    def post_process_disparity(
        self,
        outputs: ModelOutput | torch.Tensor,
        target_sizes: torch.Tensor | Sequence[Sequence[int]] | None = None,
        resized_sizes: torch.Tensor | Sequence[Sequence[int]] | None = None,
        resample: str = "bilinear",
        confidence: torch.Tensor | None = None,
    ) -> list[dict[str, torch.Tensor]]:
        """
        Crops the padding off the predicted disparity (and its confidence) and undoes the resize of preprocessing, in
        the manner of `post_process_depth_estimation`.

        Disparity is a horizontal distance in pixels, so when a map is resized back from width `w` to width `W` its
        values are multiplied by `W / w` as well.

        Args:
            outputs ([`ViTAStereoOutput`] or `torch.Tensor`):
                The model output (its `predicted_disparity` is used) or a disparity tensor of shape (B, Hp, Wp).
            target_sizes (`torch.Tensor` or list of `(height, width)`, *optional*):
                Per pair, the size to return: the `original_sizes` of [`~ViTAStereoImageProcessor.preprocess`].
                Without it, maps are only cropped (to `resized_sizes`), not resized.
            resized_sizes (`torch.Tensor` or list of `(height, width)`, *optional*):
                Per pair, the valid region of the padded map, as in `resized_sizes`. Defaults to `target_sizes`
                (no resize); without either, maps are returned whole.
            resample (`str`, *optional*, defaults to `"bilinear"`):
                How maps are resized back: `"bilinear"` (smooth; antialiased when it shrinks) or `"nearest"` (keeps
                predicted values, no blending across depth edges).
            confidence (`torch.Tensor` of shape (B, Hp, Wp), *optional*):
                A per-pixel confidence to crop and resize alike (its values kept); defaults to the model output's
                `confidence`, when it has one.

        Returns:
            `list[dict]`, one per pair: `{"predicted_disparity": float32 tensor (H, W)}`, with
            `"confidence": float32 tensor (H, W)` in [0, 1] when there is one.
        """
        if resample not in DISPARITY_RESAMPLING_MODES:
            raise ValueError(f"resample must be one of {sorted(DISPARITY_RESAMPLING_MODES)}, got {resample!r}")
        disparity = outputs.predicted_disparity if isinstance(outputs, ModelOutput) else outputs
        if confidence is None and isinstance(outputs, ModelOutput):
            confidence = outputs.get("confidence")
        if disparity.ndim == 4 and disparity.shape[1] == 1:
            disparity = disparity[:, 0]
        if disparity.ndim != 3:
            raise ValueError(f"Expected disparity of shape (B, H, W), got {tuple(disparity.shape)}")
        whole = [tuple(disparity.shape[-2:])] * len(disparity)
        targets = None if target_sizes is None else _as_size_list(target_sizes, "target_sizes", len(disparity))
        resized = (
            _as_size_list(resized_sizes, "resized_sizes", len(disparity)) if resized_sizes is not None else targets
        ) or whole

        if confidence is not None and confidence.shape != disparity.shape:
            raise ValueError(
                f"confidence {tuple(confidence.shape)} and disparity {tuple(disparity.shape)} differ in shape"
            )

        def restore(values: torch.Tensor, valid: tuple[int, int], target: tuple[int, int]) -> torch.Tensor:
            """One (Hp, Wp) map cropped to `valid` and resized to `target`, float32 (values unscaled)."""
            cropped = values[: valid[0], : valid[1]].to(torch.float32, copy=True)
            if target == valid:
                return cropped
            return _resize(cropped[None, None], target, DISPARITY_RESAMPLING_MODES[resample])[0, 0]

        results = []
        for index, (valid, target) in enumerate(zip(resized, targets or resized, strict=True)):
            if valid[0] > disparity.shape[1] or valid[1] > disparity.shape[2]:
                raise ValueError(
                    f"A valid region of {valid[0]}x{valid[1]} does not fit a disparity map of "
                    f"{disparity.shape[1]}x{disparity.shape[2]}"
                )
            result = {"predicted_disparity": restore(disparity[index], valid, target) * (target[1] / valid[1])}
            if confidence is not None:
                result["confidence"] = restore(confidence[index], valid, target).clamp(0, 1)
            results.append(result)
        return results


__all__ = [
    "ViTAStereoImageProcessor",
    "pad_to_multiple",
    "pad_to_size",
    "padded_size",
]
