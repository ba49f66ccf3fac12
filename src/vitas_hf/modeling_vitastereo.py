"""PyTorch ViTAStereo: DINOv2 backbone, ViTAS adapter and a cost-volume back end."""

import os
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open
from torch import nn
from torch.utils._pytree import tree_map_only
from transformers import PreTrainedModel
from transformers import initialization as init
from transformers.utils import ModelOutput, auto_docstring, can_return_tuple

from . import hardware
from .adapter import ViTASAdapter
from .backbone import build_dinov2_backbone, hooked_feature_maps
from .backends import build_backend
from .configuration_vitastereo import BACKBONE_STRIDE, ViTAStereoConfig
from .interpolation import resize_bilinear
from .permissions import apply_umask_mode

AUTO_ITERATIONS = "auto"
DEFAULT_TOLERANCE = 0.1
"""`num_iterations="auto"`'s default tolerance, in full-resolution pixels (docs/performance.md, "Adaptive iterations
and warm starts", gives the measurements it was chosen from)."""


@dataclass
class ViTAStereoOutput(ModelOutput):
    """
    Output of [`ViTAStereoModel`]. Disparities are in pixels at the input resolution, positive for a point that
    lies further left in the right image.

    Args:
        loss (`torch.FloatTensor` of shape `()`, *optional*, returned when `labels` are given):
            The released sequence loss.
        predicted_disparity (`torch.FloatTensor` of shape `(batch_size, height, width)`):
            The disparity after the last GRU iteration.
        initial_disparity (`torch.FloatTensor` of shape `(batch_size, height, width)`, *optional*):
            The initial disparity from the geometry encoding volume, upsampled; returned in training, with `labels`,
            or with `output_disparity_predictions=True`.
        disparity_predictions (`tuple(torch.FloatTensor)`, *optional*):
            The disparity after every GRU iteration, each `(batch_size, height, width)`; returned in the same cases.
        backbone_feature_maps (`tuple(torch.FloatTensor)`, *optional*, returned with `output_hidden_states=True`):
            The four hooked DINOv2 maps, each `(2 * batch_size, hidden_size, height / 16, width / 16)`, final norm
            applied, left views first.
        feature_pyramid_left (`tuple(torch.FloatTensor)`, *optional*, returned with `output_hidden_states=True`):
            The adapter's left pyramid at 1/4, 1/8, 1/16 and 1/32, each `(batch_size, sdm_channels[i], h_i, w_i)`.
        feature_pyramid_right (`tuple(torch.FloatTensor)`, *optional*, returned with `output_hidden_states=True`):
            The same for the right view.
        iterations_used (`torch.LongTensor` of shape `(batch_size,)`, *optional*, returned with
            `num_iterations="auto"`):
            The refinement steps each pair ran at the back end's finest scale before it converged (or reached
            `max_iterations`).
        first_update (`torch.FloatTensor` of shape `(batch_size,)`, *optional*, returned with `num_iterations="auto"`
            or an `initial_disparity`):
            How far each pair's first refinement step moved it ([`~vitas_hf.backends.base.update_size`], pixels);
            large after a warm start where the scene changed ([`~vitas_hf.warm_start.VideoWarmStart`]).
        confidence (`torch.FloatTensor` of shape `(batch_size, height, width)`, *optional*, returned with
            `output_confidence=True`):
            How much the back end's matching evidence supports `predicted_disparity` at each pixel, in [0, 1]
            ([`~vitas_hf.backends.confidence`], or IGEV's learned head [`~vitas_hf.backends.confidence_head`];
            docs/inference.md, "Confidence").
        working_disparity (`torch.FloatTensor` of shape `(batch_size, height / s, width / s)`, *optional*, not
            returned with `output_disparity_predictions`, in training or with `labels`):
            The final disparity at the back end's working scale (s = `model.backend.working_scale`, 4 for every back
            end here), before its upsampling, in pixels of that scale. `initial_disparity=working_disparity` on the
            next video frame continues the refinement from where this one ended
            ([`~vitas_hf.warm_start.VideoWarmStart`] does).
    """

    loss: torch.FloatTensor | None = None
    predicted_disparity: torch.FloatTensor | None = None
    initial_disparity: torch.FloatTensor | None = None
    disparity_predictions: tuple[torch.FloatTensor, ...] | None = None
    backbone_feature_maps: tuple[torch.FloatTensor, ...] | None = None
    feature_pyramid_left: tuple[torch.FloatTensor, ...] | None = None
    feature_pyramid_right: tuple[torch.FloatTensor, ...] | None = None
    iterations_used: torch.LongTensor | None = None
    first_update: torch.FloatTensor | None = None
    confidence: torch.FloatTensor | None = None
    working_disparity: torch.FloatTensor | None = None


