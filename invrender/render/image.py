"""The direct PyTorch renderer: one image of a mesh with maps under lights, through the
shared shading core (:func:`~invrender.render.core.shade_texels`).

It is the reference the image tests hold against Mitsuba and the viewer, and the
torch side of the viewer's techniques. Beyond what the fit needs it has:

- **Shading frequency** (``mapping.frequency``): ``"phong"`` — per sample (interpolated frame,
  what the fit does); ``"gouraud"`` — once per vertex (vertex frame, parameters at the
  vertex uv), radiance interpolated with the perspective-correct barycentrics;
  ``"flat"`` — once per triangle, at its centroid with the face normal.
- **Texture-driven parameters**: every parameter of ``maps`` is a map ``[H, W, C]``
  (looked up with ``settings.texture``) or a constant (number or ``[C]``).
- **Light map** (``maps["lightmap"]``, ``[H, W, 3]``): precomputed incident diffuse
  light, ``L += ρ_d(uv) · lightmap(uv)``.
- **Alpha map** (``maps["alpha"]``, ``[H, W, 1]``) with :class:`AlphaSettings`:
  ``"test"`` discards samples with ``α < cutoff``; ``"blend"`` composites
  ``α·L + (1 − α)·background`` (one layer: the nearest surface, no sorting).
- **Mapping techniques** (``mapping``, :class:`~invrender.mapping.techniques.SurfaceMapping`):
  the PyTorch twins of the viewer's techniques (normal, parallax, steep parallax, POM,
  relief, relief with self-shadowing, displacement), with the march settings of
  ``settings.relief``; every map is read at the technique's uv. The marching ones also
  draw the relief layer's top shell where ``settings.relief.silhouettes`` asks
  (:mod:`invrender.mapping.silhouette`): its samples that meet the relief inside the uv
  layout replace the base's at the same sub-pixel sample. Without ``mapping`` the
  normal map (when given) is applied: technique ``normal``.

Pixels are box-filtered from ``supersample²`` stratified samples (Mitsuba's box
filter); shadows are traced where the mesh can shadow itself
(``settings.shadows``, :mod:`invrender.render.visibility`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import torch

from invrender.mapping.displace import displaced_mesh, subdivision_levels
from invrender.mapping.frame import surface_frame, to_tangent
from invrender.mapping.metric import vertex_uv_metric
from invrender.mapping.relief import HeightRay, height_ray, march, relief_visibility
from invrender.mapping.silhouette import (
    chart_mask,
    draws_silhouettes,
    inside_chart,
    shell_offset,
    shell_to_base,
)
from invrender.mapping.techniques import (
    SurfaceHit,
    SurfaceMapping,
    SurfaceQuery,
    Technique,
    resolve_technique,
)
from invrender.ops.texture import sample
from invrender.render.core import SurfacePoints, classic_ambient, look_up, shade_points
from invrender.render.gbuffer import GBuffer, build_gbuffer, resolve
from invrender.render.visibility import occluder_for
from invrender.scene.camera import Camera
from invrender.scene.lights import Light
from invrender.scene.mesh import Mesh, face_normals
from invrender.shading.brdf import safe_normalize
from invrender.shading.lights import IncidentLight, Occlusion
from invrender.shading.models import Material
from invrender.shading.settings import AlphaSettings, RenderSettings

EXTRA_MAPS = ("normal", "height", "alpha", "lightmap")

__all__ = ["render"]


def _check_maps(material: Material, maps: Mapping) -> None:
    spec = material.spec
    missing = [p.name for p in spec.params if p.name not in maps]
    extra = sorted(set(maps) - {p.name for p in spec.params} - set(EXTRA_MAPS))
    if missing or extra:
        raise ValueError(f"maps of model {spec.name!r} must hold {[p.name for p in spec.params]}"
                         f" (and optionally {list(EXTRA_MAPS)}); missing {missing}, "
                         f"unknown {extra}")


def _values(maps: Mapping, names: Sequence[str], channels: Sequence[int], uv: torch.Tensor,
            uv_grad: torch.Tensor | None, settings: RenderSettings) -> torch.Tensor:
    """``[N, ΣC]`` of the named maps (or constants) at ``uv``."""
    out = []
    for name, c in zip(names, channels, strict=True):
        v = maps[name]
        if isinstance(v, torch.Tensor) and v.ndim == 3:
            out.append(look_up(v.to(uv.dtype), uv, uv_grad, settings.texture)[:, :c])
        else:
            t = torch.as_tensor(v, dtype=uv.dtype, device=uv.device).reshape(-1)
            out.append(t.expand(len(uv), c) if t.numel() in (1, c) else t[:c].expand(len(uv), c))
    return torch.cat(out, -1)


def _texels(material: Material, maps: Mapping, uv: torch.Tensor, uv_grad: torch.Tensor | None,
            settings: RenderSettings) -> torch.Tensor:
    spec = material.spec
    vals = dict(maps)
    vals.setdefault("normal", (0.0, 0.0, 1.0))
    return _values(vals, [p.name for p in spec.params] + ["normal"],
                   [p.channels for p in spec.params] + [3], uv, uv_grad, settings)


def _height_lookup(maps: Mapping, settings: RenderSettings, dtype: torch.dtype):
    """The height map's bilinear lookup ``uv [N, 2] -> [N, 1]`` at level 0 (None: none)."""
    height_map = maps.get("height")
    if height_map is None:
        return None
    return lambda uv: sample(height_map.to(dtype), uv, filter="linear",
                             wrap=settings.texture.wrap)[..., :1]


