"""User-facing errors: one clear line, a non-zero exit status, no traceback.

:class:`UserError` is defined in :mod:`cliutil` (shared with the emulator's commands, which must
not import the companion); this is its name inside the companion.
"""

from __future__ import annotations

from cliutil import UserError

__all__ = ["UserError"]
