"""A small PyTorch forward renderer for any model and any lights, with a choice of
shading frequency, parameters from maps, light maps and alpha maps.

It is the reference the image tests hold against Mitsuba, and the torch side of the
viewer's techniques. The fit has its own batched deferred renderer
(``invrender.fit.forward``); both shade with the same BRDFs.

- **Shading frequency** (``frequency``): ``"flat"`` — once per triangle, at its
  centroid with the face normal; ``"gouraud"`` — once per vertex (vertex normal,
  parameters at the vertex uv), radiance interpolated with the perspective-correct
  barycentrics; ``"phong"`` — per fragment (interpolated normal; what the fit does).
- **Texture-driven parameters**: every entry of ``params`` is a map ``[H, W, C]``
  (sampled bilinearly at the uv) or a constant (number or 1-D tensor ``[C]``).
- **Light map** ``[H, W, 3]``: precomputed incident diffuse light (radiance units),
  multiplied in per fragment: ``L += ρ_d(uv) · light_map(uv)``.
- **Alpha map** ``[H, W, 1]``: ``alpha_mode="test"`` discards fragments with
  ``α < alpha_cutoff``; ``"blend"`` composites ``α·L + (1 − α)·background``
  (one layer: the nearest surface; no sorting of transparent layers).

Pixels are box-filtered from ``supersample²`` stratified sub-pixel samples, as
Mitsuba's box pixel filter. No shadows (convex scenes).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

from invrender.ops.raster import interpolate, rasterize
from invrender.ops.texture import sample
from invrender.scene.camera import Camera
from invrender.scene.lights import Light
from invrender.scene.mesh import Mesh
from invrender.shading.brdf import get_brdf, safe_normalize
from invrender.shading.lights import DEFAULT_SAMPLES, shade

FREQUENCIES = ("flat", "gouraud", "phong")

__all__ = ["render", "FREQUENCIES", "face_normals"]


def face_normals(mesh: Mesh) -> torch.Tensor:
    """Unit face normals ``[F, 3]`` oriented like the faces' vertex normals."""
    p = mesh.positions
    f = mesh.faces
    p0, p1, p2 = p[f[:, 0]], p[f[:, 1]], p[f[:, 2]]
    fn = safe_normalize(torch.linalg.cross(p1 - p0, p2 - p0, dim=-1))
    vn = mesh.normals[f].sum(1)
    return torch.where((fn * vn).sum(-1, keepdim=True) < 0, -fn, fn)


def _lookup(value, uv: torch.Tensor, wrap: str):
    if isinstance(value, torch.Tensor) and value.ndim == 3:
        return sample(value, uv, filter="linear", wrap=wrap)
    if isinstance(value, torch.Tensor) and value.ndim == 1:
        return value.expand(*uv.shape[:-1], value.shape[0])
    return value


def _shading_normal(n: torch.Tensor, t: torch.Tensor, b: torch.Tensor, normal_map, uv, wrap):
    if normal_map is None:
        return n
    nt = safe_normalize(sample(normal_map, uv, filter="linear", wrap=wrap))
    return safe_normalize(nt[..., 0:1] * t + nt[..., 1:2] * b + nt[..., 2:3] * n)


