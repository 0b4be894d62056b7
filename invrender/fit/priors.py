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
- Where the shading is ambiguous (:attr:`~invrender.fit.observation.Observation.
  shading_confidence` ``s`` below the confidence ``c``: lit by one light at a grazing
  angle, a texel's pixels cannot tell a darker albedo from a normal tilted toward the
  light) every map but the lobe's also takes :func:`edge_variation`, weighted up to
  ``ambiguity_weight · κ (1 − s)`` on the texels a pixel resolves, and the lobe's
  smoothness is weighted by ``s`` instead of ``c``; the height's flatness keeps ``c`` (a
  flat normal is no likelier there than elsewhere).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from invrender.fit.observation import Observation
from invrender.shading.models import ModelSpec

__all__ = ["laplacian_penalty", "weak_data_prior", "neighbour_mean", "edge_variation",
           "PriorWeights", "prior_weights"]


@dataclass(frozen=True)
class PriorWeights:
    """Per-texel weights ``[H, W]`` of :func:`weak_data_prior`'s terms.

    Attributes:
        maps: smoothness of every map but the lobe's (the albedo, ...).
        lobe: smoothness of the lobe maps (roughness, shininess, ...).
        flat: flatness of the height.
        follow: the extra smoothness of every map but the lobe's where the shading is
            ambiguous (:func:`edge_variation`).
    """

    maps: torch.Tensor
    lobe: torch.Tensor
    flat: torch.Tensor
    follow: torch.Tensor


def prior_weights(obs: Observation, informative: torch.Tensor | None, kappa: float,
                  ambiguity_weight: float) -> PriorWeights:
    """The weights of ``obs`` (module docstring), with ``c`` its confidence and ``s``
    its shading confidence (``s ≤ c``): ``κ (1 − c)`` for the height's flatness and the
    albedo's smoothness, then for the albedo the edge variation that takes its weight up
    to ``κ w (1 − s) min(1, pixels)`` (``w``: ``ambiguity_weight``; a texel seen by less
    than a pixel is not resolved alone, and the pyramid's detail masks hold it to what
    its block's pixels resolve), and ``κ (1 − informative · s)`` for the lobe,
    ``informative [H, W]`` being the share of a texel's pixels that show its lobe (None:
    the lobe is not fitted)."""
    conf = obs.confidence
    shading = conf if obs.shading_confidence is None else obs.shading_confidence
    lobe = kappa * (1.0 - (shading if informative is None else informative * shading))
    resolved = obs.pixels.clamp(0.0, 1.0)  # a minified texel's detail is the pyramid's
    follow = (ambiguity_weight * (1.0 - shading) * resolved - (1.0 - conf)).clamp_min(0.0)
    return PriorWeights(kappa * (1.0 - conf), lobe, kappa * (1.0 - conf), kappa * follow)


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


def edge_variation(x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """``Σ_edges max(w_i, w_j) · mean_c |x_i − x_j|`` over the 4-neighbour edges of
    ``x [H, W, C]`` with per-texel ``weight [H, W]``: an edge weighs as its heavier end,
    so a heavily weighted texel and its neighbour are drawn together, never apart."""
    dy = (x[1:] - x[:-1]).abs().mean(-1) * torch.maximum(weight[1:], weight[:-1])
    dx = (x[:, 1:] - x[:, :-1]).abs().mean(-1) * torch.maximum(weight[:, 1:], weight[:, :-1])
    return 0.5 * (dy.sum() + dx.sum())


def weak_data_prior(maps: Mapping[str, torch.Tensor], spec: ModelSpec,
                    weights: PriorWeights, observations: float) -> torch.Tensor:
    """The prior on poorly observed texels (module docstring).

    Args:
        maps: the fit's maps (``{param: [H, W, C], "normal": [H, W, 3], ...}``).
        weights: each term's per-texel weight (:func:`prior_weights`).
        observations: the data term's normaliser (its pixel-frames).
    """
    total = weights.flat.new_zeros(())
    for p in spec.params:
        x = maps[p.name]
        if p.log:
            x, span = torch.log(x), math.log(p.hi / p.lo)
        else:
            span = p.hi - p.lo
        span = max(span, 1e-12)
        dev = (x - neighbour_mean(x)).abs().mean(-1) / span
        total = total + ((weights.lobe if p.lobe else weights.maps) * dev).sum()
        if not p.lobe:
            total = total + edge_variation(x, weights.follow) / span
    tangential = maps["normal"][..., :2].abs().sum(-1)
    total = total + (weights.flat * tangential).sum()
    return total / max(observations, 1.0)
