"""Displaced ground truth: ``scene.surface = "displaced"`` renders the height as real
geometry (a subdivided, displaced mesh, no normal map), and the dataset records it.

1. A tiny ``render_stage`` with ``surface: displaced`` writes ``"surface"`` and
   ``"displacement"`` into ``transforms.json``, keeps the base mesh, and reads back.
2. A raised plateau with a red top, rendered both ways: at a grazing camera the
   displaced top is lifted in the image (parallax) and its silhouette grows; head-on
   the red top lands on the same pixels and the mean radiance agrees (the two paths
   share the lighting and uv conventions).
3. ``"surface"`` in ``transforms.json``: a wrong value is a one-line error naming the
   key and the allowed values; a dataset without the key is ``"normal_map"``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from invrender.config import SceneConfig, load_config
from invrender.data.dataset import SURFACES, read_dataset, write_transforms
from invrender.data.mitsuba_scene import RenderJob, render_frames, render_masks
from invrender.errors import InvrenderError
from invrender.io import write_exr
from invrender.mapping.height import normal_from_height
from invrender.mapping.metric import texel_metric
from invrender.pipeline import render_stage, render_surface
from invrender.scene import Camera, PointLight, look_at, make_quad
from invrender.scene.mesh import load_mesh, save_obj
from invrender.shading import DEFAULT_MODEL, Material
from tests import mitsuba_utils

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "displaced.yaml"
RES = 32
HEIGHT_SCALE = 0.15
RED = (0.7, 0.1, 0.1)


@pytest.fixture(scope="module")
def mi():
    return mitsuba_utils.require_mitsuba()


# --------------------------------------------------------------------------- the stage


@pytest.mark.mitsuba
def test_displaced_render_stage_records_the_surface(mi, tmp_path, tiny_overrides):
    cfg = load_config(CONFIG, tiny_overrides + ["render.views=2"])
    assert cfg.scene.surface == "displaced"
    out = tmp_path / "ds"
    info = render_stage(cfg, out, log=lambda *_: None)
    d = json.loads((out / "transforms.json").read_text())
    assert d["surface"] == "displaced"
    disp = d["displacement"]
    # 16 x 16 maps over one quad edge: 4 splits bring every edge to one texel.
    assert disp == {"levels": 4, "faces": 2 * 4 ** 4, "height_scale": cfg.scene.height_scale,
                    "bias": 0.0}
    assert info["surface"] == "displaced" and info["displacement"] == disp
    ds = read_dataset(out)
    assert ds.surface == "displaced" and ds.displacement == disp
    # The dataset's mesh is the base quad, and the true maps are all there.
    assert load_mesh(ds.mesh_path).num_faces == 2
    assert set(ds.maps) >= {"albedo", "roughness", "height", "normal"}
    img = ds.load_image(0)
    assert img.shape == (32, 32, 3) and float(img.max()) > 0.0


# --------------------------------------------------------------------------- the images


def plateau_maps(mesh) -> dict[str, torch.Tensor]:
    """A square plateau (height 1, smooth 3-texel flanks) in the middle of a flat
    ``RES²`` map, red on top, grey elsewhere; the normal map derived from the height."""
    t = (torch.arange(RES) + 0.5) / RES
    ramp = lambda x: torch.clamp((0.25 - (x - 0.5).abs()) * RES / 3, 0, 1)  # noqa: E731
    r = ramp(t)
    s = r * r * (3 - 2 * r)
    height = (s[:, None] * s[None, :])[..., None]
    albedo = torch.full((RES, RES, 3), 0.3)
    top = height[..., 0] > 0.999
    albedo[top] = torch.tensor(RED)
    metric = texel_metric(mesh, (RES, RES))
    return {"albedo": albedo, "roughness": torch.full((RES, RES, 1), 0.5),
            "height": height, "normal": normal_from_height(height, HEIGHT_SCALE, metric)}


def red_weight(img: np.ndarray) -> np.ndarray:
    """How red each pixel is, independent of its brightness (0 on grey and black)."""
    s = img.sum(-1)
    return np.clip(np.where(s > 1e-6, (img[..., 0] - img[..., 1]) / np.maximum(s, 1e-12),
                            0.0) / 0.6, 0.0, 1.0)


def centroid(weight: np.ndarray) -> np.ndarray:
    rows, cols = np.indices(weight.shape)
    w = weight.sum()
    return np.array([((cols + 0.5) * weight).sum() / w, ((rows + 0.5) * weight).sum() / w])


@pytest.fixture(scope="module")
def both_surfaces(mi):
    """``{camera: {surface: (image, mask)}}`` for a grazing and a head-on camera."""
    mesh = make_quad()
    maps = plateau_maps(mesh)
    material = Material.of(DEFAULT_MODEL, k_s=0.0)
    el = np.radians(15.0)
    cams = {"grazing": Camera.from_fov(look_at([0.0, 2.5 * np.sin(el), 2.5 * np.cos(el)]),
                                       64, 64, 50.0),
            "head_on": Camera.from_fov(look_at([0.0, 3.0, 0.0]), 64, 64, 45.0)}
    light = PointLight([0.0, 4.0, 0.3], [16.0, 16.0, 16.0])  # overhead: few shadows
    out: dict[str, dict] = {name: {} for name in cams}
    for surface in SURFACES:
        sc = SceneConfig(map_resolution=RES, height_scale=HEIGHT_SCALE, surface=surface)
        shown, shown_maps, keys = render_surface(sc, mesh, maps)
        assert keys["surface"] == surface
        assert ("normal" in shown_maps) == (surface == "normal_map")
        cam_list = list(cams.values())
        jobs = [RenderJob(i, [light]) for i in range(len(cam_list))]
        images = render_frames(shown, shown_maps, material, cam_list, jobs, spp=16, seed=3)
        masks = render_masks(shown, cam_list, spp=16, seed=3)
        for name, img, mask in zip(cams, images, masks, strict=True):
            out[name][surface] = (img, mask)
    return out


@pytest.mark.mitsuba
def test_displaced_differs_at_a_grazing_camera(both_surfaces):
    (flat, flat_mask), (disp, disp_mask) = (both_surfaces["grazing"][s] for s in SURFACES)
    rf, rd = red_weight(flat), red_weight(disp)
    assert rf.sum() > 20 and rd.sum() > 20  # the red top is visible both ways
    shift = centroid(rf) - centroid(rd)
    # The top sits HEIGHT_SCALE above the quad: about 4.5 px higher in this image.
    assert abs(shift[0]) < 0.5, shift
    assert shift[1] > 2.0, shift
    # The plateau sticks out of the plane: the displaced silhouette covers more.
    assert disp_mask.sum() > flat_mask.sum() + 3.0


@pytest.mark.mitsuba
def test_displaced_agrees_head_on(both_surfaces):
    (flat, flat_mask), (disp, disp_mask) = (both_surfaces["head_on"][s] for s in SURFACES)
    rf, rd = red_weight(flat), red_weight(disp)
    assert rf.sum() > 50
    # Same albedo placement: the centred red top stays put (it only grows by the
    # perspective of its height), and the quad covers the same pixels.
    assert np.linalg.norm(centroid(rf) - centroid(rd)) < 0.5
    assert abs(float(disp_mask.sum() - flat_mask.sum())) < 0.01 * flat_mask.sum()
    mf, md = float(flat.mean()), float(disp.mean())
    assert abs(md - mf) < 0.05 * mf, (mf, md)


# --------------------------------------------------------------------------- the format


def tiny_dataset(root, **keys) -> dict:
    """A one-frame dataset in the documented format; ``keys`` are extra top-level keys.
    Returns its ``transforms.json`` as a dict."""
    write_exr(root / "images/000.exr", np.zeros((8, 8, 3), np.float32))
    save_obj(make_quad(), root / "mesh.obj")
    frame = {"file_path": "images/000.exr",
             "transform_matrix": look_at([0.0, 3.0, 1.0]).tolist(),
             "lights": [PointLight([0.0, 2.0, 0.0], [5.0, 5.0, 5.0]).to_json()]}
    write_transforms(root, [frame], "mesh.obj", Material.of(DEFAULT_MODEL), 0.02,
                     {"train": [0], "test": []},
                     extra={"camera_angle_x": 0.7, "w": 8, "h": 8, **keys})
    return json.loads((root / "transforms.json").read_text())


def test_a_dataset_without_surface_is_normal_map(tmp_path):
    d = tiny_dataset(tmp_path)
    assert "surface" not in d
    ds = read_dataset(tmp_path)
    assert ds.surface == "normal_map" and ds.displacement is None


def test_a_wrong_surface_is_a_one_line_error(tmp_path):
    tiny_dataset(tmp_path, surface="bumpy")
    with pytest.raises(InvrenderError) as e:
        read_dataset(tmp_path)
    msg = str(e.value)
    assert "\n" not in msg
    assert "'surface'" in msg and "'bumpy'" in msg
    assert all(s in msg for s in SURFACES)


def test_a_wrong_surface_in_the_config_is_a_one_line_error():
    with pytest.raises(InvrenderError) as e:
        load_config(None, ["scene.surface=bumpy"])
    msg = str(e.value)
    assert "\n" not in msg and "scene.surface" in msg
    assert all(s in msg for s in SURFACES)
    with pytest.raises(InvrenderError, match="displacement_texels_per_edge"):
        load_config(None, ["scene.displacement_texels_per_edge=0"])
