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
import torch

from invrender.data.mitsuba_variant import load_mitsuba
from invrender.errors import InvrenderError
from invrender.scene.camera import Camera, points_clip_range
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
from invrender.scene.maps import MaterialMaps, encode_normal
from invrender.scene.mesh import Mesh
from invrender.shading.models import Material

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


def material_bsdf(mi, maps: MaterialMaps | dict, material: Material) -> dict:
    """The Mitsuba BSDF dict of a material model with its parameters from maps.

    ``lambert_ggx``: ``normalmap(blendbsdf(weight=k_s, diffuse(albedo),
    roughconductor(ggx, alpha=roughness², material='none')))``, with the
    normal map's shadowing function and normal flipping off where Mitsuba has them.
    Every other registered model: its writer in :mod:`invrender.data.mitsuba_bsdfs`
    (native plugins where Mitsuba has them, the Dr.Jit plugins of
    :mod:`invrender.data.mitsuba_plugins` otherwise), inside the same ``normalmap``.

    Args:
        maps: :class:`MaterialMaps` (albedo, roughness, normal) or a dict of parameter
            maps ``name → [H, W, C]`` tensor/array (or number), plus an optional
            ``"normal"`` map (unit tangent-space normals); ``"height"`` is ignored.
        material: the model and its constants.
    """
    from invrender.data.mitsuba_bsdfs import model_bsdf

    if isinstance(maps, MaterialMaps):
        params = {"albedo": maps.albedo, "roughness": maps.roughness}
        normal = maps.normal
    else:
        params = {k: v for k, v in maps.items() if k not in ("normal", "height")}
        normal = maps.get("normal")

    def arr(x):
        if hasattr(x, "detach"):
            return x.detach().cpu().numpy()
        return x

    inner = model_bsdf(mi, material, {k: arr(v) for k, v in params.items()})
    if normal is None:
        return inner
    if not hasattr(normal, "detach"):
        import torch

        normal = torch.as_tensor(np.asarray(normal, dtype=np.float32))
    enc = encode_normal(normal.detach().cpu()).numpy()
    return {"type": "normalmap", "normalmap": _bitmap(mi, enc), "bsdf": inner,
            **_normalmap_options(mi)}


def mitsuba_normal_map(mesh: Mesh, normal) -> torch.Tensor:
    """A tangent-space normal map ``[H, W, 3]`` in the glTF convention (``+Y`` along
    ``w·(N × T)``, ``w`` the vertex handedness) re-expressed in Mitsuba's ``normalmap``
    frame, ``t = n × s`` whatever the handedness: ``Y`` is negated on the texels of
    mirrored charts (``w = −1`` at the texel, :class:`~invrender.mapping.metric.SurfaceMetric`),
    so Mitsuba renders the surface the fit models on any uv layout."""
    from invrender.mapping.metric import texel_metric

    n = torch.as_tensor(np.asarray(normal, dtype=np.float32)) if not isinstance(
        normal, torch.Tensor) else normal.detach().float().cpu()
    metric = texel_metric(mesh, tuple(n.shape[:2]))
    mirrored = metric.handedness < 0
    if not bool(mirrored.any()):
        return n
    sign = torch.where(mirrored, -1.0, 1.0).to(n.dtype)
    return torch.stack([n[..., 0], n[..., 1] * sign, n[..., 2]], -1)


def mitsuba_mesh(mi, mesh: Mesh, bsdf: dict | None, name: str = "mesh"):
    """An in-memory ``mi.Mesh`` with positions, faces, vertex normals and uv."""
    props = mi.Properties()
    if bsdf is not None:
        props["bsdf"] = mi.load_dict(bsdf)
    m = mi.Mesh(name, int(mesh.positions.shape[0]), int(mesh.faces.shape[0]), props=props,
                has_vertex_normals=True, has_vertex_texcoords=True)
    params = mi.traverse(m)
    # Each buffer is rebuilt with its own array type: mi.Float on vectorised variants,
    # a dynamic array (drjit.scalar.ArrayXf / ArrayXu) on scalar_* ones.
    for key, data, dtype in (("vertex_positions", mesh.positions, np.float32),
                             ("faces", mesh.faces, np.uint32),
                             ("vertex_normals", mesh.normals, np.float32),
                             ("vertex_texcoords", mesh.uvs, np.float32)):
        params[key] = type(params[key])(data.numpy().astype(dtype).ravel())
    params.update()
    return m


