"""The converter: checkpoint layouts it reads, what it infers, and the errors it gives."""

from __future__ import annotations

import argparse
import json
import re

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from tests.helpers import fixture_config, official_fixture, random_pair, tiny_model, write_lightning_checkpoint
from vitas_hf import ViTAStereoConfig, ViTAStereoModel
from vitas_hf.cli import main as cli_main
from vitas_hf.conversion import (
    CheckpointConversionError,
    convert_checkpoint,
    infer_config,
    load_converted_model,
    load_source_state_dict,
)


@pytest.fixture(scope="module")
def official():
    manifest, state_dict = official_fixture()
    return fixture_config(manifest), state_dict


@pytest.fixture(scope="module")
def reference_state(official):
    config, state_dict = official
    return load_converted_model(state_dict, config).state_dict()


def assert_same_weights(model: ViTAStereoModel, reference: dict[str, torch.Tensor]) -> None:
    state = model.state_dict()
    assert state.keys() == reference.keys()
    for key, tensor in reference.items():
        assert torch.equal(state[key], tensor), key


def chunked(state_dict: dict[str, torch.Tensor], chunk_size: int = 2) -> dict[str, torch.Tensor]:
    """The same weights with DINOv2's block chunking (`blocks.{chunk}.{i}`)."""

    def rename(key: str) -> str:
        match = re.match(r"ViTAS\.VFM\.blocks\.(\d+)\.(.*)", key)
        if not match:
            return key
        index = int(match.group(1))
        return f"ViTAS.VFM.blocks.{index // chunk_size}.{index}.{match.group(2)}"

    return {rename(key): value for key, value in state_dict.items()}


@pytest.mark.parametrize(
    ("layout", "suffix"),
    [("lightning", ".ckpt"), ("bare", ".pth"), ("module", ".pth"), ("chunked", ".pth"), ("bare", ".safetensors")],
)
def test_checkpoint_layouts_convert_to_the_same_weights(official, reference_state, tmp_path, layout, suffix):
    config, state_dict = official
    if layout == "lightning":
        content = {"state_dict": {f"model.{k}": v for k, v in state_dict.items()}, "epoch": 3}
    elif layout == "module":
        content = {f"module.{k}": v for k, v in state_dict.items()}
    elif layout == "chunked":
        content = chunked(state_dict)
    else:
        content = dict(state_dict)
    path = tmp_path / f"checkpoint{suffix}"
    if suffix == ".safetensors":
        save_file({k: v.contiguous() for k, v in content.items()}, path)
    else:
        torch.save(content, path)
    model = load_converted_model(load_source_state_dict(path), config)
    assert_same_weights(model, reference_state)


def test_sizes_are_inferred_from_shapes(official):
    config, state_dict = official
    inferred = infer_config(state_dict)  # no base config: hooks at the depth's quarter points
    assert inferred.backbone_config.hidden_size == 64 and inferred.backbone_config.num_hidden_layers == 4
    assert inferred.hooked_layers == [1, 2, 3, 4]
    assert inferred.sdm_channels == [48, 64, 192, 160] and inferred.sdm_hidden_channels == [32, 32, 32]
    assert inferred.pafm_num_heads == 8 and inferred.cam_num_layers == 2 and inferred.cam_ffn_expansion == 2
    assert inferred.igev_hidden_dims == [128, 128, 128] and inferred.igev_correlation_groups == 8
    # what shapes cannot tell comes from the given config
    assert infer_config(state_dict, config).backbone_config.num_attention_heads == 2


def test_unused_source_key_is_an_error_that_names_it(official):
    config, state_dict = official
    with pytest.raises(CheckpointConversionError, match="source keys no rule maps:\n  ViTAS.extra.weight"):
        load_converted_model({**state_dict, "ViTAS.extra.weight": torch.zeros(2)}, config)


