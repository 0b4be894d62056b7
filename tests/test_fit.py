"""The deferred fit: its cached path equals the direct renderer (one shading core), it
converges on data made by the same model, every map parameter receives a gradient, it
stops on time or convergence, follows the device and dtype of its inputs, and its
observation statistics, priors and bad-input errors behave."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
import torch

from invrender.config import FitConfig, OptimConfig, PriorConfig, StopConfig
from invrender.data.dataset import read_dataset
from invrender.errors import InvrenderError
from invrender.fit.forward import make_batch, pixel_union, prepare_fixed, render_fixed
from invrender.fit.frames import masked_psnr
from invrender.fit.loop import Fitter
from invrender.fit.observation import choose_resolution, level_masks
from invrender.fit.params import MaterialParams
from invrender.fit.priors import odd_even_penalty
from invrender.fit.schedule import ANNEAL_ABOVE, ANNEAL_WINDOWS, Anneal
from invrender.mapping.height import height_slopes
from invrender.mapping.metric import affine_metric
from invrender.render.compile import compile_plan
from invrender.render.core import texel_table
from invrender.render.gbuffer import build_gbuffer
from invrender.render.image import render
from invrender.shading import DEFAULT_MODEL, Material, RenderSettings
from invrender.shading.models import get_model
from tests.fit_utils import interrupted_fit


def fit_config(steps: int = 0, **kw) -> FitConfig:
    return FitConfig(compile=False, stop=StopConfig(max_steps=steps, time_budget_s=0.0), **kw)


@pytest.fixture
def dataset(_synthetic_datasets):
    return read_dataset(_synthetic_datasets(32))  # the fit only reads it


def test_flat_batch_render_equals_the_direct_renderer(dataset, tmp_path):
    f = Fitter(dataset, fit_config(), tmp_path / "fit")
    true = dataset.load_true_maps()
    pred = f.render(f.train, true.as_dict())  # [P, F, 3]
    b = f.train.batch
    for c, ids in enumerate(b.frame_ids):
        for k, i in enumerate(ids):
            if i < 0:
                continue
            fr = dataset.frames[i]
            ref = render(f.mesh, fr.camera, fr.lights, dataset.material, true.as_dict(),
                         f.cfg.render)[..., :3].reshape(-1, 3)
            sel = b.pixel_camera == c
            torch.testing.assert_close(pred[sel, k], ref[b.pixel_index[sel]], rtol=1e-4,
                                       atol=1e-6)
    # The data were made by this model: the true maps reproduce the images.
    assert masked_psnr(pred, f.train) > 70


def test_fit_converges_and_improves_every_map(dataset, tmp_path):
    cfg = fit_config(80, optim=OptimConfig(lr=0.05, lobe_delay=0.1), eval_every=80,
                     checkpoint_every=80)
    f = Fitter(dataset, cfg, tmp_path / "fit")
    start = f.evaluate()
    metrics = f.run(progress=False)
    assert metrics["albedo_rmse"] < 0.5 * start["albedo_rmse"]
    assert metrics["normal_mae_deg"] < 0.5 * start["normal_mae_deg"]
    assert metrics["roughness_rmse"] < start["roughness_rmse"]
    assert metrics["psnr_train"] > start["psnr_train"] + 10
    assert metrics["stop_reason"] == "max_steps" and metrics["steps"] == 80
    for name in ("metrics.json", "curve.csv", "maps/albedo.exr", "maps/normal.png",
                 "maps/confidence.png", "maps/observed.png", "checkpoints/last.pt"):
        assert (tmp_path / "fit" / name).is_file()
    # every metric over all texels and over the well-observed ones
    assert "albedo_rmse_well" in metrics and "normal_mae_deg_well" in metrics
    rows = (tmp_path / "fit" / "curve.csv").read_text().splitlines()
    assert rows[0].startswith("step,seconds,loss") and len(rows) == 81
    # seconds count from the start of the fit (set-up included), increasing
    secs = [float(r.split(",")[1]) for r in rows[1:]]
    assert secs[0] >= f.setup_seconds
    assert all(b >= a for a, b in zip(secs[:-1], secs[1:], strict=True))


def test_pyramid_image_is_the_sum_of_its_upsampled_levels():
    """A map is its finest level plus the base plus every coarser level upsampled by
    ``F.interpolate``, each scaled by its coarse-to-fine factor and detail mask."""
    from invrender.fit.params import PyramidImage

    g = torch.Generator().manual_seed(0)
    masks = [torch.rand(h, w, generator=g) for h, w in ((20, 12), (10, 6), (5, 3))]
    img = PyramidImage(20, 12, 2, 4, 0.3, masks)
    with torch.no_grad():
        for lv in img.levels:
            lv.copy_(torch.randn(lv.shape, generator=g))
        img.shift(torch.randn(20, 12, 2, generator=g))
    img.unlock(0.4, 0.6)
    assert 0 < min(img.factors) < 1  # a level part way through the schedule
    want = (img.levels[0] * img.factors[0] * img.masks[0] + img.base)[0].permute(1, 2, 0)
    for k in range(1, 4):
        lv = img.levels[k] * img.factors[k]
        lv = lv if img.masks[k] is None else lv * img.masks[k]
        up = torch.nn.functional.interpolate(lv, size=(20, 12), mode="bilinear",
                                             align_corners=False)
        want = want + up[0].permute(1, 2, 0)
    got = img()
    torch.testing.assert_close(got, want, rtol=0, atol=1e-5)
    cot = torch.rand(20, 12, 2, generator=g)
    ga = torch.autograd.grad(got, list(img.levels), cot)
    gb = torch.autograd.grad(want, list(img.levels), cot)
    for a, b in zip(ga, gb, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-4)


def test_every_parameter_level_gets_a_gradient(dataset, tmp_path):
    f = Fitter(dataset, fit_config(priors=PriorConfig(adaptive_resolution=False)),
               tmp_path / "fit")
    loss = f.loss(f.params())
    loss.backward()
    for name, p in f.params.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_time_budget_and_convergence_stop_the_fit(dataset, tmp_path):
    f = Fitter(dataset, fit_config(), tmp_path / "a")
    budget = f.setup_seconds + 3.0  # the budget counts the set-up too
    f.cfg = replace(f.cfg, stop=StopConfig(max_steps=100000, time_budget_s=budget,
                                           tolerance=0.0))
    m = f.run(progress=False)
    assert m["stop_reason"].startswith("time_budget") and 4 <= m["steps"] < 100000
    assert m["fit_seconds"] < 1.05 * budget + 1.0
    conv = replace(fit_config(optim=OptimConfig(lobe_delay=0.0)),
                   stop=StopConfig(max_steps=100000, time_budget_s=0.0, tolerance=0.5,
                                   patience=5))
    m = Fitter(dataset, conv, tmp_path / "b").run(progress=False)
    assert m["stop_reason"] == "converged" and m["steps"] >= 10


def test_anneal_falls_from_its_rate_to_the_final_one():
    a = Anneal(start=100, steps=20, lr=0.03, final=0.003)
    rates = [a.rate(s) for s in range(95, 130)]
    assert rates[0] == rates[5] == pytest.approx(0.03) and a.end == 120
    assert all(x >= y for x, y in zip(rates, rates[1:], strict=False))
    assert a.rate(120) == a.rate(500) == pytest.approx(0.003)
    assert Anneal.from_state(a.state_dict()) == a and Anneal.from_state(None) is None


def test_a_plateau_at_a_high_rate_anneals_before_the_fit_stops(dataset, tmp_path):
    """A plateau while the cosine is still near its start anneals the rate to its final
    value over two windows and then stops; a plateau at the final rate stops at once."""
    stop = StopConfig(max_steps=100000, time_budget_s=0.0, tolerance=0.5, patience=5)
    f = Fitter(dataset, replace(fit_config(optim=OptimConfig(lobe_delay=0.0)), stop=stop),
               tmp_path / "a")
    m = f.run(progress=False)
    a = f.anneal
    assert m["stop_reason"] == "converged" and a is not None
    assert a.steps == ANNEAL_WINDOWS * 5 and m["steps"] == a.end
    assert m["anneal_start_step"] == a.start and a.lr > ANNEAL_ABOVE * a.final
    last = f.opt.param_groups[0]
    assert last["lr"] <= 1.3 * last["factor"] * a.final  # the last step's rate
    flat = OptimConfig(lobe_delay=0.0, lr_final_factor=1.0)  # the rate is its final one
    g = Fitter(dataset, replace(fit_config(optim=flat), stop=stop), tmp_path / "b")
    m = g.run(progress=False)
    assert m["stop_reason"] == "converged" and g.anneal is None
    assert m["anneal_start_step"] is None and m["steps"] < f.step


def test_convergence_is_not_judged_before_the_lobe_search(dataset, tmp_path):
    """The loss is flat while the lobe is held: the convergence window starts after the
    lobe delay, so the search runs and the fit goes on past it."""
    cfg = replace(fit_config(optim=OptimConfig(lobe_delay=0.5)),
                  stop=StopConfig(max_steps=40, time_budget_s=0.0, tolerance=0.5,
                                  patience=3))
    m = Fitter(dataset, cfg, tmp_path / "fit").run(progress=False)
    assert m["lobe_search_step"] is not None
    assert m["steps"] >= m["lobe_search_step"] + 2 * 3


def test_resume_repeats_the_uninterrupted_fit(dataset, tmp_path, monkeypatch):
    cfg = fit_config(12, checkpoint_every=5)
    whole = Fitter(dataset, cfg, tmp_path / "whole").run(progress=False)
    interrupted_fit(dataset, cfg, tmp_path / "r", 7, monkeypatch)  # after step 5's checkpoint
    again = Fitter(dataset, cfg, tmp_path / "r").run(resume=True, progress=False)
    assert again["steps"] == 12
    for k in ("albedo_rmse", "normal_mae_deg", "psnr_train", "psnr_test"):
        assert again[k] == whole[k], k


@pytest.mark.parametrize("samples", [0, 3_000])
def test_the_loss_terms_are_made_once_per_pixel_batch(dataset, tmp_path, samples):
    """Without pixel batches every step shades the same whole-split batch, so its loss
    terms are made once, as each batch's are with them."""
    f = Fitter(dataset, fit_config(6, optim=OptimConfig(samples_per_step=samples)),
               tmp_path / "fit")
    f.run(progress=False)
    assert f.train.pixels is f.train.pixels
    assert len(f._loss_cache) == max(len(f.batches), 1)