def emitter_points(light: Light) -> np.ndarray:
    """``[K, 3]`` world points whose bounding box holds ``light``'s emitting shape (its
    position for a point light; none, ``[0, 3]``, for lights at infinity)."""
    if isinstance(light, PointLight):
        return np.asarray([light.position], dtype=np.float64)
    if isinstance(light, RectangleLight):
        c, u, v = (np.asarray(a, dtype=np.float64)
                   for a in (light.center, light.u_axis, light.v_axis))
        return np.stack([c + a * u + b * v for a in (-1, 1) for b in (-1, 1)])
    if isinstance(light, BoxVolumeLight):
        half = np.asarray(light.half_size, dtype=np.float64)
    elif isinstance(light, (DiskLight, SphereLight, SphereVolumeLight)):
        half = np.full(3, float(light.radius))
    else:
        return np.zeros((0, 3))
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
    return np.asarray(light.center, dtype=np.float64) + corners * half


def scene_points(mesh: Mesh, lights: Sequence[Light] = ()) -> np.ndarray:
    """``[N, 3]`` the mesh's vertices and the emitters' extents (:func:`emitter_points`):
    what a sensor's clip planes must keep (:func:`sensor_dict`)."""
    parts = [mesh.positions.detach().cpu().double().numpy().reshape(-1, 3)]
    return np.concatenate(parts + [emitter_points(lt) for lt in lights])


def sensor_dict(mi, camera: Camera, spp: int, seed: int = 0, alpha: bool = False, *,
                points: np.ndarray) -> dict:
    """A Mitsuba ``perspective`` sensor with the camera's ``pixel_filter`` as its film's
    filter (:mod:`invrender.scene.pixel_filter`; an RGBA film with
    ``alpha``: the fourth channel is the covered fraction of each pixel), its near and
    far clip planes fitted to the world ``points [N, 3]`` it must see (:func:`scene_points`;
    :func:`~invrender.scene.camera.points_clip_range`), so a scene in millimetres or in
    kilometres renders as one in metres."""
    if abs(camera.fl_x - camera.fl_y) > 1e-6 * camera.fl_x:
        raise InvrenderError("Mitsuba's perspective sensor needs square pixels (fl_x == fl_y)")
    near, far = points_clip_range(camera, points)
    d = {"type": "perspective", "fov": camera.fov_x_deg, "fov_axis": "x",
         "near_clip": near, "far_clip": far,
         "to_world": mi.ScalarTransform4f(mitsuba_to_world(camera).tolist()),
         "film": {"type": "hdrfilm", "width": camera.width, "height": camera.height,
                  "rfilter": camera.pixel_filter.mitsuba_dict(),
                  "pixel_format": "rgba" if alpha else "rgb"},
         "sampler": {"type": "stratified", "sample_count": spp, "seed": seed}}
    # Mitsuba's offsets are fractions of the film's width and height, their sign the
    # opposite of the pixel shift of the principal point: measured against the
    # rasterizer (tests/test_raster_mitsuba.py, the off-centre masks)
    ox = -(camera.cx - camera.width / 2) / camera.width
    oy = -(camera.cy - camera.height / 2) / camera.height
    if abs(ox) > 1e-9 or abs(oy) > 1e-9:
        d["principal_point_offset_x"] = ox
        d["principal_point_offset_y"] = oy
    return d


def _look_frame(normal) -> np.ndarray:
    """``[3, 3]`` columns ``(s, t, n)``, orthonormal, ``n`` the unit ``normal``."""
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    sign = 1.0 if n[2] >= 0 else -1.0
    a = -1.0 / (sign + n[2])
    b = n[0] * n[1] * a
    s = np.array([1.0 + sign * n[0] ** 2 * a, sign * b, -sign * n[0]])
    t = np.array([b, sign + n[1] ** 2 * a, -n[1]])
    return np.stack([s, t, n], 1)


def _rgb(x) -> dict:
    return {"type": "rgb", "value": [float(v) for v in x]}


