"""The contract of a cost-volume back end ([`StereoBackend`]) and what it returns ([`StereoBackendOutput`]). Its input,
the adapter's [`~vitas_hf.adapter.pyramid.FeaturePyramid`], is defined beside the adapter, so that the adapter needs
nothing from the back ends."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from ..adapter.pyramid import FeaturePyramid
from ..configuration_vitastereo import ViTAStereoConfig
from ..losses import config_loss_options


@dataclass
class StereoBackendOutput:
    """
    What a back end returns; disparities are in full-resolution pixels, (B, H, W), float32.

    Attributes:
        predicted_disparity: the final disparity.
        initial_disparity: the back end's first estimate, when asked for (`output_all`).
        disparity_predictions: the disparity after every refinement step, when asked for; the sequence its loss
            supervises.
        vertical_flow_predictions: for a back end that estimates a 2D flow (CREStereo), the vertical component of
            every step, which its loss drives to 0; when asked for.
        iterations_used: (B,) int64, the refinement steps each pair ran at the finest scale; set with a `tolerance`.
        first_update: (B,) float32, each pair's [`update_size`] after the first step of the recurrence a warm start
            enters (IGEV, GMStereo: at 1/4; CREStereo: its 1/16 cascade), in full-resolution pixels; set with a
            `tolerance` or an `initial_disparity` (a scene-cut guard reads it).
        confidence: (B, H, W) float32 in [0, 1], how much the back end's matching evidence supports
            `predicted_disparity` at each pixel ([`~vitas_hf.backends.confidence`]); when asked for
            (`output_confidence`).
        working_disparity: (B, H / s, W / s) float32, s = the back end's `working_scale`: the final disparity at
            the scale its last recurrence ran at, before the upsampling, in pixels of that scale; set by the
            inference path (not with `output_all`). A warm start from it ([`warm_start_at`] leaves a map of the
            working size as it is) continues the recurrence from where it ended, where the upsampled
            `predicted_disparity`, averaged back down, starts it off its own fixed point.
    """

    predicted_disparity: torch.Tensor
    initial_disparity: torch.Tensor | None = None
    disparity_predictions: tuple[torch.Tensor, ...] | None = None
    vertical_flow_predictions: tuple[torch.Tensor, ...] | None = None
    iterations_used: torch.Tensor | None = None
    first_update: torch.Tensor | None = None
    confidence: torch.Tensor | None = None
    working_disparity: torch.Tensor | None = None


UPDATE_PERCENTILE = 0.9
"""The share of a pair's pixels whose update [`update_size`] bounds: its 90th percentile of |delta|."""


def update_size(delta: torch.Tensor) -> torch.Tensor:
    """
    How much one refinement step moved each pair: the `UPDATE_PERCENTILE` quantile of |delta| over its pixels.

    Args:
        delta: (B, C, h, w) update in full-resolution pixels (for a 2D flow, C = 2: the larger component counts).

    Returns:
        (B,) float32.
    """
    moved = delta.detach().float().abs().amax(dim=1).flatten(1)
    return torch.quantile(moved, UPDATE_PERCENTILE, dim=1)


