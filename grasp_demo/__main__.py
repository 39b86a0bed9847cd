"""``python -m grasp_demo``: see :mod:`grasp_demo.cli`."""

import sys

from .cli import main

if __name__ == "__main__":  # also keeps worker processes (spawn/forkserver) from re-running it
    sys.exit(main())