def emitter_dict(light: Light, mi=None) -> dict:
    """The Mitsuba emitter (or emitting shape) dict of any light.

    ``point`` (inverse square) → ``point``; a point light with other attenuation →
    the ``invrender_point`` plugin; ``directional`` → ``directional``; rectangle /
    disk / sphere → that shape with an ``area`` emitter; box / sphere volume → the
    ``invrender_volume`` plugin; ambient → ``constant``. ``mi`` (needed for the shapes'
    transforms and to register the plugins) defaults to :func:`load_mitsuba`.
    """
    if isinstance(light, PointLight) and light.is_physical:
        return {"type": "point", "position": list(map(float, light.position)),
                "intensity": _rgb(light.intensity)}
    if isinstance(light, DirectionalLight):
        return {"type": "directional", "direction": [float(x) for x in light.direction],
                "irradiance": _rgb(light.irradiance)}
    if isinstance(light, AmbientLight):
        return {"type": "constant", "radiance": _rgb(light.radiance)}
    mi = mi if mi is not None else load_mitsuba()
    if isinstance(light, PointLight | BoxVolumeLight | SphereVolumeLight):
        from invrender.data.mitsuba_plugins import register_plugins

        register_plugins(mi)
        if isinstance(light, PointLight):
            return {"type": "invrender_point", "position": list(map(float, light.position)),
                    "intensity": _rgb(light.intensity), "kc": float(light.kc),
                    "kl": float(light.kl), "kq": float(light.kq)}
        if isinstance(light, BoxVolumeLight):
            return {"type": "invrender_volume", "shape": "box",
                    "center": [float(x) for x in light.center],
                    "half_size": [float(x) for x in light.half_size],
                    "emission": _rgb(light.emission)}
        return {"type": "invrender_volume", "shape": "sphere",
                "center": [float(x) for x in light.center], "radius": float(light.radius),
                "emission": _rgb(light.emission)}
    area = {"type": "area", "radiance": _rgb(light.radiance)}
    if isinstance(light, SphereLight):
        return {"type": "sphere", "center": [float(x) for x in light.center],
                "radius": float(light.radius), "emitter": area}
    m = np.eye(4)
    if isinstance(light, RectangleLight):
        u = np.asarray(light.u_axis, dtype=np.float64)
        v = np.asarray(light.v_axis, dtype=np.float64)
        if abs(float(u @ v)) > 1e-9 * max(float(u @ u), float(v @ v)):
            raise InvrenderError("a rectangle light needs orthogonal u_axis and v_axis")
        n = np.cross(u, v)
        m[:3, 0], m[:3, 1], m[:3, 2] = u, v, n / np.linalg.norm(n)
        m[:3, 3] = light.center
        return {"type": "rectangle", "to_world": mi.ScalarTransform4f(m.tolist()),
                "emitter": area}
    if isinstance(light, DiskLight):
        f = _look_frame(light.normal)
        m[:3, :3] = f * np.array([light.radius, light.radius, 1.0])
        m[:3, 3] = light.center
        return {"type": "disk", "to_world": mi.ScalarTransform4f(m.tolist()), "emitter": area}
    raise InvrenderError(f"no Mitsuba emitter for light type {type(light).__name__}")


@dataclass
class RenderJob:
    """One dataset frame: which camera, under which lights (summed)."""

    camera_index: int
    lights: list[PointLight]


def render_frames(mesh: Mesh, maps: MaterialMaps | dict, material: Material,
                  cameras: Sequence[Camera],
                  jobs: Sequence[RenderJob], spp: int, seed: int = 0,
                  progress=None) -> list[np.ndarray]:
    """Render frames with the ``direct`` integrator, one light at a time, each camera
    through a film with its ``pixel_filter``.

    Mitsuba's ``direct`` integrator picks one emitter at random per sample, so each
    light is rendered alone and the images of a frame's lights are summed.

    The normal map is handed to Mitsuba in its frame (:func:`mitsuba_normal_map`).

    Returns:
        One ``[H, W, 3]`` float32 linear image per job.
    """
    mi = load_mitsuba()
    if isinstance(maps, MaterialMaps):
        maps = maps.as_dict()
    if maps.get("normal") is not None:
        maps = {**maps, "normal": mitsuba_normal_map(mesh, maps["normal"])}
    bsdf = material_bsdf(mi, maps, material)
    shape = mitsuba_mesh(mi, mesh, bsdf)
    points = scene_points(mesh, [lt for job in jobs for lt in job.lights])
    sensors = [mi.load_dict(sensor_dict(mi, c, spp, seed, points=points)) for c in cameras]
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


def render_masks(mesh: Mesh, cameras: Sequence[Camera], spp: int, seed: int = 0
                 ) -> list[np.ndarray]:
    """Silhouettes: per camera ``[H, W]`` float32, the fraction of each pixel the mesh
    covers (the alpha of an RGBA film with the camera's pixel filter, ``spp`` samples)."""
    mi = load_mitsuba()
    scene = mi.load_dict({"type": "scene", "integrator": {"type": "direct"},
                          "shape": mitsuba_mesh(mi, mesh, {"type": "diffuse"})})
    out, points = [], scene_points(mesh)
    for cam in cameras:
        sensor = mi.load_dict(sensor_dict(mi, cam, spp, seed, alpha=True, points=points))
        img = np.asarray(mi.render(scene, sensor=sensor, spp=spp, seed=seed), np.float32)
        out.append(np.clip(img[..., 3], 0.0, 1.0))
    return out


def render_aovs(mesh: Mesh, camera: Camera, aovs: str = "uv:uv,depth:depth",
                spp: int = 1, seed: int = 0) -> np.ndarray:
    """Mitsuba ``aov`` integrator image ``[H, W, C]`` for the mesh alone (tests)."""
    mi = load_mitsuba()
    shape = mitsuba_mesh(mi, mesh, {"type": "diffuse"})
    sensor = sensor_dict(mi, camera, spp, seed, points=scene_points(mesh))
    scene = mi.load_dict({"type": "scene", "integrator": {"type": "aov", "aovs": aovs},
                          "shape": shape, "sensor": sensor})
    return np.asarray(mi.render(scene, spp=spp, seed=seed), dtype=np.float32)
