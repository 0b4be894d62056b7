"""Every registered shading model in the viewer: the GLSL generated from its ModelSpec,
and a screenshot against the PyTorch renderer (:func:`invrender.shading.render.render`)
of the same package, camera and lights."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from invrender.export.package import Package, export_package, load_package
from invrender.scene.lights import PointLight
from invrender.scene.maps import normal_from_height
from invrender.scene.mesh import make_quad
from invrender.shading.models import MODELS
from invrender.shading.render import render as torch_render
from invrender.viewer.runtime import (
    SHADER_MODELS,
    VIEWER_MODELS,
    Viewer,
    assemble_shader,
    get_technique,
    model_glsl,
)
from tests.gl_utils import psnr_peak
from tests.test_viewer import oblique_camera, texel_grid

SIZE = 48
RES = 32
LIGHTS = [PointLight([0.8, 1.5, 0.6], [4.0, 4.0, 4.0]),
          PointLight([-1.0, 1.2, -0.5], [1.5, 2.0, 2.5], kc=0.5, kl=0.3, kq=0.8)]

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
    maps["normal"] = normal_from_height(h, 0.1, (2.0, 2.0))
    return maps


def model_package(tmp_path: Path, model: str, **material) -> Package:
    export_package(tmp_path / model, make_quad(2.0), model_maps(model),
                   {"model": model, **material}, 0.1)
    return load_package(tmp_path / model)


def viewer_image(ctx, pkg: Package) -> np.ndarray:
    with Viewer(pkg, SIZE, SIZE, ctx=ctx, supersample=2) as viewer:
        return viewer.render_rgba(oblique_camera(SIZE), LIGHTS, "normal")


def torch_image(pkg: Package) -> np.ndarray:
    with torch.no_grad():
        return torch_render(pkg.mesh, oblique_camera(SIZE), pkg.model,
                            {**pkg.params, **pkg.constants}, LIGHTS,
                            normal_map=pkg.maps["normal"], supersample=2).numpy()


# --------------------------------------------------------------------------- generated GLSL


def test_every_registered_model_has_a_glsl_version():
    assert set(VIEWER_MODELS) == set(MODELS)
    assert {"phong", "blinn_phong", "phong_normalized", "blinn_phong_normalized", "oren_nayar",
            "cook_torrance_beckmann_smith_schlick", "cook_torrance_ggx_smith_schlick", "ward",
            "principled"} <= set(VIEWER_MODELS)


@pytest.mark.parametrize("model", ["ward", "cook_torrance_ggx_smith_conductor", "principled"])
def test_model_glsl_binds_the_modelspec_by_name(model):
    spec = MODELS[model]
    src = model_glsl(model)
    for p in spec.params:
        kind = "vec3" if p.channels == 3 else "float"
        assert f"uniform sampler2D u_map_{p.name};" in src
        assert f"    {kind} {p.name};" in src
        assert f"p.{p.name} = texture(u_map_{p.name}, uv)" in src
    for c in spec.constants:
        assert f"uniform float u_c_{c};" in src
    call = f"{SHADER_MODELS[model].function}(n, l, v, " + ", ".join(
        [f"p.{p.name}" for p in spec.params] + [f"u_c_{c}" for c in spec.constants]
        + (["p.tangent"] if spec.needs_tangent else []))
    assert call + ");" in src
    assert f"return p.{spec.diffuse_param};" in src
    fs, files = assemble_shader("mesh.frag.glsl", get_technique("normal"),
                                {"MAX_LIGHTS": 2, "ALPHA_MODE": 0, "HAS_LIGHTMAP": 0}, model)
    assert "<model>" in files and SHADER_MODELS[model].shader in files and src.strip() in fs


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
