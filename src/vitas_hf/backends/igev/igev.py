"""The IGEV-Stereo back end of ViTAStereo: IGEV-Stereo with its MobileNet feature net replaced by the ViTAS pyramid."""

from __future__ import annotations

import re

import torch
import torch.nn.functional as F
from torch import nn

from ...adapter.pyramid import FeaturePyramid, split_views
from ...configuration_vitastereo import ViTAStereoConfig
from ...losses import sequence_loss
from ..base import RefinementStop, StereoBackend, StereoBackendOutput, bytes_per_element, keep, warm_start_at
from ..confidence import volume_confidence
from ..confidence_head import ConfidenceHead, confidence_features
from .blocks import BasicConv, Conv2x, Conv3d, FeatureAtt, convolution_memory_format
from .context import CONTEXT_CHANNELS, MultiBasicEncoder
from .cost_volume import (
    CombinedGeoEncodingVolume,
    Hourglass,
    context_upsample,
    disparity_regression,
    groupwise_correlation_volume,
)
from .update import BasicMultiUpdateBlock

STEM_CHANNELS = (32, 48)  # the CNN stems at 1/2 and 1/4
VOLUME_CHANNELS = 8  # width of the regularised volumes
UPSAMPLING_NEIGHBOURS = 9  # the convex upsampling's 3x3 weights per full-resolution pixel
REFINEMENT_MODULES = ("cnet", "context_zqr_convs", "update_block", "spx_2_gru", "spx_gru")
"""The attributes of [`IGEVBackend`] that make the recurrent refinement ([`IGEVBackend.refinement_modules`])."""
COARSER_LEVEL_MODULES = (
    ("cnet.layer4", "cnet.outputs08", "update_block.gru08"),  # 1/8
    ("cnet.layer5", "cnet.outputs16", "update_block.gru16"),  # 1/16
)
"""The modules of the GRU levels below 1/4, which only the levels in use build: the context stage that halves the map
to the level, its two heads and its GRU. The original IGEV-Stereo builds all three levels whatever its `n_gru_layers`,
so its checkpoints (and the shipped model's, saved before) may hold the weights of levels not in use."""


KAIMING_INITIALIZED = ("cnet",)
"""The modules the released IGEV-Stereo initialises Kaiming-normal (fan-out); it leaves every other layer at PyTorch's
default initialisation."""


def initialize_as_released(module: nn.Module, kaiming: bool) -> None:
    """
    Initialises `module`'s convolutions as the released IGEV-Stereo: Kaiming-normal (fan-out, ReLU) with zero bias if
    `kaiming`, else PyTorch's default (`reset_parameters`). Only `torch.nn.init` functions, which transformers guards
    while it initialises a model, so that weights loaded from a checkpoint stay as loaded. (The library's own default,
    Kaiming everywhere, saturates the GRUs' gates from the start: docs/training.md, "Does the refinement learn?".)
    """
    for layer in module.modules():
        if kaiming and isinstance(layer, nn.Conv2d):
            nn.init.kaiming_normal_(layer.weight, mode="fan_out", nonlinearity="relu")
            if layer.bias is not None:
                nn.init.zeros_(layer.bias)
        elif isinstance(layer, (nn.Conv2d, nn.Conv3d, nn.ConvTranspose2d, nn.ConvTranspose3d)):
            layer.reset_parameters()


def _stem(in_channels: int, out_channels: int) -> nn.Sequential:
    """A stride-2 conv block then a 3x3 conv, both InstanceNorm: one halving of the image."""
    return nn.Sequential(
        BasicConv(in_channels, out_channels, instance_norm=True, kernel_size=3, stride=2, padding=1),
        nn.Conv2d(out_channels, out_channels, 3, 1, 1, bias=False),
        nn.InstanceNorm2d(out_channels),
        nn.ReLU(),
    )


