"""``invrender.fit.losses``: each kind against its formula, the fixed-target form
equal to the plain one bit for bit, gradients finite at zero radiance, bad kinds."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from invrender.fit.losses import TargetLoss, image_loss


@pytest.mark.parametrize("kind", ["log_l1", "l1", "l2"])
def test_losses_match_their_formulas_and_the_fixed_target_form(kind):
    g = torch.Generator().manual_seed(0)
    pred = torch.rand(50, 2, 3, generator=g, dtype=torch.float64) * 5
    target = torch.rand(50, 2, 3, generator=g, dtype=torch.float64) * 5
    c = 0.3
    want = {"log_l1": (torch.log1p(pred / c) - torch.log1p(target / c)).abs(),
            "l1": (pred - target).abs(), "l2": (pred - target) ** 2}[kind]
    per = image_loss(pred, target, kind, c, reduce=False)
    torch.testing.assert_close(per, want, rtol=0, atol=0)
    assert torch.equal(TargetLoss(target, kind, c)(pred), per)
    torch.testing.assert_close(image_loss(pred, target, kind, c), want.mean())
    p = pred.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: TargetLoss(target, kind, c)(x).sum(), (p,))


def test_log_loss_is_finite_at_zero_and_bad_kinds_are_refused():
    pred = torch.zeros(4, 3, requires_grad=True)
    loss = image_loss(pred, torch.rand(4, 3), "log_l1", 0.1)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(pred.grad).all()
    with pytest.raises(ValueError, match="unknown loss 'l3'"):
        TargetLoss(torch.zeros(1), "l3", 1.0)


def test_loss_scale_follows_the_noise_within_its_range():
    from invrender.fit.losses import SCALE_CEILING, SCALE_FLOOR, loss_scale

    assert loss_scale(1.0, 100.0, 2.3e-4, 0.1) == pytest.approx(0.023)
    assert loss_scale(1.0, 100.0, 5e-3, 0.1) == pytest.approx(0.1 * SCALE_CEILING)  # noisy
    assert loss_scale(1.0, 100.0, 1e-7, 0.1) == pytest.approx(0.1 * SCALE_FLOOR)  # clean
    for noise in (None, 0.0, -1.0, float("nan"), float("inf")):  # no noise: the scale
        assert loss_scale(0.8, 100.0, noise, 0.1) == pytest.approx(0.08)
    assert loss_scale(0.8, 0.0, 2.3e-4, 0.1) == pytest.approx(0.08)  # off
    assert loss_scale(1.25, 100.0, None) == 1.25  # level 1 by default
    for level in (0.0, -1.0, float("nan")):  # no usable level: the relative scale alone
        assert loss_scale(1.25, 0.0, None, level) == 1.25


def test_loss_scale_follows_the_exposure():
    """Lights k times brighter make images and noise k times brighter: c scales by k, so
    ``log(1 + x/c)`` and with it the loss and the fit are the same."""
    from invrender.fit.losses import TargetLoss, loss_scale, radiance_level

    g = torch.Generator().manual_seed(0)
    target = torch.rand(64, 3, generator=g) ** 3
    pred = target * (1 + 0.2 * torch.randn(64, 3, generator=g)).clamp_min(0)
    losses = []
    for k in (0.01, 1.0, 30.0):
        for noise in (2e-4, 5e-3, None):
            c = loss_scale(1.0, 120.0, None if noise is None else k * noise,
                           radiance_level(k * target))
            base = loss_scale(1.0, 120.0, noise, radiance_level(target))
            assert c == pytest.approx(k * base, rel=1e-6)
        losses.append(TargetLoss(k * target, "log_l1", c)(k * pred))
    torch.testing.assert_close(losses[0], losses[1])
    torch.testing.assert_close(losses[2], losses[1])


def test_radiance_level():
    """The mean clipped at the 99th percentile: a few hot pixels (or highlights) do not
    set it, non-finite entries are left out, and an empty or black set gives 1."""
    from invrender.fit.losses import radiance_level

    flat = torch.full((1000,), 0.1)
    assert radiance_level(flat) == pytest.approx(0.1)
    hot = torch.cat([flat, torch.full((5,), 1e4), torch.tensor([float("nan"), float("inf")])])
    assert radiance_level(hot) == pytest.approx(0.1)  # the mean would be 50
    ramp = np.linspace(0.0, 1.0, 10_001, dtype=np.float32)
    assert radiance_level(ramp) == pytest.approx(0.5 - 0.01 ** 2 / 2, rel=1e-3)
    big = torch.rand(3_000_000, generator=torch.Generator().manual_seed(0))
    assert radiance_level(big) == pytest.approx(0.5 - 0.01 ** 2 / 2, rel=1e-3)
    for empty in (torch.zeros(0), torch.zeros(5), np.full(3, np.nan)):
        assert radiance_level(empty) == 1.0
