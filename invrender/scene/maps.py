"""Material maps and the height → tangent-space normal rule.

Texture tensors are ``[H, W, C]`` channels-last, row 0 at ``v = 0`` (top).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

MAP_NAMES = ("albedo", "roughness", "height", "normal")


@dataclass
class MaterialMaps:
    """The maps a fit recovers.

    Attributes:
        albedo: ``[H, W, 3]`` linear diffuse albedo in [0, 1].
        roughness: ``[H, W, 1]`` perceptual roughness in [0, 1] (GGX ``alpha = roughness²``).
        height: ``[H, W, 1]`` in [0, 1], scaled by ``height_scale`` world units.
        normal: ``[H, W, 3]`` unit tangent-space normals (``+Z`` out of the surface,
            ``+Y`` toward decreasing ``v``), i.e. not yet encoded as ``0.5·n + 0.5``.
    """

    albedo: torch.Tensor
    roughness: torch.Tensor
    height: torch.Tensor
    normal: torch.Tensor

    def as_dict(self) -> dict[str, torch.Tensor]:
        return {k: getattr(self, k) for k in MAP_NAMES}

    def detach(self) -> MaterialMaps:
        return MaterialMaps(**{k: v.detach() for k, v in self.as_dict().items()})


def _pad_extrapolate(h: torch.Tensor, dim: int) -> torch.Tensor:
    """Pad one sample each side of ``dim`` by linear extrapolation, so that a
    central difference at the border equals the one-sided difference."""
    n = h.shape[dim]
    if n < 2:
        return torch.cat([h, h, h], dim=dim)
    first, second = h.narrow(dim, 0, 1), h.narrow(dim, 1, 1)
    last, before = h.narrow(dim, n - 1, 1), h.narrow(dim, n - 2, 1)
    return torch.cat([2 * first - second, h, 2 * last - before], dim=dim)


def height_slopes(height: torch.Tensor, height_scale: float, uv_scale: tuple[float, float],
                  wrap: str = "clamp") -> tuple[torch.Tensor, torch.Tensor]:
    """World-space slopes of the displaced surface along the tangent frame.

    Central differences at texel centres: with ``s = height_scale``, texel pitch
    ``Δx = |∂p/∂u|/W`` and ``Δy = |∂p/∂v|/H``,

    ``dX = s·(h[i, j+1] − h[i, j−1]) / (2Δx)``,  ``dY = s·(h[i−1, j] − h[i+1, j]) / (2Δy)``

    (``+Y`` is toward decreasing ``v``, i.e. up the image). At the border,
    ``wrap="clamp"`` uses one-sided differences and ``"repeat"`` wraps around.

    Args:
        height: ``[H, W, 1]`` or ``[H, W]``.
    Returns:
        ``(dX, dY)``, each ``[H, W]``.
    """
    h = height[..., 0] if height.ndim == 3 else height
    if h.ndim != 2:
        raise ValueError(f"height must be [H, W, 1] or [H, W], got {tuple(height.shape)}")
    rows, cols = h.shape
    dx = uv_scale[0] / cols
    dy = uv_scale[1] / rows
    if wrap == "repeat":
        hp = torch.cat([h[-1:], h, h[:1]], dim=0)
        hp = torch.cat([hp[:, -1:], hp, hp[:, :1]], dim=1)
    elif wrap == "clamp":
        hp = _pad_extrapolate(_pad_extrapolate(h, 0), 1)
    else:
        raise ValueError(f"wrap must be 'clamp' or 'repeat', got {wrap!r}")
    d_x = height_scale * (hp[1:-1, 2:] - hp[1:-1, :-2]) / (2 * dx)
    d_y = height_scale * (hp[:-2, 1:-1] - hp[2:, 1:-1]) / (2 * dy)
    return d_x, d_y


def normal_from_height(height: torch.Tensor, height_scale: float,
                       uv_scale: tuple[float, float], wrap: str = "clamp") -> torch.Tensor:
    """Tangent-space unit normals ``[H, W, 3]`` of the surface displaced by ``height``:
    ``n = normalize(−dX, −dY, 1)`` with the slopes of :func:`height_slopes`.

    Args:
        height: ``[H, W, 1]`` in [0, 1].
        height_scale: world units of ``height = 1``.
        uv_scale: ``(|∂p/∂u|, |∂p/∂v|)`` of the mesh (``Mesh.uv_scale()``).
    """
    d_x, d_y = height_slopes(height, height_scale, uv_scale, wrap)
    n = torch.stack([-d_x, -d_y, torch.ones_like(d_x)], dim=-1)
    return n / n.norm(dim=-1, keepdim=True)


def encode_normal(n: torch.Tensor) -> torch.Tensor:
    """Unit tangent-space normals → stored values ``0.5·n + 0.5`` in [0, 1]."""
    return 0.5 * n + 0.5


def decode_normal(encoded: torch.Tensor) -> torch.Tensor:
    """Stored ``[..., 3]`` values in [0, 1] → unit normals (renormalised)."""
    n = 2.0 * encoded - 1.0
    return n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
