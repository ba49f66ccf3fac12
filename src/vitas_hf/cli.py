"""The `vitas-hf` command line: `vitas-hf convert ...`, `vitas-hf predict ...`, `vitas-hf rectify ...` and
`vitas-hf export ...`.

Exit codes, alike for every command: 0 when it did what was asked; 2 when it refused its arguments or inputs before
running (argparse's own refusals and every [`UsageError`], printed as one line `vitas-hf <command>: error: ...`);
1 when it ran and some of the work failed (a pair that could not be read, an export that failed its check).
"""

from __future__ import annotations

import argparse
import contextlib
import re
import sys
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

from .errors import REFUSALS, UsageError, one_line, refusal_exit_code

HUB_ID = re.compile(r"[\w.-]+(/[\w.-]+)?")
"""A Hugging Face Hub repository id: `name` or `namespace/name`."""


def check_model_source(model: str, flag: str) -> None:
    """Refuses a model (given by `flag`) that is neither a local folder nor shaped like a Hub id, saying which."""
    path = Path(model)
    if path.is_file():
        raise UsageError(
            f"{flag} {model} is a file; give the folder saved with save_pretrained (config.json, weights)"
        )
    if not path.exists() and not HUB_ID.fullmatch(model):
        raise UsageError(f"{flag} {model}: no such local folder (and not a Hub id, 'name' or 'namespace/name')")


@contextlib.contextmanager
def refused_input(prefix: str = "") -> Iterator[None]:
    """Turns the OSError or ValueError of loading a user's input into a one-line [`UsageError`], after `prefix`."""
    try:
        yield
    except (OSError, ValueError) as error:
        raise UsageError(prefix + one_line(error)) from None


def run_script(main: Callable[[], object]) -> None:
    """
    Runs a script's `main`; a [`UsageError`] (an argument or input refused before anything changed) is printed as one
    line `<script>: error: ...` and exits with 2, as argparse's refusals do.
    """
    try:
        main()
    except tuple(REFUSALS) as error:
        print(f"{Path(sys.argv[0]).name}: error: {one_line(error)}", file=sys.stderr)
        sys.exit(refusal_exit_code(error))


class ArgumentParser(argparse.ArgumentParser):
    """argparse's parser, whose refusals (a missing or malformed flag) are [`UsageError`]s like the commands' own."""

    def error(self, message: str):
        raise UsageError(message, self.prog)


def build_parser() -> ArgumentParser:
    """The `vitas-hf` parser with one sub-command per task; each module gives `add_arguments` and `main(args)`."""
    from . import conversion, export, predict, rectify

    parser = ArgumentParser(prog="vitas-hf", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    for name, module in (("convert", conversion), ("predict", predict), ("rectify", rectify), ("export", export)):
        sub = commands.add_parser(name, help=module.__doc__.strip().splitlines()[0], description=module.__doc__)
        module.add_arguments(sub)
        sub.set_defaults(run=module.main, prog=sub.prog)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `vitas-hf` console script; returns the process exit code (see the module docstring)."""
    prog = "vitas-hf"
    try:
        args = build_parser().parse_args(argv)
        prog = args.prog
        return args.run(args)
    except tuple(REFUSALS) as error:  # a refusal: one line; any other exception is a bug and keeps its traceback
        print(f"{getattr(error, 'prog', None) or prog}: error: {one_line(error)}", file=sys.stderr)
        return refusal_exit_code(error)


if __name__ == "__main__":
    # `python -m vitas_hf.cli` (as `accelerate launch -m vitas_hf.cli` runs it) executes this file as `__main__`, a
    # second copy beside `vitas_hf.cli`, whose UsageError the commands raise: the package's own `main` catches them.
    from vitas_hf.cli import main as package_main

    sys.exit(package_main())
