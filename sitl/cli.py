"""`sim-bridge` command line: vehicle, swarm (the emulator), fly, report (the SITL runs).

The emulator's sub-commands live in ``sim_bridge.commands.<name>``, the orchestration's in
``sitl.commands.<name>``; each provides ``register(subparsers)`` (see :mod:`cliutil`). The
program lives here, above both packages, so the emulator does not import the companion.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from cliutil import build_parser, run_cli

SUBCOMMANDS = (("sim_bridge.commands", ("vehicle", "swarm")), ("sitl.commands", ("fly", "report")))


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``sim-bridge`` console script (and of ``python -m sim_bridge``)."""
    return run_cli(build_parser("sim-bridge", SUBCOMMANDS), argv)


if __name__ == "__main__":
    sys.exit(main())
