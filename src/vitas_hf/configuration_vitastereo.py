"""ViTAStereo model configuration."""

from __future__ import annotations

import math

from huggingface_hub.dataclasses import strict
from transformers import AutoConfig, PreTrainedConfig
from transformers.configuration_utils import SubConfigSpec

BACKBONE_STRIDE = 16
"""Input pixels per backbone token along each axis: the model resizes the images so that the patch tokens land at 1/16
of the input, whatever the backbone's patch size (14 for DINOv2), as the released ViTAStereo does."""
POSITION_EMBEDDING_INTERPOLATIONS = ("original", "transformers")
BACKENDS = ("igev", "gmstereo", "crestereo")
# each back end's iteration counts and loss decay, as its own paper trains and evaluates it
BACKEND_DEFAULTS = {
    "igev": {"train_iterations": 22, "eval_iterations": 32, "loss_gamma": 0.9},
    "gmstereo": {"train_iterations": 3, "eval_iterations": 3, "loss_gamma": 0.9},
    "crestereo": {"train_iterations": 10, "eval_iterations": 20, "loss_gamma": 0.8},
}


def _hooked_stages_problem(out_indices: list[int] | None, depth: int) -> str | None:
    """What is wrong with the backbone's hooked stages `out_indices` for a backbone of `depth` blocks, if anything."""
    hooks = list(out_indices or [])
    if len(hooks) != 4 or sorted(set(hooks)) != hooks or not all(1 <= hook <= depth for hook in hooks):
        return (
            f"backbone_config.out_indices must be 4 increasing stages in 1..{depth} "
            f"(backbone_config.num_hidden_layers), got {hooks}"
        )
    return None


