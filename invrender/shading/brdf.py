"""BRDFs: pure functions of unit vectors ``n, l, v`` (``[..., 3]``) and parameters
that broadcast against them; each returns ``f_r`` ``[..., C]`` (not multiplied by
the cosine).

Numerical guards (all models): cosines are clamped to ``COS_EPS`` before they
divide, the GGX ``alpha`` has the floor ``ALPHA_MIN``, and half vectors are
normalised with an epsilon, so values and gradients stay finite at grazing
angles, ``l = -v`` and roughness 0.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

COS_EPS = 1e-6
ALPHA_MIN = 1e-4

BRDFS: dict[str, Callable[..., torch.Tensor]] = {}


def register_brdf(name: str) -> Callable:
    """Decorator: register a BRDF function under ``name``."""

    def deco(fn: Callable) -> Callable:
        if name in BRDFS:
            raise ValueError(f"BRDF {name!r} is already registered")
        BRDFS[name] = fn
        return fn

    return deco


def get_brdf(name: str) -> Callable[..., torch.Tensor]:
    """The BRDF registered as ``name``; ``KeyError`` lists the known names."""
    try:
        return BRDFS[name]
    except KeyError:
        raise KeyError(f"unknown BRDF {name!r}; known: {sorted(BRDFS)}") from None


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a * b).sum(-1, keepdim=True)


def safe_normalize(x: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """``x / |x|`` with a finite value and gradient at ``x = 0``."""
    return x * torch.rsqrt((x * x).sum(-1, keepdim=True) + eps)


def ggx_d(cos_h: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """GGX / Trowbridge-Reitz normal distribution (Walter et al. 2007, eq. 33):

    ``D(h) = α² / (π · ((n·h)² (α² − 1) + 1)²)`` for ``n·h > 0``, else 0.
    """
    a2 = alpha * alpha
    c2 = cos_h * cos_h
    denom = c2 * (a2 - 1.0) + 1.0
    return torch.where(cos_h > 0, a2 / (math.pi * denom * denom), torch.zeros_like(denom))


def smith_g1_ggx(cos_w: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """Smith masking for GGX (Walter et al. 2007, eq. 34):

    ``G1(w) = 2 (n·w) / ((n·w) + sqrt(α² + (1 − α²)(n·w)²))``, for ``n·w > 0``.
    """
    c = cos_w.clamp_min(COS_EPS)
    a2 = alpha * alpha
    g = 2.0 * c / (c + torch.sqrt(a2 + (1.0 - a2) * c * c))
    return torch.where(cos_w > 0, g, torch.zeros_like(g))


@register_brdf("lambert_ggx")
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
