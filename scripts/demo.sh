#!/usr/bin/env bash
# The main job: install, then predict the disparity of the Middlebury 2014 Motorcycle pair (741 x 500, shipped in
# examples/data/motorcycle) with the model that ships in models/, offline, and judge it against the ground truth.
#
#   bash scripts/demo.sh                                  # the shipped model on Motorcycle
#   LEFT=l.png RIGHT=r.png bash scripts/demo.sh           # your pair (GROUND_TRUTH=disp.pfm adds the comparison)
#   CHECKPOINT=ViTAS_IGEV.ckpt bash scripts/demo.sh       # convert a released checkpoint (trusted: unpickled) first
#
# Outputs land in ${OUT:-demo_output}/predictions/: <name>_color.png (colourised disparity), <name>_disp.png
# (KITTI 16-bit), <name>_disp.pfm, and with ground truth <name>_comparison.png (left view, ground truth,
# prediction, error map) with the scores printed.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh
out=${OUT:-demo_output}
model=models/vitastereo-small-synthetic
if [ -n "${CHECKPOINT:-}" ]; then
    .venv/bin/vitas-hf convert --checkpoint "$CHECKPOINT" --allow-pickle --output "$out/model" --overwrite
    model=$out/model
fi
if [ -n "${LEFT:-}" ]; then
    left=$LEFT right=${RIGHT:?RIGHT is needed with LEFT} truth=${GROUND_TRUTH:-}
    name=$(basename "${left%.*}")
else
    left=examples/data/motorcycle/im0.png right=examples/data/motorcycle/im1.png
    truth=examples/data/motorcycle/disp0GT.pfm name=im0
fi
.venv/bin/vitas-hf predict --model "$model" --left "$left" --right "$right" --output "$out/predictions" --overwrite
if [ -n "$truth" ]; then
    .venv/bin/python examples/compare_with_ground_truth.py --left "$left" --ground-truth "$truth" \
        --prediction "$out/predictions/${name}_disp.pfm" --output "$out/predictions/${name}_comparison.png"
fi
ls -l "$out/predictions"
