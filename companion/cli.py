"""`companion` command line: check, simulate, run, ctl, keys, router, doctor.

Each sub-command lives in ``companion.commands.<name>`` and provides ``register(subparsers)``,
which adds its parser and sets ``func`` (a callable taking the parsed args, returning the exit
status), built with :mod:`cliutil`. A :class:`companion.errors.UserError` becomes one line on
stderr and exit status 2.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence

from cliutil import build_parser, run_cli

SUBCOMMANDS = ("check", "simulate", "run", "ctl", "keys", "router", "doctor")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``companion`` console script.

    BLAS runs single-threaded unless OPENBLAS_NUM_THREADS / OMP_NUM_THREADS say otherwise
    (set before numpy loads): the matrices here are small and a second BLAS thread on a busy
    2-core machine made a 600 x 600 eigvalsh 40x slower (docs/benchmarks.md).
    """
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    return run_cli(build_parser("companion", [("companion.commands", SUBCOMMANDS)]), argv)


if __name__ == "__main__":
    sys.exit(main())
