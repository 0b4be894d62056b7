"""User-facing errors: one line naming the problem and the fix."""

from __future__ import annotations


class InvrenderError(Exception):
    """An error a user can cause (bad config, missing file, bad data).

    The CLI prints ``error: <message>`` and exits with status 2, no traceback.
    The message is one line and says what to change.
    """


def first_line(e: BaseException, limit: int | None = None) -> str:
    """The first line of ``e``'s message (its type's name where it has none), cut to
    ``limit`` characters: what a one-line error quotes of an exception."""
    line = (str(e).strip().splitlines() or [type(e).__name__])[0]
    return line if limit is None else line[:limit]
