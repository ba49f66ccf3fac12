"""Convert a released ViTAStereo checkpoint (CwLiuzzZ/ViTAS layout) into a vitas-hf model folder.

The folder holds `config.json`, `model.safetensors` and `preprocessor_config.json`: what
`ViTAStereoModel.from_pretrained` and `ViTAStereoImageProcessor.from_pretrained` load.

The source may be the released PyTorch Lightning checkpoint (weights under `state_dict`, keys prefixed `model.`), a
bare state dict (optionally prefixed `module.`), or a `.safetensors` file of either layout. Every source key is mapped
(DINOv2 included: `qkv` split into query, key and value; chunked block names flattened); a source key left unused or a
target key left unfilled is an error that lists them. Sizes readable from tensor shapes are inferred; the rest (DINOv2
heads, hooked blocks, window splits, maximum disparity, correlation levels and radius) come from `--config` or, by
default, from the released model (with hooks at the quarter points of the depth and 64-wide heads).
"""

from __future__ import annotations

import logging
import pickle
import pickletools
import re
import struct
import zipfile
from pathlib import Path
from typing import NoReturn

import torch

from .configuration_vitastereo import ViTAStereoConfig
from .errors import CheckpointConversionError
from .image_processing_vitastereo import ViTAStereoImageProcessor
from .modeling_vitastereo import ViTAStereoModel

logger = logging.getLogger(__name__)

PREFIXES = ("model.", "module.")
# Parameters the released code creates but never uses (IGEV builds a BatchNorm for its last transposed conv and
# then skips it).
UNUSED_SOURCE_KEYS = re.compile(r"^igev\.cost_agg\.conv1_up\.bn\.")
# IGEV's ResidualBlock registers its shortcut norm twice, as `norm3` and as `downsample.1`; `load_state_dict` fills
# `norm3` first and `downsample.1` last, so the released code computes with the `downsample.1` values.
ALIASED_SOURCE_KEYS = (re.compile(r"^(igev\.cnet\..*)\.norm3\.(\w+)$"), r"\1.downsample.1.\2")

_BLOCK = r"^ViTAS\.VFM\.blocks\.(?:\d+\.)?(\d+)\."  # plain `blocks.{i}.` or chunked `blocks.{chunk}.{i}.`
_CAM_BLOCK = r"^ViTAS\.CA\.(\d+)\.layers\.(\d+)\."
_CAM_ATTENTION_NAMES = {"q_proj": "query", "k_proj": "key", "v_proj": "value", "merge": "merge", "norm1": "norm"}
_CAM_NAMES = {  # released -> port, inside one CAM block
    **{f"self_attn.{released}": f"self_attention.{port}" for released, port in _CAM_ATTENTION_NAMES.items()},
    **{f"cross_attn_ffn.{released}": f"cross_attention.{port}" for released, port in _CAM_ATTENTION_NAMES.items()},
    "cross_attn_ffn.mlp": "ffn",
    "cross_attn_ffn.norm2": "ffn_norm",
}
_PAFM = r"^ViTAS\.fuse_blocks\.SWCA\.(\d+)\."
_PAFM_NAMES = {  # released -> port, inside one PAFM
    "projq": "query",
    "projqv": "query_value",
    "projk": "key",
    "projv": "value",
    "proj": "proj",
    "norm": "norm",
    "DANE.fc_spatial.0": "dane.spatial_norm",
    "DANE.fc_spatial.1": "dane.spatial_proj",
    "DANE.fc_channel": "dane.channel_mlp",
}
_RENAMES: list[tuple[str, str]] = [
    # DINOv2 (facebookresearch names -> transformers' Dinov2Backbone)
    (r"^ViTAS\.VFM\.cls_token$", "backbone.embeddings.cls_token"),
    (r"^ViTAS\.VFM\.mask_token$", "backbone.embeddings.mask_token"),
    (r"^ViTAS\.VFM\.pos_embed$", "backbone.embeddings.position_embeddings"),
    (r"^ViTAS\.VFM\.patch_embed\.proj\.", "backbone.embeddings.patch_embeddings.projection."),
    (_BLOCK + r"norm(\d)\.", r"backbone.encoder.layer.\1.norm\2."),
    (_BLOCK + r"attn\.proj\.", r"backbone.encoder.layer.\1.attention.o_proj."),
    (_BLOCK + r"ls(\d)\.gamma$", r"backbone.encoder.layer.\1.layer_scale\2.lambda1"),
    (_BLOCK + r"mlp\.", r"backbone.encoder.layer.\1.mlp."),
    (r"^ViTAS\.VFM\.norm\.", "backbone.layernorm."),
    # SDM
    (r"^ViTAS\.preprocess\.", "adapter.sdm.branches."),
    # CAM and PAFM: one rule per sub-module name
    *[
        (_CAM_BLOCK + re.escape(released) + r"\.", rf"adapter.cam.\1.layers.\2.{port}.")
        for released, port in _CAM_NAMES.items()
    ],
    *[(_PAFM + re.escape(released) + r"\.", rf"adapter.pafm.\1.{port}.") for released, port in _PAFM_NAMES.items()],
    # IGEV-Stereo: same module names, BatchNorms of conv blocks called `norm`
    (r"^igev\.(.*)\.bn\.(\w+)$", r"backend.\1.norm.\2"),
    (r"^igev\.", "backend."),
]
_QKV = re.compile(_BLOCK + r"attn\.qkv\.(weight|bias)$")