def test_pixel_batches_partition_the_pixels_and_render_as_the_whole(dataset, tmp_path):
    """Each pixel batch renders its pixels as the full batch does (padding included);
    together the batches hold every covered pixel once."""
    f = Fitter(dataset, fit_config(optim=OptimConfig(samples_per_step=3_000)),
               tmp_path / "fit")
    assert len(f.batches) >= 3
    maps = dataset.load_true_maps().as_dict()
    whole = f.render(f.train, maps)  # [P, F, 3]
    table = texel_table(maps, f.spec)
    sizes = {int(b.fixed.sample_pixel.numel()) for b in f.batches}
    assert len(sizes) == 1  # one set of shapes for the compiled kernel
    seen = torch.zeros(whole.shape[0], dtype=torch.long)
    for b in f.batches:
        part = render_fixed(table, b.fixed, f.material)
        idx = b.pixels
        torch.testing.assert_close(b.targets, f.train.batch.targets[idx])
        torch.testing.assert_close(part, whole[idx], rtol=1e-5, atol=1e-6)
        seen[idx] += 1
    assert bool((seen == 1).all())
    union = pixel_union(f.train.batch, f.train.fixed, f.batches[:2])  # unpadded, sorted
    idx = torch.sort(torch.cat([b.pixels for b in f.batches[:2]])).values
    assert torch.equal(union.pixels, idx)
    torch.testing.assert_close(union.targets, f.train.batch.targets[idx])
    torch.testing.assert_close(union.frame_valid, f.train.batch.frame_valid[idx])
    torch.testing.assert_close(render_fixed(table, union.fixed, f.material), whole[idx],
                               rtol=1e-5, atol=1e-6)
    per_pixel = torch.bincount(f.train.fixed.sample_pixel, minlength=whole.shape[0])
    assert union.fixed.sample_pixel.numel() == int(per_pixel[idx].sum())


