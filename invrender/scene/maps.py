"""Material maps and the tangent-space normal encoding (the height → normal rule is
:func:`invrender.mapping.height.normal_from_height`).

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


def encode_normal(n: torch.Tensor) -> torch.Tensor:
    """Unit tangent-space normals → stored values ``0.5·n + 0.5`` in [0, 1]."""
    return 0.5 * n + 0.5


def decode_normal(encoded: torch.Tensor) -> torch.Tensor:
    """Stored ``[..., 3]`` values in [0, 1] → unit normals (renormalised)."""
    n = 2.0 * encoded - 1.0
    return n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
