"""Scores of recovered maps against true ones, and which texels the data constrains."""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn.functional as F

from invrender.fit.forward import FixedShading
from invrender.ops.metrics import angular_error_deg
from invrender.render.core import shade_texels, texel_table
from invrender.shading.models import Material, ModelSpec

__all__ = ["rmse", "map_errors", "constrained_texels", "resample_maps"]


def rmse(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """Root mean square of ``a − b`` (channels averaged) over ``mask`` (nan if empty)."""
    se = ((a - b) ** 2).mean(-1) if a.ndim == 3 else (a - b) ** 2
    if mask is not None:
        if not bool(mask.any()):
            return float("nan")
        se = se[mask]
    return float(se.mean().sqrt())


def resample_maps(maps: Mapping[str, torch.Tensor], size: tuple[int, int]
                  ) -> dict[str, torch.Tensor]:
    """Every ``[H, W, C]`` map bilinearly resampled to ``size`` (normals renormalised)."""
    out = {}
    for k, m in maps.items():
        if tuple(m.shape[:2]) == tuple(size):
            out[k] = m
            continue
        x = F.interpolate(m.permute(2, 0, 1)[None].float(), size=size, mode="bilinear",
                          align_corners=False)[0].permute(1, 2, 0)
        out[k] = F.normalize(x, dim=-1) if k == "normal" else x
    return out


def _scores(name: str, a: torch.Tensor, b: torch.Tensor, masks: Mapping[str, torch.Tensor]
            ) -> dict[str, float]:
    return {f"{name}{suffix}": rmse(a, b, m) for suffix, m in masks.items()}


def map_errors(maps: Mapping[str, torch.Tensor], true: Mapping[str, torch.Tensor],
               spec: ModelSpec, height_scale: float,
               masks: Mapping[str, torch.Tensor] | None = None,
               lobe_masks: Mapping[str, torch.Tensor] | None = None) -> dict[str, float]:
    """Per-parameter RMSE (``<name>_rmse``; log-spanning parameters in log10 as
    ``<name>_rmse_log10``), the height RMSE after removing the mean (map units and world
    units) and the normals' mean/median angular error in degrees, each over all texels
    and, for every ``masks`` entry ``suffix → [H, W]`` bool, with that suffix (e.g.
    ``_well`` for well-observed texels); the lobe parameters use ``lobe_masks`` where it
    has the suffix (their own notion of observed: the highlight was seen)."""
    masks = {"": None, **(masks or {})}
    lobe = {**masks, **(lobe_masks or {})}
    maps = resample_maps({k: v.detach() for k, v in maps.items()}, true["normal"].shape[:2])
    out: dict[str, float] = {}
    for p in spec.params:
        if p.name not in true:
            continue
        a, b = maps[p.name], true[p.name][..., :p.channels]
        m = lobe if p.lobe else masks
        if p.log:
            out.update(_scores(f"{p.name}_rmse_log10", torch.log10(a), torch.log10(b), m))
        else:
            out.update(_scores(f"{p.name}_rmse", a, b, m))
    if "height" in true:
        h, th = maps["height"][..., 0], true["height"][..., 0]
        for suffix, m in masks.items():
            sel = torch.ones_like(h, dtype=torch.bool) if m is None else m
            if not bool(sel.any()):
                continue
            e = rmse(h[sel] - h[sel].mean(), th[sel] - th[sel].mean())
            out[f"height_rmse{suffix}"] = e
            out[f"height_rmse_world{suffix}"] = e * height_scale
    if "normal" in true:
        ang = angular_error_deg(maps["normal"], true["normal"])
        for suffix, m in masks.items():
            sel = ang if m is None else ang[m]
            if sel.numel():
                out[f"normal_mae_deg{suffix}"] = float(sel.mean())
                out[f"normal_median_deg{suffix}"] = float(sel.median())
    return out


def constrained_texels(fixed: FixedShading, uv: torch.Tensor, true: Mapping[str, torch.Tensor],
                       material: Material, step: float = 0.05, threshold: float = 0.01
                       ) -> torch.Tensor:
    """``[R, R]`` bool: texels whose lobe parameters (roughness, shininess, ...) the
    frames constrain: in some frame, moving every lobe parameter by ``step`` of its range
    changes a sample's radiance by at least ``threshold`` (relative). Where no frame shows
    a texel's highlight this is false: the images say nothing about its lobe. A model
    without lobe parameters constrains nothing.

    Args:
        fixed: the frames' fixed shading; uv: ``[N, 2]`` of its samples.
        true: the true maps at the fit's resolution.
    """
    spec = material.spec
    R_h, R_w = true["normal"].shape[:2]
    dev = uv.device
    if not spec.lobe_params:
        return torch.zeros(R_h, R_w, dtype=torch.bool, device=dev)
    fx = fixed
    args = (fx.frame, fx.view_dir, fx.light, material)
    with torch.no_grad():
        base = shade_texels(fx.look_up(texel_table(true, spec)), *args)
        base = base.view(-1, fx.frames, 3).sum(-1)
        change = torch.zeros_like(base)
        for sign in (-1.0, 1.0):
            moved = dict(true)
            for p in spec.lobe_params:
                moved[p.name] = (true[p.name] + sign * step * (p.hi - p.lo)).clamp(p.lo, p.hi)
            other = shade_texels(fx.look_up(texel_table(moved, spec)), *args)
            change = torch.maximum(change, (other.view(-1, fx.frames, 3).sum(-1) - base).abs())
        frac = (change / base.clamp_min(1e-8)).amax(1)
        col = (uv[:, 0] * R_w).long().clamp(0, R_w - 1)
        row = (uv[:, 1] * R_h).long().clamp(0, R_h - 1)
        best = torch.zeros(R_h * R_w, dtype=frac.dtype, device=dev).scatter_reduce_(
            0, row * R_w + col, frac, reduce="amax")
    return best.view(R_h, R_w) >= threshold
