"""The shading confidence: the pixel frames that fix a texel's albedo once its normal's
tilt is free too (``invrender.fit.observation.albedo_pixel_frames``), and the priors'
weights made from it (``invrender.fit.priors.prior_weights``)."""

from __future__ import annotations

import math

import pytest
import torch

from invrender.config import FitConfig, PriorConfig, StopConfig
from invrender.data.dataset import read_dataset
from invrender.fit.loop import Fitter
from invrender.fit.observation import (
    TILT_PRIOR,
    Observation,
    _shading_gradients,
    _symmetric4,
    albedo_pixel_frames,
)
from invrender.fit.priors import prior_weights


def _information(directions: list[list[float]], normal=(0.0, 0.0, 1.0),
                 dtype=torch.float64) -> torch.Tensor:
    """``[1, 1, 4, 4]``: one texel seen by one pixel under each light direction."""
    d = torch.tensor(directions, dtype=dtype)
    d = d / d.norm(dim=-1, keepdim=True)
    n = torch.tensor([normal], dtype=dtype)
    upper = _shading_gradients(d[None], n, torch.ones(1, len(directions), dtype=dtype))
    return _symmetric4(upper).view(1, 1, 4, 4)


def _direction(theta_deg: float, phi_deg: float = 0.0) -> list[float]:
    t, p = math.radians(theta_deg), math.radians(phi_deg)
    return [math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)]


@pytest.mark.parametrize("theta", [0.0, 30.0, 60.0, 80.0])
def test_one_light_leaves_the_albedo_the_share_its_tilt_prior_gives(theta):
    """One direction ``θ`` from the normal: a tilt moves ``log(n · l)`` by ``tan θ``, so
    ``J`` has rank one and the albedo keeps ``ε / (ε + tan² θ)`` of its pixel frame."""
    eff = albedo_pixel_frames(_information([_direction(theta)]))
    tan2 = math.tan(math.radians(theta)) ** 2
    assert float(eff) == pytest.approx(TILT_PRIOR / (TILT_PRIOR + tan2), rel=1e-9)


def test_spread_lights_fix_the_albedo_and_a_grazing_one_does_not():
    """Three directions at 45° whose tangential parts cancel fix the albedo with all
    their pixel frames; the same three bunched within 10° of a grazing direction keep
    a small share; the head-on light keeps all."""
    spread = albedo_pixel_frames(_information([_direction(45, a) for a in (0, 120, 240)]))
    assert float(spread) == pytest.approx(3.0, rel=1e-9)
    bunched = albedo_pixel_frames(_information([_direction(80, a) for a in (0, 5, 10)]))
    assert 0.0 < float(bunched) < 0.05 * 3
    head_on = albedo_pixel_frames(_information([_direction(0)] * 3))
    assert float(head_on) == pytest.approx(3.0, rel=1e-9)


def test_schur_complement_matches_the_inverse_for_random_light_sets():
    """Against the obviously correct form: ``1 / (A⁻¹)₀₀`` with ``A`` the information
    plus the tilt prior, over random light sets and normals (float64)."""
    g = torch.Generator().manual_seed(0)
    blocks = []
    for _ in range(24):
        k = int(torch.randint(1, 6, (1,), generator=g))
        normal = torch.nn.functional.normalize(torch.randn(3, generator=g, dtype=torch.float64),
                                               dim=0)
        dirs = torch.nn.functional.normalize(torch.randn(k, 3, generator=g,
                                                         dtype=torch.float64), dim=-1)
        dirs = torch.where((dirs @ normal)[:, None] < 0, -dirs, dirs)  # lights above
        blocks.append(_information(dirs.tolist(), tuple(normal.tolist()))[0, 0])
    info = torch.stack(blocks).view(4, 6, 4, 4)
    eff = albedo_pixel_frames(info)
    assert eff.dtype == torch.float64 and eff.shape == (4, 6)
    prior = torch.diag(torch.tensor([0.0, 1.0, 1.0, 1.0], dtype=torch.float64))
    a = info + TILT_PRIOR * info[..., :1, :1] * prior
    reference = 1.0 / torch.linalg.inv(a)[..., 0, 0]
    torch.testing.assert_close(eff, reference, rtol=1e-9, atol=1e-12)
    assert bool((eff <= info[..., 0, 0] + 1e-12).all())


def test_unseen_texels_have_no_albedo_information():
    info = torch.zeros(2, 3, 4, 4)
    info[0, 0] = _information([_direction(20)], dtype=torch.float32)[0, 0]
    eff = albedo_pixel_frames(info)
    assert eff.dtype == torch.float32 and bool(torch.isfinite(eff).all())
    assert float(eff[0, 0]) > 0 and int((eff > 0).sum()) == 1


def test_grazing_light_directions_below_the_surface_stay_finite():
    """A light in the tangent plane (``cos θ = 0``) or below it is clamped, not a NaN."""
    eff = albedo_pixel_frames(_information([_direction(90), _direction(100, 30)]))
    assert bool(torch.isfinite(eff).all()) and float(eff) >= 0


