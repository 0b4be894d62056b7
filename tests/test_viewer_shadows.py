"""Shadow maps in the viewer (:mod:`invrender.viewer.shadows`, ``shaders/shadows.glsl``)
against the PyTorch renderer's shadow rays (:func:`invrender.render.image.render` with
``RenderSettings(shadows="on")``) on a torus that shadows its own inner side: point,
directional and area lights, a mix of them, the ``"auto"`` rule on meshes that cannot
shadow themselves, every GL model, and the frame time with and without shadows."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from invrender.export.package import Package, export_package, load_package
from invrender.io import read_json
from invrender.render.image import render as torch_render
from invrender.render.visibility import can_self_shadow
from invrender.scene.camera import Camera, look_at
from invrender.scene.lights import (
    AmbientLight,
    DirectionalLight,
    DiskLight,
    Light,
    PointLight,
    RectangleLight,
    SphereLight,
)
from invrender.scene.mesh import Mesh, make_quad
from invrender.shading.models import Material
from invrender.shading.settings import RenderSettings, TextureFilter
from invrender.viewer import Viewer, view_package, viewer_models
from tests.gl_utils import psnr_peak
from tests.meshes import grid_mesh, sphere_point
from tests.test_viewer import bumpy_maps, torch_maps, uv_sphere
from tests.test_viewer_models import model_maps

SIZE = 96
EYE = (0.0, 1.3, 1.6)
#: In front of the torus and low: the near side of the ring shadows the inner side of
#: the far one, which the camera sees from above.
LIGHT_AT = (0.3, 0.3, 1.5)
POINT = [PointLight(LIGHT_AT, [8.0, 8.0, 8.0])]
DIRECTIONAL = [DirectionalLight([-0.2, -0.35, -1.0], [2.5, 2.5, 2.5])]
AREA: dict[str, list[Light]] = {
    # one-sided emitters facing the torus (-z)
    "rectangle": [RectangleLight(LIGHT_AT, [0.0, 0.15, 0.0], [0.15, 0.0, 0.0],
                                 [80.0, 80.0, 80.0])],
    "disk": [DiskLight(LIGHT_AT, [-0.2, -0.2, -1.0], 0.15, [80.0, 80.0, 80.0])],
    "sphere": [SphereLight(LIGHT_AT, 0.12, [50.0, 50.0, 50.0])],
}
MIXED: list[Light] = [PointLight(LIGHT_AT, [4.0, 4.0, 4.0]),
                      DirectionalLight([0.3, -0.4, -1.0], [1.0, 1.0, 1.0]),
                      RectangleLight([-0.5, 0.4, 1.2], [0.0, 0.1, 0.0], [0.1, 0.0, 0.0],
                                     [60.0, 60.0, 60.0]),
                      AmbientLight([0.05, 0.05, 0.05])]

# Viewer "normal" screenshot (1024² shadow maps) vs the torch render with shadow rays,
# 96² at 2×2 supersampling, 16 samples per area light, bilinear lookups, PSNR of the RGB
# channels with the reference's peak as the signal (unclipped; the alpha channel is left
# out: one of the 36 864 coverage samples is a rasterisation tie at the torus's inner
# silhouette), measured on Mesa llvmpipe (LLVM 15), lambert_ggx with a bumpy normal map:
#   point light 75.0 dB (the viewer without shadows: 44.4 dB), directional 68.5 dB
#   (40.2), rectangle 61.0 (42.6), disk 62.9 (43.2), sphere 65.5 (43.7), mixed lights
#   with an environment 66.9 dB (44.4). With shadows off on both sides the two agree
#   to 103-134 dB on the same views.
# What is left is shadow-map aliasing where the shadow's edge crosses the surface: a
# texel of the map spans ~2e-3 rad, the PCF disk blurs the torch side's hard edge over
# about two texels (more where the light grazes the receiver), and each edge pixel
# costs up to a few % of the peak. The error falls with each doubling of the map: the
# point light scores 68.3 / 72.4 / 75.0 / 78.7 dB at 256 / 512 / 1024 / 2048 px
# (checked below). Shadow acne (no slope-scaled bias) measured ~65 dB, under the floor.
# The area lights score lower: one PCSS visibility per light (blockers at one mean
# distance, the map rendered from the light's centre) against 16 hard shadows per light
# on the torch side, which is itself 61.7-68.3 dB away from a 256-sample render. The
# floors leave ~6 dB for drivers that rasterise edges differently.
PSNR_POINT_DB = 68.0
PSNR_DIRECTIONAL_DB = 62.0
PSNR_AREA_DB = {"rectangle": 55.0, "disk": 56.0, "sphere": 59.0}
PSNR_MIXED_DB = 60.0
GAIN_DB = 10.0  # shadows must beat no shadows by at least this much


def torus_mesh(major: float = 0.6, minor: float = 0.25, nu: int = 64, nv: int = 32) -> Mesh:
    """A torus about the ``y`` axis from a (nu × nv)-quad parameter grid (seams
    duplicated): ``u`` around the ring, ``v`` around the tube, analytic normals."""
    u, v = np.meshgrid(np.linspace(0.0, 1.0, nu + 1), np.linspace(0.0, 1.0, nv + 1),
                       indexing="xy")
    phi, theta = 2 * math.pi * u, 2 * math.pi * v
    normal = np.stack([np.cos(theta) * np.cos(phi), np.sin(theta),
                       np.cos(theta) * np.sin(phi)], -1).reshape(-1, 3)
    ring = np.stack([major * np.cos(phi), np.zeros_like(phi), major * np.sin(phi)], -1)
    pos = ring.reshape(-1, 3) + minor * normal
    faces = []
    for i in range(nv):
        for j in range(nu):
            a = i * (nu + 1) + j
            faces += [[a, a + 1, a + nu + 2], [a, a + nu + 2, a + nu + 1]]
    f = np.asarray(faces)
    cross = np.cross(pos[f[:, 1]] - pos[f[:, 0]], pos[f[:, 2]] - pos[f[:, 0]])
    if np.mean(np.sum(cross * normal[f[:, 0]], -1)) < 0:  # counter-clockwise outside
        f = f[:, [0, 2, 1]]
    return Mesh.from_arrays(pos, f, np.stack([u, v], -1).reshape(-1, 2), normals=normal)


def camera(size: int = SIZE) -> Camera:
    return Camera.from_fov(look_at(EYE), size, size, 45.0)


def settings(shadows: str = "on", supersample: int = 2, samples: int = 16) -> RenderSettings:
    # the viewer shades every area-light sample at every fragment: so does the torch side
    return RenderSettings(supersample=supersample, light_samples=samples,
                          ambient_samples=samples, shadows=shadows,
                          texture=TextureFilter(mip="none"), interleaved_lights=False)


def export(tmp: Path, mesh: Mesh, name: str, model: str = "lambert_ggx") -> Package:
    if model == "lambert_ggx":
        maps, constants = bumpy_maps(32).as_dict(), {"k_s": 0.3}
    else:
        maps, constants = model_maps(model, 16), {}
    export_package(tmp / name, mesh, maps, Material(model, constants), 0.1)
    return load_package(tmp / name)


@pytest.fixture(scope="module")
def torus(tmp_path_factory) -> Package:
    return export(tmp_path_factory.mktemp("shadows"), torus_mesh(), "torus")


def viewer_image(ctx, pkg: Package, lights, st: RenderSettings, size: int = SIZE,
                 shadow_map_size: int | None = None) -> tuple[np.ndarray, dict]:
    with Viewer(pkg, size, size, st, ctx=ctx, max_lights=max(8, len(lights))) as viewer:
        if shadow_map_size is not None:
            viewer.shadow_map_size = shadow_map_size
        img = viewer.render_rgba(camera(size), lights, "normal")
        assert np.isfinite(img).all(), "NaN or Inf pixels"
        return img, dict(viewer.last_info)


def torch_image(pkg: Package, lights, st: RenderSettings, size: int = SIZE) -> np.ndarray:
    with torch.no_grad():
        img = torch_render(pkg.mesh, camera(size), lights, pkg.material, torch_maps(pkg),
                           st).numpy()
    assert np.isfinite(img).all()
    return img


def psnr_rgb(got: np.ndarray, want: np.ndarray) -> float:
    return psnr_peak(got[..., :3], want[..., :3])


def shadow_gain(ctx, pkg: Package, lights, label: str) -> tuple[float, float, dict]:
    """``(PSNR with shadows, PSNR without, viewer info)`` against the torch render with
    shadow rays; checks that the torch side's shadows are a visible part of the picture."""
    want = torch_image(pkg, lights, settings("on"))
    unshadowed = torch_image(pkg, lights, settings("off"))
    darker = want[..., :3].sum(-1) < 0.5 * unshadowed[..., :3].sum(-1)
    assert darker.mean() > 0.02, f"{label}: the torch side shows no shadow on this view"
    got, info = viewer_image(ctx, pkg, lights, settings("on"))
    flat, _ = viewer_image(ctx, pkg, lights, settings("off"))
    on, off = psnr_rgb(got, want), psnr_rgb(flat, want)
    print(f"{label}: viewer vs torch with shadow rays {on:.2f} dB (viewer without shadows "
          f"{off:.2f} dB; frame {info['frame_ms']:.1f} ms, shadow pass "
          f"{info['shadow_ms']:.1f} ms)")
    return on, off, info


