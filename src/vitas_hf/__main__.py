"""`python -m vitas_hf ...` (and `accelerate launch -m vitas_hf predict ...`): the `vitas-hf` command line."""

import sys

from .commands import main

if __name__ == "__main__":
    sys.exit(main())
