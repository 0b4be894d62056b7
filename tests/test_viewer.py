"""The moderngl viewer against independent evaluations: orientation, coverage, shading
(lambert_ggx per pixel), parallax offsets (with the per-fragment surface metric, on a
quad and on a sphere), supersampling, texture filtering and wrapping, the PyTorch
renderer, screenshots and the window (under Xvfb where no display exists)."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from invrender.errors import InvrenderError
from invrender.export import Package, export_package, load_package
from invrender.io import linear_to_srgb, read_exr, read_json, read_png
from invrender.mapping.height import normal_from_height
from invrender.mapping.metric import affine_metric, vertex_uv_metric
from invrender.mapping.techniques import (
    DEFAULT_TECHNIQUES,
    TECHNIQUES,
    SurfaceQuery,
    parallax_uv,
)
from invrender.ops.texture import sample
from invrender.render.gbuffer import build_gbuffer
from invrender.render.image import render as torch_render
from invrender.scene.camera import Camera, look_at, pixel_rays
from invrender.scene.lights import AmbientLight, PointLight
from invrender.scene.maps import MaterialMaps
from invrender.scene.mesh import Mesh, make_quad
from invrender.shading.brdf import lambert_ggx
from invrender.shading.models import Material
from invrender.shading.settings import RenderSettings, TextureFilter
from invrender.viewer import Viewer, has_relief, run_window, view_package
from tests.gl_utils import psnr_peak

SIZE = 64
MODEL = "lambert_ggx"
LIGHTS = [PointLight([0.8, 1.5, 0.6], [4.0, 4.0, 4.0]),
          PointLight([-1.0, 1.2, -0.5], [1.5, 2.0, 2.5])]
#: Exact parity with a bilinear reference: no mipmaps (views of the maps are minified
#: in places, where GL's and our prefiltering differ).
BILINEAR = TextureFilter(mip="none")
EXACT = RenderSettings(supersample=1, texture=BILINEAR)


def oblique_camera(size: int = SIZE, eye=(0.6, 2.2, 1.8)) -> Camera:
    return Camera.from_fov(look_at(eye), size, size, 50.0)


def texel_grid(res: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(u, v)`` of texel centres, each ``[res, res]`` (row index = v)."""
    c = (torch.arange(res, dtype=torch.float32) + 0.5) / res
    v, u = torch.meshgrid(c, c, indexing="ij")
    return u, v


def quad_normal(height: torch.Tensor, height_scale: float, uv_scale=(2.0, 2.0)) -> torch.Tensor:
    """The tangent-space normals ``[H, W, 3]`` of ``height`` on an affine layout (the
    2 × 2 quad)."""
    return normal_from_height(height, height_scale, affine_metric(uv_scale, height.shape[:2]))


def bumpy_maps(res: int = 64, height_scale: float = 0.1, flat: bool = False,
               zero_height: bool = False) -> MaterialMaps:
    """Smooth procedural maps: a sinusoidal height field and its normals, albedo and
    roughness that vary over the texture."""
    u, v = texel_grid(res)
    h = 0.5 + 0.5 * torch.sin(2 * math.pi * 2 * u) * torch.cos(2 * math.pi * 1.5 * v)
    h = h[..., None]
    normal = quad_normal(h, height_scale)
    if flat:
        normal = torch.zeros_like(normal)
        normal[..., 2] = 1.0
    albedo = torch.stack([0.3 + 0.5 * u, 0.6 - 0.3 * v, 0.4 + 0.2 * u * v], -1)
    rough = (0.25 + 0.5 * (0.5 + 0.5 * torch.cos(2 * math.pi * (u + v))))[..., None]
    return MaterialMaps(albedo, rough, torch.zeros_like(h) if zero_height else h, normal)


def make_package(tmp_path: Path, maps: MaterialMaps | dict, k_s: float = 0.3,
                 height_scale: float = 0.1, name: str = "pkg", mesh: Mesh | None = None,
                 model: str = MODEL) -> Package:
    out = tmp_path / name
    material = Material(model, {"k_s": k_s} if model == MODEL else {})
    export_package(out, make_quad(2.0) if mesh is None else mesh, maps, material, height_scale)
    return load_package(out)


def torch_maps(pkg: Package) -> dict[str, torch.Tensor]:
    """The maps :func:`invrender.render.image.render` takes from a package."""
    extra = {k: pkg.maps[k] for k in ("normal", "alpha", "lightmap") if k in pkg.maps}
    return {**pkg.params, **extra}


def project(camera: Camera, points: np.ndarray) -> np.ndarray:
    """World points ``[N, 3]`` → continuous pixel coordinates ``[N, 2]`` (col, row),
    pixel ``(i, j)`` covering ``[j, j+1] × [i, i+1]``, row 0 at the top."""
    p = np.concatenate([points, np.ones((len(points), 1))], axis=1)
    clip = p @ camera.world_to_clip().T
    ndc = clip[:, :3] / clip[:, 3:4]
    return np.stack([(ndc[:, 0] + 1) / 2 * camera.width,
                     (1 - ndc[:, 1]) / 2 * camera.height], axis=1)