def perturbed_start(disparity: torch.Tensor, std: float) -> torch.Tensor:
    """
    (B, 1, h, w) 1/4-scale disparity with a smooth random offset added to each pair with probability 1/2, kept
    non-negative: a training start for the refinement that is wrong by more than the initial estimate usually is.
    The offset is Gaussian noise of standard deviation `std` (1/4-scale pixels) on a grid 4x coarser than the map,
    upsampled bilinearly: smooth over about 16 full-resolution pixels, its spread about 0.7 x `std`.
    """
    batch, _, height, width = disparity.shape
    coarse = torch.randn(batch, 1, max(1, height // 4), max(1, width // 4), device=disparity.device)
    offset = F.interpolate(coarse, size=(height, width), mode="bilinear", align_corners=False)
    chosen = (torch.rand(batch, 1, 1, 1, device=disparity.device) < 0.5).to(disparity.dtype)
    return (disparity + chosen * std * offset.to(disparity.dtype)).clamp_min(0.0)


class IGEVBackend(StereoBackend):
    """
    Iterative Geometry Encoding Volume back end (Xu et al., CVPR 2023) on the ViTAS feature pyramid.

    The 1/4 level of the pyramid is joined with a CNN stem of the full-size image; a group-wise correlation volume of
    matching features built from it is regularised by a 3D hourglass guided by the coarser pyramid levels into the
    geometry encoding volume, whose soft-argmin is the initial disparity. ConvGRUs then refine the disparity, looking
    up the geometry volume and an all-pairs correlation around the current estimate; convex upsampling driven by the
    GRU state and the 1/2 stem brings it to full resolution. `num_iterations` counts the GRU iterations at 1/4 (one
    update of all `igev_num_gru_layers` levels each); the compiled repeated block is that update.
    """

    _repeated_blocks = ("BasicMultiUpdateBlock",)

    def __init__(self, config: ViTAStereoConfig):
        super().__init__(config)
        self.num_groups = config.igev_correlation_groups
        self.num_levels = config.igev_correlation_levels
        self.radius = config.igev_correlation_radius
        self.num_gru_layers = config.igev_num_gru_layers
        self.start_noise = config.igev_refinement_start_noise
        self.volume_dropout = config.igev_lookup_volume_dropout
        # weights of levels not in use load without an "unexpected keys" warning (transformers' `post_init` collects
        # this list from the model's children)
        self._keys_to_ignore_on_load_unexpected = [
            rf"(^|\.){re.escape(name)}\."
            for level in COARSER_LEVEL_MODULES[self.num_gru_layers - 1 :]
            for name in level
        ]
        hidden_dims = config.igev_hidden_dims
        stem_2, stem_4 = STEM_CHANNELS
        channels_4 = config.sdm_channels[0] + stem_4
        geometry_channels = self.num_levels * (2 * self.radius + 1) * (VOLUME_CHANNELS + 1)

        self.cnet = MultiBasicEncoder(hidden_dims, self.num_gru_layers)
        self.update_block = BasicMultiUpdateBlock(hidden_dims, self.num_gru_layers, geometry_channels)
        self.context_zqr_convs = nn.ModuleList(
            [nn.Conv2d(dim, 3 * dim, 3, padding=1) for dim in hidden_dims[: self.num_gru_layers]]
        )
        self.stem_2 = _stem(3, stem_2)
        self.stem_4 = _stem(stem_2, stem_4)
        self.spx = nn.Sequential(
            nn.ConvTranspose2d(2 * stem_2, UPSAMPLING_NEIGHBOURS, kernel_size=4, stride=2, padding=1)
        )
        self.spx_2 = Conv2x(24, stem_2, instance_norm=True)
        self.spx_4 = nn.Sequential(
            BasicConv(channels_4, 24, instance_norm=True, kernel_size=3, stride=1, padding=1),
            nn.Conv2d(24, 24, 3, 1, 1, bias=False),
            nn.InstanceNorm2d(24),
            nn.ReLU(),
        )
        self.spx_2_gru = Conv2x(32, stem_2)
        self.spx_gru = nn.Sequential(
            nn.ConvTranspose2d(2 * stem_2, UPSAMPLING_NEIGHBOURS, kernel_size=4, stride=2, padding=1)
        )
        self.conv = BasicConv(channels_4, channels_4, instance_norm=True, kernel_size=3, padding=1, stride=1)
        self.desc = nn.Conv2d(channels_4, channels_4, kernel_size=1)
        self.corr_stem = BasicConv(self.num_groups, VOLUME_CHANNELS, is_3d=True, kernel_size=3, stride=1, padding=1)
        self.corr_feature_att = FeatureAtt(VOLUME_CHANNELS, channels_4)
        self.cost_agg = Hourglass(VOLUME_CHANNELS, config.sdm_channels[1:])
        self.classifier = Conv3d(VOLUME_CHANNELS, 1, 3, 1, 1, bias=False)
        self.confidence_head = ConfidenceHead() if config.igev_confidence_head else None

    def refinement_modules(self) -> dict[str, nn.Module]:
        """The modules of the recurrent refinement, by attribute name: the context network and its gate biases, the
        ConvGRUs with their motion encoder and disparity head, and the convex upsampling the GRU state drives. The
        rest (the stems, the cost volume, the geometry volume's soft-argmin and its upsampling) makes the initial
        estimate."""
        return {name: getattr(self, name) for name in REFINEMENT_MODULES}

    def reset_refinement(self) -> None:
        """
        Initialises the [`refinement_modules`] afresh, as the released IGEV-Stereo initialises them
        ([`initialize_as_released`]), the context network's running statistics back to 0 / 1, except the disparity
        head's last convolution, which starts at zero: each update then adds nothing until training teaches it to,
        so the fresh refinement starts from the initial estimate instead of adding random updates to it (a
        zero-initialised residual branch). For a model whose refinement has to be trained again (docs/training.md,
        "Does the refinement learn?"); the initial estimate is untouched.
        """
        for name, module in self.refinement_modules().items():
            initialize_as_released(module, kaiming=name in KAIMING_INITIALIZED)
            for norm in module.modules():
                if isinstance(norm, nn.modules.batchnorm._BatchNorm):
                    norm.reset_parameters()  # weight 1, bias 0, running statistics 0 / 1
        last = self.update_block.disp_head.conv2
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)

    def init_weights_as_released(self) -> None:
        """[`StereoBackend.init_weights_as_released`]: PyTorch's default initialisation for every layer but the
        context network's, as in the released IGEV-Stereo, whose only explicit initialisation is the Kaiming-normal
        one of its encoders (here the context network; the feature encoder is the ViTAS adapter's)."""
        for name, module in self.named_children():
            if name not in KAIMING_INITIALIZED:
                initialize_as_released(module, kaiming=False)

    def initial_upsampling_weights(self, features_left_4: torch.Tensor, stem_2x: torch.Tensor) -> torch.Tensor:
        """(B, 9, H, W) convex-upsampling weights of the initial estimate, from the left view's 1/4 features and 1/2
        stem (not from the GRU state, as [`upsample_disparity`]'s are)."""
        return F.softmax(self.spx(self.spx_2(self.spx_4(features_left_4), stem_2x)).float(), dim=1)

    def upsample_disparity(self, disparity: torch.Tensor, mask_features: torch.Tensor, stem_2x: torch.Tensor):
        """(B, 1, H/4, W/4) disparity at 1/4 scale -> (B, H, W) in full-resolution pixels, guided by the GRU state."""
        weights = F.softmax(self.spx_gru(self.spx_2_gru(mask_features, stem_2x)).float(), dim=1)
        return context_upsample(disparity * 4.0, weights)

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
        """[`StereoBackend.forward`]; with `output_all`, also the upsampled initial disparity (the geometry volume's
        soft-argmin) and every iteration. A warm start replaces the soft-argmin as the GRUs' first estimate (the
        geometry volume is still built: the iterations look it up). Its `confidence` is the sharpness of the geometry
        volume's distribution ([`volume_confidence`]), or with `config.igev_confidence_head` the learned head's
        probability that the final disparity is right ([`ConfidenceHead`])."""
        # the context network first: its full-resolution stage is the largest working set of the back end, and
        # run here it does not overlap the cost volumes
        context = self.cnet(image_left)
        hidden = [torch.tanh(level_hidden) for level_hidden, _ in context]
        context = [  # per level the z and r biases stacked, as the fused z/r gate convolution adds them, and q's
            conv(torch.relu(level_context)).split([2 * conv.out_channels // 3, conv.out_channels // 3], dim=1)
            for (_, level_context), conv in zip(context, self.context_zqr_convs, strict=True)
        ]
        gates = self.update_block.gate_parameters()

        stems_2 = self.stem_2(torch.cat((image_left, image_right), dim=0))
        stems_4 = self.stem_4(stems_2)
        stem_2x = split_views(stems_2)[0]
        features_4 = torch.cat((pyramid.stacked_level(0), stems_4), dim=1)
        match_left, match_right = split_views(self.desc(self.conv(features_4)))
        features_left_4 = split_views(features_4)[0]
        left_pyramid = [features_left_4, *pyramid.left[1:]]

        volume = groupwise_correlation_volume(match_left, match_right, self.max_disparity // 4, self.num_groups)
        volume = self.corr_feature_att(self.corr_stem(volume), features_left_4)
        geometry_volume = self.cost_agg(volume, left_pyramid)
        probabilities = F.softmax(self.classifier(geometry_volume).squeeze(1), dim=1)
        # disparities stay in float32 whatever the compute dtype: bfloat16 would round 192 px to steps of 1 px
        disparity = disparity_regression(probabilities.float())  # (B, 1, H/4, W/4), in 1/4-scale pixels
        del volume
        if not output_confidence:
            del probabilities
        initial_disparity_upsampled = None
        if output_all:
            weights = self.initial_upsampling_weights(features_left_4, stem_2x)
            initial_disparity_upsampled = context_upsample(disparity * 4.0, weights)
        del features_4, features_left_4, left_pyramid, stems_4

        soft_argmin = disparity
        if initial_disparity is not None:
            disparity = warm_start_at(initial_disparity, disparity.shape[-2:])
        if self.training and self.start_noise > 0:
            disparity = perturbed_start(disparity, self.start_noise / 4.0)

        lookup = CombinedGeoEncodingVolume(
            match_left.float(), match_right.float(), geometry_volume.float(), self.num_levels, self.radius
        )
        del geometry_volume  # the lookup holds its own (pixels, C, D) copy for the iterations
        batch, _, height, width = match_left.shape
        columns = torch.arange(width, device=match_left.device, dtype=torch.float32)
        columns = columns.view(1, 1, width).expand(batch, height, width).reshape(-1, 1)
        predictions = []
        compute_dtype = hidden[0].dtype
        # the layout of the motion encoder's convolutions (its first, 1x1, weight is both layouts at once)
        geometry_format = convolution_memory_format(self.update_block.encoder.convc2.weight)
        stop = RefinementStop(batch, num_iterations, tolerance, measure=initial_disparity is not None)
        kept_channels = None
        if self.training and self.volume_dropout > 0:  # per pair, for every iteration of this step
            dropped = torch.rand(batch, 1, 1, 1, device=match_left.device) < self.volume_dropout
            volume = lookup.volume_channels(VOLUME_CHANNELS).to(match_left.device).view(1, -1, 1, 1)
            kept_channels = (~(dropped & volume)).to(compute_dtype)
        for iteration in range(num_iterations):
            disparity = disparity.detach()
            # cast and laid out for the motion encoder's first convolution in one copy
            geometry = lookup(disparity, columns).to(compute_dtype, memory_format=geometry_format)
            if kept_channels is not None:
                geometry = geometry * kept_channels
            hidden, delta = self.update_block(hidden, context, gates, geometry, disparity.to(compute_dtype))
            disparity = disparity + delta.float()
            stopping = stop.step(iteration, delta, 4.0)
            if output_all:
                mask_features = self.update_block.mask_feat_4(hidden[0])
                predictions.append(self.upsample_disparity(disparity, mask_features, stem_2x))
            if stopping is None:
                continue
            if output_all:
                stop.finish(stopping, predictions[-1])
            else:
                mask_features = self.update_block.mask_feat_4(keep(hidden[0], stopping))
                working = keep(disparity, stopping)
                final = self.upsample_disparity(working, mask_features, keep(stem_2x, stopping))
                stop.finish(stopping, final, working[:, 0])
            if stop.done:
                break
            # the finished pairs leave the batch: the next steps run on the others only
            rows = ~stopping
            hidden = [keep(level_hidden, rows) for level_hidden in hidden]
            context = [tuple(keep(bias, rows) for bias in level_context) for level_context in context]
            disparity, stem_2x = keep(disparity, rows), keep(stem_2x, rows)
            lookup.select(rows)
            columns = columns[: len(disparity) * height * width]

        confidence = None
        if output_confidence and self.confidence_head is None:
            confidence = volume_confidence(probabilities, stop.final.shape[-2:])
        elif output_confidence:
            features = confidence_features(
                probabilities, soft_argmin, stop.final, image_left, image_right, match_left, match_right
            )
            confidence = self.confidence_head(features)
        return StereoBackendOutput(
            predicted_disparity=stop.final,
            confidence=confidence,
            initial_disparity=initial_disparity_upsampled,
            disparity_predictions=tuple(predictions) if output_all else None,
            iterations_used=stop.iterations_used if tolerance is not None else None,
            first_update=stop.first_update,
            working_disparity=stop.final_working,
        )

    def loss(self, output: StereoBackendOutput, target: torch.Tensor) -> torch.Tensor:
        """The released sequence loss of `forward(..., output_all=True)`'s output against (B, H, W) ground truth."""
        return sequence_loss(
            output.initial_disparity,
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
        [`StereoBackend.estimate_memory`]: the largest of its phases (context network, cost volume, iterations,
        upsampling) as `forward` runs them. Measured with `benchmarks/measure_memory.py` (see docs/performance.md).
        """
        height, width = size
        act, f32 = bytes_per_element(dtype), 4
        views = 2 * batch_size
        # at 1/4: stems, the matching features, the group-wise volume through the 3D hourglass, the float32
        # geometry volume and its lookup pyramid, the all-pairs row correlation pyramid
        quarter_height, quarter_width = height // 4, width // 4
        quarter = batch_size * quarter_height * quarter_width
        disparities = config.max_disparity // 4
        stems = views * (STEM_CHANNELS[0] * 4 + STEM_CHANNELS[1]) * quarter * act / batch_size
        matching = 3 * views * (config.sdm_channels[0] + STEM_CHANNELS[1]) * quarter * act / batch_size
        volume = quarter * disparities * VOLUME_CHANNELS
        pyramid_factor = sum(0.5**level for level in range(config.igev_correlation_levels))
        lookup = pyramid_factor * (volume * f32 + quarter * quarter_width * f32)
        cost_phase = stems + matching + volume * max(config.igev_correlation_groups, VOLUME_CHANNELS) * act / 2
        cost_phase += 3 * volume * act + volume * f32 + lookup

        # the context network on the left image, run before the cost volume: its full-resolution stage holds three
        # maps at once; counted as five for the convolutions' scratch and the allocator, as the measured peaks of
        # the tiny model (whose largest phase this is) show
        context_phase = 5 * CONTEXT_CHANNELS * batch_size * height * width * act

        # iterations: context biases and states at three scales, the looked-up features and one GRU step's
        # temporaries
        hidden_dims = config.igev_hidden_dims
        context = sum(4 * dim * quarter / 4**level * act for level, dim in enumerate(hidden_dims))
        cost_phase += context
        geometry_channels = (
            config.igev_correlation_levels * (2 * config.igev_correlation_radius + 1) * (VOLUME_CHANNELS + 1)
        )
        step = quarter * (2 * geometry_channels * f32 + 8 * max(hidden_dims) * act + 256 * act)
        iteration_phase = stems + lookup + context + step

        # upsampling to full size: the mask logits, their float32 softmax and the gathered neighbours
        full = batch_size * height * width
        upsampling = full * UPSAMPLING_NEIGHBOURS * (act + 3 * f32)
        upsampling += views * 2 * STEM_CHANNELS[0] * full / 4 * act
        upsampling_phase = iteration_phase - step + upsampling
        return max(cost_phase, context_phase, iteration_phase, upsampling_phase)
