"""The `vitas-hf` command line: `vitas-hf convert ...`, `vitas-hf predict ...`, `vitas-hf rectify ...` and
`vitas-hf export ...`."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence


def build_parser() -> argparse.ArgumentParser:
    """The `vitas-hf` parser with one sub-command per task."""
    from . import conversion, export, predict, rectify

    parser = argparse.ArgumentParser(prog="vitas-hf", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    for name, module in (("convert", conversion), ("predict", predict), ("rectify", rectify), ("export", export)):
        sub = commands.add_parser(name, help=module.__doc__.strip().splitlines()[0], description=module.__doc__)
        module.add_arguments(sub)
        sub.set_defaults(run=module.main)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `vitas-hf` console script; returns the process exit code."""
    args = build_parser().parse_args(argv)
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
