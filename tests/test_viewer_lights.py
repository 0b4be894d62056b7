"""Every light type in the viewer (``shaders/lights.glsl``) against the PyTorch renderer
(:func:`invrender.shading.render.render`) with the same package, camera, lights and
sample counts — on a quad and on a sphere — a mixed-lights frame, the ambient
conventions, and ``invrender view`` on a dataset whose frames hold directional and
rectangle lights."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from invrender.errors import InvrenderError
from invrender.export.package import Package, export_package, load_package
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
from invrender.shading.render import render as torch_render
from invrender.viewer.runtime import Viewer, grid_size
from tests.gl_utils import psnr_peak
from tests.test_viewer import bumpy_maps, oblique_camera
from tests.test_viewer_models import model_maps

SIZE = 48
SAMPLES = 16  # per area / volume / ambient light and fragment, on both sides

# Viewer "normal" screenshot vs the torch render, 48² at 2×2 supersampling, 16 samples
# per light (64 in the sample-count test), PSNR with the reference's peak as the signal
# (unclipped), measured on Mesa llvmpipe (LLVM 15), float32 on both sides, lambert_ggx:
#   quad:   point 141.0, directional 150.9, rectangle 121.0, disk 132.3, sphere 123.0,
#           box volume 113.3, sphere volume 123.0, ambient environment 124.7, classic
#           164.4, mixed 123.9 dB (principled 109.0 dB);
#   sphere: point 134.2, directional 139.9, rectangle 147.8, disk 156.8, sphere 128.8,
#           box volume 147.7, sphere volume 151.4, ambient environment 123.3, mixed
#           133.8 dB (principled 126.0 dB);
#   64 samples (rectangle + disk + ambient, quad) 122.7 dB; `invrender view` against
#   the dataset image 127.7 dB.
# The lowest are the volume lights (likely their chord lengths and the cone's solid
# angle 2π(1 − cos θ_max), which cancels in float32 for a small cone, amplify rounding)
# and principled under many directions (a few pixels at 1e-4 of the peak). The threshold leaves
# a margin for drivers that round transcendental functions differently; a wrong grid,
# weight or axis costs far more (the sample-count check needs a 30 dB drop).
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


def uv_sphere(radius: float = 0.7, rows: int = 16, cols: int = 32) -> Mesh:
    """A latitude-longitude sphere at the origin with a seam (uv ``(φ/2π, θ/π)``, ``v``
    down from the north pole) and analytic normals."""
    pos, uvs = [], []
    for i in range(rows + 1):
        theta = math.pi * i / rows
        for j in range(cols + 1):
            phi = 2 * math.pi * j / cols
            d = [math.sin(theta) * math.sin(phi), math.cos(theta), math.sin(theta) * math.cos(phi)]
            pos.append([radius * x for x in d])
            uvs.append([j / cols, i / rows])
    faces = []
    for i in range(rows):
        for j in range(cols):
            a, b = i * (cols + 1) + j, (i + 1) * (cols + 1) + j
            if i > 0:
                faces.append([a, b, a + 1])
            if i < rows - 1:
                faces.append([a + 1, b, b + 1])
    p = np.asarray(pos)
    return Mesh.from_arrays(p, faces, uvs, normals=p / radius)


def package(tmp_path: Path, mesh: Mesh, name: str, model: str = "lambert_ggx",
            flat: bool = False, **material) -> Package:
    if model == "lambert_ggx":
        material = {"k_s": 0.3, **material}
        maps = bumpy_maps(32, flat=flat).as_dict()
    else:
        maps = model_maps(model)
    export_package(tmp_path / name, mesh, maps, {"model": model, **material}, 0.1)
    return load_package(tmp_path / name)


def viewer_image(ctx, pkg: Package, lights, ambient: str = "environment",
                 samples: int = SAMPLES, camera=None) -> tuple[np.ndarray, dict]:
    with Viewer(pkg, SIZE, SIZE, ctx=ctx, supersample=2, ambient=ambient,
                light_samples=samples, ambient_samples=samples,
                max_lights=max(8, len(lights))) as viewer:
        img = viewer.render_rgba(camera or oblique_camera(SIZE), lights, "normal")
        return img, dict(viewer.last_info)


def torch_image(pkg: Package, lights, ambient: str = "environment", samples: int = SAMPLES,
                camera=None) -> np.ndarray:
    with torch.no_grad():
        return torch_render(pkg.mesh, camera or oblique_camera(SIZE), pkg.model,
                            {**pkg.params, **pkg.constants}, lights,
                            normal_map=pkg.maps["normal"], supersample=2, samples=samples,
                            ambient=ambient).numpy()


def compare(ctx, pkg, lights, label, ambient="environment", samples=SAMPLES, camera=None
            ) -> float:
    got, info = viewer_image(ctx, pkg, lights, ambient, samples, camera)
    want = torch_image(pkg, lights, ambient, samples, camera)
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
    assert compare(gl_ctx, pkg, LIGHT_SETS[kind], f"quad {kind}", ambient) >= PSNR_DB


@pytest.mark.gl
@pytest.mark.parametrize("kind", list(SPHERE_LIGHTS))
def test_each_light_type_matches_torch_on_a_sphere(gl_ctx, tmp_path, kind):
    """A curved mesh: the geometric normal that darkens samples (and centres the
    ambient hemisphere) is the face normal on both sides, the terminator faceted."""
    pkg = package(tmp_path, uv_sphere(), "sphere")
    cam = oblique_camera(SIZE, eye=(0.9, 1.7, 1.9))
    assert compare(gl_ctx, pkg, SPHERE_LIGHTS[kind], f"sphere {kind}", camera=cam) >= PSNR_DB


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
    """The default is 64 samples (render's default); other counts round to a square as
    :func:`invrender.shading.lights.grid` does, and a wrong count is far off."""
    assert [grid_size(s) for s in (1, 2, 3, 16, 20, 64, 70)] == [1, 1, 2, 4, 4, 8, 8]
    pkg = package(tmp_path, make_quad(2.0), "quad")
    lights = [LIGHT_SETS["rectangle"][0], LIGHT_SETS["disk"][0],
              AmbientLight([0.2, 0.2, 0.2])]
    cam = oblique_camera(SIZE)
    with Viewer(pkg, SIZE, SIZE, ctx=gl_ctx) as viewer:  # the defaults
        assert (viewer.light_samples, viewer.ambient_samples, viewer.ambient) == (
            64, 64, "environment")
        default = viewer.render_rgba(cam, lights, "normal")
        viewer.light_samples = 20  # uniforms: no new program
        twenty = viewer.render_rgba(cam, lights, "normal")
    with torch.no_grad():
        want = torch_render(pkg.mesh, cam, pkg.model, {**pkg.params, **pkg.constants},
                            lights, normal_map=pkg.maps["normal"], ambient="environment"
                            ).numpy()
    psnr = psnr_peak(default, want)
    print(f"quad rectangle+disk+ambient, 64 samples: PSNR {psnr:.2f} dB")
    assert psnr >= PSNR_DB
    assert psnr_peak(twenty, want) < PSNR_DB - 30
    # 20 → 4 × 4 for the area lights, the ambient light still at 8 × 8
    want20 = (torch_image(pkg, lights[:2], samples=16)
              + torch_image(pkg, lights[2:], samples=64) * [1, 1, 1, 0])
    assert psnr_peak(twenty, want20) >= PSNR_DB


@pytest.mark.gl
def test_ambient_conventions(gl_ctx, tmp_path):
    """Both agree for Lambert where the shading normal is the geometric one; for a
    glossy model "environment" adds the lobe's share;
    a zero ambient light adds nothing; an unknown mode is a one-line error."""
    lam = package(tmp_path, make_quad(2.0), "lam", flat=True, k_s=0.0)
    amb = [AmbientLight([0.3, 0.35, 0.45])]
    env, _ = viewer_image(gl_ctx, lam, amb, "environment", samples=64)
    cls, _ = viewer_image(gl_ctx, lam, amb, "classic", samples=64)
    psnr = psnr_peak(env, cls)
    print(f"Lambert, flat normal map: environment vs classic ambient PSNR {psnr:.2f} dB")
    assert psnr > 100  # the cosine-weighted sum of a constant is exact
    glossy = package(tmp_path, make_quad(2.0), "glossy", k_s=0.6)
    env, _ = viewer_image(gl_ctx, glossy, amb, "environment")
    cls, _ = viewer_image(gl_ctx, glossy, amb, "classic")
    assert env[..., :3].mean() > 1.2 * cls[..., :3].mean()
    zero, _ = viewer_image(gl_ctx, glossy, [AmbientLight([0.0, 0.0, 0.0])])
    assert zero[..., :3].max() == 0.0
    with pytest.raises(InvrenderError, match="ambient must be one of classic, environment"
                       ) as e:
        Viewer(glossy, 8, 8, ctx=gl_ctx, ambient="sky")
    assert "\n" not in str(e.value)
    with pytest.raises(InvrenderError, match="light_samples must be an integer >= 1"):
        Viewer(glossy, 8, 8, ctx=gl_ctx, light_samples=0)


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
    with Viewer(pkg, 256, 256, ctx=gl_ctx, supersample=2, max_lights=len(MIXED)) as viewer:
        for label, lights, samples in (("2 point", LIGHT_SETS["point"], 64),
                                       ("2 rectangle, 16 samples", LIGHT_SETS["rectangle"], 16),
                                       ("2 rectangle, 64 samples", LIGHT_SETS["rectangle"], 64),
                                       ("mixed, 64 samples", MIXED, 64)):
            viewer.light_samples = viewer.ambient_samples = samples
            t = time.perf_counter()
            rows[label] = viewer.time_frames(cam, lights, "normal", frames=2)["frame_ms"]
            assert time.perf_counter() - t < 120
        print(f"frame ms at 256x256, 2x2 supersampling on {viewer.device}: {rows}")


# --------------------------------------------------------------------------- invrender view


def directional_rectangle_dataset(root: Path, maps, size: int = 32) -> Path:
    """A dataset in the documented form whose frames hold a directional and a rectangle
    light (no point light), rendered with the torch renderer at the viewer's defaults
    (64 samples, 2 × 2 supersampling): 2 cameras, the second held out."""
    from invrender.data.dataset import write_transforms
    from invrender.io import write_exr
    from invrender.scene.camera import Camera, look_at
    from invrender.scene.maps import encode_normal
    from invrender.scene.mesh import save_obj

    mesh = make_quad(2.0)
    lights = [DirectionalLight([-0.3, -1.0, -0.2], [1.5, 1.4, 1.2]),
              RectangleLight([0.3, 0.9, 0.4], [0.4, 0.0, 0.1], [0.0, -0.15, 0.3],
                             [3.0, 2.5, 2.0])]
    fov = 50.0
    frames = []
    for c, eye in enumerate([(0.6, 2.2, 1.8), (-0.8, 2.1, 1.5)]):
        cam = Camera.from_fov(look_at(eye), size, size, fov)
        with torch.no_grad():
            img = torch_render(mesh, cam, "lambert_ggx", {"albedo": maps.albedo,
                               "roughness": maps.roughness, "k_s": 0.3}, lights,
                               normal_map=maps.normal, ambient="environment").numpy()
        write_exr(root / f"images/c{c}.exr", img)
        frames.append({"file_path": f"images/c{c}.exr",
                       "transform_matrix": cam.camera_to_world.tolist(),
                       "lights": [lt.to_json() for lt in lights]})
    save_obj(mesh, root / "mesh.obj")
    gt = {"albedo": maps.albedo, "roughness": maps.roughness, "height": maps.height,
          "normal": encode_normal(maps.normal)}
    for name, v in gt.items():
        write_exr(root / "gt" / f"{name}.exr", v.numpy())
    write_transforms(root, frames, "mesh.obj", {"model": "lambert_ggx", "k_s": 0.3}, 0.1,
                     {"train": [0], "test": [1]}, {k: f"gt/{k}.exr" for k in gt},
                     extra={"camera_angle_x": math.radians(fov), "w": size, "h": size})
    return root


@pytest.mark.gl
def test_invrender_view_with_directional_and_rectangle_lights(gl_ctx, tmp_path, capsys):
    """`invrender view` end to end: the dataset's held-out frame (a directional and a
    rectangle light) through the package of the true maps shows the dataset's image."""
    from invrender.cli import main
    from invrender.io import read_exr, read_json

    maps = bumpy_maps(32)
    ds = directional_rectangle_dataset(tmp_path / "ds", maps)
    export_package(tmp_path / "pkg", make_quad(2.0), maps, {"model": "lambert_ggx",
                                                             "k_s": 0.3}, 0.1)
    config = Path(__file__).resolve().parents[1] / "configs" / "demo.yaml"
    code = main(["view", str(config), "--dataset", str(ds), "--package", str(tmp_path / "pkg"),
                 "--out", str(tmp_path / "view"), f"output_dir={tmp_path / 'runs'}"])
    err = capsys.readouterr().err
    assert code == 0, err
    info = read_json(tmp_path / "view" / "view.json")
    assert info["light_types"] == ["directional", "rectangle"]
    assert info["ambient"] == "environment" and info["light_samples"] == 64
    from invrender.pipeline import DONE

    assert read_json(tmp_path / "view" / DONE)["frame"] == 1  # the held-out frame
    got = read_exr(tmp_path / "view" / "normal.exr")
    want = read_exr(ds / "images" / "c1.exr")[..., :3]
    psnr = psnr_peak(got, want)
    print(f"invrender view (directional + rectangle) vs the dataset image: PSNR {psnr:.2f} dB; "
          f"ms per frame {info['ms_per_frame']}")
    assert psnr >= PSNR_DB
