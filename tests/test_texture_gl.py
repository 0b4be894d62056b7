"""``ops.texture.sample`` against a real OpenGL sampler (moderngl on EGL; Mesa llvmpipe
here): the same float32 texture, pyramid (uploaded level by level), uv and derivatives,
drawn by a fragment shader with ``textureGrad``, for every wrap mode, filter, mip mode,
and for anisotropy 1 / 4 / 16.

What this GL does, measured (``benchmarks/texture/gl_compare.py`` prints the table):

- Float textures are filtered in float32: the sub-texel precision of a bilinear lookup,
  measured on a linear ramp, is ~1e-6 texel (no 8-bit weight quantisation).
- llvmpipe computes ``λ = ½ · fast_log2(ρ²)`` with a piecewise-linear ``log₂`` (exact at
  powers of two, up to 0.043 off in ``λ`` in between; ``ρ`` itself is exact, no
  ``rho_approx``). The comparison passes the difference as a per-sample ``lod_bias`` to
  our sampler (:func:`llvmpipe_lod_bias`), which isolates filtering, wrap and level
  choice; the raw difference (exact ``log₂``) is reported and bounded separately.
- With anisotropy on, llvmpipe ignores ``textureGrad``'s explicit derivatives and runs
  an EWA (elliptical Gaussian) filter over the quad's implicit derivatives — not the
  extension's ``N``-probe average, which the extension allows. Those modes are drawn with
  ``texture()`` and 2×2 quads whose coordinates carry the derivatives, and compared on a
  smooth texture, where two correct anisotropic filters must agree much better with each
  other than with isotropic trilinear filtering.
- Cubic filters are not in GL; they are checked against the same Catmull-Rom / B-spline
  written in GLSL on 16 ``GL_NEAREST`` taps at texel centres, so that GL applies the wrap
  mode to every tap.
"""

from __future__ import annotations

import ctypes
import itertools

import numpy as np
import pytest
import torch

from invrender.ops.texture import build_mips, sample
from tests import gl_utils

# GL enums
TEXTURE_2D = 0x0DE1
RGBA32F, RGBA, FLOAT = 0x8814, 0x1908, 0x1406
MIN_FILTER, MAG_FILTER, WRAP_S, WRAP_T = 0x2801, 0x2800, 0x2802, 0x2803
BORDER_COLOR, MAX_LEVEL, BASE_LEVEL, MAX_ANISOTROPY = 0x1004, 0x813D, 0x813C, 0x84FE
WRAP_ENUM = {"repeat": 0x2901, "mirror": 0x8370, "clamp": 0x812F, "border": 0x812D}
MIN_ENUM = {("nearest", "none"): 0x2600, ("linear", "none"): 0x2601,
            ("nearest", "nearest"): 0x2700, ("linear", "nearest"): 0x2701,
            ("nearest", "linear"): 0x2702, ("linear", "linear"): 0x2703}
MAG_ENUM = {"nearest": 0x2600, "linear": 0x2601}
BORDER = (0.3, 0.6, 0.1, 0.9)

GL_WRAPS = ("repeat", "mirror", "clamp", "border")
GL_FILTERS = ("nearest", "linear")
GL_MIPS = ("none", "nearest", "linear")