def test_unfilled_model_key_is_an_error_that_names_it(official):
    config, state_dict = official
    partial = {k: v for k, v in state_dict.items() if k != "igev.classifier.weight"}
    with pytest.raises(
        CheckpointConversionError, match="model keys the checkpoint does not fill:\n  backend.classifier"
    ):
        load_converted_model(partial, config)


def test_shape_mismatch_is_an_error(official):
    config, state_dict = official
    broken = dict(state_dict, **{"igev.desc.bias": torch.zeros(5)})
    with pytest.raises(CheckpointConversionError, match=r"backend.desc.bias: checkpoint \(5,\) vs model \(96,\)"):
        load_converted_model(broken, config)


def test_not_a_vitastereo_checkpoint(tmp_path):
    path = tmp_path / "other.pth"
    torch.save({"encoder.weight": torch.zeros(3)}, path)
    with pytest.raises(CheckpointConversionError, match="has no ViTAS.VFM.pos_embed"):
        load_converted_model(load_source_state_dict(path))


def test_pickled_objects_need_the_explicit_opt_in(official, reference_state, tmp_path, capsys):
    config, state_dict = official
    path = tmp_path / "lightning.ckpt"
    torch.save({"state_dict": state_dict, "hyper_parameters": argparse.Namespace(lr=1e-4)}, path)
    with pytest.raises(CheckpointConversionError, match="--allow-pickle"):
        load_source_state_dict(path)
    assert cli_main(["convert", "--checkpoint", str(path), "--output", str(tmp_path / "out")]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "\x1b" not in error, repr(error)  # torch's message has bold ANSI codes
    assert error.rstrip().endswith("Details: Unsupported global: GLOBAL argparse.Namespace")
    assert_same_weights(load_converted_model(load_source_state_dict(path, allow_pickle=True), config), reference_state)


@pytest.mark.parametrize("allow_pickle", [False, True], ids=["default", "allow_pickle"])
def test_a_legacy_pickle_cut_short_is_said_to_be_truncated(official, tmp_path, allow_pickle):
    """A legacy (non-zip) torch.save file that ends inside its pickles, wherever: truncated, not unsafe, whatever
    the weights-only unpickler stumbles on (a half-read global name, a missing opcode argument)."""
    _, state_dict = official
    whole = tmp_path / "legacy.pth"
    torch.save(state_dict, whole, _use_new_zipfile_serialization=False)
    data = whole.read_bytes()
    path = tmp_path / "cut.pth"
    for size in [*range(1, 4000, 23), 300]:
        path.write_bytes(data[:size])
        with pytest.raises(CheckpointConversionError) as refused:
            load_source_state_dict(path, allow_pickle=allow_pickle)
        message = str(refused.value)
        assert "is truncated" in message and "--allow-pickle" not in message, (size, message)


def test_corrupt_and_missing_files(tmp_path):
    corrupt = tmp_path / "corrupt.ckpt"
    corrupt.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointConversionError, match="corrupt.ckpt"):
        load_source_state_dict(corrupt)
    with pytest.raises(FileNotFoundError, match="missing.ckpt"):
        load_source_state_dict(tmp_path / "missing.ckpt")


@pytest.mark.parametrize("allow_pickle", [False, True], ids=["default", "allow_pickle"])
@pytest.mark.parametrize(
    ("content", "message"),
    [
        (np.random.default_rng(1).bytes(3000), "is not a checkpoint: neither a torch.save file"),
        (b"\x80\x02" + np.random.default_rng(1).bytes(3000), "is not a readable PyTorch checkpoint"),
        (b"PK\x03\x04" + np.random.default_rng(1).bytes(3000), "is a truncated or damaged zip archive"),
        (b"", r"is empty \(0 bytes\): not a checkpoint"),
    ],
    ids=["random_bytes", "random_bytes_after_a_pickle_opcode", "a_zip_archive_cut_short", "empty"],
)
def test_cli_says_a_file_is_not_a_checkpoint(tmp_path, capsys, content, message, allow_pickle):
    path = tmp_path / "weights.ckpt"
    path.write_bytes(content)
    args = ["convert", "--checkpoint", str(path), "--output", str(tmp_path / "out")]
    assert cli_main(args + ["--allow-pickle"] * allow_pickle) == 2
    error = capsys.readouterr().err
    assert error.startswith("vitas-hf convert: error: ") and error.count("\n") == 1, error
    assert re.search(message, error) and "--allow-pickle" not in error


