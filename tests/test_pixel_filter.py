"""The film's pixel filter: the sample offsets, the G-buffer built for it, the dataset
key, and the PyTorch renderer against Mitsuba's Gaussian film."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from invrender.data.dataset import read_dataset
from invrender.errors import InvrenderError
from invrender.render.gbuffer import build_gbuffer, build_gbuffers
from invrender.scene import Camera, look_at, make_quad
from invrender.scene.pixel_filter import BOX, PixelFilter, pixel_filter_from_json
from tests import mitsuba_utils

GAUSS = PixelFilter("gaussian")


@pytest.mark.parametrize("s", [1, 2, 3, 4])
def test_box_offsets_are_the_stratum_centres(s):
    c = (np.arange(s) + 0.5) / s - 0.5
    assert np.array_equal(BOX.offsets(s), c)
    k = np.arange(s * s)  # stratum (row, col) = (k // s, k % s)
    assert np.array_equal(BOX.pattern(s), np.stack([c[k % s], c[k // s]], 1))


@pytest.mark.parametrize("filt", [PixelFilter("gaussian"), PixelFilter("tent")])
@pytest.mark.parametrize("s", [2, 3, 4])
def test_the_pattern_is_a_rotated_grid(filt, s):
    """s² distinct offsets per axis (no two pixels share a sample: the Gaussian's s = 2
    product grid would put every sample on a pixel corner), the filter's variance along
    each axis and no cross moment."""
    p = filt.pattern(s)
    assert p.shape == (s * s, 2)
    for axis in (0, 1):
        assert np.allclose(np.sort(p[:, axis]), filt.offsets(s * s))
    assert np.allclose((p ** 2).mean(0), filt.variance())
    assert abs((p[:, 0] * p[:, 1]).mean()) < 1e-12
    x = (np.arange(-3, 4)[:, None] + p[None, :, 0]).ravel()  # seven pixels in a row
    assert np.diff(np.sort(x)).min() > (0.1 if s == 2 else 1e-3)


@pytest.mark.parametrize("filt", [GAUSS, PixelFilter("gaussian", stddev=0.8),
                                  PixelFilter("tent"), PixelFilter("tent", radius=1.5)])
@pytest.mark.parametrize("s", [2, 3, 4])
def test_offsets_are_symmetric_and_have_the_filters_variance(filt, s):
    d = filt.offsets(s)
    assert np.all(np.diff(d) > 0) and np.allclose(d, -d[::-1], atol=1e-12)
    assert float((d ** 2).mean()) == pytest.approx(filt.variance(), rel=1e-9)
    assert np.abs(d).max() < filt.support


def test_variances_of_mitsubas_filters():
    # Mitsuba's Gaussian is cut at 4 standard deviations and lowered by its value there.
    x = np.linspace(-2, 2, 400001)
    w = np.maximum(0, np.exp(-x * x / 0.5) - math.exp(-8))
    assert GAUSS.variance() == pytest.approx(float((w * x * x).sum() / w.sum()), rel=1e-6)
    assert 0.24 < GAUSS.variance() < 0.25
    assert PixelFilter("tent", radius=1.5).variance() == pytest.approx(1.5 ** 2 / 6, rel=1e-6)
    assert BOX.variance() == pytest.approx(1 / 12, rel=1e-3)
    # Two nodes per axis: the Gauss-Hermite nodes ±σ (of the cut filter).
    assert GAUSS.offsets(2)[1] == pytest.approx(math.sqrt(GAUSS.variance()))


@pytest.mark.parametrize("value, kind", [
    ("box", "box"), ("gaussian", "gaussian"), ({"type": "tent", "radius": 2}, "tent"),
    ({"type": "gaussian", "stddev": 0.3}, "gaussian")])
def test_parses_names_and_mappings(value, kind):
    f = pixel_filter_from_json(value)
    assert f.kind == kind
    assert pixel_filter_from_json(f.to_json()) == f


@pytest.mark.parametrize("value, words", [
    ("lanczos", "must be one of ['box', 'tent', 'gaussian']"),
    ({"type": "gaussian", "stddev": 0}, "'stddev' must be a positive number"),
    ({"type": "gaussian", "radius": 2}, "unknown key(s) ['radius']"),
    ({"stddev": 0.5}, "give a filter name"),
    (3, "give a filter name"),
])
def test_bad_filters_are_one_line_errors(value, words):
    with pytest.raises(InvrenderError) as e:
        pixel_filter_from_json(value, "transforms.json: 'pixel_filter'")
    msg = str(e.value)
    assert words in msg and "\n" not in msg and msg.startswith("transforms.json")


def _camera(size: int = 24, film: PixelFilter = BOX) -> Camera:
    cam = Camera.from_fov(look_at([0.3, 1.1, 2.4]), size, size + 4, 40.0)
    return replace(cam, pixel_filter=film)


def _image_xy(cam: Camera, p: torch.Tensor) -> np.ndarray:
    """Image-plane position (pixels, x right, y down) of world points ``p [N, 3]``."""
    q = np.c_[p.double().numpy(), np.ones(len(p))] @ cam.world_to_camera().T
    return np.stack([cam.cx + cam.fl_x * q[:, 0] / -q[:, 2],
                     cam.cy - cam.fl_y * q[:, 1] / -q[:, 2]], 1)


@pytest.mark.parametrize("s", [1, 2, 3])
def test_samples_sit_at_the_filters_offsets(s):
    mesh, cam = make_quad(2.0), _camera(film=GAUSS)
    gb = build_gbuffer(mesh, cam, s)
    xy = _image_xy(cam, gb.position)
    W = cam.width
    centre = np.stack([(gb.pixel % W).numpy() + 0.5, (gb.pixel // W).numpy() + 0.5], 1)
    expected = GAUSS.pattern(s)[gb.stratum.numpy()]
    assert np.abs(xy - centre - expected).max() < 1e-3
    # the samples are numbered on the s-times grid, in order, one per (pixel, stratum)
    sample = gb.sample.numpy()
    assert np.all(np.diff(sample) > 0)
    assert np.array_equal(sample // (W * s) // s * W + sample % (W * s) // s, gb.pixel.numpy())
    # the footprint is a sub-pixel's, as on the box's grid
    box = build_gbuffer(mesh, replace(cam, pixel_filter=BOX), s)
    assert gb.uv_grad.abs().mean() == pytest.approx(float(box.uv_grad.abs().mean()), rel=0.05)


def test_interior_coverage_and_several_cameras():
    """Cameras of several filters and sizes in one call: each as it is alone."""
    mesh = make_quad(2.0)
    other = Camera.from_fov(look_at([-1.0, 1.5, 1.5]), 20, 20, 50.0)
    cams = [_camera(film=GAUSS), other, replace(other, pixel_filter=GAUSS), _camera(),
            replace(other, pixel_filter=PixelFilter("tent"))]
    one = [build_gbuffer(mesh, c, 2) for c in cams]
    many = build_gbuffers(mesh, cams, 2)
    for a, b in zip(one, many, strict=True):
        assert torch.equal(a.sample, b.sample) and torch.allclose(a.position, b.position)
        assert torch.equal(a.coverage, b.coverage)
    # the same camera through two films: other samples
    assert not torch.equal(one[1].position[:100], one[2].position[:100])
    box = build_gbuffer(mesh, cams[3], 2)
    inside = (box.coverage == 1).view(cams[0].height, cams[0].width)
    inner = torch.zeros_like(inside)
    inner[2:-2, 2:-2] = inside[:-4, 2:-2] & inside[4:, 2:-2] & inside[2:-2, :-4] & inside[2:-2, 4:]
    assert inner.sum() > 50
    assert bool((one[0].coverage.view_as(inside)[inner] == 1).all())


def test_dataset_key(synthetic_dataset):
    def films():
        return [fr.camera.pixel_filter for fr in read_dataset(synthetic_dataset).frames]

    assert set(films()) == {BOX}
    path = synthetic_dataset / "transforms.json"
    d = json.loads(path.read_text())
    d["pixel_filter"] = {"type": "gaussian", "stddev": 0.5}
    d["frames"][1]["pixel_filter"] = "tent"  # per frame, like the intrinsics
    path.write_text(json.dumps(d))
    got = films()
    assert got[1] == PixelFilter("tent") and set(got[:1] + got[2:]) == {GAUSS}
    d["pixel_filter"] = "mitchell"
    path.write_text(json.dumps(d))
    with pytest.raises(InvrenderError, match="'pixel_filter': 'type' must be one of"):
        read_dataset(synthetic_dataset)


@pytest.mark.mitsuba
def test_gaussian_film_matches_mitsuba(record_property):
    """A checkered, glossy quad through Mitsuba's default film (Gaussian, σ = ½ pixel):
    the renderer's samples at the filter's offsets fit it far better than the box's."""
    mitsuba_utils.require_mitsuba()
    from scipy.ndimage import binary_erosion

    from invrender.data.mitsuba_scene import RenderJob, render_frames
    from invrender.render.image import render
    from invrender.scene import PointLight
    from invrender.shading import DEFAULT_MODEL, Material, RenderSettings

    mesh = make_quad(2.0)
    cam = replace(Camera.from_fov(look_at([0.4, 1.6, 1.9]), 64, 64, 45.0), pixel_filter=GAUSS)
    u, v = np.meshgrid(np.arange(32), np.arange(32))
    albedo = torch.from_numpy(np.where((u // 2 + v // 2) % 2 == 0, 0.8, 0.1)).float()
    maps = {"albedo": albedo[..., None].expand(32, 32, 3).contiguous(),
            "roughness": torch.full((32, 32, 1), 0.3)}
    material = Material.of(DEFAULT_MODEL, k_s=0.2)
    light = PointLight([0.5, 1.5, 1.0], [4.0, 4.0, 4.0])
    theirs = render_frames(mesh, maps, material, [cam], [RenderJob(0, [light])], spp=256,
                           seed=2)[0]

    def psnr(filt: PixelFilter) -> float:
        out = render(mesh, replace(cam, pixel_filter=filt), [light], material, maps,
                     RenderSettings(supersample=4)).numpy()
        inner = binary_erosion(out[..., 3] >= 1, iterations=3)
        mse = float(np.mean((np.clip(out[..., :3], 0, 1) - np.clip(theirs, 0, 1))[inner] ** 2))
        return -10 * math.log10(mse)

    gauss, box = psnr(GAUSS), psnr(BOX)
    print(f"\nMitsuba's Gaussian film: PSNR {gauss:.2f} dB with the filter's samples, "
          f"{box:.2f} dB with the box's")
    record_property("psnr_gaussian_db", round(gauss, 2))
    record_property("psnr_box_db", round(box, 2))
    assert gauss >= 40.0 and gauss >= box + 6.0


def test_a_fit_follows_the_datasets_filter(tmp_path):
    """A dataset that declares Mitsuba's default film is fitted with the filter's samples:
    its plan says so, and the re-rendered held-out frames come from the same G-buffers."""
    from invrender.config import FitConfig, StopConfig
    from invrender.fit.loop import Fitter
    from tests.synthetic import write_torch_dataset

    root = write_torch_dataset(tmp_path / "ds")
    path = root / "transforms.json"
    d = json.loads(path.read_text())
    d["pixel_filter"] = "gaussian"
    path.write_text(json.dumps(d))
    ds = read_dataset(root)
    cfg = FitConfig(compile=False, stop=StopConfig(max_steps=5, time_budget_s=0.0))
    fitter = Fitter(ds, cfg, tmp_path / "fit")
    cam = ds.frames[ds.split["train"][0]].camera
    xy = _image_xy(cam, fitter.train.batch.position[:200])
    pixel = fitter.train.batch.pixel_index[fitter.train.batch.sample_pixel[:200]].numpy()
    centre = np.stack([pixel % cam.width + 0.5, pixel // cam.width + 0.5], 1)
    expected = GAUSS.pattern(2)[fitter.train.batch.stratum[:200].numpy()]
    assert np.abs(xy - centre - expected).max() < 1e-3
    m = fitter.run(progress=False)
    assert math.isfinite(m["psnr_test"]) and math.isfinite(m["albedo_rmse"])
    plan = json.loads((tmp_path / "fit" / "plan.json").read_text())
    text = json.dumps(plan)
    assert "pixel_filter" in text and "declared by the dataset" in text and "+0.679" in text


def _rendered_dataset(root, film: PixelFilter, declare: bool, background: float = 0.0):
    """A small glossy quad rendered by Mitsuba through ``film`` (64 spp): 4 cameras, one
    point light each; ``declare`` writes the dataset's ``pixel_filter``."""
    mitsuba_utils.require_mitsuba()
    from invrender.data.dataset import write_transforms
    from invrender.data.mitsuba_scene import RenderJob, render_frames
    from invrender.io import write_exr
    from invrender.scene import PointLight
    from invrender.scene.mesh import save_obj
    from invrender.shading import DEFAULT_MODEL, Material

    mesh = make_quad(1.4)
    material = Material.of(DEFAULT_MODEL, k_s=0.2)
    u, v = np.meshgrid(np.arange(16), np.arange(16))
    albedo = torch.from_numpy(np.where((u // 2 + v // 2) % 2 == 0, 0.7, 0.2)).float()
    maps = {"albedo": albedo[..., None].expand(16, 16, 3).contiguous(),
            "roughness": torch.full((16, 16, 1), 0.4)}
    frames = []
    for k, eye in enumerate([[0.3, 1.6, 1.8], [-1.2, 1.5, 1.2], [1.0, 2.2, -0.6],
                             [-0.2, 2.4, -1.3]]):
        cam = replace(Camera.from_fov(look_at(eye), 48, 48, 50.0), pixel_filter=film)
        light = PointLight([0.4 * eye[0], 1.5, 0.4 * eye[2]], [3.0, 3.0, 3.0])
        img = render_frames(mesh, maps, material, [cam], [RenderJob(0, [light])], 64, k)[0]
        write_exr(root / f"images/{k}.exr", img + background)
        frames.append({"file_path": f"images/{k}.exr",
                       "transform_matrix": cam.camera_to_world.tolist(),
                       "lights": [light.to_json()]})
    save_obj(mesh, root / "mesh.obj")
    extra = {"camera_angle_x": math.radians(50.0), "w": 48, "h": 48}
    if declare:
        extra["pixel_filter"] = film.to_json()
    write_transforms(root, frames, "mesh.obj", material, 0.0, {"train": [0, 1, 2, 3],
                                                               "test": []}, extra=extra)
    return read_dataset(root), mesh


@pytest.mark.mitsuba
@pytest.mark.parametrize("film, widths", [
    (BOX, None), (GAUSS, (0.5,)), (PixelFilter("gaussian", stddev=0.3), (0.25, 0.3, 0.35)),
    (PixelFilter("gaussian", stddev=0.8), (0.7, 0.8, 1.0)),
    (PixelFilter("tent"), (0.35, 0.4, 0.45))])  # a tent of radius 1: variance 1/6
def test_the_film_is_read_from_the_silhouettes(tmp_path, film, widths):
    from invrender.fit.film import resolve_film

    ds, mesh = _rendered_dataset(tmp_path / "ds", film, declare=False)
    assert not ds.film_declared
    resolved, choice = resolve_film(ds, mesh)
    assert choice.rim_pixels >= 40
    got = choice.pixel_filter
    if widths is None:
        assert got == BOX and choice.spilled < 0.2, choice.reason
    else:
        assert got.kind == "gaussian" and got.stddev in widths, choice.reason
        assert choice.spilled > 0.8
    assert {fr.camera.pixel_filter for fr in resolved.frames} == {got}


@pytest.mark.mitsuba
def test_a_declared_film_or_a_lit_background_is_not_read(tmp_path):
    from invrender.fit.film import resolve_film

    ds, mesh = _rendered_dataset(tmp_path / "declared", BOX, declare=True)
    assert ds.film_declared
    assert resolve_film(ds, mesh)[1].reason.startswith("declared")
    ds, mesh = _rendered_dataset(tmp_path / "grey", GAUSS, declare=False, background=0.05)
    resolved, choice = resolve_film(ds, mesh)
    assert choice.pixel_filter == BOX and "background is not black" in choice.reason
    assert resolved is ds


def test_the_predicted_rim_of_a_straight_edge():
    """An edge on a pixel boundary: the empty pixel beside it gets the Gaussian's tail
    beyond ½ pixel, its covered neighbour the rest (ratio (1 − Φ(1)) / Φ(1) for σ = ½,
    the cut at 2 pixels aside); the box predicts nothing."""
    from invrender.fit.film import _SUPERSAMPLE, _spill

    h, w, S = 12, 12, _SUPERSAMPLE
    hits = torch.zeros(h * S, w * S, dtype=torch.bool)
    hits[:, : 6 * S] = True  # columns 0-5 covered, 6-11 empty
    cov = hits.view(h, S, w, S).double().mean((1, 3))
    inner = (cov >= 1).double()
    rim = torch.zeros(h, w, dtype=torch.bool)
    rim[4:8, 6] = True
    phi = 0.5 * (1 + math.erf(1 / math.sqrt(2)))
    # only column 5 of the 3 x 3 neighbours is covered: its share is Φ(1)
    got = _spill(hits, rim, inner, GAUSS)
    assert np.allclose(got, (1 - phi) / phi, rtol=0.02)
    assert np.allclose(_spill(hits, rim, inner, BOX), 0.0)
    wide = _spill(hits, rim, inner, PixelFilter("gaussian", stddev=0.8))
    assert np.all(wide > got)
