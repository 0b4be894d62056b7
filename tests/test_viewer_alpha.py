"""Alpha maps (alpha test, premultiplied "over" blending) and light maps in the viewer,
against numpy/torch evaluations at the pixel centres and against the PyTorch renderer
(:func:`invrender.render.image.render`) of the same package, camera, lights and
settings."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from invrender.errors import InvrenderError
from invrender.export.package import Package, export_package, load_package
from invrender.ops.texture import sample
from invrender.render.image import render as torch_render
from invrender.scene.camera import Camera
from invrender.scene.lights import PointLight
from invrender.scene.mesh import Mesh, make_quad
from invrender.shading.models import Material
from invrender.shading.settings import AlphaSettings, RenderSettings, TextureFilter
from invrender.viewer import Viewer
from tests.gl_utils import psnr_peak
from tests.test_viewer import (
    bumpy_maps,
    interior,
    oblique_camera,
    plane_hits,
    texel_grid,
    torch_maps,
)

SIZE = 48
BACKGROUND = (0.2, 0.3, 0.45)
LIGHTS = [PointLight([0.7, 1.4, 0.9], [3.0, 3.0, 3.0]),
          PointLight([-0.9, 1.0, -0.4], [1.0, 1.5, 2.0], kc=0.5, kl=0.3, kq=0.8)]
CUTOFF = 0.5
#: Bilinear lookups on both sides (the oblique view is minified in places, where GL's
#: and our mipmapping differ).
BILINEAR = TextureFilter(mip="none")


def settings(supersample: int, background=(0.0, 0.0, 0.0)) -> RenderSettings:
    return RenderSettings(supersample=supersample, background=background, texture=BILINEAR)

# Measured on Mesa llvmpipe (LLVM 15, float32 textures and framebuffer): viewer vs
# torch render, PSNR with the reference's peak as the signal (unclipped), 48² at 2×2
# supersampling: alpha test 143.8 dB, blend 143.5 dB, two blended layers 135.3 dB,
# light map + blend 142.6 dB (lambert_ggx) and 144.4 dB (principled). The thresholds
# leave 20-40 dB for drivers that round differently (a single alpha-test sample that
# lands on the other side of the cutoff costs most of the alpha-test margin).
PSNR_ALPHA_TEST_DB = 100.0
PSNR_BLEND_DB = 120.0
PSNR_LAYERS_DB = 110.0
PSNR_LIGHTMAP_DB = 120.0


def block_alpha(res: int = 32) -> torch.Tensor:
    """Blocks of 0.1 and 0.9 (8 × 8 texels), so that most pixels are far from the
    cutoff; bilinear filtering makes ramps between them."""
    i = torch.arange(res)
    blocks = ((i[:, None] // 8 + i[None, :] // 8) % 2).float()
    return (0.1 + 0.8 * blocks)[..., None]


def smooth_alpha(res: int = 32) -> torch.Tensor:
    u, v = texel_grid(res)
    return (0.5 + 0.4 * torch.sin(2 * math.pi * u) * torch.cos(2 * math.pi * 1.3 * v))[..., None]


def smooth_lightmap(res: int = 32) -> torch.Tensor:
    u, v = texel_grid(res)
    return torch.stack([0.2 + 1.2 * u, 0.6 + 0.5 * torch.sin(2 * math.pi * v),
                        0.3 + 0.4 * u * v], -1)


def package(tmp_path: Path, name: str = "pkg", model: str = "lambert_ggx",
            maps: dict | None = None, alpha_map: torch.Tensor | None = None,
            lightmap: torch.Tensor | None = None, alpha: AlphaSettings | None = None
            ) -> Package:
    maps = dict(maps if maps is not None else bumpy_maps(32).as_dict())
    if alpha_map is not None:
        maps["alpha"] = alpha_map
    if lightmap is not None:
        maps["lightmap"] = lightmap
    material = Material(model, {"k_s": 0.3} if model == "lambert_ggx" else {})
    export_package(tmp_path / name, make_quad(2.0), maps, material, 0.1, alpha=alpha)
    return load_package(tmp_path / name)


def torch_reference(pkg: Package, cam: Camera, lights, render_settings: RenderSettings,
                    alpha: AlphaSettings | None = None) -> np.ndarray:
    """The PyTorch renderer of the package (its alpha and light maps included): per
    sample shading with the normal map."""
    with torch.no_grad():
        out = torch_render(pkg.mesh, cam, lights, pkg.material, torch_maps(pkg),
                           render_settings, alpha=alpha)
    return out.numpy()


def alpha_at_pixels(pkg: Package, cam: Camera) -> np.ndarray:
    """The alpha map sampled (bilinear, clamp) where each pixel centre's ray hits the quad."""
    _, uv = plane_hits(cam)
    return sample(pkg.alpha.double(), torch.from_numpy(uv), filter="linear",
                  wrap="clamp")[..., 0].numpy()


