"""The CREStereo back end of ViTAStereo: CREStereo's cascaded recurrent refinement with adaptive group correlation
on the ViTAS pyramid, which replaces its feature network and its LoFTR attention."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ...adapter.pyramid import FeaturePyramid
from ...configuration_vitastereo import ViTAStereoConfig
from ...interpolation import resize_bilinear
from ...losses import flow_sequence_loss
from ..base import RefinementStop, StereoBackend, StereoBackendOutput, bytes_per_element, keep, warm_start_at
from ..gmstereo.matching import matching_confidence
from ..raft_update import HIDDEN_CHANNELS, BasicUpdateBlock, convex_upsample, update_step_bytes
from .correlation import NUM_GROUPS, SEARCH_POINTS, deformable_group_correlation, warped_group_correlation

FEATURE_CHANNELS = 2 * HIDDEN_CHANNELS  # the 1/4 features double as GRU state and context, as in CREStereo
UPSAMPLE_FACTOR = 4  # every cascade's convex upsampling
OFFSET_RANGE = 1.0  # largest deformable offset, in pixels of its scale
MASK_SCALE = 0.25  # CREStereo scales the mask logits "to balance gradients"


class CREStereoBackend(StereoBackend):
    """
    CREStereo (Li et al., "Practical Stereo Matching via Cascaded Recurrent Network with Adaptive Correlation",
    CVPR 2022) on the ViTAS feature pyramid.

    The 1/4, 1/8 and 1/16 pyramid levels of both views are projected to 256 channels (1x1 convs); the projected 1/4
    left map, split in two, gives the GRU state (tanh) and context (ReLU), average-pooled for the coarser cascades.
    One recurrent update block, shared by the three cascades, refines a 2D flow starting from zero at 1/16 for
    `num_iterations // 2` steps, then at 1/8 for `num_iterations // 2`, then at 1/4 for `num_iterations`; its
    correlation is group-wise (4 groups) in a search window alternating between 1x9 and 3x3, around the match moved
    by learned offsets (at 1/16 and 1/8) or on the right view warped by the flow (at 1/4). Every step is
    convex-upsampled; the horizontal component is the disparity.

    As in CREStereo's code, the flow carried from one cascade to the next changes sign (`-scale * upsampled`) while
    each cascade's predictions are negated, so the network learns its own sign convention per cascade.
    `num_iterations` counts the steps at 1/4 (at least 2); the compiled repeated block is the shared update step.
    """

    _repeated_blocks = ("BasicUpdateBlock",)

    def __init__(self, config: ViTAStereoConfig):
        super().__init__(config)
        # 1/4, 1/8, 1/16
        self.feature_projections = nn.ModuleList(
            [nn.Conv2d(width, FEATURE_CHANNELS, 1) for width in config.sdm_channels[:3]]
        )
        self.update_block = BasicUpdateBlock(
            NUM_GROUPS * SEARCH_POINTS, UPSAMPLE_FACTOR, flow_channels=2, mask_scale=MASK_SCALE
        )
        self.conv_offset_16 = nn.Conv2d(FEATURE_CHANNELS, SEARCH_POINTS * 2, 3, padding=1)
        self.conv_offset_8 = nn.Conv2d(FEATURE_CHANNELS, SEARCH_POINTS * 2, 3, padding=1)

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
        [`StereoBackend.forward`]; only the images' size is used, and `num_iterations // 2` steps run at 1/16 and at
        1/8 before the `num_iterations` at 1/4. With `output_all`, every step of the three cascades:
        `initial_disparity` is the first 1/16 step's, `vertical_flow_predictions` the steps' vertical components.
        A `tolerance` stops each cascade per pair (`iterations_used` counts the 1/4 steps); a warm start replaces
        the zero flow the 1/16 cascade starts from, and `first_update` is that cascade's first step.
        """
        if num_iterations < 2:
            raise ValueError(
                f"CREStereo needs num_iterations >= 2 (half as many run at 1/16 and at 1/8), got {num_iterations}"
            )
        full_height, full_width = image_left.shape[-2:]
        left, right = [], []  # 1/4, 1/8, 1/16
        for level, project in enumerate(self.feature_projections):
            left.append(project(pyramid.left[level]))
            right.append(project(pyramid.right[level]))
        hidden, context = left[0].split(HIDDEN_CHANNELS, dim=1)
        hidden, context = torch.tanh(hidden), torch.relu(context)
        states = {scale: F.avg_pool2d(hidden, scale) for scale in (2, 4)}
        contexts = {scale: F.avg_pool2d(context, scale) for scale in (2, 4)}
        offsets = {
            4: OFFSET_RANGE * (torch.sigmoid(self.conv_offset_16(left[2])) - 0.5) * 2,
            2: OFFSET_RANGE * (torch.sigmoid(self.conv_offset_8(left[1])) - 0.5) * 2,
        }
        compute_dtype = hidden.dtype
        left, right = [level.float() for level in left], [level.float() for level in right]
        predictions: list[torch.Tensor] = []  # (B, 2, H, W) flows at full resolution

        def cascade(level, flow, state, level_context, level_offsets, stop):
            """`stop.num_iterations` updates of `flow` at pyramid `level` (a deformable correlation around
            `level_offsets`, or the warped one at 1/4 without), each pair stopping as `stop` says. Returns
            `stop.final`: each pair's last flow, (B, 2, 4h, 4w) convex-upsampled, in pixels of that resolution."""
            level_left, level_right = left[level], right[level]
            scale = full_height / level_left.shape[2]
            for iteration in range(stop.num_iterations):
                flow = flow.detach()
                two_dimensional = iteration % 2 == 1
                if level_offsets is None:
                    correlation = warped_group_correlation(level_left, level_right, flow, two_dimensional)
                else:
                    correlation = deformable_group_correlation(
                        level_left, level_right, flow, level_offsets, two_dimensional=two_dimensional
                    )
                state, mask, delta = self.update_block(
                    state, level_context, correlation.to(compute_dtype), flow.to(compute_dtype)
                )
                flow = flow + delta.float()
                stopping = stop.step(iteration, delta, scale)
                if output_all:
                    upsampled = convex_upsample(flow, mask, UPSAMPLE_FACTOR)
                    predictions.append(full_resolution_disparity(upsampled))
                if stopping is None:
                    continue
                if not output_all:
                    upsampled = convex_upsample(keep(flow, stopping), keep(mask, stopping), UPSAMPLE_FACTOR)
                stop.finish(stopping, upsampled, keep(flow, stopping))
                if stop.done:
                    break
                rows = ~stopping  # the finished pairs leave the batch
                level_left, level_right, flow, state, level_context = (
                    keep(tensor, rows) for tensor in (level_left, level_right, flow, state, level_context)
                )
                level_offsets = None if level_offsets is None else keep(level_offsets, rows)
            return stop.final

        def full_resolution_disparity(upsampled):
            """A cascade's upsampled flow as a full-resolution prediction: negated, and resized up from a coarse one."""
            if upsampled.shape[2] == full_height:
                return -upsampled
            return -(full_height / upsampled.shape[2]) * resize_bilinear(upsampled, (full_height, full_width))

        # the coarse cascades, 1/16 then 1/8 (pooled 4x and 2x from 1/4); `upsampled` is the latest flow
        # convex-upsampled by 4, in pixels of that resolution
        upsampled, first_update = None, None
        batch = len(hidden)
        for level, pooling in ((2, 4), (1, 2)):
            height, width = left[level].shape[-2:]
            if upsampled is not None:  # the previous cascade's flow resized to this scale, its sign flipped
                flow = -(height / upsampled.shape[2]) * resize_bilinear(upsampled, (height, width))
            elif initial_disparity is None:
                flow = torch.zeros(batch, 2, height, width, device=left[level].device)
            else:  # a warm start, in the sign of CREStereo's coarse flows
                warm = warm_start_at(initial_disparity, (height, width))
                flow = torch.cat((-warm, torch.zeros_like(warm)), dim=1)
            measure = upsampled is None and initial_disparity is not None
            stop = RefinementStop(batch, num_iterations // 2, tolerance, measure)
            first_update = stop.first_update if upsampled is None else first_update
            upsampled = cascade(level, flow, states[pooling], contexts[pooling], offsets[pooling], stop)

        height, width = left[0].shape[-2:]
        flow = -(height / upsampled.shape[2]) * resize_bilinear(upsampled, (height, width))
        stop = RefinementStop(batch, num_iterations, tolerance)
        final = cascade(0, flow, hidden, context, None, stop)
        if not output_all:
            predictions.append(-final)

        return StereoBackendOutput(
            predicted_disparity=predictions[-1][:, 0],
            initial_disparity=predictions[0][:, 0] if output_all else None,
            disparity_predictions=tuple(p[:, 0] for p in predictions) if output_all else None,
            vertical_flow_predictions=tuple(p[:, 1] for p in predictions) if output_all else None,
            iterations_used=stop.iterations_used if tolerance is not None else None,
            first_update=first_update,
            confidence=matching_confidence(left[0], right[0], -final[:, 0]) if output_confidence else None,
            working_disparity=None if output_all else -stop.final_working[:, 0],
        )

    def loss(self, output: StereoBackendOutput, target: torch.Tensor) -> torch.Tensor:
        """CREStereo's loss: the L1 error of every step's 2D flow against (disparity, 0), weighted by
        `gamma ** (n - i - 1)`."""
        return flow_sequence_loss(
            output.disparity_predictions,
            output.vertical_flow_predictions,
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
        [`StereoBackend.estimate_memory`]: the projected features of both views at 1/4, 1/8 and 1/16 (in the compute
        dtype and as float32 copies) held throughout, plus the largest of a coarse cascade's deformable correlation
        and a 1/4 step (its warped correlation, one update and the convex upsampling). Local correlations only:
        it grows linearly with the pixels. Measured with `benchmarks/measure_memory.py` (see docs/performance.md).
        """
        height, width = size
        act, f32 = bytes_per_element(dtype), 4
        pixels = [batch_size * (height // (4 * 2**level)) * (width // (4 * 2**level)) for level in range(3)]
        features = 2 * FEATURE_CHANNELS * sum(pixels) * (act + f32)
        # the 1/8 cascade's (B, C, 9, H, W) sampled windows and their products with the left features
        deformable = 2 * FEATURE_CHANNELS * SEARCH_POINTS * pixels[1] * f32
        # at 1/4: the warped right view, its padded copy and one window point's product
        warped = 3 * FEATURE_CHANNELS * pixels[0] * f32
        step = warped + update_step_bytes(pixels[0], UPSAMPLE_FACTOR, 2, act)
        return features + max(deformable, step)