VERTEX = """#version 330
in vec2 p;
void main() { gl_Position = vec4(p, 0.0, 1.0); }
"""
# Each sample owns a 2×2 quad; pixel (sx, sy) of it reads uv + sx·∂uv/∂x + sy·∂uv/∂y, so
# the quad's implicit derivatives equal the explicit ones. Pixel (0, 0) is read back.
FRAGMENT = """#version 330
uniform sampler2D tex;
uniform sampler2D inputs;  // per sample: (u, v, du/dx, dv/dx), (du/dy, dv/dy, 0, 0)
uniform int mode;  // 0: textureGrad, 1: texture(), 2/3: cubic, 4: textureGrad, equal quad uv
out vec4 color;

vec4 cubic_taps(vec2 uv, bool bspline) {
    vec2 size = vec2(textureSize(tex, 0));
    vec2 x = uv * size - 0.5;
    vec2 i0 = floor(x);
    vec2 t = x - i0;
    vec4 wx, wy;
    for (int a = 0; a < 2; a++) {
        float s = t[a];
        float s2 = s * s, s3 = s2 * s;
        vec4 w;
        if (bspline) {
            w = vec4((1.0 - s) * (1.0 - s) * (1.0 - s), 3.0 * s3 - 6.0 * s2 + 4.0,
                     -3.0 * s3 + 3.0 * s2 + 3.0 * s + 1.0, s3) / 6.0;
        } else {
            w = 0.5 * vec4(-s3 + 2.0 * s2 - s, 3.0 * s3 - 5.0 * s2 + 2.0,
                           -3.0 * s3 + 4.0 * s2 + s, s3 - s2);
        }
        if (a == 0) wx = w; else wy = w;
    }
    vec4 acc = vec4(0.0);
    for (int b = 0; b < 4; b++)
        for (int a = 0; a < 4; a++) {
            vec2 centre = (i0 + vec2(a - 1, b - 1) + 0.5) / size;  // GL wraps each tap
            acc += wx[a] * wy[b] * textureLod(tex, centre, 0.0);
        }
    return acc;
}

void main() {
    ivec2 px = ivec2(gl_FragCoord.xy);
    ivec2 s = px / 2;
    vec2 sub = vec2(px - 2 * s);
    vec4 a = texelFetch(inputs, ivec2(2 * s.x, s.y), 0);
    vec4 b = texelFetch(inputs, ivec2(2 * s.x + 1, s.y), 0);
    vec2 uv = a.xy + sub.x * a.zw + sub.y * b.xy;
    if (mode == 0) color = textureGrad(tex, uv, a.zw, b.xy);
    else if (mode == 1) color = texture(tex, uv);
    else if (mode == 4) color = textureGrad(tex, a.xy, a.zw, b.xy);
    else color = cubic_taps(a.xy, mode == 3);
}
"""


# --------------------------------------------------------------------------- GL access


class GLFunctions:
    """The few GL entry points moderngl does not wrap, through ``eglGetProcAddress``
    (the context must be current: moderngl's standalone context is)."""

    def __init__(self):
        egl = ctypes.CDLL("libEGL.so.1")
        egl.eglGetProcAddress.restype = ctypes.c_void_p
        egl.eglGetProcAddress.argtypes = [ctypes.c_char_p]
        u, i, p, f = ctypes.c_uint, ctypes.c_int, ctypes.c_void_p, ctypes.c_float

        def get(name, *args, restype=None):
            ptr = egl.eglGetProcAddress(name.encode())
            if not ptr:
                raise OSError(f"no GL entry point {name}")
            return ctypes.CFUNCTYPE(restype, *args)(ptr)

        self.BindTexture = get("glBindTexture", u, u)
        self.TexImage2D = get("glTexImage2D", u, i, i, i, i, i, u, u, p)
        self.TexParameteri = get("glTexParameteri", u, u, i)
        self.TexParameterf = get("glTexParameterf", u, u, f)
        self.TexParameterfv = get("glTexParameterfv", u, u, ctypes.POINTER(f))
        self.GetTexImage = get("glGetTexImage", u, i, u, u, p)
        self.PixelStorei = get("glPixelStorei", u, i)
        self.GetError = get("glGetError", restype=u)

    def clear(self) -> None:
        """Drops errors left by earlier calls (moderngl's included)."""
        for _ in range(16):
            if not self.GetError():
                return

    def check(self, what: str) -> None:
        err = self.GetError()
        if err:
            raise RuntimeError(f"GL error 0x{err:04X} after {what}")


