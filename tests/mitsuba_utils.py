"""Mitsuba for the tests: loaded once per session through ``load_mitsuba()``, or a skip
that says why.

A Mitsuba test marks itself ``@pytest.mark.mitsuba`` and calls :func:`require_mitsuba`
(or uses a fixture that does)::

    @pytest.fixture(scope="module")
    def mi():
        return mitsuba_utils.require_mitsuba()
"""

from __future__ import annotations

import functools

import numpy as np
import pytest


@functools.cache
def mitsuba_or_reason():
    """``(mi, None)`` with the variant chosen by ``load_mitsuba()``, or ``(None, reason)``;
    tried once."""
    try:
        from invrender.data.mitsuba_variant import load_mitsuba

        return load_mitsuba(), None
    except Exception as e:  # not installed, no usable variant, broken install
        first = str(e).splitlines()[0] if str(e) else repr(e)
        return None, f"Mitsuba 3 cannot be imported: {first}"


def require_mitsuba():
    """The ``mitsuba`` module with its variant set; skips the calling test where there is
    none."""
    mi, reason = mitsuba_or_reason()
    if mi is None:
        pytest.skip(reason)
    return mi


def is_scalar(mi) -> bool:
    """True for the ``scalar_*`` variants (one lane per call: loop over a subset)."""
    return mi.variant().startswith("scalar")


def to_numpy(x) -> np.ndarray:
    """A Dr.Jit array (vector ``[3, N]`` or scalar ``[N]``) or scalar value as float64
    numpy, vectors channels-last (``[N, 3]``)."""
    a = np.asarray(x, dtype=np.float64)
    return a.T if a.ndim == 2 else a