# --------------------------------------------------------------------------- against torch


@pytest.mark.gl
def test_point_light_shadow_of_the_torus_matches_torch(gl_ctx, torus):
    assert can_self_shadow(torus.mesh)
    on, off, info = shadow_gain(gl_ctx, torus, POINT, "point")
    assert info["shadows"] == "shadow maps (1024 px)" and info["shadow_maps"] == 1
    assert on >= PSNR_POINT_DB
    assert on >= off + GAIN_DB


@pytest.mark.gl
def test_point_light_error_is_aliasing_that_shrinks_with_the_map(gl_ctx, torus):
    """The justification of the floor: the residual is the shadow edge's aliasing, so a
    finer map is closer (measured 68.3 dB at 256 px, 78.7 dB at 2048 px)."""
    want = torch_image(torus, POINT, settings("on"))
    scores = {}
    for size in (256, 2048):
        got, info = viewer_image(gl_ctx, torus, POINT, settings("on"), shadow_map_size=size)
        assert info["shadows"] == f"shadow maps ({size} px)"
        scores[size] = psnr_rgb(got, want)
    print(f"point light, shadow map 256 px: {scores[256]:.2f} dB, 2048 px: "
          f"{scores[2048]:.2f} dB")
    assert scores[2048] >= scores[256] + 4.0