def plane_hits(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Where the rays through the pixel centres hit ``y = 0``: points ``[H, W, 3]`` and
    uv ``[H, W, 2]`` on the 2×2 quad (``u = (x+1)/2``, ``v = (z+1)/2``)."""
    origin, dirs = pixel_rays(camera, dtype=torch.float64)
    o, d = origin.numpy(), dirs.numpy()
    t = -o[1] / d[..., 1]
    p = o + t[..., None] * d
    uv = np.stack([(p[..., 0] + 1) / 2, (p[..., 2] + 1) / 2], axis=-1)
    return p, uv


def interior(alpha: np.ndarray) -> np.ndarray:
    """Fully covered pixels whose 8 neighbours are fully covered too."""
    full = alpha >= 1.0
    out = full.copy()
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            out &= np.roll(np.roll(full, di, 0), dj, 1)
    out[[0, -1], :] = False
    out[:, [0, -1]] = False
    return out


def uv_sphere(radius: float = 0.7, rows: int = 16, cols: int = 32) -> Mesh:
    """A latitude-longitude sphere at the origin with a seam (uv ``(φ/2π, θ/π)``, ``v``
    down from the north pole) and analytic normals: ``|∂p/∂u|`` shrinks toward the
    poles, so one global uv scale is wrong almost everywhere."""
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


# --------------------------------------------------------------------------- basics


@pytest.mark.gl
def test_renders_are_finite_and_cover_the_quad(gl_ctx, tmp_path):
    pkg = make_package(tmp_path, bumpy_maps())
    cam = oblique_camera()
    with Viewer(pkg, SIZE, SIZE, ctx=gl_ctx) as viewer:
        assert viewer.settings == RenderSettings()  # the torch renderer's defaults
        for tech in TECHNIQUES:
            rgba = viewer.render_rgba(cam, LIGHTS, tech)
            assert rgba.shape == (SIZE, SIZE, 4) and rgba.dtype == np.float32
            assert np.isfinite(rgba).all(), tech
            cover = rgba[..., 3] > 0
            assert 0.2 < cover.mean() < 0.99, tech
            assert (rgba[~cover, :3] == 0).all()
            lit = rgba[..., :3].sum(-1) > 1e-4
            assert lit[cover].mean() > 0.9, tech
            assert viewer.last_info["frame_ms"] > 0 and viewer.last_info["technique"] == tech
            img = viewer.render(cam, LIGHTS, tech)
            assert img.shape == (SIZE, SIZE, 3) and np.array_equal(img, rgba[..., :3])


@pytest.mark.gl
def test_normal_mapping_matters_only_with_a_bumpy_map(gl_ctx, tmp_path):
    cam = oblique_camera()
    bumpy = make_package(tmp_path, bumpy_maps(), name="bumpy")
    flat = make_package(tmp_path, bumpy_maps(flat=True), name="flat")
    with Viewer(bumpy, SIZE, SIZE, ctx=gl_ctx) as viewer:
        a, b = viewer.render(cam, LIGHTS, "none"), viewer.render(cam, LIGHTS, "normal")
    assert np.abs(a - b).max() > 0.1 * a.max()
    with Viewer(flat, SIZE, SIZE, ctx=gl_ctx) as viewer:
        a, b = viewer.render(cam, LIGHTS, "none"), viewer.render(cam, LIGHTS, "normal")
    np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6 * a.max())


@pytest.mark.gl
def test_parallax_with_zero_height_is_normal_mapping(gl_ctx, tmp_path):
    cam = oblique_camera()
    pkg = make_package(tmp_path, bumpy_maps(zero_height=True))
    with Viewer(pkg, SIZE, SIZE, ctx=gl_ctx) as viewer:
        a, b = viewer.render(cam, LIGHTS, "normal"), viewer.render(cam, LIGHTS, "parallax")
        assert np.abs(a).max() > 0
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6 * a.max())
    # and with a real height map parallax does move the texture
    pkg = make_package(tmp_path, bumpy_maps(), name="bumpy")
    with Viewer(pkg, SIZE, SIZE, ctx=gl_ctx) as viewer:
        a, b = viewer.render(cam, LIGHTS, "normal"), viewer.render(cam, LIGHTS, "parallax")
    assert np.abs(a - b).max() > 0.02 * a.max()


@pytest.mark.gl
def test_supersampling_is_a_box_filter_of_the_big_render(gl_ctx, tmp_path):
    pkg = make_package(tmp_path, bumpy_maps())
    cam = oblique_camera(32)
    with Viewer(pkg, 32, 32, RenderSettings(supersample=2), ctx=gl_ctx) as small:
        a = small.render_rgba(cam, LIGHTS, "normal")
    with Viewer(pkg, 64, 64, RenderSettings(supersample=1), ctx=gl_ctx) as big:
        b = big.render_rgba(cam, LIGHTS, "normal")  # camera rescaled to 64²
    np.testing.assert_allclose(a, b.reshape(32, 2, 32, 2, 4).mean(axis=(1, 3)), atol=1e-6)
    assert 0 < ((a[..., 3] > 0) & (a[..., 3] < 1)).sum()  # partial coverage on edges


@pytest.mark.gl
def test_settings_may_change_between_frames(gl_ctx, tmp_path):
    """A new ``RenderSettings`` on a live viewer: another supersampling rebuilds the
    framebuffer, another background and texture filter apply to the next frame."""
    pkg = make_package(tmp_path, bumpy_maps(32))
    cam = oblique_camera(32)
    with Viewer(pkg, 32, 32, RenderSettings(supersample=1), ctx=gl_ctx) as viewer:
        one = viewer.render_rgba(cam, LIGHTS, "normal")
        viewer.settings = dataclasses.replace(viewer.settings, supersample=2,
                                              background=(0.5, 0.25, 0.0))
        two = viewer.render_rgba(cam, LIGHTS, "normal")
        assert viewer.last_info["supersample"] == 2
    with Viewer(pkg, 32, 32, RenderSettings(supersample=2, background=(0.5, 0.25, 0.0)),
                ctx=gl_ctx) as fresh:
        np.testing.assert_array_equal(two, fresh.render_rgba(cam, LIGHTS, "normal"))
    assert not np.array_equal(one, two)
    assert (two[0, 0, :3] == np.float32([0.5, 0.25, 0.0])).all()  # uncovered corner
    with pytest.raises(TypeError, match="RenderSettings"):
        Viewer(pkg, 8, 8, {"supersample": 1}, ctx=gl_ctx)


# --------------------------------------------------------------------------- orientation


@pytest.mark.gl
def test_coverage_matches_the_projected_quad(gl_ctx, tmp_path):
    """Row 0 of the image is the top: the oblique quad's trapezoid lands where the
    camera's projection puts it (a flipped readback would mirror it)."""
    pkg = make_package(tmp_path, bumpy_maps(), k_s=0.0)
    cam = oblique_camera(eye=(0.9, 1.6, 2.4))
    with Viewer(pkg, SIZE, SIZE, EXACT, ctx=gl_ctx) as viewer:
        alpha = viewer.render_rgba(cam, LIGHTS, "none")[..., 3]
    corners = project(cam, np.array([[-1, 0, -1], [1, 0, -1], [1, 0, 1], [-1, 0, 1.0]]))
    jj, ii = np.meshgrid(np.arange(SIZE) + 0.5, np.arange(SIZE) + 0.5)
    inside = np.ones(alpha.shape, dtype=bool)
    dist = np.full(alpha.shape, np.inf)  # distance of each pixel centre to the outline
    centre = corners.mean(0)
    for k in range(4):
        (x0, y0), (x1, y1) = corners[k], corners[(k + 1) % 4]

        def side(x, y, x0=x0, y0=y0, x1=x1, y1=y1):
            return (x1 - x0) * (y - y0) - (y1 - y0) * (x - x0)

        inside &= np.sign(side(jj, ii)) == np.sign(side(*centre))
        dist = np.minimum(dist, np.abs(side(jj, ii)) / math.hypot(x1 - x0, y1 - y0))
    mismatch = (alpha > 0) != inside
    assert inside.sum() > 0.2 * SIZE * SIZE
    assert (dist[mismatch] < 0.05).all(), f"{mismatch.sum()} pixels disagree away from edges"
    assert not np.array_equal(inside, inside[::-1])  # the test can see a vertical flip


@pytest.mark.gl
def test_uv_orientation_top_left_block(gl_ctx, tmp_path):
    """A bright block in the albedo's top-left texels (uv near (0, 0), i.e. world
    x, z near -1 on make_quad) shows up at the projection of that world point."""
    res = 16
    maps = bumpy_maps(res, flat=True)
    albedo = torch.full((res, res, 3), 0.02)
    albedo[:4, :4] = 1.0  # rows 0..3 = v in [0, 0.25], cols 0..3 = u in [0, 0.25]
    maps.albedo = albedo
    pkg = make_package(tmp_path, maps, k_s=0.0)
    cam = oblique_camera(eye=(0.7, 2.4, 1.6))
    lights = [PointLight([0.0, 3.0, 0.0], [9.0, 9.0, 9.0])]
    with Viewer(pkg, SIZE, SIZE, ctx=gl_ctx) as viewer:
        for tech in ("none", "normal", "parallax"):
            img = viewer.render(cam, lights, tech).mean(-1)
            bright = img > 0.5 * img.max()
            centres = project(cam, np.array([[-0.75, 0, -0.75], [0.75, 0, -0.75],
                                             [-0.75, 0, 0.75], [0.75, 0, 0.75]]))
            col, row = np.floor(centres).astype(int).T
            assert bright[row[0], col[0]], tech
            assert not bright[row[1:], col[1:]].any(), tech  # the mirrored candidates
            ii, jj = np.nonzero(bright)
            centroid = np.array([jj.mean() + 0.5, ii.mean() + 0.5])
            assert np.linalg.norm(centroid - centres[0]) < 1.5, (tech, centroid, centres[0])


# --------------------------------------------------------------------------- shading


def point_light_radiance(p, n, n_geo, view, lights, params) -> torch.Tensor:
    """``Σ f(n, l, v) E max(n·l, 0)`` of point lights, ``l`` above ``n_geo`` (on the quad
    the interpolated and the face normal), lambert_ggx with ``params``."""
    out = torch.zeros_like(p)
    for lt in lights:
        d = torch.tensor(lt.position, dtype=p.dtype) - p
        d2 = (d * d).sum(-1, keepdim=True)
        l = d / d2.sqrt()
        e = torch.tensor(lt.intensity, dtype=p.dtype) / (lt.kc + lt.kl * d2.sqrt()
                                                         + lt.kq * d2)
        f = lambert_ggx(n, l, view, **params)
        cos = (n * l).sum(-1, keepdim=True).clamp_min(0.0)
        above = (n_geo * l).sum(-1, keepdim=True) > 0
        out = out + torch.where(above, f * e * cos, torch.zeros_like(f))
    return out


def reference_pixels(pkg: Package, cam: Camera, lights: list[PointLight], technique: str
                     ) -> np.ndarray:
    """Independent per-pixel-centre evaluation on the quad: ray/plane hit, bilinear
    clamp lookups, TBN from the mesh's tangent (B = w·N×T), the quad's constant
    surface metric P = diag(1/|∂p/∂u|, −1/|∂p/∂v|), lambert_ggx per light."""
    mesh = pkg.mesh
    t = mesh.tangents[0, :3].double()
    w = float(mesh.tangents[0, 3])
    n_geo = mesh.normals[0].double()
    b = w * torch.linalg.cross(n_geo, t)
    assert torch.allclose(b, torch.tensor([0.0, 0.0, -1.0], dtype=b.dtype))  # +Y is -z
    p, uv0 = plane_hits(cam)
    p = torch.from_numpy(p)
    uv = torch.from_numpy(uv0)
    eye = torch.from_numpy(cam.position)
    view = torch.nn.functional.normalize(eye - p, dim=-1)
    maps = {k: v.double() for k, v in pkg.maps.items()}
    if technique == "parallax":
        h = sample(maps["height"], uv, filter="linear", wrap="clamp")
        vt = torch.stack([(view * t).sum(-1), (view * b).sum(-1)], -1)
        su, sv = pkg.uv_scale
        off = h * pkg.height_scale * vt
        uv = uv + torch.stack([off[..., 0] / su, -off[..., 1] / sv], -1)
    albedo = sample(maps["albedo"], uv, filter="linear", wrap="clamp")
    rough = sample(maps["roughness"], uv, filter="linear", wrap="clamp")
    if technique == "none":
        n = n_geo.expand_as(p)
    else:
        nt = torch.nn.functional.normalize(sample(maps["normal"], uv, filter="linear",
                                                  wrap="clamp"), dim=-1)
        n = torch.nn.functional.normalize(nt[..., :1] * t + nt[..., 1:2] * b
                                          + nt[..., 2:3] * n_geo, dim=-1)
    params = {"albedo": albedo, "roughness": rough, "k_s": pkg.constants["k_s"]}
    return point_light_radiance(p, n, n_geo.expand_as(p), view, lights, params).numpy()


@pytest.mark.gl
@pytest.mark.parametrize("technique", ["none", "normal", "parallax"])
def test_shading_matches_lambert_ggx_per_pixel(gl_ctx, tmp_path, technique):
    pkg = make_package(tmp_path, bumpy_maps(32), k_s=0.35)
    cam = oblique_camera(48, eye=(0.5, 1.9, 1.7))
    lights = [PointLight([0.7, 1.4, 0.9], [3.0, 3.0, 3.0]),
              PointLight([-0.9, 1.0, -0.4], [1.0, 1.5, 2.0], kc=0.5, kl=0.3, kq=0.8),
              # below the plane: dark although tilted mapped normals face it
              PointLight([1.6, -0.1, 0.0], [3.0, 3.0, 3.0])]
    with Viewer(pkg, 48, 48, EXACT, ctx=gl_ctx) as viewer:
        rgba = viewer.render_rgba(cam, lights, technique)
    ref = reference_pixels(pkg, cam, lights, technique)
    mask = interior(rgba[..., 3])
    assert mask.sum() > 500
    got, want = rgba[..., :3][mask], ref[mask]
    assert want.max() > 0.05
    np.testing.assert_allclose(got, want, rtol=3e-3, atol=3e-4 * want.max())


def albedo_readback(ctx, pkg: Package, cam: Camera, technique: str) -> np.ndarray:
    """``[H, W, 4]``: with model ``lambert``, one classic ambient light of radiance 1 and
    no other light, each pixel centre shows the albedo at the uv the technique used."""
    settings = RenderSettings(supersample=1, ambient="classic", texture=BILINEAR)
    with Viewer(pkg, cam.width, cam.height, settings, ctx=ctx) as viewer:
        return viewer.render_rgba(cam, [AmbientLight([1.0, 1.0, 1.0])], technique)


@pytest.mark.gl
def test_parallax_offset_direction_and_size(gl_ctx, tmp_path):
    """With height 1 everywhere the texture shifts by ``height_scale · V.xy`` (world),
    i.e. toward the viewer: read the uv actually used back from a ramp albedo."""
    res = 32
    u, v = texel_grid(res)
    maps = bumpy_maps(res, flat=True).as_dict()
    del maps["roughness"]
    maps["albedo"] = torch.stack([0.1 + 0.8 * u, 0.1 + 0.8 * v, torch.full_like(u, 0.5)], -1)
    maps["height"] = torch.ones(res, res, 1)
    scale = 0.2
    pkg = make_package(tmp_path, maps, height_scale=scale, model="lambert")
    cam = oblique_camera(48, eye=(1.1, 1.5, 1.6))
    img = albedo_readback(gl_ctx, pkg, cam, "parallax")
    used = (img[..., :2] - 0.1) / 0.8
    np.testing.assert_allclose(img[..., 2][img[..., 3] > 0], 0.5, atol=1e-6)
    p, uv0 = plane_hits(cam)
    view = cam.position - p
    view /= np.linalg.norm(view, axis=-1, keepdims=True)
    # tangent +x, bitangent -z on make_quad, |dp/du| = |dp/dv| = 2:
    # du = s·V.x / 2, dv = -s·(V·B) / 2 = s·V.z / 2 — the world shift toward the eye
    want = uv0 + scale / 2 * np.stack([view[..., 0], view[..., 2]], -1)
    lo, hi = 0.6 / res, 1 - 0.6 / res  # inside the ramp (no clamping)
    mask = interior(img[..., 3]) & (want > lo).all(-1) & (want < hi).all(-1)
    assert mask.sum() > 300
    shift = np.linalg.norm(want - uv0, axis=-1)[mask]
    assert shift.min() > 0.02
    np.testing.assert_allclose(used[mask], want[mask], atol=2e-3)


@pytest.mark.gl
def test_parallax_uses_the_surface_metric_per_fragment(gl_ctx, tmp_path):
    """On a uv sphere ``|∂p/∂u|`` shrinks toward the poles: the viewer's parallax uv
    (read back from a ramp albedo) is :func:`invrender.mapping.techniques.parallax_uv`
    with the interpolated :func:`~invrender.mapping.metric.vertex_uv_metric` at each
    pixel centre, and far from what one global uv scale gives."""
    res = 64
    u, v = texel_grid(res)
    h = (0.5 + 0.5 * torch.sin(2 * math.pi * 3 * u) * torch.sin(math.pi * v))[..., None]
    flat = torch.zeros(res, res, 3)
    flat[..., 2] = 1.0
    maps = {"albedo": torch.stack([0.05 + 0.9 * u, 0.05 + 0.9 * v, torch.full_like(u, 0.5)],
                                  -1), "height": h, "normal": flat}
    mesh, scale = uv_sphere(), 0.15
    pkg = make_package(tmp_path, maps, height_scale=scale, mesh=mesh, model="lambert")
    cam = oblique_camera(64, eye=(0.6, 1.6, 1.5))
    img = albedo_readback(gl_ctx, pkg, cam, "parallax")
    used = (img[..., :2] - 0.05) / 0.9
    # the torch twin at the pixel centres
    m = pkg.mesh
    gb = build_gbuffer(m, cam, 1)
    metric = gb.interpolate(vertex_uv_metric(m), m.faces).view(-1, 2, 2)
    height = pkg.maps["height"]
    query = SurfaceQuery(gb.uv, gb.frame, gb.view_dir, lambda x: x,
                         lambda x: sample(height, x, filter="linear", wrap="clamp"),
                         metric, scale)
    want = np.full((64 * 64, 2), np.nan)
    want[gb.pixel.numpy()] = parallax_uv(query).numpy()
    want = want.reshape(64, 64, 2)
    su, sv = pkg.uv_scale
    globally = np.full((64 * 64, 2), np.nan)
    global_p = torch.tensor([[1 / su, 0.0], [0.0, -1 / sv]]).expand_as(metric)
    globally[gb.pixel.numpy()] = parallax_uv(dataclasses.replace(
        query, uv_per_world=global_p)).numpy()
    globally = globally.reshape(64, 64, 2)
    lo, hi = 1.0 / res, 1 - 1.0 / res
    ok = interior(img[..., 3]) & np.isfinite(want).all(-1)
    ok &= ((want > lo) & (want < hi)).all(-1) & ((globally > lo) & (globally < hi)).all(-1)
    assert ok.sum() > 400
    err = np.abs(used[ok] - want[ok]).max(-1)
    assert np.quantile(err, 0.99) < 2e-3, float(err.max())
    global_err = np.abs(used[ok] - globally[ok]).max(-1)
    assert np.quantile(global_err, 0.9) > 10 * np.quantile(err, 0.9)


# --------------------------------------------------------------------------- PyTorch


@pytest.mark.gl
def test_viewer_matches_pytorch_render(gl_ctx, tmp_path):
    pkg = make_package(tmp_path, bumpy_maps(64), k_s=0.3)
    cam = oblique_camera(SIZE)
    settings = RenderSettings(supersample=2, texture=BILINEAR)
    with Viewer(pkg, SIZE, SIZE, settings, ctx=gl_ctx) as viewer:
        rgba = viewer.render_rgba(cam, LIGHTS, "normal")
    with torch.no_grad():
        ref = torch_render(pkg.mesh, cam, LIGHTS, pkg.material, torch_maps(pkg),
                           settings).numpy()
    assert ref.shape == (SIZE, SIZE, 4)
    assert (ref[..., 3] > 0).mean() > 0.2
    psnr = psnr_peak(rgba, ref)
    print(f"viewer vs invrender.render.image.render: PSNR {psnr:.2f} dB")
    assert psnr >= 40.0


@pytest.mark.gl
@pytest.mark.parametrize("wrap", ["repeat", "mirror", "clamp", "border"])
def test_texture_wrap_modes_match_pytorch(gl_ctx, tmp_path, wrap):
    """uv over [−0.5, 1.5]² on the quad: the maps wrap as ``settings.texture.wrap`` says
    on both sides (GL_REPEAT, GL_MIRRORED_REPEAT, GL_CLAMP_TO_EDGE, GL_CLAMP_TO_BORDER)."""
    quad = make_quad(2.0)
    tiled = Mesh.from_arrays(quad.positions, quad.faces, 2.0 * quad.uvs - 0.5, quad.normals)
    maps = bumpy_maps(16, flat=True)
    u, v = texel_grid(16)
    maps.albedo = torch.stack([0.1 + 0.8 * u, 0.2 + 0.7 * v ** 2, 0.5 + 0.4 * u * v], -1)
    pkg = make_package(tmp_path, maps, k_s=0.0, mesh=tiled)
    cam = oblique_camera(48, eye=(0.2, 2.6, 0.9))
    settings = RenderSettings(texture=TextureFilter(mip="none", wrap=wrap))
    with Viewer(pkg, 48, 48, settings, ctx=gl_ctx) as viewer:
        got = viewer.render_rgba(cam, LIGHTS, "normal")
    with torch.no_grad():
        want = torch_render(pkg.mesh, cam, LIGHTS, pkg.material, torch_maps(pkg),
                            settings).numpy()
    psnr = psnr_peak(got, want)
    print(f"wrap {wrap}: viewer vs torch render PSNR {psnr:.2f} dB")
    assert psnr >= 60.0
    if wrap != "clamp":  # the modes are told apart
        with Viewer(pkg, 48, 48, RenderSettings(texture=BILINEAR), ctx=gl_ctx) as viewer:
            clamped = viewer.render_rgba(cam, LIGHTS, "normal")
        assert psnr_peak(clamped, want) < psnr - 20


@pytest.mark.gl
def test_mipmaps_prefilter_a_minified_view(gl_ctx, tmp_path):
    """A fine pattern seen from afar (about 7 texels per pixel): without mipmaps the
    viewer aliases exactly as the torch side with ``mip="none"`` (bilinear at level 0);
    isotropic ``"nearest"`` / ``"linear"`` (GL_LINEAR_MIPMAP_NEAREST / _LINEAR) match the
    torch renderer's mip modes; with anisotropy (GL's own filter: llvmpipe runs an EWA
    filter) the image is close to the torch renderer's prefiltered one and far from the
    aliased one."""
    res = 128
    i = torch.arange(res, dtype=torch.float32)
    pattern = 0.5 + 0.5 * torch.cos(2 * math.pi * i[:, None] / 5) * torch.cos(
        2 * math.pi * i[None, :] / 7)
    maps = bumpy_maps(res, flat=True)
    maps.albedo = (0.1 + 0.8 * pattern)[..., None].expand(res, res, 3).contiguous()
    pkg = make_package(tmp_path, maps, k_s=0.0)
    cam = oblique_camera(32, eye=(0.4, 2.5, 2.6))
    lights = [PointLight([0.0, 3.0, 1.0], [9.0, 9.0, 9.0])]
    got, want = {}, {}
    for key in (("none", 1), ("nearest", 1), ("linear", 1), ("linear", 16)):
        texture = TextureFilter(mip=key[0], max_anisotropy=key[1])
        settings = RenderSettings(supersample=1, texture=texture)
        with Viewer(pkg, 32, 32, settings, ctx=gl_ctx) as viewer:
            got[key] = viewer.render_rgba(cam, lights, "none")
        with torch.no_grad():
            want[key] = torch_render(pkg.mesh, cam, lights, pkg.material, torch_maps(pkg),
                                     settings).numpy()
    mask = interior(got["none", 1][..., 3])
    assert mask.sum() > 100

    def mean_diff(a, b):
        return float(np.abs(a - b)[mask].mean())

    peak = float(want["none", 1][..., :3].max())
    np.testing.assert_allclose(got["none", 1][mask], want["none", 1][mask], rtol=0,
                               atol=1e-4 * peak)
    # the mip modes are told apart, and each matches its torch twin far more closely
    # (isotropic linear: up to llvmpipe's approximate log2 in the level choice)
    modes_apart = mean_diff(got["nearest", 1], got["linear", 1])
    assert modes_apart > 5e-5 * peak
    for key in (("nearest", 1), ("linear", 1)):
        assert mean_diff(got[key], want[key]) < 0.5 * modes_apart, key
    aliased = mean_diff(got["none", 1], want["linear", 16])
    prefiltered = mean_diff(got["linear", 16], want["linear", 16])
    print(f"mean |viewer - torch prefiltered|: anisotropic {prefiltered:.5f}, "
          f"no mipmaps {aliased:.5f}")
    assert prefiltered < 0.2 * aliased


# --------------------------------------------------------------------------- outputs


@pytest.mark.gl
def test_view_package_writes_screenshots_and_timings(gl_ctx, tmp_path):
    pkg_dir = tmp_path / "pkg"
    export_package(pkg_dir, make_quad(2.0), bumpy_maps(32), Material(MODEL, {"k_s": 0.3}), 0.1)
    out = tmp_path / "view"
    cam = oblique_camera(48)
    written = view_package(pkg_dir, cam, LIGHTS, out, timing_frames=1)
    assert set(written) == {*DEFAULT_TECHNIQUES, "info"}
    for tech in DEFAULT_TECHNIQUES:
        png, exr = out / f"{tech}.png", out / f"{tech}.exr"
        assert written[tech] == png and png.is_file() and exr.is_file()
        lin = read_exr(exr)
        assert lin.shape == (48, 48, 3) and lin.max() > 0
        srgb = read_png(png)[..., :3]
        assert np.abs(srgb - linear_to_srgb(lin)).max() <= 0.5 / 255 + 1e-6
    info = read_json(written["info"])
    assert set(info["ms_per_frame"]) == set(DEFAULT_TECHNIQUES)
    assert all(ms > 0 for ms in info["ms_per_frame"].values())
    assert info["width"] == 48 and info["supersample"] == 2 and info["device"]
    assert info["model"] == MODEL and info["alpha_mode"] == "opaque"
    assert info["lightmap"] is False and info["texture"]["mip"] == "linear"
    # several cameras: one file per camera; the size is the first camera's
    two = view_package(pkg_dir, [oblique_camera(24), oblique_camera(48, eye=(-1, 2, 1))],
                       LIGHTS, tmp_path / "two", techniques=("normal",),
                       settings=RenderSettings(supersample=1), timing_frames=1)
    assert set(two) == {"normal_000", "normal_001", "info"}
    assert read_exr(tmp_path / "two" / "normal_001.exr").shape == (24, 24, 3)
    assert read_json(two["info"])["supersample"] == 1


@pytest.mark.gl
def test_user_errors_are_one_line(gl_ctx, tmp_path):
    pkg = make_package(tmp_path, bumpy_maps(16))
    cam = oblique_camera(16)
    with Viewer(pkg, 16, 16, ctx=gl_ctx, max_lights=2) as viewer:
        with pytest.raises(InvrenderError, match="none, normal, parallax") as e:
            viewer.render(cam, LIGHTS, "pom_magic")
        assert "\n" not in str(e.value)
        with pytest.raises(InvrenderError, match="max_lights=4"):
            viewer.render(cam, LIGHTS * 2, "normal")
        assert viewer.render(cam, [], "normal").max() == 0  # no light: black
    with pytest.raises(InvrenderError, match="technique"):
        view_package(tmp_path / "pkg", cam, LIGHTS, tmp_path / "v", techniques=("bogus",))
    with pytest.raises(InvrenderError, match="export"):
        view_package(tmp_path / "missing", cam, LIGHTS, tmp_path / "v")


@pytest.mark.gl
def test_view_skips_parallax_without_relief(gl_ctx, tmp_path):
    """No height relief: the parallax screenshot is drawn with normal mapping (the same
    image, no height-field work) and view.json says so; with relief nothing is skipped."""
    cam = oblique_camera(32)
    flat_dir = tmp_path / "flat"
    export_package(flat_dir, make_quad(2.0), bumpy_maps(32, zero_height=True),
                   Material(MODEL, {"k_s": 0.3}), 0.1)
    assert not has_relief(load_package(flat_dir))
    written = view_package(flat_dir, cam, LIGHTS, tmp_path / "v_flat",
                           techniques=("normal", "parallax"), timing_frames=1)
    info = read_json(written["info"])
    assert "parallax" in info["skipped"]
    np.testing.assert_array_equal(read_exr(tmp_path / "v_flat" / "parallax.exr"),
                                  read_exr(tmp_path / "v_flat" / "normal.exr"))
    bumpy_dir = tmp_path / "bumpy"
    export_package(bumpy_dir, make_quad(2.0), bumpy_maps(32), Material(MODEL, {"k_s": 0.3}),
                   0.1)
    assert has_relief(load_package(bumpy_dir))
    info = read_json(view_package(bumpy_dir, cam, LIGHTS, tmp_path / "v_bumpy",
                                  techniques=("parallax",), timing_frames=1)["info"])
    assert "skipped" not in info


# --------------------------------------------------------------------------- window


def test_run_window_without_a_display_says_use_screenshots(monkeypatch, tmp_path):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(InvrenderError, match="offscreen screenshots") as e:
        run_window(tmp_path, oblique_camera(16), LIGHTS)
    assert "\n" not in str(e.value)


def test_run_window_without_glfw_says_how_to_install(monkeypatch, tmp_path):
    monkeypatch.setenv("DISPLAY", ":12345")
    monkeypatch.setitem(sys.modules, "glfw", None)  # import glfw → ImportError
    with pytest.raises(InvrenderError, match="pip install glfw"):
        run_window(tmp_path, oblique_camera(16), LIGHTS)


_WINDOW_SCRIPT = """
import sys, json, numpy as np
from invrender.scene.camera import Camera
from invrender.scene.lights import PointLight
from invrender.viewer import run_window
a = json.loads(sys.argv[1])
cam = Camera(np.array(a['c2w']), *a['intr'])
lights = [PointLight(**d) for d in a['lights']]
info = run_window(a['pkg'], cam, lights, technique='parallax', max_frames=3,
                  screenshot_path=a['shot'])
print(json.dumps(info))
"""


@pytest.mark.gl
def test_run_window_shows_the_offscreen_image(gl_ctx, tmp_path, x_display):
    """A real window (the display, or an Xvfb started by the ``x_display`` fixture)
    shows what the offscreen path renders. The window runs in a subprocess (Mesa
    refuses a GLX context in a process that already holds an EGL one, as this test
    process does)."""
    pytest.importorskip("glfw", reason="the window test needs the glfw package "
                                       "(scripts/setup.sh installs it)")
    pkg_dir = tmp_path / "pkg"
    export_package(pkg_dir, make_quad(2.0), bumpy_maps(32), Material(MODEL, {"k_s": 0.3}), 0.1)
    cam = oblique_camera(48)  # looks at the quad's centre, as the window's orbit does
    shot = tmp_path / "window.png"
    args = {"c2w": cam.camera_to_world.tolist(),
            "intr": [cam.width, cam.height, cam.fl_x, cam.fl_y, cam.cx, cam.cy],
            "lights": [{"position": lt.position, "intensity": lt.intensity} for lt in LIGHTS],
            "pkg": str(pkg_dir), "shot": str(shot)}
    proc = subprocess.run([sys.executable, "-c", _WINDOW_SCRIPT, json.dumps(args)],
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-2000:]
    info = json.loads(proc.stdout.strip().splitlines()[-1])
    assert info["frames"] == 3 and info["ms_per_frame"] > 0
    assert info["overlay"][0].startswith("parallax  ") and " ms (" in info["overlay"][0]
    with Viewer(load_package(pkg_dir), 48, 48, ctx=gl_ctx) as viewer:
        want = linear_to_srgb(viewer.render(cam, LIGHTS, "parallax"))
    got = read_png(shot)[..., :3]
    assert got.shape == want.shape
    assert np.abs(got - want).max() <= 2.5 / 255
