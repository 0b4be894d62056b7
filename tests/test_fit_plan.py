"""What the fit skips where the scene does not need it (``fit.skip``, ``fit/plan.json``):
the lit-entry path equals the dense light table forward and backward, dark lights are
left out, the lobe maps are held where nothing constrains them and the height where the
dataset declares none; each skip leaves the result as it was."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from invrender.config import FitConfig, OptimConfig, SkipConfig, StopConfig
from invrender.data.dataset import read_dataset
from invrender.fit.forward import (
    dark_lights,
    make_batch,
    pixel_batches,
    prepare_fixed,
    render_fixed,
    with_lit_entries,
)
from invrender.fit.loop import Fitter
from invrender.fit.plan import lobe_held, lobe_unconstrained, use_lit_entries
from invrender.render.core import LightSamples, texel_table
from invrender.render.gbuffer import build_gbuffer
from invrender.scene import make_quad, orbit_cameras
from invrender.scene.lights import DirectionalLight, PointLight, RectangleLight, is_dark
from invrender.shading import DEFAULT_MODEL, Material, RenderSettings
from tests.synthetic import write_torch_dataset


def fit_config(steps: int = 0, **kw) -> FitConfig:
    return FitConfig(compile=False, stop=StopConfig(max_steps=steps, time_budget_s=0.0), **kw)


def _scene(dtype=torch.float64):
    """Two cameras with different frame counts (the second's frames are padding in the
    first's table), lights behind the quad, a dark one and an area light."""
    mesh = make_quad()
    mesh = replace(mesh, positions=mesh.positions.to(dtype))
    cams = orbit_cameras(2, 3.0, [35.0, 70.0], 20, 20, 45.0)
    lights = [
        [[PointLight([1.0, 2.0, 0.5], [4.0, 4.0, 4.0])],
         [PointLight([0.5, -2.0, 0.3], [4.0, 4.0, 4.0])],  # behind: lights nothing
         [RectangleLight([0.0, 2.0, 1.0], [0.5, 0.0, 0.0], [0.0, -0.3, 0.3], [2.0] * 3),
          PointLight([0.0, 1.0, 0.0], [0.0, 0.0, 0.0])]],  # dark
        [[DirectionalLight([0.3, -1.0, 0.2], [1.0, 0.8, 0.6])]],
    ]
    gbs = [build_gbuffer(mesh, c, 2) for c in cams]
    batch = make_batch(gbs, [[0, 1, 2], [3]], lights, None)
    settings = RenderSettings(supersample=2, light_samples=4)
    return batch, prepare_fixed(batch, (8, 8), settings)


def _table(seed: int, dtype=torch.float64) -> torch.Tensor:
    spec = Material(DEFAULT_MODEL).spec
    g = torch.Generator().manual_seed(seed)
    n = torch.nn.functional.normalize(torch.rand(8, 8, 3, generator=g, dtype=dtype) - 0.5
                                      + torch.tensor([0.0, 0.0, 1.5], dtype=dtype), dim=-1)
    maps = {"albedo": torch.rand(8, 8, 3, generator=g, dtype=dtype),
            "roughness": 0.1 + 0.8 * torch.rand(8, 8, 1, generator=g, dtype=dtype),
            "normal": n}
    return texel_table(maps, spec)


def test_lit_entries_equal_the_dense_table_forward_and_backward():
    """Shading only the non-zero entries is the same sum: values and the gradient of a
    random cotangent agree to float64 rounding, padded entries included."""
    batch, fixed = _scene()
    material = Material.of(DEFAULT_MODEL, k_s=0.4)
    lit = with_lit_entries(fixed)
    assert 0 < lit.shaded_samples < fixed.table_entries  # something was skipped
    padded = with_lit_entries(fixed, lit.shaded_samples + 37)
    assert padded.shaded_samples == lit.shaded_samples + 37
    table = _table(0).requires_grad_(True)
    dense = render_fixed(table, fixed, material)
    cot = torch.randn(dense.shape, dtype=dense.dtype, generator=torch.Generator().manual_seed(1))
    (g_dense,) = torch.autograd.grad((dense * cot).sum(), table)
    assert dense.abs().max() > 0
    for fx in (lit, padded):
        out = render_fixed(table, fx, material)
        (g,) = torch.autograd.grad((out * cot).sum(), table)
        torch.testing.assert_close(out, dense, rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(g, g_dense, rtol=1e-11, atol=1e-13)


def test_lit_entry_batches_render_as_the_whole_with_one_shape():
    batch, fixed = _scene(torch.float32)
    material = Material.of(DEFAULT_MODEL, k_s=0.4)
    table = _table(2, torch.float32)
    whole = render_fixed(table, fixed, material)
    parts = pixel_batches(batch, fixed, 3, seed=4, lit_entries=True)
    assert len({p.fixed.shaded_samples for p in parts}) == 1  # one compiled shape
    for p in parts:
        assert p.fixed.entries is not None
        torch.testing.assert_close(render_fixed(table, p.fixed, material), whole[p.pixels],
                                   rtol=1e-5, atol=1e-7)


def test_dark_lights_are_left_out_of_the_tables():
    batch, fixed = _scene()
    assert dark_lights(batch) == 1
    assert is_dark(PointLight([0, 1, 0], [0, 0, 0]))
    assert not is_dark(RectangleLight([0, 2, 1], [0.5, 0, 0], [0, -0.3, 0.3], [0, 0, 1e-3]))
    # the rectangle's 4 samples dealt out over the 2 x 2 sub-pixel samples, one each,
    # alone: the dark point light added no slot
    assert fixed.light.per_frame == 1


def test_the_plan_rules():
    conf = torch.zeros(4, 4)
    assert "lobe" in lobe_unconstrained(conf, SkipConfig())
    conf[1, 2] = 0.01  # weak, but the frames see it: fitted
    assert lobe_unconstrained(conf, SkipConfig()) == ""
    assert lobe_unconstrained(torch.zeros(4, 4), SkipConfig(constant_lobe=False)) == ""
    assert "k_s = 0" in lobe_held(Material.of(DEFAULT_MODEL, k_s=0.0), SkipConfig())
    assert lobe_held(Material.of(DEFAULT_MODEL, k_s=1e-3), SkipConfig()) == ""
    assert lobe_held(Material("lambert"), SkipConfig()) == ""  # no lobe to hold
    _, fixed = _scene()
    used, why = use_lit_entries(fixed, SkipConfig())
    assert used and "lit" in why
    assert not use_lit_entries(fixed, SkipConfig(unlit=False))[0]
    assert use_lit_entries(fixed, SkipConfig(), native=True)[0]  # one sample per frame
    light = fixed.light  # two samples per frame, the second unlit: the native kernel
    two = LightSamples(light.direction.repeat_interleave(2, 1),  # reads the maps once
                       torch.stack([light.weight, torch.zeros_like(light.weight)], 2)
                       .flatten(1, 2), light.frames)
    several = replace(fixed, light=two)
    assert use_lit_entries(several, SkipConfig())[0]
    used, why = use_lit_entries(several, SkipConfig(), native=True)
    assert not used and "native kernel and 2 light samples" in why


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    root = tmp_path_factory.mktemp("plan")
    return {"ks0": write_torch_dataset(root / "ks0", k_s=0.0),
            "flat": write_torch_dataset(root / "flat", height_scale=0.0),
            "plain": write_torch_dataset(root / "plain")}


def test_k_s_zero_holds_the_lobe_maps_without_measuring_them(datasets, tmp_path, monkeypatch):
    import invrender.fit.loop as loop

    def refuse(*a, **k):
        raise AssertionError("the lobe sensitivity was measured with k_s = 0")

    monkeypatch.setattr(loop, "lobe_sensitivity", refuse)
    f = Fitter(read_dataset(datasets["ks0"]), fit_config(3), tmp_path / "f")
    start = f.params()["roughness"].detach().clone()
    assert "k_s = 0" in f.lobe_reason
    assert not f.params.trainable("roughness")
    moved = {id(t) for g in f.opt.param_groups for t in g["params"]}
    assert not moved & {id(t) for t in f.params.maps["roughness"].parameters()}
    m = f.run(progress=False)
    assert m["lobe_held"] and m["lobe_search_step"] is None
    torch.testing.assert_close(f.params()["roughness"], start)
    plan = {e["name"]: e for e in json.loads((tmp_path / "f" / "plan.json").read_text())["plan"]}
    assert not plan["lobe_maps"]["used"] and "k_s = 0" in plan["lobe_maps"]["why"]


def test_declared_height_scale_zero_fits_no_height(datasets, tmp_path):
    ds = read_dataset(datasets["flat"])
    assert ds.flat and not read_dataset(datasets["plain"]).flat
    f = Fitter(ds, fit_config(3), tmp_path / "f")
    assert f.height_reason and not f.params.trainable("height")
    m = f.run(progress=False)
    maps = f.params()
    assert m["height_held"] and not maps["normal"].requires_grad
    torch.testing.assert_close(maps["normal"][..., 2], torch.ones_like(maps["normal"][..., 2]))
    plan = json.loads((tmp_path / "f" / "plan.json").read_text())["plan"]
    assert {e["name"]: e["used"] for e in plan}["height"] is False
    # off: the height is fitted at the nominal scale, as for an undeclared one
    g = Fitter(ds, fit_config(0, skip=SkipConfig(flat_height=False)), tmp_path / "g")
    assert g.height_reason == "" and g.params.trainable("height")


def test_skipping_changes_no_result(datasets, tmp_path, monkeypatch):
    """The same fit with every skip off: equal maps and metrics (float32 rounding)."""
    import invrender.fit.plan as plan

    monkeypatch.setattr(plan, "LIT_FRACTION", 1.0)  # every entry of this quad is lit
    ds = read_dataset(datasets["plain"])
    opt = OptimConfig(samples_per_step=2_000)
    on = Fitter(ds, fit_config(4, optim=opt), tmp_path / "on")
    off = Fitter(ds, fit_config(4, optim=opt, skip=SkipConfig(False, False, False)),
                 tmp_path / "off")
    assert all(b.fixed.entries is not None for b in on.batches)
    assert off.batches and all(b.fixed.entries is None for b in off.batches)
    a, b = on.run(progress=False), off.run(progress=False)
    for k in ("albedo_rmse", "roughness_rmse", "normal_mae_deg", "psnr_test"):
        assert a[k] == pytest.approx(b[k], rel=1e-4, abs=1e-6), k
    # Adam divides by the gradient's running RMS, so where the gradient is about 0 its
    # rounding moves a texel by up to lr: compare the height to that, the rest tightly
    for name, v in on.params().items():
        tol = 0.2 * opt.lr if name == "height" else 1e-3 if name == "normal" else 1e-4
        torch.testing.assert_close(v, off.params()[name], rtol=1e-4, atol=tol)
    printed = (tmp_path / "on" / "plan.json").read_text()
    assert all(k in printed for k in ("lit_entries", "shadows", "mipmaps", "compile"))


def test_lobe_delay_steps_caps_the_hold(datasets, tmp_path):
    """``fit.optim.lobe_delay_steps`` ends the lobe's hold (and runs the search) at that
    step where ``lobe_delay`` would come later; 0 leaves the fraction alone."""
    ds = read_dataset(datasets["plain"])
    capped = Fitter(ds, fit_config(6, optim=OptimConfig(lobe_delay=0.9, lobe_delay_steps=2)),
                    tmp_path / "capped")
    assert capped.run(progress=False)["lobe_search_step"] == 2
    plain = Fitter(ds, fit_config(6, optim=OptimConfig(lobe_delay=0.9)), tmp_path / "plain")
    assert plain.run(progress=False)["lobe_search_step"] == 5  # progress 5/5 >= 0.9


@pytest.mark.parametrize("info", [{"noise_rms": 2e-4}, {"noise_rms": 5e-2}, {"spp": 4},
                                  "not json", None])
def test_the_loss_scale_reads_the_datasets_noise(datasets, tmp_path, info):
    """``render_info.json``'s ``noise_rms`` sets ``c`` to 120 noise levels within
    [0.1, 4] x the train images' level (their covered radiance's mean, clipped at its
    99th percentile); without it (missing, no key, malformed) ``c`` is
    ``fit.loss.relative_scale`` levels; the plan and the metrics say which, and the
    step's loss uses it."""
    import shutil

    from invrender.io import read_exr

    root = tmp_path / "ds"
    shutil.copytree(datasets["plain"], root)
    (root / "render_info.json").unlink(missing_ok=True)
    if info is not None:
        (root / "render_info.json").write_text(info if isinstance(info, str) else
                                               json.dumps(info))
    ds = read_dataset(root)
    noise = info.get("noise_rms") if isinstance(info, dict) else None
    assert ds.noise_rms == noise
    f = Fitter(ds, fit_config(2), tmp_path / "f")
    lit = [read_exr(ds.frames[i].image_path) for i in ds.split["train"]]
    lit = np.concatenate([im[im.max(-1) > 0].reshape(-1) for im in lit])
    level = f.radiance_level  # the covered pixels' clipped mean: about that of the lit ones
    assert level == pytest.approx(float(np.minimum(lit, np.quantile(lit, 0.99)).mean()),
                                  rel=0.1)
    assert 0.1 * level < 120 * 2e-4 < 4 * level < 120 * 5e-2  # the noise binds, then 4
    want = {None: level, 2e-4: 120 * 2e-4, 5e-2: 4 * level}[noise]
    assert f.loss_scale == pytest.approx(want)
    m = f.run(progress=False)
    assert m["loss_scale"] == pytest.approx(want) and m["radiance_level"] == level
    assert f._loss_terms(f._batch_now())[0].scale == pytest.approx(want)
    plan = {e["name"]: e for e in json.loads((tmp_path / "f" / "plan.json").read_text())["plan"]}
    entry = plan["loss_scale_from_noise"]
    assert entry["used"] == (noise is not None) and "images' level" in entry["why"]
    assert ("noise RMS" in entry["why"]) and (("within" in entry["why"]) == entry["used"])
    g = Fitter(ds, fit_config(0, loss=replace(FitConfig().loss, noise_multiple=0.0)),
               tmp_path / "g")
    assert g.loss_scale == pytest.approx(level)
