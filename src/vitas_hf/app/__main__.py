"""`python -m vitas_hf.app [--model M] [--host H] [--port P] [--share]`: the same as `vitas-hf app`."""

import sys

from ..commands import main

if __name__ == "__main__":
    sys.exit(main(["app", *sys.argv[1:]]))
