"""``ops.texture_kernel``: the fused CPU kernel against ``sample``'s PyTorch lookups on
larger inputs than the reference can take (every filter, mip and wrap mode; 1, 4 and 5
channels; batched; per-sample LOD bias; anisotropic probes; float32 and float64; one
and two threads), and the fallback where the kernel does not build."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from invrender.ops import texture, texture_kernel
from invrender.ops.texture import FILTERS, MIPS, WRAPS, build_mips, sample

pytestmark = pytest.mark.skipif(not texture_kernel.available(),
                                reason="texture kernel unavailable")


def _inputs(B: int, n: int, H: int, W: int, C: int, seed: int, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    lead = (B, n) if B else (n,)
    tex = torch.rand(*((B,) if B else ()), H, W, C, generator=g, dtype=dtype)
    uv = -0.6 + 2.2 * torch.rand(*lead, 2, generator=g, dtype=dtype)
    rho = torch.exp2(-2 + 7 * torch.rand(*lead, 1, generator=g, dtype=dtype))
    jac = torch.randn(*lead, 4, generator=g, dtype=dtype)
    jac = jac / jac.norm(dim=-1, keepdim=True) * math.sqrt(2)
    uv_grad = jac * rho / torch.tensor([W, H, W, H], dtype=dtype)
    bias = 0.5 * torch.randn(*lead, generator=g, dtype=dtype)
    border = torch.rand(C, generator=g, dtype=dtype)
    return tex, uv, uv_grad, bias, border


def _both(monkeypatch, fn):
    """``(kernel result, PyTorch result)`` of ``fn()`` (each a tuple of tensors)."""
    assert texture._USE_KERNEL
    a = fn()
    monkeypatch.setattr(texture, "_USE_KERNEL", False)
    b = fn()
    monkeypatch.setattr(texture, "_USE_KERNEL", True)
    return a, b


def _run(tex, uv, uv_grad, bias, border, cot_seed, **kw):
    ins = [t.clone().requires_grad_(True) for t in (tex, uv, uv_grad, bias, border)]
    out = sample(build_mips(ins[0]), ins[1], ins[2], lod_bias=ins[3], border=ins[4], **kw)
    cot = torch.randn(out.shape, generator=torch.Generator().manual_seed(cot_seed),
                      dtype=out.dtype)
    grads = torch.autograd.grad(out, ins, cot, allow_unused=True)
    return (out, *grads)


def _assert_close(a, b, atol):
    for name, x, y in zip(("out", "tex", "uv", "uv_grad", "bias", "border"), a, b,
                          strict=True):
        if x is None or y is None:
            z = x if x is not None else y
            assert z is None or torch.all(z.abs() <= atol), name
            continue
        assert torch.allclose(x, y, rtol=0, atol=atol), (name, (x - y).abs().max())


@pytest.mark.parametrize("filter,mip,wrap", list(itertools.product(FILTERS, MIPS, WRAPS)))
@pytest.mark.parametrize("C", [4, 5])
def test_kernel_matches_pytorch_lookups(monkeypatch, filter, mip, wrap, C):
    tex, uv, uv_grad, bias, border = _inputs(2, 300, 37, 22, C, 1)
    for aniso, lod in ((1, "gl"), (4, "area")):
        a, b = _both(monkeypatch, lambda aniso=aniso, lod=lod: _run(
            tex, uv, uv_grad, bias, border, 2, filter=filter, mip=mip, wrap=wrap,
            max_anisotropy=aniso, lod=lod))
        _assert_close(a, b, 1e-9)


@pytest.mark.parametrize("filter,wrap", [("linear", "repeat"), ("cubic", "border"),
                                         ("nearest", "mirror"), ("linear", "clamp")])
def test_kernel_float32_one_channel_and_two_threads(monkeypatch, filter, wrap):
    """float32 (C = 1) and the atomic scatter of the backward with two threads."""
    tex, uv, uv_grad, bias, border = _inputs(0, 6000, 64, 48, 1, 3, torch.float32)
    threads = torch.get_num_threads()
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            a, b = _both(monkeypatch, lambda: _run(tex, uv, uv_grad, bias, border, 4,
                                                   filter=filter, mip="linear", wrap=wrap))
            # float32: texel coordinates to ~1e-5 texel; a λ may round across an
            # integer, so compare the bulk
            for x, y in zip(a, b, strict=True):
                if x is None or y is None:
                    continue
                err = (x - y).abs()
                scale = y.abs().max().clamp_min(1.0)
                assert (err > 1e-3 * scale).float().mean() < 1e-3
    finally:
        torch.set_num_threads(threads)


def test_pyramid_box_filter_is_the_pytorch_one(monkeypatch):
    tex = torch.rand(2, 64, 32, 3, dtype=torch.float64)
    a, b = _both(monkeypatch, lambda: tuple(build_mips(tex)))
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


def test_fallback_where_the_kernel_does_not_build(monkeypatch):
    """With no kernel (no compiler, a failed build) ``sample`` gives the same values
    through the PyTorch lookups."""
    tex, uv, uv_grad, bias, border = _inputs(0, 200, 16, 12, 3, 5)
    want = sample(tex, uv, uv_grad, mip="linear", wrap="repeat")
    monkeypatch.setattr(texture_kernel, "_module", None)
    monkeypatch.setattr(texture_kernel, "_failed", "no compiler")
    assert not texture_kernel.available()
    got = sample(tex, uv, uv_grad, mip="linear", wrap="repeat")
    assert torch.allclose(got, want, rtol=0, atol=1e-12)
