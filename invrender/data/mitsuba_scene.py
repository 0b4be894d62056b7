"""Mitsuba 3 scenes built from invrender's plain scene data, and rendering.

The camera-frame conversion between the OpenGL camera (looks down ``−z``) and
Mitsuba's (looks down ``+z``, ``+x`` to the left) lives here and nowhere else:
``to_world_mitsuba = camera_to_world @ diag(−1, 1, −1, 1)``.

Meshes are handed to Mitsuba as in-memory ``mi.Mesh`` objects with invrender's
uv (``v`` down), so no file format's uv convention is involved.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from invrender.data.mitsuba_variant import load_mitsuba
from invrender.errors import InvrenderError
from invrender.scene.camera import Camera
from invrender.scene.lights import PointLight
from invrender.scene.maps import MaterialMaps, encode_normal
from invrender.scene.mesh import Mesh

GL_TO_MITSUBA_CAMERA = np.diag([-1.0, 1.0, -1.0, 1.0])


def mitsuba_to_world(camera: Camera) -> np.ndarray:
    """Mitsuba sensor ``to_world`` ``[4, 4]`` for an OpenGL ``camera_to_world``."""
    return camera.camera_to_world @ GL_TO_MITSUBA_CAMERA


def _bitmap(mi, array: np.ndarray) -> dict:
    """A raw (no colour conversion), bilinear, clamp-to-edge bitmap texture."""
    arr = np.ascontiguousarray(np.asarray(array, dtype=np.float32))
    return {"type": "bitmap", "bitmap": mi.Bitmap(arr), "raw": True,
            "filter_type": "bilinear", "wrap_mode": "clamp"}


_NORMALMAP_PLAIN = {"use_shadowing_function": False, "flip_invalid_normals": False}
_normalmap_options_cache: dict[str, dict] = {}


def _normalmap_options(mi) -> dict:
    """Options that make ``normalmap`` the plain frame change the torch model is.

    Newer Mitsuba 3 releases default to ``use_shadowing_function=True`` (an extra
    shadow-terminator factor) and ``flip_invalid_normals=True``; older ones know
    neither option (and reject unknown ones), so probe the plugin once per variant.
    """
    variant = mi.variant()
    if variant not in _normalmap_options_cache:
        try:
            mi.load_dict({"type": "normalmap", **_NORMALMAP_PLAIN,
                          "normalmap": {"type": "rgb", "value": [0.5, 0.5, 1.0]},
                          "bsdf": {"type": "diffuse"}})
            _normalmap_options_cache[variant] = dict(_NORMALMAP_PLAIN)
        except Exception:
            _normalmap_options_cache[variant] = {}
    return _normalmap_options_cache[variant]


def material_bsdf(mi, maps: MaterialMaps, material: dict) -> dict:
    """The Mitsuba BSDF dict of a material model with its parameters from maps.

    ``lambert_ggx``: ``normalmap(blendbsdf(weight=k_s, diffuse(albedo),
    roughconductor(ggx, alpha=roughness², material='none')))``, with the
    normal map's shadowing function and normal flipping off where Mitsuba has them.
    """
    model = material.get("model")
    if model != "lambert_ggx":
        raise InvrenderError(f"material model {model!r} has no Mitsuba scene writer yet; "
                             "use 'lambert_ggx'")
    k_s = float(material.get("k_s", 0.0))
    albedo = maps.albedo.detach().cpu().numpy()
    alpha = (maps.roughness.detach().cpu().numpy() ** 2)
    diffuse = {"type": "diffuse", "reflectance": _bitmap(mi, albedo)}
    specular = {"type": "roughconductor", "distribution": "ggx", "material": "none",
                "alpha": _bitmap(mi, alpha), "sample_visible": True}
    inner = {"type": "blendbsdf", "weight": k_s, "bsdf_0": diffuse, "bsdf_1": specular}
    normal = encode_normal(maps.normal.detach().cpu()).numpy()
    return {"type": "normalmap", "normalmap": _bitmap(mi, normal), "bsdf": inner,
            **_normalmap_options(mi)}


def mitsuba_mesh(mi, mesh: Mesh, bsdf: dict | None, name: str = "mesh"):
    """An in-memory ``mi.Mesh`` with positions, faces, vertex normals and uv."""
    props = mi.Properties()
    if bsdf is not None:
        props["bsdf"] = mi.load_dict(bsdf)
    m = mi.Mesh(name, int(mesh.positions.shape[0]), int(mesh.faces.shape[0]), props=props,
                has_vertex_normals=True, has_vertex_texcoords=True)
    params = mi.traverse(m)
    params["vertex_positions"] = mi.Float(mesh.positions.numpy().astype(np.float32).ravel())
    params["faces"] = mi.UInt32(mesh.faces.numpy().astype(np.uint32).ravel())
    params["vertex_normals"] = mi.Float(mesh.normals.numpy().astype(np.float32).ravel())
    params["vertex_texcoords"] = mi.Float(mesh.uvs.numpy().astype(np.float32).ravel())
    params.update()
    return m


def sensor_dict(mi, camera: Camera, spp: int, seed: int = 0) -> dict:
    """A Mitsuba ``perspective`` sensor with a box pixel filter."""
    if abs(camera.fl_x - camera.fl_y) > 1e-6 * camera.fl_x:
        raise InvrenderError("Mitsuba's perspective sensor needs square pixels (fl_x == fl_y)")
    d = {"type": "perspective", "fov": camera.fov_x_deg, "fov_axis": "x",
         "near_clip": 1e-3, "far_clip": 1e4,
         "to_world": mi.ScalarTransform4f(mitsuba_to_world(camera).tolist()),
         "film": {"type": "hdrfilm", "width": camera.width, "height": camera.height,
                  "rfilter": {"type": "box"}, "pixel_format": "rgb"},
         "sampler": {"type": "stratified", "sample_count": spp, "seed": seed}}
    ox = (camera.cx - camera.width / 2) / camera.width
    oy = (camera.cy - camera.height / 2) / camera.height
    if abs(ox) > 1e-9 or abs(oy) > 1e-9:
        d["principal_point_offset_x"] = ox
        d["principal_point_offset_y"] = oy
    return d


def emitter_dict(light: PointLight) -> dict:
    """Mitsuba ``point`` emitter (inverse-square falloff only)."""
    if not light.is_physical:
        raise InvrenderError("Mitsuba's point emitter has inverse-square falloff only; "
                             "set kc=0, kl=0, kq=1 for rendered datasets")
    return {"type": "point", "position": list(map(float, light.position)),
            "intensity": {"type": "rgb", "value": list(map(float, light.intensity))}}


@dataclass
class RenderJob:
    """One dataset frame: which camera, under which lights (summed)."""

    camera_index: int
    lights: list[PointLight]


def render_frames(mesh: Mesh, maps: MaterialMaps, material: dict, cameras: Sequence[Camera],
                  jobs: Sequence[RenderJob], spp: int, seed: int = 0,
                  progress=None) -> list[np.ndarray]:
    """Render frames with the ``direct`` integrator, one light at a time.

    Mitsuba's ``direct`` integrator picks one emitter at random per sample, so each
    light is rendered alone and the images of a frame's lights are summed.

    Returns:
        One ``[H, W, 3]`` float32 linear image per job.
    """
    mi = load_mitsuba()
    bsdf = material_bsdf(mi, maps, material)
    shape = mitsuba_mesh(mi, mesh, bsdf)
    sensors = [mi.load_dict(sensor_dict(mi, c, spp, seed)) for c in cameras]
    by_light: dict[str, list[tuple[int, int]]] = {}
    lights_by_key: dict[str, PointLight] = {}
    for j, job in enumerate(jobs):
        if not job.lights:
            raise InvrenderError(f"frame {j} has no lights")
        for lt in job.lights:
            key = json.dumps(lt.to_json(), sort_keys=True)
            lights_by_key[key] = lt
            by_light.setdefault(key, []).append((j, job.camera_index))
    out = [np.zeros((cameras[j.camera_index].height, cameras[j.camera_index].width, 3),
                    np.float32) for j in jobs]
    for key, items in by_light.items():
        scene = mi.load_dict({
            "type": "scene",
            "integrator": {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0},
            "shape": shape, "light": emitter_dict(lights_by_key[key])})
        for j, cam_idx in items:
            img = mi.render(scene, sensor=sensors[cam_idx], spp=spp, seed=seed)
            out[j] += np.asarray(img, dtype=np.float32)[..., :3]
            if progress is not None:
                progress()
    return out


def render_aovs(mesh: Mesh, camera: Camera, aovs: str = "uv:uv,depth:depth",
                spp: int = 1, seed: int = 0) -> np.ndarray:
    """Mitsuba ``aov`` integrator image ``[H, W, C]`` for the mesh alone (tests)."""
    mi = load_mitsuba()
    shape = mitsuba_mesh(mi, mesh, {"type": "diffuse"})
    sensor = sensor_dict(mi, camera, spp, seed)
    scene = mi.load_dict({"type": "scene", "integrator": {"type": "aov", "aovs": aovs},
                          "shape": shape, "sensor": sensor})
    return np.asarray(mi.render(scene, spp=spp, seed=seed), dtype=np.float32)
