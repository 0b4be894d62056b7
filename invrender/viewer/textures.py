"""The viewer's map textures: their upload (float, or the package's block-compressed
mip chains) and their GL sampler state, from
:class:`~invrender.shading.settings.TextureFilter` (mipmaps, filters, anisotropy and the
wrap modes; mirrored-repeat and clamp-to-border, and ``glCompressedTexImage2D``, through
the system's OpenGL library, which moderngl does not wrap).

Compressed maps (:func:`upload_maps`, :class:`~invrender.export.dds.CompressedMap`):
``BC1_UNORM`` → ``GL_COMPRESSED_RGB_S3TC_DXT1_EXT``, ``BC1_UNORM_SRGB`` →
``GL_COMPRESSED_SRGB_S3TC_DXT1_EXT`` (decoded to linear by GL before filtering),
``BC5_UNORM`` → ``GL_COMPRESSED_RG_RGTC2`` (the shaders rebuild the normal's ``z``:
``#define NORMAL_BC5``). Every level of the file's chain is uploaded (no
``glGenerateMipmap``); the wrap, filter and anisotropy state applies as to float maps. A
format the driver does not list (``GL_COMPRESSED_TEXTURE_FORMATS``) nor advertise by its
extension is uploaded as the float map, with a one-line note.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
from dataclasses import replace
from typing import Any

import numpy as np
import torch

from invrender.errors import InvrenderError
from invrender.export.dds import CompressedMap
from invrender.export.package import Package
from invrender.shading.settings import TextureFilter

__all__ = ["GL_COMPRESSED_FORMATS", "apply_filter", "compressed_texture", "gl_library",
           "set_wrap",
           "supported_compressed_formats", "upload_compressed", "upload_map", "upload_maps"]

# GL enums the moderngl API does not name
_TEXTURE_2D, _WRAP_S, _WRAP_T = 0x0DE1, 0x2802, 0x2803
_BASE_LEVEL, _MAX_LEVEL = 0x813C, 0x813D
_NUM_COMPRESSED_FORMATS, _COMPRESSED_FORMATS = 0x86A2, 0x86A3

#: DDS format (:data:`invrender.export.dds.FORMATS`) → GL internal format.
GL_COMPRESSED_FORMATS = {"BC1_UNORM": 0x83F0, "BC1_UNORM_SRGB": 0x8C4C, "BC5_UNORM": 0x8DBD}
_WRAP_CODES = {"repeat": 0x2901, "mirror": 0x8370, "clamp": 0x812F, "border": 0x812D}


@functools.cache
def gl_library() -> Any:
    """The system's OpenGL library (for what moderngl does not wrap: mirrored-repeat and
    clamp-to-border wrapping, compressed uploads), or None."""
    names = ("libOpenGL.so.0", "libGL.so.1", ctypes.util.find_library("OpenGL"),
             ctypes.util.find_library("GL"), "opengl32")
    for name in names:
        if not name:
            continue
        try:
            lib = ctypes.CDLL(name)
            u, i, p = ctypes.c_uint, ctypes.c_int, ctypes.c_void_p
            lib.glTexParameteri.argtypes = [u, u, i]
        except (OSError, AttributeError):
            continue
        try:  # OpenGL 1.3 (a 1.1-only library, e.g. opengl32, lacks it)
            lib.glCompressedTexImage2D.argtypes = [u, i, u, i, i, i, i, p]
            lib.glGetIntegerv.argtypes = [u, ctypes.POINTER(i)]
            lib.glGetError.restype = u
        except AttributeError:
            pass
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


def apply_filter(tex: Any, texture: TextureFilter, mipmapped: bool,
                 level0_only: bool = False) -> bool:
    """Give ``tex`` the sampler state of ``texture``; returns whether it has mipmaps now
    (they are built once, on the first mipmapped filter). ``level0_only``: a map that
    the shaders read only at level 0 (the height: the marches and the tessellator use
    ``textureLod(·, 0)``) is filtered plain bilinear, the same values without the
    mipmapped, anisotropic sampler state (which made every such read several times
    slower on llvmpipe: relief + self-shadow at 1024² went from 5.8× to 2.6× the frame
    time of normal mapping when the whole viewer ran without anisotropy)."""
    import moderngl

    if level0_only:
        texture = replace(texture, mip="none", max_anisotropy=1)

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


def supported_compressed_formats(ctx: Any) -> set[str]:
    """The keys of :data:`GL_COMPRESSED_FORMATS` this context decodes: listed in
    ``GL_COMPRESSED_TEXTURE_FORMATS`` or given by their extension (RGTC is core since
    OpenGL 3.0); none without the system's OpenGL library."""
    lib = gl_library()
    if lib is None or not hasattr(lib, "glCompressedTexImage2D"):
        return set()
    n = ctypes.c_int(0)
    lib.glGetIntegerv(_NUM_COMPRESSED_FORMATS, ctypes.byref(n))
    listed = (ctypes.c_int * max(1, n.value))()
    if n.value > 0:
        lib.glGetIntegerv(_COMPRESSED_FORMATS, listed)
    codes = {int(c) for c in listed[:n.value]}
    ext = set(ctx.extensions)
    s3tc = "GL_EXT_texture_compression_s3tc" in ext
    by_extension = {
        "BC1_UNORM": s3tc,
        "BC1_UNORM_SRGB": s3tc and bool({"GL_EXT_texture_sRGB",
                                         "GL_EXT_texture_compression_s3tc_srgb"} & ext),
        "BC5_UNORM": ctx.version_code >= 300 or bool({"GL_ARB_texture_compression_rgtc",
                                                      "GL_EXT_texture_compression_rgtc"} & ext)}
    return {k for k, code in GL_COMPRESSED_FORMATS.items() if code in codes or by_extension[k]}


