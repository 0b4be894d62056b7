"""The fit's re-rasterizing path (camera and vertex refinement) and its caching rule."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from invrender.config import FitConfig, GeometryConfig, StopConfig
from invrender.data.dataset import Dataset, read_dataset
from invrender.data.procedural import procedural_maps
from invrender.fit.geometry import (
    GeometryParams,
    ViewTarget,
    mesh_edges,
    perturb_camera_poses,
    pose_delta,
    render_view,
    reprojection_error_px,
    texel_levels,
    uniform_laplacian,
)
from invrender.fit.loop import Fitter
from invrender.mapping.height import normal_from_height
from invrender.mapping.metric import texel_metric
from invrender.render import gbuffer as gbuffer_module
from invrender.render.core import texel_table
from invrender.render.gbuffer import build_gbuffer
from invrender.render.image import render as render_image
from invrender.scene import PointLight, orbit_cameras
from invrender.scene.lights import AmbientLight, RectangleLight
from invrender.scene.mesh import Mesh, load_mesh
from invrender.shading import DEFAULT_MODEL, Material, RenderSettings, TextureFilter

LIGHTS = [PointLight([1.7, 1.6, 1.1], [7.0, 7.0, 7.0]),
          RectangleLight([0.0, 2.0, 0.5], [0.3, 0.0, 0.0], [0.0, 0.2, 0.2], [2.0, 2.0, 2.0]),
          AmbientLight([0.1, 0.1, 0.1])]
MATERIAL = Material.of(DEFAULT_MODEL, k_s=0.2)
SETTINGS = RenderSettings(supersample=2, light_samples=16)


def fit_config(steps: int, geometry: GeometryConfig | None = None, **kw) -> FitConfig:
    return FitConfig(compile=False, stop=StopConfig(max_steps=steps, time_budget_s=0.0),
                     geometry=geometry or GeometryConfig(), **kw)


def maps_for(mesh: Mesh, res: int, height_scale: float, seed: int):
    metric = texel_metric(mesh, (res, res))
    return procedural_maps(res, lambda h: normal_from_height(h, height_scale, metric), seed=seed)


def render(mesh, maps, cam, lights, material, supersample, texture=None):
    """``[H, W, 3]`` of the direct renderer (the reference of the re-rasterized path)."""
    settings = RenderSettings(supersample=supersample, light_samples=16,
                              texture=texture or TextureFilter())
    return render_image(mesh, cam, lights, material, maps.as_dict(), settings)[..., :3]


def grid_mesh(n: int = 6) -> Mesh:
    """A gently curved ``n × n`` grid over ``[-1, 1]²`` (y up), uv over ``[0, 1]²``."""
    t = torch.linspace(-1, 1, n)
    z, x = torch.meshgrid(t, t, indexing="ij")
    y = 0.1 * torch.cos(1.5 * x) * torch.cos(1.5 * z)
    p = torch.stack([x, y, z], -1).reshape(-1, 3)
    uv = torch.stack([(x + 1) / 2, (z + 1) / 2], -1).reshape(-1, 2)
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, i * n + j + 1, (i + 1) * n + j, (i + 1) * n + j + 1
            faces += [[a, c, b], [b, c, d]]
    return Mesh.from_arrays(p, torch.tensor(faces), uv)


@pytest.fixture(scope="module")
def scene():
    mesh = grid_mesh()
    maps = maps_for(mesh, 32, 0.02, seed=1)
    cams = orbit_cameras(3, 3.4, [25.0, 60.0], 40, 40, 40.0, 10.0)
    return mesh, maps, cams


@pytest.mark.parametrize("mip", ["none", "linear"])
def test_rerasterized_render_equals_the_fixed_path_at_the_start(scene, mip):
    """Zero offsets: the differentiable path renders what the cached one does."""
    mesh, maps, cams = scene
    spec = MATERIAL.spec
    geo = GeometryParams(mesh, cams, vertices=True, poses=True)
    texture = TextureFilter(mip=mip)
    settings = RenderSettings(supersample=2, light_samples=16, texture=texture)
    levels = texel_levels(texel_table(maps.as_dict(), spec), (32, 32), mip)
    for c, cam in enumerate(cams):
        ref = render(mesh, maps, cam, LIGHTS, MATERIAL, 2, texture=texture)
        view = ViewTarget(cam, c, [LIGHTS], torch.zeros(1), torch.zeros(1))
        with torch.no_grad():
            img, cov = render_view(geo, view, levels, MATERIAL, settings)
        assert img.shape == (1, cam.height * cam.width, 3)
        assert cov.shape == (cam.height * cam.width,)
        err = float((img[0].view_as(ref) - ref).abs().max())
        assert err <= 2e-4 * float(ref.max())


def test_pose_and_vertex_gradients_match_finite_differences(scene):
    """Directional derivatives of a smooth image loss with respect to the rotation,
    translation and vertex offsets agree with central differences (interior pixels:
    coverage is held fixed, as the fit's loss mask does)."""
    mesh, maps, cams = scene
    spec = MATERIAL.spec
    cam = cams[1]
    levels = [lv.detach() for lv in texel_levels(texel_table(maps.as_dict(), spec), (32, 32),
                                                 "none")]
    geo = GeometryParams(mesh, [cams[0], cam], vertices=True, poses=True)
    view = ViewTarget(cam, 1, [LIGHTS[:1]], torch.zeros(1), torch.zeros(1))
    with torch.no_grad():
        _, cov0 = render_view(geo, view, levels, MATERIAL, SETTINGS)
    full = (cov0 >= 1.0).view(cam.height, cam.width)
    inner = full.clone()  # one pixel away from the silhouette: no sample crosses it
    inner[1:-1, 1:-1] &= full[:-2, 1:-1] & full[2:, 1:-1] & full[1:-1, :-2] & full[1:-1, 2:]
    inner[[0, -1]] = False
    inner[:, [0, -1]] = False
    inner = inner.view(-1)
    weights = torch.rand(int(inner.sum()), 3, generator=torch.Generator().manual_seed(0))

    def loss() -> torch.Tensor:
        img, _ = render_view(geo, view, levels, MATERIAL, SETTINGS)
        return (img[0][inner] * weights).sum()

    gen = torch.Generator().manual_seed(1)
    for param, eps in ((geo.rotation, 2e-4), (geo.translation, 2e-4), (geo.offset, 2e-4)):
        direction = torch.randn(param.shape, dtype=torch.float64, generator=gen)
        if param is not geo.offset:
            direction[0] = 0.0  # the first camera is the fixed reference
        geo.zero_grad()
        loss().backward()
        analytic = float((param.grad * direction).sum())
        with torch.no_grad():
            param += eps * direction
            up = float(loss())
            param -= 2 * eps * direction
            down = float(loss())
            param += eps * direction
        numeric = (up - down) / (2 * eps)
        assert math.isfinite(analytic)
        assert abs(analytic - numeric) <= 0.05 * abs(numeric) + 1e-3, (eps, analytic, numeric)
    assert float(geo.rotation.grad[0].abs().max()) == 0.0


def test_pose_delta_and_laplacian_basics():
    w = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
    t = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    m = pose_delta(w, t)
    r = m[:3, :3]
    assert torch.allclose(r @ r.T, torch.eye(3, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(m[:3, 3], t) and torch.allclose(m[3], torch.tensor([0., 0, 0, 1],
                                                                              dtype=m.dtype))
    assert torch.allclose(pose_delta(torch.zeros(3, dtype=torch.float64), torch.zeros(3,
                          dtype=torch.float64)), torch.eye(4, dtype=torch.float64))
    mesh = grid_mesh(4)
    edges = mesh_edges(mesh.faces)
    assert len(edges) == 3 * 9 + 3 + 3  # 9 quads' diagonal + sides of a 4×4 grid
    # the Laplacian of an affine field vanishes at interior vertices
    x = mesh.positions.double() @ torch.tensor([[1.0, 2.0], [0.0, 0.0], [3.0, -1.0]],
                                               dtype=torch.float64)
    lap = uniform_laplacian(x, edges)
    interior = [5, 6, 9, 10]
    assert float(lap[interior].abs().max()) < 1e-6  # float32 grid positions


def _count_rasterizations(monkeypatch) -> list[int]:
    calls = [0]
    real = gbuffer_module.rasterize

    def counting(*args, **kwargs):
        calls[0] += 1
        return real(*args, **kwargs)

    monkeypatch.setattr(gbuffer_module, "rasterize", counting)
    return calls


def _declared(root) -> Dataset:
    """The dataset as if it declared its (box) film: no reading of the silhouettes, whose
    coverage windows would add their own rasterizations at set-up."""
    return replace(read_dataset(root), film_declared=True)


def test_fixed_geometry_rasterizes_each_camera_once(synthetic_dataset, tmp_path, monkeypatch):
    calls = _count_rasterizations(monkeypatch)
    m = Fitter(_declared(synthetic_dataset), fit_config(4, eval_every=2),
               tmp_path / "fit").run(progress=False)
    assert m["cameras_rasterized"] == 3 and m["rasterizations"] == 3
    # one pass for the 2 train cameras, one for the held-out one, however many steps
    assert calls[0] == 2
    assert m["refined"] == []


def test_reading_the_film_rasterizes_at_set_up_only(synthetic_dataset, tmp_path, monkeypatch):
    calls = _count_rasterizations(monkeypatch)
    ds = read_dataset(synthetic_dataset)
    counts = []
    for steps in (2, 6):
        calls[0] = 0
        Fitter(ds, fit_config(steps, eval_every=2), tmp_path / f"fit{steps}").run(
            progress=False)
        counts.append(calls[0])
    assert counts[0] == counts[1] > 2  # the film's windows, then the two passes


def test_refinement_rasterizes_every_step(synthetic_dataset, tmp_path, monkeypatch):
    calls = _count_rasterizations(monkeypatch)
    ds = _declared(synthetic_dataset)
    cfg = fit_config(3, GeometryConfig(refine_cameras=True, test_pose_steps=4), eval_every=10)
    m = Fitter(ds, cfg, tmp_path / "fit").run(progress=False)
    # setup: 3 cameras (in 2 passes: train, held-out); each step: 2 train views;
    # held-out alignment: the test view once before and once per step; then train + test
    # views, twice (fitted and true maps)
    assert calls[0] == 2 + 3 * 2 + (1 + 4) + 2 * 3
    assert m["rasterizations"] == calls[0] + 1  # the count is of camera views
    assert m["refined"] == ["cameras"]
    rows = json.loads((tmp_path / "fit" / "cameras.json").read_text())["frames"]
    assert len(rows) == len(ds.frames)


def _quad_points() -> np.ndarray:
    g = np.linspace(-0.9, 0.9, 9)
    x, z = np.meshgrid(g, g)
    return np.stack([x.ravel(), np.zeros(x.size), z.ravel()], 1)


@pytest.mark.slow
def test_camera_refinement_recovers_perturbed_poses(tmp_path):
    """Cameras moved by ~0.6° and 1 % of the distance: refining them brings every train
    camera's reprojection error well below a tenth of a pixel and lowers the map errors,
    where the fixed-camera fit cannot."""
    from tests.synthetic import write_torch_dataset

    root = write_torch_dataset(tmp_path / "ds", map_res=32, image=48, views=4)
    true = perturb_camera_poses(root / "transforms.json", 0.01)
    ds = read_dataset(root)
    fixed = Fitter(ds, fit_config(100, eval_every=50), tmp_path / "fixed").run(progress=False)
    refined = Fitter(ds, fit_config(100, GeometryConfig(refine_cameras=True, lr=2e-3,
                                                        test_pose_steps=30), eval_every=50),
                     tmp_path / "refined").run(progress=False)
    rows = json.loads((tmp_path / "refined" / "cameras.json").read_text())["frames"]
    cam = ds.frames[0].camera
    train = set(ds.split["train"])
    before = {r["file_path"]: reprojection_error_px(
        cam, ds.frames[r["frame"]].camera.camera_to_world, true[r["file_path"]],
        _quad_points()) for r in rows}
    after = {r["file_path"]: reprojection_error_px(
        cam, np.array(r["transform_matrix"]), true[r["file_path"]], _quad_points())
        for r in rows}
    moved = [r["file_path"] for r in rows if r["frame"] in train and before[r["file_path"]] > 0]
    print(f"\nreprojection px before {[round(before[k], 3) for k in moved]}, after "
          f"{[round(after[k], 3) for k in moved]}; albedo RMSE fixed "
          f"{fixed['albedo_rmse']:.4f} refined {refined['albedo_rmse']:.4f}; PSNR train "
          f"{fixed['psnr_train']:.2f} -> {refined['psnr_train']:.2f}; PSNR test "
          f"{fixed['psnr_test']:.2f}, refined {refined['psnr_test_before_alignment']:.2f} "
          f"-> aligned {refined['psnr_test']:.2f}")
    assert moved and all(after[k] < 0.1 and after[k] < 0.3 * before[k] for k in moved)
    assert refined["albedo_rmse"] < 0.6 * fixed["albedo_rmse"]
    assert refined["psnr_train"] > fixed["psnr_train"] + 5.0
    # the held-out camera (moved too) is aligned with the maps frozen before scoring
    assert refined["psnr_test"] > refined["psnr_test_before_alignment"] + 3.0


def test_vertex_refinement_writes_the_refined_mesh(tmp_path):
    """A grid mesh fitted with refine_vertices: finite loss, the offsets move, and
    ``mesh.obj`` holds the refined positions with the original uvs."""
    from invrender.data.dataset import write_transforms
    from invrender.io import write_exr
    from invrender.scene.mesh import save_obj

    root = tmp_path / "ds"
    mesh = grid_mesh(5)
    maps = maps_for(mesh, 16, 0.0, seed=2)
    cams = orbit_cameras(3, 3.4, [40.0, 70.0], 32, 32, 40.0, 10.0)
    frames = []
    bumped = Mesh.from_arrays(mesh.positions + torch.tensor([0.0, 0.05, 0.0]), mesh.faces,
                              mesh.uvs)
    for c, cam in enumerate(cams):
        img = render(bumped, maps, cam, LIGHTS[:1], MATERIAL, 2).numpy()
        write_exr(root / f"images/{c}.exr", img)
        frames.append({"file_path": f"images/{c}.exr",
                       "transform_matrix": cam.camera_to_world.tolist(),
                       "lights": [LIGHTS[0].to_json()]})
    save_obj(mesh, root / "mesh.obj")
    write_transforms(root, frames, "mesh.obj", MATERIAL, 0.0, {"train": [0, 1], "test": [2]},
                     {}, extra={"camera_angle_x": math.radians(40.0), "w": 32, "h": 32})
    ds = read_dataset(root)
    cfg = fit_config(20, GeometryConfig(refine_vertices=True, lr=5e-3), eval_every=10,
                     map_resolution=16)
    m = Fitter(ds, cfg, tmp_path / "fit").run(progress=False)
    assert math.isfinite(m["psnr_train"]) and m["max_vertex_offset"] > 1e-3
    out = load_mesh(tmp_path / "fit" / "mesh.obj")
    assert out.positions.shape == mesh.positions.shape
    assert torch.allclose(out.uvs, mesh.uvs, atol=1e-6)
    assert float((out.positions - mesh.positions).abs().max()) > 1e-3


def _scaled_quad_dataset(root, scale: float, with_masks: bool):
    """Images and silhouettes of the quad scaled by ``scale``; the dataset's mesh is the
    unscaled quad (a geometry error the fit should correct)."""
    from invrender.data.dataset import write_transforms
    from invrender.io import write_exr
    from invrender.scene.mesh import make_quad, save_obj

    quad = make_quad()
    big = Mesh.from_arrays(quad.positions * scale, quad.faces, quad.uvs)
    maps = maps_for(quad, 16, 0.0, seed=3)
    cams = orbit_cameras(4, 3.4, [35.0, 65.0], 32, 32, 40.0, 10.0)
    frames = []
    for c, cam in enumerate(cams):
        write_exr(root / f"images/{c}.exr", render(big, maps, cam, LIGHTS[:1], MATERIAL,
                                                   2).numpy())
        frame = {"file_path": f"images/{c}.exr",
                 "transform_matrix": cam.camera_to_world.tolist(),
                 "lights": [LIGHTS[0].to_json()]}
        if with_masks:
            cov = build_gbuffer(big, cam, 8).coverage.view(cam.height, cam.width)
            write_exr(root / f"masks/{c}.exr", cov.numpy())
            frame["mask_path"] = f"masks/{c}.exr"
        frames.append(frame)
    save_obj(quad, root / "mesh.obj")
    write_transforms(root, frames, "mesh.obj", MATERIAL, 0.0,
                     {"train": [0, 1, 2], "test": [3]}, {},
                     extra={"camera_angle_x": math.radians(40.0), "w": 32, "h": 32})
    return quad.positions * scale


def test_silhouette_term_moves_the_outline_to_the_masks(tmp_path):
    """The quad is 6 % too small in the dataset: with the masks' silhouette term the
    refined corners land near the true ones; without masks they stay far."""
    errors = {}
    for with_masks in (False, True):
        root = tmp_path / f"ds{int(with_masks)}"
        true = _scaled_quad_dataset(root, 1.06, with_masks)
        ds = read_dataset(root)
        assert (ds.load_mask(0) is not None) == with_masks
        cfg = fit_config(60, GeometryConfig(refine_vertices=True, vertex_smoothness=0.0,
                                            lr=3e-3, silhouette_sigma=3e-4),
                         eval_every=60, map_resolution=16)
        Fitter(ds, cfg, tmp_path / f"fit{int(with_masks)}").run(progress=False)
        out = load_mesh(tmp_path / f"fit{int(with_masks)}" / "mesh.obj")
        errors[with_masks] = float((out.positions - true).norm(dim=-1).max())
    start = 0.06 * math.sqrt(2)
    print(f"\ncorner error: start {start:.4f}, without masks {errors[False]:.4f}, with "
          f"{errors[True]:.4f}")
    assert errors[True] < 0.3 * start
    assert errors[True] < 0.5 * errors[False]


def test_bad_masks_are_one_line_errors(tmp_path):
    from invrender.errors import InvrenderError
    from invrender.io import write_exr

    root = tmp_path / "ds"
    _scaled_quad_dataset(root, 1.0, True)
    write_exr(root / "masks/1.exr", np.full((32, 32), 2.0, np.float32))
    ds = read_dataset(root)
    with pytest.raises(InvrenderError, match=r"\[0, 1\]"):
        ds.load_mask(1)
    write_exr(root / "masks/1.exr", np.zeros((8, 8), np.float32))
    with pytest.raises(InvrenderError, match="8x8"):
        ds.load_mask(1)
    (root / "masks/2.exr").unlink()
    with pytest.raises(InvrenderError, match="mask not found"):
        read_dataset(root)