def test_resume_with_pixel_batches_repeats_the_uninterrupted_fit(dataset, tmp_path,
                                                                  monkeypatch):
    cfg = fit_config(9, checkpoint_every=4, optim=OptimConfig(samples_per_step=3_000))
    whole = Fitter(dataset, cfg, tmp_path / "whole").run(progress=False)
    # interrupted mid-epoch, after the checkpoint of step 4
    interrupted_fit(dataset, cfg, tmp_path / "r", 6, monkeypatch)
    again = Fitter(dataset, cfg, tmp_path / "r").run(resume=True, progress=False)
    assert again["steps"] == 9 and again["pixel_batches"] >= 3
    for k in ("albedo_rmse", "normal_mae_deg", "psnr_train"):
        assert again[k] == whole[k], k


def test_parameterisation_ranges_and_integrable_normals():
    metric = affine_metric((2.0, 2.0), (8, 12))
    p = MaterialParams(get_model(DEFAULT_MODEL), (8, 12), 3, 0.05, metric)
    with torch.no_grad():
        for lvl in p.parameters():
            lvl.normal_(0, 2)
    m = p()
    assert m["albedo"].shape == (8, 12, 3) and m["roughness"].shape == (8, 12, 1)
    assert (m["albedo"] >= 0).all() and (m["albedo"] <= 1).all() and m["albedo"].std() > 0.2
    assert (m["roughness"] >= 0.02).all() and (m["roughness"] <= 1).all()
    torch.testing.assert_close(m["normal"].norm(dim=-1), torch.ones(8, 12))
    with pytest.raises(ValueError, match="shininess"):
        MaterialParams(get_model(DEFAULT_MODEL), (8, 12), 3, 0.05, metric, {"shininess": 3.0})