class GLSampler:
    """Uploads a float32 pyramid (RGBA32F, row 0 first: ``t = v``) and draws lookups."""

    def __init__(self, ctx, levels: list[torch.Tensor]):
        import moderngl

        self.ctx, self.gl = ctx, GLFunctions()
        H, W, C = levels[0].shape
        if C != 4:
            raise ValueError(f"GLSampler takes RGBA levels, got {tuple(levels[0].shape)}")
        self.tex = ctx.texture((W, H), 4, dtype="f4")
        self.tex.use(0)
        gl = self.gl
        gl.clear()
        gl.BindTexture(TEXTURE_2D, self.tex.glo)
        for k, lv in enumerate(levels):
            a = np.ascontiguousarray(lv.detach().cpu().numpy().astype(np.float32))
            gl.TexImage2D(TEXTURE_2D, k, RGBA32F, a.shape[1], a.shape[0], 0, RGBA, FLOAT,
                          a.ctypes.data)
        gl.TexParameteri(TEXTURE_2D, BASE_LEVEL, 0)
        gl.TexParameteri(TEXTURE_2D, MAX_LEVEL, len(levels) - 1)
        gl.TexParameterfv(TEXTURE_2D, BORDER_COLOR, (ctypes.c_float * 4)(*BORDER))
        gl.check("uploading the pyramid")
        self.prog = ctx.program(vertex_shader=VERTEX, fragment_shader=FRAGMENT)
        self.prog["tex"] = 0
        self.prog["inputs"] = 1
        self.vbo = ctx.buffer(np.array([-1, -1, 3, -1, -1, 3], np.float32).tobytes())
        self.vao = ctx.vertex_array(self.prog, [(self.vbo, "2f", "p")])
        self._moderngl = moderngl
        self._objects = [self.tex, self.prog, self.vbo, self.vao]

    def draw(self, uv: torch.Tensor, uv_grad: torch.Tensor, *, filter: str, mip: str,
             wrap: str, anisotropy: int = 1, mode: str = "grad") -> torch.Tensor:
        """``uv [N, 2]``, ``uv_grad [N, 4]`` → ``[N, 4]`` float32 as GL samples them.
        ``mode``: ``"grad"`` (textureGrad), ``"implicit"`` (texture() on the quads) or
        ``"cubic"`` / ``"bspline"`` (the GLSL cubic filters, level 0) or
        ``"grad_equal_uv"`` (textureGrad, the same uv on the whole quad)."""
        mgl = self._moderngl
        n = uv.shape[0]
        nx = 64
        ny = -(-n // nx)
        inp = np.zeros((ny * nx, 2, 4), np.float32)
        inp[:n, 0, :2] = uv.detach().cpu().numpy()
        inp[:n, 0, 2:] = uv_grad[:, :2].detach().cpu().numpy()
        inp[:n, 1, :2] = uv_grad[:, 2:].detach().cpu().numpy()
        inputs = self.ctx.texture((2 * nx, ny), 4, inp.reshape(ny, 2 * nx, 4).tobytes(),
                                  dtype="f4")
        inputs.filter = (mgl.NEAREST, mgl.NEAREST)
        fbo = self.ctx.framebuffer([self.ctx.renderbuffer((2 * nx, 2 * ny), 4, dtype="f4")])
        try:
            gl = self.gl
            self.tex.use(0)
            gl.clear()
            gl.BindTexture(TEXTURE_2D, self.tex.glo)
            cubic = mode in ("cubic", "bspline")
            key = ("nearest", "none") if cubic else (filter, mip)
            gl.TexParameteri(TEXTURE_2D, MIN_FILTER, MIN_ENUM[key])
            gl.TexParameteri(TEXTURE_2D, MAG_FILTER, MAG_ENUM[key[0]])
            gl.TexParameteri(TEXTURE_2D, WRAP_S, WRAP_ENUM[wrap])
            gl.TexParameteri(TEXTURE_2D, WRAP_T, WRAP_ENUM[wrap])
            gl.TexParameterf(TEXTURE_2D, MAX_ANISOTROPY, float(anisotropy))
            gl.check("setting the sampler state")
            inputs.use(1)
            self.prog["mode"] = {"grad": 0, "implicit": 1, "cubic": 2, "bspline": 3,
                                 "grad_equal_uv": 4}[mode]
            fbo.use()
            self.vao.render(mgl.TRIANGLES)
            out = np.frombuffer(fbo.read(components=4, dtype="f4"), np.float32)
            out = out.reshape(2 * ny, 2 * nx, 4)[0::2, 0::2].reshape(-1, 4)[:n]
            return torch.from_numpy(out.copy())
        finally:
            fbo.release()
            inputs.release()

    def release(self) -> None:
        for o in self._objects:
            o.release()


# --------------------------------------------------------------------------- inputs


def fast_log2(x: torch.Tensor) -> torch.Tensor:
    """llvmpipe's ``lp_build_fast_log2``: ``⌊log₂ x⌋ + x / 2^⌊log₂ x⌋ − 1`` (piecewise
    linear, exact at powers of two)."""
    m, e = torch.frexp(x.double())  # x = m · 2^e, m ∈ [½, 1)
    return (e - 1).double() + 2 * m - 1


def llvmpipe_lod_bias(uv_grad: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Per sample ``λ_llvmpipe − λ_exact`` for isotropic lookups: llvmpipe computes
    ``ρ²`` exactly in float32 and ``λ = ½ fast_log2(ρ²)``."""
    H, W = size
    g = uv_grad.float()
    px2 = (g[:, 0] * W) ** 2 + (g[:, 1] * H) ** 2
    py2 = (g[:, 2] * W) ** 2 + (g[:, 3] * H) ** 2
    r2 = torch.maximum(px2, py2).clamp_min(torch.finfo(torch.float32).tiny)
    return 0.5 * fast_log2(r2) - 0.5 * torch.log2(r2.double())


def random_inputs(n: int, size: tuple[int, int], seed: int, lo: float = -3.0,
                  hi: float = 4.0) -> tuple[torch.Tensor, torch.Tensor]:
    """float32 ``uv`` in [-1, 2]² and Jacobians with ``ρ`` in ``2^lo..2^hi`` texels."""
    rng = np.random.default_rng(seed)
    H, W = size
    uv = rng.uniform(-1.0, 2.0, (n, 2))
    jac = rng.standard_normal((n, 4))
    jac = jac / np.linalg.norm(jac, axis=1, keepdims=True) * np.sqrt(2)
    jac = jac * np.exp2(rng.uniform(lo, hi, (n, 1))) / np.array([W, H, W, H])
    return (torch.from_numpy(uv.astype(np.float32)), torch.from_numpy(jac.astype(np.float32)))


def random_texture(size: tuple[int, int], seed: int) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    return torch.from_numpy(rng.random((*size, 4)).astype(np.float32))


def smooth_texture(size: tuple[int, int], seed: int) -> torch.Tensor:
    """Sums of low-frequency periodic cosines in [0, 1] (band-limited: filters that
    average the same footprint agree on it)."""
    rng = np.random.default_rng(seed)
    H, W = size
    y, x = np.mgrid[0:H, 0:W] + 0.5
    out = np.zeros((H, W, 4))
    for c in range(4):
        for _ in range(3):
            fx, fy = rng.integers(0, 4, 2)
            out[..., c] += np.cos(2 * np.pi * (fx * x / W + fy * y / H) + rng.random() * 6.3)
    out = 0.5 + 0.5 * out / np.abs(out).max()
    return torch.from_numpy(out.astype(np.float32))


def ours(levels, uv, g, **kw) -> torch.Tensor:
    """Our sampler in float64 on the same float32 inputs."""
    lv = [t.double() for t in levels]
    border = torch.tensor(BORDER, dtype=torch.float64)
    return sample(lv, uv.double(), g.double(), border=border, **kw)


def compare_isotropic(glsamp: GLSampler, levels, uv, g, filter, mip, wrap):
    """``(max, mean)`` of |GL − ours| with llvmpipe's λ, and with the exact λ."""
    size = tuple(levels[0].shape[:2])
    got = glsamp.draw(uv, g, filter=filter, mip=mip, wrap=wrap).double()
    emu = ours(levels, uv, g, filter=filter, mip=mip, wrap=wrap,
               lod_bias=llvmpipe_lod_bias(g, size))
    exact = ours(levels, uv, g, filter=filter, mip=mip, wrap=wrap)
    d_emu, d_exact = (got - emu).abs(), (got - exact).abs()
    return d_emu, d_exact, got, exact


# --------------------------------------------------------------------------- tests


N_SAMPLES = 2048
SIZE = (13, 10)  # non-square, non-power-of-two: levels 13×10, 6×5, 3×2, 1×1
SMOOTH_SIZE = (64, 48)


@pytest.fixture(scope="module")
def random_pyramid(gl_ctx):
    levels = build_mips(random_texture(SIZE, 0))
    glsamp = GLSampler(gl_ctx, levels)
    yield levels, glsamp
    glsamp.release()


@pytest.fixture(scope="module")
def smooth_pyramid(gl_ctx):
    levels = build_mips(smooth_texture(SMOOTH_SIZE, 1))
    glsamp = GLSampler(gl_ctx, levels)
    yield levels, glsamp
    glsamp.release()


def subtexel_precision(glsamp_factory) -> float:
    """Max error, in texels, of GL's bilinear position on a linear ramp (61 texels: the
    texel coordinate ``u·W − ½`` rounds)."""
    W = 61
    ramp = torch.arange(W, dtype=torch.float32).view(1, W, 1).expand(4, W, 4).contiguous()
    glsamp = glsamp_factory([ramp])
    try:
        u = torch.linspace(0.6 / W, (W - 0.6) / W, 4096)
        uv = torch.stack([u, torch.full_like(u, 0.5)], 1)
        got = glsamp.draw(uv, torch.zeros(len(u), 4), filter="linear", mip="none",
                          wrap="clamp")[:, 0].double()
        return float((got - (u.double() * W - 0.5)).abs().max())
    finally:
        glsamp.release()


@pytest.mark.gl
def test_subtexel_precision_of_float_textures(gl_ctx):
    prec = subtexel_precision(lambda lv: GLSampler(gl_ctx, lv))
    if not is_llvmpipe(gl_ctx):  # 8-bit sub-texel weights elsewhere
        assert prec < 1.0 / 128, prec
        return
    # float32 filtering: a few ulp of the texel coordinate (~61·6e-8), no 8-bit weights
    assert prec < 2e-5, prec


# Tolerances from the measurements above: filtering in float32 of values in [0, 1] leaves
# |Δ| ≤ ~7e-7 (measured max 6.6e-7 over all isotropic modes); 4e-6 leaves headroom for
# other CPUs' rounding. Nearest lookups may flip where uv lies within GL's coordinate
# rounding of a texel boundary: allow 0.5 % of samples.
ISO_TOL = 4e-6
FLIP_FRACTION = 0.005
# The exact-λ difference is llvmpipe's log₂ approximation: |Δλ| ≤ 0.0431, so a blend
# moves by at most 0.0431 · |τ₁ − τ₂| (≤ 0.0431 for values in [0, 1]).
LOG2_APPROX = 0.0431


# Other GL implementations (hardware) filter with 8-bit sub-texel weights and their own
# λ approximation: there only these looser bounds are checked.
OTHER_GL_TOL = 2.0 / 256
OTHER_GL_MIP_TOL = 0.1


def is_llvmpipe(ctx) -> bool:
    return "llvmpipe" in ctx.info["GL_RENDERER"]


@pytest.mark.gl
@pytest.mark.parametrize("filter,mip,wrap",
                         list(itertools.product(GL_FILTERS, GL_MIPS, GL_WRAPS)))
def test_isotropic_lookups_match_gl(gl_ctx, random_pyramid, filter, mip, wrap):
    levels, glsamp = random_pyramid
    uv, g = random_inputs(N_SAMPLES, SIZE, 10)
    d_emu, d_exact, _, _ = compare_isotropic(glsamp, levels, uv, g, filter, mip, wrap)
    if not is_llvmpipe(gl_ctx):
        per = d_exact.max(1).values
        tol = OTHER_GL_MIP_TOL if mip == "linear" else OTHER_GL_TOL
        assert (per > tol).float().mean() <= 0.02, float(per.max())
        return
    per_sample = d_emu.max(1).values
    assert (per_sample > ISO_TOL).float().mean() <= FLIP_FRACTION, float(per_sample.max())
    if filter == "linear":
        assert float(per_sample.max()) <= ISO_TOL
    if mip == "linear":
        assert float(d_exact.max()) <= LOG2_APPROX + ISO_TOL
    else:  # level switches at λ = k + ½ move by the approximation: rare, whole levels
        assert (d_exact.max(1).values > ISO_TOL).float().mean() < 0.02


@pytest.mark.gl
@pytest.mark.parametrize("kind,wrap", list(itertools.product(("cubic", "bspline"),
                                                             GL_WRAPS)))
def test_cubic_filters_match_glsl_with_gl_wrapping(random_pyramid, kind, wrap):
    levels, glsamp = random_pyramid
    uv, g = random_inputs(N_SAMPLES, SIZE, 11)
    got = glsamp.draw(uv, g, filter="nearest", mip="none", wrap=wrap, mode=kind).double()
    want = ours(levels[:1], uv, g, filter=kind, mip="none", wrap=wrap)
    # 16 taps in float32, Catmull-Rom weights up to ~1.1 in magnitude
    assert float((got - want).abs().max()) < 1e-5


def anisotropic_inputs(n: int, size: tuple[int, int], seed: int
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """Footprints of 0.5–8 texels, the x axis stretched 1–16× more."""
    uv, g = random_inputs(n, size, seed, -1.0, 3.0)
    stretch = torch.exp2(torch.from_numpy(np.random.default_rng(seed + 1).uniform(
        0.0, 4.0, (n, 1))).float())
    return uv, torch.cat([g[:, :2] * stretch, g[:, 2:]], 1)


def footprint_average(tex: torch.Tensor, uv: torch.Tensor, uv_grad: torch.Tensor,
                      k: int = 16, wrap: str = "repeat") -> torch.Tensor:
    """The ideal box-filtered pixel: the mean of the bilinear texture over the pixel's
    parallelogram footprint ``uv + a ∂uv/∂x + b ∂uv/∂y``, ``a, b ∈ (−½, ½)`` (k² points)."""
    a = (torch.arange(k, dtype=torch.float64) + 0.5) / k - 0.5
    A, B = torch.meshgrid(a, a, indexing="ij")
    g = uv_grad.double()
    pts = (uv.double()[:, None] + A.reshape(1, -1, 1) * g[:, None, 0:2]
           + B.reshape(1, -1, 1) * g[:, None, 2:4])
    out = sample(tex.double(), pts.reshape(-1, 2), filter="linear", wrap=wrap)
    return out.view(len(uv), k * k, -1).mean(1)


def anisotropic_errors(glsamp: GLSampler, levels, uv, g, filter, mip, aniso, truth):
    """Mean |· − footprint average| of GL and ours, isotropic and anisotropic, and the
    mean |GL − ours| of the anisotropic lookups."""
    gl_iso = glsamp.draw(uv, g, filter=filter, mip=mip, wrap="repeat").double()
    gl_an = glsamp.draw(uv, g, filter=filter, mip=mip, wrap="repeat", anisotropy=aniso,
                        mode="implicit").double()
    our_iso = ours(levels, uv, g, filter=filter, mip=mip, wrap="repeat")
    our_an = ours(levels, uv, g, filter=filter, mip=mip, wrap="repeat",
                  max_anisotropy=aniso)

    def err(x):
        return float((x - truth).abs().mean())

    return {"gl_iso": err(gl_iso), "gl_aniso": err(gl_an), "ours_iso": err(our_iso),
            "ours_aniso": err(our_an), "gl_vs_ours": float((gl_an - our_an).abs().mean()),
            "gl_vs_ours_max": float((gl_an - our_an).abs().max())}


@pytest.fixture(scope="module")
def aniso_case(smooth_pyramid):
    levels, glsamp = smooth_pyramid
    uv, g = anisotropic_inputs(N_SAMPLES, SMOOTH_SIZE, 12)
    return levels, glsamp, uv, g, footprint_average(levels[0], uv, g)


# Measured on this GL (mean |Δ| to the footprint average, smooth texture): isotropic
# 0.044–0.053 (GL and ours alike), llvmpipe's EWA 0.023 (whatever the filter, mip mode or
# maximum), ours 0.012–0.020 at 4 probes and 0.007–0.013 at 16; GL's EWA and our probes
# differ by 0.024–0.029 on average.
@pytest.mark.gl
@pytest.mark.parametrize("filter,mip,aniso", list(itertools.product(
    GL_FILTERS, GL_MIPS, (4, 16))))
def test_anisotropic_lookups_against_gl_and_the_footprint_average(aniso_case, filter, mip,
                                                                  aniso):
    """GL's anisotropic filter is implementation-defined (llvmpipe: an EWA Gaussian over
    the quad's implicit derivatives; the extension allows it), so the check is against
    the quantity both approximate, the mean of the texture over the pixel's footprint:
    both anisotropic filters must approach it clearly better than isotropic filtering,
    ours and GL's isotropic lookups must agree on it, and GL and ours stay within the
    measured distance of each other."""
    levels, glsamp, uv, g, truth = aniso_case
    e = anisotropic_errors(glsamp, levels, uv, g, filter, mip, aniso, truth)
    assert abs(e["ours_iso"] - e["gl_iso"]) < 0.002, e
    assert e["gl_aniso"] < 0.75 * e["gl_iso"], e
    if mip != "none":  # without a pyramid each probe still aliases within its λ' > 0
        assert e["ours_aniso"] < (0.5 if aniso == 4 else 0.35) * e["ours_iso"], e
    assert e["gl_vs_ours"] < 0.04, e  # measured 0.024–0.032 (llvmpipe)


@pytest.mark.gl
def test_gl_ignores_explicit_derivatives_when_anisotropic(smooth_pyramid):
    """The reason the anisotropic comparison uses implicit derivatives: with anisotropy
    on, this GL's ``textureGrad`` with equal coordinates over the quad returns the
    magnified lookup whatever the explicit derivatives say."""
    if not is_llvmpipe(gl_utils.require_gl_context()):
        pytest.skip("a property of llvmpipe's anisotropic filter")
    levels, glsamp = smooth_pyramid
    uv, g = random_inputs(512, SMOOTH_SIZE, 13, 1.0, 3.0)  # minified 2–8×
    got = glsamp.draw(uv, g, filter="linear", mip="linear", wrap="repeat", anisotropy=16,
                      mode="grad_equal_uv").double()
    magnified = ours(levels[:1], uv, g, filter="linear", mip="none", wrap="repeat")
    minified = ours(levels, uv, g, filter="linear", mip="linear", wrap="repeat")
    assert float((got - magnified).abs().mean()) < 0.2 * float((magnified - minified)
                                                                .abs().mean())
