"""Shared helpers for the test suite, the one place each is written: tiny random-init models and inputs (here), tiny
datasets on disk (`tests.helpers.dataset_writers`), training batches and the script launcher (`tests.helpers.training`)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import torch

from vitas_hf import ViTAStereoConfig, ViTAStereoModel

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"


def tiny_config(**overrides) -> ViTAStereoConfig:
    """A ViTAStereo config small enough for CPU tests (a 4-block, 32-wide DINOv2 and a narrow back end)."""
    backbone = dict(
        model_type="dinov2",
        hidden_size=32,
        num_hidden_layers=4,
        num_attention_heads=2,
        patch_size=14,
        image_size=56,
        out_indices=[1, 2, 3, 4],
        apply_layernorm=True,
        reshape_hidden_states=True,
    )
    backbone.update(overrides.pop("backbone", {}))
    kwargs = dict(
        backbone_config=backbone,
        sdm_channels=[16, 16, 32, 32],
        pafm_num_heads=4,
        max_disparity=64,
        igev_hidden_dims=[32, 32, 32],
        train_iterations=3,
        eval_iterations=2,
        num_trainable_backbone_layers=1,
    )
    kwargs.update(overrides)
    return ViTAStereoConfig(**kwargs)


def tiny_model(seed: int = 0, **overrides) -> ViTAStereoModel:
    """A random-init tiny model in eval mode, the same weights for the same seed."""
    torch.manual_seed(seed)
    return ViTAStereoModel(tiny_config(**overrides)).eval()


BACKEND_SIZES = {"gmstereo": {"gmstereo_feature_channels": 32}}
"""Tiny sizes beyond `tiny_config`'s, per back end (none needed for the others)."""


def tiny_backend_model(backend: str, **overrides) -> ViTAStereoModel:
    """[`tiny_model`] with `backend` and its tiny sizes."""
    return tiny_model(backend=backend, **{**BACKEND_SIZES.get(backend, {}), **overrides})


def random_pair(batch_size: int = 1, height: int = 64, width: int = 128, seed: int = 0):
    """A normalised-looking random stereo pair of shape (B, 3, H, W) each."""
    generator = torch.Generator().manual_seed(seed)
    left = torch.randn(batch_size, 3, height, width, generator=generator)
    right = torch.roll(left, shifts=-3, dims=-1) + 0.05 * torch.randn(left.shape, generator=generator)
    return left, right


def relative_error(actual: torch.Tensor, expected: torch.Tensor) -> float:
    """`|actual - expected| / |expected|` in the Frobenius norm, as the parity tests compare gradients."""
    return ((actual - expected).norm() / expected.norm().clamp(min=1e-12)).item()


def official_fixture() -> tuple[dict, dict[str, torch.Tensor]]:
    """The parity fixture's manifest and its official-layout state dict, rebuilt by `fixtures/weights.py`."""
    manifest = json.loads((FIXTURES / "vitas_igev_tiny" / "manifest.json").read_text())
    return manifest, _fixture_weights().state_dict_from_manifest(manifest["state_dict"])


def load_script(path: Path, name: str | None = None):
    """A Python file that is not in a package (an example, a benchmark, a fixture recipe), imported as a module."""
    spec = importlib.util.spec_from_file_location(name or path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _fixture_weights():
    """The fixtures' weight recipe, `fixtures/weights.py`, as a module."""
    return load_script(FIXTURES / "weights.py", "parity_weights")


def recipe_weights(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    """The fixtures' deterministic weights (`fixtures/weights.py`) for every entry of `module`'s state dict."""
    tensor_for = _fixture_weights().tensor_for
    return {key: tensor_for(key, list(value.shape), str(value.dtype)) for key, value in module.state_dict().items()}


def write_lightning_checkpoint(state_dict: dict[str, torch.Tensor], path: Path) -> Path:
    """Saves official-layout weights as the released Lightning checkpoint does: under `state_dict`, keys `model.*`."""
    torch.save({"state_dict": {f"model.{key}": value for key, value in state_dict.items()}}, path)
    return path


def fixture_config(manifest: dict) -> ViTAStereoConfig:
    """The sizes the fixture's manifest records, as a ViTAStereoConfig (hooks 0-based there, 1-based here)."""
    backbone, adapter, igev = manifest["backbone"], manifest["adapter"], manifest["igev"]
    return ViTAStereoConfig(
        backbone_config=dict(
            model_type="dinov2",
            hidden_size=backbone["embed_dim"],
            num_hidden_layers=backbone["depth"],
            num_attention_heads=backbone["num_heads"],
            patch_size=backbone["patch_size"],
            image_size=backbone["img_size"],
            mlp_ratio=backbone["mlp_ratio"],
            out_indices=[index + 1 for index in backbone["hooks_0_based_block_indices"]],
            apply_layernorm=True,
            reshape_hidden_states=True,
        ),
        sdm_hidden_channels=[adapter["sdm_mid_channels"]] * 3,
        sdm_channels=adapter["out_channels"],
        cam_num_splits=adapter["attn_splits"],
        cam_num_layers=adapter["cam_layers"],
        pafm_num_heads=adapter["pafm_heads"],
        max_disparity=igev["max_disp"],
        igev_hidden_dims=igev["hidden_dims"],
        igev_correlation_levels=igev["corr_levels"],
        igev_correlation_radius=igev["corr_radius"],
        igev_num_gru_layers=igev["n_gru_layers"],
    )