# --------------------------------------------------------------------------- alpha test


@pytest.mark.gl
def test_alpha_test_discards_texels_below_the_cutoff(gl_ctx, tmp_path):
    pkg = package(tmp_path, alpha_map=block_alpha(), alpha=AlphaSettings("test", CUTOFF))
    assert pkg.alpha_mode == "test" and pkg.alpha_cutoff == CUTOFF
    assert pkg.alpha_settings == AlphaSettings("test", CUTOFF)
    cam = oblique_camera(SIZE, eye=(0.5, 1.9, 1.7))
    with Viewer(pkg, SIZE, SIZE, settings(1, BACKGROUND), ctx=gl_ctx) as viewer:
        assert viewer.alpha.mode == "test"  # on by default: the package has an alpha map
        tested = viewer.render_rgba(cam, LIGHTS, "normal")
    with Viewer(pkg, SIZE, SIZE, settings(1, BACKGROUND), AlphaSettings("opaque"),
                ctx=gl_ctx) as viewer:
        opaque = viewer.render_rgba(cam, LIGHTS, "normal")
    alpha = alpha_at_pixels(pkg, cam)
    inside = interior(opaque[..., 3])
    clear = inside & (np.abs(alpha - CUTOFF) > 0.05)  # away from the cutoff crossing
    gone, kept = clear & (alpha < CUTOFF), clear & (alpha >= CUTOFF)
    assert gone.sum() > 200 and kept.sum() > 200
    # discarded: the background shows and alpha is 0
    np.testing.assert_array_equal(tested[gone][:, :3], np.broadcast_to(
        np.float32(BACKGROUND), (int(gone.sum()), 3)))
    assert (tested[gone][:, 3] == 0).all()
    # kept: exactly the opaque fragment, alpha 1
    np.testing.assert_array_equal(tested[kept], opaque[kept])
    assert (tested[kept][:, 3] == 1).all()


@pytest.mark.gl
def test_alpha_test_matches_pytorch_render(gl_ctx, tmp_path):
    pkg = package(tmp_path, alpha_map=block_alpha(), alpha=AlphaSettings("test", CUTOFF))
    cam = oblique_camera(SIZE)
    with Viewer(pkg, SIZE, SIZE, settings(2, BACKGROUND), ctx=gl_ctx) as viewer:
        got = viewer.render_rgba(cam, LIGHTS, "normal")
    want = torch_reference(pkg, cam, LIGHTS, settings(2, BACKGROUND), pkg.alpha_settings)
    psnr = psnr_peak(got, want)
    print(f"alpha test: viewer vs torch render PSNR {psnr:.2f} dB")
    assert psnr >= PSNR_ALPHA_TEST_DB


# --------------------------------------------------------------------------- blending


@pytest.mark.gl
def test_alpha_blend_composites_over_the_background(gl_ctx, tmp_path):
    pkg = package(tmp_path, alpha_map=smooth_alpha(), alpha=AlphaSettings("blend"))
    cam = oblique_camera(SIZE, eye=(0.5, 1.9, 1.7))
    with Viewer(pkg, SIZE, SIZE, settings(1, BACKGROUND), ctx=gl_ctx) as viewer:
        assert viewer.alpha.mode == "blend"
        blended = viewer.render_rgba(cam, LIGHTS, "normal")
    with Viewer(pkg, SIZE, SIZE, settings(1), AlphaSettings("opaque"), ctx=gl_ctx) as viewer:
        opaque = viewer.render_rgba(cam, LIGHTS, "normal")  # over black: L itself
    alpha = alpha_at_pixels(pkg, cam)
    inside = interior(opaque[..., 3])
    assert inside.sum() > 500 and alpha[inside].min() < 0.3 and alpha[inside].max() > 0.7
    # straight alpha "over": a·L + (1 − a)·background, alpha channel a
    want = alpha[..., None] * opaque[..., :3] + (1 - alpha[..., None]) * np.float32(BACKGROUND)
    np.testing.assert_allclose(blended[inside][:, :3], want[inside], rtol=0, atol=2e-5)
    np.testing.assert_allclose(blended[inside][:, 3], alpha[inside], rtol=0, atol=2e-6)
    # outside the mesh: the background, alpha 0
    out = opaque[..., 3] == 0
    assert out.sum() > 50
    np.testing.assert_array_equal(blended[out][:, :3], np.broadcast_to(
        np.float32(BACKGROUND), (int(out.sum()), 3)))