def render(mesh: Mesh, camera: Camera, brdf: str | Callable[..., torch.Tensor], params: dict,
           lights: Sequence[Light], *, frequency: str = "phong", supersample: int = 2,
           samples: int = DEFAULT_SAMPLES, normal_map: torch.Tensor | None = None,
           light_map: torch.Tensor | None = None, alpha_map: torch.Tensor | None = None,
           alpha_mode: str = "blend", alpha_cutoff: float = 0.5, background=(0.0, 0.0, 0.0),
           diffuse_param: str | None = None, needs_tangent: bool | None = None,
           wrap: str = "clamp", ambient: str = "classic") -> torch.Tensor:
    """Render ``mesh`` seen by ``camera`` under ``lights``.

    Args:
        brdf: a registered model name (its ``ModelSpec`` supplies ``diffuse_param`` and
            ``needs_tangent``) or a BRDF function.
        params: BRDF keyword arguments: maps ``[H, W, C]`` or constants.
        frequency: ``"flat"``, ``"gouraud"`` or ``"phong"`` (see the module docstring).
        supersample: ``s``, ``s × s`` samples per pixel.
        samples: per area/volume light and shading point.
        normal_map: ``[H, W, 3]`` unit tangent-space normals (optional).
        light_map: ``[H, W, 3]`` (optional); alpha_map: ``[H, W, 1]`` (optional).
        diffuse_param: the parameter that ambient light and light maps multiply.
        ambient: ``"classic"`` (``L_a · ρ_d``, as the real-time viewer) or
            ``"environment"`` (a uniform environment over ``samples`` directions, as
            Mitsuba's ``constant`` emitter and the fit), see
            :func:`invrender.shading.lights.shade`.
    Returns:
        ``[H, W, 4]``: linear RGB composited over ``background``, and coverage × alpha.
    """
    if frequency not in FREQUENCIES:
        raise ValueError(f"frequency must be one of {FREQUENCIES}, got {frequency!r}")
    if alpha_mode not in ("blend", "test"):
        raise ValueError(f"alpha_mode must be 'blend' or 'test', got {alpha_mode!r}")
    if supersample < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    if isinstance(brdf, str):
        from invrender.shading.models import MODELS

        spec = MODELS.get(brdf)
        fn = get_brdf(brdf)
        diffuse_param = diffuse_param or (spec.diffuse_param if spec else None)
        needs_tangent = spec.needs_tangent if (needs_tangent is None and spec) else needs_tangent
    else:
        fn = brdf
    needs_tangent = bool(needs_tangent)
    s = supersample
    big = camera.scaled(s)
    dtype, dev = mesh.positions.dtype, mesh.positions.device
    clip_m = torch.as_tensor(big.world_to_clip(), dtype=torch.float64, device=dev)
    pos_h = torch.cat([mesh.positions.double(),
                       torch.ones(len(mesh.positions), 1, dtype=torch.float64, device=dev)], 1)
    rast = rasterize((pos_h @ clip_m.T)[None], mesh.faces, (big.height, big.width))
    rast.bary = rast.bary.to(dtype)
    covered = rast.mask[0].reshape(-1)
    idx = torch.nonzero(covered).squeeze(1)
    tri = rast.tri_id[0].reshape(-1)[idx]
    attrs = torch.cat([mesh.uvs, mesh.positions, mesh.normals, mesh.tangents], 1).to(dtype)
    a = interpolate(attrs, rast, mesh.faces)[0].reshape(-1, attrs.shape[1])[idx]
    uv = a[:, 0:2]
    eye = torch.as_tensor(camera.position, dtype=dtype, device=dev)
    fnorm = face_normals(mesh).to(dtype)

    def frame(n_raw: torch.Tensor, t4: torch.Tensor):
        n = safe_normalize(n_raw)
        t = safe_normalize(t4[:, :3] - n * (n * t4[:, :3]).sum(-1, keepdim=True))
        b = torch.linalg.cross(n, t, dim=-1)
        b = torch.where(t4[:, 3:4] < 0, -b, b)
        return n, t, b

    def shade_at(p, n_raw, t4, uv_at, n_geo=None):
        n, t, b = frame(n_raw, t4)
        ns = _shading_normal(n, t, b, normal_map, uv_at, wrap)
        prm = {k: _lookup(v, uv_at, wrap) for k, v in params.items()}
        if needs_tangent:
            prm["tangent"], prm["bitangent"] = t, b
        diffuse = prm.get(diffuse_param) if diffuse_param else None
        view = safe_normalize(eye - p)
        return shade(fn, prm, p, ns, view, lights,
                     geometric_normal=n if n_geo is None else n_geo, samples=samples,
                     diffuse=diffuse if isinstance(diffuse, torch.Tensor) else None,
                     ambient=ambient)

    if frequency == "phong":
        # The interpolated normal shades; the face normal decides what is dark (as a
        # shadow ray into the surface would in Mitsuba).
        rad = shade_at(a[:, 2:5], a[:, 5:8], a[:, 8:12], uv, fnorm[tri])
    elif frequency == "gouraud":
        m = mesh
        vrad = shade_at(m.positions.to(dtype), m.normals.to(dtype), m.tangents.to(dtype),
                        m.uvs.to(dtype))
        rad = interpolate(vrad, rast, mesh.faces)[0].reshape(-1, vrad.shape[-1])[idx]
    else:
        f = mesh.faces
        cen = mesh.positions[f].mean(1).to(dtype)
        cuv = mesh.uvs[f].mean(1).to(dtype)
        ct = mesh.tangents[f].mean(1).to(dtype)
        frad = shade_at(cen, fnorm, ct, cuv)
        rad = frad[tri]
    if light_map is not None and diffuse_param is not None and diffuse_param in params:
        rho = _lookup(params[diffuse_param], uv, wrap)
        rad = rad + rho * sample(light_map, uv, filter="linear", wrap=wrap)
    alpha = torch.ones_like(rad[:, :1])
    if alpha_map is not None:
        alpha = sample(alpha_map, uv, filter="linear", wrap=wrap)[:, :1].clamp(0.0, 1.0)
        if alpha_mode == "test":
            alpha = (alpha >= alpha_cutoff).to(rad.dtype)
    row = idx // big.width
    col = idx % big.width
    pixel = (row // s) * camera.width + (col // s)
    w = 1.0 / (s * s)
    hw = camera.height * camera.width
    c = rad.shape[-1]
    acc = rad.new_zeros(hw, c + 1).index_add(0, pixel, torch.cat([rad * alpha, alpha], -1) * w)
    bg = torch.as_tensor(background, dtype=rad.dtype, device=dev).expand(c)
    rgb = acc[:, :c] + (1.0 - acc[:, c:]) * bg
    return torch.cat([rgb, acc[:, c:]], -1).view(camera.height, camera.width, c + 1)
