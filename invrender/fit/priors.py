"""Priors of the fit.

- :func:`odd_even_penalty` on the height everywhere: central differences cannot see
  a checkerboard, so the images leave it (and any slowly modulated one) nearly free; the
  penalty is zero on every quadratic, so it costs the true relief only its third
  differences.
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
from invrender.mapping.metric import SurfaceMetric
from invrender.shading.models import ModelSpec

__all__ = ["odd_even_penalty", "OddEvenRuns", "odd_even_runs", "weak_data_prior",
           "neighbour_mean", "edge_variation", "PriorWeights", "prior_weights"]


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


@dataclass(frozen=True)
class OddEvenRuns:
    """Where :func:`odd_even_penalty` applies: the runs of four texels in a row.

    Attributes:
        along_u: ``[H, W − 3]`` bool, the run starting at each texel along ``u``.
        along_v: ``[H − 3, W]`` bool, along ``v``.
        texels: the penalty's normaliser (the covered texels).
    """

    along_u: torch.Tensor
    along_v: torch.Tensor
    texels: int


def odd_even_runs(metric: SurfaceMetric) -> OddEvenRuns:
    """The runs of four texels of ``metric``'s layout that are covered by the mesh and lie
    on one chart (texels of different charts are not neighbours on the surface)."""
    chart, covered = metric.chart, metric.covered.bool()

    def runs(c: torch.Tensor, ok: torch.Tensor) -> torch.Tensor:
        first = c[:, :-3]
        same = (c[:, 1:-2] == first) & (c[:, 2:-1] == first) & (c[:, 3:] == first)
        return same & ok[:, :-3] & ok[:, 1:-2] & ok[:, 2:-1] & ok[:, 3:]

    return OddEvenRuns(runs(chart, covered), runs(chart.t(), covered.t()).t(),
                       max(int(covered.sum()), 1))


def odd_even_penalty(height: torch.Tensor, runs: OddEvenRuns | None = None) -> torch.Tensor:
    """Squared odd-even differences of ``height [H, W, 1]``, summed over ``runs`` (None:
    every run of one chart covering the map) and divided by ``runs.texels``.

    Along each axis the difference is the forward slope between texels ``j`` and ``j+1``
    less the mean of their central slopes,
    ``¼ (3 (h[j+1] − h[j]) − h[j+2] + h[j−1])``: 2 on a checkerboard of amplitude 1,
    which central differences cannot see, and 0 on every quadratic (the classic remedy
    for the odd-even decoupling of collocated grids)."""
    h = height[..., 0]

    def odd(x: torch.Tensor) -> torch.Tensor:
        return 0.25 * (3.0 * (x[:, 2:-1] - x[:, 1:-2]) - x[:, 3:] + x[:, :-3])

    a, b = odd(h), odd(h.t()).t()
    if runs is None:
        return ((a * a).sum() + (b * b).sum()) / (h.shape[0] * h.shape[1])
    a = torch.where(runs.along_u, a, torch.zeros_like(a))
    b = torch.where(runs.along_v, b, torch.zeros_like(b))
    return ((a * a).sum() + (b * b).sum()) / runs.texels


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
