"""Priors of the fit.

- :func:`laplacian_penalty` on the height everywhere: central differences cannot see
  a checkerboard, so the images leave it free; a small Laplacian penalty removes it.
- :func:`weak_data_prior` where the images say little: each texel's term is weighted by
  ``1 − confidence`` (:mod:`invrender.fit.observation`) — every parameter map is held to
  its neighbourhood (L1 of the difference to the mean of the 4 neighbours, in units of
  the parameter's range, so edges survive where the data has them; the lobe parameters
  with their own confidence, as a texel seen by many pixels may still never show its
  highlight) and the height to
  flatness (L1 of the tangent-space normal's tangential part) — normalised like the data
  term (per pixel-frame of observation), so a texel seen by about ``κ`` pixel-frames
  feels data and prior alike, and one that no frame sees follows the prior alone.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
import torch.nn.functional as F

from invrender.shading.models import ModelSpec

__all__ = ["laplacian_penalty", "weak_data_prior", "neighbour_mean"]


def laplacian_penalty(height: torch.Tensor) -> torch.Tensor:
    """Mean squared discrete Laplacian of ``[H, W, 1]`` (penalises the checkerboard that
    central differences cannot see)."""
    h = height[..., 0]
    lap = (h[1:-1, :-2] + h[1:-1, 2:] + h[:-2, 1:-1] + h[2:, 1:-1] - 4 * h[1:-1, 1:-1])
    return (lap * lap).mean()


def neighbour_mean(x: torch.Tensor) -> torch.Tensor:
    """``[H, W, C]`` mean of each texel's 4 neighbours (edges replicated)."""
    img = F.pad(x.permute(2, 0, 1)[None], (1, 1, 1, 1), mode="replicate")[0]
    mean = 0.25 * (img[:, :-2, 1:-1] + img[:, 2:, 1:-1] + img[:, 1:-1, :-2] + img[:, 1:-1, 2:])
    return mean.permute(1, 2, 0)


def weak_data_prior(maps: Mapping[str, torch.Tensor], spec: ModelSpec,
                    weakness: torch.Tensor, lobe_weakness: torch.Tensor,
                    observations: float) -> torch.Tensor:
    """The prior on poorly observed texels (module docstring).

    Args:
        maps: the fit's maps (``{param: [H, W, C], "normal": [H, W, 3], ...}``).
        weakness: ``[H, W]`` per-texel weight ``κ (1 − confidence)`` of every map but
            the lobe parameters, which take ``lobe_weakness`` (from their own
            confidence: how much the frames' radiance moves with them).
        observations: the data term's normaliser (its pixel-frames).
    """
    total = weakness.new_zeros(())
    for p in spec.params:
        x = maps[p.name]
        if p.log:
            x, span = torch.log(x), math.log(p.hi / p.lo)
        else:
            span = p.hi - p.lo
        dev = (x - neighbour_mean(x)).abs().mean(-1) / max(span, 1e-12)
        total = total + ((lobe_weakness if p.lobe else weakness) * dev).sum()
    tangential = maps["normal"][..., :2].abs().sum(-1)
    total = total + (weakness * tangential).sum()
    return total / max(observations, 1.0)