def _sample_metric(mesh: Mesh, gb: GBuffer) -> torch.Tensor:
    """``[N, 2, 2]`` the surface metric ``P`` at the samples (per-vertex, interpolated)."""
    return gb.interpolate(vertex_uv_metric(mesh).to(gb.uv.device, gb.uv.dtype),
                          mesh.faces).view(-1, 2, 2)


def _surface(mesh: Mesh, gb, maps: Mapping, settings: RenderSettings, tech: Technique,
             mapping: SurfaceMapping) -> tuple[SurfaceHit, SurfaceQuery]:
    """The technique's twin at the samples of ``gb``."""
    dtype = gb.uv.dtype
    normal_map = maps.get("normal")

    def normals(uv: torch.Tensor) -> torch.Tensor:
        if normal_map is None:
            return torch.tensor([0.0, 0.0, 1.0], dtype=dtype, device=uv.device).expand(len(uv), 3)
        return look_up(normal_map.to(dtype), uv, gb.uv_grad, settings.texture)[:, :3]

    query = SurfaceQuery(gb.uv, gb.frame, gb.view_dir, normals,
                         _height_lookup(maps, settings, dtype), _sample_metric(mesh, gb),
                         float(mapping.height_scale), float(mapping.parallax_bias),
                         settings.relief)
    return tech.surface(query), query


def _with_shell(mesh: Mesh, camera: Camera, gb: GBuffer, maps: Mapping,
                settings: RenderSettings, tech: Technique, mapping: SurfaceMapping
                ) -> GBuffer:
    """``gb`` with the samples of the relief layer's top shell that meet the relief
    inside the uv layout in place of the base's (:mod:`invrender.mapping.silhouette`),
    moved to where their eye rays cross the base plane."""
    offset = shell_offset(mapping.height_scale, mapping.parallax_bias)
    if offset <= 0 or not draws_silhouettes(settings.relief.silhouettes, mesh):
        return gb
    dtype = gb.uv.dtype
    normals = safe_normalize(mesh.normals.to(mesh.positions.dtype))
    shell = build_gbuffer(mesh, camera, settings.supersample,
                          positions=mesh.positions + offset * normals)
    heights = _height_lookup(maps, settings, dtype)
    ray = height_ray(shell.frame, shell.view_dir, shell.uv, _sample_metric(mesh, shell),
                     heights, mapping.height_scale, mapping.parallax_bias)
    uv0, p0 = shell_to_base(shell.uv, shell.position, shell.view_dir, ray.slope, ray.view_z,
                            offset)
    with torch.no_grad():
        base_ray = HeightRay(uv0, ray.slope, ray.view_z, heights, mapping.height_scale,
                             mapping.parallax_bias)
        hit_uv, _ = march(base_ray, settings.relief, tech.march)
        size = tuple(int(x) for x in maps["height"].shape[:2])
        keep = inside_chart(hit_uv, chart_mask(mesh, size))
    shell = dataclasses.replace(shell, uv=uv0, position=p0)
    covered = torch.isin(gb.sample, shell.sample[keep])
    return GBuffer.merged(shell, keep, gb, ~covered)