@pytest.fixture
def dataset(_synthetic_datasets):
    return read_dataset(_synthetic_datasets(32))  # the fit only reads it


def test_the_fit_weights_its_priors_by_the_shading_confidence(dataset, tmp_path):
    cfg = FitConfig(compile=False, stop=StopConfig(max_steps=3, time_budget_s=0.0),
                    priors=PriorConfig(ambiguity_weight=7.0))
    f = Fitter(dataset, cfg, tmp_path / "fit")
    obs = f.observation
    assert obs.shading_confidence is not None
    assert obs.shading_confidence.shape == obs.confidence.shape
    assert bool((obs.shading_confidence <= obs.confidence + 1e-6).all())
    assert bool((obs.shading_confidence >= 0).all())
    kappa = cfg.priors.confidence_pixels
    w = f.prior_weights
    torch.testing.assert_close(w.flat, kappa * (1 - obs.confidence))
    ambiguous = 7.0 * (1 - obs.shading_confidence) * obs.pixels.clamp(0, 1)
    torch.testing.assert_close(w.maps, kappa * (1 - obs.confidence))
    torch.testing.assert_close(w.maps + w.follow,
                               kappa * torch.maximum(1 - obs.confidence, ambiguous))
    assert bool((obs.albedo_pixel_frames <= obs.pixel_frames * (1 + 1e-5)).all())
    assert bool((w.lobe >= kappa * (1 - obs.shading_confidence) - 1e-6).all())
    f.run(progress=False)
    assert (tmp_path / "fit" / "maps" / "shading_confidence.png").is_file()


def test_prior_weights_fall_back_to_the_confidence_without_shading_statistics():
    conf = torch.tensor([[0.0, 0.5], [0.9, 1.0]])
    zeros = torch.zeros_like(conf)
    obs = Observation(conf, conf, zeros, zeros, zeros, conf)
    w = prior_weights(obs, None, 2.0, 3.0)
    torch.testing.assert_close(w.maps, 2.0 * (1 - conf))
    torch.testing.assert_close(w.follow, 2.0 * (3.0 * (1 - conf) * conf - (1 - conf)).clamp_min(0))
    torch.testing.assert_close(w.lobe, 2.0 * (1 - conf))
    torch.testing.assert_close(w.flat, 2.0 * (1 - conf))
    half = torch.full_like(conf, 0.5)
    torch.testing.assert_close(prior_weights(obs, half, 2.0, 3.0).lobe,
                               2.0 * (1 - 0.5 * conf))


def test_the_ambiguity_weight_acts_on_resolved_texels_only():
    """A texel seen by a tenth of a pixel (minified: the pyramid holds its detail) keeps
    the plain prior; one seen by 4 pixels but lit only at a grazing angle takes
    ``ambiguity_weight`` times the share its shading misses; one seen well from spread
    lights keeps its weak prior."""
    pixels = torch.tensor([[0.1, 4.0, 4.0]])
    conf = torch.tensor([[0.05, 1.0, 1.0]])
    shading = torch.tensor([[0.04, 0.2, 0.99]])
    zeros = torch.zeros_like(conf)
    obs = Observation(pixels, pixels, zeros, zeros, zeros, conf, shading_confidence=shading)
    w = prior_weights(obs, None, 1.0, 10.0)
    torch.testing.assert_close(w.maps, torch.tensor([[0.95, 0.0, 0.0]]))
    torch.testing.assert_close(w.follow, torch.tensor([[0.01, 8.0, 0.1]]))
    torch.testing.assert_close(w.lobe, torch.tensor([[0.96, 0.8, 0.01]]))
    torch.testing.assert_close(w.flat, torch.tensor([[0.95, 0.0, 0.0]]))


def test_edge_variation_matches_the_sum_over_edges_and_draws_ends_together():
    """Against a loop over the 4-neighbour edges (float64, gradcheck too), and a heavy
    texel beside a light one: both move toward each other, none away."""
    from invrender.fit.priors import edge_variation

    g = torch.Generator().manual_seed(1)
    x = torch.rand(4, 5, 2, generator=g, dtype=torch.float64)
    w = torch.rand(4, 5, generator=g, dtype=torch.float64)
    ref = torch.zeros((), dtype=torch.float64)
    for i in range(4):
        for j in range(5):
            for di, dj in ((1, 0), (0, 1)):
                if i + di < 4 and j + dj < 5:
                    ref = ref + max(w[i, j], w[i + di, j + dj]) * \
                        (x[i, j] - x[i + di, j + dj]).abs().mean()
    torch.testing.assert_close(edge_variation(x, w), 0.5 * ref)
    x = x.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: edge_variation(t, w), (x,))
    row = torch.tensor([[[0.5], [0.8], [0.5]]], requires_grad=True)
    (grad,) = torch.autograd.grad(edge_variation(row, torch.tensor([[0.0, 10.0, 0.0]])), row)
    assert float(grad[0, 1]) > 0 and float(grad[0, 0]) < 0 and float(grad[0, 2]) < 0
