"""The direct PyTorch renderer: one image of a mesh with maps under lights, through the
shared shading core (:func:`~invrender.render.core.shade_texels`).

It is the reference the image tests hold against Mitsuba and the viewer, and the
torch side of the viewer's techniques. Beyond what the fit needs it has:

- **Shading frequency** (``frequency``): ``"phong"`` — per sample (interpolated frame,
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

Pixels are box-filtered from ``supersample²`` stratified samples (Mitsuba's box
filter); shadows are traced where the mesh can shadow itself
(``settings.shadows``, :mod:`invrender.render.visibility`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch

from invrender.mapping.frame import surface_frame
from invrender.render.core import SurfacePoints, classic_ambient, look_up, shade_points
from invrender.render.gbuffer import build_gbuffer, resolve
from invrender.render.visibility import occluder_for
from invrender.scene.camera import Camera
from invrender.scene.lights import Light
from invrender.scene.mesh import Mesh, face_normals
from invrender.shading.brdf import safe_normalize
from invrender.shading.models import Material
from invrender.shading.settings import AlphaSettings, RenderSettings

FREQUENCIES = ("flat", "gouraud", "phong")
EXTRA_MAPS = ("normal", "height", "alpha", "lightmap")

__all__ = ["render", "FREQUENCIES"]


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


def _radiance(mesh: Mesh, gb, eye: torch.Tensor, material: Material, maps: Mapping,
              lights: Sequence[Light], settings: RenderSettings, frequency: str
              ) -> torch.Tensor:
    occlusion = occluder_for(mesh, settings.shadows)
    dtype, dev = gb.uv.dtype, gb.uv.device
    if frequency == "phong":
        tex = _texels(material, maps, gb.uv, gb.uv_grad, settings)
        return shade_points(material, tex, gb.points, lights, settings, occlusion)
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
    return gb.interpolate(rad, m.faces) if frequency == "gouraud" else rad[gb.face]


def render(mesh: Mesh, camera: Camera, lights: Sequence[Light], material: Material,
           maps: Mapping[str, torch.Tensor | float], settings: RenderSettings | None = None, *,
           frequency: str = "phong", alpha: AlphaSettings | None = None) -> torch.Tensor:
    """Render ``mesh`` seen by ``camera`` under ``lights`` (summed).

    Args:
        material: the model and its constants.
        maps: every parameter of the model (a map ``[H, W, C]`` or a constant), and
            optionally ``"normal"`` ``[H, W, 3]`` (unit tangent-space normals),
            ``"alpha"`` ``[H, W, 1]``, ``"lightmap"`` ``[H, W, 3]``.
        settings: supersampling, light and ambient samples, ambient convention,
            background, shadows and the texture filter (default :class:`RenderSettings`).
        frequency: ``"phong"``, ``"gouraud"`` or ``"flat"`` (module docstring).
        alpha: how ``maps["alpha"]`` applies (default: blend when there is one).
    Returns:
        ``[H, W, 4]``: linear RGB composited over the background, and coverage × alpha.
        Dtype and device follow the mesh's positions.
    """
    settings = RenderSettings() if settings is None else settings
    if frequency not in FREQUENCIES:
        raise ValueError(f"frequency must be one of {FREQUENCIES}, got {frequency!r}")
    _check_maps(material, maps)
    if alpha is None:
        alpha = AlphaSettings("blend" if "alpha" in maps else "opaque")
    if alpha.mode != "opaque" and "alpha" not in maps:
        raise ValueError(f"alpha mode {alpha.mode!r} needs maps['alpha'] [H, W, 1]")
    gb = build_gbuffer(mesh, camera, settings.supersample)
    dtype, dev = gb.uv.dtype, gb.uv.device
    eye = torch.as_tensor(camera.position, dtype=dtype, device=dev)
    rad = _radiance(mesh, gb, eye, material, maps, lights, settings, frequency)
    d = material.spec.diffuse_param
    if d is not None and (settings.ambient == "classic" or "lightmap" in maps):
        rho = _values(maps, [d], [material.spec.param(d).channels], gb.uv, gb.uv_grad,
                      settings)
        amb = classic_ambient(lights, rho) if settings.ambient == "classic" else None
        if amb is not None:
            rad = rad + torch.where((gb.normal * gb.view_dir).sum(-1, keepdim=True) > 0, amb,
                                    torch.zeros_like(amb))
        if "lightmap" in maps:
            rad = rad + rho * _values(maps, ["lightmap"], [3], gb.uv, gb.uv_grad, settings)
    a = torch.ones_like(rad[:, :1])
    if alpha.mode != "opaque":
        a = _values(maps, ["alpha"], [1], gb.uv, gb.uv_grad, settings).clamp(0.0, 1.0)
        if alpha.mode == "test":
            a = (a >= alpha.cutoff).to(rad.dtype)
    acc = resolve(torch.cat([rad * a, a], -1), gb.pixel, gb.weight, gb.height * gb.width)
    bg = torch.as_tensor(settings.background, dtype=rad.dtype, device=dev)
    rgb = acc[:, :3] + (1.0 - acc[:, 3:]) * bg
    return torch.cat([rgb, acc[:, 3:]], -1).view(gb.height, gb.width, 4)