@pytest.mark.gl
def test_directional_light_shadow_matches_torch(gl_ctx, torus):
    on, off, info = shadow_gain(gl_ctx, torus, DIRECTIONAL, "directional")
    assert info["shadow_maps"] == 1
    assert on >= PSNR_DIRECTIONAL_DB
    assert on >= off + GAIN_DB


@pytest.mark.gl
@pytest.mark.parametrize("kind", sorted(AREA))
def test_area_light_shadow_is_soft_and_matches_torch(gl_ctx, torus, kind):
    on, off, _ = shadow_gain(gl_ctx, torus, AREA[kind], kind)
    assert on >= PSNR_AREA_DB[kind]
    assert on >= off + GAIN_DB
    # softer than a point light at the emitter's centre: more pixels in a penumbra
    lit = {}
    for label, lights in (("area", AREA[kind]), ("point", POINT)):
        shadowed, _ = viewer_image(gl_ctx, torus, lights, settings("on"))
        bare, _ = viewer_image(gl_ctx, torus, lights, settings("off"))
        s, b = shadowed[..., :3].sum(-1), bare[..., :3].sum(-1)
        ratio = s[b > 1e-2 * b.max()] / b[b > 1e-2 * b.max()]
        lit[label] = float(((ratio > 0.1) & (ratio < 0.9)).mean())
    print(f"{kind}: share of lit pixels in a penumbra {lit['area']:.3f} "
          f"(point light {lit['point']:.3f})")
    assert lit["area"] > 2.0 * lit["point"]


