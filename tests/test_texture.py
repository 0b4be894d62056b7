"""``ops.texture``: ``sample``, ``build_mips`` and the fit's sparse operators
(``bilinear_operator``, ``mip_operator``; the reference's unfactored ``texture_operator``)
against the OpenGL 4.5 / EXT_texture_filter_anisotropic loop reference (forward and
backward, every mode combination), ``torch.nn.functional.grid_sample`` where the two
define the same lookup, and autograd's numerical gradients.
"""

from __future__ import annotations

import itertools
import math

import pytest
import torch
import torch.nn.functional as F

from invrender.ops import texture, texture_kernel
from invrender.ops.texture import (
    FILTERS,
    MIPS,
    WRAPS,
    LinearOperator,
    bilinear_operator,
    build_mips,
    max_minification,
    mip_operator,
    mip_sizes,
    mip_table,
    sample,
)
from tests.reference.texture_reference import (
    build_mips_reference,
    sample_reference,
    sample_reference_full,
    texture_operator,
)

GL_FILTERS = ("nearest", "linear")
GL_WRAPS = ("repeat", "mirror", "clamp")


@pytest.fixture(autouse=True, params=["kernel", "torch"])
def lookups(request, monkeypatch):
    """Every test runs on both implementations of the lookups: the fused CPU kernel
    (``ops.texture_kernel``, skipped where it does not build) and the PyTorch one (its
    fallback, and the path on other devices)."""
    if request.param == "kernel":
        if not texture_kernel.available():
            pytest.skip(f"texture kernel unavailable: {texture_kernel._failed}")
    else:
        monkeypatch.setattr(texture, "_USE_KERNEL", False)
    return request.param


def random_uv(n: int, seed: int, lo: float = -1.3, hi: float = 2.4) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return lo + (hi - lo) * torch.rand(n, 2, generator=g, dtype=torch.float64)