@pytest.mark.gl
def test_alpha_blend_matches_pytorch_render(gl_ctx, tmp_path):
    pkg = package(tmp_path, alpha_map=smooth_alpha())
    assert pkg.alpha_settings == AlphaSettings("blend")  # the default with an alpha map
    cam = oblique_camera(SIZE)
    with Viewer(pkg, SIZE, SIZE, settings(2, BACKGROUND), ctx=gl_ctx) as viewer:
        got = viewer.render_rgba(cam, LIGHTS, "normal")
    want = torch_reference(pkg, cam, LIGHTS, settings(2, BACKGROUND), AlphaSettings("blend"))
    psnr = psnr_peak(got, want)
    print(f"alpha blend: viewer vs torch render PSNR {psnr:.2f} dB")
    assert psnr >= PSNR_BLEND_DB


def two_layer_mesh(near_first: bool) -> Mesh:
    """Two parallel quads (y = 0 and y = 0.3, the upper one smaller), in either order."""
    lo, hi = make_quad(2.0), make_quad(1.2)
    hi_pos = hi.positions.double().numpy() + np.array([0.0, 0.3, 0.0])
    parts = [(hi_pos, hi), (lo.positions.double().numpy(), lo)]
    if not near_first:
        parts.reverse()
    pos, faces, uvs, nrm = [], [], [], []
    base = 0
    for p, m in parts:
        pos.append(p)
        faces.append(m.faces.numpy() + base)
        uvs.append(m.uvs.double().numpy())
        nrm.append(m.normals.double().numpy())
        base += len(p)
    return Mesh.from_arrays(np.concatenate(pos), np.concatenate(faces), np.concatenate(uvs),
                            np.concatenate(nrm))


@pytest.mark.gl
def test_alpha_blend_shows_the_nearest_layer_in_any_draw_order(gl_ctx, tmp_path):
    """The documented caveat: no sorting; the depth pre-pass keeps the nearest surface,
    which blends over the background whatever the triangle order (as the torch
    renderer does), so a layer behind a transparent one does not show through. (The
    torch side traces no shadows here: the viewer draws none.)"""
    maps = bumpy_maps(32).as_dict()
    images = []
    no_shadows = RenderSettings(supersample=2, background=BACKGROUND, shadows="off",
                                texture=BILINEAR)  # one layer shadows the other otherwise
    for near_first in (True, False):
        name = f"layers_{near_first}"
        export_package(tmp_path / name, two_layer_mesh(near_first),
                       {**maps, "alpha": smooth_alpha()}, Material("lambert_ggx", {"k_s": 0.3}),
                       0.1)
        pkg = load_package(tmp_path / name)
        cam = oblique_camera(SIZE, eye=(0.3, 2.0, 1.2))
        with Viewer(pkg, SIZE, SIZE, no_shadows, ctx=gl_ctx) as viewer:
            images.append(viewer.render_rgba(cam, LIGHTS, "none"))
    np.testing.assert_allclose(images[0], images[1], rtol=0, atol=1e-6)
    maps = {**pkg.params, "alpha": pkg.alpha}  # technique "none": no normal map
    with torch.no_grad():
        want = torch_render(pkg.mesh, cam, LIGHTS, pkg.material, maps, no_shadows).numpy()
    psnr = psnr_peak(images[1], want)
    print(f"two layers, blend: viewer vs torch render PSNR {psnr:.2f} dB")
    assert psnr >= PSNR_LAYERS_DB


# --------------------------------------------------------------------------- light maps


