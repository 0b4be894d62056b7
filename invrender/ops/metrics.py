"""Image and normal-map metrics (one definition each, used by every stage)."""

from __future__ import annotations

import torch

__all__ = ["psnr", "angular_error_deg"]


def psnr(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None,
         peak: float = 1.0, clip: bool = True) -> float:
    """PSNR in dB of ``pred`` against ``target`` (same shape ``[..., C]``), over the
    elements where ``mask`` (``[...]`` bool, default all) holds.

    With ``clip`` both are clipped to ``[0, peak]`` first (linear radiance with highlights
    above the peak: the error that a display would show). kornia's ``psnr`` on the
    selected elements (``10 log10(peak² / MSE)``); ``inf`` for identical inputs.
    """
    if pred.shape != target.shape:
        raise ValueError(f"psnr needs equal shapes, got {tuple(pred.shape)} and "
                         f"{tuple(target.shape)}")
    from kornia.metrics import psnr as kornia_psnr

    p, t = pred.detach().double(), target.detach().double()
    if clip:
        p, t = p.clamp(0.0, peak), t.clamp(0.0, peak)
    if mask is not None:
        p, t = p[mask], t[mask]
    if p.numel() == 0 or torch.equal(p, t):
        return float("inf") if p.numel() else float("nan")
    return float(kornia_psnr(p, t, peak))


def angular_error_deg(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Per-element angle in degrees between vector fields ``[..., 3]`` (normalised
    first; ``atan2(|a × b|, a · b)`` in float64, accurate near 0° and 180°), in ``a``'s
    dtype."""
    if a.shape != b.shape or a.shape[-1] != 3:
        raise ValueError(f"angular_error_deg needs equal [..., 3] shapes, got "
                         f"{tuple(a.shape)} and {tuple(b.shape)}")
    x = torch.nn.functional.normalize(a.detach().double(), dim=-1)
    y = torch.nn.functional.normalize(b.detach().double(), dim=-1)
    ang = torch.atan2(torch.linalg.cross(x, y, dim=-1).norm(dim=-1), (x * y).sum(-1))
    return torch.rad2deg(ang).to(a.dtype)
