"""The GMStereo back end of ViTAStereo: GMStereo's matching, propagation and refinement on the ViTAS pyramid, which
replaces its CNN and its transformer."""

from __future__ import annotations

import torch
from torch import nn

from ...adapter.pyramid import FeaturePyramid
from ...configuration_vitastereo import ViTAStereoConfig
from ...interpolation import resize_bilinear
from ...losses import smooth_l1_sequence_loss
from ..base import RefinementStop, StereoBackend, StereoBackendOutput, bytes_per_element, keep, warm_start_at
from ..raft_update import (
    HIDDEN_CHANNELS,
    BasicUpdateBlock,
    convex_upsample,
    convex_upsample_bytes,
    update_step_bytes,
)
from .matching import (
    global_correlation_disparity,
    local_correlation_around_disparity,
    local_correlation_disparity,
    matching_confidence,
    warp_by_disparity,
)
from .propagation import SelfAttnPropagation

UPSAMPLE_FACTOR = 4  # the finest scale is the pyramid's 1/4 level
REFINEMENT_RADIUS = 4  # window radius of the regression refinement's correlation, as in GMStereo


class GMStereoBackend(StereoBackend):
    """
    GMStereo (Xu et al., "Unifying Flow, Stereo and Depth Estimation", TPAMI 2023) on the ViTAS feature pyramid.

    The `gmstereo_num_scales` finest pyramid levels, each projected to `gmstereo_feature_channels` by a 1x1 conv, are
    matched coarse to fine: global softmax correlation along rows at the coarsest, a local 1D softmax correlation of
    the left features with the right ones warped by the upsampled disparity at each finer scale. After every
    matching, self-attention over the left features propagates the disparity (globally at the coarsest scale, in
    a local window at the finer ones). At the 1/4 scale the disparity is then either convex-upsampled (mask from
    the features and the disparity) or refined by `num_iterations` steps of GMStereo's local regression (a
    separable ConvGRU on a 2D local correlation), each convex-upsampled by its own mask.

    Disparities are clamped at 0 after every matching and refinement, as in GMStereo. `num_iterations` counts the
    regression refinement's steps at 1/4 (none without it); the compiled repeated block is its update step.
    """

    _repeated_blocks = ("BasicUpdateBlock",)

    def __init__(self, config: ViTAStereoConfig):
        super().__init__(config)
        channels = config.gmstereo_feature_channels
        self.num_scales = config.gmstereo_num_scales
        self.correlation_radius = config.gmstereo_correlation_radius
        self.propagation_radius = config.gmstereo_propagation_radius
        self.regression_refinement = config.gmstereo_regression_refinement
        # fine to coarse, as the pyramid
        self.feature_projections = nn.ModuleList(
            [nn.Conv2d(width, channels, 1) for width in config.sdm_channels[: self.num_scales]]
        )
        self.feature_flow_attn = SelfAttnPropagation(channels)
        if self.regression_refinement:
            self.refine_proj = nn.Conv2d(channels, 2 * HIDDEN_CHANNELS, 1)
            self.refine = BasicUpdateBlock((2 * REFINEMENT_RADIUS + 1) ** 2, UPSAMPLE_FACTOR)
        else:
            self.upsampler = nn.Sequential(
                nn.Conv2d(2 + channels, 256, 3, padding=1), nn.ReLU(), nn.Conv2d(256, UPSAMPLE_FACTOR**2 * 9, 1)
            )

    def upsample_with_features(self, disparity: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """Convex upsampling with the mask GMStereo computes from (-disparity, 0) and the left features."""
        displacement = torch.cat((-disparity, torch.zeros_like(disparity)), dim=1).to(features.dtype)
        mask = self.upsampler(torch.cat((displacement, features), dim=1))
        return convex_upsample(disparity, mask, UPSAMPLE_FACTOR)[:, 0]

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
        """
        [`StereoBackend.forward`]; only the images' size is used. With `output_all`, every intermediate disparity,
        bilinearly upsampled, in GMStereo's order (what its loss supervises); `initial_disparity` is the global
        matching's. A warm start replaces the global matching at the coarsest scale (the propagation and the finer
        scales run from it); without the regression refinement there is no loop to stop, so a `tolerance` only
        sets `iterations_used` (0) and `first_update` stays unset. Its `confidence` is the finest scale's local
        matching mass around the final disparity ([`matching_confidence`]).
        """
        full_size = image_left.shape[-2:]
        predictions = []

        def record(disparity: torch.Tensor, factor: int) -> None:
            if output_all:
                predictions.append(resize_bilinear(disparity, full_size)[:, 0] * factor)

        disparity = None
        for level in reversed(range(self.num_scales)):  # coarse to fine
            project = self.feature_projections[level]
            left, right = project(pyramid.left[level]), project(pyramid.right[level])
            factor = UPSAMPLE_FACTOR * 2**level
            if disparity is None:
                if initial_disparity is None:
                    disparity = global_correlation_disparity(left, right)
                else:
                    disparity = warm_start_at(initial_disparity, left.shape[-2:])
            else:
                disparity = resize_bilinear(disparity, left.shape[-2:]) * 2
                disparity = disparity.detach()
                warped = warp_by_disparity(right, disparity)
                disparity = disparity + local_correlation_disparity(left, warped, self.correlation_radius)
            disparity = disparity.clamp(min=0)
            record(disparity, factor)
            coarsest = level == self.num_scales - 1
            radius = -1 if coarsest else self.propagation_radius
            disparity = self.feature_flow_attn(left, disparity.detach(), radius)
            if level > 0 or self.regression_refinement:
                record(disparity, factor)

        batch = len(disparity)
        if not self.regression_refinement:
            predictions.append(self.upsample_with_features(disparity, left))
            iterations_used = None if tolerance is None else torch.zeros(batch, dtype=torch.long)
            output = self._output(predictions, output_all, iterations_used, disparity[:, 0])
            if output_confidence:
                output.confidence = matching_confidence(left, right, output.predicted_disparity)
            return output
        finest_left, finest_right = left, right  # the refinement drops finished pairs from `left` and `right`
        # GMStereo starts every step from this state, not from the previous step's
        hidden, context = self.refine_proj(left).chunk(2, dim=1)
        hidden, context = torch.tanh(hidden), torch.relu(context)
        compute_dtype = hidden.dtype
        stop = RefinementStop(batch, num_iterations, tolerance, measure=initial_disparity is not None)
        for iteration in range(num_iterations):
            disparity = disparity.detach()
            correlation = local_correlation_around_disparity(left, right, disparity, REFINEMENT_RADIUS)
            _, mask, delta = self.refine(hidden, context, correlation.to(compute_dtype), disparity.to(compute_dtype))
            updated = (disparity + delta.float()).clamp(min=0)
            stopping = stop.step(iteration, updated - disparity, UPSAMPLE_FACTOR)
            disparity = updated
            if output_all:
                predictions.append(convex_upsample(disparity, mask, UPSAMPLE_FACTOR)[:, 0])
            if stopping is None:
                continue
            if output_all:
                stop.finish(stopping, predictions[-1])
            else:
                working = keep(disparity, stopping)
                final = convex_upsample(working, keep(mask, stopping), UPSAMPLE_FACTOR)
                stop.finish(stopping, final[:, 0], working[:, 0])
            if stop.done:
                break
            rows = ~stopping  # the finished pairs leave the batch
            left, right, hidden, context, disparity = (
                keep(tensor, rows) for tensor in (left, right, hidden, context, disparity)
            )
        output = self._output(
            predictions if output_all else [stop.final],
            output_all,
            stop.iterations_used if tolerance is not None else None,
            stop.final_working,
        )
        output.first_update = stop.first_update
        if output_confidence:
            output.confidence = matching_confidence(finest_left, finest_right, output.predicted_disparity)
        return output

    @staticmethod
    def _output(
        predictions: list[torch.Tensor],
        output_all: bool,
        iterations_used: torch.Tensor | None = None,
        working_disparity: torch.Tensor | None = None,
    ) -> StereoBackendOutput:
        return StereoBackendOutput(
            predicted_disparity=predictions[-1],
            initial_disparity=predictions[0] if output_all else None,
            disparity_predictions=tuple(predictions) if output_all else None,
            iterations_used=iterations_used,
            working_disparity=None if output_all else working_disparity,
        )

    def loss(self, output: StereoBackendOutput, target: torch.Tensor) -> torch.Tensor:
        """GMStereo's loss: smooth-L1 of every prediction `i` of `n`, weighted by `gamma ** (n - i - 1)`."""
        return smooth_l1_sequence_loss(
            output.disparity_predictions,
            target,
            max_disparity=self.max_disparity,
            gamma=self.loss_gamma,
            **self.loss_options,
        )

    @staticmethod
    def estimate_memory(
        config: ViTAStereoConfig, size: tuple[int, int], dtype: torch.dtype = torch.float32, batch_size: int = 1
    ) -> float:
        """
        [`StereoBackend.estimate_memory`]: the largest of its phases as `forward` runs them. The global
        propagation at the coarsest scale attends over every pair of its pixels, so that phase grows with the
        square of the pixel count and is the largest at large sizes. Measured with `benchmarks/measure_memory.py`
        (see docs/performance.md).
        """
        height, width = size
        act, f32 = bytes_per_element(dtype), 4
        channels = config.gmstereo_feature_channels
        scales = [
            (height // (UPSAMPLE_FACTOR * 2**level), width // (UPSAMPLE_FACTOR * 2**level))
            for level in range(config.gmstereo_num_scales)
        ]
        pixels = [batch_size * level_height * level_width for level_height, level_width in scales]
        # both views' projected features at the finest scale, held to the end (coarser ones are dropped on the way)
        features = 2 * channels * pixels[0] * (act + f32)
        coarsest_width = scales[-1][1]
        # global matching: row scores (B, H, W, W), masked and softmax-normalised, float32
        matching = 3 * pixels[-1] * coarsest_width * f32
        # global propagation: the (B, HW, HW) float32 scores and their softmax, the quadratic term (2 x 256 MiB for
        # 64 x 128 pixels at 1/8; measured 523 MiB for that step alone)
        propagation = 2 * pixels[-1] * pixels[-1] / batch_size * f32 + 3 * channels * pixels[-1] * f32
        global_phase = max(matching, propagation)
        # local matching and propagation at each finer scale: windows of the features, float32, as einsum copies them
        correlation_window = 2 * config.gmstereo_correlation_radius + 1
        propagation_window = (2 * config.gmstereo_propagation_radius + 1) ** 2
        local_phase = max(
            [
                2 * channels * level_pixels * max(correlation_window, propagation_window) * f32
                for level_pixels in pixels[:-1]
            ],
            default=0,
        )
        if config.gmstereo_regression_refinement:
            # the GRU state and context held, and one row offset of the 2D window at a time: the float32 features,
            # the sampled rows, their interpolation weights, the einsum copy (counted as five, as the measured peaks
            # of the tiny model show); or one update step and its convex upsampling
            window = 2 * REFINEMENT_RADIUS + 1
            refinement_phase = 2 * HIDDEN_CHANNELS * pixels[0] * act + 5 * channels * pixels[0] * window * f32
            refinement_phase = max(refinement_phase, update_step_bytes(pixels[0], UPSAMPLE_FACTOR, 1, act))
        else:
            refinement_phase = 256 * pixels[0] * act + convex_upsample_bytes(pixels[0], UPSAMPLE_FACTOR, 1)
        return features + max(global_phase, local_phase, refinement_phase)
