"""Image losses for HDR renders with highlights."""

from __future__ import annotations

import torch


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
    if kind == "log_l1":
        per = (torch.log1p(pred / scale) - torch.log1p(target / scale)).abs()
    elif kind == "l1":
        per = (pred - target).abs()
    elif kind == "l2":
        per = (pred - target) ** 2
    else:
        raise ValueError(f"unknown loss {kind!r}")
    return per.mean() if reduce else per