def test_level_masks_hold_detail_to_what_pixels_resolve():
    pixels = torch.zeros(16, 16)
    pixels[:, :8] = 4.0  # the left half seen by 4 pixels per texel
    pixels[:, 8:] = 0.05  # the right half minified 20x
    masks = level_masks(pixels, 5)
    assert [tuple(m.shape) for m in masks] == [(16, 16), (8, 8), (4, 4), (2, 2), (1, 1)]
    assert (masks[0][:, :8] == 1).all() and (masks[0][:, 8:] == 0.05).all()
    assert torch.allclose(masks[2][:, 2:], torch.tensor(0.8))  # 16 texels x 0.05 pixels
    assert (masks[3] == 1).all()


def test_lobe_maps_hold_their_detail_to_the_pixels_that_show_the_lobe(dataset, tmp_path):
    """The lobe maps' detail masks come from the pixels weighted by how much they show
    the lobe (never above the other maps' masks, lower where the lobe is barely seen);
    the other maps keep the masks of the plain pixel count."""
    from invrender.fit.params import PyramidImage

    f = Fitter(dataset, fit_config(map_resolution=64), tmp_path / "fit")
    plain = level_masks(f.observation.pixels, f.cfg.pyramid_levels)
    lobe = f.params.maps["roughness"].masks
    lower = False
    for k, (m, want) in enumerate(zip(f.params.maps["albedo"].masks, plain, strict=True)):
        if k == len(plain) - 1:
            break
        full = torch.ones_like(want)[None, None]
        torch.testing.assert_close(full if m is None else m, want[None, None])
        r = full if lobe[k] is None else lobe[k]
        assert bool((r <= want[None, None] + 1e-6).all()), k
        lower |= bool((r < want[None, None] - 1e-3).any())
    assert lower
    img = PyramidImage(8, 8, 1, 3, 0.0)
    with pytest.raises(ValueError, match="mask of level 1"):
        img.set_masks([torch.ones(8, 8), torch.ones(3, 3), torch.ones(2, 2)])


def test_odd_even_penalty_sees_the_checkerboard_central_differences_miss():
    i, j = torch.meshgrid(torch.arange(8), torch.arange(8), indexing="ij")
    checker = ((i + j) % 2).float()[..., None]
    dx, dy = height_slopes(checker, 1.0, affine_metric((1.0, 1.0), (8, 8)))
    assert dx[1:-1, 1:-1].abs().max() == 0 and dy[1:-1, 1:-1].abs().max() == 0
    assert odd_even_penalty(checker) > 1.0


def test_observation_statistics_and_resolution(dataset, tmp_path):
    f = Fitter(dataset, fit_config(map_resolution=64), tmp_path / "fit")
    obs = f.observation
    assert obs.pixels.shape == (64, 64) and bool(obs.observed.all())
    # three lights per camera from different directions: more than one direction
    assert float(obs.light_rank.median()) > 1.5
    assert 0 < float(obs.foreshortening.min()) <= float(obs.foreshortening.max()) <= 1
    assert int(obs.cameras.max()) == f.train.cameras
    # a 32x32 image seeing the whole 2x2 quad: about 1 pixel per texel around R = 16-32
    r = choose_resolution(f.train.batch)
    assert 8 <= r <= 64 and r & (r - 1) == 0


