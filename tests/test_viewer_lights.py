"""Every light type in the viewer (``shaders/lights.glsl``) against the PyTorch renderer
(:func:`invrender.render.image.render`) with the same package, camera, lights and
:class:`~invrender.shading.settings.RenderSettings` — on a quad and on a sphere (the one
horizon rule on a curved mesh) — a mixed-lights frame, the ambient conventions, and
:func:`~invrender.viewer.view_package` under directional and rectangle lights."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from invrender.errors import InvrenderError
from invrender.export.package import Package, export_package, load_package
from invrender.io import read_exr, read_json
from invrender.render.image import render as torch_render
from invrender.scene.lights import (
    AmbientLight,
    BoxVolumeLight,
    DirectionalLight,
    DiskLight,
    Light,
    PointLight,
    RectangleLight,
    SphereLight,
    SphereVolumeLight,
)
from invrender.scene.mesh import Mesh, make_quad
from invrender.shading.models import Material
from invrender.shading.settings import RenderSettings, TextureFilter, grid_size
from invrender.viewer import Viewer, view_package
from tests.gl_utils import psnr_peak
from tests.test_viewer import bumpy_maps, oblique_camera, torch_maps, uv_sphere
from tests.test_viewer_models import model_maps

SIZE = 48
SAMPLES = 16  # per area / volume / ambient light and fragment, on both sides


def sampling(samples: int = SAMPLES, ambient: str = "environment") -> RenderSettings:
    """2 × 2 supersampling, ``samples`` per area / volume / ambient light, bilinear
    lookups (the oblique view is minified in places, where GL's and our mipmapping
    differ)."""
    return RenderSettings(supersample=2, light_samples=samples, ambient_samples=samples,
                          ambient=ambient, texture=TextureFilter(mip="none"))

# Viewer "normal" screenshot vs the torch render, 48² at 2×2 supersampling, 16 samples
# per light, bilinear lookups, PSNR with the reference's peak as the signal (unclipped),
# measured on Mesa llvmpipe (LLVM 15), float32 on both sides, lambert_ggx:
#   quad:   point 140.9, directional 150.9, rectangle 121.0, disk 132.3, sphere 123.6,
#           box volume 113.3, sphere volume 123.3, ambient environment 122.8, classic
#           164.4, mixed 124.3 dB (principled 109.2 dB);
#   sphere: point 134.2, directional 139.9, rectangle 147.8, disk 156.8, sphere 128.7,
#           box volume 147.6, sphere volume 151.3, ambient environment 127.9, mixed
#           134.2 dB (principled 118.8 dB); a coarse sphere at grazing light 122.1 dB;
#   the default sample counts (rectangle + disk + ambient, quad) 121.5 dB;
#   view_package against the torch render 125.5 dB.
# The lowest are the volume lights (likely their chord lengths and the cone's solid
# angle 2π(1 − cos θ_max), which cancels in float32 for a small cone, amplify rounding)
# and principled under many directions (a few pixels at 1e-4 of the peak). The threshold
# leaves a margin for drivers that round transcendental functions differently; a wrong
# grid, weight, axis or horizon rule costs far more (the sample-count check needs a
# 30 dB drop; the old face-normal horizon scored 74-90 dB on the sphere).
PSNR_DB = 95.0

LIGHT_SETS: dict[str, list[Light]] = {
    "point": [PointLight([0.7, 1.4, 0.9], [3.0, 3.0, 3.0]),
              PointLight([-0.9, 1.0, -0.4], [1.0, 1.5, 2.0], kc=0.5, kl=0.3, kq=0.8)],
    "directional": [DirectionalLight([-0.3, -1.0, -0.2], [1.5, 1.4, 1.2]),
                    DirectionalLight([0.8, -0.4, 0.1], [0.3, 0.5, 0.9])],
    # close to the surface, so that the grid structure shows and a wrong point shows
    "rectangle": [RectangleLight([0.3, 0.9, 0.4], [0.4, 0.0, 0.1], [0.0, -0.15, 0.3],
                                 [3.0, 2.5, 2.0]),
                  RectangleLight([-0.6, 1.4, -0.5], [0.0, 0.0, 0.5], [0.3, 0.0, 0.0],
                                 [1.0, 1.5, 2.0])],
    "disk": [DiskLight([-0.4, 1.0, 0.3], [0.2, -1.0, 0.1], 0.35, [3.0, 2.5, 2.0]),
             DiskLight([0.8, 0.7, -0.6], [-0.6, -0.5, 0.4], 0.25, [1.0, 2.0, 3.0])],
    "sphere": [SphereLight([0.5, 0.8, -0.3], 0.25, [4.0, 3.5, 3.0]),
               SphereLight([-0.7, 0.6, 0.6], 0.4, [1.0, 1.5, 2.0])],
    # the second one straddles the quad: points inside the volume see all of it
    "box_volume": [BoxVolumeLight([0.2, 0.9, 0.1], [0.3, 0.2, 0.25], [6.0, 5.0, 4.0]),
                   BoxVolumeLight([-0.6, 0.1, -0.5], [0.3, 0.3, 0.2], [1.0, 2.0, 3.0])],
    "sphere_volume": [SphereVolumeLight([0.4, 0.7, 0.5], 0.3, [6.0, 5.0, 4.0]),
                      SphereVolumeLight([-0.5, 0.15, -0.4], 0.35, [1.0, 2.0, 3.0])],
    "ambient_environment": [AmbientLight([0.3, 0.35, 0.45])],
    "ambient_classic": [AmbientLight([0.3, 0.35, 0.45])],
}
MIXED: list[Light] = [LIGHT_SETS[k][0] for k in ("point", "directional", "rectangle", "disk",
                                                 "sphere", "box_volume", "sphere_volume")]
MIXED += [LIGHT_SETS["point"][1], AmbientLight([0.1, 0.12, 0.15])]

# For the sphere mesh (radius 0.7 at the origin): the same kinds, outside it.
SPHERE_LIGHTS: dict[str, list[Light]] = {
    "point": LIGHT_SETS["point"],
    "directional": LIGHT_SETS["directional"],
    "rectangle": [RectangleLight([0.3, 1.4, 0.5], [0.4, 0.0, 0.1], [0.0, -0.15, 0.3],
                                 [3.0, 2.5, 2.0])],
    "disk": [DiskLight([-0.5, 1.3, 0.6], [0.3, -1.0, -0.4], 0.35, [3.0, 2.5, 2.0])],
    "sphere": [SphereLight([0.9, 0.9, 0.6], 0.2, [4.0, 3.5, 3.0])],
    "box_volume": [BoxVolumeLight([0.5, 1.2, 0.7], [0.3, 0.2, 0.25], [6.0, 5.0, 4.0])],
    "sphere_volume": [SphereVolumeLight([-0.6, 1.0, 0.9], 0.3, [6.0, 5.0, 4.0])],
    "ambient_environment": LIGHT_SETS["ambient_environment"],
}


def package(tmp_path: Path, mesh: Mesh, name: str, model: str = "lambert_ggx",
            flat: bool = False, **constants: float) -> Package:
    if model == "lambert_ggx":
        constants = {"k_s": 0.3, **constants}
        maps = bumpy_maps(32, flat=flat).as_dict()
    else:
        maps = model_maps(model)
    export_package(tmp_path / name, mesh, maps, Material(model, constants), 0.1)
    return load_package(tmp_path / name)


def viewer_image(ctx, pkg: Package, lights, settings: RenderSettings | None = None,
                 camera=None) -> tuple[np.ndarray, dict]:
    with Viewer(pkg, SIZE, SIZE, settings or sampling(), ctx=ctx,
                max_lights=max(8, len(lights))) as viewer:
        img = viewer.render_rgba(camera or oblique_camera(SIZE), lights, "normal")
        return img, dict(viewer.last_info)


def every_sample(settings: RenderSettings) -> RenderSettings:
    """``settings`` as the viewer shades them: every area-light sample at every fragment
    (the torch renderers deal them out over a pixel's sub-pixel samples)."""
    return dataclasses.replace(settings, interleaved_lights=False)


def torch_image(pkg: Package, lights, settings: RenderSettings | None = None,
                camera=None) -> np.ndarray:
    with torch.no_grad():
        return torch_render(pkg.mesh, camera or oblique_camera(SIZE), lights, pkg.material,
                            torch_maps(pkg), every_sample(settings or sampling())).numpy()


def compare(ctx, pkg, lights, label, settings: RenderSettings | None = None, camera=None
            ) -> float:
    got, info = viewer_image(ctx, pkg, lights, settings, camera)
    want = torch_image(pkg, lights, settings, camera)
    assert np.isfinite(got).all() and got.shape == want.shape
    covered = want[..., 3] > 0
    assert covered.mean() > 0.2
    assert (want[..., :3][covered].sum(-1) > 1e-3).mean() > 0.5, label  # a lit picture
    psnr = psnr_peak(got, want)
    print(f"{label}: viewer vs torch render PSNR {psnr:.2f} dB "
          f"(frame {info['frame_ms']:.1f} ms)")
    return psnr


# --------------------------------------------------------------------------- against torch


@pytest.mark.gl
@pytest.mark.parametrize("kind", list(LIGHT_SETS))
def test_each_light_type_matches_torch_on_a_quad(gl_ctx, tmp_path, kind):
    pkg = package(tmp_path, make_quad(2.0), "quad")
    ambient = "classic" if kind == "ambient_classic" else "environment"
    assert compare(gl_ctx, pkg, LIGHT_SETS[kind], f"quad {kind}",
                   sampling(ambient=ambient)) >= PSNR_DB


@pytest.mark.gl
@pytest.mark.parametrize("kind", list(SPHERE_LIGHTS))
def test_each_light_type_matches_torch_on_a_sphere(gl_ctx, tmp_path, kind):
    """A curved mesh: the one horizon rule on both sides (a sample counts above the
    interpolated normal and above the face normal; the ambient hemisphere is centred on
    the interpolated normal; no separate view test)."""
    pkg = package(tmp_path, uv_sphere(), "sphere")
    cam = oblique_camera(SIZE, eye=(0.9, 1.7, 1.9))
    assert compare(gl_ctx, pkg, SPHERE_LIGHTS[kind], f"sphere {kind}", camera=cam) >= PSNR_DB


@pytest.mark.gl
def test_the_horizon_uses_the_interpolated_normal_too(gl_ctx, tmp_path):
    """A faceted mesh with smooth vertex normals: near the terminator the interpolated
    normal and the face normal disagree; a light sample counts only above both
    (:func:`invrender.shading.lights.horizon_mask`) on both sides. Measured on llvmpipe:
    122 dB; a face-normal-only rule 76 dB, an interpolated-normal-only rule 63 dB."""
    pkg = package(tmp_path, uv_sphere(rows=8, cols=12), "coarse")
    cam = oblique_camera(SIZE, eye=(1.2, 1.2, 1.5))
    lights = [DirectionalLight([-1.0, -0.6, 0.2], [2.0, 2.0, 2.0])]
    assert compare(gl_ctx, pkg, lights, "coarse sphere, grazing light", camera=cam) >= PSNR_DB


@pytest.mark.gl
@pytest.mark.parametrize("mesh", ["quad", "sphere"])
def test_mixed_lights_frame(gl_ctx, tmp_path, mesh):
    """All eight kinds at once (one packed array), on a glossy model too."""
    m = make_quad(2.0) if mesh == "quad" else uv_sphere()
    cam = oblique_camera(SIZE) if mesh == "quad" else oblique_camera(SIZE, eye=(0.9, 1.7, 1.9))
    lights = MIXED if mesh == "quad" else [
        *SPHERE_LIGHTS["point"], *SPHERE_LIGHTS["directional"], *SPHERE_LIGHTS["rectangle"],
        *SPHERE_LIGHTS["disk"], *SPHERE_LIGHTS["sphere"], *SPHERE_LIGHTS["box_volume"],
        *SPHERE_LIGHTS["sphere_volume"], AmbientLight([0.1, 0.12, 0.15])]
    assert len({lt.type for lt in lights}) == 8
    for model in ("lambert_ggx", "principled"):
        pkg = package(tmp_path, m, f"{mesh}_{model}", model)
        assert compare(gl_ctx, pkg, lights, f"{mesh} mixed {model}", camera=cam) >= PSNR_DB


@pytest.mark.gl
def test_sample_counts_follow_the_torch_side(gl_ctx, tmp_path):
    """The defaults are RenderSettings' (16 light and 256 ambient samples, shared with
    the torch renderer); other counts round to a square as
    :func:`invrender.shading.lights.grid` does, and a wrong count is far off."""
    assert [grid_size(s) for s in (1, 2, 3, 16, 20, 36, 64, 70)] == [1, 1, 2, 4, 4, 6, 8, 8]
    pkg = package(tmp_path, make_quad(2.0), "quad")
    lights = [LIGHT_SETS["rectangle"][0], LIGHT_SETS["disk"][0],
              AmbientLight([0.2, 0.2, 0.2])]
    cam = oblique_camera(SIZE)
    bilinear = RenderSettings(texture=TextureFilter(mip="none"))
    with Viewer(pkg, SIZE, SIZE, bilinear, ctx=gl_ctx) as viewer:
        assert (viewer.settings.light_samples, viewer.settings.ambient_samples,
                viewer.settings.ambient) == (16, 256, "environment")
        default = viewer.render_rgba(cam, lights, "normal")
        viewer.settings = dataclasses.replace(bilinear, light_samples=36)  # uniforms only
        more = viewer.render_rgba(cam, lights, "normal")
    want = torch_image(pkg, lights, bilinear)
    psnr = psnr_peak(default, want)
    print(f"quad rectangle+disk+ambient, default samples: PSNR {psnr:.2f} dB")
    assert psnr >= PSNR_DB
    assert psnr_peak(more, want) < PSNR_DB - 30
    # 36 → 6 × 6 for the area lights, the ambient light still at 16 × 16
    want36 = torch_image(pkg, lights, dataclasses.replace(bilinear, light_samples=36))
    assert psnr_peak(more, want36) >= PSNR_DB


@pytest.mark.gl
def test_ambient_conventions(gl_ctx, tmp_path):
    """Both agree for Lambert where the shading normal is the geometric one; for a
    glossy model "environment" adds the lobe's share;
    a zero ambient light adds nothing; an unknown mode is a one-line error."""
    lam = package(tmp_path, make_quad(2.0), "lam", flat=True, k_s=0.0)
    amb = [AmbientLight([0.3, 0.35, 0.45])]
    env, _ = viewer_image(gl_ctx, lam, amb, sampling(64, "environment"))
    cls, _ = viewer_image(gl_ctx, lam, amb, sampling(64, "classic"))
    psnr = psnr_peak(env, cls)
    print(f"Lambert, flat normal map: environment vs classic ambient PSNR {psnr:.2f} dB")
    assert psnr > 100  # the cosine-weighted sum of a constant is exact
    glossy = package(tmp_path, make_quad(2.0), "glossy", k_s=0.6)
    env, _ = viewer_image(gl_ctx, glossy, amb, sampling(ambient="environment"))
    cls, _ = viewer_image(gl_ctx, glossy, amb, sampling(ambient="classic"))
    assert env[..., :3].mean() > 1.2 * cls[..., :3].mean()
    zero, _ = viewer_image(gl_ctx, glossy, [AmbientLight([0.0, 0.0, 0.0])])
    assert zero[..., :3].max() == 0.0
    with pytest.raises(InvrenderError, match="ambient must be one of") as e:
        RenderSettings(ambient="sky")
    assert "\n" not in str(e.value)
    with pytest.raises(InvrenderError, match="light_samples must be >= 1"):
        RenderSettings(light_samples=0)


@pytest.mark.gl
def test_unknown_light_object_is_a_one_line_error(gl_ctx, tmp_path):
    pkg = package(tmp_path, make_quad(2.0), "quad")

    class Spot:
        type = "spot"

    class FakePoint:  # says "point" but is no PointLight
        type = "point"
        position, intensity = [0.0, 1.0, 0.0], [1.0, 1.0, 1.0]

    with Viewer(pkg, 16, 16, ctx=gl_ctx) as viewer:
        for bad, name in ((Spot(), "Spot"), (FakePoint(), "FakePoint"), ({"type": "point"},
                                                                         "dict")):
            with pytest.raises(InvrenderError, match=f"light 1 is a {name} object") as e:
                viewer.render(oblique_camera(16), [LIGHT_SETS["point"][0], bad], "normal")
            msg = str(e.value)
            assert "\n" not in msg and "directional" in msg and "sphere_volume" in msg
        nan = PointLight([0.0, float("nan"), 0.0], [1.0, 1.0, 1.0])
        with pytest.raises(InvrenderError, match="non-finite"):
            viewer.render(oblique_camera(16), [nan], "normal")


@pytest.mark.gl
def test_frame_times_of_area_lights(gl_ctx, tmp_path):
    """Frame times on this device at 256² × 2² (printed; the bound only catches a
    pathological slowdown, such as a loop that never ends early)."""
    pkg = package(tmp_path, make_quad(2.0), "quad")
    cam = oblique_camera(256)
    rows = {}
    with Viewer(pkg, 256, 256, ctx=gl_ctx, max_lights=len(MIXED)) as viewer:
        for label, lights, samples in (("2 point", LIGHT_SETS["point"], 64),
                                       ("2 rectangle, 16 samples", LIGHT_SETS["rectangle"], 16),
                                       ("2 rectangle, 64 samples", LIGHT_SETS["rectangle"], 64),
                                       ("mixed, 64 samples", MIXED, 64)):
            viewer.settings = dataclasses.replace(viewer.settings, light_samples=samples,
                                                  ambient_samples=samples)
            t = time.perf_counter()
            rows[label] = viewer.time_frames(cam, lights, "normal", frames=2)["frame_ms"]
            assert time.perf_counter() - t < 120
        print(f"frame ms at 256x256, 2x2 supersampling on {viewer.device}: {rows}")


# --------------------------------------------------------------------------- view_package


@pytest.mark.gl
def test_view_package_with_directional_and_rectangle_lights(gl_ctx, tmp_path):
    """Screenshots end to end (package on disk → ``view_package`` → EXR) under a
    directional and a rectangle light show the torch renderer's image of the true maps
    with the same settings (bilinear lookups: mipmapped ones differ where GL's
    anisotropic filter is its own; 57 dB measured at the defaults)."""
    maps = bumpy_maps(32)
    lights = [DirectionalLight([-0.3, -1.0, -0.2], [1.5, 1.4, 1.2]),
              RectangleLight([0.3, 0.9, 0.4], [0.4, 0.0, 0.1], [0.0, -0.15, 0.3],
                             [3.0, 2.5, 2.0])]
    cam = oblique_camera(32, eye=(-0.8, 2.1, 1.5))
    material = Material("lambert_ggx", {"k_s": 0.3})
    settings = RenderSettings(texture=TextureFilter(mip="none"))
    export_package(tmp_path / "pkg", make_quad(2.0), maps, material, 0.1)
    with torch.no_grad():
        want = torch_render(make_quad(2.0), cam, lights, material,
                            {"albedo": maps.albedo, "roughness": maps.roughness,
                             "normal": maps.normal}, every_sample(settings)).numpy()[..., :3]
    written = view_package(tmp_path / "pkg", cam, lights, tmp_path / "view",
                           techniques=("normal",), settings=settings, timing_frames=1)
    info = read_json(written["info"])
    assert info["light_types"] == ["directional", "rectangle"]
    assert info["ambient"] == "environment" and info["light_samples"] == 16
    assert info["texture"]["mip"] == "none"
    got = read_exr(tmp_path / "view" / "normal.exr")
    psnr = psnr_peak(got, want)
    print(f"view_package (directional + rectangle) vs the torch render: PSNR {psnr:.2f} dB; "
          f"ms per frame {info['ms_per_frame']}")
    assert psnr >= PSNR_DB
