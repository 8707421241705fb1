"""``python -m sparse_wam_rt demo|presets`` (see :mod:`sparse_wam_rt.cli`)."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
