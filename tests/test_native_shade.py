"""The fused native shading kernel (:mod:`invrender.render.native`) against the PyTorch
kernel it replaces (:func:`~invrender.render.core._shade_kernel`): forward and backward
with random cotangents in float32 and float64, finite differences in float64, the
stress cases of the shading guards, and where it must step aside."""

from __future__ import annotations

import pytest
import torch

from invrender.mapping.frame import SurfaceFrame
from invrender.ops import texture_kernel
from invrender.render.core import LightSamples, _shade_kernel, eager_kernel, shade_texels
from invrender.render.native import native_applies, native_shade
from invrender.shading import DEFAULT_MODEL, Material

pytestmark = pytest.mark.skipif(not texture_kernel.available(),
                                reason=f"native kernel unavailable: {texture_kernel._failed}")


def _unit(x: torch.Tensor) -> torch.Tensor:
    return x / x.norm(dim=-1, keepdim=True)


def _inputs(n: int, frames: int, lights: int, dtype: torch.dtype, seed: int = 0):
    """Points with a unit frame, view directions mostly in front, light samples mostly
    above the surface (some zero-weight padding), and texels ``[N, 7]``."""
    g = torch.Generator().manual_seed(seed)

    def rnd(*shape):
        return torch.randn(*shape, generator=g, dtype=dtype)

    normal = _unit(rnd(n, 3) + torch.tensor([0.0, 0.0, 1.5], dtype=dtype))
    tangent = _unit(torch.linalg.cross(normal, _unit(rnd(n, 3))))
    bitangent = torch.linalg.cross(normal, tangent)
    view = _unit(normal + 0.8 * rnd(n, 3))
    light_dir = _unit(normal[:, None] + 0.9 * rnd(n, frames * lights, 3))
    weight = torch.rand(n, frames * lights, 3, generator=g, dtype=dtype)
    weight[torch.rand(n, frames * lights, generator=g) < 0.2] = 0.0
    texels = torch.cat([torch.rand(n, 3, generator=g, dtype=dtype),
                        0.02 + 0.98 * torch.rand(n, 1, generator=g, dtype=dtype),
                        0.3 * rnd(n, 3) + torch.tensor([0.0, 0.0, 1.0], dtype=dtype)], 1)
    return texels, (tangent, bitangent, normal, view, light_dir, weight)


def _native(texels, geometry, frames, material):
    t, b, n, v, ld, w = geometry
    return native_shade(texels, SurfaceFrame(n, t, b), v, LightSamples(ld, w, frames),
                        material)


def _both(texels, geometry, frames, lights, k_s):
    """Values and texel gradients (random cotangent) of the eager and native kernels."""
    consts = {"k_s": k_s}
    a, b = texels.clone().requires_grad_(True), texels.clone().requires_grad_(True)
    want = _shade_kernel(a, *geometry, frames, lights, DEFAULT_MODEL, consts)
    got = _native(b, geometry, frames, Material(DEFAULT_MODEL, consts))
    assert got is not None and got.shape == want.shape == (len(texels), frames * 3)
    cot = torch.randn(want.shape, generator=torch.Generator().manual_seed(1),
                      dtype=want.dtype)
    (want * cot).sum().backward()
    (got * cot).sum().backward()
    return want, got, a.grad, b.grad


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("k_s", [0.0, 0.35, 1.0])
@pytest.mark.parametrize("frames,lights", [(1, 1), (2, 3), (3, 16)])
def test_native_kernel_matches_the_pytorch_kernel_forward_and_backward(dtype, k_s, frames,
                                                                      lights):
    texels, geometry = _inputs(3000, frames, lights, dtype)
    want, got, g_want, g_got = _both(texels, geometry, frames, lights, k_s)
    tol = {"rtol": 1e-4, "atol": 1e-6} if dtype == torch.float32 else {"rtol": 1e-10,
                                                                       "atol": 1e-12}
    torch.testing.assert_close(got, want, **tol)
    scale = g_want.abs().amax(0).clamp_min(1e-12)  # per column: albedo, roughness, normal
    torch.testing.assert_close(g_got / scale, g_want / scale, **tol)


