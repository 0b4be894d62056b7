"""BRDFs: pure functions of unit vectors ``n, l, v`` (``[..., 3]``) and parameters
that broadcast against them; each returns ``f_r`` ``[..., C]`` (not multiplied by
the cosine).

Numerical guards (all models; the full list is in :mod:`invrender.shading.terms`):
cosines are clamped to ``COS_EPS`` before they divide, microfacet ``alpha`` has the
floor ``ALPHA_MIN``, half vectors are normalised with an epsilon
(:func:`safe_normalize`), square roots go through :func:`safe_sqrt`, and
:func:`half_safe` evaluates float16/bfloat16 inputs in float32, so values and
gradients stay finite at grazing angles, ``l = -v``, zero-length inputs and roughness 0.

The other models live in :mod:`invrender.shading.classic` and
:mod:`invrender.shading.microfacet`; :mod:`invrender.shading.models` declares each
one (its :class:`~invrender.shading.models.ModelSpec`).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import torch

COS_EPS = 1e-6
ALPHA_MIN = 1e-4
TINY = 1e-12
HALF_TYPES = (torch.float16, torch.bfloat16)


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a * b).sum(-1, keepdim=True)


def safe_normalize(x: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """``x / |x|`` with a finite value and gradient at ``x = 0``."""
    return x * torch.rsqrt((x * x).sum(-1, keepdim=True) + eps)


def safe_sqrt(x: torch.Tensor) -> torch.Tensor:
    """``√x`` for ``x > TINY``, else 0; value and gradient finite everywhere."""
    return torch.where(x > TINY, torch.sqrt(x.clamp_min(TINY)), torch.zeros_like(x))


class _FiniteCast(torch.autograd.Function):
    """``x.to(dtype)`` clamped to the finite range of ``dtype``; the gradient is cast
    back to ``x.dtype`` clamped to that type's finite range (NaN → 0)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        ctx.src = x.dtype
        big = min(torch.finfo(dtype).max, torch.finfo(x.dtype).max)
        return torch.nan_to_num(x, nan=0.0, posinf=big, neginf=-big).clamp(-big, big).to(dtype)

    @staticmethod
    def backward(ctx, g: torch.Tensor):
        big = min(torch.finfo(ctx.src).max, torch.finfo(g.dtype).max)
        g = torch.nan_to_num(g, nan=0.0, posinf=big, neginf=-big).clamp(-big, big)
        return g.to(ctx.src), None


def half_safe(fn: Callable[..., torch.Tensor]) -> Callable[..., torch.Tensor]:
    """Decorator: evaluate ``fn`` in float32 when any tensor argument is float16 or
    bfloat16, returning the input type (clamped to its finite range, gradients too).
    float32/float64 inputs pass through untouched."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        tensors = [a for a in (*args, *kwargs.values()) if isinstance(a, torch.Tensor)]
        half = [a.dtype for a in tensors if a.dtype in HALF_TYPES]
        if not half:
            return fn(*args, **kwargs)
        out_type = half[0]

        def up(a):
            if isinstance(a, torch.Tensor) and a.is_floating_point() and a.dtype in HALF_TYPES:
                return _FiniteCast.apply(a, torch.float32)
            return a

        with torch.autocast(device_type=tensors[0].device.type, enabled=False):
            out = fn(*(up(a) for a in args), **{k: up(v) for k, v in kwargs.items()})
        return _FiniteCast.apply(out, out_type)

    return wrapper


def ggx_d(cos_h: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """GGX / Trowbridge-Reitz normal distribution (Walter et al. 2007, eq. 33):

    ``D(h) = α² / (π · ((n·h)² (α² − 1) + 1)²)`` for ``n·h > 0``, else 0.

    The denominator is evaluated as ``(1 − c²) + α² c²`` (the same number): in float32
    ``c²(α² − 1) + 1`` rounds to 0 at ``h = n`` for ``α ≲ 2·10⁻⁴`` (an ``inf``), while
    ``1 − c²`` is exact there and the sum stays ``≥ α² c² > 0``.
    """
    a2 = alpha * alpha
    c2 = cos_h * cos_h
    denom = (1.0 - c2).clamp_min(0.0) + a2 * c2
    return torch.where(cos_h > 0, a2 / (math.pi * denom * denom), torch.zeros_like(denom))


def smith_g1_ggx(cos_w: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """Smith masking for GGX (Walter et al. 2007, eq. 34):

    ``G1(w) = 2 (n·w) / ((n·w) + sqrt(α² + (1 − α²)(n·w)²))``, for ``n·w > 0``.
    """
    c = cos_w.clamp_min(COS_EPS)
    a2 = alpha * alpha
    g = 2.0 * c / (c + torch.sqrt(a2 + (1.0 - a2) * c * c))
    return torch.where(cos_w > 0, g, torch.zeros_like(g))


@half_safe
def lambert_ggx(n: torch.Tensor, l: torch.Tensor, v: torch.Tensor, albedo: torch.Tensor,
                roughness: torch.Tensor, k_s: float | torch.Tensor = 0.0) -> torch.Tensor:
    """Lambert diffuse blended with a GGX microfacet specular lobe, Fresnel = 1.

    ``f = (1 − k_s)·albedo/π + k_s · D(h)·G1(l)·G1(v) / (4 |n·l| |n·v|)``,
    ``α = roughness²`` (Burley 2012 remapping), ``D`` GGX and ``G`` separable
    Smith-GGX (Walter et al. 2007). This is Mitsuba 3's
    ``blendbsdf(weight=k_s, diffuse, roughconductor(distribution='ggx',
    material='none'))``. Zero where ``n·l ≤ 0`` or ``n·v ≤ 0``.

    The specular lobe is skipped (not evaluated) when ``k_s`` is the constant 0.

    Args:
        n, l, v: ``[..., 3]`` unit vectors (normal, to-light, to-viewer).
        albedo: ``[..., C]``; roughness: ``[..., 1]``; k_s: float or ``[..., 1]``.
    Returns:
        ``[..., C]``.
    """
    cos_l = _dot(n, l)
    cos_v = _dot(n, v)
    front = (cos_l > 0) & (cos_v > 0)
    f = albedo * ((1.0 - k_s) / math.pi)
    if not (isinstance(k_s, float | int) and k_s == 0):
        alpha = (roughness * roughness).clamp_min(ALPHA_MIN)
        h = safe_normalize(l + v)
        spec = (ggx_d(_dot(n, h), alpha) * smith_g1_ggx(cos_l, alpha)
                * smith_g1_ggx(cos_v, alpha)
                / (4.0 * cos_l.clamp_min(COS_EPS) * cos_v.clamp_min(COS_EPS)))
        f = f + k_s * spec
    return torch.where(front, f, torch.zeros_like(f))