def test_unobserved_texels_are_reported_not_invented(dataset, tmp_path):
    """Only part of the map is on the mesh: the rest is unobserved, counted, and kept
    flat by the priors."""
    f = Fitter(dataset, fit_config(20), tmp_path / "fit")
    m = f.run(progress=False)
    assert m["texels_unobserved"] == int((~f.observation.observed).sum())
    assert (tmp_path / "fit" / "maps" / "observed.png").is_file()


def test_bad_inputs_are_one_line_errors(dataset, tmp_path):
    root = dataset.root
    tj = json.loads((root / "transforms.json").read_text())
    away = dict(tj)
    away["frames"] = [dict(fr) for fr in tj["frames"]]
    for fr in away["frames"]:  # every camera looks away from the quad
        m = fr["transform_matrix"]
        fr["transform_matrix"] = [[-m[0][0], m[0][1], -m[0][2], m[0][3]],
                                  [-m[1][0], m[1][1], -m[1][2], m[1][3]],
                                  [-m[2][0], m[2][1], -m[2][2], m[2][3]], m[3]]
    (root / "transforms.json").write_text(json.dumps(away))
    try:
        with pytest.raises(InvrenderError, match="no train frame sees the mesh"):
            Fitter(read_dataset(root), fit_config(), tmp_path / "a")
        below = dict(tj)
        below["frames"] = [{**fr, "lights": [{"type": "point", "position": [0, -3, 0],
                                              "intensity": [5, 5, 5]}]} for fr in tj["frames"]]
        (root / "transforms.json").write_text(json.dumps(below))
        with pytest.raises(InvrenderError, match="behind"):
            Fitter(read_dataset(root), fit_config(), tmp_path / "b")
    finally:
        (root / "transforms.json").write_text(json.dumps(tj))


def test_float64_inputs_stay_float64_on_their_device(dataset):
    """A float64 mesh gives a float64 G-buffer, light tables and fit step."""
    mesh = dataset.load_mesh()
    mesh64 = type(mesh)(mesh.positions.double(), mesh.faces, mesh.uvs.double(),
                        mesh.normals.double(), mesh.tangents.double())
    fr = dataset.frames[0]
    gb = build_gbuffer(mesh64, fr.camera, 2)
    assert gb.uv.dtype == gb.position.dtype == gb.frame.normal.dtype == torch.float64
    assert gb.uv.device == mesh64.positions.device
    batch = make_batch([gb], [[0]], [[fr.lights]], None)
    fixed = prepare_fixed(batch, (32, 32), RenderSettings())
    assert fixed.light.weight.dtype == torch.float64
    true = {k: v.double() for k, v in dataset.load_true_maps().as_dict().items()}
    table = texel_table(true, dataset.material.spec).requires_grad_(True)
    out = render_fixed(table, fixed, dataset.material)
    assert out.dtype == torch.float64
    out.sum().backward()
    assert table.grad.dtype == torch.float64 and torch.isfinite(table.grad).all()


@pytest.mark.slow
def test_compiled_shading_matches_eager(dataset, tmp_path):
    from invrender.render.compile import BackgroundKernel, compiled_kernel

    kernel = compiled_kernel()
    if kernel is None:
        pytest.skip("torch.compile is unavailable here")
    f = Fitter(dataset, fit_config(), tmp_path / "fit")
    maps = f.params()
    eager = f.render(f.train, maps)
    compiled = f.render(f.train, maps, kernel)
    torch.testing.assert_close(compiled, eager, rtol=1e-4, atol=1e-6)
    # the background kernel shades eagerly until its compilation is done, then switches
    bg = BackgroundKernel()
    first = f.render(f.train, maps, bg)
    torch.testing.assert_close(first, eager, rtol=1e-4, atol=1e-6)
    bg.close()
    assert not bg._thread.is_alive()
    again = f.render(f.train, maps, bg)
    assert bg.compiled_from == 2
    torch.testing.assert_close(again, eager, rtol=1e-4, atol=1e-6)


