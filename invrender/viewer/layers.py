"""How the viewer draws a frame's surface into its framebuffer: the relief layer's top
shell before the mesh for the marching techniques' silhouettes
(:mod:`invrender.mapping.silhouette`), and blended alpha's depth pre-pass."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from invrender.mapping.silhouette import chart_mask, draws_silhouettes, shell_offset
from invrender.mapping.techniques import Technique
from invrender.scene.mesh import Mesh

__all__ = ["Shell", "draw_surface"]


class Shell:
    """The relief shell of one mesh: whether it is drawn, how far above the mesh, and the
    uv layout's texel mask its fragments test (``u_chart``, an R8 texture made on first
    use)."""

    def __init__(self, ctx: Any, mesh: Mesh, map_size: tuple[int, int]) -> None:
        self.ctx, self.mesh, self.map_size = ctx, mesh, map_size
        self._draws: dict[str, bool] = {}  # draws_silhouettes by mode
        self._chart: Any = None

    def offset(self, tech: Technique, height_scale: float, bias: float, mode: str) -> float:
        """How far above the mesh the shell of ``tech`` is drawn (0: no shell pass)."""
        if tech.march is None:
            return 0.0
        if mode not in self._draws:
            self._draws[mode] = draws_silhouettes(mode, self.mesh)
        offset = shell_offset(height_scale, bias)
        return offset if self._draws[mode] and offset > 0 else 0.0

    def bind(self, unit: int) -> None:
        """Bind the chart mask to texture unit ``unit``."""
        import moderngl

        if self._chart is None:
            h, w = self.map_size
            mask = chart_mask(self.mesh, (h, w)).numpy().astype(np.uint8) * 255
            self._chart = self.ctx.texture((w, h), 1, mask.tobytes(), dtype="f1")
            self._chart.filter = (moderngl.NEAREST, moderngl.NEAREST)
        self._chart.use(location=unit)

    def release(self) -> None:
        if self._chart is not None:
            self._chart.release()
            self._chart = None


def draw_surface(ctx: Any, fbo: Any, prog: Any, vao: Any, mode: int,
                 draws: Sequence[tuple[int, int]], shell: float, blend: bool) -> None:
    """Draw ``vao`` (its ``(first, vertices)`` ranges ``draws``, one call each) into the
    bound ``fbo`` with the depth test: the shell pass
    (``u_shell = shell``, where ``shell > 0``), then the mesh (``u_shell = 0``) behind it.
    With ``blend`` a depth pre-pass keeps the nearest surface of each sample; it alone
    is then composited over the background (premultiplied "over"). moderngl applies a
    framebuffer's masks when it is bound: hence the ``use()`` calls."""
    import moderngl

    uniform = prog.get("u_shell", None)

    def draw() -> None:
        for first, vertices in draws:
            vao.render(mode, vertices=vertices, first=first)

    def layers() -> None:
        if shell > 0:
            uniform.value = float(shell)
            draw()
        if uniform is not None:
            uniform.value = 0.0
        draw()

    ctx.enable_only(moderngl.DEPTH_TEST)  # no culling: back faces shade dark
    if not blend:
        layers()
        return
    fbo.color_mask = (False, False, False, False)
    fbo.use()
    layers()
    fbo.color_mask = (True, True, True, True)
    fbo.depth_mask = False
    fbo.use()
    ctx.depth_func = "<="
    ctx.enable_only(moderngl.DEPTH_TEST | moderngl.BLEND)
    ctx.blend_func = moderngl.ONE, moderngl.ONE_MINUS_SRC_ALPHA
    try:
        layers()
    finally:
        fbo.color_mask = (True, True, True, True)
        fbo.depth_mask = True
        fbo.use()
        ctx.depth_func = "<"
        ctx.enable_only(moderngl.DEPTH_TEST)
