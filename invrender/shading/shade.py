"""Shading sums ``f_r · E`` over lights, with ``E`` the irradiance at the point."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

from invrender.scene.lights import PointLight


def point_light_tensors(lights: Sequence[PointLight], dtype=torch.float32,
                        device=None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Stack lights: positions ``[K, 3]``, intensities ``[K, 3]``, attenuation ``[K, 3]``
    (``kc, kl, kq``)."""
    pos = torch.tensor([lt.position for lt in lights], dtype=dtype, device=device)
    inten = torch.tensor([lt.intensity for lt in lights], dtype=dtype, device=device)
    att = torch.tensor([[lt.kc, lt.kl, lt.kq] for lt in lights], dtype=dtype, device=device)
    return pos, inten, att


def shade_point_lights(brdf: Callable[..., torch.Tensor], position: torch.Tensor,
                       normal: torch.Tensor, geometric_normal: torch.Tensor,
                       view_dir: torch.Tensor, light_position: torch.Tensor,
                       light_intensity: torch.Tensor, params: dict,
                       light_attenuation: torch.Tensor | None = None,
                       per_light: bool = False) -> torch.Tensor:
    """Outgoing radiance toward the viewer from point lights (no shadows).

    ``L_o = Σ_k f_r(n, l_k, v) · I_k / (kc + kl·d + kq·d²) · max(n·l_k, 0)``.
    As Mitsuba's ``normalmap``, a sample is dark where ``l`` or ``v`` is below the
    geometric (interpolated) normal even if the mapped normal faces them.

    Args:
        brdf: a registered BRDF function.
        position, normal, geometric_normal, view_dir: ``[..., 3]`` (unit vectors).
        light_position, light_intensity: ``[..., K, 3]`` or ``[K, 3]``, broadcast
            against ``position[..., None, :]``.
        params: BRDF parameters ``[..., C]`` (broadcast over the light axis).
        light_attenuation: ``[K, 3]`` ``(kc, kl, kq)``; ``None`` means inverse square.
        per_light: return ``[..., K, 3]`` (one radiance per light) instead of the sum.
    Returns:
        ``[..., 3]`` radiance (``[..., K, 3]`` with ``per_light``).
    """
    to_light = light_position - position[..., None, :]
    d2 = (to_light * to_light).sum(-1, keepdim=True).clamp_min(1e-12)
    l = to_light * torch.rsqrt(d2)
    if light_attenuation is None:
        falloff = 1.0 / d2
    else:
        kc, kl, kq = light_attenuation.unbind(-1)
        d = torch.sqrt(d2)
        falloff = 1.0 / (kc[..., None] + kl[..., None] * d + kq[..., None] * d2).clamp_min(1e-12)
    n = normal[..., None, :]
    v = view_dir[..., None, :]
    p = {k: (t[..., None, :] if isinstance(t, torch.Tensor) and t.ndim >= 2 else t)
         for k, t in params.items()}
    f = brdf(n, l, v, **p)
    cos_l = (n * l).sum(-1, keepdim=True).clamp_min(0.0)
    above = ((geometric_normal[..., None, :] * l).sum(-1, keepdim=True) > 0) & (
        (geometric_normal * view_dir).sum(-1, keepdim=True)[..., None, :] > 0)
    radiance = torch.where(above, f * light_intensity * falloff * cos_l, torch.zeros_like(f))
    return radiance if per_light else radiance.sum(-2)
