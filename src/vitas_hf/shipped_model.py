"""Where the model that ships with vitas-hf is: the default of `vitas-hf predict --model`."""

from __future__ import annotations

from pathlib import Path

SHIPPED_MODEL_NAME = "vitastereo-small-synthetic"


def shipped_model_path() -> Path:
    """
    The folder of the model that ships with vitas-hf: `vitas_hf/models/<name>` in an installed wheel (package data),
    else `models/<name>` of the source checkout this package runs from.
    """
    package = Path(__file__).resolve().parent
    installed = package / "models" / SHIPPED_MODEL_NAME
    return installed if installed.is_dir() else package.parents[1] / "models" / SHIPPED_MODEL_NAME


SHIPPED_MODEL = shipped_model_path()
"""The shipped model's folder (see [`shipped_model_path`])."""

__all__ = ["SHIPPED_MODEL", "SHIPPED_MODEL_NAME", "shipped_model_path"]
