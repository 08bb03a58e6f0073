"""`sim-bridge` command line: vehicle, fly, report.

Each sub-command lives in ``sim_bridge.commands.<name>`` and provides ``register(subparsers)``.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from companion.cli import build_parser, run_cli

SUBCOMMANDS = ("vehicle", "swarm", "fly", "report")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``sim-bridge`` console script."""
    return run_cli(build_parser("sim-bridge", "sim_bridge.commands", SUBCOMMANDS), argv)


if __name__ == "__main__":
    sys.exit(main())
