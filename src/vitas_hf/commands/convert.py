"""Convert a released ViTAStereo checkpoint (CwLiuzzZ/ViTAS layout) into a vitas-hf model folder.

The folder holds `config.json`, `model.safetensors` and `preprocessor_config.json`: what
`ViTAStereoModel.from_pretrained` and `ViTAStereoImageProcessor.from_pretrained` load. The checkpoint layouts and
the mapping are in [`~vitas_hf.conversion`].
"""

from __future__ import annotations

import argparse

from ..configuration_vitastereo import ViTAStereoConfig
from ..conversion import check_output_folder, convert_checkpoint, load_source_state_dict
from .arguments import log_progress, refused_input


def convert_command_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Adds `vitas-hf convert` and its flags to `subparsers`."""
    parser = subparsers.add_parser("convert", help=__doc__.splitlines()[0], description=__doc__)
    parser.add_argument("--checkpoint", required=True, help="released checkpoint (.ckpt, .pth or .safetensors)")
    parser.add_argument("--output", required=True, help="folder to write the converted model into")
    parser.add_argument(
        "--config", help="a saved ViTAStereoConfig (folder or config.json) for sizes shapes do not tell"
    )
    parser.add_argument(
        "--allow-pickle",
        action="store_true",
        help="unpickle Python objects in the checkpoint (Lightning hyper-parameters); only for files you trust",
    )
    parser.add_argument("--overwrite", action="store_true", help="write into a non-empty output folder")
    parser.set_defaults(run=convert_command)
    return parser


def convert_command(args: argparse.Namespace) -> int:
    """
    Runs `vitas-hf convert`; returns 0 when the model was written.

    Raises:
        UsageError, InputError: the checkpoint, the config or the output folder was refused; nothing was written
            (`vitas-hf` exits 2).
    """
    log_progress()
    with refused_input():  # the user's files: the output folder, the config, the checkpoint
        check_output_folder(args.output, args.overwrite)
        config = None if args.config is None else ViTAStereoConfig.from_pretrained(args.config)
        source = load_source_state_dict(args.checkpoint, args.allow_pickle)
    model = convert_checkpoint(source, args.output, config, args.allow_pickle, args.overwrite)
    count = sum(p.numel() for p in model.parameters())
    print(f"wrote {args.output}: ViTAStereoModel with {count:,} parameters")
    return 0


__all__ = ["convert_command", "convert_command_parser"]