@pytest.mark.gl
@pytest.mark.parametrize("model", ["lambert_ggx", "principled"])
def test_light_map_adds_diffuse_times_light_map(gl_ctx, tmp_path, model):
    """``L = direct + ρ_d(uv)·lightmap(uv)``, ρ_d the model's diffuse map (``albedo``;
    ``base_color`` for principled), at every pixel centre."""
    maps = bumpy_maps(32).as_dict()
    if model == "principled":
        maps["base_color"] = maps.pop("albedo")
        maps["metallic"] = torch.full_like(maps["roughness"], 0.3)
    pkg = package(tmp_path, model=model, maps=maps, lightmap=smooth_lightmap())
    diffuse = "base_color" if model == "principled" else "albedo"
    assert pkg.manifest["lightmap"]["multiplies"] == diffuse
    cam = oblique_camera(SIZE, eye=(0.5, 1.9, 1.7))
    with Viewer(pkg, SIZE, SIZE, settings(1), ctx=gl_ctx) as viewer:
        assert viewer.use_lightmap  # on by default: the package has a light map
        lit = viewer.render_rgba(cam, LIGHTS, "normal")
        baked_only = viewer.render_rgba(cam, [], "normal")
    with Viewer(pkg, SIZE, SIZE, settings(1), lightmap=False, ctx=gl_ctx) as viewer:
        direct = viewer.render_rgba(cam, LIGHTS, "normal")
    _, uv = plane_hits(cam)
    uv = torch.from_numpy(uv)
    rho = sample(pkg.maps[diffuse].double(), uv, filter="linear", wrap="clamp")
    lm = sample(pkg.lightmap.double(), uv, filter="linear", wrap="clamp")
    want = (rho * lm).numpy()
    inside = interior(lit[..., 3])
    assert inside.sum() > 500 and want[inside].min() > 0.01
    np.testing.assert_allclose(baked_only[inside][:, :3], want[inside], rtol=2e-5, atol=1e-6)
    np.testing.assert_allclose(lit[inside][:, :3] - direct[inside][:, :3], want[inside],
                               rtol=1e-4, atol=1e-5)


@pytest.mark.gl
@pytest.mark.parametrize("model", ["lambert_ggx", "principled"])
def test_light_map_matches_pytorch_render(gl_ctx, tmp_path, model):
    maps = bumpy_maps(32).as_dict()
    if model == "principled":
        maps["base_color"] = maps.pop("albedo")
        maps["metallic"] = torch.full_like(maps["roughness"], 0.3)
    pkg = package(tmp_path, model=model, maps=maps, lightmap=smooth_lightmap(),
                  alpha_map=smooth_alpha())
    cam = oblique_camera(SIZE)
    with Viewer(pkg, SIZE, SIZE, settings(2, BACKGROUND), ctx=gl_ctx) as viewer:
        got = viewer.render_rgba(cam, LIGHTS, "normal")
    want = torch_reference(pkg, cam, LIGHTS, settings(2, BACKGROUND))
    psnr = psnr_peak(got, want)
    print(f"light map + blend ({model}): viewer vs torch render PSNR {psnr:.2f} dB")
    assert psnr >= PSNR_LIGHTMAP_DB


# --------------------------------------------------------------------------- settings


@pytest.mark.gl
def test_alpha_and_light_map_settings_errors(gl_ctx, tmp_path):
    plain = package(tmp_path, "plain")
    assert plain.alpha_mode == "opaque" and plain.lightmap is None
    with pytest.raises(InvrenderError, match="alpha map") as e:
        Viewer(plain, 8, 8, alpha=AlphaSettings("blend"), ctx=gl_ctx)
    assert "\n" not in str(e.value)
    with pytest.raises(InvrenderError, match="light map"):
        Viewer(plain, 8, 8, lightmap=True, ctx=gl_ctx)
    with pytest.raises(InvrenderError, match="AlphaSettings.mode must be one of"):
        AlphaSettings("premultiplied")
    with pytest.raises(TypeError, match="AlphaSettings"):
        Viewer(plain, 8, 8, alpha="blend", ctx=gl_ctx)
    # the cutoff is a viewer setting too: cutoff 0 keeps everything
    pkg = package(tmp_path, "cut", alpha_map=block_alpha(), alpha=AlphaSettings("test"))
    cam = oblique_camera(32)
    with Viewer(pkg, 32, 32, alpha=AlphaSettings("test", 0.0), ctx=gl_ctx) as keep_all, \
            Viewer(pkg, 32, 32, alpha=AlphaSettings("opaque"), ctx=gl_ctx) as opaque:
        np.testing.assert_array_equal(keep_all.render_rgba(cam, LIGHTS, "normal"),
                                      opaque.render_rgba(cam, LIGHTS, "normal"))