def _outliving_graph_replays(call):
    """`call` as one CUDA-graph step per call, with outputs cloned out of the graph's reused buffers."""

    def run(*args, **kwargs):
        torch.compiler.cudagraph_mark_step_begin()
        return tree_map_only(torch.Tensor, torch.clone, call(*args, **kwargs))

    return run


def _unreadable_safetensors(folder: str | os.PathLike) -> Path | None:
    """The first `*.safetensors` file of a local folder that safetensors cannot open, if any."""
    for path in sorted(Path(folder).glob("*.safetensors")):
        try:
            with safe_open(path, framework="pt"):
                pass
        except SafetensorError:
            return path
    return None


class ViTAStereoPreTrainedModel(PreTrainedModel):
    """Weight initialisation and the transformers plumbing shared by ViTAStereo models."""

    config: ViTAStereoConfig
    base_model_prefix = "vitastereo"
    main_input_name = "pixel_values_left"
    input_modalities = ("image",)
    supports_gradient_checkpointing = True  # the DINOv2 blocks
    _supports_sdpa = True

    @classmethod
    def from_pretrained(cls, pretrained_model_name_or_path: str | os.PathLike, *model_args, **kwargs):
        """`PreTrainedModel.from_pretrained`, with an unreadable (e.g. truncated) safetensors file named in the error."""
        try:
            return super().from_pretrained(pretrained_model_name_or_path, *model_args, **kwargs)
        except SafetensorError as error:
            name = (
                _unreadable_safetensors(pretrained_model_name_or_path)
                or f"a weights file of {pretrained_model_name_or_path}"
            )
            raise OSError(
                f"{name} cannot be read ({error}): it is truncated or corrupt (an interrupted copy or save?)"
            ) from error

    def save_pretrained(self, save_directory: str | os.PathLike, is_main_process: bool = True, **kwargs):
        """`PreTrainedModel.save_pretrained`, with the weights files given the umask's mode (safetensors writes them
        0600; [`~vitas_hf.permissions.apply_umask_mode`])."""
        super().save_pretrained(save_directory, is_main_process=is_main_process, **kwargs)
        if is_main_process:
            apply_umask_mode(save_directory)

    def initialize_weights(self) -> None:
        """transformers' initialisation ([`_init_weights`] on every layer not loaded from a checkpoint), then the back
        end's released initialisation where it differs ([`~vitas_hf.backends.base.StereoBackend.init_weights_as_released`]), under the same
        guard: a weight loaded from a checkpoint is never touched."""
        super().initialize_weights()
        with torch.no_grad(), init.guard_torch_init_functions():
            self.backend.init_weights_as_released()

    @torch.no_grad()
    def _init_weights(self, module: nn.Module) -> None:
        """The adapter's and the back end's modules; the DINOv2 backbone is a `PreTrainedModel` that inits its own."""
        if isinstance(module, nn.Linear):
            init.trunc_normal_(module.weight, std=self.config.backbone_config.initializer_range)
            if module.bias is not None:
                init.zeros_(module.bias)
        elif isinstance(module, (nn.Conv2d, nn.Conv3d, nn.ConvTranspose2d, nn.ConvTranspose3d)):
            init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
            if module.bias is not None:
                init.zeros_(module.bias)
        elif isinstance(module, (nn.LayerNorm, nn.BatchNorm2d, nn.BatchNorm3d)):
            init.ones_(module.weight)
            init.zeros_(module.bias)
            if isinstance(module, (nn.BatchNorm2d, nn.BatchNorm3d)):
                init.zeros_(module.running_mean)
                init.ones_(module.running_var)
                init.zeros_(module.num_batches_tracked)


