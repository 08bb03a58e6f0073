"""User-facing errors: one clear line, a non-zero exit status, no traceback."""

from __future__ import annotations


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