@pytest.mark.slow
def test_a_fit_ending_mid_compilation_waits_for_it(dataset, tmp_path):
    """A compiled fit of 2 steps ends long before its kernel compiles: run() waits for
    the compilation, since a process exiting during it can abort (status 134)."""
    from invrender.render.compile import compiled_kernel

    if compiled_kernel() is None:
        pytest.skip("torch.compile is unavailable here")
    cfg = fit_config(steps=2)
    cfg = replace(cfg, compile=True, native=False, stop=replace(cfg.stop, time_budget_s=0.0))
    f = Fitter(dataset, cfg, tmp_path / "fit")
    f.run(progress=False)
    assert f.kernel is not None and f.kernel._thread is not None
    assert not f.kernel._thread.is_alive()  # without the wait: still compiling


@pytest.mark.parametrize("model", [DEFAULT_MODEL, "ward", "phong_normalized", "oren_nayar"])
def test_cached_path_matches_the_direct_renderer_for_all_light_types(model):
    """The cached path (sparse lookups, precomputed light tables) and the direct
    renderer shade through one core; they agree for every light type."""
    from invrender.data.procedural import procedural_param_maps
    from invrender.mapping.height import normal_from_height
    from invrender.mapping.metric import texel_metric
    from invrender.scene import make_quad, orbit_cameras
    from invrender.scene.lights import DirectionalLight, PointLight, RectangleLight

    material = Material(model)
    mesh = make_quad()
    metric = texel_metric(mesh, (16, 16))
    maps = procedural_param_maps(material.spec.params, 16,
                                 lambda h: normal_from_height(h, 0.02, metric), seed=3)
    cam = orbit_cameras(1, 3.0, [50.0], 24, 24, 45.0)[0]
    lights = [PointLight([1.0, 2.0, 0.5], [4.0, 4.0, 4.0], kc=0.2, kl=0.1, kq=0.8),
              DirectionalLight([0.3, -1.0, 0.2], [1.0, 0.8, 0.6]),
              RectangleLight([0.0, 2.0, 1.0], [0.5, 0.0, 0.0], [0.0, -0.3, 0.3],
                             [2.0, 2.0, 2.0])]
    settings = RenderSettings(supersample=2, light_samples=16)
    gb = build_gbuffer(mesh, cam, 2)
    batch = make_batch([gb], [[0]], [[lights]], None)
    fixed = prepare_fixed(batch, (16, 16), settings)
    ours = render_fixed(texel_table(maps, material.spec), fixed, material)[:, 0]
    theirs = render(mesh, cam, lights, material, maps, settings)[..., :3].reshape(-1, 3)
    assert ours.abs().max() > 0
    torch.testing.assert_close(ours, theirs[batch.pixel_index], rtol=2e-3, atol=2e-5)


def test_fit_skips_the_pyramid_when_nothing_is_minified(dataset, tmp_path):
    f = Fitter(dataset, fit_config(map_resolution=16), tmp_path / "f")
    assert f.train.fixed.minification < 1 and not f.train.fixed.mipmapped
    g = Fitter(dataset, fit_config(map_resolution=256), tmp_path / "g")
    assert g.train.fixed.minification > 1 and g.train.fixed.mipmapped


def test_lobe_search_recovers_the_lobe_with_the_diffuse_solved(dataset, tmp_path):
    """From the true normals but a wrong constant roughness and albedo, the per-texel
    search (diffuse colour solved in closed form per candidate) lands near the true
    roughness and albedo on the texels it restarts; ``move_to`` changes only those."""
    from invrender.fit.lobe_search import MoveTest, lobe_search

    f = Fitter(dataset, fit_config(), tmp_path / "fit")
    true = f.true
    start = {**true, "roughness": torch.full_like(true["roughness"], 0.9),
             "albedo": torch.full_like(true["albedo"], 0.5)}
    values, changed, _ = lobe_search(f.train.pixels, start, f.material, f.resolution,
                                  ("log_l1", 0.1), moves=MoveTest(margin=0.1))
    assert int(changed.sum()) > 0.3 * changed.numel()
    r_err = (values["roughness"] - true["roughness"]).abs()[changed].mean()
    a_err = (values["albedo"] - true["albedo"]).abs()[changed].mean()
    assert float(r_err) < 0.5 * float((0.9 - true["roughness"]).abs()[changed].mean())
    assert float(a_err) < 0.5 * float((0.5 - true["albedo"]).abs()[changed].mean())
    before = f.params()
    f.params.move_to(values, changed)
    after = f.params()
    assert torch.allclose(after["roughness"][changed], values["roughness"][changed], atol=1e-3)
    assert torch.equal(after["roughness"][~changed], before["roughness"][~changed])