@pytest.mark.gl
def test_mixed_lights_each_with_its_map(gl_ctx, torus):
    """A point (6 layers), a directional (1) and a rectangle light (6) in one frame; the
    ambient one has no map (the torch side occludes it, the viewer does not)."""
    on, off, info = shadow_gain(gl_ctx, torus, MIXED, "mixed")
    assert info["shadow_maps"] == 3
    assert on >= PSNR_MIXED_DB
    assert on >= off + GAIN_DB


# --------------------------------------------------------------------------- when and what


@pytest.mark.gl
def test_ambient_light_is_not_occluded_in_the_viewer(gl_ctx, torus):
    ambient = [AmbientLight([0.4, 0.4, 0.4])]
    got, info = viewer_image(gl_ctx, torus, ambient, settings("on", samples=64))
    bare, _ = viewer_image(gl_ctx, torus, ambient, settings("off", samples=64))
    assert info["shadow_maps"] == 0 and info["shadows"] == "shadow maps (1024 px)"
    np.testing.assert_allclose(got, bare, rtol=0, atol=1e-6)


def test_zero_area_pole_faces_do_not_make_a_sphere_shadow_itself():
    """A UV sphere whose pole quads keep both pole corners (zero-area faces, as many
    exporters write them) is still convex: their rounding-noise normals bound no plane.
    A dent makes it non-convex."""
    mesh = grid_mesh(sphere_point, 32, 16)
    p, f = mesh.positions.double(), mesh.faces.long()
    area = torch.linalg.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]], dim=-1)
    assert int((area.norm(dim=-1) < 1e-12).sum()) == 2 * 32  # one per pole quad
    assert not can_self_shadow(mesh)
    dented = mesh.positions.clone()
    dented[8 * 33 + 10] *= 0.8  # a vertex on the equator pushed inward
    assert can_self_shadow(Mesh.from_arrays(dented, mesh.faces, mesh.uvs))


@pytest.mark.gl
@pytest.mark.parametrize("mesh", ["quad", "sphere"])
def test_auto_draws_no_shadow_pass_where_the_mesh_cannot_shadow_itself(gl_ctx, tmp_path,
                                                                       mesh):
    pkg = export(tmp_path, make_quad(2.0) if mesh == "quad" else uv_sphere(), mesh)
    assert not can_self_shadow(pkg.mesh)
    cam = Camera.from_fov(look_at((0.6, 2.2, 1.8)), 32, 32, 50.0)
    with Viewer(pkg, 32, 32, settings("auto", 1), ctx=gl_ctx) as viewer:
        assert not viewer.shadows_enabled and viewer.shadow_description == "off"
        viewer.render(cam, POINT + DIRECTIONAL)
        assert viewer.last_info["shadow_maps"] == 0 and viewer.last_info["shadows"] == "off"
    out = view_package(tmp_path / mesh, cam, POINT, tmp_path / f"view_{mesh}",
                       techniques=("normal",), settings=settings("auto", 1),
                       timing_frames=1)
    info = read_json(out["info"])
    assert info["shadows"] == "off" and info["shadow_mode"] == "auto"


