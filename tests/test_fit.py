"""The deferred fit: its fast path equals the per-view renderer, it converges on data
made by the same model, and every map parameter receives a gradient."""

from __future__ import annotations

import pytest
import torch

from invrender.config import FitConfig
from invrender.data.dataset import read_dataset
from invrender.fit.forward import render
from invrender.fit.loop import Fitter, masked_psnr
from invrender.fit.params import MaterialParams, laplacian_penalty
from invrender.shading.models import get_model


@pytest.fixture
def dataset(_synthetic_datasets):
    return read_dataset(_synthetic_datasets(32))  # the fit only reads it


def test_flat_batch_render_equals_per_view_render(dataset, tmp_path):
    f = Fitter(dataset, FitConfig(steps=0, compile=False), tmp_path / "fit")
    true = dataset.load_true_maps()
    pred = f.render(f.train, true.as_dict())  # [P, F, 3]
    b = f.train.batch
    for c, ids in enumerate(b.frame_ids):
        for k, i in enumerate(ids):
            if i < 0:
                continue
            fr = dataset.frames[i]
            ref = render(f.mesh, true, fr.camera, fr.lights, dataset.material, 2).reshape(-1, 3)
            sel = b.pixel_camera == c
            torch.testing.assert_close(pred[sel, k], ref[b.pixel_index[sel]], rtol=1e-4,
                                       atol=1e-6)
    # The data were made by this model: the true maps reproduce the images.
    assert masked_psnr(pred, f.train) > 70


def test_fit_converges_and_improves_every_map(dataset, tmp_path):
    cfg = FitConfig(steps=80, lr=0.05, compile=False, eval_every=80, checkpoint_every=80,
                    roughness_delay=0.1)
    f = Fitter(dataset, cfg, tmp_path / "fit")
    start = f.evaluate()
    metrics = f.run(progress=False)
    assert metrics["albedo_rmse"] < 0.5 * start["albedo_rmse"]
    assert metrics["normal_mae_deg"] < 0.5 * start["normal_mae_deg"]
    assert metrics["roughness_rmse_all"] < start["roughness_rmse_all"]
    assert metrics["psnr_train"] > start["psnr_train"] + 10
    for name in ("metrics.json", "curve.csv", "maps/albedo.exr", "maps/normal.png",
                 "checkpoints/last.pt"):
        assert (tmp_path / "fit" / name).is_file()


def test_every_parameter_level_gets_a_gradient(dataset, tmp_path):
    f = Fitter(dataset, FitConfig(steps=0, compile=False), tmp_path / "fit")
    loss = f.loss(f.params())
    loss.backward()
    for name, p in f.params.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_parameterisation_ranges_and_integrable_normals():
    p = MaterialParams(get_model("lambert_ggx"), (8, 12), 3, 0.05, (2.0, 2.0))
    with torch.no_grad():
        for lvl in p.parameters():
            lvl.normal_(0, 2)
    m = p()
    assert m["albedo"].shape == (8, 12, 3) and m["roughness"].shape == (8, 12, 1)
    assert (m["albedo"] >= 0).all() and (m["albedo"] <= 1).all() and m["albedo"].std() > 0.2
    assert (m["roughness"] >= 0.02).all() and (m["roughness"] <= 1).all()
    torch.testing.assert_close(m["normal"].norm(dim=-1), torch.ones(8, 12))


def test_laplacian_penalty_sees_the_checkerboard_central_differences_miss():
    i, j = torch.meshgrid(torch.arange(8), torch.arange(8), indexing="ij")
    checker = ((i + j) % 2).float()[..., None]
    from invrender.scene.maps import height_slopes

    dx, dy = height_slopes(checker, 1.0, (1.0, 1.0))
    assert dx[1:-1, 1:-1].abs().max() == 0 and dy[1:-1, 1:-1].abs().max() == 0
    assert laplacian_penalty(checker) > 1.0


@pytest.mark.slow
def test_compiled_shading_matches_eager(dataset, tmp_path):
    from invrender.fit.forward import shade_fixed_samples
    from invrender.fit.loop import _compiled_shading

    fn = _compiled_shading()
    if fn is shade_fixed_samples:
        pytest.skip("torch.compile is unavailable here")
    f = Fitter(dataset, FitConfig(steps=0, compile=False), tmp_path / "fit")
    maps = f.params()
    eager = f.render(f.train, maps)
    f.shade_fn = fn
    compiled = f.render(f.train, maps)
    torch.testing.assert_close(compiled, eager, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("model", ["lambert_ggx", "ward", "phong_normalized", "oren_nayar"])
def test_fit_forward_model_matches_the_shading_renderer_for_all_light_types(model):
    """The fit's fixed-geometry path and ``invrender.shading.render`` are written
    independently; they agree for every light type the fit accepts."""
    from invrender.data.procedural import procedural_param_maps
    from invrender.fit.forward import render as fit_render
    from invrender.scene import make_quad, orbit_cameras
    from invrender.scene.lights import DirectionalLight, PointLight, RectangleLight
    from invrender.shading.render import render as shading_render

    spec = get_model(model)
    mesh = make_quad()
    maps = procedural_param_maps(spec.params, 16, 0.02, mesh.uv_scale(), seed=3)
    cam = orbit_cameras(1, 3.0, [50.0], 24, 24, 45.0)[0]
    lights = [PointLight([1.0, 2.0, 0.5], [4.0, 4.0, 4.0], kc=0.2, kl=0.1, kq=0.8),
              DirectionalLight([0.3, -1.0, 0.2], [1.0, 0.8, 0.6]),
              RectangleLight([0.0, 2.0, 1.0], [0.5, 0.0, 0.0], [0.0, -0.3, 0.3],
                             [2.0, 2.0, 2.0])]
    material = {"model": model, **spec.constants}
    ours = fit_render(mesh, maps, cam, lights, material, supersample=2, light_samples=16)
    params = {k: v for k, v in maps.items() if k not in ("height", "normal")}
    theirs = shading_render(mesh, cam, model, {**params, **spec.constants}, lights,
                            supersample=2, samples=16, normal_map=maps["normal"])[..., :3]
    assert ours.abs().max() > 0
    torch.testing.assert_close(ours, theirs, rtol=2e-3, atol=2e-5)


def test_fit_skips_the_pyramid_when_nothing_is_minified(dataset, tmp_path):
    f = Fitter(dataset, FitConfig(steps=0, compile=False, map_resolution=16), tmp_path / "f")
    assert f.train.fixed.minification < 1 and not f.train.fixed.mipmapped
    g = Fitter(dataset, FitConfig(steps=0, compile=False, map_resolution=256), tmp_path / "g")
    assert g.train.fixed.minification > 1 and g.train.fixed.mipmapped
