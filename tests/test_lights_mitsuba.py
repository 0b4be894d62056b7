"""Images: the PyTorch renderer (:func:`invrender.render.image.render`) against
Mitsuba 3's ``direct`` integrator, for every light type on a sphere and on the quad,
and for the plugin-backed models through the dataset writer (``render_frames``).

PSNR is ``10 log10(peak² / MSE)`` over the whole 64×64 image, ``peak`` the maximum of
the Mitsuba image. Sample counts:

- point (both attenuations), directional: torch 8×8 sub-pixel samples; Mitsuba 256 spp
  (emitter sampling; the only noise is the pixel integral). Target ≥ 40 dB.
- rectangle, disk, sphere, box volume, sphere volume: torch 4×4 sub-pixel samples ×
  64 light samples (fixed 8×8 grid); Mitsuba 1024 spp, one emitter sample each.
  Target ≥ 35 dB.
- ambient (``constant`` emitter, Lambertian material so that ``L = ρ L_a`` is exact):
  torch 8×8; Mitsuba 256 spp with BSDF sampling; the background is the environment in
  both. Target ≥ 40 dB.

Measured figures are printed (``pytest -s``).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from invrender.data.mitsuba_scene import (
    RenderJob,
    emitter_dict,
    material_bsdf,
    mitsuba_mesh,
    render_frames,
    scene_points,
    sensor_dict,
)
from invrender.render.gbuffer import build_gbuffer
from invrender.render.image import render
from invrender.scene import lights as L
from invrender.scene.camera import Camera, look_at
from invrender.scene.mesh import Mesh, make_quad
from invrender.shading.models import DEFAULT_MODEL, Material
from invrender.shading.settings import RenderSettings
from tests import mitsuba_utils

pytestmark = [pytest.mark.mitsuba, pytest.mark.slow]

RES = 64


@pytest.fixture(scope="module")
def mi():
    return mitsuba_utils.require_mitsuba()


def uv_sphere(radius: float = 1.0, rings: int = 48, segments: int = 96) -> Mesh:
    """A UV sphere (``u`` around ``+y``, ``v`` from the top), outward normals."""
    th = torch.linspace(0, math.pi, rings + 1, dtype=torch.float64)
    ph = torch.linspace(0, 2 * math.pi, segments + 1, dtype=torch.float64)
    T, P = torch.meshgrid(th, ph, indexing="ij")
    n = torch.stack([torch.sin(T) * torch.cos(P), torch.cos(T), -torch.sin(T) * torch.sin(P)],
                    -1)
    uv = torch.stack([P / (2 * math.pi), T / math.pi], -1)
    w = segments + 1
    faces = []
    for i in range(rings):
        for j in range(segments):
            a, b, c, d = i * w + j, i * w + j + 1, (i + 1) * w + j, (i + 1) * w + j + 1
            if i != 0:
                faces.append([a, c, b])
            if i != rings - 1:
                faces.append([b, c, d])
    return Mesh.from_arrays((radius * n).reshape(-1, 3).numpy(), np.array(faces),
                            uv.reshape(-1, 2).numpy(), n.reshape(-1, 3).numpy())


@pytest.fixture(scope="module")
def scenes():
    return {"sphere": (uv_sphere(), Camera.from_fov(look_at([0.0, 1.2, 3.2]), RES, RES, 45.0)),
            "quad": (make_quad(2.0), Camera.from_fov(look_at([0.0, 2.6, 1.6]), RES, RES, 50.0))}


LIGHTS = {
    "point": L.PointLight([1.5, 2.5, 2.0], [8.0, 8.0, 8.0]),
    "point_attenuated": L.PointLight([1.5, 2.5, 2.0], [8.0, 8.0, 8.0], kc=1.0, kl=0.5, kq=0.3),
    "directional": L.DirectionalLight([-0.4, -1.0, -0.5], [2.0, 2.0, 2.0]),
    "rectangle": L.RectangleLight([0.0, 2.5, -0.5], [0.6, 0.0, 0.0], [0.0, 0.3, 0.5],
                                  [3.0, 3.0, 3.0]),
    "disk": L.DiskLight([-1.0, 2.2, 0.5], [0.4, -1.0, -0.2], 0.5, [3.0, 3.0, 3.0]),
    "sphere": L.SphereLight([1.2, 2.2, -0.8], 0.4, [4.0, 4.0, 4.0]),
    "box_volume": L.BoxVolumeLight([-1.0, 2.4, -0.5], [0.3, 0.2, 0.4], [6.0, 6.0, 6.0]),
    "sphere_volume": L.SphereVolumeLight([1.0, 2.3, 0.3], 0.4, [6.0, 6.0, 6.0]),
    "ambient": L.AmbientLight([0.5, 0.6, 0.7]),
}
SETTINGS = {  # name: (torch supersample, light samples, Mitsuba spp, PSNR target)
    "point": (8, 1, 256, 40.0), "point_attenuated": (8, 1, 256, 40.0),
    "directional": (8, 1, 256, 40.0), "ambient": (8, 1, 256, 40.0),
    "rectangle": (4, 64, 1024, 35.0), "disk": (4, 64, 1024, 35.0),
    "sphere": (4, 64, 1024, 35.0), "box_volume": (4, 64, 1024, 35.0),
    "sphere_volume": (4, 64, 1024, 35.0),
}
ALBEDO = (0.7, 0.5, 0.3)


def psnr(img: np.ndarray, ref: np.ndarray) -> float:
    mse = float(((img - ref) ** 2).mean())
    return float("inf") if mse == 0 else 10 * math.log10(float(ref.max()) ** 2 / mse)


def const_maps(values: dict) -> dict:
    out = {}
    for k, v in values.items():
        x = torch.as_tensor(v, dtype=torch.float32).reshape(-1)
        out[k] = x.expand(4, 4, x.shape[0]).clone()
    return out


def mitsuba_image(mi, mesh, camera, bsdf, light, spp, integrator) -> np.ndarray:
    scene = mi.load_dict({"type": "scene", "integrator": integrator,
                          "shape": mitsuba_mesh(mi, mesh, bsdf),
                          "light": emitter_dict(light, mi)})
    sensor = mi.load_dict(sensor_dict(mi, camera, spp, 0, points=scene_points(mesh, [light])))
    return np.asarray(mi.render(scene, sensor=sensor, spp=spp, seed=0), np.float32)[..., :3]


@pytest.mark.parametrize("light_name", list(LIGHTS))
@pytest.mark.parametrize("scene_name", ["sphere", "quad"])
def test_light_image_matches_mitsuba_direct(mi, scenes, light_name, scene_name):
    torch.manual_seed(0)
    mesh, cam = scenes[scene_name]
    light = LIGHTS[light_name]
    ss, samples, spp, target = SETTINGS[light_name]
    if light_name == "ambient":
        params, material = {"albedo": ALBEDO}, Material("lambert")
        integrator = {"type": "direct", "emitter_samples": 0, "bsdf_samples": 1}
        background = tuple(light.radiance)
    else:
        params = {"albedo": ALBEDO, "roughness": 0.4}
        material = Material.of(DEFAULT_MODEL, k_s=0.2)
        integrator = {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0}
        background = (0.0, 0.0, 0.0)
    prm = {k: torch.tensor(v if isinstance(v, tuple) else [v]) for k, v in params.items()}
    settings = RenderSettings(supersample=ss, light_samples=samples, ambient="classic",
                              background=background)
    img = render(mesh, cam, [light], material, prm, settings)[..., :3].numpy()
    ref = mitsuba_image(mi, mesh, cam, material_bsdf(mi, const_maps(params), material), light,
                        spp, integrator)
    p = psnr(img, ref)
    print(f"\n[{light_name} on {scene_name}] PSNR {p:.2f} dB (torch {ss}x{ss} px samples x "
          f"{samples} light samples; Mitsuba {spp} spp), peak {ref.max():.3f}")
    assert ref.max() > 0.05  # the light reaches the object
    assert p >= target


MODEL_IMAGES = {  # model: (params, constants, scene)
    "phong_normalized": ({"albedo": ALBEDO, "specular": (0.3, 0.3, 0.3), "shininess": 40.0},
                         {}, "sphere"),
    "blinn_phong": ({"albedo": ALBEDO, "specular": (0.3, 0.3, 0.3), "shininess": 40.0}, {},
                    "sphere"),
    "oren_nayar": ({"albedo": ALBEDO, "sigma": 0.5}, {}, "sphere"),
    "cook_torrance": ({"albedo": ALBEDO, "roughness": 0.4, "f0": (0.9, 0.6, 0.3)},
                      {"k_s": 0.5}, "sphere"),
    "gaussian": ({"albedo": ALBEDO, "roughness": 0.45}, {"k_s": 0.4}, "sphere"),
    "cook_torrance_ggx_smith_correlated_conductor": (
        {"albedo": ALBEDO, "roughness": 0.4, "eta": (0.2, 0.9, 1.5), "k": (3.0, 2.4, 1.8)},
        {"k_s": 0.8}, "sphere"),
    "principled": ({"base_color": ALBEDO, "roughness": 0.4, "metallic": 0.3},
                   {"specular": 0.5}, "sphere"),
    "ward": ({"albedo": ALBEDO, "specular": (0.3, 0.3, 0.3), "alpha_x": 0.15, "alpha_y": 0.4},
             {}, "quad"),
}


@pytest.mark.parametrize("model", list(MODEL_IMAGES))
def test_dataset_writer_renders_each_plugin_model_as_torch_does(mi, scenes, model):
    """``render_frames`` (the dataset writer: ``material_bsdf`` + ``emitter_dict``) with
    an attenuated point light (the ``invrender_point`` plugin) against the torch render:
    PSNR ≥ 40 dB (torch 8×8 samples, Mitsuba 256 spp)."""
    params, consts, scene_name = MODEL_IMAGES[model]
    mesh, cam = scenes[scene_name]
    light = L.PointLight([1.5, 2.5, 2.0], [8.0, 8.0, 8.0], kc=0.5, kl=0.2, kq=0.6)
    material = Material(model, consts)
    ref = render_frames(mesh, const_maps(params), material, [cam], [RenderJob(0, [light])],
                        spp=256)[0]
    prm = {k: torch.tensor(v if isinstance(v, tuple) else [v], dtype=torch.float32)
           for k, v in params.items()}
    img = render(mesh, cam, [light], material, prm,
                 RenderSettings(supersample=8))[..., :3].numpy()
    p = psnr(img, ref)
    print(f"\n[{model} on {scene_name}] PSNR {p:.2f} dB, peak {ref.max():.3f}")
    assert p >= 40.0


def test_fit_ambient_term_matches_mitsuba_constant_emitter_on_a_glossy_sphere(mi, scenes):
    """The fit models an ambient light as Mitsuba's ``constant`` emitter (a uniform
    environment, :func:`~invrender.shading.lights.ambient_incident`): on a glossy
    sphere its render (the shared core, 4×4 sub-pixel samples ×
    4096 hemisphere samples) matches Mitsuba's 512-spp ``direct`` render on the fully
    covered pixels (≥ 40 dB; the fit's default 256 samples, ~27 dB here, err at grazing
    views, printed), where the classic ``ρ L_a`` term misses the glossy lobe's share."""
    mesh, cam = scenes["sphere"]
    light = L.AmbientLight([0.5, 0.6, 0.7])
    params = {"albedo": ALBEDO, "roughness": 0.3}
    material = Material.of(DEFAULT_MODEL, k_s=0.5)
    maps = const_maps(params)
    maps["normal"] = torch.tensor([0.0, 0.0, 1.0]).expand(4, 4, 3).clone()
    every = RenderSettings(supersample=4, ambient_samples=4096, interleaved_lights=False)
    img = render(mesh, cam, [light], material, maps, every)[..., :3].numpy()
    # the same 4096 dealt out over the 16 sub-pixel samples: 256 per point, as the default
    dealt = render(mesh, cam, [light], material, maps,
                   replace(every, interleaved_lights=True))[..., :3].numpy()
    img_default = render(mesh, cam, [light], material, maps,
                         RenderSettings(supersample=4, interleaved_lights=False)
                         )[..., :3].numpy()
    ref = mitsuba_image(mi, mesh, cam, material_bsdf(mi, const_maps(params), material), light,
                        512, {"type": "direct", "emitter_samples": 1, "bsdf_samples": 1})
    inside = (build_gbuffer(mesh, cam, 4).coverage >= 1.0).view(RES, RES).numpy()
    classic = np.asarray(ALBEDO, np.float32) * np.asarray(light.radiance, np.float32)
    p = psnr(img[inside], ref[inside])
    p_classic = psnr(np.broadcast_to(classic, ref[inside].shape), ref[inside])
    p_default = psnr(img_default[inside], ref[inside])
    p_dealt = psnr(dealt[inside], ref[inside])
    print(f"\n[fit ambient on sphere] PSNR {p:.2f} dB at 4096 samples, {p_dealt:.2f} dB with "
          f"them dealt out (256 per point), {p_default:.2f} dB at 256 (classic rho*L_a: "
          f"{p_classic:.2f} dB)")
    assert p >= 40.0
    assert p > p_classic + 5.0
    assert p_dealt > p_default + 3.0  # the same cost per point, a better pixel
