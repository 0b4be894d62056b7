"""``ops.compress`` decoders against OpenGL's (moderngl, EGL): blocks uploaded as
compressed textures with ``glCompressedTexImage2D`` (the viewer's
:func:`~invrender.viewer.textures.compressed_texture`; moderngl's own ``write`` refuses
the size), read back with ``glGetTexImage`` and sampled with
``texelFetch``; both must equal our decoding bit for bit. Also our encoders against the
compressor the GL driver runs when handed raw texels with a compressed internal format.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from invrender.ops.compress import (
    decode_bc1,
    decode_bc5,
    decode_normals_bc5,
    encode_bc1,
    encode_normals_bc5,
)
from invrender.ops.metrics import angular_error_deg, psnr
from invrender.viewer.textures import compressed_texture
from tests import gl_utils
from tests.test_texture_gl import RGBA, TEXTURE_2D, GLFunctions

COMPRESSED_RGB_S3TC_DXT1 = 0x83F0
COMPRESSED_RGBA_S3TC_DXT1 = 0x83F1
COMPRESSED_RG_RGTC2 = 0x8DBD
UNSIGNED_BYTE, RGB, RG = 0x1401, 0x1907, 0x8227
PACK_ALIGNMENT, UNPACK_ALIGNMENT = 0x0D05, 0x0CF5

FETCH_VS = "#version 330\nin vec2 p;\nvoid main() { gl_Position = vec4(p, 0.0, 1.0); }\n"
FETCH_FS = """#version 330
uniform sampler2D tex;
out vec4 color;
void main() { color = texelFetch(tex, ivec2(gl_FragCoord.xy), 0); }
"""


class GLTexels:
    """Uploads textures and reads their texels back two ways."""

    def __init__(self, ctx):
        self.ctx, self.gl = ctx, GLFunctions()
        self.prog = ctx.program(vertex_shader=FETCH_VS, fragment_shader=FETCH_FS)
        self.vbo = ctx.buffer(np.array([-1, -1, 3, -1, -1, 3], np.float32).tobytes())
        self.vao = ctx.vertex_array(self.prog, [(self.vbo, "2f", "p")])

    def _texture(self, w: int, h: int):
        tex = self.ctx.texture((w, h), 4, dtype="f1")
        self.gl.clear()
        self.gl.BindTexture(TEXTURE_2D, tex.glo)
        return tex

    def compressed(self, blocks: torch.Tensor, fmt: int):
        bh, bw = blocks.shape[:2]
        tex = compressed_texture(self.ctx, [blocks.numpy()], [(4 * bh, 4 * bw)], fmt)
        self.gl.BindTexture(TEXTURE_2D, tex.glo)
        return self._finish(tex)

    def driver_compressed(self, texels8: np.ndarray, fmt: int, src_format: int):
        """The driver compresses raw 8-bit texels ``[H, W, C]`` itself."""
        h, w = texels8.shape[:2]
        tex = self._texture(w, h)
        a = np.ascontiguousarray(texels8)
        self.gl.PixelStorei(UNPACK_ALIGNMENT, 1)
        self.gl.TexImage2D(TEXTURE_2D, 0, fmt, w, h, 0, src_format, UNSIGNED_BYTE,
                           a.ctypes.data)
        self.gl.check("glTexImage2D (driver compression)")
        return self._finish(tex)

    def _finish(self, tex):
        gl = self.gl
        gl.TexParameteri(TEXTURE_2D, 0x2801, 0x2600)  # NEAREST, level 0 only
        gl.TexParameteri(TEXTURE_2D, 0x2800, 0x2600)
        gl.TexParameteri(TEXTURE_2D, 0x813D, 0)
        return tex

    def read(self, tex) -> torch.Tensor:
        """``glGetTexImage`` as RGBA8 ``[H, W, 4]`` (row 0 first)."""
        self.gl.BindTexture(TEXTURE_2D, tex.glo)
        self.gl.PixelStorei(PACK_ALIGNMENT, 1)
        out = np.zeros((tex.height, tex.width, 4), np.uint8)
        self.gl.GetTexImage(TEXTURE_2D, 0, RGBA, UNSIGNED_BYTE, out.ctypes.data)
        self.gl.check("glGetTexImage")
        return torch.from_numpy(out)

    def fetch(self, tex) -> torch.Tensor:
        """``texelFetch`` in a shader into an RGBA32F target: ``[H, W, 4]`` float."""
        import moderngl

        w, h = tex.width, tex.height
        fbo = self.ctx.framebuffer([self.ctx.renderbuffer((w, h), 4, dtype="f4")])
        try:
            tex.use(0)
            self.prog["tex"] = 0
            fbo.use()
            self.vao.render(moderngl.TRIANGLES)
            out = np.frombuffer(fbo.read(components=4, dtype="f4"), np.float32)
            return torch.from_numpy(out.reshape(h, w, 4).copy())
        finally:
            fbo.release()

    def release(self):
        for o in (self.vao, self.vbo, self.prog):
            o.release()


@pytest.fixture(scope="module")
def texels():
    ctx = gl_utils.require_gl_context()
    t = GLTexels(ctx)
    yield t
    t.release()


def random_blocks(bh: int, bw: int, nbytes: int, seed: int) -> torch.Tensor:
    """Random bytes (every mode and index appears), with some equal / swapped endpoint
    pairs forced in."""
    rng = np.random.default_rng(seed)
    b = rng.integers(0, 256, (bh, bw, nbytes), dtype=np.uint8)
    b[0, :4, 2:4] = b[0, :4, 0:2]  # BC1 c0 == c1 / RGTC v0 == v1 cases
    if nbytes == 16:
        b[1, :4, 9] = b[1, :4, 8]
    return torch.from_numpy(b)


def as_uint8(x: torch.Tensor) -> torch.Tensor:
    y = torch.round(x * 255)
    assert (y - x * 255).abs().max() < 1e-3  # GL's floats are k / 255
    return y.to(torch.uint8)


@pytest.mark.gl
@pytest.mark.parametrize("fmt,alpha", [(COMPRESSED_RGB_S3TC_DXT1, False),
                                       (COMPRESSED_RGBA_S3TC_DXT1, True)])
def test_bc1_decoding_is_bit_exact_with_gl(texels, fmt, alpha):
    blocks = random_blocks(8, 16, 8, 1)
    tex = texels.compressed(blocks, fmt)
    try:
        mine = decode_bc1(blocks, alpha=True, as_uint8=True)
        if not alpha:
            mine[..., 3] = 255
        assert torch.equal(texels.read(tex), mine)
        assert torch.equal(as_uint8(texels.fetch(tex)), mine)
    finally:
        tex.release()


@pytest.mark.gl
def test_bc5_decoding_is_bit_exact_with_gl(texels):
    blocks = random_blocks(8, 16, 16, 2)
    tex = texels.compressed(blocks, COMPRESSED_RG_RGTC2)
    try:
        mine = decode_bc5(blocks, as_uint8=True)
        got = texels.read(tex)
        assert torch.equal(got[..., :2], mine)
        assert torch.equal(as_uint8(texels.fetch(tex))[..., :2], mine)
    finally:
        tex.release()


@pytest.mark.gl
def test_our_encoders_beat_the_drivers(texels):
    """Measured on the demo's 128² maps with Mesa: BC1 albedo 45.0 dB (its compressor:
    37.5 dB), BC5 normals 0.39° mean angular error (its: 0.53°); here on 64² crops. (A
    hardware driver's compressor may be better than Mesa's: the margin applies there.)"""
    from invrender.data.procedural import procedural_maps
    from invrender.mapping.height import normal_from_height
    from invrender.mapping.metric import affine_metric

    metric = affine_metric((2.0, 2.0), (128, 128))  # the demo's 2 × 2 quad
    maps = procedural_maps(128, lambda h: normal_from_height(h, 0.02, metric), seed=0)
    albedo = maps.albedo.float()[:64, :64]
    normal = maps.normal.float()[:64, :64]
    a8 = torch.round(albedo * 255).to(torch.uint8).numpy()
    tex = texels.driver_compressed(a8, COMPRESSED_RGB_S3TC_DXT1, RGB)
    driver = texels.read(tex)[..., :3].float() / 255
    tex.release()
    ours = decode_bc1(encode_bc1(albedo))
    margin = 3.0 if "llvmpipe" in texels.ctx.info["GL_RENDERER"] else -0.5
    assert psnr(ours, albedo) > psnr(driver, albedo) + margin

    n8 = torch.round((0.5 * normal[..., :2] + 0.5) * 255).to(torch.uint8).numpy()
    tex = texels.driver_compressed(np.ascontiguousarray(n8), COMPRESSED_RG_RGTC2, RG)
    xy = 2 * (texels.read(tex)[..., :2].float() / 255) - 1
    tex.release()
    z = (1 - (xy * xy).sum(-1, keepdim=True)).clamp_min(0).sqrt()
    driver_n = torch.cat([xy, z], -1)
    ours_n = decode_normals_bc5(encode_normals_bc5(normal))
    slack = 1.0 if "llvmpipe" in texels.ctx.info["GL_RENDERER"] else 1.1
    assert (angular_error_deg(ours_n, normal).mean()
            < slack * angular_error_deg(driver_n, normal).mean())
