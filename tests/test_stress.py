"""Numerical stress beyond the PyTorch BRDFs (:mod:`invrender.bench.stress`, the sections
of ``invrender bench stability``): zero NaN/Inf in the GLSL BRDFs and techniques, the
soft rasterizer, the height-to-normal conversion and at shading points on and inside
emitters; and a fit on images with noise and HDR outliers (hot pixels) that converges
to the maps of the clean fit."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from invrender.bench import stability, stress
from invrender.config import FitConfig, StopConfig
from invrender.data.dataset import read_dataset
from invrender.fit.loop import Fitter
from invrender.io import read_exr, write_exr
from invrender.scene.lights import SphereLight
from invrender.shading.lights import incident


@pytest.mark.parametrize("name", list(stress.TORCH_SECTIONS))
def test_torch_sections_have_no_nan_or_inf(name):
    section = stress.TORCH_SECTIONS[name]()
    assert section.evaluations > 1000 and not section.skipped
    assert section.nonfinite == 0, section.worst


@pytest.mark.gl
@pytest.mark.parametrize("name", list(stress.GL_SECTIONS))
def test_glsl_sections_have_no_nan_or_inf(gl_ctx, name):
    section = stress.GL_SECTIONS[name](gl_ctx)
    assert section.evaluations > 100_000
    assert section.nonfinite == 0, section.worst


def test_the_gradient_on_a_sphere_lights_surface_is_finite():
    """The case the emitters section found: a shading point exactly on a sphere light
    (``sin²`` of the cone = 1) had NaN gradients through a masked ``sqrt(0)``."""
    light = SphereLight([0.0, 1.0, 0.0], 0.5, [1.0, 1.0, 1.0])
    x = torch.tensor([[0.0, 1.5, 0.0], [0.0, 1e9, 0.0]], dtype=torch.float64,
                     requires_grad=True)
    inc = incident(light, x, samples=16)
    (grad,) = torch.autograd.grad((inc.radiance + inc.direction).sum(), x)
    assert torch.isfinite(grad).all() and torch.isfinite(inc.direction).all()


def test_the_bench_prints_every_section_and_fails_on_none(capsys):
    code = stability.main(["--models", "lambert", "--modes", "float32",
                           "--sections", "soft_raster,emitters"])
    out = capsys.readouterr().out
    assert code == 0 and "soft_raster" in out and "emitters" in out
    assert "NaN/Inf total: 0" in out


def test_glsl_sections_say_why_they_are_skipped(monkeypatch):
    import invrender.viewer.glsl as glsl

    def no_gl(*_a, **_k):
        raise RuntimeError("EGL: no display")

    monkeypatch.setattr(glsl, "create_gl_context", no_gl)
    (section,) = stress.run_sections(("glsl_brdfs",))
    assert section.skipped.startswith("no OpenGL 3.3 context (EGL: no display")
    assert "skipped: no OpenGL" in stress.format_sections([section])


@pytest.mark.slow
def test_the_fit_shrugs_off_noise_and_hot_pixels(synthetic_dataset, tmp_path):
    def fit(out: str) -> dict:
        cfg = FitConfig(compile=False, stop=StopConfig(max_steps=80, time_budget_s=0.0))
        return Fitter(read_dataset(synthetic_dataset), cfg, tmp_path / out).run()

    clean = fit("clean")
    rng = np.random.default_rng(0)
    for path in sorted((synthetic_dataset / "images").iterdir()):
        img = read_exr(path)
        img = img + rng.normal(0.0, 0.03 * float(img.mean()), img.shape).astype(np.float32)
        hot = rng.integers(0, img.shape[0], (5, 2))
        img[hot[:, 0], hot[:, 1]] = 1e4  # HDR outliers: hot pixels
        write_exr(path, np.clip(img, 0.0, None))
    noisy = fit("noisy")
    assert noisy["stop_reason"] == "max_steps"
    for key in ("albedo_rmse", "roughness_rmse", "normal_mae_deg", "psnr_train"):
        assert math.isfinite(noisy[key]), key
    assert noisy["albedo_rmse"] <= clean["albedo_rmse"] + 0.01
    assert noisy["normal_mae_deg"] <= clean["normal_mae_deg"] + 1.0
