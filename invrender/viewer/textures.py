"""GL sampler state of the viewer's map textures, from
:class:`~invrender.shading.settings.TextureFilter` (mipmaps, filters, anisotropy and the
wrap modes; mirrored-repeat and clamp-to-border through the system's OpenGL library,
which moderngl does not wrap)."""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
from typing import Any

import numpy as np
import torch

from invrender.errors import InvrenderError
from invrender.shading.settings import TextureFilter

__all__ = ["apply_filter", "set_wrap", "gl_library", "upload_map"]

# GL enums the moderngl API does not name
_TEXTURE_2D, _WRAP_S, _WRAP_T = 0x0DE1, 0x2802, 0x2803
_WRAP_CODES = {"repeat": 0x2901, "mirror": 0x8370, "clamp": 0x812F, "border": 0x812D}


@functools.cache
def gl_library() -> Any:
    """The system's OpenGL library (for the sampler state moderngl does not wrap:
    mirrored-repeat and clamp-to-border wrapping), or None."""
    names = ("libOpenGL.so.0", "libGL.so.1", ctypes.util.find_library("OpenGL"),
             ctypes.util.find_library("GL"), "opengl32")
    for name in names:
        if not name:
            continue
        try:
            lib = ctypes.CDLL(name)
            lib.glTexParameteri.argtypes = [ctypes.c_uint, ctypes.c_uint, ctypes.c_int]
        except (OSError, AttributeError):
            continue
        return lib
    return None


def set_wrap(tex: Any, wrap: str) -> None:
    """Set ``tex``'s wrap mode (both axes) to ``TextureFilter.wrap``."""
    if wrap in ("repeat", "clamp"):
        tex.repeat_x = tex.repeat_y = wrap == "repeat"
        return
    lib = gl_library()
    if lib is None:
        raise InvrenderError(f"texture wrap {wrap!r} needs the system's OpenGL library "
                             "(libOpenGL.so.0 or libGL.so.1), which was not found; use "
                             "wrap 'repeat' or 'clamp'")
    tex.use(location=0)  # glActiveTexture(GL_TEXTURE0) + glBindTexture
    for axis in (_WRAP_S, _WRAP_T):
        lib.glTexParameteri(_TEXTURE_2D, axis, _WRAP_CODES[wrap])


def apply_filter(tex: Any, texture: TextureFilter, mipmapped: bool) -> bool:
    """Give ``tex`` the sampler state of ``texture``; returns whether it has mipmaps now
    (they are built once, on the first mipmapped filter)."""
    import moderngl

    if texture.mip != "none" and not mipmapped:
        tex.build_mipmaps()
        mipmapped = True
    min_filter = {"linear": moderngl.LINEAR_MIPMAP_LINEAR,
                  "nearest": moderngl.LINEAR_MIPMAP_NEAREST,
                  "none": moderngl.LINEAR}[texture.mip]
    tex.filter = (min_filter, moderngl.LINEAR)
    tex.anisotropy = float(texture.max_anisotropy if texture.mip != "none" else 1)
    set_wrap(tex, texture.wrap)
    return mipmapped


def upload_map(ctx: Any, tensor: torch.Tensor) -> Any:
    """Upload an ``[H, W, C]`` map as a float texture (R32F / RGBA32F), row 0 first.

    This decides the texture orientation for the whole viewer: GL's first row of data
    is ``t = 0`` and our row 0 is ``v = 0``, so shaders sample at ``(u, v)`` unchanged
    (no flip of the data, nor of the uv).
    """
    a = tensor.detach().cpu().float().numpy()
    h, w, c = a.shape
    if c == 3:  # RGBA32F (three-channel float textures are not colour-renderable)
        a = np.concatenate([a, np.ones((h, w, 1), np.float32)], axis=-1)
    return ctx.texture((w, h), a.shape[-1], np.ascontiguousarray(a, "f4").tobytes(), dtype="f4")