def test_lobe_search_moves_a_small_wrong_patch_back(_synthetic_datasets, tmp_path):
    """From the true maps with a 2×2 patch sent into a broad lobe's basin (roughness
    0.98, darker albedo), the search (default margin) moves the whole patch back and
    hardly anything else: each texel is judged on its own cost (judged on the blurred
    one, which mixes in the neighbours that fit, none of the patch moves)."""
    from invrender.fit.lobe_search import lobe_search

    f = Fitter(read_dataset(_synthetic_datasets(16)), fit_config(), tmp_path / "fit")
    true = f.true
    patch = torch.zeros(true["roughness"].shape[:2], dtype=torch.bool)  # of 16²
    patch[6:8, 6:8] = True
    start = {**true, "roughness": torch.where(patch[..., None], 0.98, true["roughness"]),
             "albedo": torch.where(patch[..., None], 0.6 * true["albedo"], true["albedo"])}
    found = lobe_search(f.train.pixels, start, f.material, f.resolution, ("log_l1", 0.1))
    assert bool(found.moved[patch].all())
    assert float(found.moved[~patch].float().mean()) < 0.1  # where the maps already fit
    err = (found.values["roughness"] - true["roughness"]).abs()[patch]
    assert float(err.mean()) < 0.2


def test_lobe_candidates_are_finer_toward_the_narrow_lobes():
    """Roughness candidates are uniform in its square root (from 0.02 to 1 in 12: the
    first step 0.028 against a linear 0.089); shininess ones geometric."""
    from invrender.fit.lobe_search import CANDIDATES, candidate_value
    from invrender.shading.models import ParamSpec

    rough = ParamSpec("roughness", 1, 0.02, 1.0, 0.5, lobe=True)
    ts = torch.linspace(0, 1, CANDIDATES)
    v = torch.tensor([candidate_value(rough, float(t)) for t in ts])
    assert abs(float(v[0]) - 0.02) < 1e-9 and abs(float(v[-1]) - 1.0) < 1e-9
    torch.testing.assert_close(v.sqrt().diff(), torch.full((CANDIDATES - 1,),
                                                            (1 - 0.02 ** 0.5) / 11))
    assert float(v[1] - v[0]) < 0.35 * (0.98 / 11)
    shiny = ParamSpec("shininess", 1, 1.0, 1000.0, 30.0, lobe=True, log=True)
    w = torch.tensor([candidate_value(shiny, float(t)) for t in ts])
    torch.testing.assert_close(w[1:] / w[:-1], torch.full((CANDIDATES - 1,), 1000 ** (1 / 11)))
    torch.testing.assert_close(candidate_value(rough, ts), v)  # per-texel t maps: the same values


def test_lobe_search_shades_a_lobe_free_diffuse_term_once(dataset, tmp_path, monkeypatch):
    """Lambert beside GGX: the diffuse term is shaded once for every candidate, and the
    search finds what it finds shading it per candidate; Oren-Nayar's diffuse term
    depends on its lobe (sigma), so it is shaded per candidate."""
    import invrender.fit.lobe_search as search_module

    f = Fitter(dataset, fit_config(), tmp_path / "fit")
    maps = {**f.true, "roughness": torch.full_like(f.true["roughness"], 0.6)}
    search = search_module._Search(f.train.pixels, maps, f.material, f.resolution,
                                   ("log_l1", 0.1))
    assert search.share_diffuse() and search.shared is None
    search.candidate(0.0)
    assert search.shared is not None  # the first candidate's, kept
    shared = search_module.lobe_search(f.train.pixels, maps, f.material, f.resolution,
                                       ("log_l1", 0.1))
    monkeypatch.setattr(search_module._Search, "share_diffuse", lambda self: False)
    each = search_module.lobe_search(f.train.pixels, maps, f.material, f.resolution,
                                     ("log_l1", 0.1))
    assert torch.equal(shared.moved, each.moved) and int(shared.moved.sum()) > 0
    torch.testing.assert_close(shared.values["albedo"], each.values["albedo"])
    monkeypatch.undo()
    oren = Material.of("oren_nayar")
    on_maps = {"albedo": maps["albedo"], "sigma": torch.full_like(maps["roughness"], 0.3),
               "normal": maps["normal"], "height": maps["height"]}
    search = search_module._Search(f.train.pixels, on_maps, oren, f.resolution,
                                   ("log_l1", 0.1))
    assert not search.share_diffuse() and search.shared is None


