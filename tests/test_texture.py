"""``ops.texture.sample`` and ``bilinear_operator`` against the OpenGL 4.5 loop reference,
``torch.nn.functional.grid_sample`` where the two define the same lookup, and autograd's
numerical gradients."""

from __future__ import annotations

import itertools

import pytest
import torch
import torch.nn.functional as F

from invrender.ops.texture import bilinear_operator, sample
from tests.reference.texture_reference import sample_reference

FILTERS = ("nearest", "linear")
WRAPS = ("repeat", "mirror", "clamp")


def random_uv(n: int, seed: int, lo: float = -1.3, hi: float = 2.4) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return lo + (hi - lo) * torch.rand(n, 2, generator=g, dtype=torch.float64)


def random_tex(h: int, w: int, c: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(h, w, c, generator=g, dtype=torch.float64)


@pytest.mark.parametrize("filter,wrap", list(itertools.product(FILTERS, WRAPS)))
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
        assert torch.allclose(g_uv_a, g_uv_b, atol=1e-10)
        assert g_uv_a.abs().max() > 1e-3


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


def test_texel_centres_and_the_uv_convention():
    H, W = 3, 5
    tex = torch.arange(H * W, dtype=torch.float64).view(H, W, 1)
    i, j = torch.meshgrid(torch.arange(H, dtype=torch.float64),
                          torch.arange(W, dtype=torch.float64), indexing="ij")
    uv = torch.stack([(j + 0.5) / W, (i + 0.5) / H], -1)
    for wrap in WRAPS:
        assert torch.equal(sample(tex, uv, filter="nearest", wrap=wrap), tex), wrap
        assert torch.allclose(sample(tex, uv, filter="linear", wrap=wrap), tex,
                              rtol=0, atol=1e-12), wrap
    # uv (0.5, 0.01) reads row 0, (0.01, 0.5) column 0 (v down, u right).
    row0 = sample(tex, torch.tensor([[0.5, 0.01]]), filter="nearest", wrap="clamp")
    col0 = sample(tex, torch.tensor([[0.01, 0.5]]), filter="nearest", wrap="clamp")
    assert row0.item() == tex[0, W // 2, 0] and col0.item() == tex[H // 2, 0, 0]


GRID_PADDING = {"clamp": "border", "mirror": "reflection"}  # repeat has no counterpart


@pytest.mark.parametrize("filter,wrap", list(itertools.product(FILTERS, GRID_PADDING)))
def test_matches_grid_sample(filter, wrap):
    """``grid_sample(align_corners=False)``: ``x = 2u − 1`` (−1 the left edge of column
    0), ``y = 2v − 1`` (−1 the top edge of row 0), ``[1, C, H, W]`` input. ``border``
    clamps the coordinate into ``[0, W − 1]`` texel centres, which is ``CLAMP_TO_EDGE``;
    ``reflection`` reflects about the edges ``−½`` and ``W − ½`` with period ``2W``,
    which for both filters is ``MIRRORED_REPEAT``. ``nearest`` rounds ``u·W − ½`` where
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


@pytest.mark.parametrize("wrap", WRAPS)
def test_gradcheck_linear(wrap):
    tex = random_tex(3, 5, 2, 21).requires_grad_(True)
    uv = random_uv(12, 22).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t, c: sample(t, c, filter="linear", wrap=wrap),
                                    (tex, uv), eps=1e-6, atol=1e-8)


@pytest.mark.parametrize("wrap", WRAPS)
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


def test_bad_inputs_raise_value_error():
    tex = torch.rand(4, 4, 3)
    uv = torch.rand(5, 2)
    with pytest.raises(ValueError, match="tex"):
        sample(torch.rand(4, 4), uv)
    with pytest.raises(ValueError, match="tex"):
        sample(torch.rand(1, 4, 4, 3), uv)
    with pytest.raises(ValueError, match="uv"):
        sample(tex, torch.rand(5, 3))
    with pytest.raises(ValueError, match="filter"):
        sample(tex, uv, filter="cubic")
    with pytest.raises(ValueError, match="wrap"):
        sample(tex, uv, wrap="border")
    with pytest.raises(ValueError, match="wrap"):
        bilinear_operator(uv, (4, 4), "border")
    op = bilinear_operator(uv, (4, 4), "clamp")
    with pytest.raises(ValueError, match="operator"):
        op(torch.rand(15, 3))