ZIP_MAGIC = b"PK\x03\x04"
"""The first bytes of a zip archive (a local file header), `torch.save`'s default format."""


def _is_torch_save_file(path: Path) -> bool:
    """Whether a file can be a `torch.save` output: a zip archive, or (the legacy format) a pickle, opcode PROTO."""
    if zipfile.is_zipfile(path):
        return True
    with open(path, "rb") as file:
        return file.read(1) == pickle.PROTO


ANSI_ESCAPE = re.compile(r"\x1b\[[0-9;]*m")
"""A terminal colour or style code, as torch's weights-only refusal puts in its message."""
UNSUPPORTED_GLOBAL = re.compile(r"Unsupported global: GLOBAL \S+")
"""The part of torch's weights-only refusal that names the Python object it refused."""


def _ends_inside_its_pickles(path: Path) -> bool:
    """
    Whether a legacy (non-zip) `torch.save` file ends inside one of the pickles it starts with (magic number, protocol,
    system info, the object, its storage keys): read as opcodes only (`pickletools.genops`), nothing unpickled, so
    that a truncated file is told from one that holds Python objects. A pickle of unknown opcodes is damaged, not
    truncated: its parser stops before the end.
    """
    with open(path, "rb") as file:
        try:
            for _ in range(5):
                for _ in pickletools.genops(file):
                    pass
        except ValueError:  # no STOP opcode before the end, or an argument cut off, or an unknown opcode
            return file.tell() == path.stat().st_size
    return False


def _refuse_unreadable_torch_file(path: Path, error: Exception, allow_pickle: bool) -> NoReturn:
    """Raises the [`CheckpointConversionError`] that says why `torch.load` could not read `path` (not truncated)."""
    reason = ANSI_ESCAPE.sub("", str(error)) or type(error).__name__
    if isinstance(error, pickle.UnpicklingError):
        # torch's weights-only unpickler names what it refused: a Python object ("Unsupported global: ..."), or an
        # opcode that no pickle holds (random bytes after the pickle's first one, a damaged file)
        opcodes = [line.strip() for line in str(error).splitlines() if line.startswith("Unsupported operand")]
        if not allow_pickle and not opcodes:
            refused = UNSUPPORTED_GLOBAL.search(str(error))
            details = refused.group(0) if refused else ANSI_ESCAPE.sub("", str(error).splitlines()[0])
            raise CheckpointConversionError(
                f"{path} holds Python objects besides tensors, which are not loaded by default because unpickling "
                f"can execute code. If you trust the file, convert it with `--allow-pickle` "
                f"(`allow_pickle=True`). Details: {details}"
            ) from error
        if opcodes:  # not about Python objects: the pickle itself is broken
            reason = f"not a pickle that torch.save wrote ({opcodes[0]})"
    raise CheckpointConversionError(f"{path} is not a readable PyTorch checkpoint: {reason}") from error