def test_move_to_keeps_the_texels_movable():
    """A search result on a bound is set within 2–98 % of the range, where the
    sigmoid's slope (≥ 0.0196) still lets Adam move it, not at its flat tail; the
    texels not named keep their values."""
    spec = Material.of(DEFAULT_MODEL).spec
    p = MaterialParams(spec, (4, 4), 2, 0.02, affine_metric((2.0, 2.0), (4, 4)))
    before = p()
    where = torch.zeros(4, 4, dtype=torch.bool)
    where[0, 0] = where[1, 1] = True
    r_spec, a_spec = spec.param("roughness"), spec.param("albedo")
    values = {"roughness": torch.full((4, 4, 1), r_spec.hi),
              "albedo": torch.full((4, 4, 3), a_spec.lo)}
    values["roughness"][1, 1] = r_spec.lo
    p.move_to(values, where)
    after = p()
    span = r_spec.hi - r_spec.lo
    torch.testing.assert_close(after["roughness"][0, 0, 0], torch.tensor(r_spec.lo + 0.98 * span))
    torch.testing.assert_close(after["roughness"][1, 1, 0], torch.tensor(r_spec.lo + 0.02 * span))
    torch.testing.assert_close(after["albedo"][0, 0],
                               torch.full((3,), a_spec.lo + 0.02 * (a_spec.hi - a_spec.lo)))
    assert torch.equal(after["albedo"][~where], before["albedo"][~where])


def test_the_native_kernel_shades_the_default_fit_as_the_pytorch_one_does(dataset,
                                                                         tmp_path):
    """The default model's fit plans the native kernel (nothing to compile), and its
    loss and gradients equal the PyTorch kernel's to rounding; ``fit.native`` off plans
    without it and says why."""
    from invrender.ops import texture_kernel
    from invrender.render.core import eager_kernel

    if not texture_kernel.available():
        pytest.skip(f"native kernel unavailable: {texture_kernel._failed}")
    f = Fitter(dataset, fit_config(steps=2), tmp_path / "native")
    assert f.native
    params = [p for g in f.opt.param_groups for p in g["params"]]

    def loss_and_grads():
        loss = f.loss(f.params())
        return loss.detach(), torch.autograd.grad(loss, params, allow_unused=True)

    native = loss_and_grads()
    f.kernel = eager_kernel
    eager = loss_and_grads()
    f.kernel = None
    torch.testing.assert_close(native[0], eager[0], rtol=1e-5, atol=0)
    assert sum(g is not None and bool(g.abs().max() > 0) for g in eager[1]) >= 3
    for got, want in zip(native[1], eager[1], strict=True):
        if want is None:
            assert got is None
            continue
        scale = want.abs().max().clamp_min(1e-30)
        torch.testing.assert_close(got / scale, want / scale, rtol=0, atol=1e-4)
    assert f.run(progress=False)["compile_plan"].startswith("native: ")
    assert f.kernel is None
    off = Fitter(dataset, fit_config(steps=2, native=False), tmp_path / "eager")
    assert not off.native and off.native_why == "fit.native is off"
    assert off.run(progress=False)["compile_plan"] == "eager: fit.compile is off"


def test_short_budgets_shade_eagerly_instead_of_compiling(dataset, tmp_path):
    """A cold compile stalls ~20 s of a 2-core machine: a fit with less than
    ``fit.compile_min_seconds`` of its budget left after the set-up does not start one
    (and says why in metrics.json)."""
    def plan(**stop) -> str:
        cfg = FitConfig(compile=True, stop=StopConfig(**stop), compile_min_seconds=40.0)
        return compile_plan(cfg, Fitter(dataset, cfg, tmp_path / "fit").setup_seconds,
                            refining=False, switched=False)

    short = plan(max_steps=10, time_budget_s=20.0)
    assert short.startswith("eager: ") and "fit.compile_min_seconds (40)" in short
    assert plan(max_steps=10, time_budget_s=600.0) == "compiled"
    assert plan(max_steps=10, time_budget_s=0.0) == "compiled"  # a step-count fit
    f = Fitter(dataset, fit_config(steps=2, native=False), tmp_path / "eager")
    assert f.run(progress=False)["compile_plan"] == "eager: fit.compile is off"
