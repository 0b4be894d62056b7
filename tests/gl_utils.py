"""Shared OpenGL context for the GL tests: created once per session, or a skip that
says why.

A GL test module defines its fixture from :func:`require_gl_context`::

    @pytest.fixture
    def gl_ctx():
        return gl_utils.require_gl_context()

and marks its tests ``@pytest.mark.gl``.
"""

from __future__ import annotations

import functools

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
