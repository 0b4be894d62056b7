"""Checks of the values a user's files hold (``transforms.json``, light lists): each
returns the value converted or raises a one-line :class:`~invrender.errors.InvrenderError`
naming the field (``where``) and what it must be."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

from invrender.errors import InvrenderError

__all__ = ["mapping", "sequence", "number", "integer", "path_inside", "short"]


def short(value: Any, limit: int = 60) -> str:
    """``repr(value)``, cut to ``limit`` characters (error messages stay one line)."""
    text = repr(value).replace("\n", " ")
    return text if len(text) <= limit else text[:limit - 3] + "..."


def mapping(value: Any, where: str) -> dict:
    if not isinstance(value, dict):
        raise InvrenderError(f"{where} must be a JSON object {{...}}, got {short(value)}")
    return value


def sequence(value: Any, where: str) -> list:
    if not isinstance(value, list):
        raise InvrenderError(f"{where} must be a JSON list [...], got {short(value)}")
    return value


def number(value: Any, where: str, lo: float = -math.inf, hi: float = math.inf, *,
           lo_open: bool = False) -> float:
    """A finite number (not a bool) in ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InvrenderError(f"{where} must be a number, got {short(value)}")
    x = float(value)
    if not math.isfinite(x):
        raise InvrenderError(f"{where} must be finite, got {short(value)}")
    if x < lo or x > hi or (lo_open and x == lo):
        low = "(" if lo_open else "["
        raise InvrenderError(f"{where} must lie in {low}{lo:g}, {hi:g}], got {x:g}")
    return x


def integer(value: Any, where: str, lo: int = 0, hi: int = 2 ** 31 - 1) -> int:
    """A whole number (an int, or a float with no fraction; not a bool) in ``[lo, hi]``."""
    if isinstance(value, float) and math.isfinite(value) and value == int(value):
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int):
        raise InvrenderError(f"{where} must be a whole number, got {short(value)}")
    if not lo <= value <= hi:
        raise InvrenderError(f"{where} must lie in [{lo}, {hi}], got {value}")
    return value


def path_inside(root: Path, value: Any, where: str, allow_outside: bool = False) -> Path:
    """``root / value`` for a relative path string that stays inside ``root`` (by its
    text: ``..`` may not climb out, absolute paths are refused; symbolic links inside
    the folder are the user's own), unless ``allow_outside``."""
    if not isinstance(value, str) or not value or "\x00" in value:
        raise InvrenderError(f"{where} must be a file path (a non-empty string), "
                             f"got {short(value)}")
    rel = Path(value)
    if not allow_outside:
        parts = Path(os.path.normpath(value)).parts
        if rel.is_absolute() or value.startswith(("/", "\\")) or (parts and parts[0] == ".."):
            raise InvrenderError(f"{where} names {short(value)}, outside the dataset folder; "
                                 "use a path relative to the folder (or set "
                                 "allow_outside_paths: true in the config)")
    return root / rel
