"""The window's text overlay (:class:`invrender.viewer.overlay.Overlay`), drawn into an
offscreen framebuffer: a dark panel sized to the lines in the top-left corner, bright
glyphs on it, and the rest of the frame untouched; and the window's status lines."""

from __future__ import annotations

import numpy as np
import pytest

from invrender.viewer.overlay import Overlay

W, H = 200, 64


def draw(ctx, lines: list[str]) -> tuple[np.ndarray, Overlay]:
    tex = ctx.texture((W, H), 4)
    fbo = ctx.framebuffer([tex])
    fbo.use()
    fbo.clear(0.5, 0.5, 0.5, 1.0)
    overlay = Overlay(ctx, size=12.0)
    overlay.draw(lines, (W, H))
    img = np.frombuffer(fbo.read(components=3), np.uint8).reshape(H, W, 3)[::-1]  # top row first
    fbo.release()
    tex.release()
    return img.astype(np.int32), overlay


@pytest.mark.gl
def test_the_overlay_draws_its_lines_on_a_panel(gl_ctx):
    img, overlay = draw(gl_ctx, ["relief_shadow  12.3 ms (81 fps)", "layers 8-32"])
    x, y, w, h = overlay.panel(overlay.lines, H)
    top = H - (y + h)  # the panel's first row from the top
    assert top == 0 and x == 0 and 0 < h < H and 100 < w < W
    panel = img[top:top + h, x:x + w].sum(-1)
    outside = np.ones((H, W), bool)
    outside[top:top + h, x:x + w] = False
    assert (img[outside] == 128).all() or (np.abs(img[outside] - 128) <= 1).all()
    assert (panel < 3 * 40).mean() > 0.6  # mostly the dark panel
    assert (panel > 3 * 150).sum() > 40  # glyphs
    # both lines have glyphs: the upper and the lower half of the panel
    assert (panel[: h // 2] > 300).sum() > 20 and (panel[h // 2:] > 300).sum() > 10
    assert overlay.lines == ["relief_shadow  12.3 ms (81 fps)", "layers 8-32"]


@pytest.mark.gl
def test_a_longer_line_widens_the_panel_and_no_lines_draw_nothing(gl_ctx):
    _, short = draw(gl_ctx, ["pom 3 ms"])
    img, long = draw(gl_ctx, ["parallax occlusion mapping 3.25 ms"])
    assert long.panel(long.lines, H)[2] > short.panel(short.lines, H)[2] + 50
    empty, _ = draw(gl_ctx, [])
    assert (np.abs(empty - 128) <= 1).all()