def upload_compressed(ctx: Any, cm: CompressedMap) -> Any:
    """Upload every level of ``cm`` with ``glCompressedTexImage2D`` (row 0 first, as
    :func:`upload_map`); ``GL_TEXTURE_MAX_LEVEL`` is the chain's last level."""
    return compressed_texture(ctx, cm.levels, cm.sizes, GL_COMPRESSED_FORMATS[cm.format])


def compressed_texture(ctx: Any, levels: Any, sizes: Any, gl_format: int) -> Any:
    """A moderngl texture holding the block ``levels`` (uint8 ``[bh, bw, bytes]``
    tensors or arrays) of ``(H, W)`` ``sizes`` in GL internal format ``gl_format``, as
    levels ``0..n-1`` (``GL_TEXTURE_BASE_LEVEL`` 0, ``GL_TEXTURE_MAX_LEVEL`` n − 1).

    Raises:
        InvrenderError: no system OpenGL library with ``glCompressedTexImage2D``.
        RuntimeError: GL refused the data (its error code).
    """
    lib = gl_library()
    if lib is None or not hasattr(lib, "glCompressedTexImage2D"):
        raise InvrenderError("compressed textures need glCompressedTexImage2D from the "
                             "system's OpenGL library (libOpenGL.so.0 or libGL.so.1); set "
                             "view.compressed_textures false")
    h, w = sizes[0]
    tex = ctx.texture((w, h), 4, dtype="f1")
    tex.use(location=0)  # glActiveTexture(GL_TEXTURE0) + glBindTexture
    for _ in range(16):  # errors left by earlier calls (moderngl's included)
        if not lib.glGetError():
            break
    for k, (blocks, (lh, lw)) in enumerate(zip(levels, sizes, strict=True)):
        a = np.ascontiguousarray(np.asarray(blocks, np.uint8))
        lib.glCompressedTexImage2D(_TEXTURE_2D, k, gl_format, lw, lh, 0, a.nbytes,
                                   a.ctypes.data)
    lib.glTexParameteri(_TEXTURE_2D, _BASE_LEVEL, 0)
    lib.glTexParameteri(_TEXTURE_2D, _MAX_LEVEL, len(sizes) - 1)
    err = lib.glGetError()
    if err:
        tex.release()
        raise RuntimeError(f"GL error 0x{err:04X} after glCompressedTexImage2D (format "
                           f"0x{gl_format:04X}, {w}x{h}, {len(sizes)} levels)")
    return tex


def upload_maps(ctx: Any, package: Package, names: Any, compressed: bool = True
                ) -> tuple[dict[str, Any], dict[str, str], str | None]:
    """Upload the maps of ``package`` named in ``names``: its compressed copy where
    ``compressed``, the package has one and the driver decodes the format, else the
    float map.

    Returns:
        ``(textures, formats, note)``: the textures by name, each one's format (a key of
        :data:`GL_COMPRESSED_FORMATS` or ``"float"``), and the one-line note printed
        when a compressed map fell back to its float map (else None).
    """
    names = [n for n in names if n in package.maps]
    want = {k: cm for k, cm in package.compressed.items() if k in names} if compressed else {}
    supported = supported_compressed_formats(ctx) if want else set()
    missing = sorted({cm.format for cm in want.values()} - supported)
    note = None
    if missing:
        renderer = ctx.info.get("GL_RENDERER", "this OpenGL")
        note = (f"{renderer} does not decode {', '.join(missing)}: the "
                f"{', '.join(k for k, cm in want.items() if cm.format in missing)} map(s) "
                "are uploaded uncompressed")
        print(f"[view] {note}")
    textures: dict[str, Any] = {}
    formats: dict[str, str] = {}
    try:
        for name in names:
            cm = want.get(name)
            if cm is not None and cm.format in supported:
                textures[name], formats[name] = upload_compressed(ctx, cm), cm.format
            else:
                textures[name], formats[name] = upload_map(ctx, package.maps[name]), "float"
    except BaseException:
        for tex in textures.values():
            tex.release()
        raise
    return textures, formats, note
