"""The fit's parallax-aware forward model (:mod:`invrender.fit.relief`): when it is on,
that its cached lookups shade what the direct renderer's twin shades, that gradients
reach the height, and that a fit on a truly displaced dataset uses it and records so."""

from __future__ import annotations

import json
import math

import pytest
import torch

from invrender.config import load_config
from invrender.fit.forward import make_batch, prepare_fixed, render_fixed
from invrender.fit.relief import relief_lookup, relief_plan
from invrender.mapping.height import normal_from_height
from invrender.mapping.metric import affine_metric, texel_metric
from invrender.mapping.techniques import SurfaceMapping
from invrender.pipeline import fit_stage, render_stage
from invrender.render.core import texel_table
from invrender.render.gbuffer import build_gbuffer
from invrender.render.image import render
from invrender.scene.camera import Camera, look_at
from invrender.scene.lights import DirectionalLight
from invrender.scene.mesh import make_quad
from invrender.shading.models import Material
from invrender.shading.settings import ReliefSettings, RenderSettings, TextureFilter
from tests import mitsuba_utils
from tests.test_displaced_render import CONFIG

RES = 32


def test_relief_plan():
    assert relief_plan("auto", "displaced", 0.1)[0] == "relief_shadow"
    assert relief_plan("auto", "normal_map", 0.1)[0] == "off"
    assert relief_plan("pom", "normal_map", 0.1)[0] == "pom"
    assert relief_plan("relief", "displaced", 0.0) == ("off", "the dataset declares no "
                                                       "height scale")
    with pytest.raises(ValueError, match="fit.relief"):
        relief_plan("steep", "displaced", 0.1)


def _quad_maps(scale: float) -> dict[str, torch.Tensor]:
    c = (torch.arange(RES, dtype=torch.float64) + 0.5) / RES
    v, u = torch.meshgrid(c, c, indexing="ij")
    h = (torch.sin(2 * math.pi * 2 * u) * torch.cos(2 * math.pi * v))[..., None]
    h = (h - h.min()) / (h.max() - h.min())  # [0, 1] exactly: the twin's layer
    return {"albedo": torch.stack([0.2 + 0.6 * u, 0.7 - 0.4 * v, 0.3 + 0.3 * u * v], -1),
            "roughness": (0.3 + 0.3 * v)[..., None], "height": h,
            "normal": normal_from_height(h, scale, affine_metric((2.0, 2.0), (RES, RES),
                                                                 dtype=torch.float64))}


@pytest.mark.parametrize("technique", ["pom", "relief_shadow"])
def test_cached_relief_lookups_shade_what_the_twin_shades(technique):
    """A directional light (its direction does not depend on where the hit is lit from):
    the fit's cached path with the parallax-aware lookups gives the direct renderer's
    image of the technique, pixel for pixel, and the height gets gradients."""
    scale = 0.12
    mesh = make_quad(2.0)
    mesh = type(mesh)(*(getattr(mesh, k).double() if getattr(mesh, k).is_floating_point()
                        else getattr(mesh, k) for k in ("positions", "faces", "uvs",
                                                        "normals", "tangents")))
    maps = _quad_maps(scale)
    material = Material("lambert_ggx", {"k_s": 0.3})
    lights = [DirectionalLight([0.9, -0.35, 0.3], [3.0, 3.0, 3.0])]
    cam = Camera.from_fov(look_at((0.3, 0.9, 2.3)), 40, 40, 40.0)
    settings = RenderSettings(supersample=1, shadows="off", texture=TextureFilter(mip="none"),
                              relief=ReliefSettings(min_layers=8, max_layers=24))
    want = render(mesh, cam, lights, material, maps, settings,
                  mapping=SurfaceMapping(technique, scale))
    gb = build_gbuffer(mesh, cam, 1)
    batch = make_batch([gb], [[0]], [[lights]], None)
    fixed = prepare_fixed(batch, (RES, RES), settings)
    lookup = relief_lookup(batch.uv, batch.uv_grad, batch.sample_pixel,
                           texel_metric(mesh, (RES, RES)), scale, technique, settings.relief,
                           settings.texture)
    fixed = type(fixed)(**{**fixed.__dict__, "relief": lookup})
    height = maps["height"].clone().requires_grad_(True)
    got = render_fixed(texel_table({**maps, "height": height}, material.spec), fixed,
                       material, None, height)[:, 0]
    full = gb.coverage[batch.pixel_index] > 0.999
    expected = want.view(-1, 4)[batch.pixel_index, :3]
    assert full.sum() > 300
    torch.testing.assert_close(got[full], expected[full], rtol=1e-6, atol=1e-7)
    (g,) = torch.autograd.grad(got.sum(), height)
    assert torch.isfinite(g).all() and g.abs().sum() > 0


@pytest.mark.mitsuba
def test_fit_on_a_displaced_dataset_uses_the_relief_model(tmp_path, tiny_overrides):
    mitsuba_utils.require_mitsuba()
    cfg = load_config(CONFIG, tiny_overrides + ["render.views=2"])
    data = tmp_path / "data"
    render_stage(cfg, data, log=lambda *_: None)
    m = fit_stage(cfg, data, tmp_path / "fit", resume=False, log=lambda *_: None)
    assert m["relief"] == "relief_shadow" and math.isfinite(m["psnr_train"])
    saved = json.loads((tmp_path / "fit" / "metrics.json").read_text())
    assert saved["relief_reason"] == "the dataset's surface is truly displaced"
    off = load_config(CONFIG, tiny_overrides + ["render.views=2", "fit.relief=off"])
    assert fit_stage(off, data, tmp_path / "off", resume=False,
                     log=lambda *_: None)["relief"] == "off"


def test_shadow_rays_are_traced_once_per_pixel():
    from invrender.fit.relief import _one_per_pixel

    pixel = torch.tensor([3, 3, 0, 7, 0, 3, 7, 9])
    first, of = _one_per_pixel(pixel)
    assert torch.equal(pixel[first][of], pixel)  # each sample maps to a sample of its pixel
    assert len(first) == 4 and all(int(first[of[i]]) <= i for i in range(len(pixel)))
