"""User-facing errors: one line naming the problem and the fix."""

from __future__ import annotations


class InvrenderError(Exception):
    """An error a user can cause (bad config, missing file, bad data).

    The CLI prints ``error: <message>`` and exits with status 2, no traceback.
    The message is one line and says what to change.
    """