def test_cli_convert_writes_a_loadable_folder_and_never_overwrites(official, reference_state, tmp_path):
    config, state_dict = official
    checkpoint = tmp_path / "vitas.ckpt"
    write_lightning_checkpoint(state_dict, checkpoint)
    config.save_pretrained(tmp_path / "config")
    output = tmp_path / "converted"
    args = ["convert", "--checkpoint", str(checkpoint), "--output", str(output), "--config", str(tmp_path / "config")]
    assert cli_main(args) == 0
    assert_same_weights(ViTAStereoModel.from_pretrained(output), reference_state)
    assert json.loads((output / "preprocessor_config.json").read_text())["pad_multiple"] == config.padding_multiple

    keep = tmp_path / "occupied"
    keep.mkdir()
    (keep / "notes.txt").write_text("mine")
    assert cli_main(["convert", "--checkpoint", str(checkpoint), "--output", str(keep)]) == 2
    assert (keep / "notes.txt").read_text() == "mine" and len(list(keep.iterdir())) == 1


def test_cli_convert_refuses_an_output_that_is_a_file_in_one_line(official, tmp_path, capsys):
    checkpoint = tmp_path / "vitas.pth"
    torch.save(official[1], checkpoint)
    mine = tmp_path / "notes.txt"
    mine.write_text("mine")
    assert cli_main(["convert", "--checkpoint", str(checkpoint), "--output", str(mine)]) == 2
    error = capsys.readouterr().err.strip()
    assert error == f"vitas-hf convert: error: {mine} is a file, not a folder; give a folder to write the model into"
    assert mine.read_text() == "mine"


def test_convert_checkpoint_accepts_a_config_object(official, reference_state, tmp_path):
    config, state_dict = official
    checkpoint = tmp_path / "vitas.pth"
    torch.save(state_dict, checkpoint)
    model = convert_checkpoint(checkpoint, tmp_path / "out", config=ViTAStereoConfig(**config.to_dict()))
    assert_same_weights(model, reference_state)


