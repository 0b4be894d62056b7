"""Small datasets written by the PyTorch forward model (no Mitsuba needed)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from invrender.data.dataset import write_transforms
from invrender.data.procedural import procedural_maps
from invrender.io import write_exr
from invrender.mapping.height import normal_from_height
from invrender.mapping.metric import texel_metric
from invrender.render.image import render
from invrender.scene import PointLight, make_quad, orbit_cameras
from invrender.scene.maps import encode_normal
from invrender.scene.mesh import save_obj
from invrender.shading import DEFAULT_MODEL, Material, RenderSettings

LIGHTS = [PointLight([1.7, 1.6, 1.1], [7.0, 7.0, 7.0]),
          PointLight([-1.5, 1.9, 0.6], [7.0, 7.0, 7.0]),
          PointLight([0.3, 1.5, -1.8], [7.0, 7.0, 7.0])]


def write_torch_dataset(root: Path, map_res: int = 16, image: int = 32, views: int = 3,
                        k_s: float = 0.2, height_scale: float = 0.02,
                        exposure: float = 1.0, world_scale: float = 1.0) -> Path:
    """A dataset in the documented format, rendered with the PyTorch renderer
    (:func:`invrender.render.image.render`), its lights' intensities times ``exposure``;
    ``world_scale`` scales every length (mesh, cameras, lights, height) and the point
    lights' intensities by its square, so the images are the same in any unit."""
    mesh = make_quad()
    mesh = replace(mesh, positions=mesh.positions * world_scale)
    height_scale = height_scale * world_scale
    metric = texel_metric(mesh, (map_res, map_res))
    maps = procedural_maps(map_res, lambda h: normal_from_height(h, height_scale, metric), seed=1)
    cams = orbit_cameras(views, 3.4 * world_scale, [40.0, 60.0, 80.0], image, image, 40.0, 10.0)
    material = Material.of(DEFAULT_MODEL, k_s=k_s)
    frames, train, test = [], [], []
    for c, cam in enumerate(cams):
        for k, light in enumerate(LIGHTS):
            light = PointLight([world_scale * v for v in light.position],
                               [exposure * world_scale ** 2 * v for v in light.intensity])
            img = render(mesh, cam, [light], material, maps.as_dict(),
                         RenderSettings(supersample=2))[..., :3].numpy()
            path = f"images/c{c}_l{k}.exr"
            write_exr(root / path, img)
            (test if c == views - 1 else train).append(len(frames))
            frames.append({"file_path": path, "transform_matrix": cam.camera_to_world.tolist(),
                           "lights": [light.to_json()]})
    save_obj(mesh, root / "mesh.obj")
    gt = {"albedo": maps.albedo, "roughness": maps.roughness, "height": maps.height,
          "normal": encode_normal(maps.normal)}
    for name, v in gt.items():
        write_exr(root / "gt" / f"{name}.exr", v.numpy())
    write_transforms(root, frames, "mesh.obj", material, height_scale,
                     {"train": train, "test": test}, {k: f"gt/{k}.exr" for k in gt},
                     extra={"camera_angle_x": float(np.radians(40.0)), "w": image, "h": image})
    return root
