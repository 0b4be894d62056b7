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

from invrender.scene.maps import normal_from_height
from invrender.shading.models import ModelSpec


def _logit(p: float) -> float:
    p = min(max(p, 1e-4), 1 - 1e-4)
    return math.log(p / (1 - p))


def _scaled(p, value: float) -> float:
    """A parameter value in the space the fit moves it in: log for ``p.log`` parameters
    spanning decades (e.g. shininess), linear otherwise."""
    return math.log(value) if getattr(p, "log", False) else value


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
    """One pyramid per parameter of a material model, mapped into its range
    ``[lo, hi]`` by a sigmoid, and a height (raw, in units of ``height_scale``); the
    normal map is derived from the height with the same central-difference rule as the
    data, so it is integrable by construction.

    ``forward()`` returns ``{param name: [H, W, C], "height": [H, W, 1],
    "normal": [H, W, 3]}``.
    """

    def __init__(self, spec: ModelSpec, resolution: tuple[int, int], levels: int,
                 height_scale: float, uv_scale: tuple[float, float],
                 init: dict[str, float] | None = None):
        super().__init__()
        h, w = resolution
        self.spec = spec
        self.height_scale = height_scale
        self.uv_scale = uv_scale
        init = init or {}
        self.maps = torch.nn.ModuleDict()
        for p in spec.params:
            v = min(max(init.get(p.name, p.default), p.lo), p.hi)
            lo, hi, v = _scaled(p, p.lo), _scaled(p, p.hi), _scaled(p, v)
            t = (v - lo) / (hi - lo) if hi > lo else 0.5
            # a start on (or next to) a bound would sit deep in the sigmoid's flat tail
            # (logit ±9.2), further than Adam moves it in a whole fit: start within
            # [2 %, 98 %] of the range (logit ±3.9)
            t = min(max(t, 0.02), 0.98)
            self.maps[p.name] = PyramidImage(h, w, p.channels, levels, _logit(t))
        self.height = PyramidImage(h, w, 1, levels, 0.5)

    def forward(self) -> dict[str, torch.Tensor]:
        out = {}
        for p in self.spec.params:
            lo, hi = _scaled(p, p.lo), _scaled(p, p.hi)
            x = lo + (hi - lo) * torch.sigmoid(self.maps[p.name]())
            out[p.name] = torch.exp(x) if getattr(p, "log", False) else x
        out["height"] = self.height()
        out["normal"] = normal_from_height(out["height"], self.height_scale, self.uv_scale)
        return out


def laplacian_penalty(height: torch.Tensor) -> torch.Tensor:
    """Mean squared discrete Laplacian of ``[H, W, 1]`` (penalises the checkerboard that
    central differences cannot see)."""
    h = height[..., 0]
    lap = (h[1:-1, :-2] + h[1:-1, 2:] + h[:-2, 1:-1] + h[2:, 1:-1] - 4 * h[1:-1, 1:-1])
    return (lap * lap).mean()