@pytest.mark.gl
def test_view_json_records_the_shadow_maps(gl_ctx, tmp_path, torus):
    assert torus.path is not None
    for mode, expected in (("auto", "shadow maps (1024 px)"), ("on", "shadow maps (1024 px)"),
                           ("off", "off")):
        out = view_package(torus.path, camera(32), POINT, tmp_path / mode,
                           techniques=("normal",), settings=settings(mode, 1),
                           timing_frames=1)
        info = read_json(out["info"])
        assert info["shadows"] == expected and info["shadow_mode"] == mode
        timing = info["techniques"]["normal"]
        assert timing["frame_ms"] >= timing["shadow_ms"] >= 0.0
        assert (timing["shadow_ms"] > 0.0) == (expected != "off")


@pytest.mark.gl
def test_settings_may_switch_shadows_between_frames(gl_ctx, torus):
    cam = camera(48)
    with Viewer(torus, 48, 48, settings("on"), ctx=gl_ctx) as viewer:
        shadowed = viewer.render(cam, POINT)
        viewer.settings = dataclasses.replace(viewer.settings, shadows="off")
        bare = viewer.render(cam, POINT)
        assert viewer.last_info["shadow_maps"] == 0
        viewer.settings = dataclasses.replace(viewer.settings, shadows="on")
        again = viewer.render(cam, POINT)
    fresh, _ = viewer_image(gl_ctx, torus, POINT, settings("off"), size=48)
    np.testing.assert_allclose(bare, fresh[..., :3], rtol=0, atol=1e-6)
    np.testing.assert_allclose(again, shadowed, rtol=0, atol=1e-6)
    assert shadowed.sum() < 0.97 * bare.sum()


@pytest.mark.gl
@pytest.mark.parametrize("model", viewer_models())
def test_every_gl_model_compiles_and_shadows(gl_ctx, tmp_path, model):
    pkg = export(tmp_path, torus_mesh(nu=32, nv=16), model, model)
    cam = camera(32)
    lights = POINT + DIRECTIONAL + AREA["rectangle"]
    images = {}
    for mode in ("on", "off"):
        with Viewer(pkg, 32, 32, settings(mode, 1, 4), ctx=gl_ctx) as viewer:
            for tech in ("none", "normal", "parallax"):
                images[mode, tech] = viewer.render(cam, lights, tech)
                assert np.isfinite(images[mode, tech]).all(), (model, mode, tech)
            assert viewer.last_info["shadow_maps"] == (3 if mode == "on" else 0)
    assert images["on", "normal"].sum() < 0.97 * images["off", "normal"].sum(), model


def test_shadow_map_size_is_checked(tmp_path):
    pkg = export(tmp_path, make_quad(2.0), "quad")
    with Viewer(pkg, 8, 8) as viewer, pytest.raises(ValueError, match="shadow_map_size"):
        viewer.shadow_map_size = 0


# --------------------------------------------------------------------------- frame time


@pytest.mark.gl
def test_frame_time_with_and_without_shadows(gl_ctx, torus):
    """The shadow pass is part of the frame time (llvmpipe, 512², no supersampling,
    measured 54 ms without shadows, 99 ms with: 13 ms for the 6-face 1024² cube map,
    the rest the 16 PCF taps per fragment; timings of other devices differ)."""
    cam = camera(512)
    rows = {}
    for mode in ("off", "on"):
        with Viewer(torus, 512, 512, settings(mode, 1), ctx=gl_ctx) as viewer:
            rows[mode] = viewer.time_frames(cam, POINT, "normal", frames=2)
            rows[mode]["device"] = viewer.device
    for mode, t in rows.items():
        print(f"torus 512², point light, shadows {mode}: {t['frame_ms']:.1f} ms per frame "
              f"(shadow pass {t['shadow_ms']:.1f} ms) on {t['device']}")
    assert rows["off"]["shadow_ms"] == 0.0 < rows["on"]["shadow_ms"] <= rows["on"]["draw_ms"]
