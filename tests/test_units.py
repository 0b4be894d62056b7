"""The fit reads a dataset the same in any unit: its images' exposure (lights k times
brighter) and its world's length unit (millimetres, metres, kilometres) change no
result, only the numbers that carry the unit (``c``, positions, the height scale)."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
import torch

from invrender.config import FitConfig, OptimConfig, StopConfig
from invrender.data.dataset import read_dataset
from invrender.fit.loop import Fitter
from invrender.render.gbuffer import build_gbuffer
from invrender.scene import make_quad, orbit_cameras
from invrender.scene.camera import clip_range
from tests.synthetic import write_torch_dataset


def fit_config(steps: int) -> FitConfig:
    return FitConfig(compile=False, stop=StopConfig(max_steps=steps, time_budget_s=0.0))


def _same_fits(one: Fitter, other: Fitter) -> None:
    """Equal losses and maps after the same steps (float32 rounding). Adam divides by
    the gradient's running RMS, so where the height's gradient is about 0 rounding moves
    it by up to lr a step; the normals it makes are held tightly."""
    assert [r["loss"] for r in other.curve_rows] == pytest.approx(
        [r["loss"] for r in one.curve_rows], rel=1e-5)
    for name, v in one.params().items():
        tol = OptimConfig().lr if name == "height" else 1e-5
        torch.testing.assert_close(other.params()[name], v, rtol=1e-4, atol=tol)


def test_clip_range():
    near, far = clip_range(2.0, 4.0)
    assert near == pytest.approx(1.98) and far == pytest.approx(4.04)
    assert clip_range(-1.0, 4.0)[0] == pytest.approx(1e-5 * 4.04)  # the camera inside
    assert clip_range(-3.0, -1.0) == (1.0, 2.0)  # all behind the camera
    for k in (1e-4, 1e4):
        assert clip_range(2.0 * k, 4.0 * k) == pytest.approx(tuple(k * x for x in (1.98, 4.04)))


@pytest.mark.parametrize("unit", [1e-3, 100.0, 1e4])
def test_the_gbuffer_is_the_same_in_any_unit(unit):
    """A quad and its camera scaled by ``unit``: the same covered samples, uv and
    barycentrics, the positions scaled (with absolute clip planes, 0.01 to 100, the
    quad at 1e-3 or 100 was clipped away: no covered sample)."""
    mesh = make_quad()
    cam = orbit_cameras(1, 3.4, [40.0], 32, 32, 40.0)[0]
    big_cam = orbit_cameras(1, 3.4 * unit, [40.0], 32, 32, 40.0)[0]
    ref = build_gbuffer(mesh, cam, 2)
    g = build_gbuffer(replace(mesh, positions=mesh.positions * unit), big_cam, 2)
    assert ref.num_samples > 1000
    torch.testing.assert_close(g.sample, ref.sample)
    torch.testing.assert_close(g.uv, ref.uv, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(g.bary, ref.bary, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(g.position / unit, ref.position, rtol=1e-4, atol=1e-5)


def test_the_fit_is_the_same_in_any_world_unit(tmp_path):
    """Mesh, cameras, lights and height scale 100 times larger (and the point lights 10⁴
    times stronger, so the images are the same): the same fit."""
    fits = []
    for unit in (1.0, 100.0):
        root = write_torch_dataset(tmp_path / f"u{unit:g}", world_scale=unit)
        f = Fitter(read_dataset(root), fit_config(6), tmp_path / f"f{unit:g}")
        f.run(progress=False)
        fits.append(f)
    assert fits[1].height_scale == pytest.approx(100 * fits[0].height_scale)
    _same_fits(*fits)


def test_the_fit_is_the_same_at_any_exposure(tmp_path):
    """Lights 20 times brighter (images and noise too): ``c`` 20 times larger, the same
    losses and maps after the same steps. With an absolute ``c`` the exposure chose
    between the loss's absolute and relative regimes."""
    fits = []
    for k in (1.0, 20.0):
        root = write_torch_dataset(tmp_path / f"x{k:g}", exposure=k)
        (root / "render_info.json").write_text(json.dumps({"noise_rms": k * 2e-4}))
        f = Fitter(read_dataset(root), fit_config(6), tmp_path / f"f{k:g}")
        f.run(progress=False)
        fits.append(f)
    one, bright = fits
    assert bright.radiance_level == pytest.approx(20 * one.radiance_level, rel=1e-5)
    assert bright.loss_scale == pytest.approx(20 * one.loss_scale, rel=1e-5)
    _same_fits(one, bright)


@pytest.mark.mitsuba
@pytest.mark.parametrize("unit", [1e-4, 1e5])
def test_mitsuba_renders_the_same_in_any_unit(unit):
    """A quad, its camera and its point light scaled by ``unit`` (the light ``unit²``
    times stronger, so the irradiance is the same): Mitsuba's image is the same, and so is
    the silhouette. With absolute clip planes (1e-3 to 1e4) the quad at 1e-4 lay before
    the near plane and at 1e5 beyond the far one: black images."""
    from invrender.data.mitsuba_scene import RenderJob, render_frames, render_masks
    from invrender.scene import PointLight
    from invrender.shading import DEFAULT_MODEL, Material
    from tests import mitsuba_utils

    mitsuba_utils.require_mitsuba()
    mesh, material = make_quad(), Material(DEFAULT_MODEL, {"k_s": 0.2})
    maps = {"albedo": torch.full((4, 4, 3), 0.6), "roughness": torch.full((4, 4, 1), 0.5)}

    def image(k: float):
        cam = orbit_cameras(1, 3.4 * k, [40.0], 24, 24, 40.0)[0]
        light = PointLight([k, 2.0 * k, 2.0 * k], [5.0 * k * k] * 3)
        scaled = replace(mesh, positions=mesh.positions * k)
        img = render_frames(scaled, maps, material, [cam], [RenderJob(0, [light])], 4)[0]
        return img, render_masks(scaled, [cam], 4)[0]

    (ref, ref_mask), (img, mask) = image(1.0), image(unit)
    assert ref_mask.mean() > 0.2 and ref.mean() > 0.01
    torch.testing.assert_close(torch.from_numpy(mask), torch.from_numpy(ref_mask), atol=0.3,
                               rtol=0)  # silhouette pixels: float rounding of the rays
    assert abs(float(mask.mean()) - float(ref_mask.mean())) < 0.01
    inside = (ref_mask == 1) & (mask == 1)
    torch.testing.assert_close(torch.from_numpy(img[inside]), torch.from_numpy(ref[inside]),
                               rtol=1e-3, atol=1e-5)
