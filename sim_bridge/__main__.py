"""``python -m sim_bridge``: the ``sim-bridge`` program, whose command line is :mod:`sitl.cli`
(it adds ``fly`` and ``report`` to the emulator's ``vehicle`` and ``swarm``).

This program shim is the one module of ``sim_bridge`` that reaches above the emulator; no module
imports it, and ``tests/test_architecture.py`` allows exactly this one.
"""

import sys

from sitl.cli import main

sys.exit(main())
