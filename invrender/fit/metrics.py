"""Scores of recovered maps and re-rendered images."""

from __future__ import annotations

import math

import torch

from invrender.scene.maps import MaterialMaps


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


def map_errors(maps: MaterialMaps, true: MaterialMaps, constrained: torch.Tensor | None,
               height_scale: float) -> dict[str, float]:
    """Albedo RMSE, roughness RMSE (all texels and constrained ones), height RMSE after
    removing the mean (map units and world units), normal mean angular error."""
    m = maps.detach()
    h = m.height[..., 0] - m.height.mean()
    th = true.height[..., 0] - true.height.mean()
    ang = angular_error_deg(m.normal, true.normal)
    out = {
        "albedo_rmse": rmse(m.albedo, true.albedo),
        "roughness_rmse_all": rmse(m.roughness, true.roughness),
        "height_rmse": rmse(h, th),
        "height_rmse_world": rmse(h, th) * height_scale,
        "normal_mae_deg": float(ang.mean()),
        "normal_median_deg": float(ang.median()),
    }
    if constrained is not None:
        out["roughness_rmse_constrained"] = rmse(m.roughness, true.roughness, constrained)
        out["constrained_fraction"] = float(constrained.float().mean())
    return out
