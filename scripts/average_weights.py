#!/usr/bin/env python
r"""
Averages the weights of ViTAStereo checkpoints of one architecture and lineage ([`vitas_hf.averaging.average_weights`]):
a model soup of fine-tuned runs, or the interpolation between a model and its fine-tuned successor. Writes a
`save_pretrained` folder with the first model's config and the image processor, ready for `scripts/package_model.py`.

    python scripts/average_weights.py --model models/vitastereo-small-synthetic outputs/run/final --weights 0.5 0.5 \
        --output outputs/soup

`--output` must not exist or be empty, unless `--overwrite` (as for `vitas-hf convert`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vitas_hf import ViTAStereoImageProcessor
from vitas_hf.averaging import average_weights, check_weights
from vitas_hf.conversion import check_output_folder


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", nargs="+", required=True, help="model folders (save_pretrained output)")
    parser.add_argument("--weights", nargs="+", type=float, help="one weight per model, summing to 1 (default: equal)")
    parser.add_argument("--output", required=True, help="the averaged model's folder")
    parser.add_argument("--overwrite", action="store_true", help="write into a non-empty --output")
    args = parser.parse_args(argv)

    try:
        output = check_output_folder(args.output, args.overwrite)
    except OSError as error:
        print(f"error: --output {error}", file=sys.stderr)
        return 2
    missing = [model for model in args.model if not (Path(model) / "config.json").is_file()]
    if missing:
        print(f"error: not a model folder (no config.json): {', '.join(missing)}", file=sys.stderr)
        return 2
    try:
        weights = check_weights(args.weights, len(args.model))
        averaged = average_weights(args.model, weights)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    averaged.save_pretrained(output)
    ViTAStereoImageProcessor.for_model(averaged.config).save_pretrained(output)
    terms = " + ".join(f"{weight:g} x {model}" for weight, model in zip(weights, args.model, strict=True))
    print(f"wrote {output}: {terms}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
