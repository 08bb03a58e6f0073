"""Command-line scaffolding shared by the `companion` and `sim-bridge` programs.

It sits below every other package of the project and imports none of them, so the emulator
(``sim_bridge``) and the companion can both build their commands on it without importing each
other. Each sub-command is a module that provides ``register(subparsers)``, which adds its parser
and sets ``func`` (a callable taking the parsed args, returning the exit status). A
:class:`UserError` becomes one line on stderr and its exit status (2 by default).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence


class UserError(Exception):
    """An error caused by user input (a mission file, a command-line option).

    The message is a single line that names the file, the field and the fix. The CLI prints
    it to stderr and exits with ``exit_code`` (2 by default) without a traceback.
    """

    exit_code: int = 2

    def __init__(self, message: str, exit_code: int | None = None) -> None:
        super().__init__(message)
        if exit_code is not None:
            self.exit_code = exit_code


def build_parser(
    prog: str, commands: Sequence[tuple[str, Sequence[str]]]
) -> argparse.ArgumentParser:
    """A parser with one sub-command per module ``package.<name>``, for each ``(package,
    names)`` of ``commands`` in order."""
    parser = argparse.ArgumentParser(prog=prog)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for package, names in commands:
        for name in names:
            importlib.import_module(f"{package}.{name}").register(sub)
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
