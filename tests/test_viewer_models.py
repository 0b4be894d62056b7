"""Every registered shading model in the viewer: the GLSL generated from its ModelSpec,
a screenshot against the PyTorch renderer (:func:`invrender.render.image.render`) of
the same package, camera and lights, and a model registered by a test (its GLSL given
as ``ModelSpec.glsl.source``) shown with no change to the viewer."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from invrender.export.package import Package, export_package, load_package
from invrender.mapping.techniques import get_technique
from invrender.render.image import render as torch_render
from invrender.scene.lights import PointLight
from invrender.scene.mesh import make_quad
from invrender.shading.brdf import safe_normalize
from invrender.shading.models import (
    MODELS,
    GlslFunction,
    Material,
    ModelSpec,
    ParamSpec,
    register_model,
)
from invrender.shading.settings import RenderSettings, TextureFilter
from invrender.viewer import Viewer
from invrender.viewer.glsl import VIEWER_MODELS, assemble_shader, model_glsl, viewer_models
from tests.gl_utils import psnr_peak
from tests.test_viewer import oblique_camera, quad_normal, texel_grid, torch_maps

SIZE = 48
RES = 32
LIGHTS = [PointLight([0.8, 1.5, 0.6], [4.0, 4.0, 4.0]),
          PointLight([-1.0, 1.2, -0.5], [1.5, 2.0, 2.5], kc=0.5, kl=0.3, kq=0.8)]
#: Both sides: 2 × 2 supersampling, bilinear lookups (the oblique view is minified in
#: places, where GL's and our mipmapping differ).
SETTINGS = RenderSettings(supersample=2, texture=TextureFilter(mip="none"))

# Viewer "normal" screenshot vs the torch render, 48² at 2×2 supersampling, PSNR with
# the reference's peak as the signal (unclipped, highlights included), measured on
# Mesa llvmpipe (LLVM 15): 117-150 dB over the 40 models — Lambert, Oren-Nayar and
# Phong 141-150 dB, Cook-Torrance GGX/Beckmann 125-146 dB, principled 131 dB, Ward
# 143 dB, normalised Phong/Blinn-Phong 125-126 dB (shininess up to 400), and lowest
# the Gaussian-distribution models at 117-136 dB (their normalisation is a 24-point
# quadrature summed in float32). The threshold leaves a margin for drivers that round
# transcendental functions differently; a wrong term or a parameter bound to the
# wrong map costs far more (the cross-model checks below need a 30 dB drop).
PSNR_DB = 100.0


def model_maps(model: str, res: int = RES) -> dict[str, torch.Tensor]:
    """Smooth maps of every parameter of ``model`` over its demo range (15-80 % of the
    fit range without one), each channel its own pattern; a bumpy height and normal."""
    spec = MODELS[model]
    u, v = texel_grid(res)
    maps: dict[str, torch.Tensor] = {}
    for k, p in enumerate(spec.params):
        lo, hi = p.demo_range or (p.lo + 0.15 * (p.hi - p.lo), p.lo + 0.8 * (p.hi - p.lo))
        chans = []
        for j in range(p.channels):
            w = 0.5 + 0.5 * torch.sin(2 * math.pi * (u * (1 + 0.3 * j + 0.1 * k)
                                                     + v * (0.7 + 0.2 * k)) + j + k)
            chans.append(lo + (hi - lo) * w)
        maps[p.name] = torch.stack(chans, -1)
    h = (0.5 + 0.5 * torch.sin(2 * math.pi * 2 * u) * torch.cos(2 * math.pi * 1.5 * v))[..., None]
    maps["height"] = h
    maps["normal"] = quad_normal(h, 0.1)
    return maps


def model_package(tmp_path: Path, model: str, **constants: float) -> Package:
    export_package(tmp_path / model, make_quad(2.0), model_maps(model),
                   Material(model, constants), 0.1)
    return load_package(tmp_path / model)


def viewer_image(ctx, pkg: Package) -> np.ndarray:
    with Viewer(pkg, SIZE, SIZE, SETTINGS, ctx=ctx) as viewer:
        return viewer.render_rgba(oblique_camera(SIZE), LIGHTS, "normal")


def torch_image(pkg: Package) -> np.ndarray:
    with torch.no_grad():
        return torch_render(pkg.mesh, oblique_camera(SIZE), LIGHTS, pkg.material,
                            torch_maps(pkg), SETTINGS).numpy()


# --------------------------------------------------------------------------- generated GLSL


def test_viewer_models_are_the_models_with_a_glsl_function():
    assert set(VIEWER_MODELS) == {n for n, s in MODELS.items() if s.glsl is not None}
    assert set(VIEWER_MODELS) == set(MODELS)  # every built-in model has one
    assert {"phong", "blinn_phong", "phong_normalized", "blinn_phong_normalized", "oren_nayar",
            "cook_torrance_beckmann_smith_schlick", "cook_torrance_ggx_smith_schlick", "ward",
            "principled"} <= set(VIEWER_MODELS)


@pytest.mark.parametrize("model", ["ward", "cook_torrance_ggx_smith_conductor", "principled",
                                   "lambert_ggx"])
def test_model_glsl_binds_the_modelspec_by_name(model):
    spec = MODELS[model]
    src = model_glsl(model)
    for p in spec.params:
        kind = "vec3" if p.channels == 3 else "float"
        assert f"uniform sampler2D u_map_{p.name};" in src
        assert f"    {kind} {p.name};" in src
        assert f"p.{p.name} = map_texture(u_map_{p.name}, uv)" in src
    for c in spec.constants:
        assert f"uniform float u_c_{c};" in src
    call = f"{spec.glsl.function}(n, l, v, " + ", ".join(
        [f"p.{p.name}" for p in spec.params] + [f"u_c_{c}" for c in spec.constants]
        + (["p.tangent"] if spec.needs_tangent else []))
    assert call + ");" in src
    assert f"return p.{spec.diffuse_param};" in src
    fs, files = assemble_shader("mesh.frag.glsl", get_technique("normal"),
                                {"MAX_LIGHTS": 2, "ALPHA_MODE": 0, "HAS_LIGHTMAP": 0}, model)
    assert "<model>" in files and "<brdf>" in files and spec.glsl.file in files
    assert src.strip() in fs
    assert f" {spec.glsl.function}(" in fs.replace(call, "")  # defined, not only called
    if spec.glsl.source:
        assert spec.glsl.source.strip() in fs


# --------------------------------------------------------------------------- against torch


@pytest.mark.gl
@pytest.mark.parametrize("model", VIEWER_MODELS)
def test_viewer_matches_pytorch_render_for_every_model(gl_ctx, tmp_path, model):
    pkg = model_package(tmp_path, model)
    got = viewer_image(gl_ctx, pkg)
    want = torch_image(pkg)
    assert np.isfinite(got).all() and got.shape == want.shape
    covered = want[..., 3] > 0
    assert covered.mean() > 0.2 and (want[..., :3][covered].sum(-1) > 0).mean() > 0.9
    psnr = psnr_peak(got, want)
    print(f"{model}: viewer vs torch render PSNR {psnr:.2f} dB")
    assert psnr >= PSNR_DB


@pytest.mark.gl
@pytest.mark.parametrize(("a", "b"), [
    ("cook_torrance_beckmann_vcavity_schlick", "cook_torrance_ggx_vcavity_schlick"),
    ("cook_torrance_ggx_vcavity_none", "cook_torrance_ggx_smith_correlated_none"),
    ("cook_torrance_ggx_smith_schlick", "cook_torrance_ggx_smith_conductor"),
    ("phong", "phong_normalized"),
    ("blinn_phong", "phong"),
    ("oren_nayar", "oren_nayar_qualitative"),
])
def test_configurations_are_told_apart(gl_ctx, tmp_path, a, b):
    """The dispatch picks each model's own terms: two models with the same maps render
    differently in the viewer, and each still matches its own torch render."""
    pa, pb = model_package(tmp_path, a), model_package(tmp_path, b)
    ga, gb = viewer_image(gl_ctx, pa), viewer_image(gl_ctx, pb)
    wa = torch_image(pa)
    assert psnr_peak(ga, wa) >= PSNR_DB
    assert psnr_peak(gb, wa) < PSNR_DB - 30


@pytest.mark.gl
def test_constants_reach_the_shader(gl_ctx, tmp_path):
    """A model constant (``k_s``, dielectric ``eta``) is a uniform from the package."""
    name = "cook_torrance_ggx_smith_dielectric"
    pkg = model_package(tmp_path / "a", name, k_s=0.8, eta=2.2)
    default = model_package(tmp_path / "b", name)
    assert pkg.constants == {"k_s": 0.8, "eta": 2.2}
    got = viewer_image(gl_ctx, pkg)
    assert psnr_peak(got, torch_image(pkg)) >= PSNR_DB
    assert psnr_peak(viewer_image(gl_ctx, default), torch_image(pkg)) < PSNR_DB - 30


# --------------------------------------------------------------------------- a new model


TOY = "toy_sheen_test"

#: The toy model's GLSL, defined entirely by its ModelSpec (no shader file).
TOY_GLSL = """
// f = albedo / pi + k * gloss * (1 - n.v)^2 * (n.h)^8 / pi, zero unless n.l, n.v > 0
vec3 brdf_toy(vec3 n, vec3 l, vec3 v, vec3 albedo, float gloss, float k) {
    float cos_l = dot(n, l);
    float cos_v = dot(n, v);
    if (!(cos_l > 0.0 && cos_v > 0.0)) {
        return vec3(0.0);
    }
    float c = max(dot(n, safe_normalize(l + v)), 0.0);
    float c2 = c * c;
    float c4 = c2 * c2;
    float rim = (1.0 - cos_v) * (1.0 - cos_v);
    return albedo / PI + vec3(k * gloss * rim * c4 * c4 / PI);
}
"""


def toy_brdf(n: torch.Tensor, l: torch.Tensor, v: torch.Tensor, albedo: torch.Tensor,
             gloss: torch.Tensor, k: float = 0.5) -> torch.Tensor:
    """The PyTorch twin of :data:`TOY_GLSL`: ``[..., 3]`` from ``n, l, v [..., 3]``,
    ``albedo [..., 3]``, ``gloss [..., 1]``."""
    cos_l = (n * l).sum(-1, keepdim=True)
    cos_v = (n * v).sum(-1, keepdim=True)
    c = (n * safe_normalize(l + v)).sum(-1, keepdim=True).clamp_min(0.0)
    f = albedo / math.pi + k * gloss * (1.0 - cos_v) ** 2 * c ** 8 / math.pi
    return torch.where((cos_l > 0) & (cos_v > 0), f, torch.zeros_like(f))


@pytest.fixture
def toy_model():
    """A model registered for one test (its GLSL only in ``ModelSpec.glsl.source``),
    unregistered afterwards."""
    spec = register_model(ModelSpec(
        TOY, toy_brdf, (ParamSpec("albedo", 3, 0.0, 1.0, 0.5, srgb=True),
                        ParamSpec("gloss", 1, 0.0, 1.0, 0.5, lobe=True)),
        constants={"k": 0.5}, glsl=GlslFunction("brdf_toy", None, TOY_GLSL),
        doc="a test's toy model", diffuse_param="albedo"))
    try:
        yield spec
    finally:
        MODELS.pop(TOY)


@pytest.mark.gl
def test_a_model_registered_later_is_viewable(gl_ctx, tmp_path, toy_model):
    """One ``register_model`` (the PyTorch BRDF and its GLSL source) makes a model
    exportable and viewable, and the viewer matches the torch renderer."""
    import invrender.viewer
    import invrender.viewer.glsl

    assert TOY in viewer_models() and TOY not in VIEWER_MODELS  # imported before it existed
    assert TOY in invrender.viewer.glsl.VIEWER_MODELS and TOY in invrender.viewer.VIEWER_MODELS
    fs, files = assemble_shader("mesh.frag.glsl", get_technique("normal"),
                                {"MAX_LIGHTS": 2, "ALPHA_MODE": 0, "HAS_LIGHTMAP": 0}, TOY)
    assert "<brdf>" in files and "brdf_toy(n, l, v, p.albedo, p.gloss, u_c_k)" in fs
    pkg = model_package(tmp_path, TOY, k=0.8)
    assert pkg.model == TOY and pkg.constants == {"k": 0.8}
    got = viewer_image(gl_ctx, pkg)
    want = torch_image(pkg)
    covered = want[..., 3] > 0
    assert covered.mean() > 0.2 and (want[..., :3][covered].sum(-1) > 0).mean() > 0.9
    psnr = psnr_peak(got, want)
    print(f"{TOY}: viewer vs torch render PSNR {psnr:.2f} dB")
    assert psnr >= 40.0
    # the constant matters: k = 0 is another picture
    plain = model_package(tmp_path / "k0", TOY, k=0.0)
    assert psnr_peak(viewer_image(gl_ctx, plain), want) < psnr - 20


@pytest.mark.gl
@pytest.mark.parametrize("k_s", [0.0, 0.35])
def test_constants_compiled_in_render_as_uniforms(gl_ctx, tmp_path, k_s):
    """The material's constants are compiled into the programs (``const``, so the lobe's
    branch folds away at k_s = 0): no ``u_c_k_s`` uniform left, and the same image as
    the program that reads them as uniforms."""
    assert "const float u_c_k_s = 0.0" in model_glsl("lambert_ggx", {"k_s": 0.0})
    assert "uniform float u_c_k_s;" in model_glsl("lambert_ggx")
    g = torch.Generator().manual_seed(5)
    maps = {"albedo": torch.rand(RES, RES, 3, generator=g),
            "roughness": 0.2 + 0.6 * torch.rand(RES, RES, 1, generator=g),
            "height": torch.rand(RES, RES, 1, generator=g)}
    maps["normal"] = quad_normal(maps["height"], 0.05)
    out = tmp_path / "pkg"
    export_package(out, make_quad(2.0), maps, Material("lambert_ggx", {"k_s": k_s}), 0.05)
    pkg = load_package(out)
    cam = oblique_camera(SIZE)
    images = {}
    for baked in (True, False):
        with Viewer(pkg, SIZE, SIZE, SETTINGS, ctx=gl_ctx) as viewer:
            viewer.bake_constants = baked
            images[baked] = viewer.render(cam, LIGHTS, "pom")
            assert ("u_c_k_s" in viewer.program("pom")) is not baked
    assert images[True].max() > 0
    np.testing.assert_allclose(images[True], images[False], rtol=1e-5, atol=1e-6)
