"""Scores of recovered maps and re-rendered images."""

from __future__ import annotations

import math

import torch

from invrender.shading.models import ModelSpec


def psnr(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """PSNR in dB of linear radiance clipped to [0, 1] (peak 1), over ``mask`` pixels.

    Args:
        pred, target: ``[..., 3]``; mask: ``[...]`` bool (default: all).
    """
    p = pred.clamp(0, 1)
    t = target.clamp(0, 1)
    se = ((p - t) ** 2).mean(-1)
    mse = se[mask].mean() if mask is not None else se.mean()
    mse = float(mse)
    return float("inf") if mse <= 0 else -10.0 * math.log10(mse)


def angular_error_deg(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Angle in degrees between unit vectors ``[..., 3]`` (robust near 0 and 180)."""
    cross = torch.linalg.cross(a, b).norm(dim=-1)
    dot = (a * b).sum(-1)
    return torch.rad2deg(torch.atan2(cross, dot))


def rmse(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    se = ((a - b) ** 2).mean(-1) if a.ndim == 3 else (a - b) ** 2
    if mask is not None:
        if not bool(mask.any()):
            return float("nan")
        se = se[mask]
    return float(se.mean().sqrt())


def map_errors(maps: dict[str, torch.Tensor], true: dict[str, torch.Tensor],
               spec: ModelSpec, constrained: torch.Tensor | None, height_scale: float
               ) -> dict[str, float]:
    """Per-parameter RMSE (``<name>_rmse``; lobe parameters as ``<name>_rmse_all`` and,
    with a mask, ``<name>_rmse_constrained``), height RMSE after removing the mean (map
    units and world units) and normal mean/median angular error in degrees."""
    out: dict[str, float] = {}
    for p in spec.params:
        if p.name not in true:
            continue
        a, b = maps[p.name].detach(), true[p.name]
        if getattr(p, "log", False):  # decades: score the error in log10
            out[f"{p.name}_rmse_log10"] = rmse(torch.log10(a), torch.log10(b))
            if constrained is not None and p.lobe:
                out[f"{p.name}_rmse_log10_constrained"] = rmse(torch.log10(a), torch.log10(b),
                                                               constrained)
            continue
        if p.lobe:
            out[f"{p.name}_rmse_all"] = rmse(a, b)
            if constrained is not None:
                out[f"{p.name}_rmse_constrained"] = rmse(a, b, constrained)
        else:
            out[f"{p.name}_rmse"] = rmse(a, b)
    if constrained is not None:
        out["constrained_fraction"] = float(constrained.float().mean())
    if "height" in true:
        h = maps["height"].detach()[..., 0]
        th = true["height"][..., 0]
        e = rmse(h - h.mean(), th - th.mean())
        out["height_rmse"] = e
        out["height_rmse_world"] = e * height_scale
    if "normal" in true:
        ang = angular_error_deg(maps["normal"].detach(), true["normal"])
        out["normal_mae_deg"] = float(ang.mean())
        out["normal_median_deg"] = float(ang.median())
    return out
