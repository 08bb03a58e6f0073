"""`companion` command line: check, simulate, run, ctl.

Each sub-command lives in ``companion.commands.<name>`` and provides ``register(subparsers)``,
which adds its parser and sets ``func`` (a callable taking the parsed args, returning the exit
status). A :class:`companion.errors.UserError` becomes one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from companion.errors import UserError

SUBCOMMANDS = ("check", "simulate", "run", "ctl")


def build_parser(prog: str, package: str, names: Sequence[str]) -> argparse.ArgumentParser:
    """Build a parser whose sub-commands are the modules ``package.<name>`` that exist."""
    parser = argparse.ArgumentParser(prog=prog)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in names:
        module_name = f"{package}.{name}"
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name == module_name:
                continue  # sub-command not built yet
            raise
        module.register(sub)
    return parser


def run_cli(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> int:
    """Parse ``argv``, run the chosen sub-command and turn user errors into one stderr line."""
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"{parser.prog}: interrupted", file=sys.stderr)
        return 130


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``companion`` console script."""
    return run_cli(build_parser("companion", "companion.commands", SUBCOMMANDS), argv)


if __name__ == "__main__":
    sys.exit(main())
