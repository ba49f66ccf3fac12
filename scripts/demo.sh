#!/usr/bin/env bash
# The main job: install, convert a checkpoint in the released ViTAS layout, and predict the disparity of a pair.
#
#   bash scripts/demo.sh                                   # the official-layout parity checkpoint (tiny, random
#                                                          # weights), on the Middlebury crop in tests/fixtures
#   CHECKPOINT=ViTAS_IGEV.ckpt LEFT=l.png RIGHT=r.png bash scripts/demo.sh
#                                                          # your released checkpoint (trusted: unpickled) and pair
# Outputs land in ${OUT:-demo_output}/: the converted model and the predictions (colour PNG, 16-bit PNG, PFM).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh
out=${OUT:-demo_output}
left=${LEFT:-tests/fixtures/vitas_igev_tiny/left.png}
right=${RIGHT:-tests/fixtures/vitas_igev_tiny/right.png}
mkdir -p "$out"
if [ -n "${CHECKPOINT:-}" ]; then
    convert_args=(--checkpoint "$CHECKPOINT" --allow-pickle)
else
    .venv/bin/python -m scripts.write_fixture_checkpoint "$out/fixture"
    convert_args=(--checkpoint "$out/fixture/vitas_igev_tiny.ckpt" --config "$out/fixture/config")
fi
.venv/bin/vitas-hf convert "${convert_args[@]}" --output "$out/model" --overwrite
.venv/bin/vitas-hf predict --model "$out/model" --left "$left" --right "$right" --output "$out/predictions" --overwrite
ls -l "$out/predictions"
