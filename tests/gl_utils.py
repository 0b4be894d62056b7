"""Shared OpenGL context for the GL tests: created once per session, or a skip that
says why.

GL tests take the ``gl_ctx`` fixture of ``tests/conftest.py`` (built on
:func:`require_gl_context`) and are marked ``@pytest.mark.gl``.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest


@functools.cache
def gl_context_or_reason():
    """``(ctx, None)`` with a moderngl EGL context, or ``(None, reason)``; tried once."""
    try:
        from invrender.viewer import create_gl_context

        return create_gl_context("egl"), None
    except Exception as e:  # no moderngl, no EGL, or OpenGL < 3.3
        first = str(e).splitlines()[0] if str(e) else repr(e)
        return None, f"no OpenGL 3.3 context through EGL: {first}"


def require_gl_context():
    """The shared moderngl context; skips the calling test where there is none."""
    ctx, reason = gl_context_or_reason()
    if ctx is None:
        pytest.skip(reason)
    return ctx


def psnr_peak(got: np.ndarray, want: np.ndarray) -> float:
    """PSNR in dB with the reference's peak as the signal (no clipping)."""
    mse = float(np.mean((np.asarray(got, np.float64) - np.asarray(want, np.float64)) ** 2))
    peak = float(np.abs(want).max())
    return 10.0 * math.log10(peak * peak / max(mse, 1e-30))
