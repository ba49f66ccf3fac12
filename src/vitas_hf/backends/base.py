"""The contract of a cost-volume back end ([`StereoBackend`]) and what it returns ([`StereoBackendOutput`]). Its input,
the adapter's [`~vitas_hf.adapter.pyramid.FeaturePyramid`], is defined beside the adapter, so that the adapter needs
nothing from the back ends."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import torch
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
    """

    predicted_disparity: torch.Tensor
    initial_disparity: torch.Tensor | None = None
    disparity_predictions: tuple[torch.Tensor, ...] | None = None
    vertical_flow_predictions: tuple[torch.Tensor, ...] | None = None


class StereoBackend(nn.Module, ABC):
    """
    A back end of [`~vitas_hf.ViTAStereoModel`]: it turns the ViTAS feature pyramid of a stereo pair into disparity.
    A new back end subclasses this, lives in a folder of its own under `backends/` (its blocks, its constants, its
    memory estimate) and is named in `BACKEND_CLASSES`; the model, the pipeline's memory check and
    `compile_repeated_blocks` then use it through this contract alone:

    - `__init__(config)`: built from a [`ViTAStereoConfig`], calling `super().__init__(config)` first, which sets
      the fields every back end's loss reads (`max_disparity`, `loss_gamma`, `loss_options`); then it reads its own
      `<name>_*` fields.
    - `forward(pyramid, image_left, image_right, num_iterations, output_all=False)` -> [`StereoBackendOutput`]:
      `pyramid` is the adapter's [`FeaturePyramid`] of both views (levels at 1/4, 1/8, 1/16, 1/32 of the input, the
      widths of `config.sdm_channels`); `image_left`, `image_right` are the (B, 3, H, W) normalised, padded images
      (H and W multiples of `config.padding_multiple`). `num_iterations` is the number of refinement steps at the
      finest scale of the back end's recurrence, the one count the model passes on (`config.train_iterations` in
      training, `config.eval_iterations` otherwise, or the caller's); each back end documents what else it derives
      from it. Without `output_all` only `predicted_disparity` is set (the cheap inference path); with it, every
      field its loss needs.
    - `loss(output, target)` -> scalar: its own training loss of `forward(..., output_all=True)`'s output against
      (B, H, W) ground-truth disparity (0 where unknown; the valid pixels are those of
      [`~vitas_hf.disparity.valid_disparity_mask`] below `config.max_disparity`); NaN when no pixel is valid.
    - `_repeated_blocks`: the class names of its blocks that run once per iteration with the same shapes, which
      [`~vitas_hf.ViTAStereoModel.compile_repeated_blocks`] compiles (as diffusers declares them on the class
      that owns the blocks).
    - `estimate_memory(config, size, dtype, batch_size)` -> bytes: the activation memory its forward pass holds at
      its largest, on top of the feature pyramid it is given (which the caller counts), for an inference pass with
      no gradients. The pipeline's memory check adds it to the backbone's and the adapter's; it must stay within 2x
      of the measured peak (`benchmarks/measure_memory.py`, `tests/test_backends.py`).
    """

    _repeated_blocks: ClassVar[tuple[str, ...]] = ()

    def __init__(self, config: ViTAStereoConfig):
        super().__init__()
        self.max_disparity = config.max_disparity  # the largest ground-truth disparity that counts in the loss
        self.loss_gamma = config.loss_gamma
        self.loss_options = config_loss_options(config)  # the keyword arguments of the losses in `vitas_hf.losses`

    @abstractmethod
    def forward(
        self,
        pyramid: FeaturePyramid,
        image_left: torch.Tensor,
        image_right: torch.Tensor,
        num_iterations: int,
        output_all: bool = False,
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


__all__ = ["StereoBackend", "StereoBackendOutput", "bytes_per_element"]