def test_native_kernel_gradients_match_finite_differences():
    texels, geometry = _inputs(24, 2, 2, torch.float64, seed=3)

    def f(t):
        return _native(t, geometry, 2, Material(DEFAULT_MODEL, {"k_s": 0.4}))

    assert torch.autograd.gradcheck(f, (texels.requires_grad_(True),), eps=1e-6, atol=1e-7)


def test_native_kernel_is_finite_and_equal_to_the_pytorch_one_under_stress():
    """Grazing light and view, roughness 0 and 1, a zero-length tangent-space normal,
    ``l = −v`` (a zero half vector), back-facing points and lights below the horizon."""
    dtype = torch.float32
    texels, (t, b, n, v, ld, w) = _inputs(64, 1, 4, dtype, seed=5)
    texels[0:8, 3] = 0.0  # roughness 0: α at its floor
    texels[8:16, 3] = 1.0
    texels[16:20, 4:7] = 0.0  # zero-length normal-map value
    v[20:28] = _unit(v[20:28] - 0.999999 * n[20:28] * (v[20:28] * n[20:28]).sum(-1,
                                                                              keepdim=True))
    ld[28:36] = _unit(ld[28:36] - 0.999999 * n[28:36, None] * (
        ld[28:36] * n[28:36, None]).sum(-1, keepdim=True))  # grazing light
    ld[36:40] = -v[36:40, None].expand(-1, 4, -1)  # l = -v
    v[40:44] = -v[40:44]  # seen from behind
    ld[44:48] = -ld[44:48]  # lights below the horizon
    texels[48:52, 3] = 1e-4
    for k_s in (0.0, 0.5):
        want, got, g_want, g_got = _both(texels, (t, b, n, v, ld, w), 1, 4, k_s)
        assert torch.isfinite(got).all() and torch.isfinite(g_got).all()
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)
        scale = g_want.abs().amax(0).clamp_min(1e-6)
        torch.testing.assert_close(g_got / scale, g_want / scale, rtol=1e-3, atol=1e-4)


def test_native_kernel_steps_aside_where_it_does_not_apply():
    texels, geometry = _inputs(16, 1, 2, torch.float32)
    material = Material(DEFAULT_MODEL, {"k_s": 0.2})
    assert _native(texels, geometry, 1, material) is not None
    assert _native(texels, geometry, 1, Material("ward")) is None
    moving = [g.clone() for g in geometry]
    moving[4].requires_grad_(True)  # gradients to the light directions: not its job
    assert _native(texels, moving, 1, material) is None
    assert _native(texels.half(), [g.half() for g in geometry], 1, material) is None
    assert _native(texels, [g.double() for g in geometry], 1, material) is None
    assert _native(texels[:, :6], geometry, 1, material) is None  # not lambert_ggx's layout
    assert native_applies(DEFAULT_MODEL, {"k_s": 0.3}, "cpu", torch.float64)
    assert not native_applies(DEFAULT_MODEL, {"k_s": torch.tensor(0.3)}, "cpu",
                              torch.float32)
    assert not native_applies(DEFAULT_MODEL, {"k_s": 0.3}, "meta", torch.float32)


def test_shade_texels_uses_the_native_kernel_unless_told_otherwise(monkeypatch):
    texels, (t, b, n, v, ld, w) = _inputs(200, 2, 1, torch.float64)
    frame, light = SurfaceFrame(n, t, b), LightSamples(ld, w, 2)
    material = Material(DEFAULT_MODEL, {"k_s": 0.3})
    native = shade_texels(texels, frame, v, light, material)
    eager = shade_texels(texels, frame, v, light, material, eager_kernel)
    torch.testing.assert_close(native, eager, rtol=1e-10, atol=1e-12)
    calls = []
    monkeypatch.setattr("invrender.render.core.native_shade",
                        lambda *a: calls.append(1) or None)
    torch.testing.assert_close(shade_texels(texels, frame, v, light, material), eager)
    assert calls == [1]
    shade_texels(texels, frame, v, light, material, eager_kernel)
    assert calls == [1]  # an explicit kernel is used as given