def random_tex(h: int, w: int, c: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(h, w, c, generator=g, dtype=torch.float64)


def random_uv_grad(n: int, size: tuple[int, int], seed: int, lo: float = -3.0,
                   hi: float = 3.5) -> torch.Tensor:
    """Random Jacobians whose footprint ``ρ`` spans magnification (``2^lo`` texels per
    pixel) to beyond the last level (``2^hi``), with random anisotropy and orientation."""
    g = torch.Generator().manual_seed(seed)
    H, W = size
    scale = torch.exp2(lo + (hi - lo) * torch.rand(n, 1, generator=g, dtype=torch.float64))
    jac = torch.randn(n, 4, generator=g, dtype=torch.float64)
    jac = jac / jac.norm(dim=1, keepdim=True) * math.sqrt(2)
    return jac * scale / torch.tensor([W, H, W, H], dtype=torch.float64)


def smooth_components(uv: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """``[N, 2]``: where the bilinear interpolant is differentiable in ``u`` (``v``):
    ``u·W − ½`` (``v·H − ½``) not an integer. At those kinks (texel centres) the
    ``grid_sample``-based lookup returns one of the two one-sided derivatives, decided by
    rounding; the reference always the right-sided one (its ``⌊·⌋``)."""
    H, W = size
    x = uv.detach() * torch.tensor([W, H], dtype=uv.dtype) - 0.5
    return (x - torch.round(x)).abs() > 1e-9


def _grads(out, inputs, cot):
    return torch.autograd.grad(out, inputs, cot, allow_unused=True)


def _close(a, b, atol):
    if a is None and b is None:
        return True
    a = torch.zeros_like(b) if a is None else a
    b = torch.zeros_like(a) if b is None else b
    return torch.allclose(a, b, rtol=0, atol=atol)


# --------------------------------------------------------------------------- level 0 only


@pytest.mark.parametrize("filter,wrap", list(itertools.product(GL_FILTERS, GL_WRAPS)))
def test_matches_gl_reference_forward_and_backward(filter, wrap):
    H, W, C = 5, 7, 3  # non-square, non-power-of-two
    tex = random_tex(H, W, C, 1)
    uv = random_uv(40, 2)
    # Exact texel boundaries and centres, inside and outside [0, 1].
    edges = torch.tensor([[3 / W, 2 / H], [0.0, 0.0], [1.0, 1.0], [-2 / W, 7 / H],
                          [0.5 / W, 1.5 / H], [(W + 0.5) / W, -0.5 / H]], dtype=torch.float64)
    uv = torch.cat([uv, edges])
    tex_a, uv_a = tex.clone().requires_grad_(True), uv.clone().requires_grad_(True)
    tex_b, uv_b = tex.clone().requires_grad_(True), uv.clone().requires_grad_(True)
    got = sample(tex_a, uv_a, filter=filter, wrap=wrap)
    want = sample_reference(tex_b, uv_b, filter, wrap)
    assert got.shape == want.shape == (len(uv), C)
    assert torch.allclose(got, want, rtol=0, atol=1e-12)

    cot = torch.randn(got.shape, generator=torch.Generator().manual_seed(3),
                      dtype=torch.float64)
    g_tex_a, g_uv_a = torch.autograd.grad(got, (tex_a, uv_a), cot, allow_unused=True)
    g_tex_b, g_uv_b = torch.autograd.grad(want, (tex_b, uv_b), cot, allow_unused=True)
    assert torch.allclose(g_tex_a, g_tex_b, atol=1e-12)
    assert g_tex_a.abs().sum() > 0
    if filter == "nearest":
        assert g_uv_b is None  # the reference does not depend on uv continuously
        assert g_uv_a is None or torch.all(g_uv_a == 0)
    else:
        ok = smooth_components(uv, (H, W))
        assert torch.allclose(g_uv_a[ok], g_uv_b[ok], atol=1e-10)
        assert g_uv_a.abs().max() > 1e-3


@pytest.mark.parametrize("filter,wrap", list(itertools.product(FILTERS, WRAPS)))
def test_level0_every_filter_and_wrap_with_exact_edges(filter, wrap):
    """Cubic filters and ``"border"`` too, at exact texel centres and boundaries."""
    H, W, C = 4, 6, 2
    tex = random_tex(H, W, C, 4)
    i = torch.arange(-2, 2 * W + 3, dtype=torch.float64)
    j = torch.arange(-2, 2 * H + 3, dtype=torch.float64)
    edges = torch.stack(torch.meshgrid(i / (2 * W), j / (2 * H), indexing="ij"), -1)
    uv = torch.cat([random_uv(20, 5), edges.reshape(-1, 2)[::3]])
    border = torch.tensor([0.25, -0.5], dtype=torch.float64)
    ins_a = [t.clone().requires_grad_(True) for t in (tex, uv, border)]
    ins_b = [t.clone().requires_grad_(True) for t in (tex, uv, border)]
    got = sample(ins_a[0], ins_a[1], filter=filter, wrap=wrap, border=ins_a[2])
    want = sample_reference_full([ins_b[0]], ins_b[1], None, filter=filter, mip="none",
                                 wrap=wrap, border=ins_b[2])
    assert torch.allclose(got, want, rtol=0, atol=1e-12)
    cot = torch.randn(got.shape, generator=torch.Generator().manual_seed(6),
                      dtype=torch.float64)
    ga, gb = _grads(got, ins_a, cot), _grads(want, ins_b, cot)
    assert _close(ga[0], gb[0], 1e-10) and _close(ga[2], gb[2], 1e-10)
    if filter == "linear":  # C0 only: compare where the derivative is unique
        ok = smooth_components(uv, (H, W))
        assert torch.allclose(ga[1][ok], gb[1][ok], atol=1e-10)
    else:  # cubic filters are C1 (Catmull-Rom) / C2 (B-spline): unique everywhere
        assert _close(ga[1], gb[1], 1e-10)


# --------------------------------------------------------------------------- pyramid


@pytest.mark.parametrize("size", [(8, 8), (7, 5), (1, 6), (5, 1), (9, 12), (3, 3)])
def test_build_mips_matches_reference_and_gl_sizes(size):
    H, W = size
    tex = random_tex(H, W, 2, 7)
    a = tex.clone().requires_grad_(True)
    b = tex.clone().requires_grad_(True)
    got = build_mips(a)
    want = build_mips_reference(b)
    sizes = mip_sizes(size)
    assert [tuple(t.shape[:2]) for t in got] == sizes
    assert len(sizes) == math.floor(math.log2(max(H, W))) + 1
    h, w = H, W
    for k, s in enumerate(sizes):  # GL: max(1, ⌊size / 2^k⌋)
        assert s == (max(1, H >> k), max(1, W >> k))
        h, w = max(1, h // 2), max(1, w // 2)
    for x, y in zip(got, want, strict=True):
        assert torch.allclose(x, y, atol=1e-14)
        assert torch.allclose(x.mean((0, 1)), tex.mean((0, 1)), atol=1e-12)  # area weights
    cots = [torch.randn(t.shape, dtype=torch.float64,
                        generator=torch.Generator().manual_seed(k)) for k, t in enumerate(got)]
    loss_a = sum((x * c).sum() for x, c in zip(got, cots, strict=True))
    loss_b = sum((y * c).sum() for y, c in zip(want, cots, strict=True))
    (ga,) = torch.autograd.grad(loss_a, a)
    (gb,) = torch.autograd.grad(loss_b, b)
    assert torch.allclose(ga, gb, atol=1e-12)


def test_build_mips_batched_and_max_levels():
    tex = random_tex(6, 10, 3, 8)
    batch = torch.stack([tex, 2 * tex])
    lv = build_mips(batch, max_levels=3)
    assert [tuple(t.shape) for t in lv] == [(2, 6, 10, 3), (2, 3, 5, 3), (2, 1, 2, 3)]
    single = build_mips(tex, max_levels=3)
    for b, s in zip(lv, single, strict=True):
        assert torch.allclose(b[0], s) and torch.allclose(b[1], 2 * s)


# --------------------------------------------------------------------------- all modes


MODES = list(itertools.product(FILTERS, MIPS, WRAPS, (1, 4)))


@pytest.mark.parametrize("filter,mip,wrap,aniso", MODES)
def test_matches_reference_every_mode(filter, mip, wrap, aniso):
    """Forward and backward (random cotangents) with respect to the base texture (through
    the pyramid), uv, uv_grad and the border colour; footprints from magnified to beyond
    the last level, non-square non-power-of-two texture (levels 7×5, 3×2, 1×1)."""
    H, W, C = 7, 5, 2
    n = 10 if filter in ("cubic", "bspline") else 16
    tex = random_tex(H, W, C, 11)
    uv = random_uv(n, 12)
    g = random_uv_grad(n, (H, W), 13)
    border = torch.tensor([0.3, 0.7], dtype=torch.float64)
    ins_a = [t.clone().requires_grad_(True) for t in (tex, uv, g, border)]
    ins_b = [t.clone().requires_grad_(True) for t in (tex, uv, g, border)]
    got = sample(build_mips(ins_a[0]), ins_a[1], ins_a[2], filter=filter, mip=mip, wrap=wrap,
                 border=ins_a[3], max_anisotropy=aniso)
    want = sample_reference_full(build_mips_reference(ins_b[0]), ins_b[1], ins_b[2],
                                 filter=filter, mip=mip, wrap=wrap, border=ins_b[3],
                                 max_anisotropy=aniso)
    assert torch.allclose(got, want, rtol=0, atol=1e-11)
    cot = torch.randn(got.shape, generator=torch.Generator().manual_seed(14),
                      dtype=torch.float64)
    ga, gb = _grads(got, ins_a, cot), _grads(want, ins_b, cot)
    for name, a, b in zip(("tex", "uv", "uv_grad", "border"), ga, gb, strict=True):
        assert _close(a, b, 1e-9), name
    if filter == "nearest":
        assert ga[1] is None or torch.all(ga[1] == 0)
    else:
        assert ga[1].abs().max() > 1e-3


@pytest.mark.parametrize("filter,mip,aniso,lod", [
    ("linear", "linear", 16, "gl"), ("linear", "linear", 1, "area"),
    ("cubic", "nearest", 4, "area"), ("nearest", "linear", 16, "area"),
    ("bspline", "linear", 16, "gl")])
def test_matches_reference_anisotropy_16_area_lod_and_per_sample_bias(filter, mip, aniso,
                                                                      lod):
    H, W, C = 9, 6, 2
    n = 10
    tex = random_tex(H, W, C, 21)
    uv = random_uv(n, 22)
    # strongly anisotropic footprints: one axis stretched up to 40×
    g = random_uv_grad(n, (H, W), 23, -2.0, 2.0)
    stretch = torch.exp2(torch.rand(n, 1, generator=torch.Generator().manual_seed(24),
                                    dtype=torch.float64) * 5.3)
    g = torch.cat([g[:, :2] * stretch, g[:, 2:]], 1)
    bias = torch.linspace(-1.0, 1.5, n, dtype=torch.float64)
    ins_a = [t.clone().requires_grad_(True) for t in (tex, uv, g)]
    ins_b = [t.clone().requires_grad_(True) for t in (tex, uv, g)]
    got = sample(build_mips(ins_a[0]), ins_a[1], ins_a[2], filter=filter, mip=mip,
                 wrap="repeat", max_anisotropy=aniso, lod_bias=bias, lod=lod)
    want = sample_reference_full(build_mips_reference(ins_b[0]), ins_b[1], ins_b[2],
                                 filter=filter, mip=mip, wrap="repeat", max_anisotropy=aniso,
                                 lod_bias=bias, lod=lod)
    assert torch.allclose(got, want, rtol=0, atol=1e-11)
    cot = torch.randn(got.shape, generator=torch.Generator().manual_seed(25),
                      dtype=torch.float64)
    for a, b in zip(_grads(got, ins_a, cot), _grads(want, ins_b, cot), strict=True):
        assert _close(a, b, 1e-9)


def test_lod_selection_at_known_footprints():
    """ρ = 2^k texels per pixel exactly: λ = k. NEAREST_MIPMAP picks level ⌈λ + ½⌉ − 1,
    LINEAR_MIPMAP blends ⌊λ⌋ and ⌊λ⌋ + 1; a constant-per-level pyramid shows which."""
    H = W = 16
    levels = [torch.full((max(1, H >> k), max(1, W >> k), 1), float(k), dtype=torch.float64)
              for k in range(5)]
    lam = torch.tensor([-1.0, 0.0, 0.25, 0.5, 0.75, 1.0, 1.5, 2.3, 3.9, 4.0, 6.0],
                       dtype=torch.float64)
    rho = torch.exp2(lam)
    g = torch.stack([rho / W, torch.zeros_like(rho), torch.zeros_like(rho), rho / H], 1)
    uv = torch.full((len(lam), 2), 0.4, dtype=torch.float64)
    near = sample(levels, uv, g, filter="nearest", mip="nearest")[:, 0]
    lin = sample(levels, uv, g, filter="nearest", mip="linear")[:, 0]
    none = sample(levels, uv, g, filter="nearest", mip="none")[:, 0]
    want_near = [0, 0, 0, 0, 1, 1, 1, 2, 4, 4, 4]
    want_lin = [0, 0, 0.25, 0.5, 0.75, 1.0, 1.5, 2.3, 3.9, 4.0, 4.0]
    assert near.tolist() == want_near
    assert torch.allclose(lin, torch.tensor(want_lin, dtype=torch.float64), atol=1e-12)
    assert torch.all(none == 0)
    # lod_bias shifts λ; "area" uses √(|det J|): here equal to ρ for isotropic footprints
    biased = sample(levels, uv, g, filter="nearest", mip="linear", lod_bias=1.0)[:, 0]
    assert torch.allclose(biased, (lam + 1).clamp(0, 4), atol=1e-12)
    area = sample(levels, uv, g, filter="nearest", mip="linear", lod="area")[:, 0]
    assert torch.allclose(area, lin, atol=1e-12)


def test_anisotropic_probe_count_and_isotropic_equivalence():
    """A 1×8 footprint: N = 8 probes at λ' = log₂(8/8) = 0 (level 0, each probe a plain
    lookup) spread along x; capped at 4: λ' = 1. Isotropic footprints: every
    max_anisotropy gives the isotropic lookup."""
    H, W, C = 32, 32, 1
    tex = random_tex(H, W, C, 31)
    mips = build_mips(tex)
    uv = torch.tensor([[0.37, 0.61]], dtype=torch.float64)
    g = torch.tensor([[8.0 / W, 0.0, 0.0, 1.0 / H]], dtype=torch.float64)
    got = sample(mips, uv, g, mip="linear", max_anisotropy=16, wrap="repeat")
    offs = torch.arange(1, 9, dtype=torch.float64) / 9 - 0.5
    probes = uv + offs[:, None] * g[:, :2]
    want = sample(tex, probes, wrap="repeat").mean(0, keepdim=True)
    assert torch.allclose(got, want, atol=1e-12)
    got4 = sample(mips, uv, g, mip="linear", max_anisotropy=4, wrap="repeat")
    offs4 = torch.arange(1, 5, dtype=torch.float64) / 5 - 0.5
    probes4 = uv + offs4[:, None] * g[:, :2]
    want4 = sample([mips[1]], probes4, wrap="repeat").mean(0, keepdim=True)  # λ' = log₂ 2
    assert torch.allclose(got4, want4, atol=1e-12)
    iso = random_uv_grad(30, (H, W), 32)
    iso = torch.stack([iso[:, 0], iso[:, 1], -iso[:, 1], iso[:, 0]], 1)  # rotation·scale
    uvs = random_uv(30, 33)
    a1 = sample(mips, uvs, iso, mip="linear", max_anisotropy=1)
    a16 = sample(mips, uvs, iso, mip="linear", max_anisotropy=16)
    assert torch.allclose(a1, a16, atol=1e-12)


def test_degenerate_footprints_are_finite():
    """Zero or one-dimensional derivatives: level 0 / the largest N, no NaN anywhere."""
    tex = random_tex(8, 8, 2, 41).requires_grad_(True)
    uv = random_uv(4, 42).requires_grad_(True)
    g = torch.tensor([[0.0, 0.0, 0.0, 0.0], [0.3, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 2.0],
                      [1e-30, 0.0, 0.0, 1e-30]], dtype=torch.float64, requires_grad=True)
    for aniso in (1, 16):
        for lod in ("gl", "area"):
            out = sample(tex, uv, g, mip="linear", max_anisotropy=aniso, lod=lod)
            grads = torch.autograd.grad(out.sum(), (tex, uv, g))
            assert torch.isfinite(out).all()
            assert all(torch.isfinite(x).all() for x in grads)


# --------------------------------------------------------------------------- gradcheck


@pytest.mark.parametrize("filter,mip,wrap,aniso", [
    ("linear", "none", "repeat", 1), ("linear", "linear", "mirror", 4),
    ("linear", "nearest", "border", 1), ("cubic", "linear", "clamp", 4),
    ("bspline", "linear", "repeat", 1), ("cubic", "none", "border", 1)])
def test_gradcheck(filter, mip, wrap, aniso):
    """float64 numerical gradients w.r.t. the base texture (through the pyramid), uv and
    uv_grad."""
    tex = random_tex(4, 5, 2, 51).requires_grad_(True)
    uv = random_uv(6, 52).requires_grad_(True)
    g = random_uv_grad(6, (4, 5), 53, -1.0, 2.0).requires_grad_(True)

    def f(t, c, d):
        return sample(build_mips(t), c, d, filter=filter, mip=mip, wrap=wrap,
                      max_anisotropy=aniso, border=0.4)

    assert torch.autograd.gradcheck(f, (tex, uv, g), eps=1e-7, atol=1e-6)


@pytest.mark.parametrize("wrap", GL_WRAPS)
def test_gradcheck_nearest_texture(wrap):
    uv = random_uv(12, 23)
    tex = random_tex(3, 5, 2, 24).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: sample(t, uv, filter="nearest", wrap=wrap),
                                    (tex,), eps=1e-6, atol=1e-8)


@pytest.mark.parametrize("wrap", WRAPS)
def test_nearest_has_zero_uv_gradient(wrap):
    tex = random_tex(4, 4, 3, 31).requires_grad_(True)
    uv = random_uv(20, 32).requires_grad_(True)
    out = sample(tex, uv, filter="nearest", wrap=wrap)
    (g,) = torch.autograd.grad(out.sum(), uv, allow_unused=True)
    assert g is None or torch.all(g == 0)
    # ... while linear at the same points has a nonzero one.
    (g_lin,) = torch.autograd.grad(sample(tex, uv, filter="linear", wrap=wrap).sum(), uv)
    assert g_lin.abs().max() > 1e-2


# --------------------------------------------------------------------------- shapes, dtypes


@pytest.mark.parametrize("wrap", WRAPS)
def test_leading_dims_and_float32(wrap):
    tex = random_tex(4, 6, 2, 5)
    uv = random_uv(24, 6)
    flat = sample(tex, uv, wrap=wrap)
    shaped = sample(tex, uv.view(2, 3, 4, 2), wrap=wrap)
    assert shaped.shape == (2, 3, 4, 2)
    assert torch.equal(shaped.reshape(-1, 2), flat)
    f32 = sample(tex.float(), uv.float(), wrap=wrap)
    assert f32.dtype == torch.float32
    assert torch.allclose(f32.double(), flat, atol=2e-5)


@pytest.mark.parametrize("filter,mip,wrap,aniso", [
    ("linear", "linear", "repeat", 4), ("linear", "nearest", "border", 1),
    ("cubic", "linear", "mirror", 1), ("nearest", "linear", "clamp", 16),
    ("linear", "none", "clamp", 1)])
def test_batched_texture_equals_per_item(filter, mip, wrap, aniso):
    B, H, W, C = 3, 6, 9, 2
    tex = torch.stack([random_tex(H, W, C, 60 + b) for b in range(B)])
    uv = torch.stack([random_uv(15, 70 + b) for b in range(B)]).view(B, 3, 5, 2)
    g = torch.stack([random_uv_grad(15, (H, W), 80 + b) for b in range(B)]).view(B, 3, 5, 4)
    out = sample(tex, uv, g, filter=filter, mip=mip, wrap=wrap, max_anisotropy=aniso,
                 border=0.5)
    assert out.shape == (B, 3, 5, C)
    for b in range(B):
        one = sample(tex[b], uv[b], g[b], filter=filter, mip=mip, wrap=wrap,
                     max_anisotropy=aniso, border=0.5)
        assert torch.allclose(out[b], one, atol=1e-12)
    f32 = sample(tex.float(), uv.float(), g.float(), filter=filter, mip=mip, wrap=wrap,
                 max_anisotropy=aniso, border=0.5)
    assert f32.dtype == torch.float32
    # float32 texel coordinates: ~1e-4 texel; nearest may flip at a boundary
    err = (f32.double() - out).abs()
    assert (err > 2e-3).float().mean() < (0.05 if filter == "nearest" else 1e-9)


def test_texel_centres_and_the_uv_convention():
    H, W = 3, 5
    tex = torch.arange(H * W, dtype=torch.float64).view(H, W, 1)
    i, j = torch.meshgrid(torch.arange(H, dtype=torch.float64),
                          torch.arange(W, dtype=torch.float64), indexing="ij")
    uv = torch.stack([(j + 0.5) / W, (i + 0.5) / H], -1)
    for wrap in WRAPS:
        for filter in FILTERS:
            got = sample(tex, uv, filter=filter, wrap=wrap)
            if filter in ("nearest", "linear", "cubic"):  # interpolating filters
                assert torch.allclose(got, tex, rtol=0, atol=1e-12), (wrap, filter)
    # uv (0.5, 0.01) reads row 0, (0.01, 0.5) column 0 (v down, u right).
    row0 = sample(tex, torch.tensor([[0.5, 0.01]]), filter="nearest", wrap="clamp")
    col0 = sample(tex, torch.tensor([[0.01, 0.5]]), filter="nearest", wrap="clamp")
    assert row0.item() == tex[0, W // 2, 0] and col0.item() == tex[H // 2, 0, 0]


def test_cubic_reproduces_polynomials():
    """Away from the edges Catmull-Rom reproduces linear and quadratic ramps exactly
    (it interpolates and has second-order accuracy); the B-spline reproduces linear ones."""
    H, W = 6, 10
    x = torch.arange(W, dtype=torch.float64) + 0.5
    lin = (2 * x - 3).expand(H, W)[..., None]
    quad = (0.1 * x * x).expand(H, W)[..., None]
    u = torch.linspace(2.0 / W, (W - 2.0) / W, 37, dtype=torch.float64)
    uv = torch.stack([u, torch.full_like(u, 0.5)], -1)
    xs = u * W
    for kind in ("cubic", "bspline"):
        assert torch.allclose(sample(lin, uv, filter=kind, wrap="clamp")[:, 0], 2 * xs - 3,
                              atol=1e-12)
    assert torch.allclose(sample(quad, uv, filter="cubic", wrap="clamp")[:, 0],
                          0.1 * xs * xs, atol=1e-12)


# --------------------------------------------------------------------------- grid_sample


GRID_PADDING = {"clamp": "border", "mirror": "reflection", "border": "zeros"}


@pytest.mark.parametrize("filter,wrap", list(itertools.product(GL_FILTERS, GRID_PADDING)))
def test_matches_grid_sample(filter, wrap):
    """``grid_sample(align_corners=False)``: ``x = 2u − 1`` (−1 the left edge of column
    0), ``y = 2v − 1`` (−1 the top edge of row 0), ``[1, C, H, W]`` input. ``border``
    clamps the coordinate into ``[0, W − 1]`` texel centres, which is ``CLAMP_TO_EDGE``;
    ``reflection`` reflects about the edges ``−½`` and ``W − ½`` with period ``2W``,
    which for both filters is ``MIRRORED_REPEAT``; ``zeros`` reads 0 outside, which is
    ``CLAMP_TO_BORDER`` with a zero border colour. ``nearest`` rounds ``u·W − ½`` where
    GL floors ``u·W``: the same except at exact texel boundaries, which random uv avoid.
    """
    H, W, C = 6, 9, 2
    tex = random_tex(H, W, C, 11)
    uv = random_uv(600, 12, -1.6, 2.7)
    tex_a, uv_a = tex.clone().requires_grad_(True), uv.clone().requires_grad_(True)
    tex_b, uv_b = tex.clone().requires_grad_(True), uv.clone().requires_grad_(True)
    got = sample(tex_a, uv_a, filter=filter, wrap=wrap)
    grid = (2.0 * uv_b - 1.0).view(1, -1, 1, 2)
    mode = "bilinear" if filter == "linear" else "nearest"
    want = F.grid_sample(tex_b.permute(2, 0, 1)[None], grid, mode=mode,
                         padding_mode=GRID_PADDING[wrap], align_corners=False)
    want = want[0, :, :, 0].T
    assert torch.allclose(got, want, atol=1e-12)
    cot = torch.randn(got.shape, generator=torch.Generator().manual_seed(13),
                      dtype=torch.float64)
    g_tex_a, g_uv_a = torch.autograd.grad(got, (tex_a, uv_a), cot, allow_unused=True)
    g_tex_b, g_uv_b = torch.autograd.grad(want, (tex_b, uv_b), cot, allow_unused=True)
    assert torch.allclose(g_tex_a, g_tex_b, atol=1e-10)
    if filter == "linear":
        assert torch.allclose(g_uv_a, g_uv_b, atol=1e-9)
        assert g_uv_a.abs().max() > 1e-2


# --------------------------------------------------------------------------- operators


@pytest.mark.parametrize("wrap", WRAPS)
def test_bilinear_operator_equals_linear_sample(wrap):
    H, W, C = 5, 6, 3
    uv = random_uv(80, 41).float()
    tex = random_tex(H, W, C, 42).float()
    op = bilinear_operator(uv, (H, W), wrap)
    tex_a = tex.clone().requires_grad_(True)
    tex_b = tex.clone().requires_grad_(True)
    got = op(tex_a.reshape(H * W, C))
    want = sample(tex_b, uv, filter="linear", wrap=wrap)
    assert got.shape == want.shape == (80, C)
    assert torch.allclose(got, want, atol=1e-6)
    cot = torch.randn(80, C, generator=torch.Generator().manual_seed(43))
    (g_a,) = torch.autograd.grad(got, tex_a, cot)
    (g_b,) = torch.autograd.grad(want, tex_b, cot)
    assert torch.allclose(g_a, g_b, atol=1e-5)
    assert g_a.abs().sum() > 0


@pytest.mark.parametrize("filter,mip,wrap,aniso", [
    ("linear", "linear", "clamp", 1), ("linear", "linear", "repeat", 4),
    ("linear", "nearest", "mirror", 16), ("nearest", "linear", "border", 1),
    ("cubic", "linear", "clamp", 4), ("bspline", "nearest", "repeat", 1),
    ("linear", "none", "border", 4), ("cubic", "none", "mirror", 1)])
@pytest.mark.parametrize("size", [(7, 5), (8, 16)])
def test_texture_operator_equals_sample(filter, mip, wrap, aniso, size):
    H, W = size
    C = 3
    tex = random_tex(H, W, C, 91)
    uv = random_uv(50, 92)
    g = random_uv_grad(50, (H, W), 93)
    op = texture_operator(uv.float(), g.float(), (H, W), filter=filter, mip=mip, wrap=wrap,
                          max_anisotropy=aniso)
    assert op.shape == (50, H * W)
    tex_a = tex.float().clone().requires_grad_(True)
    tex_b = tex.float().clone().requires_grad_(True)
    got = op(tex_a.reshape(H * W, C))
    want = sample(build_mips(tex_b), uv.float(), g.float(), filter=filter, mip=mip,
                  wrap=wrap, max_anisotropy=aniso)
    assert torch.allclose(got, want, atol=2e-5)
    cot = torch.randn(50, C, generator=torch.Generator().manual_seed(94))
    (g_a,) = torch.autograd.grad(got, tex_a, cot)
    (g_b,) = torch.autograd.grad(want, tex_b, cot)
    assert torch.allclose(g_a, g_b, atol=2e-5)
    # float64 weights, exactly the float64 sampler
    op64 = texture_operator(uv, g, (H, W), filter=filter, mip=mip, wrap=wrap,
                            max_anisotropy=aniso)
    want64 = sample(build_mips(tex), uv, g, filter=filter, mip=mip, wrap=wrap,
                    max_anisotropy=aniso)
    assert torch.allclose(op64(tex.reshape(H * W, C)), want64, atol=1e-12)


@pytest.mark.parametrize("filter,mip,wrap,aniso", [
    ("linear", "linear", "clamp", 1), ("linear", "linear", "repeat", 16),
    ("linear", "nearest", "border", 4), ("cubic", "linear", "mirror", 4),
    ("nearest", "none", "repeat", 1)])
def test_mip_operator_equals_sample(filter, mip, wrap, aniso):
    """The factored operator over the concatenated pyramid (the fit rebuilds the pyramid
    each step): taps of the probes only."""
    H, W, C = 9, 14, 2
    tex = random_tex(H, W, C, 97).requires_grad_(True)
    uv = random_uv(60, 98)
    g = random_uv_grad(60, (H, W), 99)
    op = mip_operator(uv, g, (H, W), filter=filter, mip=mip, wrap=wrap,
                      max_anisotropy=aniso)
    k = {"nearest": 1, "linear": 4, "cubic": 16}[filter]
    assert op.nnz <= 60 * k * 2 * aniso
    got = op(mip_table(build_mips(tex)))
    want = sample(build_mips(tex), uv, g, filter=filter, mip=mip, wrap=wrap,
                  max_anisotropy=aniso)
    assert torch.allclose(got, want, atol=1e-12)
    cot = torch.randn(got.shape, dtype=torch.float64,
                      generator=torch.Generator().manual_seed(100))
    (ga,) = torch.autograd.grad(got, tex, cot)
    (gb,) = torch.autograd.grad(want, tex, cot)
    assert torch.allclose(ga, gb, atol=1e-12)


def test_operator_rows_select_rows_forward_and_backward():
    from invrender.ops.texture import mip_operator

    g = torch.Generator().manual_seed(3)
    uv = torch.rand(500, 2, generator=g, dtype=torch.float64)
    grad = torch.rand(500, 4, generator=g, dtype=torch.float64) * 0.05
    op = mip_operator(uv, grad, (16, 16))
    index = torch.tensor([5, 0, 499, 5, 17])
    sub = op.rows(index)
    x = torch.rand(op.shape[1], 3, dtype=torch.float64, requires_grad=True)
    w = torch.rand(len(index), 3, dtype=torch.float64)
    (ga,) = torch.autograd.grad((sub(x) * w).sum(), x)
    (gb,) = torch.autograd.grad((op(x)[index] * w).sum(), x)
    torch.testing.assert_close(sub(x), op(x)[index])
    torch.testing.assert_close(ga, gb)


def test_operator_transpose_is_the_same_with_and_without_the_kernel(monkeypatch):
    """The operator's entries merged row by row in the kernel or by one sort, and the
    backward's transpose (built at first use) by the kernel's counting sort or a sort by
    column: the same matrices (to the rounding of summing repeated taps in another
    order), for the whole operator and for a subset of its rows."""
    from invrender.ops.texture import mip_operator

    g = torch.Generator().manual_seed(4)
    uv = torch.rand(300, 2, generator=g, dtype=torch.float64)
    grad = torch.rand(300, 4, generator=g, dtype=torch.float64) * 0.2

    def transposes() -> list[torch.Tensor]:
        op = mip_operator(uv, grad, (8, 8), wrap="repeat", max_anisotropy=4)
        return [o.matrix_t.to_dense() for o in (op, op.rows(torch.tensor([3, 3, 0, 299])))]

    with_kernel = transposes()
    monkeypatch.setattr(texture_kernel, "native_module", lambda: None)
    for got, want in zip(transposes(), with_kernel, strict=True):
        torch.testing.assert_close(got, want, rtol=0, atol=1e-15)
    op = mip_operator(uv, grad, (8, 8), wrap="repeat", max_anisotropy=4)
    torch.testing.assert_close(with_kernel[0], op.matrix.to_dense().T)


def test_operator_rows_and_taps_are_the_same_with_and_without_the_kernel(monkeypatch):
    """The kernel's row selection (one copying pass) and its list of non-zero taps (one
    pass over the lookups) against the PyTorch expressions: equal bit for bit."""
    from invrender.ops import texture_operators
    from invrender.ops.texture_operators import _lookup_entries

    if not texture_kernel.available():
        pytest.skip("the native extension is unavailable (no compiler)")
    g = torch.Generator().manual_seed(11)
    uv = torch.rand(600, 2, generator=g) * 1.4 - 0.2
    grad = torch.rand(600, 4, generator=g) * 0.2
    entries, _ = _lookup_entries(uv, grad, (16, 16), 5, "linear", "linear", "border", 4,
                                 0.0, "gl", None)
    native = texture_kernel.native_module().taps_entries(
        entries[0][3][:, 0].contiguous(), [e[1] for e in entries], [e[2] for e in entries])
    idx = torch.cat([e[1] for e in entries], 1).reshape(-1)
    wgt = torch.cat([e[2] for e in entries], 1).reshape(-1)
    row = entries[0][3][:, :1].expand(-1, idx.numel() // len(entries[0][3])).reshape(-1)
    keep = torch.nonzero(wgt).squeeze(1)
    assert len(keep) < len(wgt)  # border taps have zero weight
    for got, want in zip(native, (row[keep], idx[keep], wgt[keep]), strict=True):
        assert torch.equal(got, want)
    op = mip_operator(uv, grad, (16, 16), wrap="border", max_anisotropy=4)
    index = torch.tensor([599, 0, 0, 17, 300])
    with_kernel = op.rows(index).matrix
    monkeypatch.setattr(texture_operators, "_native", lambda *a: None)
    reference = op.rows(index).matrix
    for part in ("crow_indices", "col_indices", "values"):
        assert torch.equal(getattr(with_kernel, part)(), getattr(reference, part)())


@pytest.mark.parametrize("channels", [1, 3, 5, 7, 9])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_operator_products_are_the_same_with_and_without_the_kernel(channels, dtype,
                                                                     monkeypatch):
    """The operator's forward and backward products (the kernel's row-parallel loop, with
    the channel count fixed at compile time or not) against torch's sparse product: equal
    bit for bit (each row summed in stored order), rows without entries included."""
    if not texture_kernel.available():
        pytest.skip("the native extension is unavailable (no compiler)")
    g = torch.Generator().manual_seed(5)
    uv = torch.rand(700, 2, generator=g, dtype=dtype)
    grad = torch.rand(700, 4, generator=g, dtype=dtype) * 0.1
    op = mip_operator(uv, grad, (16, 24), wrap="mirror", max_anisotropy=4)
    op = op.rows(torch.tensor([3, 699, 3, 0, 250, 251]))  # a repeated row
    gaps = LinearOperator(torch.tensor([0, 0, 4]), torch.tensor([1, 2, 0]),
                          torch.tensor([0.5, 0.25, 2.0], dtype=dtype), (6, op.shape[1]))
    x = torch.rand(op.shape[1], channels, generator=g, dtype=dtype)
    cot = torch.rand(6, channels, generator=g, dtype=dtype)

    def products():
        out = []
        for o in (op, gaps):
            xr = x.clone().requires_grad_(True)
            y = o(xr)
            (gx,) = torch.autograd.grad(y, xr, cot)
            out += [y.detach(), gx]
        return out

    native = products()
    monkeypatch.setattr(texture_kernel, "native_module", lambda: None)
    for got, want in zip(native, products(), strict=True):
        assert got.dtype == dtype and torch.equal(got, want)
    assert torch.equal(native[2][1:4], torch.zeros(3, channels, dtype=dtype))


def test_operator_product_gradcheck():
    g = torch.Generator().manual_seed(6)
    uv = torch.rand(40, 2, generator=g, dtype=torch.float64)
    grad = torch.rand(40, 4, generator=g, dtype=torch.float64) * 0.2
    op = mip_operator(uv, grad, (8, 8), max_anisotropy=2)
    x = torch.rand(op.shape[1], 3, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(op, (x,))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_upsample_operator_equals_interpolate(dtype):
    """The sum of the levels' ``F.interpolate`` (bilinear, half-pixel centres; odd,
    non-square and 1-texel levels included), forward and backward with a random
    cotangent."""
    from invrender.ops.texture import upsample_operator

    sizes = [(24, 40), (12, 20), (6, 10), (3, 5), (7, 3), (1, 1)]
    op = upsample_operator(sizes, (48, 80), dtype)
    g = torch.Generator().manual_seed(8)
    levels = [torch.rand(1, 3, h, w, generator=g, dtype=dtype, requires_grad=True)
              for h, w in sizes]
    want = sum(F.interpolate(lv, size=(48, 80), mode="bilinear", align_corners=False)
               for lv in levels)[0].permute(1, 2, 0)
    got = op(torch.cat([lv[0].permute(1, 2, 0).reshape(-1, 3) for lv in levels]))
    got = got.view(48, 80, 3)
    tol = 1e-6 if dtype == torch.float32 else 1e-13
    torch.testing.assert_close(got, want, rtol=0, atol=tol)
    cot = torch.rand(48, 80, 3, generator=g, dtype=dtype)
    ga = torch.autograd.grad(got, levels, cot)
    gb = torch.autograd.grad(want, levels, cot)
    for a, b in zip(ga, gb, strict=True):
        torch.testing.assert_close(a, b, rtol=10 * tol, atol=100 * tol)  # long sums


@pytest.mark.parametrize("weight", [0.25, "per_row"])
def test_scatter_operator_equals_index_add(weight):
    """``scatter_operator`` sums rows as ``index_add`` does, bit for bit, and its backward
    is the weighted gather."""
    from invrender.ops.texture import scatter_operator

    g = torch.Generator().manual_seed(7)
    index = torch.randint(0, 50, (400,), generator=g)
    index[:3] = 49  # the last row, repeated
    w = torch.rand(400, generator=g) if weight == "per_row" else weight
    op = scatter_operator(index, w, 53)  # rows 50-52 receive nothing
    x = torch.rand(400, 6, generator=g, requires_grad=True)
    y = op(x)
    wcol = w[:, None] if isinstance(w, torch.Tensor) else w
    assert torch.equal(y, x.new_zeros(53, 6).index_add(0, index, x * wcol))
    cot = torch.rand(53, 6, generator=g)
    (gx,) = torch.autograd.grad(y, x, cot)
    torch.testing.assert_close(gx, cot[index] * wcol, rtol=0, atol=0)
    with pytest.raises(ValueError, match="index out of"):
        scatter_operator(torch.tensor([0, 53]), 1.0, 53)


@pytest.mark.parametrize("filter", ["nearest", "linear", "cubic", "bspline"])
@pytest.mark.parametrize("wrap", ["repeat", "mirror", "clamp", "border"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_lookup_taps_are_the_same_with_and_without_the_kernel(filter, wrap, dtype,
                                                              monkeypatch):
    """The operator's taps (table index and weight per probe and mip lookup) from the
    kernel's loop and from the PyTorch expressions: equal bit for bit, anisotropic and
    trilinear lookups with coordinates outside [0, 1] included."""
    from invrender.ops.texture_operators import _lookup_entries

    if not texture_kernel.available():
        pytest.skip("the native extension is unavailable (no compiler)")
    uv = random_uv(400, 97).to(dtype)
    grad = random_uv_grad(400, (24, 40), 98, -4.0, 2.0).to(dtype)

    def entries():
        out, _ = _lookup_entries(uv, grad, (24, 40), 6, filter, "linear", wrap, 8, 0.0,
                                 "gl", None)
        return out

    native = entries()
    monkeypatch.setattr(texture_kernel, "native_module", lambda: None)
    reference = entries()
    assert len(native) == len(reference) == 2
    for (lv, idx, wgt, row), (lv_r, idx_r, wgt_r, row_r) in zip(native, reference,
                                                                strict=True):
        assert torch.equal(lv, lv_r) and torch.equal(row, row_r)
        assert torch.equal(idx, idx_r), f"{int((idx != idx_r).sum())} indices differ"
        assert wgt.dtype == wgt_r.dtype == dtype
        assert torch.equal(wgt, wgt_r), f"max |dw| {float((wgt - wgt_r).abs().max())}"


def test_texture_operator_rows_sum_to_one_and_stay_local():
    """Box-filtered pyramid + partition-of-unity filters: each row sums to 1 (no border);
    a magnified lookup touches 4 texels, a level-2 trilinear one at most (2·4 + 2·2)²."""
    H = W = 32
    uv = random_uv(40, 95, 0.1, 0.9)
    g = random_uv_grad(40, (H, W), 96, -2.0, 2.5)
    op = texture_operator(uv, g, (H, W), filter="linear", mip="linear", wrap="repeat")
    dense = op.matrix.to_dense()
    assert torch.allclose(dense.sum(1), torch.ones(40, dtype=torch.float64), atol=1e-12)
    mag = torch.tensor([[1 / (4 * W), 0.0, 0.0, 1 / (4 * H)]], dtype=torch.float64)
    op_mag = texture_operator(uv[:1], mag, (H, W))
    assert op_mag.nnz <= 4
    lvl2 = torch.tensor([[4.0 / W, 0.0, 0.0, 4.0 / H]], dtype=torch.float64)
    assert texture_operator(uv[:1], lvl2, (H, W), wrap="repeat").nnz <= 12 * 12


def test_max_minification_and_skipping_the_pyramid():
    H, W = 16, 24
    g = random_uv_grad(60, (H, W), 101, -4.0, 0.0)
    g = g * (0.95 / max_minification(g, (H, W)))  # ρ ≤ 0.95 texel per pixel
    rho = max_minification(g, (H, W))
    px = torch.hypot(g[:, 0] * W, g[:, 1] * H)
    py = torch.hypot(g[:, 2] * W, g[:, 3] * H)
    assert rho == pytest.approx(float(torch.maximum(px, py).max()), rel=1e-12)
    assert rho <= 1.0
    tex = random_tex(H, W, 2, 102)
    uv = random_uv(60, 103)
    for aniso in (1, 8):
        full = sample(build_mips(tex), uv, g, mip="linear", max_anisotropy=aniso)
        flat = sample(tex, uv, g, mip="none", max_anisotropy=aniso)
        assert torch.allclose(full, flat, atol=1e-12)
    assert max_minification(torch.zeros(0, 4), (H, W)) == 0.0
    assert max_minification(g * 4, (H, W)) == pytest.approx(4 * rho)


# --------------------------------------------------------------------------- pyramids


def test_learned_pyramid_levels_get_their_own_gradients():
    H, W, C = 8, 6, 2
    levels = [random_tex(h, w, C, 110 + k).requires_grad_(True)
              for k, (h, w) in enumerate(mip_sizes((H, W)))]
    uv = random_uv(30, 120)
    g = random_uv_grad(30, (H, W), 121)
    out = sample(levels, uv, g, mip="linear")
    grads = torch.autograd.grad(out.sum(), levels, allow_unused=True)
    used = [x is not None and x.abs().sum() > 0 for x in grads]
    assert sum(used) >= 3
    # fewer levels than the full chain: GL_TEXTURE_MAX_LEVEL
    two = sample(levels[:2], uv, g, mip="nearest")
    want = sample_reference_full([lv.detach() for lv in levels[:2]], uv, g, filter="linear",
                                 mip="nearest", wrap="repeat")
    assert torch.allclose(two, want, atol=1e-12)


def test_texture_mipmapped_from_a_plain_tensor_builds_the_pyramid():
    tex = random_tex(8, 8, 1, 130)
    uv = random_uv(20, 131)
    g = random_uv_grad(20, (8, 8), 132)
    assert torch.allclose(sample(tex, uv, g, mip="linear"),
                          sample(build_mips(tex), uv, g, mip="linear"), atol=0)


def test_bad_inputs_raise_value_error():
    tex = torch.rand(4, 4, 3)
    uv = torch.rand(5, 2)
    g = torch.rand(5, 4)
    with pytest.raises(ValueError, match="tex"):
        sample(torch.rand(4, 4), uv)
    with pytest.raises(ValueError, match="tex"):
        sample(torch.rand(1, 4, 4, 3), uv)  # batched texture needs uv [B, ..., 2]
    with pytest.raises(ValueError, match="uv"):
        sample(tex, torch.rand(5, 3))
    with pytest.raises(ValueError, match="filter"):
        sample(tex, uv, filter="bicubic")
    with pytest.raises(ValueError, match="wrap"):
        sample(tex, uv, wrap="clamp_to_edge")
    with pytest.raises(ValueError, match="mip"):
        sample(tex, uv, g, mip="trilinear")
    with pytest.raises(ValueError, match="lod"):
        sample(tex, uv, g, mip="linear", lod="max")
    with pytest.raises(ValueError, match="uv_grad"):
        sample(tex, uv, mip="linear")
    with pytest.raises(ValueError, match="uv_grad"):
        sample(tex, uv, torch.rand(5, 2), mip="linear")
    for bad in (0, 17, 2.5, True):
        with pytest.raises(ValueError, match="max_anisotropy"):
            sample(tex, uv, g, max_anisotropy=bad)
    with pytest.raises(ValueError, match="border"):
        sample(tex, uv, wrap="border", border=[0.0, 1.0])
    with pytest.raises(ValueError, match="lod_bias"):
        sample(tex, uv, g, mip="linear", lod_bias=torch.zeros(3))
    with pytest.raises(ValueError, match="mip level 1"):
        sample([tex, torch.rand(3, 2, 3)], uv, g, mip="linear")
    with pytest.raises(ValueError, match="wrap"):
        bilinear_operator(uv, (4, 4), "bogus")
    with pytest.raises(ValueError, match="uv_grad"):
        texture_operator(uv, None, (4, 4), mip="linear")
    with pytest.raises(ValueError, match="tex"):
        build_mips(torch.rand(4, 4))
    op = bilinear_operator(uv, (4, 4), "clamp")
    with pytest.raises(ValueError, match="operator"):
        op(torch.rand(15, 3))


def test_empty_inputs():
    tex = torch.rand(8, 8, 3)
    assert sample(tex, torch.zeros(0, 2)).shape == (0, 3)
    assert sample(tex, torch.zeros(0, 2), torch.zeros(0, 4), mip="linear",
                  max_anisotropy=4).shape == (0, 3)
    assert sample(torch.rand(2, 8, 8, 3), torch.zeros(2, 0, 2), torch.zeros(2, 0, 4),
                  mip="linear").shape == (2, 0, 3)
    assert texture_operator(torch.zeros(0, 2), torch.zeros(0, 4), (8, 8)).shape == (0, 64)
