"""Writes the parity fixture's official-layout weights as a Lightning-style checkpoint, with its config.

    python -m scripts.write_fixture_checkpoint OUTPUT_DIR

gives OUTPUT_DIR/vitas_igev_tiny.ckpt (keys `model.ViTAS.*`, `model.igev.*` under `state_dict`, as released) and
OUTPUT_DIR/config/ (the sizes the checkpoint's shapes do not tell), ready for `vitas-hf convert`.
"""

from __future__ import annotations

import sys
from pathlib import Path

from tests.helpers import fixture_config, official_fixture, write_lightning_checkpoint


def main(output_dir: Path) -> None:
    manifest, state_dict = official_fixture()
    output_dir.mkdir(parents=True, exist_ok=True)
    write_lightning_checkpoint(state_dict, output_dir / "vitas_igev_tiny.ckpt")
    fixture_config(manifest).save_pretrained(output_dir / "config")
    print(f"wrote {output_dir / 'vitas_igev_tiny.ckpt'} ({len(state_dict)} tensors) and its config")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(Path(sys.argv[1]))
