"""The fused native shading kernel: :func:`~invrender.render.core.shade_texels` of the
default model in one pass per point on the CPU, forward and backward, with no compile
wait.

The C++ (``invrender/ops/shade_kernel.cpp``, built with the texture sampler's kernel
into one extension by :mod:`invrender.ops.texture_kernel`) computes per point ``i`` the
mapped normal ``n = normalize(T·t̂ + B·b̂ + N·n̂)``, ``t̂ b̂ n̂ = normalize(n_t)``, then
for each frame ``f`` ``L_o[i, f] = Σ_k f_r(n, l_k, v) · E_k · max(n·l_k, 0)`` with
``lambert_ggx``'s ``f_r = (1 − k_s)·albedo/π + k_s·D·G1(l)·G1(v) / (4 n·l n·v)``
(GGX ``D`` and separable Smith ``G1``, Walter et al. 2007; ``α = roughness²``), with the
guards of :mod:`invrender.shading.brdf` term for term. The backward is analytic: it
recomputes each point's terms (nothing saved but the inputs) and returns the gradient
of the texels ``[N, 7]`` (albedo, roughness, tangent-space normal); light samples of
zero weight are skipped in both. Values and gradients equal the PyTorch kernel's
(:func:`~invrender.render.core._shade_kernel`) to rounding; the tests hold them to it,
forward and backward, and to finite differences in float64.

It applies where the model is ``lambert_ggx`` with a constant ``k_s``, every tensor is
float32 or float64 on the CPU and only the texels need gradients (the fit's maps with
fixed geometry); elsewhere (other models, CUDA, half precision, gradients to the
geometry or the lights) :func:`native_shade` returns None and the caller shades with
the PyTorch kernel.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch

from invrender.mapping.frame import SurfaceFrame
from invrender.ops import texture_kernel
from invrender.shading.models import DEFAULT_MODEL, Material

if TYPE_CHECKING:
    from invrender.render.core import LightSamples

__all__ = ["native_shade", "native_applies"]

_TYPES = (torch.float32, torch.float64)


class _NativeShade(torch.autograd.Function):
    """``[N, F·3]`` radiance from the texels ``[N, 7]`` and the fixed geometry; the
    gradient reaches the texels only."""

    @staticmethod
    def forward(ctx: Any, texels: torch.Tensor, geometry: tuple[torch.Tensor, ...],
                frames: int, lights: int, k_s: float) -> torch.Tensor:
        ctx.save_for_backward(texels, *geometry)
        ctx.counts = (frames, lights, k_s)
        return texture_kernel.native_module().shade_forward(texels, *geometry, frames,
                                                            lights, k_s)

    @staticmethod
    def backward(ctx: Any, grad_out: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        frames, lights, k_s = ctx.counts
        grad = texture_kernel.native_module().shade_backward(
            *ctx.saved_tensors, grad_out.contiguous(), frames, lights, k_s)
        return grad, None, None, None, None


def native_applies(model: str, constants: dict[str, float], device: torch.device | str,
                   dtype: torch.dtype) -> bool:
    """Whether the native kernel shades ``model`` with ``constants`` on ``device`` in
    ``dtype`` (before looking at which inputs need gradients), building it on the first
    call."""
    return (model == DEFAULT_MODEL and set(constants) <= {"k_s"}
            and all(isinstance(v, float | int) for v in constants.values())
            and torch.device(device).type == "cpu" and dtype in _TYPES
            and texture_kernel.available())


def native_shade(texels: torch.Tensor, frame: SurfaceFrame, view_dir: torch.Tensor,
                 light: LightSamples, material: Material) -> torch.Tensor | None:
    """:func:`~invrender.render.core.shade_texels`'s ``[N, F·3]`` through the native
    kernel, or None where it does not apply (see the module docs).

    Args:
        texels: ``[N, 7]`` (albedo, roughness, tangent-space normal); frame, view_dir:
            ``[N, 3]`` each; light: ``[N, F·K, 3]`` directions and weights.
    """
    geometry = (frame.tangent, frame.bitangent, frame.normal, view_dir, light.direction,
                light.weight)
    constants = dict(material.constants)
    if (texels.ndim != 2 or texels.shape[1] != 7 or light.direction.ndim != 3
            or any(g.requires_grad for g in geometry)
            or any(g.dtype != texels.dtype or g.device != texels.device for g in geometry)
            or not native_applies(material.model, constants, texels.device, texels.dtype)):
        return None
    return _NativeShade.apply(texels.contiguous(), tuple(g.contiguous() for g in geometry),
                              light.frames, light.per_frame, float(constants.get("k_s", 0.0)))
