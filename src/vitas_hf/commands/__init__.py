"""The `vitas-hf` command line: `vitas-hf convert ...`, `vitas-hf predict ...`, `vitas-hf rectify ...` and
`vitas-hf export ...`.

Exit codes, alike for every command: 0 when it did what was asked; 2 when it refused its arguments or inputs before
running (argparse's refusals, and the usage and input errors of `vitas_hf.errors`, printed as one line `vitas-hf
<command>: error: ...`); 1 when it ran and some of the work failed (a pair that could not be read, an export that
failed its check), and on any other error, with its traceback.
"""

from __future__ import annotations

import contextlib
import sys
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

from tqdm import tqdm

from ..errors import REFUSALS, InputWarning, one_line, refusal_exit_code
from .arguments import ArgumentParser
from .convert import convert_command_parser
from .export import export_command_parser
from .predict import predict_command_parser
from .rectify import rectify_command_parser

COMMANDS = (convert_command_parser, predict_command_parser, rectify_command_parser, export_command_parser)
"""Each command's `<name>_command_parser(subparsers)`, which adds it with its flags and its `<name>_command`."""


def build_parser() -> ArgumentParser:
    """The `vitas-hf` parser with one sub-command per task."""
    parser = ArgumentParser(prog="vitas-hf", description=__doc__)
    subparsers = parser.add_subparsers(dest="command", required=True)
    for command_parser in COMMANDS:
        sub = command_parser(subparsers)
        sub.set_defaults(prog=sub.prog)
    return parser


@contextlib.contextmanager
def input_warnings_as_lines() -> Iterator[None]:
    """Within it, an [`~vitas_hf.errors.InputWarning`] prints as one line `warning: ...` (above any progress bar);
    every other warning as Python shows it."""
    show_default = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None) -> None:
        if issubclass(category, InputWarning):
            tqdm.write(f"warning: {one_line(message)}", file=sys.stderr)
        else:
            show_default(message, category, filename, lineno, file, line)

    with warnings.catch_warnings():
        warnings.showwarning = show
        yield


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `vitas-hf` console script; returns the process exit code (see the module docstring)."""
    prog = "vitas-hf"
    try:
        args = build_parser().parse_args(argv)
        prog = args.prog
        with input_warnings_as_lines():
            return args.run(args)
    except tuple(REFUSALS) as error:  # a refusal: one line; any other exception is a bug and keeps its traceback
        print(f"{getattr(error, 'prog', None) or prog}: error: {one_line(error)}", file=sys.stderr)
        return refusal_exit_code(error)


def run_script(main: Callable[[], object]) -> None:
    """
    Runs a script's `main`; a refusal ([`~vitas_hf.errors.REFUSALS`]: an argument or input refused before anything
    changed) is printed as one line `<script>: error: ...` and exits with its code (2), as argparse's refusals do.
    """
    try:
        main()
    except tuple(REFUSALS) as error:
        print(f"{Path(sys.argv[0]).name}: error: {one_line(error)}", file=sys.stderr)
        sys.exit(refusal_exit_code(error))


__all__ = ["COMMANDS", "build_parser", "main", "input_warnings_as_lines", "run_script"]