class ViTAStereoModel(ViTAStereoPreTrainedModel):
    """
    ViTAStereo (Liu, Chen, Fan, IEEE T-IV 2024): DINOv2 features of both views, turned by the ViTAS adapter (SDM,
    PAFM, CAM) into a twin 1/4..1/32 pyramid, from which the back end `config.backend` (IGEV-Stereo by default, or
    GMStereo, CREStereo; each a [`~vitas_hf.backends.base.StereoBackend`]) computes disparity.

    Inputs are RGB images scaled to [0, 1] and normalised with the ImageNet mean and std, padded bottom and right to a
    multiple of `config.padding_multiple`; [`ViTAStereoImageProcessor`] does all of that.

    Example:

    ```python
    >>> import torch
    >>> from vitas_hf import ViTAStereoModel

    >>> model = ViTAStereoModel.from_pretrained("path/to/converted").eval()
    >>> left, right = torch.randn(1, 3, 384, 1280), torch.randn(1, 3, 384, 1280)
    >>> with torch.no_grad():
    ...     disparity = model(left, right).predicted_disparity  # (1, 384, 1280)
    ```
    """

    _repeated_blocks = ("Dinov2Layer",)
    """The backbone's blocks that `compile_repeated_blocks` compiles; the back end declares its own."""

    def __init__(self, config: ViTAStereoConfig):
        super().__init__(config)
        self.backbone = build_dinov2_backbone(config.backbone_config, config.position_embedding_interpolation)
        self.adapter = ViTASAdapter(config)
        self.backend = build_backend(config)
        self._batch_norm_frozen = False
        self.post_init()

    def freeze_backbone(self, num_trainable_layers: int | None = None) -> None:
        """
        The paper's training freeze: every backbone parameter stops training except those of the last
        `num_trainable_layers` blocks (default `config.num_trainable_backbone_layers`) and of the final norm.
        """
        if num_trainable_layers is None:
            num_trainable_layers = self.config.num_trainable_backbone_layers
        self.backbone.requires_grad_(False)
        layers = self.backbone.encoder.layer
        for layer in layers[max(len(layers) - num_trainable_layers, 0) :]:
            layer.requires_grad_(True)
        self.backbone.layernorm.requires_grad_(True)

    def freeze_initial_estimate(self) -> None:
        """
        Stops training everything but the back end's recurrent refinement (its `refinement_modules()`): the backbone,
        the adapter and the back end's initial estimate keep their weights, and a training step back-propagates
        through the refinement only. For retraining a refinement on a model whose initial estimate is already good
        (docs/training.md, "Does the refinement learn?").
        """
        if not hasattr(self.backend, "refinement_modules"):
            raise ValueError(f"the {self.config.backend} back end does not name its refinement modules")
        self.requires_grad_(False)
        for module in self.backend.refinement_modules().values():
            module.requires_grad_(True)

    def freeze_confidence_head(self) -> bool:
        """
        Stops training the back end's learned confidence head, if it has one (`config.igev_confidence_head`): the
        disparity loss does not reach it (it is fitted afterwards, by `scripts/train_confidence_head.py`), and under
        DistributedDataParallel a trainable parameter without a gradient fails the step. Returns whether there was one.
        """
        head = getattr(self.backend, "confidence_head", None)
        if head is not None:
            head.requires_grad_(False)
        return head is not None

    def to_channels_last(self, channels_last: bool = True) -> "ViTAStereoModel":
        """
        Stores every 2D convolution weight channels-last and every 3D one channels-last-3d (oneDNN's preferred
        layouts: faster convolutions on CPU under bfloat16, and in training), or back in the default contiguous
        layout with `channels_last=False`. Values are unchanged.
        """
        for module in self.modules():
            if isinstance(module, (nn.Conv2d, nn.ConvTranspose2d)):
                module.to(memory_format=torch.channels_last if channels_last else torch.contiguous_format)
            elif isinstance(module, (nn.Conv3d, nn.ConvTranspose3d)):
                module.to(memory_format=torch.channels_last_3d if channels_last else torch.contiguous_format)
        return self

    def to_fastest_layout(self, dtype: torch.dtype) -> "ViTAStereoModel":
        """
        Stores the convolution weights in the layout that runs inference fastest in `dtype` on the model's device, as
        [`vitas_hf.hardware.prefers_channels_last`] decides: channels-last for bfloat16 on a CPU that computes bfloat16
        natively and for float32 on one with AVX-512 BF16 but no AMX (AMD Zen 4 / Zen 5), contiguous otherwise. Values
        are unchanged; the stereo-matching pipeline calls it before each pass.
        """
        with torch.inference_mode(False), torch.no_grad():  # new weights stay normal tensors under inference_mode
            return self.to_channels_last(hardware.prefers_channels_last(self.device, dtype))

    def compile_repeated_blocks(self, **compile_options) -> "ViTAStereoModel":
        """
        Compiles in place, with `torch.compile(**compile_options)`, the blocks a pass runs many times with the same
        shapes: the DINOv2 layers (one graph for all 24 of ViT-L) and the blocks the back end declares in its
        `_repeated_blocks` (its update step, one call per iteration). Regional compilation, as diffusers'
        `compile_repeated_blocks`: the whole model, its iteration loop unrolled, takes minutes to compile; these
        take seconds. Weight names are unchanged, so the model still saves and loads as before. On CUDA,
        `mode="reduce-overhead"` replays each block as a CUDA graph; a replay reuses the graph's output buffers, so
        each call then starts a new CUDA-graph step and its outputs are cloned (the hooked DINOv2 maps and the GRU
        state outlive the next replay of the same graph).
        """
        repeated = {*self._repeated_blocks, *self.backend._repeated_blocks}
        for module in self.modules():
            if type(module).__name__ in repeated:
                module.compile(**compile_options)
                if compile_options.get("mode") == "reduce-overhead":
                    module._compiled_call_impl = _outliving_graph_replays(module._compiled_call_impl)
        return self

    def freeze_batch_norm(self) -> None:
        """Keeps every BatchNorm in eval mode (running statistics fixed) also under `model.train()`."""
        self._batch_norm_frozen = True
        self.train(self.training)

    def train(self, mode: bool = True) -> "ViTAStereoModel":
        super().train(mode)
        if self._batch_norm_frozen:
            for module in self.modules():
                if isinstance(module, nn.modules.batchnorm._BatchNorm):
                    module.eval()
        return self

    def _check_inputs(
        self,
        left: torch.Tensor,
        right: torch.Tensor,
        labels: torch.Tensor | None,
        sizes: dict[str, torch.Tensor],
        initial_disparity: torch.Tensor | None = None,
    ) -> None:
        for name, images in (("pixel_values_left", left), ("pixel_values_right", right)):
            if images.ndim != 4 or images.shape[1] != 3:
                raise ValueError(f"{name} must have shape (batch_size, 3, height, width), got {tuple(images.shape)}")
        if left.shape != right.shape:
            raise ValueError(
                f"pixel_values_left {tuple(left.shape)} and pixel_values_right {tuple(right.shape)} differ in shape"
            )
        multiple = self.config.padding_multiple
        height, width = left.shape[-2:]
        if height % multiple or width % multiple:
            raise ValueError(
                f"input height and width must be multiples of {multiple} (config.padding_multiple), got "
                f"{height}x{width}; ViTAStereoImageProcessor pads images to it"
            )
        if labels is not None and labels.shape != (left.shape[0], height, width):
            raise ValueError(
                f"labels must have shape (batch_size, height, width) = {(left.shape[0], height, width)}, "
                f"got {tuple(labels.shape)}"
            )
        scale = self.backend.working_scale
        working = (left.shape[0], height // scale, width // scale)
        if initial_disparity is not None and initial_disparity.shape not in ((left.shape[0], height, width), working):
            raise ValueError(
                f"initial_disparity must have shape (batch_size, height, width) = {(left.shape[0], height, width)}, "
                f"or {working} at the back end's working scale 1/{scale}, got {tuple(initial_disparity.shape)}"
            )
        if initial_disparity is not None and not torch.isfinite(initial_disparity).all():
            raise ValueError("initial_disparity must be finite everywhere (fill unknown pixels before a warm start)")
        for name, value in sizes.items():
            if value is None:
                continue
            if value.shape != (left.shape[0], 2):
                raise ValueError(
                    f"{name} must have shape (batch_size, 2) = {(left.shape[0], 2)}, got {tuple(value.shape)}"
                )
            if name == "resized_sizes" and (value[:, 0].max() > height or value[:, 1].max() > width):
                raise ValueError(
                    f"resized_sizes {value.tolist()} do not fit the {height}x{width} inputs: they belong to other "
                    "pixel values"
                )

    @can_return_tuple
    @auto_docstring
    def forward(
        self,
        pixel_values_left: torch.Tensor,
        pixel_values_right: torch.Tensor,
        num_iterations: int | str | None = None,
        labels: torch.Tensor | None = None,
        output_disparity_predictions: bool | None = None,
        output_hidden_states: bool | None = None,
        original_sizes: torch.Tensor | None = None,
        resized_sizes: torch.Tensor | None = None,
        max_iterations: int | None = None,
        tolerance: float | None = None,
        initial_disparity: torch.Tensor | None = None,
        output_confidence: bool | None = None,
    ) -> ViTAStereoOutput:
        r"""
        pixel_values_left (`torch.FloatTensor` of shape `(batch_size, 3, height, width)`):
            Normalised left images; height and width multiples of `config.padding_multiple`.
        pixel_values_right (`torch.FloatTensor` of shape `(batch_size, 3, height, width)`):
            Normalised right images, same shape.
        num_iterations (`int` or `"auto"`, *optional*):
            The back end's refinement steps at its finest scale (IGEV's GRU iterations; see each back end);
            defaults to `config.train_iterations` in training mode and `config.eval_iterations` in eval mode.
            `"auto"` (inference only): each pair stops once a step moves it by at most `tolerance`
            ([`~vitas_hf.backends.base.update_size`]), after `max_iterations` at most; `iterations_used` says when.
        labels (`torch.FloatTensor` of shape `(batch_size, height, width)`, *optional*):
            Ground-truth disparity, 0 where unknown. Gives `loss`.
        output_disparity_predictions (`bool`, *optional*):
            Also return the initial disparity and every iteration, upsampled (always done in training and with
            `labels`).
        output_hidden_states (`bool`, *optional*):
            Also return the backbone maps and the adapter's feature pyramids.
        original_sizes (`torch.LongTensor` of shape `(batch_size, 2)`, *optional*):
            The image processor's bookkeeping, accepted so that `model(**processor(left, right))` works (as SAM
            takes its processor's sizes); only checked for shape. Pass it to `post_process_disparity`.
        resized_sizes (`torch.LongTensor` of shape `(batch_size, 2)`, *optional*):
            Each pair's valid region in the padded inputs, as the image processor returns it; checked to fit the
            inputs, then left to `post_process_disparity`.
        max_iterations (`int`, *optional*):
            With `num_iterations="auto"`, the most steps a pair runs; defaults to `config.eval_iterations`.
        tolerance (`float`, *optional*):
            With `num_iterations="auto"`, the update size in pixels at which a pair stops; defaults to
            `DEFAULT_TOLERANCE`.
        initial_disparity (`torch.FloatTensor` of shape `(batch_size, height, width)`, *optional*):
            A warm start in pixels of these inputs (e.g. the previous video frame's disparity, padded as the images
            are): the back end's recurrence starts from it instead of its own first estimate. Also taken at the
            back end's working scale, `(batch_size, height / s, width / s)` in pixels of that scale (s =
            `model.backend.working_scale`): a previous output's `working_disparity`, from which the recurrence
            continues where it ended.
        output_confidence (`bool`, *optional*):
            Also return `confidence`, from the same pass (the disparity is unchanged).

        Example:

        ```python
        >>> import torch
        >>> from transformers import AutoImageProcessor, AutoModel
        >>> import vitas_hf  # registers ViTAStereo with the Auto classes

        >>> processor = AutoImageProcessor.from_pretrained("path/to/vitastereo")
        >>> model = AutoModel.from_pretrained("path/to/vitastereo").eval()
        >>> inputs = processor(left_image, right_image, return_tensors="pt")
        >>> with torch.no_grad():
        ...     outputs = model(**inputs)
        >>> disparity = processor.post_process_disparity(
        ...     outputs, target_sizes=inputs["original_sizes"], resized_sizes=inputs["resized_sizes"]
        ... )[0]["predicted_disparity"]  # (H, W) pixels, at the size of left_image
        ```
        """
        sizes = {"original_sizes": original_sizes, "resized_sizes": resized_sizes}
        self._check_inputs(pixel_values_left, pixel_values_right, labels, sizes, initial_disparity)
        # Inputs follow the weights' dtype (float32 images into a bfloat16 model), as in transformers' vision models.
        pixel_values_left, pixel_values_right = pixel_values_left.to(self.dtype), pixel_values_right.to(self.dtype)
        height, width = pixel_values_left.shape[-2:]
        output_all = bool(self.training or labels is not None or output_disparity_predictions)
        num_iterations, tolerance = self._iteration_budget(num_iterations, max_iterations, tolerance, output_all)

        patch_size = self.config.backbone_config.patch_size
        images = torch.cat((pixel_values_left, pixel_values_right), dim=0)
        # whole tokens per 16 pixels, counted per padding multiple: under torch.export every size downstream is then
        # a multiple of `height // padding_multiple`, which the symbolic shapes simplify at once (a dynamic trace
        # 1.6-2x faster, docs/deployment.md)
        blocks = self.config.padding_multiple // BACKBONE_STRIDE
        tokens = (blocks * (height // self.config.padding_multiple), blocks * (width // self.config.padding_multiple))
        images = resize_bilinear(images, (tokens[0] * patch_size, tokens[1] * patch_size))
        with hardware.bfloat16_fallbacks(images.device, self.dtype):  # CPUs without native bfloat16
            backbone_maps = hooked_feature_maps(self.backbone, images)
            pyramid = self.adapter(list(backbone_maps))
            if not output_hidden_states:
                backbone_maps = None  # four (2B, C_vit, H/16, W/16) maps, not needed by the back end
            result = self.backend(
                pyramid,
                pixel_values_left,
                pixel_values_right,
                num_iterations,
                output_all,
                tolerance=tolerance,
                initial_disparity=initial_disparity,
                output_confidence=bool(output_confidence),
            )
            loss = None if labels is None else self.backend.loss(result, labels)
        output = ViTAStereoOutput(
            loss=loss,
            predicted_disparity=result.predicted_disparity,
            initial_disparity=result.initial_disparity,
            disparity_predictions=result.disparity_predictions,
            backbone_feature_maps=tuple(backbone_maps) if output_hidden_states else None,
            feature_pyramid_left=tuple(pyramid.left) if output_hidden_states else None,
            feature_pyramid_right=tuple(pyramid.right) if output_hidden_states else None,
            iterations_used=result.iterations_used,
            first_update=result.first_update,
            confidence=result.confidence,
            working_disparity=result.working_disparity,
        )
        return output

    def _iteration_budget(
        self, num_iterations: int | str | None, max_iterations: int | None, tolerance: float | None, output_all: bool
    ) -> tuple[int, float | None]:
        """The back end's (num_iterations, tolerance) for `forward`'s arguments: the most steps, and the stop
        tolerance of `"auto"` (`None` for a fixed count)."""
        if num_iterations == AUTO_ITERATIONS:
            if output_all:
                raise ValueError(
                    'num_iterations="auto" is for inference: it returns no per-iteration predictions (not in '
                    "training, with labels or with output_disparity_predictions)"
                )
            num_iterations = self.config.eval_iterations if max_iterations is None else max_iterations
            tolerance = DEFAULT_TOLERANCE if tolerance is None else tolerance
            if not tolerance >= 0:
                raise ValueError(f"tolerance must be a non-negative number of pixels, got {tolerance}")
        elif isinstance(num_iterations, str):
            raise ValueError(f'num_iterations must be a number or "auto", got {num_iterations!r}')
        elif max_iterations is not None or tolerance is not None:
            raise ValueError('max_iterations and tolerance go with num_iterations="auto"')
        elif num_iterations is None:
            num_iterations = self.config.train_iterations if self.training else self.config.eval_iterations
        name = "max_iterations" if tolerance is not None else "num_iterations"
        if num_iterations < 1:
            raise ValueError(f"{name} must be at least 1, got {num_iterations}")
        return num_iterations, tolerance


__all__ = [
    "AUTO_ITERATIONS",
    "DEFAULT_TOLERANCE",
    "ViTAStereoModel",
    "ViTAStereoOutput",
    "ViTAStereoPreTrainedModel",
]