@strict
class ViTAStereoConfig(PreTrainedConfig):
    r"""
    Configuration of a [`ViTAStereoModel`]: a DINOv2 backbone, the ViTAS adapter (SDM, PAFM, CAM) and a cost-volume
    back end (IGEV-Stereo, GMStereo, CREStereo). The defaults are the released ViTAStereo model (ViT-L/14, hooks 6/12/18/24).

    Args:
        backbone_config (`dict` or `Dinov2Config`, *optional*):
            The DINOv2 backbone. `out_indices` are the hooked blocks in transformers' 1-based stage numbering
            (stage `i` is the output of block `i - 1`). Defaults to ViT-L/14 at 518 px with hooks `[6, 12, 18, 24]`.
        position_embedding_interpolation (`str`, *optional*, defaults to `"original"`):
            How the 37x37 position embeddings are resized to the token grid. `"original"` is the released code's rule
            (bicubic with `scale_factor=((h + 0.1) / 37, (w + 0.1) / 37)`, no antialias), which the released weights
            need for parity; `"transformers"` is transformers' Dinov2 rule (`size=(h, w)`).
        sdm_channels (`list[int]`, *optional*, defaults to `[48, 64, 192, 160]`):
            Output widths of the Scale Diversity Module (SDM) at 1/4, 1/8, 1/16 and 1/32 scale. These are the widths
            of the feature pyramid handed to the back end.
        sdm_hidden_channels (`list[int]`, *optional*):
            Widths after the SDM's 1x1 projection at 1/4, 1/8 and 1/32 (the 1/16 branch projects straight to its
            output width). Defaults to half the ViT width at every level, as in the released code.
        cam_num_splits (`list[int]`, *optional*, defaults to `[8, 4, 2, 2]`):
            Number of attention windows per axis of the Cross-Attention Module (CAM) at 1/4, 1/8, 1/16 and 1/32.
        cam_num_layers (`int`, *optional*, defaults to 2):
            Transformer blocks (self-attention, then cross-attention with FFN) per CAM. Odd blocks shift windows.
        cam_ffn_expansion (`int`, *optional*, defaults to 2):
            Expansion of the CAM's FFN, applied to the concatenation of the feature and the message.
        pafm_num_heads (`int`, *optional*, defaults to 8):
            Heads of the Preserving Attention Fusion Module (PAFM). Must divide every fine-level SDM width.
        pafm_channel_reduction (`int`, *optional*, defaults to 2):
            Reduction of the channel branch of the PAFM's DANE gate.
        pafm_drop_path (`float`, *optional*, defaults to 0.1):
            Stochastic depth on the PAFM's residual branch (training only).
        backend (`str`, *optional*, defaults to `"igev"`):
            The back end that turns the feature pyramid into disparity: `"igev"` (IGEV-Stereo, the released model),
            `"gmstereo"` (GMStereo's matching, propagation and refinement) or `"crestereo"` (CREStereo's cascaded
            recurrent refinement with adaptive group correlation).
        max_disparity (`int`, *optional*, defaults to 192):
            Largest disparity of IGEV's geometry volume, in full-resolution pixels; for every back end the largest
            ground-truth value that counts in the loss.
        igev_hidden_dims (`list[int]`, *optional*, defaults to `[128, 128, 128]`):
            Widths of the ConvGRU hidden states (and context features) at 1/4, 1/8 and 1/16; a level past
            `igev_num_gru_layers` is not built and its width not used.
        igev_correlation_groups (`int`, *optional*, defaults to 8):
            Groups of the group-wise correlation volume.
        igev_correlation_levels (`int`, *optional*, defaults to 2):
            Levels of the geometry and all-pairs correlation pyramids (pooled along disparity).
        igev_correlation_radius (`int`, *optional*, defaults to 4):
            Lookup radius around the current disparity, per pyramid level.
        igev_num_gru_layers (`int`, *optional*, defaults to 3):
            ConvGRU levels (1/4 only, 1/4 + 1/8, or 1/4 + 1/8 + 1/16); only these levels' context stages, heads and
            GRUs are built.
        igev_confidence_head (`bool`, *optional*, defaults to `False`):
            IGEV: the confidence (`output_confidence=True`) comes from a small learned head
            ([`~vitas_hf.backends.confidence_head.ConfidenceHead`], fitted by `scripts/train_confidence_head.py`)
            instead of the geometry volume's spread; its weights are then part of the model.
        igev_refinement_start_noise (`float`, *optional*, defaults to 0.0):
            IGEV, training only: a smooth random offset is added to the initial estimate of each training pair with
            probability 1/2 before the first update, so that the refinement learns to correct errors larger than
            the initial estimate's own; this is the standard deviation, in full-resolution pixels, of the coarse
            Gaussian grid it is upsampled from (the offset's own spread is about 0.7x that; docs/training.md, "Does
            the refinement learn?"). 0 is the released training; inference never adds it.
        igev_lookup_volume_dropout (`float`, *optional*, defaults to 0.0):
            IGEV, training only: the probability that a training pair's lookup gives its GRUs the all-pairs
            correlation alone for a step, its geometry-volume channels zeroed at every iteration, so that the
            refinement learns to read the correlation (which the trained update block otherwise leaves unread;
            docs/training.md, "Does the refinement learn?"). 0 is the released training; inference never drops.
        gmstereo_feature_channels (`int`, *optional*, defaults to 128):
            GMStereo: width the pyramid levels are projected to (1x1 convs) for matching and propagation.
        gmstereo_num_scales (`int`, *optional*, defaults to 2):
            GMStereo: matching scales, the finest pyramid levels (2: global matching at 1/8, local at 1/4, as
            GMStereo's "scale2" models).
        gmstereo_correlation_radius (`int`, *optional*, defaults to 4):
            GMStereo: radius of the local 1D matching at the scales after the first.
        gmstereo_propagation_radius (`int`, *optional*, defaults to 1):
            GMStereo: window radius of the self-attention propagation at the scales after the first (global at the
            first).
        gmstereo_regression_refinement (`bool`, *optional*, defaults to `True`):
            GMStereo: refine the 1/4 disparity with `num_iterations` steps of its local regression (GRU) refinement
            ("regrefine" models); otherwise it is convex-upsampled once and `num_iterations` is not used.
        train_iterations (`int`, *optional*):
            Refinement iterations in training mode when `num_iterations` is not given (IGEV: GRU iterations).
            Defaults to the back end's: 22 for IGEV, 3 for GMStereo, 10 for CREStereo (its 1/4-scale steps; half as
            many run at 1/16 and at 1/8).
        eval_iterations (`int`, *optional*):
            Refinement iterations in eval mode when `num_iterations` is not given. Defaults to 32 for IGEV, 3 for
            GMStereo, 20 for CREStereo.
        loss_gamma (`float`, *optional*):
            Decay of the sequence loss: `gamma ** (15 / (n - 1))` per iteration for IGEV (as released), `gamma` per
            prediction for GMStereo and CREStereo. Defaults to 0.9 (0.8 for CREStereo).
        loss_edge_weight (`float`, *optional*, defaults to 1.0):
            Weight in the loss of the pixels within 2 px of a ground-truth depth edge (a jump above 1 px between
            neighbours), against 1 for the others ([`~vitas_hf.losses.structure_weights`]). 1 is the released loss.
        loss_thin_weight (`float`, *optional*, defaults to 1.0):
            Weight in the loss of the pixels of thin near structures in the ground truth (up to 5 px wide: rods,
            wires, spokes), over `loss_edge_weight`. 1 is the released loss.
        loss_robust_scale (`float`, *optional*):
            If given, every pixel's term `l` of the loss (its L1 or smooth-L1 error) counts as `scale * log(1 + l /
            scale)` before the weights ([`~vitas_hf.losses.robust_error`]): about `l` well below `scale` px, so
            that gross errors pull less than near misses. None (the default) is the released loss.
        num_trainable_backbone_layers (`int`, *optional*, defaults to 5):
            How many final backbone blocks (with the final norm) stay trainable under
            [`ViTAStereoModel.freeze_backbone`], the paper's training freeze (all of them if larger than the depth).
        padding_multiple (`int`, *optional*, defaults to 64):
            Input height and width must be multiples of this; the image processor pads to it. 64 comes from the
            1/32 level needing whole 2x2 attention windows.

    Example:

    ```python
    >>> from vitas_hf import ViTAStereoConfig, ViTAStereoModel

    >>> config = ViTAStereoConfig()  # the released ViTAStereo sizes
    >>> model = ViTAStereoModel(config)
    ```
    """

    model_type = "vitastereo"
    sub_configs_defaults = {
        "backbone_config": SubConfigSpec(
            config_class=AutoConfig,
            model_type="dinov2",
            init_kwargs={
                "hidden_size": 1024,
                "num_hidden_layers": 24,
                "num_attention_heads": 16,
                "patch_size": 14,
                "image_size": 518,
                "layerscale_value": 1.0,
                "out_indices": [6, 12, 18, 24],
                "apply_layernorm": True,
                "reshape_hidden_states": True,
            },
        ),
    }

    backbone_config: dict | PreTrainedConfig | None = None
    position_embedding_interpolation: str = "original"
    sdm_channels: list[int] | tuple[int, ...] = (48, 64, 192, 160)
    sdm_hidden_channels: list[int] | tuple[int, ...] | None = None
    cam_num_splits: list[int] | tuple[int, ...] = (8, 4, 2, 2)
    cam_num_layers: int = 2
    cam_ffn_expansion: int = 2
    pafm_num_heads: int = 8
    pafm_channel_reduction: int = 2
    pafm_drop_path: float = 0.1
    backend: str = "igev"
    max_disparity: int = 192
    igev_hidden_dims: list[int] | tuple[int, ...] = (128, 128, 128)
    igev_correlation_groups: int = 8
    igev_correlation_levels: int = 2
    igev_correlation_radius: int = 4
    igev_num_gru_layers: int = 3
    igev_confidence_head: bool = False
    igev_refinement_start_noise: float = 0.0
    igev_lookup_volume_dropout: float = 0.0
    gmstereo_feature_channels: int = 128
    gmstereo_num_scales: int = 2
    gmstereo_correlation_radius: int = 4
    gmstereo_propagation_radius: int = 1
    gmstereo_regression_refinement: bool = True
    train_iterations: int | None = None
    eval_iterations: int | None = None
    loss_gamma: float | None = None
    loss_edge_weight: float = 1.0
    loss_thin_weight: float = 1.0
    loss_robust_scale: float | None = None
    num_trainable_backbone_layers: int = 5
    padding_multiple: int = 64

    def __post_init__(self, **kwargs):
        backbone = self.backbone_config
        if isinstance(backbone, dict) and "model_type" not in backbone:  # transformers' error: KeyError: None
            raise ValueError(
                "Inconsistent ViTAStereoConfig: backbone_config needs its model_type ('dinov2'), as config.json has it"
            )
        if isinstance(backbone, dict) and backbone["model_type"] == "dinov2":
            # Stages beyond the depth fail in the DINOv2 config, whose error names neither field: checked first.
            hooks = backbone.get("out_indices") or []
            depth = backbone.get("num_hidden_layers") or AutoConfig.for_model("dinov2").num_hidden_layers
            if any(not 0 <= hook <= depth for hook in hooks):
                raise ValueError(f"Inconsistent ViTAStereoConfig: {_hooked_stages_problem(hooks, depth)}")
        for name, value in BACKEND_DEFAULTS.get(self.backend, BACKEND_DEFAULTS["igev"]).items():
            if getattr(self, name) is None:
                setattr(self, name, value)
        super().__post_init__(**kwargs)
        self.sdm_channels = list(self.sdm_channels)
        self.cam_num_splits = list(self.cam_num_splits)
        self.igev_hidden_dims = list(self.igev_hidden_dims)
        if self.sdm_hidden_channels is None:
            self.sdm_hidden_channels = [self.backbone_config.hidden_size // 2] * 3
        self.sdm_hidden_channels = list(self.sdm_hidden_channels)

    @property
    def hooked_layers(self) -> list[int]:
        """The hooked backbone stages, shallow to deep (1-based, as in `backbone_config.out_indices`)."""
        return list(self.backbone_config.out_indices)

    def validate_architecture(self):
        """Checks that the sizes fit together; raises a `ValueError` that names the ones that do not."""
        problems = []
        if self.backbone_config.model_type != "dinov2":
            problems.append(f"backbone_config.model_type must be 'dinov2', got {self.backbone_config.model_type!r}")
        backbone = self.backbone_config
        if problem := _hooked_stages_problem(backbone.out_indices, backbone.num_hidden_layers):
            problems.append(problem)
        if backbone.hidden_size % backbone.num_attention_heads:
            problems.append(
                f"backbone_config.num_attention_heads={backbone.num_attention_heads} must divide "
                f"backbone_config.hidden_size={backbone.hidden_size}"
            )
        if not (self.backbone_config.apply_layernorm and self.backbone_config.reshape_hidden_states):
            problems.append("backbone_config needs apply_layernorm=True and reshape_hidden_states=True")
        for name, value, length in (
            ("sdm_channels", self.sdm_channels, 4),
            ("sdm_hidden_channels", self.sdm_hidden_channels, 3),
            ("cam_num_splits", self.cam_num_splits, 4),
            ("igev_hidden_dims", self.igev_hidden_dims, 3),
        ):
            if len(value) != length or any(v <= 0 for v in value):
                problems.append(f"{name} must hold {length} positive numbers, got {value}")
        for channels in self.sdm_channels[:3]:
            if channels % self.pafm_num_heads:
                problems.append(f"pafm_num_heads={self.pafm_num_heads} must divide the fine SDM width {channels}")
            elif (channels // self.pafm_num_heads) % self.pafm_channel_reduction:
                problems.append(
                    f"pafm_channel_reduction={self.pafm_channel_reduction} must divide the PAFM head width "
                    f"{channels // self.pafm_num_heads}"
                )
        for channels in self.sdm_channels:
            if channels % 4:
                problems.append(f"SDM widths must be multiples of 4 for the sine position embedding, got {channels}")
        for level, splits in enumerate(self.cam_num_splits):
            scale = 4 * 2**level
            if self.padding_multiple % (scale * splits):
                problems.append(
                    f"padding_multiple={self.padding_multiple} must be a multiple of {scale * splits} so that the "
                    f"1/{scale} level splits into cam_num_splits[{level}]={splits} whole windows"
                )
        if self.position_embedding_interpolation not in POSITION_EMBEDDING_INTERPOLATIONS:
            problems.append(
                f"position_embedding_interpolation must be one of {POSITION_EMBEDDING_INTERPOLATIONS}, "
                f"got {self.position_embedding_interpolation!r}"
            )
        if self.backend not in BACKENDS:
            problems.append(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        elif self.backend == "igev":
            problems.extend(self._igev_problems())
        elif self.igev_refinement_start_noise or self.igev_lookup_volume_dropout:
            name = "igev_refinement_start_noise" if self.igev_refinement_start_noise else "igev_lookup_volume_dropout"
            problems.append(f"{name} is an IGEV option; the {self.backend} back end has none")
        elif self.backend == "gmstereo":
            problems.extend(self._gmstereo_problems())
        elif self.backend == "crestereo" and min(self.train_iterations, self.eval_iterations) < 2:
            problems.append(
                "CREStereo needs train_iterations and eval_iterations of at least 2 (half as many run at 1/16 and 1/8)"
            )
        if self.num_trainable_backbone_layers < 0:
            problems.append(f"num_trainable_backbone_layers must be >= 0, got {self.num_trainable_backbone_layers}")
        if self.train_iterations < 1 or self.eval_iterations < 1:
            problems.append("train_iterations and eval_iterations must be at least 1")
        if self.loss_edge_weight <= 0 or self.loss_thin_weight <= 0:
            problems.append(
                f"loss_edge_weight and loss_thin_weight must be positive, got {self.loss_edge_weight} and "
                f"{self.loss_thin_weight}"
            )
        if self.loss_robust_scale is not None and not (
            math.isfinite(self.loss_robust_scale) and self.loss_robust_scale > 0
        ):
            problems.append(
                f"loss_robust_scale must be a positive number of pixels or None, got {self.loss_robust_scale}"
            )
        if problems:
            raise ValueError("Inconsistent ViTAStereoConfig: " + "; ".join(problems))

    def _igev_problems(self) -> list[str]:
        """What is wrong with the IGEV-Stereo sizes."""
        problems = []
        if not (math.isfinite(self.igev_refinement_start_noise) and self.igev_refinement_start_noise >= 0):
            problems.append(
                f"igev_refinement_start_noise must be a non-negative number of pixels, got "
                f"{self.igev_refinement_start_noise}"
            )
        if not 0 <= self.igev_lookup_volume_dropout < 1:
            problems.append(
                f"igev_lookup_volume_dropout must be a probability in [0, 1), got {self.igev_lookup_volume_dropout}"
            )
        if self.max_disparity % 32 or self.max_disparity // 4 < 2 ** (self.igev_correlation_levels - 1):
            problems.append(
                f"max_disparity={self.max_disparity} must be a multiple of 32 (the 1/4-scale volume is halved three "
                f"times by the hourglass) leaving a disparity at every correlation level "
                f"(igev_correlation_levels={self.igev_correlation_levels})"
            )
        if self.igev_num_gru_layers not in (1, 2, 3):
            problems.append(f"igev_num_gru_layers must be 1, 2 or 3, got {self.igev_num_gru_layers}")
        if self.igev_correlation_groups <= 0 or (self.sdm_channels[0] + 48) % self.igev_correlation_groups:
            problems.append(
                f"igev_correlation_groups={self.igev_correlation_groups} must divide the 1/4 matching width "
                f"{self.sdm_channels[0] + 48} (sdm_channels[0] + 48 stem channels)"
            )
        return problems

    def _gmstereo_problems(self) -> list[str]:
        """What is wrong with the GMStereo sizes."""
        problems = []
        if not 1 <= self.gmstereo_num_scales <= 4:
            problems.append(f"gmstereo_num_scales must be 1 to 4 (pyramid levels), got {self.gmstereo_num_scales}")
        if self.gmstereo_feature_channels <= 0:
            problems.append(f"gmstereo_feature_channels must be positive, got {self.gmstereo_feature_channels}")
        for name in ("gmstereo_correlation_radius", "gmstereo_propagation_radius"):
            if getattr(self, name) < 1:
                problems.append(f"{name} must be at least 1, got {getattr(self, name)}")
        return problems


__all__ = ["BACKBONE_STRIDE", "BACKENDS", "ViTAStereoConfig"]
