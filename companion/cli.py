"""`companion` command line: check, simulate, run, ctl.

Each sub-command lives in ``companion.commands.<name>`` and provides ``register(subparsers)``,
which adds its parser and sets ``func`` (a callable taking the parsed args, returning the exit
status), built with :mod:`cliutil`. A :class:`companion.errors.UserError` becomes one line on
stderr and exit status 2.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from cliutil import build_parser, run_cli

SUBCOMMANDS = ("check", "simulate", "run", "ctl")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``companion`` console script."""
    return run_cli(build_parser("companion", [("companion.commands", SUBCOMMANDS)]), argv)


if __name__ == "__main__":
    sys.exit(main())
