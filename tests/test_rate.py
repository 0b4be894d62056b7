"""The learning rate for the pixel batches (:func:`invrender.fit.schedule.batch_rate_scale`,
:meth:`invrender.fit.observation.Observation.batch_pixels`)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from invrender.config import FitConfig, OptimConfig, StopConfig
from invrender.data.dataset import read_dataset
from invrender.fit.loop import Fitter
from invrender.fit.observation import Observation
from invrender.fit.schedule import batch_rate_scale
from invrender.io import read_exr, write_exr
from tests.synthetic import write_torch_dataset


def _observation(pixels: torch.Tensor) -> Observation:
    """Texels each seen by ``pixels`` in three lit frames."""
    zeros = torch.zeros_like(pixels)
    conf = (1.0 - torch.exp(-3 * pixels)) * pixels.clamp(0.0, 1.0)
    return Observation(pixels, 3 * pixels, zeros, zeros, zeros, conf, conf)


@pytest.mark.parametrize("per_texel, batches, want", [
    (2.0, 1, 2.0), (2.0, 4, 0.5), (0.3, 3, 0.3 * 4 / 3),  # 0.3: blocks of 2 x 2 texels
    (0.064, 1, 0.064 * 16), (0.0, 2, 0.0)])
def test_batch_pixels_are_the_median_texels_pixels_per_batch(per_texel, batches, want):
    """The median observed texel's pixels over the batches; where it is seen by less
    than a pixel, its block at the search level (the detail the pixels resolve)."""
    pixels = torch.full((16, 16), per_texel)
    pixels[0, 0] = 0.0  # an unobserved texel does not count toward the median
    assert _observation(pixels).batch_pixels(batches) == pytest.approx(want)


@pytest.mark.parametrize("per_texel, batches, reference, want", [
    (8.0, 1, 4.0, 1.0), (8.0, 2, 4.0, 1.0),  # enough pixels per batch: lr itself
    (8.0, 8, 4.0, 0.5), (2.0, 2, 4.0, 0.5),  # a quarter of the reference: half the rate
    (8.0, 8, 0.0, 1.0),  # reference 0: the rule is off
    (0.5, 1, 4.0, 1.0),  # one batch: every pixel every step, no sampling noise
    (0.0, 3, 4.0, 1.0)])  # nothing observed: nothing to scale by
def test_the_rate_scales_with_the_square_root_of_the_batch(per_texel, batches, reference,
                                                           want):
    obs = _observation(torch.full((8, 8), per_texel))
    scale = batch_rate_scale(obs.batch_pixels(batches), batches, reference)
    assert scale == pytest.approx(want)


def test_the_scale_never_exceeds_one_and_grows_with_the_batch():
    obs = _observation(torch.full((8, 8), 8.0))
    scales = [batch_rate_scale(obs.batch_pixels(n), n, 4.0) for n in (64, 16, 4, 2, 1)]
    assert all(0 < a < b for a, b in zip(scales[:3], scales[1:4], strict=True))
    assert scales[-2:] == [1.0, 1.0]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return read_dataset(write_torch_dataset(tmp_path_factory.mktemp("rate") / "ds"))


def _config(samples_per_step: int, reference: float) -> FitConfig:
    return FitConfig(compile=False, stop=StopConfig(max_steps=20, time_budget_s=0.0,
                                                    tolerance=0.0),
                     optim=OptimConfig(samples_per_step=samples_per_step,
                                       lr_reference_pixels=reference))


def test_a_fit_in_small_batches_runs_at_the_scaled_rate(dataset, tmp_path):
    """The fit's rate is ``lr`` times the scale of its batches: its schedule starts there,
    its metrics and its plan say so; one batch of every pixel (no sampling noise), or
    the rule off, keeps ``lr``."""
    small = Fitter(dataset, _config(3_000, 1e6), tmp_path / "small")
    n, lr = len(small.batches), small.cfg.optim.lr
    assert n >= 3
    pixels = small.observation.batch_pixels(n)
    assert small.lr == pytest.approx(lr * math.sqrt(pixels / 1e6))
    assert small._rate() == pytest.approx(small.lr)  # the cosine's start
    m = small.run(progress=False)
    assert m["lr"] == pytest.approx(small.lr) and m["batch_pixels"] == pytest.approx(
        pixels, rel=1e-3)
    plan = (tmp_path / "small" / "plan.json").read_text()
    assert "rate_for_batches" in plan and f"{small.lr:.3g}" in plan
    for cfg in (_config(0, 1e6), _config(3_000, 0.0)):
        assert Fitter(dataset, cfg, tmp_path / "whole").lr == lr


@pytest.mark.slow
def test_in_small_batches_the_scaled_rate_fits_noisy_images_better(tmp_path):
    """Twelve batches that show the median texel in 0.31 pixels each, images with noise
    (1 % of white): at the fixed rate the texels take full steps on their few pixels'
    noise; at the scaled one (0.28 x) the same 600 steps end with a better albedo.

    Before the height's odd-even penalty the roughness and the held-out image gained too
    (0.072 → 0.052, 29.37 → 30.77 dB): much of the fixed rate's noise went into the
    height's checkerboard, which the penalty now removes (fixed 0.040 / 31.27 dB,
    scaled 0.051 / 30.82 dB, albedo 0.0394 → 0.0361)."""
    root = write_torch_dataset(tmp_path / "ds", map_res=32, image=48, views=4)
    rng = np.random.default_rng(0)
    for path in sorted((root / "images").glob("*.exr")):
        img = read_exr(path)
        covered = img.sum(-1, keepdims=True) > 0
        write_exr(path, (img + covered * rng.normal(0.0, 0.01, img.shape)).clip(0.0)
                  .astype(np.float32))
    ds = read_dataset(root)
    runs = {}
    for reference in (0.0, 4.0):
        cfg = FitConfig(compile=False, stop=StopConfig(max_steps=600, time_budget_s=0.0,
                                                       tolerance=0.0),
                        optim=OptimConfig(samples_per_step=4_000,
                                          lr_reference_pixels=reference))
        f = Fitter(ds, cfg, tmp_path / f"fit{reference:g}")
        runs[reference] = f.run(progress=False)
        assert len(f.batches) >= 10
    fixed, scaled = runs[0.0], runs[4.0]
    assert scaled["lr"] < 0.4 * fixed["lr"]
    assert scaled["albedo_rmse"] < 0.95 * fixed["albedo_rmse"]
