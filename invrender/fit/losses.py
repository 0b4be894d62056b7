"""Image losses for HDR renders with highlights."""

from __future__ import annotations

import torch

__all__ = ["image_loss", "TargetLoss"]

KINDS = ("log_l1", "l1", "l2")


class TargetLoss:
    """The per-element loss of :func:`image_loss` against fixed ``target`` radiance,
    with the target's side of it (``log(1 + target/c)`` for ``log_l1``) computed once:
    ``TargetLoss(target, kind, c)(pred) == image_loss(pred, target, kind, c, False)``."""

    def __init__(self, target: torch.Tensor, kind: str, scale: float):
        if kind not in KINDS:
            raise ValueError(f"unknown loss {kind!r}")
        self.kind, self.scale = kind, scale
        self.target = torch.log1p(target / scale) if kind == "log_l1" else target

    def __call__(self, pred: torch.Tensor) -> torch.Tensor:
        if self.kind == "log_l1":
            return (torch.log1p(pred / self.scale) - self.target).abs()
        if self.kind == "l1":
            return (pred - self.target).abs()
        return (pred - self.target) ** 2


def image_loss(pred: torch.Tensor, target: torch.Tensor, kind: str, scale: float,
               reduce: bool = True) -> torch.Tensor:
    """Per-element loss between radiance tensors of the same shape (its mean when
    ``reduce``).

    - ``log_l1``: ``|log(1 + pred/c) − log(1 + target/c)|``. Highlights are one to two
      orders of magnitude brighter than the diffuse term; in linear L2 they dominate the
      gradient and a few misfit highlight pixels drag the whole fit. The log compresses
      them (relative errors above ``c``, absolute below), and L1 is robust to the
      residual misfit at highlight edges.
    - ``l1``, ``l2``: on linear radiance.
    """
    per = TargetLoss(target, kind, scale)(pred)
    return per.mean() if reduce else per
