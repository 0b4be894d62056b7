"""The interactive window's overlay: lines of text (the technique, the frame time, the
relief controls' values) on a dark panel in the top-left corner of the shown frame,
drawn with moderngl-window's bitmapped monospaced font (``TextWriter2D``)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

__all__ = ["Overlay"]

_PANEL = (0.06, 0.06, 0.06, 1.0)


class Overlay:
    """Text over the top-left corner of the bound framebuffer of ``ctx``.

    Args:
        ctx: the moderngl context of the window (made moderngl-window's current one).
        size: the height of a line in pixels.
    """

    def __init__(self, ctx: Any, size: float = 14.0) -> None:
        import moderngl_window
        from moderngl_window.text.bitmapped import TextWriter2D

        moderngl_window.activate_context(ctx=ctx)
        self.ctx, self.size = ctx, float(size)
        self.writer = TextWriter2D()
        self.lines: list[str] = []

    @property
    def char_width(self) -> float:
        return float(self.writer._meta.char_aspect_wh) * self.size

    def panel(self, lines: Sequence[str], height: int) -> tuple[int, int, int, int]:
        """``(x, y, width, height)`` in GL pixels (origin bottom-left) of the panel of
        ``lines`` in a framebuffer ``height`` pixels tall."""
        pad = int(round(0.4 * self.size))
        w = int(round(max((len(s) for s in lines), default=0) * self.char_width)) + 2 * pad
        h = int(round(len(lines) * self.size)) + 2 * pad
        return 0, max(0, height - h), w, min(h, height)

    def draw(self, lines: Sequence[str], viewport: tuple[int, int]) -> None:
        """Draw ``lines`` (top first) over the ``viewport = (width, height)`` of the
        framebuffer bound now."""
        import moderngl

        self.lines = [str(s) for s in lines]
        if not self.lines:
            return
        width, height = (int(v) for v in viewport)
        x, y, w, h = self.panel(self.lines, height)
        fbo = self.ctx.fbo
        fbo.clear(*_PANEL, viewport=(x, y, min(w, width), h))
        self.ctx.viewport = (0, 0, width, height)
        self.ctx.enable_only(moderngl.BLEND)
        self.ctx.blend_func = moderngl.SRC_ALPHA, moderngl.ONE_MINUS_SRC_ALPHA
        pad = 0.4 * self.size
        try:
            for k, line in enumerate(self.lines):
                self.writer.text = line
                centre_y = height - pad - (k + 0.5) * self.size
                self.writer.draw((pad + 0.5 * self.char_width, centre_y), size=self.size)
        finally:
            self.ctx.enable_only(moderngl.NOTHING)
