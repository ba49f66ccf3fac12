"""
The `vitas-hf` console script's entry point (`vitas-hf = vitas_hf.cli:main`, also `python -m vitas_hf.cli`); the
commands are in [`~vitas_hf.commands`], `python -m vitas_hf` runs the same. The names scripts import from here
(`UsageError`, `check_model_source`, `refused_input`, `run_script`) stay importable from here.
"""

from __future__ import annotations

import sys

from .commands import build_parser, main, run_script
from .commands.arguments import check_model_source, refused_input
from .errors import UsageError

__all__ = ["UsageError", "build_parser", "check_model_source", "main", "refused_input", "run_script"]

if __name__ == "__main__":
    sys.exit(main())