def load_source_state_dict(path: str | Path, allow_pickle: bool = False) -> dict[str, torch.Tensor]:
    """
    Reads a checkpoint file and returns its tensors with the `model.` / `module.` prefixes removed.

    Args:
        path: a `.ckpt` / `.pth` / `.pt` (torch.save) or `.safetensors` file.
        allow_pickle: unpickle arbitrary objects (needed for Lightning checkpoints that store hyper-parameters as
            Python objects). Only for files you trust: unpickling can run code.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    if path.stat().st_size == 0:
        raise CheckpointConversionError(f"{path} is empty (0 bytes): not a checkpoint")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        try:
            checkpoint = load_file(path)
        except Exception as error:  # safetensors raises its own error types for corrupt files
            raise CheckpointConversionError(f"{path} is not a readable safetensors file: {error}") from error
    elif not _is_torch_save_file(path):
        with open(path, "rb") as file:
            if file.read(len(ZIP_MAGIC)) == ZIP_MAGIC:  # a zip archive's start without its end (directory)
                raise CheckpointConversionError(
                    f"{path} is a truncated or damaged zip archive (torch.save's format): not a readable checkpoint "
                    "(an interrupted download or copy?)"
                )
        raise CheckpointConversionError(
            f"{path} is not a checkpoint: neither a torch.save file (a zip archive or a pickle) nor .safetensors"
        )
    else:
        try:
            checkpoint = torch.load(path, map_location="cpu", weights_only=not allow_pickle)
        except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError, IndexError, struct.error) as err:
            # a truncated pickle reaches the weights-only unpickler as an object it refuses (a half-read global's
            # name), an IndexError or a struct.error: the opcodes tell
            if not zipfile.is_zipfile(path) and _ends_inside_its_pickles(path):
                raise CheckpointConversionError(
                    f"{path} is truncated: it ends inside its pickle (a legacy torch.save file), not a readable "
                    "checkpoint (an interrupted download or copy?)"
                ) from err
            _refuse_unreadable_torch_file(path, err, allow_pickle)
    for wrapper in ("state_dict", "model"):  # Lightning's, and UniMatch's training checkpoints
        if isinstance(checkpoint, dict) and isinstance(checkpoint.get(wrapper), dict):
            checkpoint = checkpoint[wrapper]
            break
    if not isinstance(checkpoint, dict) or not all(isinstance(v, torch.Tensor) for v in checkpoint.values()):
        raise CheckpointConversionError(f"{path} holds no state dict (a mapping of names to tensors)")
    state_dict = {}
    for key, tensor in checkpoint.items():
        for prefix in PREFIXES:
            key = key.removeprefix(prefix)
        state_dict[key] = tensor
    return state_dict


def rename_key(key: str) -> str | None:
    """The target name of one source key (except the fused `qkv`), or None when no rule matches."""
    for pattern, replacement in _RENAMES:
        if re.match(pattern, key):
            return re.sub(pattern, replacement, key)
    return None


def convert_state_dict(source: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], list[str]]:
    """
    Maps source keys to `ViTAStereoModel` keys.

    Returns:
        The converted state dict and the source keys no rule maps.
    """
    converted: dict[str, torch.Tensor] = {}
    unmapped = []
    alias_pattern, alias_target = ALIASED_SOURCE_KEYS
    differing_aliases = []
    for key, tensor in source.items():
        if UNUSED_SOURCE_KEYS.match(key):
            continue
        if alias_pattern.match(key):
            twin = alias_pattern.sub(alias_target, key)
            if twin not in source:
                raise CheckpointConversionError(f"{key} is an alias of {twin}, which the checkpoint lacks")
            if not torch.equal(source[twin], tensor):
                differing_aliases.append(key)
            continue
        if match := _QKV.match(key):
            layer, kind = match.groups()
            for name, part in zip(("q_proj", "k_proj", "v_proj"), tensor.chunk(3, dim=0), strict=True):
                converted[f"backbone.encoder.layer.{layer}.attention.{name}.{kind}"] = part.clone()
            continue
        target = rename_key(key)
        if target is None:
            unmapped.append(key)
        else:
            converted[target] = tensor
    if differing_aliases:
        logger.warning(
            "%d `norm3` entries differ from their `downsample.1` aliases (%s, ...); using `downsample.1` as the "
            "released code does",
            len(differing_aliases),
            differing_aliases[0],
        )
    return converted, unmapped


def _count(source: dict[str, torch.Tensor], pattern: str) -> int:
    """How many distinct values the first group of `pattern` takes over the source keys."""
    return len({m.group(1) for key in source if (m := re.match(pattern, key))})


def infer_config(source: dict[str, torch.Tensor], base: ViTAStereoConfig | None = None) -> ViTAStereoConfig:
    """
    A config for the checkpoint: sizes readable from tensor shapes are taken from them, the rest from `base`
    (default: the released model, with hooks at the quarter points of the depth and 64-wide DINOv2 heads).
    """

    def shape(key: str) -> torch.Size:
        if key not in source:
            raise CheckpointConversionError(
                f"the checkpoint has no {key}: is it a ViTAStereo (ViTAS + IGEV) checkpoint?"
            )
        return source[key].shape

    hidden = shape("ViTAS.VFM.pos_embed")[-1]
    depth = _count(source, _BLOCK)
    patch = shape("ViTAS.VFM.patch_embed.proj.weight")[-1]
    grid = round((shape("ViTAS.VFM.pos_embed")[1] - 1) ** 0.5)
    backbone = {
        "hidden_size": hidden,
        "num_hidden_layers": depth,
        "patch_size": patch,
        "image_size": grid * patch,
        "mlp_ratio": shape(f"ViTAS.VFM.blocks.{_first_block(source)}.mlp.fc1.weight")[0] // hidden,
    }
    if base is None:
        backbone.update(num_attention_heads=max(hidden // 64, 1), out_indices=[depth * q // 4 for q in range(1, 5)])
    else:
        inherited = base.backbone_config.to_dict()
        for derived in ("out_features", "stage_names", "transformers_version", "architectures"):
            inherited.pop(derived, None)
        backbone = {**inherited, **backbone}
    fields = base.to_dict() if base is not None else {}
    fields.pop("backbone_config", None)
    for key in ("architectures", "transformers_version", "model_type"):
        fields.pop(key, None)
    fields["backbone_config"] = dict(backbone, model_type="dinov2", apply_layernorm=True, reshape_hidden_states=True)

    sdm = "ViTAS.preprocess.{}.{}.weight"
    fields["sdm_channels"] = [
        shape(sdm.format(0, 1))[1],
        shape(sdm.format(1, 1))[1],
        shape(sdm.format(2, 0))[0],
        shape(sdm.format(3, 1))[0],
    ]
    fields["sdm_hidden_channels"] = [shape(sdm.format(level, 0))[0] for level in (0, 1, 3)]
    fields["cam_num_layers"] = _count(source, r"^ViTAS\.CA\.0\.layers\.(\d+)\.")
    cam_ffn = shape("ViTAS.CA.0.layers.0.cross_attn_ffn.mlp.0.weight")
    fields["cam_ffn_expansion"] = cam_ffn[0] // cam_ffn[1]
    head_channels = shape("ViTAS.fuse_blocks.SWCA.0.DANE.fc_spatial.0.weight")[0]
    fields["pafm_num_heads"] = fields["sdm_channels"][0] // head_channels
    fields["pafm_channel_reduction"] = head_channels // shape("ViTAS.fuse_blocks.SWCA.0.DANE.fc_channel.0.weight")[0]
    fields["igev_num_gru_layers"] = _count(source, r"^igev\.context_zqr_convs\.(\d+)\.")
    # the width of a GRU level not in use is read where the checkpoint holds its GRU (the original code builds every
    # level), else kept from `base` or the default: no module of that width is built
    hidden_dims = list(fields.get("igev_hidden_dims", ViTAStereoConfig.igev_hidden_dims))
    for level, scale in enumerate(("04", "08", "16")):
        gru = f"igev.update_block.gru{scale}.convz.weight"
        if level < fields["igev_num_gru_layers"] or gru in source:
            hidden_dims[level] = shape(gru)[0]
    fields["igev_hidden_dims"] = hidden_dims
    fields["igev_correlation_groups"] = shape("igev.corr_stem.conv.weight")[1]
    return ViTAStereoConfig(**fields)


def _first_block(source: dict[str, torch.Tensor]) -> str:
    """The name part of the first DINOv2 block (`0` or, in chunked checkpoints, `0.0`)."""
    for key in source:
        if match := re.match(r"^ViTAS\.VFM\.blocks\.((?:\d+\.)?\d+)\.mlp\.fc1\.weight$", key):
            return match.group(1)
    raise CheckpointConversionError("the checkpoint has no DINOv2 blocks (ViTAS.VFM.blocks.*)")


def load_converted_model(source: dict[str, torch.Tensor], config: ViTAStereoConfig | None = None) -> ViTAStereoModel:
    """
    Builds a `ViTAStereoModel` and fills it with the converted weights.

    Raises:
        CheckpointConversionError: listing source keys no rule maps, model keys left unfilled, and shape mismatches.
    """
    config = infer_config(source, config)
    model = ViTAStereoModel(config)
    converted, unmapped = convert_state_dict(source)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(converted))
    # the weights of GRU levels not in use, which the original code builds, have no place and need none
    not_built = re.compile("|".join(model._keys_to_ignore_on_load_unexpected) or "(?!)")
    converted = {key: tensor for key, tensor in converted.items() if key in expected or not not_built.search(key)}
    unexpected = sorted(set(converted) - set(expected))
    mismatched = [
        f"{key}: checkpoint {tuple(converted[key].shape)} vs model {tuple(expected[key].shape)}"
        for key in sorted(set(converted) & set(expected))
        if converted[key].shape != expected[key].shape
    ]
    problems = []
    for title, items in (
        ("source keys no rule maps", unmapped),
        ("source keys with no place in the model", unexpected),
        ("model keys the checkpoint does not fill", missing),
        ("shape mismatches", mismatched),
    ):
        if items:
            problems.append(f"{len(items)} {title}:\n  " + "\n  ".join(items))
    if problems:
        raise CheckpointConversionError("the checkpoint does not fit ViTAStereoModel:\n" + "\n".join(problems))
    model.load_state_dict({key: tensor.to(expected[key].dtype) for key, tensor in converted.items()})
    return model.eval()


def check_output_folder(output_dir: str | Path, overwrite: bool = False) -> Path:
    """
    The rule for a folder that a command writes a model into: it does not exist, or it is an empty folder, or
    `overwrite` allows writing into a non-empty one. Nothing is written.

    Raises:
        NotADirectoryError: `output_dir` is a file.
        FileExistsError: `output_dir` is a non-empty folder and `overwrite` is False.
    """
    output_dir = Path(output_dir)
    if output_dir.exists() and not output_dir.is_dir():
        raise NotADirectoryError(f"{output_dir} is a file, not a folder; give a folder to write the model into")
    if output_dir.exists() and any(output_dir.iterdir()) and not overwrite:
        raise FileExistsError(
            f"{output_dir} exists and is not empty; pass overwrite=True (--overwrite) to write into it"
        )
    return output_dir


def convert_checkpoint(
    checkpoint_path: str | Path | dict[str, torch.Tensor],
    output_dir: str | Path,
    config: ViTAStereoConfig | str | Path | None = None,
    allow_pickle: bool = False,
    overwrite: bool = False,
) -> ViTAStereoModel:
    """
    Converts a released checkpoint and saves it (safetensors) with its config and image-processor config.

    Args:
        checkpoint_path: the released checkpoint, or its tensors as [`load_source_state_dict`] returns them.
        output_dir: folder to write; must not exist or be empty unless `overwrite`.
        config: a `ViTAStereoConfig` or a path to a saved one, for the sizes shapes do not tell.
        allow_pickle: see [`load_source_state_dict`].
        overwrite: write into a non-empty `output_dir`.

    Returns:
        The converted model (eval mode).
    """
    output_dir = check_output_folder(output_dir, overwrite)
    if isinstance(config, (str, Path)):
        config = ViTAStereoConfig.from_pretrained(config)
    source = (
        checkpoint_path if isinstance(checkpoint_path, dict) else load_source_state_dict(checkpoint_path, allow_pickle)
    )
    model = load_converted_model(source, config)
    model.save_pretrained(output_dir)
    _save_image_processor(model.config, output_dir)
    reloaded = ViTAStereoModel.from_pretrained(output_dir)
    reloaded_state = reloaded.state_dict()
    for key, tensor in model.state_dict().items():
        if not torch.equal(tensor, reloaded_state[key]):
            raise RuntimeError(f"{key} changed in the save / load round trip of {output_dir}")
    logger.info("converted the checkpoint into %s", output_dir)
    return model


# The back-end parts of public GMStereo (UniMatch) and CREStereo checkpoints that ViTAS keeps: same names and shapes
# in the library. Their feature networks and attention (replaced by the ViTAS adapter) have no counterpart.
BACKEND_HEAD_KEYS = {
    "gmstereo": re.compile(r"^(feature_flow_attn|refine_proj|refine|upsampler)\."),
    "crestereo": re.compile(r"^(update_block|conv_offset_16|conv_offset_8)\."),
}


def load_backend_checkpoint(
    model: ViTAStereoModel, checkpoint_path: str | Path, allow_pickle: bool = False
) -> tuple[list[str], list[str]]:
    """
    Loads the head of a public GMStereo (UniMatch) or CREStereo (PyTorch port) checkpoint into `model.backend`.

    What maps: GMStereo's `feature_flow_attn.*`, and `refine_proj.*` + `refine.*` ("regrefine" models) or
    `upsampler.*` (the others), into a model with `gmstereo_feature_channels=128` and the same refinement choice;
    UniMatch's convex masks are for its upsampling factor, so only the 1/8 + 1/4 ("scale2", factor 4) models fit.
    CREStereo's `update_block.*` and `conv_offset_{16,8}.*`. What cannot: their feature networks (`backbone.*`,
    `fnet.*`), GMStereo's transformer and CREStereo's LoFTR attention (the ViTAS adapter replaces them), and the
    library's `feature_projections.*`, which neither has (they keep their initialisation).

    Args:
        model: a model with `config.backend` "gmstereo" or "crestereo".
        checkpoint_path: a `torch.save` or `.safetensors` file (UniMatch's `{"model": ...}` layout too).
        allow_pickle: see [`load_source_state_dict`].

    Returns:
        The source keys left out (feature network, attention) and the back-end keys left at their values.
    """
    backend = model.config.backend
    if backend not in BACKEND_HEAD_KEYS:
        raise CheckpointConversionError(f"no public head checkpoint layout is known for the {backend!r} back end")
    source = load_source_state_dict(checkpoint_path, allow_pickle)
    head = {key: tensor for key, tensor in source.items() if BACKEND_HEAD_KEYS[backend].match(key)}
    if not head:
        raise CheckpointConversionError(f"{checkpoint_path} holds no {backend} head parameters")
    target = model.backend.state_dict()
    problems = [key for key in head if key not in target] + [
        f"{key} {tuple(tensor.shape)} vs {tuple(target[key].shape)}"
        for key, tensor in head.items()
        if key in target and tensor.shape != target[key].shape
    ]
    if problems:
        raise CheckpointConversionError(
            f"{checkpoint_path} does not fit this {backend} back end (check its sizes): " + ", ".join(problems)
        )
    model.backend.load_state_dict(head, strict=False)
    left_out = sorted(key for key in source if key not in head)
    kept = sorted(key for key in target if key not in head)
    logger.info("loaded %d %s head tensors from %s", len(head), backend, checkpoint_path)
    return left_out, kept


def _save_image_processor(config: ViTAStereoConfig, output_dir: Path) -> None:
    """Writes `preprocessor_config.json` beside the weights, padding to the model's multiple."""
    ViTAStereoImageProcessor.for_model(config).save_pretrained(output_dir)


__all__ = [
    "ALIASED_SOURCE_KEYS",
    "BACKEND_HEAD_KEYS",
    "PREFIXES",
    "UNUSED_SOURCE_KEYS",
    "ZIP_MAGIC",
    "CheckpointConversionError",
    "check_output_folder",
    "convert_checkpoint",
    "convert_state_dict",
    "infer_config",
    "load_backend_checkpoint",
    "load_converted_model",
    "load_source_state_dict",
    "rename_key",
]
