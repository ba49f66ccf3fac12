"""The `stereo-matching` pipeline: stereo pairs (paths, PIL images or arrays) in, disparity (and depth) out."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Sequence
from typing import Any

import numpy as np
import PIL.Image
import torch
from transformers import Pipeline, PreTrainedModel
from transformers.utils import logging

from . import hardware
from .backends.base import working_size
from .configuration_vitastereo import ViTAStereoConfig
from .consistency import DEFAULT_LR_THRESHOLD, flip_view, left_right_consistency
from .data.io import read_image
from .disparity import check_depth_camera, disparity_to_depth
from .image_processing_vitastereo import ViTAStereoImageProcessor
from .memory import available_memory, check_inference_memory
from .visualization import DEFAULT_COLORMAP, colorize_disparity

logger = logging.get_logger(__name__)


def warn_if_overflowed(disparity: torch.Tensor) -> None:
    """Warns when a float16 pass gave a disparity that is not finite somewhere: the model's activations overflowed
    float16 (the shipped model's context features do; docs/deployment.md, "Known limits")."""
    share = (~torch.isfinite(disparity)).float().mean().item()
    if share:
        logger.warning(
            f"the float16 disparity is not finite at {share:.0%} of the pixels: this model's activations overflow "
            "float16; use dtype='bfloat16' (the same range as float32) or 'float32'"
        )

ImageSource = str | os.PathLike | PIL.Image.Image | np.ndarray | torch.Tensor
"""One view for the pipeline: an image file path, or anything [`ViTAStereoImageProcessor`] takes."""


def _is_batch(value: Any) -> bool:
    """A (B, ...) stack of views: a 4-D array or tensor."""
    return isinstance(value, np.ndarray | torch.Tensor) and value.ndim == 4


def _is_view(value: Any) -> bool:
    return isinstance(value, ImageSource) and not _is_batch(value)


def _load_view(view: ImageSource) -> PIL.Image.Image | np.ndarray | torch.Tensor:
    return read_image(view) if isinstance(view, str | os.PathLike) else view


class StereoMatchingPipeline(Pipeline):
    """
    Disparity for rectified stereo pairs, at the size of the input images.

    ```python
    >>> from transformers import pipeline
    >>> import vitas_hf  # registers the task

    >>> stereo = pipeline("stereo-matching", model="path/to/vitastereo")
    >>> result = stereo(("left.png", "right.png"), focal_length=721.5, baseline=0.54)
    >>> result["predicted_disparity"].shape, result["depth"].shape  # (H, W) each
    >>> result["disparity"].save("disparity.png")  # colourised
    ```

    Inputs are one pair `(left, right)`, a list of pairs, or `pipe(left, right)` / `pipe(lefts, rights)`; each view is
    an image path, a PIL image, a numpy array or a tensor. A single pair gives one dict, a list gives a list of dicts:

    - `"predicted_disparity"`: float32 tensor (H, W), disparity in pixels at the original image size;
    - `"confidence"`: float32 tensor (H, W) in [0, 1] at the same size: how much the model's matching evidence
      supports each pixel's disparity (with a learned head, its estimate of P(error < 2 px)), from the same pass
      (see docs/inference.md, "Confidence");
    - `"disparity"`: a `PIL.Image` of it, colourised by [`colorize_disparity`];
    - `"depth"`: float32 tensor (H, W) in metres, only when `focal_length` and `baseline` are given (0 where the
      disparity is not positive, and outside `valid_mask` with `lr_check`);
    - `"valid_mask"`: bool tensor (H, W), only with `lr_check`: pixels that pass the left-right check and whose match
      lies inside the right image (see [`~vitas_hf.consistency.left_right_consistency`]);
    - `"iterations_used"`: `int`, only with `num_iterations="auto"`: the refinement steps the pair ran;
    - `"first_update"`: `float`, with `"auto"` or an `initial_disparity`: how far the first step moved the pair, in
      pixels of the model's input ([`~vitas_hf.backends.base.update_size`]; a scene-cut guard reads it);
    - `"working_disparity"`: float32 tensor (ceil(h / 4), ceil(w / 4)) for the model's input of h x w (the resized
      pair): the final disparity at the back end's working scale, before its upsampling, in pixels of that scale;
      the warm start of the next video frame of the same size ([`~vitas_hf.warm_start.VideoWarmStart`] passes it
      as `initial_disparity`).

    Options (at construction or per call):
        batch_size (`int`): pairs per forward pass (pairs of different sizes are padded to a shared size).
        num_iterations (`int` or `"auto"`): GRU refinement iterations (the model's `eval_iterations` by default);
            `"auto"` stops each pair once a step moves it by at most `tolerance` pixels (default
            `vitas_hf.modeling_vitastereo.DEFAULT_TOLERANCE`), after `max_iterations` steps at most (default
            `eval_iterations`).
        initial_disparity (per call: an (H, W) tensor or array for one pair, a list of them for a list of pairs):
            a warm start at the original image size, e.g. the previous video frame's `predicted_disparity`, or
            that frame's `"working_disparity"`, from which the refinement continues where it ended
            ([`~vitas_hf.warm_start.VideoWarmStart`] passes it and adds a scene-cut guard); not with `lr_check`.
        resize_scale (`float`) or max_size (`int`): resize pairs before the model; disparity is brought back to the
            original size and scale.
        coarse_to_fine (`float` in (0, 1), per call): predict each pair at this scale first, then warm-start the
            original-size pass from that answer (as `initial_disparity`; not with it, `resize_scale`, `max_size` or
            `lr_check`); the result is the original-size pass's. See docs/inference.md for when it pays.
        dtype (`"auto"`, `"float32"`, `"bfloat16"`, `"float16"` or `torch.dtype`): autocast the forward pass to this
            dtype. `"auto"` (the default) is bfloat16 where the device computes it natively (CUDA with bfloat16, CPUs
            with AMX or AVX-512 BF16) and float32 elsewhere ([`vitas_hf.hardware.auto_dtype`]); bfloat16 asked for
            on a CPU that emulates it runs, slower than float32, with a warning. The model's convolution weights
            are laid out as is fastest for the compute dtype ([`~ViTAStereoModel.to_fastest_layout`]).
        memory_limit (`int`): bytes a forward pass may need, by `vitas_hf.memory.estimate_inference_memory`; a pass
            estimated above it is refused with an `InsufficientMemoryError` that gives the estimate and a `max_size`
            that fits. Default: the memory available when the pass starts; `float("inf")` turns the check off.
        focal_length (`float`, pixels) and baseline (`float`, metres): also return depth.
        lr_check (`float` or `True`): also return `valid_mask`, with this threshold in pixels (`True`: 1 px). The right
            view's disparity comes from the flip-and-swap pair `(flip(right), flip(left))`, run in the same forward
            pass as the pair: each pass holds twice as many pairs (and takes about twice the time and memory).
        colormap (`str`) and max_disparity (`float`): the colour scale of `"disparity"`.
    """

    _load_processor = False
    _load_image_processor = None
    _load_feature_extractor = False
    _load_tokenizer = False

    def __init__(
        self,
        model: PreTrainedModel,
        image_processor: ViTAStereoImageProcessor | None = None,
        dtype: str | torch.dtype | None = None,
        **kwargs,
    ):
        model_type = getattr(model.config, "model_type", None)
        if model_type != ViTAStereoConfig.model_type:
            raise ValueError(
                f"The stereo-matching pipeline needs a ViTAStereo model (model_type {ViTAStereoConfig.model_type!r}), "
                f"got a {type(model).__name__} (model_type {model_type!r})"
            )
        if image_processor is None:
            image_processor = ViTAStereoImageProcessor.for_model(model.config)
        super().__init__(model=model, image_processor=image_processor, **kwargs)
        # The base class takes `dtype` as the dtype the model was loaded in; here it also sets the autocast dtype.
        if dtype is None or dtype == "auto":
            logger.info(hardware.describe_auto_dtype(self.device))
        self._forward_params.update(self._sanitize_parameters(dtype="auto" if dtype is None else dtype)[1])

    def _sanitize_parameters(
        self,
        num_iterations: int | None = None,
        resize_scale: float | None = None,
        max_size: int | None = None,
        dtype: str | torch.dtype | None = None,
        focal_length: float | None = None,
        baseline: float | None = None,
        colormap: str | None = None,
        max_disparity: float | None = None,
        memory_limit: float | None = None,
        lr_check: float | bool | None = None,
        max_iterations: int | None = None,
        tolerance: float | None = None,
    ) -> tuple[dict, dict, dict]:
        preprocess_params = {
            name: value
            for name, value in (("resize_scale", resize_scale), ("max_size", max_size))
            if value is not None
        }
        threshold = None
        if lr_check is not None and lr_check is not False:
            threshold = DEFAULT_LR_THRESHOLD if lr_check is True else float(lr_check)
            if not threshold > 0:
                raise ValueError(f"lr_check must be True or a positive threshold in pixels, got {lr_check}")
        forward_params = {
            name: value
            for name, value in (
                ("num_iterations", num_iterations),
                ("max_iterations", max_iterations),
                ("tolerance", tolerance),
            )
            if value is not None
        }
        if dtype is not None:
            hardware.resolve_dtype(dtype, self.device)  # refuses an unknown dtype when it is given
            forward_params["dtype"] = dtype
        if memory_limit is not None:
            if not memory_limit > 0:
                raise ValueError(f"memory_limit must be a positive number of bytes, got {memory_limit}")
            forward_params["memory_limit"] = memory_limit
        check_depth_camera(focal_length, baseline)
        postprocess_params = {
            name: value
            for name, value in (
                ("focal_length", focal_length),
                ("baseline", baseline),
                ("colormap", colormap),
                ("max_disparity", max_disparity),
            )
            if value is not None
        }
        if lr_check is not None:  # False turns off a check set at construction
            preprocess_params["with_flipped"] = threshold is not None
            postprocess_params["lr_threshold"] = threshold
        return preprocess_params, forward_params, postprocess_params

    def __call__(
        self,
        inputs: tuple[ImageSource, ImageSource] | Sequence[tuple[ImageSource, ImageSource]] | ImageSource,
        right_images: ImageSource | Sequence[ImageSource] | None = None,
        batch_size: int | None = None,
        **kwargs,
    ) -> dict[str, Any] | list[dict[str, Any]]:
        """
        Predicts disparity for one pair or a list of pairs; see the class docstring for inputs, options and outputs.
        """
        pairs, is_single_pair = self._as_pairs(inputs, right_images)
        initial_disparity = kwargs.pop("initial_disparity", None)
        coarse_scale = kwargs.pop("coarse_to_fine", None)
        if coarse_scale is not None:  # one map per pair, at each pair's original size
            initial_disparity = self._coarse_pass(pairs, coarse_scale, initial_disparity, batch_size, kwargs)
        elif initial_disparity is not None:
            initial_disparity = [initial_disparity] if is_single_pair else list(initial_disparity)
            if len(initial_disparity) != len(pairs):
                raise ValueError(f"Got {len(initial_disparity)} initial_disparity maps for {len(pairs)} pairs")
            if self._checks_left_right(kwargs):
                raise ValueError("initial_disparity and lr_check do not go together: a warm start has no right view")
        batch_size = batch_size or self._batch_size or 1
        batches = [
            {
                "pairs": pairs[start : start + batch_size],
                "initial_disparity": None
                if initial_disparity is None
                else initial_disparity[start : start + batch_size],
            }
            for start in range(0, len(pairs), batch_size)
        ]
        results = [result for batch in super().__call__(batches, batch_size=1, **kwargs) for result in batch]
        return results[0] if is_single_pair else results

    def _coarse_pass(
        self, pairs: list, scale: float, initial_disparity: Any, batch_size: int | None, options: dict[str, Any]
    ) -> list[torch.Tensor]:
        """The `predicted_disparity` of each pair at `scale` of its size (brought back to the original size), which
        `coarse_to_fine` warm-starts the full-size pass from; refuses the options it does not go with."""
        if isinstance(scale, bool) or not isinstance(scale, int | float) or not 0 < scale < 1:
            raise ValueError(f"coarse_to_fine must be a scale between 0 and 1 (e.g. 0.5), got {scale!r}")
        if initial_disparity is not None:
            raise ValueError("coarse_to_fine and initial_disparity do not go together: the coarse pass is the start")
        if self._checks_left_right(options):
            raise ValueError("coarse_to_fine and lr_check do not go together: the fine pass has no right view")
        for name in ("resize_scale", "max_size"):
            if options.get(name, self._preprocess_params.get(name)) is not None:
                raise ValueError(f"coarse_to_fine does not go with {name}: the fine pass runs at the original size")
        coarse = self(pairs, batch_size=batch_size, resize_scale=scale, **options)
        return [result["predicted_disparity"] for result in coarse]

    def _checks_left_right(self, options: dict[str, Any]) -> bool:
        """Whether a call with `options` runs the left-right check (per call, or set at construction)."""
        lr_check = options.get("lr_check")
        return bool(self._preprocess_params.get("with_flipped")) if lr_check is None else lr_check is not False

    @staticmethod
    def _as_pairs(inputs: Any, right_images: Any) -> tuple[list[tuple[ImageSource, ImageSource]], bool]:
        """The inputs as a list of (left, right) pairs, and whether they were a single pair."""
        if right_images is not None:
            if _is_batch(inputs) and _is_batch(right_images):
                inputs, right_images = list(inputs), list(right_images)
            if _is_view(inputs) and _is_view(right_images):
                return [(inputs, right_images)], True
            if isinstance(inputs, list | tuple) and isinstance(right_images, list | tuple):
                if len(inputs) != len(right_images):
                    raise ValueError(f"Got {len(inputs)} left images but {len(right_images)} right images")
                pairs = list(zip(inputs, right_images, strict=True))
            else:
                raise ValueError("pipe(left, right) takes two images or two equally long lists of images")
        elif isinstance(inputs, list | tuple) and len(inputs) == 2 and all(_is_view(view) for view in inputs):
            return [tuple(inputs)], True
        elif isinstance(inputs, list | tuple):
            pairs = list(inputs)
        else:
            raise ValueError(f"Expected a (left, right) pair or a list of pairs, got {type(inputs).__name__}")

        if not pairs:
            raise ValueError("Got no stereo pairs")
        for index, pair in enumerate(pairs):
            if not (isinstance(pair, list | tuple) and len(pair) == 2 and all(_is_view(view) for view in pair)):
                raise ValueError(
                    f"Pair {index} is not a (left, right) pair of images (paths, PIL images, arrays or tensors)"
                )
        return [tuple(pair) for pair in pairs], False

    def preprocess(self, batch: dict[str, Any], with_flipped: bool = False, **processor_options) -> dict[str, Any]:
        """
        The processed batch of `batch["pairs"]`, with their `batch["initial_disparity"]` (a list of maps, or None)
        brought to the model's input frame; `with_flipped` appends their flip-and-swap pairs (for the right views).
        """
        pairs = batch["pairs"]
        lefts = [_load_view(left) for left, _ in pairs]
        rights = [_load_view(right) for _, right in pairs]
        if with_flipped:
            lefts, rights = lefts + [flip_view(view) for view in rights], rights + [flip_view(view) for view in lefts]
        inputs = self.image_processor(lefts, rights, return_tensors="pt", **processor_options)
        if batch["initial_disparity"] is not None:
            inputs["initial_disparity"] = self.image_processor.prepare_initial_disparity(
                batch["initial_disparity"],
                inputs["original_sizes"],
                inputs["resized_sizes"],
                tuple(inputs["pixel_values_left"].shape[-2:]),
                self.model.backend.working_scale,
            )
        return inputs

    def _forward(
        self,
        model_inputs: dict[str, Any],
        num_iterations: int | str | None = None,
        dtype: str | torch.dtype = "auto",
        memory_limit: float | None = None,
        max_iterations: int | None = None,
        tolerance: float | None = None,
    ) -> dict[str, torch.Tensor]:
        autocast_dtype = hardware.resolve_dtype(dtype, self.device)
        autocast_dtype = None if autocast_dtype == torch.float32 else autocast_dtype
        if autocast_dtype is not None and not torch.amp.is_autocast_available(self.device.type):
            raise ValueError(f"Autocast to {autocast_dtype} is not available on {self.device.type}")
        batch_size, _, height, width = model_inputs["pixel_values_left"].shape
        compute_dtype = autocast_dtype or self.model.dtype
        hardware.warn_if_emulated(compute_dtype, self.device)
        check_inference_memory(
            self.model.config,
            (height, width),
            compute_dtype,
            available_memory(self.device) if memory_limit is None else memory_limit,
            batch_size,
        )
        autocast = (
            torch.autocast(self.device.type, dtype=autocast_dtype)
            if autocast_dtype is not None
            else contextlib.nullcontext()
        )
        self.model.to_fastest_layout(compute_dtype)
        with autocast:
            outputs = self.model(
                **model_inputs,
                num_iterations=num_iterations,
                max_iterations=max_iterations,
                tolerance=tolerance,
                output_confidence=True,
            )
        if compute_dtype == torch.float16:  # float16's range ends at 65,504; bfloat16 and float32 reach 3e38
            warn_if_overflowed(outputs.predicted_disparity)
        return {
            "predicted_disparity": outputs.predicted_disparity.float(),
            "confidence": outputs.confidence,
            "original_sizes": model_inputs["original_sizes"],
            "resized_sizes": model_inputs["resized_sizes"],
            "iterations_used": outputs.iterations_used,
            "first_update": outputs.first_update,
            "working_disparity": outputs.working_disparity,
        }

    def postprocess(
        self,
        model_outputs: dict[str, torch.Tensor],
        focal_length: float | None = None,
        baseline: float | None = None,
        colormap: str = DEFAULT_COLORMAP,
        max_disparity: float | None = None,
        lr_threshold: float | None = None,
    ) -> list[dict[str, Any]]:
        results = self.image_processor.post_process_disparity(
            model_outputs["predicted_disparity"],
            target_sizes=model_outputs["original_sizes"],
            resized_sizes=model_outputs["resized_sizes"],
            confidence=model_outputs["confidence"],
        )
        if lr_threshold is not None:  # the second half holds the flip-and-swap passes, mirrored right disparities
            results, flipped = results[: len(results) // 2], results[len(results) // 2 :]
            for result, right in zip(results, flipped, strict=True):
                result["valid_mask"] = left_right_consistency(
                    result["predicted_disparity"], right["predicted_disparity"].flip(-1), lr_threshold
                )
        for name in ("iterations_used", "first_update"):
            if model_outputs[name] is not None:
                # with lr_check the outputs hold the flip-and-swap passes after the pairs: zip stops at the pairs
                for result, value in zip(results, model_outputs[name].tolist(), strict=False):
                    result[name] = value
        if model_outputs["working_disparity"] is not None:
            scale = self.model.backend.working_scale
            maps, sizes = model_outputs["working_disparity"], model_outputs["resized_sizes"].tolist()
            for result, working, size in zip(results, maps, sizes, strict=False):
                height, width = working_size(size, scale)
                result["working_disparity"] = working[:height, :width].float()
        for result in results:
            disparity = result["predicted_disparity"]
            result["disparity"] = colorize_disparity(disparity, max_disparity=max_disparity, colormap=colormap)
            if focal_length is not None:
                depth = disparity_to_depth(disparity, focal_length, baseline)
                result["depth"] = depth if lr_threshold is None else torch.where(result["valid_mask"], depth, 0.0)
        return results


__all__ = ["StereoMatchingPipeline"]