# Our names -> the released code's names: the converter's mapping run backwards, to write official-layout checkpoints
# of any size from a random-init model.
_TO_OFFICIAL = [
    (r"^backbone\.embeddings\.cls_token$", "ViTAS.VFM.cls_token"),
    (r"^backbone\.embeddings\.mask_token$", "ViTAS.VFM.mask_token"),
    (r"^backbone\.embeddings\.position_embeddings$", "ViTAS.VFM.pos_embed"),
    (r"^backbone\.embeddings\.patch_embeddings\.projection\.", "ViTAS.VFM.patch_embed.proj."),
    (r"^backbone\.encoder\.layer\.(\d+)\.attention\.o_proj\.", r"ViTAS.VFM.blocks.\1.attn.proj."),
    (r"^backbone\.encoder\.layer\.(\d+)\.layer_scale(\d)\.lambda1$", r"ViTAS.VFM.blocks.\1.ls\2.gamma"),
    (r"^backbone\.encoder\.layer\.(\d+)\.", r"ViTAS.VFM.blocks.\1."),
    (r"^backbone\.layernorm\.", "ViTAS.VFM.norm."),
    (r"^adapter\.sdm\.branches\.", "ViTAS.preprocess."),
    (r"^adapter\.cam\.(\d+)\.layers\.(\d+)\.self_attention\.norm\.", r"ViTAS.CA.\1.layers.\2.self_attn.norm1."),
    (r"^adapter\.cam\.(\d+)\.layers\.(\d+)\.cross_attention\.norm\.", r"ViTAS.CA.\1.layers.\2.cross_attn_ffn.norm1."),
    (r"^adapter\.cam\.(\d+)\.layers\.(\d+)\.self_attention\.", r"ViTAS.CA.\1.layers.\2.self_attn."),
    (r"^adapter\.cam\.(\d+)\.layers\.(\d+)\.cross_attention\.", r"ViTAS.CA.\1.layers.\2.cross_attn_ffn."),
    (r"^adapter\.cam\.(\d+)\.layers\.(\d+)\.ffn_norm\.", r"ViTAS.CA.\1.layers.\2.cross_attn_ffn.norm2."),
    (r"^adapter\.cam\.(\d+)\.layers\.(\d+)\.ffn\.", r"ViTAS.CA.\1.layers.\2.cross_attn_ffn.mlp."),
    (r"^adapter\.pafm\.(\d+)\.dane\.spatial_norm\.", r"ViTAS.fuse_blocks.SWCA.\1.DANE.fc_spatial.0."),
    (r"^adapter\.pafm\.(\d+)\.dane\.spatial_proj\.", r"ViTAS.fuse_blocks.SWCA.\1.DANE.fc_spatial.1."),
    (r"^adapter\.pafm\.(\d+)\.dane\.channel_mlp\.", r"ViTAS.fuse_blocks.SWCA.\1.DANE.fc_channel."),
    (r"^adapter\.pafm\.(\d+)\.query_value\.", r"ViTAS.fuse_blocks.SWCA.\1.projqv."),
    (r"^adapter\.pafm\.(\d+)\.(query|key|value)\.", lambda m: f"ViTAS.fuse_blocks.SWCA.{m[1]}.proj{m[2][0]}."),
    (r"^adapter\.pafm\.", "ViTAS.fuse_blocks.SWCA."),
    (r"^backend\.(.*)\.norm\.(\w+)$", r"igev.\1.bn.\2"),
    (r"^backend\.", "igev."),
]


