"""``python -m sitl``: the ``sim-bridge`` program (same as ``python -m sim_bridge``)."""

import sys

from sitl.cli import main

sys.exit(main())