def _relief_occlusion(base: Occlusion | None, hit: SurfaceHit, query: SurfaceQuery,
                      ray: HeightRay) -> Occlusion:
    """``base`` times the relief's self-shadow from the marched ``hit``."""
    def occlusion(position: torch.Tensor, inc: IncidentLight) -> torch.Tensor:
        vis = relief_visibility(ray, hit.uv, hit.height, query.frame, query.uv_per_world,
                                inc.direction, query.relief)
        return vis if base is None else vis * base(position, inc)
    return occlusion


def _radiance(mesh: Mesh, gb, eye: torch.Tensor, material: Material, maps: Mapping,
              lights: Sequence[Light], settings: RenderSettings, frequency: str,
              technique: tuple[Technique, SurfaceMapping] | None
              ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(radiance [N, 3], the uv the maps were read at [N, 2])``."""
    occlusion = occluder_for(mesh, settings.shadows)
    dtype, dev = gb.uv.dtype, gb.uv.device
    if frequency == "phong" and technique is not None:
        tech, mapping = technique
        hit, query = _surface(mesh, gb, maps, settings, tech, mapping)
        texels = dict(maps)
        texels.pop("normal", None)
        tex = _texels(material, texels, hit.uv, gb.uv_grad, settings)
        tex = torch.cat([tex[:, :-3], to_tangent(gb.frame, hit.normal)], -1)
        points = gb.points
        if hit.height is not None:  # a marched hit: lit where the eye ray meets the relief
            ray = query.ray()
            points = dataclasses.replace(points, position=ray.position(
                points.position, points.view_dir, hit.height))
            if tech.self_shadow:
                occlusion = _relief_occlusion(occlusion, hit, query, ray)
        return shade_points(material, tex, points, lights, settings, occlusion), hit.uv
    if frequency == "phong":
        tex = _texels(material, maps, gb.uv, gb.uv_grad, settings)
        return shade_points(material, tex, gb.points, lights, settings, occlusion), gb.uv
    m = mesh.to(dev)
    fnorm = face_normals(m.positions.to(dtype), m.faces, m.normals.to(dtype))
    if frequency == "gouraud":
        p, uv = m.positions.to(dtype), m.uvs.to(dtype)
        frame = surface_frame(m.normals.to(dtype), m.tangents.to(dtype))
        geo = None
    else:  # flat: at the centroids, with the face normal
        p, uv = m.positions[m.faces].mean(1).to(dtype), m.uvs[m.faces].mean(1).to(dtype)
        frame = surface_frame(fnorm, m.tangents[m.faces].mean(1).to(dtype))
        geo = fnorm
    tex = _texels(material, maps, uv, None, settings)
    points = SurfacePoints(p, safe_normalize(eye - p), frame, geo)
    rad = shade_points(material, tex, points, lights, settings, occlusion)
    return (gb.interpolate(rad, m.faces) if frequency == "gouraud" else rad[gb.face]), gb.uv


def _technique(mesh: Mesh, maps: Mapping, settings: RenderSettings, mapping: SurfaceMapping
               ) -> tuple[Mesh, tuple[Technique, SurfaceMapping] | None]:
    """The mesh to draw (displaced for ``displacement``) and the technique's twin (None:
    the plain path, normal mapping where there is a normal map)."""
    frequency = mapping.frequency
    tech = resolve_technique(mapping.technique, "height" in maps, mapping.height_scale)
    if tech.name == "normal":
        return mesh, None
    if frequency != "phong" and tech.name not in ("normal", "none"):
        raise ValueError(f"technique {tech.name!r} needs frequency='phong', got {frequency!r}")
    if tech.displaces:
        height = maps["height"].to(mesh.positions.dtype)
        levels = subdivision_levels(mesh, (int(height.shape[0]), int(height.shape[1])),
                                    settings.relief.texels_per_edge)
        return displaced_mesh(mesh, height, mapping.height_scale, mapping.parallax_bias,
                              levels, keep_frame=True, wrap=settings.texture.wrap), None
    return mesh, (tech, mapping)


def render(mesh: Mesh, camera: Camera, lights: Sequence[Light], material: Material,
           maps: Mapping[str, torch.Tensor | float], settings: RenderSettings | None = None, *,
           alpha: AlphaSettings | None = None, mapping: SurfaceMapping | None = None
           ) -> torch.Tensor:
    """Render ``mesh`` seen by ``camera`` under ``lights`` (summed).

    Args:
        material: the model and its constants.
        maps: every parameter of the model (a map ``[H, W, C]`` or a constant), and
            optionally ``"normal"`` ``[H, W, 3]`` (unit tangent-space normals),
            ``"alpha"`` ``[H, W, 1]``, ``"lightmap"`` ``[H, W, 3]``.
        settings: supersampling, light and ambient samples, ambient convention,
            background, shadows, the tangent frame (``"face"``: drawn as
            :meth:`Mesh.with_face_tangents`) and the texture filter (default
            :class:`RenderSettings`).
        alpha: how ``maps["alpha"]`` applies (default: blend when there is one).
        mapping: the mapping technique, its height field and the shading frequency
            (default: normal mapping where ``maps`` has a normal map, per sample); a
            technique that needs the height is drawn as normal mapping without
            ``maps["height"]`` or with a zero height scale.
    Returns:
        ``[H, W, 4]``: linear RGB composited over the background, and coverage × alpha.
        Dtype and device follow the mesh's positions.
    """
    settings = RenderSettings() if settings is None else settings
    mapping = SurfaceMapping() if mapping is None else mapping
    _check_maps(material, maps)
    if alpha is None:
        alpha = AlphaSettings("blend" if "alpha" in maps else "opaque")
    if alpha.mode != "opaque" and "alpha" not in maps:
        raise ValueError(f"alpha mode {alpha.mode!r} needs maps['alpha'] [H, W, 1]")
    if settings.tangent_frame == "face":
        mesh = mesh.with_face_tangents()
    mesh, technique = _technique(mesh, maps, settings, mapping)
    gb = build_gbuffer(mesh, camera, settings.supersample)
    if technique is not None and technique[0].march is not None:
        gb = _with_shell(mesh, camera, gb, maps, settings, *technique)
    dtype, dev = gb.uv.dtype, gb.uv.device
    eye = torch.as_tensor(camera.position, dtype=dtype, device=dev)
    rad, uv = _radiance(mesh, gb, eye, material, maps, lights, settings, mapping.frequency,
                        technique)
    d = material.spec.diffuse_param
    if d is not None and (settings.ambient == "classic" or "lightmap" in maps):
        rho = _values(maps, [d], [material.spec.param(d).channels], uv, gb.uv_grad,
                      settings)
        amb = classic_ambient(lights, rho) if settings.ambient == "classic" else None
        if amb is not None:
            rad = rad + torch.where((gb.normal * gb.view_dir).sum(-1, keepdim=True) > 0, amb,
                                    torch.zeros_like(amb))
        if "lightmap" in maps:
            rad = rad + rho * _values(maps, ["lightmap"], [3], uv, gb.uv_grad, settings)
    a = torch.ones_like(rad[:, :1])
    if alpha.mode != "opaque":
        a = _values(maps, ["alpha"], [1], uv, gb.uv_grad, settings).clamp(0.0, 1.0)
        if alpha.mode == "test":
            a = (a >= alpha.cutoff).to(rad.dtype)
    acc = resolve(torch.cat([rad * a, a], -1), gb.pixel, gb.weight, gb.height * gb.width)
    bg = torch.as_tensor(settings.background, dtype=rad.dtype, device=dev)
    rgb = acc[:, :3] + (1.0 - acc[:, 3:]) * bg
    return torch.cat([rgb, acc[:, 3:]], -1).view(gb.height, gb.width, 4)