def to_official_layout(state_dict: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A state dict in the released layout: fused qkv, the released names, the aliased and unused IGEV entries."""
    official = {}
    for key, tensor in state_dict.items():
        if match := re.match(r"^backbone\.encoder\.layer\.(\d+)\.attention\.q_proj\.(\w+)$", key):
            layer, kind = match.groups()
            parts = [state_dict[f"backbone.encoder.layer.{layer}.attention.{n}_proj.{kind}"] for n in "qkv"]
            official[f"ViTAS.VFM.blocks.{layer}.attn.qkv.{kind}"] = torch.cat(parts)
            continue
        if re.match(r"^backbone\.encoder\.layer\.\d+\.attention\.[kv]_proj\.", key):
            continue
        for pattern, replacement in _TO_OFFICIAL:
            if re.match(pattern, key):
                name = re.sub(pattern, replacement, key)
                name = re.sub(
                    r"_attn(_ffn)?\.(query|key|value)\.", lambda m: f"_attn{m[1] or ''}.{m[2][0]}_proj.", name
                )
                official[name] = tensor
                break
        else:
            raise AssertionError(f"no inverse rule for {key}")
        if match := re.match(r"^(igev\.cnet\..*)\.downsample\.1\.(\w+)$", name):
            official[f"{match[1]}.norm3.{match[2]}"] = tensor
    for kind, value in (("weight", 1.0), ("bias", 0.0), ("running_mean", 0.0), ("running_var", 1.0)):
        official[f"igev.cost_agg.conv1_up.bn.{kind}"] = torch.full((8,), value)
    official["igev.cost_agg.conv1_up.bn.num_batches_tracked"] = torch.tensor(0)
    return official


def test_official_fixture_layout_is_reproduced_by_the_inverse_mapping(official, reference_state):
    _, state_dict = official
    assert set(to_official_layout(reference_state)) == set(state_dict)


@pytest.mark.parametrize(
    "overrides",
    [
        dict(
            backbone={"hidden_size": 48, "num_hidden_layers": 6, "num_attention_heads": 3, "out_indices": [2, 4, 5, 6]}
        ),
        dict(
            sdm_channels=[24, 32, 48, 40],
            sdm_hidden_channels=[8, 12, 20],
            cam_num_layers=3,
            cam_ffn_expansion=3,
            pafm_num_heads=2,
            igev_hidden_dims=[32, 48, 64],
            igev_num_gru_layers=2,
            igev_correlation_groups=4,
        ),
    ],
)
def test_other_sizes_convert_exactly(overrides, tmp_path):
    """Official-layout checkpoints of other widths, depths, hooks and back-end sizes convert to identical models."""
    model = tiny_model(seed=3, **overrides)
    checkpoint = tmp_path / "other.ckpt"
    write_lightning_checkpoint(to_official_layout(model.state_dict()), checkpoint)
    model.config.save_pretrained(tmp_path / "config")
    converted = convert_checkpoint(checkpoint, tmp_path / "converted", config=tmp_path / "config")
    assert_same_weights(converted, model.state_dict())
    left, right = random_pair(height=64, width=192)
    with torch.no_grad():
        expected = model(left, right, num_iterations=2).predicted_disparity
        assert torch.equal(converted(left, right, num_iterations=2).predicted_disparity, expected)
    inferred = infer_config(load_source_state_dict(checkpoint))
    for field in (
        "sdm_channels",
        "sdm_hidden_channels",
        "cam_num_layers",
        "cam_ffn_expansion",
        "pafm_num_heads",
        "igev_num_gru_layers",
        "igev_correlation_groups",
    ):
        assert getattr(inferred, field) == getattr(model.config, field), field
    levels = model.config.igev_num_gru_layers  # a level not in use has no weights to read its width from
    assert inferred.igev_hidden_dims[:levels] == model.config.igev_hidden_dims[:levels]
    assert inferred.backbone_config.hidden_size == model.config.backbone_config.hidden_size
    assert inferred.backbone_config.num_hidden_layers == model.config.backbone_config.num_hidden_layers


def test_the_weights_of_gru_levels_not_in_use_are_left_out(tmp_path):
    """The original IGEV-Stereo builds the 1/16 level whatever its `n_gru_layers`, so a 2-level checkpoint holds its
    context stage, heads and GRU, which the 2-level model does not build: they convert to nothing, and the model to
    the same one."""
    model = tiny_model(seed=3, igev_num_gru_layers=2)
    unused_level = {
        key: tensor
        for key, tensor in tiny_model(seed=4).state_dict().items()
        if re.match(r"backend\.(cnet\.layer5|cnet\.outputs16|update_block\.gru16)\.", key)
    }
    assert unused_level and not set(unused_level) & set(model.state_dict())
    checkpoint = tmp_path / "two-levels.ckpt"
    write_lightning_checkpoint(to_official_layout({**model.state_dict(), **unused_level}), checkpoint)
    model.config.save_pretrained(tmp_path / "config")
    converted = convert_checkpoint(checkpoint, tmp_path / "converted", config=tmp_path / "config")
    assert_same_weights(converted, model.state_dict())
    assert infer_config(load_source_state_dict(checkpoint)).igev_num_gru_layers == 2


def test_cli_reports_a_missing_config_without_a_traceback(official, tmp_path, capsys):
    _, state_dict = official
    checkpoint = tmp_path / "vitas.pth"
    torch.save(state_dict, checkpoint)
    args = ["convert", "--checkpoint", str(checkpoint), "--output", str(tmp_path / "out")]
    assert cli_main([*args, "--config", str(tmp_path / "no-such-config")]) == 2
    error = capsys.readouterr().err
    assert "no-such-config" in error and "Traceback" not in error
    assert not (tmp_path / "out").exists()
