"""Map parameterisations: unconstrained tensors → maps in their valid ranges.

Each map is the sum of a multi-resolution pyramid of parameter images (level ``k``
at ``R/2^k``, bilinearly upsampled), so that Adam moves low frequencies as fast as
high ones — a plain per-texel height converges like a diffusion through central
differences, i.e. very slowly at low frequencies.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from invrender.scene.maps import MaterialMaps, normal_from_height

ROUGHNESS_MIN = 0.02


def _logit(p: float) -> float:
    p = min(max(p, 1e-4), 1 - 1e-4)
    return math.log(p / (1 - p))


class PyramidImage(torch.nn.Module):
    """A ``[H, W, C]`` image as a sum of ``levels`` upsampled parameter images."""

    def __init__(self, height: int, width: int, channels: int, levels: int, init: float):
        super().__init__()
        self.size = (height, width)
        shapes = []
        for k in range(levels):
            h, w = max(1, height >> k), max(1, width >> k)
            if shapes and (h, w) == shapes[-1]:
                break
            shapes.append((h, w))
        self.levels = torch.nn.ParameterList(
            [torch.nn.Parameter(torch.zeros(1, channels, h, w)) for h, w in shapes])
        with torch.no_grad():
            self.levels[-1].fill_(init)

    def forward(self) -> torch.Tensor:
        out = self.levels[0]
        for lvl in self.levels[1:]:
            out = out + F.interpolate(lvl, size=self.size, mode="bilinear", align_corners=False)
        return out[0].permute(1, 2, 0)


class MaterialParams(torch.nn.Module):
    """Albedo (sigmoid), roughness (sigmoid onto ``[ROUGHNESS_MIN, 1]``) and height
    (raw, in units of ``height_scale``); the normal map is derived from the height with
    the same central-difference rule as the data, so it is integrable by construction."""

    def __init__(self, resolution: tuple[int, int], levels: int, height_scale: float,
                 uv_scale: tuple[float, float], albedo_init: float = 0.5,
                 roughness_init: float = 0.5):
        super().__init__()
        h, w = resolution
        self.height_scale = height_scale
        self.uv_scale = uv_scale
        r0 = (roughness_init - ROUGHNESS_MIN) / (1 - ROUGHNESS_MIN)
        self.albedo = PyramidImage(h, w, 3, levels, _logit(albedo_init))
        self.roughness = PyramidImage(h, w, 1, levels, _logit(r0))
        self.height = PyramidImage(h, w, 1, levels, 0.5)

    def height_map(self) -> torch.Tensor:
        return self.height()

    def forward(self) -> MaterialMaps:
        albedo = torch.sigmoid(self.albedo())
        rough = ROUGHNESS_MIN + (1 - ROUGHNESS_MIN) * torch.sigmoid(self.roughness())
        height = self.height()
        normal = normal_from_height(height, self.height_scale, self.uv_scale)
        return MaterialMaps(albedo=albedo, roughness=rough, height=height, normal=normal)


def laplacian_penalty(height: torch.Tensor) -> torch.Tensor:
    """Mean squared discrete Laplacian of ``[H, W, 1]`` (penalises the checkerboard that
    central differences cannot see)."""
    h = height[..., 0]
    lap = (h[1:-1, :-2] + h[1:-1, 2:] + h[:-2, 1:-1] + h[2:, 1:-1] - 4 * h[1:-1, 1:-1])
    return (lap * lap).mean()
