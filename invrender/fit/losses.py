"""Image losses for HDR renders with highlights."""

from __future__ import annotations

import math

import numpy as np
import torch

__all__ = ["image_loss", "TargetLoss", "loss_scale", "radiance_level", "SCALE_FLOOR"]

#: The least ``c`` a dataset's noise sets, as a fraction of its ceiling (the range
#: measured: a tenth of it to all of it).
SCALE_FLOOR = 0.1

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


def radiance_level(values: torch.Tensor | np.ndarray) -> float:
    """The images' exposure that ``c`` follows: the mean of ``values`` (the train
    images' radiance over the pixels the mesh covers, every channel; non-finite entries
    left out), or 1 where that is not positive (no covered pixel, all black)."""
    v = torch.as_tensor(values).detach().reshape(-1).double()
    v = v[torch.isfinite(v)]
    level = float(v.mean()) if v.numel() else 0.0
    return level if level > 0 else 1.0


def loss_scale(relative_scale: float, noise_multiple: float, noise_rms: float | None,
               level: float = 1.0) -> float:
    """``c`` of ``log_l1`` for a dataset: ``relative_scale`` times the images' mean
    covered radiance ``level`` (:func:`radiance_level`), lowered to ``noise_multiple``
    times the images' noise RMS where the dataset states it (``render_info.json``), but
    not below :data:`SCALE_FLOOR` times that ceiling.

    Below ``c`` the loss weighs absolute errors, above it relative ones (each pixel's
    gradient is ``1 / (c + pred)``). Both bounds scale with the images, and so does the
    noise, so a dataset whose lights (and so images) are ``k`` times brighter gets ``k``
    times the ``c``: the same loss, the same fit. With an absolute ``c`` (0.1 until
    2026-12-24) the exposure picked the regime: ``quad_flash`` with its lights at 0.1 x
    went 0.0125 / 0.049 / 0.69° to 0.020 / 0.078 / 1.30° (well-observed albedo /
    roughness / normals, fixed 1000 steps), ``blob_area`` at 10 x 0.105 / 0.107 / 3.59° to
    0.126 / 0.135 / 4.12°.

    Where the renders are clean, the dim pixels' shading (the diffuse term's cosine,
    away from the highlights) is as reliable as the bright pixels', and weighing it
    relatively keeps a few misfit narrow highlights from bending the normals under them;
    where the images are noisy, a small ``c`` hands the dim pixels' noise the weight. On
    the generalization suite, fixed 1000 steps (c 0.1 → the noise rule): ``quad_flash``
    (noise RMS 2.3e-4, c 0.028) 0.020 / 0.074 / 1.22° / 30.8 dB held-out → 0.013 /
    0.049 / 0.69° / 33.9 dB; ``sphere_flash`` (1.3e-4, c 0.016) 0.067 / 0.144 / 1.68° /
    44.0 dB → 0.058 / 0.142 / 1.57° / 45.0 dB; the demo (1.6e-4, c 0.019) 0.00141 /
    0.00425 / 0.0698° / 48.8 dB → 0.00125 / 0.00436 / 0.0633° / 49.2 dB. ``blob_area``
    (9.3e-4, mean radiance 0.080) stays at its ceiling, 1.25 x 0.080: at 0.093 its maps
    were worse with both seeds tried (roughness 0.107 → 0.113), at 0.03 more so
    (0.121). The multiple (``fit.loss.noise_multiple``, 120) and the ceiling
    (``fit.loss.relative_scale``, 1.25) were chosen on these runs.
    """
    ceiling = relative_scale * (level if math.isfinite(level) and level > 0 else 1.0)
    if (noise_multiple <= 0 or noise_rms is None or not math.isfinite(noise_rms)
            or noise_rms <= 0):
        return ceiling
    return min(ceiling, max(SCALE_FLOOR * ceiling, noise_multiple * noise_rms))
