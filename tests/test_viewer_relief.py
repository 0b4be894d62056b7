"""The viewer's height-field techniques (steep parallax, POM, relief mapping, its soft
self-shadow, displacement by tessellation or CPU subdivision) against their PyTorch
twins (:func:`invrender.render.image.render` with a
:class:`~invrender.mapping.techniques.SurfaceMapping`), on a bumpy quad seen at 65°
from the normal under a high and a grazing point light; that the techniques differ;
the fallback to normal mapping without relief; finite output at extreme inputs."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from invrender.errors import InvrenderError
from invrender.export import Package, export_package, load_package
from invrender.io import read_json
from invrender.mapping.displace import subdivide
from invrender.mapping.techniques import TECHNIQUES, SurfaceMapping
from invrender.render.image import render as torch_render
from invrender.scene.camera import Camera, look_at
from invrender.scene.lights import AmbientLight, PointLight
from invrender.scene.maps import MaterialMaps
from invrender.scene.mesh import make_quad
from invrender.shading.models import Material
from invrender.shading.settings import ReliefSettings, RenderSettings, TextureFilter
from invrender.viewer import Viewer, view_package
from invrender.viewer.displacement import (
    MAX_TESS_LEVEL,
    TESSELLATED_PER_DRAW,
    Geometry,
    can_tessellate,
    has_relief,
    presubdivision_levels,
    tessellation_draws,
)
from invrender.viewer.glsl import shader_source
from tests.gl_utils import psnr_peak
from tests.test_viewer import quad_normal, texel_grid, torch_maps

SIZE = 64
SCALE = 0.2
RES = 64
#: one light high above, one grazing (about 8° above the quad) for the self-shadow
LIGHTS = [PointLight([0.5, 2.5, 1.5], [4.0, 4.0, 4.0]),
          PointLight([-3.0, 0.45, -0.3], [14.0, 12.0, 10.0])]
#: Few layers, so that steep parallax's steps show; no mipmaps (GL's prefilter is its
#: own); no shadow maps (the twin would trace rays against the displaced mesh)
SETTINGS = RenderSettings(supersample=2, texture=TextureFilter(mip="none"), shadows="off",
                          relief=ReliefSettings(min_layers=6, max_layers=16))
MARCHED = ("steep", "pom", "relief", "relief_shadow")


def relief_maps(res: int = RES, scale: float = SCALE, height: torch.Tensor | None = None
                ) -> MaterialMaps:
    """An egg-crate height (3 × 2 periods: slopes steep enough to hide and shadow),
    its normals, a striped albedo and a varying roughness."""
    u, v = texel_grid(res)
    if height is None:
        height = (0.5 + 0.5 * torch.sin(2 * math.pi * 3 * u)
                  * torch.cos(2 * math.pi * 2 * v))[..., None]
    albedo = torch.stack([0.3 + 0.5 * u, 0.6 - 0.3 * v, 0.4 + 0.2 * u * v], -1)
    albedo = albedo * (0.75 + 0.25 * torch.cos(2 * math.pi * 8 * u))[..., None]
    rough = (0.3 + 0.4 * (0.5 + 0.5 * torch.cos(2 * math.pi * (u + v))))[..., None]
    return MaterialMaps(albedo, rough, height, quad_normal(height, scale))


def export(root: Path, maps: MaterialMaps, scale: float = SCALE) -> Path:
    export_package(root, make_quad(2.0), maps, Material("lambert_ggx", {"k_s": 0.3}), scale)
    return root


def camera(degrees: float = 65.0, size: int = SIZE, distance: float = 2.4) -> Camera:
    """Looking at the quad from ``degrees`` off its normal (``+y``)."""
    a = math.radians(degrees)
    eye = (0.0, distance * math.cos(a), distance * math.sin(a))
    return Camera.from_fov(look_at(eye, (0.0, 0.0, -0.2)), size, size, 40.0)


def twin(pkg: Package, cam: Camera, technique: str, settings: RenderSettings = SETTINGS,
         bias: float = 0.0) -> np.ndarray:
    maps = {**torch_maps(pkg), "height": pkg.maps["height"]}
    with torch.no_grad():
        return torch_render(pkg.mesh, cam, LIGHTS, pkg.material, maps, settings,
                            mapping=SurfaceMapping(technique, pkg.height_scale, bias)).numpy()


@pytest.fixture(scope="module")
def bumpy(tmp_path_factory) -> Package:
    return load_package(export(tmp_path_factory.mktemp("relief") / "bumpy", relief_maps()))


@pytest.fixture(scope="module")
def drawn(gl_ctx, bumpy) -> dict[str, np.ndarray]:
    """The viewer's image of every technique (and ``"cpu"``: displacement by CPU
    subdivision), with the ``last_info`` of each."""
    out: dict[str, np.ndarray] = {}
    with Viewer(bumpy, SIZE, SIZE, SETTINGS, ctx=gl_ctx) as viewer:
        for tech in TECHNIQUES:
            out[tech] = viewer.render_rgba(camera(), LIGHTS, tech)
            out[tech, "info"] = dict(viewer.last_info)
        viewer.tessellation = False
        out["cpu"] = viewer.render_rgba(camera(), LIGHTS, "displacement")
        out["cpu", "info"] = dict(viewer.last_info)
    return out


# --------------------------------------------------------------------------- twins


@pytest.mark.gl
@pytest.mark.parametrize("technique", list(TECHNIQUES))
def test_every_technique_matches_its_pytorch_twin(bumpy, drawn, technique):
    got = drawn[technique]
    assert drawn[technique, "info"]["drawn"] == technique
    want = twin(bumpy, camera(), technique)
    assert (want[..., 3] > 0).mean() > 0.5
    psnr = psnr_peak(got, want)
    print(f"{technique}: viewer vs PyTorch twin PSNR {psnr:.2f} dB")
    assert psnr >= floor(technique)


def floor(technique: str) -> float:
    """The PSNR a technique must reach against its twin: displacement's triangles are
    cut otherwise by the tessellator (40 dB); the others run the same float32
    arithmetic (llvmpipe agrees to > 120 dB; 60 leaves another GL room for rounding
    that flips a few of the march's decisions, and fails a layer count off by one, a
    missing secant or self-shadow term, or lighting from the base surface)."""
    return 40.0 if TECHNIQUES[technique].displaces else 60.0


@pytest.mark.gl
@pytest.mark.parametrize("technique", ["pom", "relief_shadow", "displacement"])
def test_a_biased_relief_matches_its_twin(gl_ctx, bumpy, technique):
    """``b = s / 2``: the relief straddles the base surface (the march starts above it,
    displacement moves vertices both ways)."""
    with Viewer(bumpy, SIZE, SIZE, SETTINGS, ctx=gl_ctx) as viewer:
        viewer.parallax_bias = 0.5 * SCALE
        got = viewer.render_rgba(camera(), LIGHTS, technique)
        plain = viewer.render_rgba(camera(), LIGHTS, "normal")
    want = twin(bumpy, camera(), technique, bias=0.5 * SCALE)
    psnr = psnr_peak(got, want)
    print(f"{technique}, bias s/2: viewer vs PyTorch twin PSNR {psnr:.2f} dB")
    assert psnr >= floor(technique)
    assert psnr_peak(plain, want) < psnr - 10


@pytest.mark.gl
def test_tessellation_and_cpu_subdivision_agree(gl_ctx, drawn):
    if not can_tessellate(gl_ctx):
        pytest.skip("this OpenGL has no tessellation shaders (< 4.0)")
    assert drawn["displacement", "info"]["displacement"] == "tessellation"
    assert drawn["cpu", "info"]["displacement"] == "cpu subdivision"
    assert drawn["normal", "info"]["displacement"] is None
    psnr = psnr_peak(drawn["displacement"], drawn["cpu"])
    print(f"displacement: tessellation vs CPU subdivision PSNR {psnr:.2f} dB")
    assert psnr >= 40.0


# --------------------------------------------------------------------------- differences


@pytest.mark.gl
def test_the_techniques_differ(drawn):
    def psnr(a: str, b: str) -> float:
        return psnr_peak(drawn[a], drawn[b])

    assert psnr("pom", "normal") < 32.0  # the relief hides and shifts the texture
    assert psnr("parallax", "pom") < 36.0  # one step vs the march
    assert psnr("steep", "pom") < 48.0  # 6-16 layers: steps vs the secant
    assert psnr("displacement", "normal") < 25.0  # a real silhouette
    # the self-shadow only dims (the same hit, each sample times a visibility <= 1),
    # clearly so under the grazing light
    lit, shadowed = drawn["relief"][..., :3], drawn["relief_shadow"][..., :3]
    covered = drawn["relief"][..., 3] > 0
    assert (shadowed <= lit + 1e-6).all()
    assert shadowed.sum() < 0.92 * lit.sum()
    assert ((lit - shadowed).max(-1)[covered] > 0.1 * lit.max()).mean() > 0.05


@pytest.mark.gl
def test_relief_settings_apply_from_the_next_frame(gl_ctx, bumpy):
    cam = camera(size=32)
    settings = dataclasses.replace(SETTINGS, supersample=1)
    coarse = dataclasses.replace(settings, relief=ReliefSettings(min_layers=2, max_layers=2))
    soft = dataclasses.replace(settings, relief=ReliefSettings(shadow_sharpness=1.0))
    with Viewer(bumpy, 32, 32, settings, ctx=gl_ctx) as viewer:
        steep = viewer.render(cam, LIGHTS, "steep")
        shadow = viewer.render(cam, LIGHTS, "relief_shadow")
        viewer.settings = coarse
        assert psnr_peak(viewer.render(cam, LIGHTS, "steep"), steep) < 35.0
        viewer.settings = soft
        assert viewer.render(cam, LIGHTS, "relief_shadow").sum() > 1.02 * shadow.sum()
        viewer.settings = settings
        np.testing.assert_array_equal(viewer.render(cam, LIGHTS, "steep"), steep)


# --------------------------------------------------------------------------- no relief


@pytest.mark.gl
def test_without_relief_height_techniques_draw_normal_mapping(gl_ctx, tmp_path):
    flat = load_package(export(tmp_path / "flat", relief_maps(height=torch.zeros(RES, RES, 1))))
    assert not has_relief(flat)
    cam = camera(size=32)
    with Viewer(flat, 32, 32, SETTINGS, ctx=gl_ctx) as viewer:
        normal = viewer.render(cam, LIGHTS, "normal")
        for tech in TECHNIQUES.values():
            if tech.needs_height:
                np.testing.assert_array_equal(viewer.render(cam, LIGHTS, tech.name), normal)
                assert viewer.last_info["drawn"] == "normal"
                assert viewer.last_info["technique"] == tech.name
    # a constant height 1 does displace (the surface raised by s), unless b = s
    raised = load_package(export(tmp_path / "raised", relief_maps(height=torch.ones(RES, RES, 1))))
    assert has_relief(raised) and not has_relief(raised, bias=SCALE)
    with Viewer(raised, 32, 32, SETTINGS, ctx=gl_ctx) as viewer:
        normal = viewer.render(cam, LIGHTS, "normal")
        assert np.abs(viewer.render(cam, LIGHTS, "relief") - normal).max() > 0.01
        assert viewer.last_info["drawn"] == "relief"
        viewer.parallax_bias = SCALE
        np.testing.assert_array_equal(viewer.render(cam, LIGHTS, "relief"), normal)


@pytest.mark.gl
def test_view_package_records_skips_and_the_displacement_path(gl_ctx, tmp_path):
    flat = export(tmp_path / "flat", relief_maps(16, height=torch.zeros(16, 16, 1)))
    bumpy = export(tmp_path / "bumpy", relief_maps(16))
    techs = ("normal", "relief_shadow", "displacement")
    settings = RenderSettings(supersample=1)
    cam = camera(size=24)
    info = read_json(view_package(flat, cam, LIGHTS, tmp_path / "v_flat", techs, settings,
                                  timing_frames=1)["info"])
    assert set(info["skipped"]) == {"relief_shadow", "displacement"}
    assert "displacement" not in info
    info = read_json(view_package(bumpy, cam, LIGHTS, tmp_path / "v_bumpy", techs, settings,
                                  timing_frames=1)["info"])
    assert "skipped" not in info and set(info["ms_per_frame"]) == set(techs)
    assert info["displacement"] == ("tessellation" if can_tessellate(gl_ctx)
                                    else "cpu subdivision")


# --------------------------------------------------------------------------- extremes


@pytest.mark.gl
def test_extreme_inputs_stay_finite(gl_ctx, tmp_path):
    """A grazing camera (89°), one from below and one close up, a relief half the quad's
    size with a bias, 256 layers and shadow samples, a hard self-shadow, an ambient light
    and shadow maps (every technique's program with the shadow lookups)."""
    deep = load_package(export(tmp_path / "deep", relief_maps(32, scale=1.0), scale=1.0))
    relief = ReliefSettings(min_layers=256, max_layers=256, refine_steps=16,
                            shadow_layers=256, shadow_sharpness=1e6, texels_per_edge=0.5)
    settings = RenderSettings(supersample=1, ambient_samples=4, texture=TextureFilter(),
                              shadows="on", relief=relief)
    lights = [*LIGHTS, PointLight([0.0, 1e-3, -3.0], [5.0, 5.0, 5.0]),
              AmbientLight([0.2, 0.2, 0.2])]
    cams = [camera(89.0, 24, 3.0), camera(-120.0, 24, 3.0), camera(30.0, 24, 0.6)]
    with Viewer(deep, 24, 24, settings, ctx=gl_ctx) as viewer:
        viewer.parallax_bias = 0.3
        viewer.shadow_map_size = 64
        for tech in TECHNIQUES:
            for cam in cams:
                rgba = viewer.render_rgba(cam, lights, tech)
                assert np.isfinite(rgba).all(), (tech, cam.position)
                assert rgba.min() >= 0.0, (tech, cam.position)
            assert rgba[..., 3].max() > 0 and viewer.last_info["shadow_maps"] == 3, tech


# --------------------------------------------------------------------------- structure


def test_the_marching_techniques_share_one_march():
    common = shader_source("relief.glsl")
    for name in ("linear_search", "binary_search", "secant", "relief_visibility"):
        assert f" {name}(" in common
    for tech in MARCHED:
        src = shader_source(TECHNIQUES[tech].shader)
        assert '#include "relief.glsl"' in src and "for (" not in src, tech
    assert TECHNIQUES["relief_shadow"].self_shadow
    assert "RELIEF_SHADOW" in shader_source("lights.glsl")


@pytest.mark.gl
def test_tessellation_draws_every_patch_of_a_fine_height_map(gl_ctx, tmp_path):
    """A 256² height map on the two-triangle quad: 32 pre-subdivided patches at level
    64, about 2^17 triangles, which llvmpipe drew with whole patches missing in one
    draw call. In draws of at most TESSELLATED_PER_DRAW triangles, tessellation covers
    what CPU subdivision covers and agrees with it."""
    if not can_tessellate(gl_ctx):
        pytest.skip("this OpenGL has no tessellation shaders (< 4.0)")
    pkg = load_package(export(tmp_path / "fine", relief_maps(256)))
    with Viewer(pkg, SIZE, SIZE, SETTINGS, ctx=gl_ctx) as viewer:
        tess = viewer.render_rgba(camera(40.0), LIGHTS, "displacement")
        viewer.tessellation = False
        cpu = viewer.render_rgba(camera(40.0), LIGHTS, "displacement")
    assert (cpu[..., 3] > 0.5).mean() > 0.5
    assert np.abs(tess[..., 3] - cpu[..., 3]).max() < 0.3  # no patch missing
    assert psnr_peak(tess, cpu) >= 35.0


def test_tessellation_draws_group_patches_within_the_budget():
    """Consecutive patches in vertex order, each draw's ``Σ n²`` within the budget,
    every vertex drawn once; a patch over the budget is drawn alone."""
    quad = make_quad(2.0)
    fine = subdivide(quad, presubdivision_levels(quad, (256, 256), ReliefSettings()))
    draws = tessellation_draws(fine, (256, 256), 1.0)
    per_draw = TESSELLATED_PER_DRAW // MAX_TESS_LEVEL ** 2  # patches at level 64
    assert len(draws) == math.ceil(fine.num_faces / per_draw)
    assert draws[0][0] == 0 and sum(n for _, n in draws) == 3 * fine.num_faces
    assert all(a + n == b for (a, n), (b, _) in zip(draws, draws[1:], strict=False))
    assert all(n // 3 <= per_draw for _, n in draws)
    assert tessellation_draws(quad, (64, 64), 1.0) == ((0, 6),)  # 2 x 64²: one draw
    assert tessellation_draws(quad, (64, 64), 1.0, budget=1) == ((0, 3), (3, 3))
    assert tessellation_draws(quad, (8, 8), 4.0, budget=8) == ((0, 6),)  # 2 x 2²


def test_presubdivision_keeps_tessellation_levels_within_the_limit():
    quad = make_quad(2.0)
    assert presubdivision_levels(quad, (64, 64), ReliefSettings()) == 0
    assert presubdivision_levels(quad, (128, 128), ReliefSettings()) == 1
    assert presubdivision_levels(quad, (64, 64), ReliefSettings(texels_per_edge=0.25)) == 2
    assert presubdivision_levels(quad, (64, 64), ReliefSettings(texels_per_edge=4.0)) == 0


def test_gl_33_has_no_tessellation(tmp_path):
    old = SimpleNamespace(version_code=330, buffer=lambda data: SimpleNamespace())
    assert not can_tessellate(old) and can_tessellate(SimpleNamespace(version_code=450))
    pkg = load_package(export(tmp_path / "p", relief_maps(8)))
    geometry = Geometry(old, pkg)
    assert not geometry.tessellation
    assert geometry.path(TECHNIQUES["displacement"]) == "cpu subdivision"
    with pytest.raises(InvrenderError, match="OpenGL 4.0") as e:
        geometry.tessellation = True
    assert "\n" not in str(e.value)


@pytest.mark.gl
def test_bad_relief_inputs_are_one_line_errors(gl_ctx, bumpy):
    for kwargs, match in (({"max_layers": 300}, "<= 256"), ({"min_layers": 0}, ">= 1"),
                          ({"min_layers": 40}, "max_layers"), ({"shadow_layers": 1.5},
                                                               "integer")):
        with pytest.raises(InvrenderError, match=match) as e:
            ReliefSettings(**kwargs)
        assert "\n" not in str(e.value)
    with pytest.raises(InvrenderError, match="height_scale") as e:
        Viewer(dataclasses.replace(bumpy, height_scale=float("nan")), 8, 8, ctx=gl_ctx)
    assert "\n" not in str(e.value)
    with Viewer(bumpy, 8, 8, ctx=gl_ctx) as viewer:
        viewer.parallax_bias = float("inf")
        with pytest.raises(InvrenderError, match="parallax_bias") as e:
            viewer.render(camera(size=8), LIGHTS, "pom")
        assert "\n" not in str(e.value)


@pytest.mark.gl
def test_the_height_map_is_sampled_plain_bilinear(gl_ctx, bumpy):
    """The height is read only at level 0 (``textureLod``), so it carries no mipmapped or
    anisotropic sampler state, whatever ``settings.texture`` says for the other maps."""
    import moderngl

    with Viewer(bumpy, 16, 16, RenderSettings(), ctx=gl_ctx) as viewer:
        height, albedo = viewer._textures["height"], viewer._textures["albedo"]
        assert height.filter == (moderngl.LINEAR, moderngl.LINEAR)
        assert height.anisotropy == 1.0
        assert albedo.filter[0] == moderngl.LINEAR_MIPMAP_LINEAR and albedo.anisotropy == 16.0


@pytest.mark.gl
def test_displacement_casts_shadows_of_its_displaced_mesh(gl_ctx, bumpy):
    """The quad cannot shadow itself, its displaced mesh can: under ``shadows="auto"``
    displacement's frame draws shadow maps of the displaced mesh and matches the twin,
    which traces its rays against the same mesh; normal mapping draws none."""
    auto = dataclasses.replace(SETTINGS, shadows="auto")
    cam = camera()
    want = twin(bumpy, cam, "displacement", auto)
    assert psnr_peak(want[..., :3], twin(bumpy, cam, "displacement")[..., :3]) < 35.0
    with Viewer(bumpy, SIZE, SIZE, auto, ctx=gl_ctx) as viewer:
        got = viewer.render_rgba(cam, LIGHTS, "displacement")
        assert viewer.last_info["shadows"] == "shadow maps (1024 px)"
        assert viewer.last_info["shadow_maps"] == len(LIGHTS)
        viewer.render_rgba(cam, LIGHTS, "normal")
        assert viewer.last_info["shadows"] == "off" and viewer.last_info["shadow_maps"] == 0
    assert psnr_peak(got[..., :3], want[..., :3]) >= 42.0