def warm_start_at(initial_disparity: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(B, H', W') disparity in pixels of its own width -> (B, 1, h, w) in pixels of the working scale `size`, float32
    (the mean of the pixels each working pixel covers, scaled by w / W'; a map of the working size comes back
    unchanged)."""
    height, width = size
    scaled = F.adaptive_avg_pool2d(initial_disparity.detach().float()[:, None], (height, width))
    return scaled * (width / initial_disparity.shape[-1])


def working_size(size: tuple[int, int], working_scale: int) -> tuple[int, int]:
    """The size (ceil(h / s), ceil(w / s)) at working scale s of an (h, w) image: the part of a padded input's
    `working_disparity` that covers it."""
    return tuple(-(-side // working_scale) for side in size)


ALL_ACTIVE = True
"""What [`RefinementStop.step`] returns when every active pair stops (always so after the last step)."""


class RefinementStop:
    """
    Per-pair bookkeeping of a back end's refinement loop at one scale: which pairs of the batch still refine, how
    many steps each ran, and (with a `tolerance`) when each stops. Without a tolerance every pair runs
    `num_iterations` steps and nothing is measured (but the first step, with `measure`), so the fixed-count path
    computes what it always did.

    A back end calls [`step`] after each update with the update of the active pairs; it returns which of them stop
    now (`None` while none does, [`ALL_ACTIVE`] when every active pair does), and the back end then removes those
    rows from its per-pair state ([`keep`]), after [`finish`]ing them with their final prediction. The fixed count
    only ever meets `None` and [`ALL_ACTIVE`], plain Python values: no step reads a tensor's value to decide, so the
    loop traces (torch.export, torch.compile) as it always did.

    Args:
        batch_size: pairs in the batch.
        num_iterations: the most steps a pair runs.
        tolerance: stop a pair once its [`update_size`] is at most this, in full-resolution pixels; `None`: the
            fixed count.
        measure: record each pair's first update ([`first_update`]) even without a tolerance.
    """

    def __init__(self, batch_size: int, num_iterations: int, tolerance: float | None = None, measure: bool = False):
        self.num_iterations = num_iterations
        self.tolerance = tolerance
        self.measure = measure or tolerance is not None
        self.active = torch.arange(batch_size)
        self.iterations_used = torch.zeros(batch_size, dtype=torch.long)
        self.first_update = torch.zeros(batch_size) if self.measure else None
        self.final: torch.Tensor | None = None
        self.final_working: torch.Tensor | None = None

    def step(self, iteration: int, delta: torch.Tensor, scale: float) -> torch.Tensor | bool | None:
        """
        After step `iteration` (0-based) of the active pairs: `delta` (A, C, h, w) their update in pixels of the
        working scale, `scale` full-resolution pixels per working pixel. Returns (A,) bool, the pairs that stop now,
        [`ALL_ACTIVE`] when all of them do (every pair stops after the last step), or `None` while none does.
        """
        self.iterations_used[self.active] += 1
        if self.tolerance is not None or (self.measure and iteration == 0):
            size = update_size(delta).cpu() * scale
            if iteration == 0:
                self.first_update[self.active] = size
        if iteration == self.num_iterations - 1:
            return ALL_ACTIVE
        if self.tolerance is None:
            return None
        stopping = size <= self.tolerance
        if stopping.all():
            return ALL_ACTIVE
        return stopping if stopping.any() else None

    def finish(
        self, stopping: torch.Tensor | bool, prediction: torch.Tensor, working: torch.Tensor | None = None
    ) -> None:
        """Stores the final `prediction` (N, ...) of the `N` pairs `stopping` marks ([`ALL_ACTIVE`]: every active
        pair), and their `working` map (N, ...) at the working scale when given ([`final_working`]), then drops them
        from the active ones."""
        # the whole batch at once, decided without comparing sizes (a traced batch size stays symbolic)
        whole_batch = stopping is ALL_ACTIVE and self.final is None
        stopped = self.active if stopping is ALL_ACTIVE else self.active[stopping]
        self.final = self._stored(self.final, stopped, prediction, whole_batch)
        if working is not None:
            self.final_working = self._stored(self.final_working, stopped, working, whole_batch)
        self.active = self.active[:0] if stopping is ALL_ACTIVE else self.active[~stopping]

    def _stored(
        self, store: torch.Tensor | None, stopped: torch.Tensor, values: torch.Tensor, whole_batch: bool
    ) -> torch.Tensor:
        """`store` (B, ...) with the rows `stopped` set to `values`; the `whole_batch` at once is `values` itself,
        as the fixed-count loop always returned it."""
        if whole_batch:
            return values
        if store is None:
            store = values.new_zeros((len(self.iterations_used), *values.shape[1:]))
        store[stopped.to(values.device)] = values
        return store

    @property
    def done(self) -> bool:
        """Whether every pair has stopped."""
        return len(self.active) == 0


def keep(tensor: torch.Tensor, rows: torch.Tensor | bool) -> torch.Tensor:
    """The rows of `tensor` (N, ...) that `rows` (N,) bool marks; `tensor` itself for [`ALL_ACTIVE`]."""
    return tensor if rows is ALL_ACTIVE else tensor[rows.to(tensor.device)]


class StereoBackend(nn.Module, ABC):
    """
    A back end of [`~vitas_hf.ViTAStereoModel`]: it turns the ViTAS feature pyramid of a stereo pair into disparity.
    A new back end subclasses this, lives in a folder of its own under `backends/` (its blocks, its constants, its
    memory estimate) and is named in `BACKEND_CLASSES`; the model, the pipeline's memory check and
    `compile_repeated_blocks` then use it through this contract alone:

    - `__init__(config)`: built from a [`ViTAStereoConfig`], calling `super().__init__(config)` first, which sets
      the fields every back end's loss reads (`max_disparity`, `loss_gamma`, `loss_options`); then it reads its own
      `<name>_*` fields.
    - `forward(pyramid, image_left, image_right, num_iterations, output_all=False, tolerance=None,
      initial_disparity=None, output_confidence=False)` -> [`StereoBackendOutput`]:
      `pyramid` is the adapter's [`FeaturePyramid`] of both views (levels at 1/4, 1/8, 1/16, 1/32 of the input, the
      widths of `config.sdm_channels`); `image_left`, `image_right` are the (B, 3, H, W) normalised, padded images
      (H and W multiples of `config.padding_multiple`). `num_iterations` is the number of refinement steps at the
      finest scale of the back end's recurrence, the one count the model passes on (`config.train_iterations` in
      training, `config.eval_iterations` otherwise, or the caller's); each back end documents what else it derives
      from it. Without `output_all` only `predicted_disparity` is set (the cheap inference path); with it, every
      field its loss needs. With a `tolerance` (full-resolution pixels; never with `output_all`) `num_iterations`
      is the most steps: each pair stops once its [`update_size`] is at most `tolerance`, its finished rows dropped
      from the per-pair state (so they cost nothing more), and `iterations_used` and `first_update` are set; a
      [`RefinementStop`] per scale keeps that account. `initial_disparity`, (B, H, W) full-resolution pixels or
      (B, H / s, W / s) at the `working_scale` s in pixels of that scale, is a warm start: the recurrence starts
      from it ([`warm_start_at`] its working scale) instead of the back end's own first estimate, and
      `first_update` is set. Without either, the fixed count runs exactly as it always did. With
      `output_confidence`, `confidence` is set too, from the matching evidence of the same pass (no second pass;
      the disparity is the same with or without it). The inference path also sets `working_disparity`, the final
      disparity at the working scale (what a warm start of the next video frame continues from).
    - `loss(output, target)` -> scalar: its own training loss of `forward(..., output_all=True)`'s output against
      (B, H, W) ground-truth disparity (0 where unknown; the valid pixels are those of
      [`~vitas_hf.disparity.valid_disparity_mask`] below `config.max_disparity`); NaN when no pixel is valid.
    - `init_weights_as_released()`: optional, the released code's initialisation where it differs from the
      library's (IGEV: PyTorch's default outside the context network, so that the GRUs' gates do not start
      saturated).
    - `working_scale`: the factor between the input and the scale of its last recurrence (4 for the three back
      ends here), the size of its `working_disparity`.
    - `_repeated_blocks`: the class names of its blocks that run once per iteration with the same shapes, which
      [`~vitas_hf.ViTAStereoModel.compile_repeated_blocks`] compiles (as diffusers declares them on the class
      that owns the blocks).
    - `estimate_memory(config, size, dtype, batch_size)` -> bytes: the activation memory its forward pass holds at
      its largest, on top of the feature pyramid it is given (which the caller counts), for an inference pass with
      no gradients. The pipeline's memory check adds it to the backbone's and the adapter's; it must stay within 2x
      of the measured peak (`benchmarks/measure_memory.py`, `tests/test_backends.py`).
    """

    _repeated_blocks: ClassVar[tuple[str, ...]] = ()
    working_scale: ClassVar[int] = 4

    def __init__(self, config: ViTAStereoConfig):
        super().__init__()
        self.max_disparity = config.max_disparity  # the largest ground-truth disparity that counts in the loss
        self.loss_gamma = config.loss_gamma
        self.loss_options = config_loss_options(config)  # the keyword arguments of the losses in `vitas_hf.losses`

    def init_weights_as_released(self) -> None:
        """
        Re-initialises, where the released code of the back end initialises differently from the library's default
        (Kaiming-normal convolutions, [`~vitas_hf.ViTAStereoPreTrainedModel._init_weights`]), the layers it names, as
        the released code does. The model calls it once the back end's layers have their default initialisation,
        under transformers' initialisation guards, so weights loaded from a checkpoint are never touched. The default
        keeps the library's initialisation.
        """

    @abstractmethod
    def forward(
        self,
        pyramid: FeaturePyramid,
        image_left: torch.Tensor,
        image_right: torch.Tensor,
        num_iterations: int,
        output_all: bool = False,
        tolerance: float | None = None,
        initial_disparity: torch.Tensor | None = None,
        output_confidence: bool = False,
    ) -> StereoBackendOutput:
        """Disparity of the pair; see the class docstring for the arguments."""

    @abstractmethod
    def loss(self, output: StereoBackendOutput, target: torch.Tensor) -> torch.Tensor:
        """The back end's training loss of `output` (from `output_all=True`) against (B, H, W) ground truth."""

    @staticmethod
    @abstractmethod
    def estimate_memory(
        config: ViTAStereoConfig, size: tuple[int, int], dtype: torch.dtype = torch.float32, batch_size: int = 1
    ) -> float:
        """Bytes of activations at the back end's largest phase of an inference pass at padded `size` (H, W), beyond
        the feature pyramid."""


def bytes_per_element(dtype: torch.dtype) -> int:
    """Bytes of one element of `dtype`."""
    return torch.empty((), dtype=dtype).element_size()


__all__ = [
    "ALL_ACTIVE",
    "UPDATE_PERCENTILE",
    "RefinementStop",
    "StereoBackend",
    "StereoBackendOutput",
    "bytes_per_element",
    "keep",
    "update_size",
    "warm_start_at",
    "working_size",
]
