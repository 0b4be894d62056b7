"""The deferred forward model: rasterize once into a G-buffer, then shade.

Mitsuba integrates each pixel over its area (box filter). The forward model does
the same with ``s × s`` stratified sub-pixel samples per pixel (``supersample = s``),
averaged per pixel; only samples that land on the mesh are stored, so the cost is
proportional to the covered area.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from invrender.ops.raster import interpolate, rasterize
from invrender.ops.texture import (
    LinearOperator,
    bilinear_operator,
    build_mips,
    max_minification,
    mip_operator,
    mip_table,
)
from invrender.scene.camera import Camera
from invrender.scene.lights import AmbientLight, Light
from invrender.scene.maps import MaterialMaps
from invrender.scene.mesh import Mesh
from invrender.shading.brdf import safe_normalize
from invrender.shading.lights import ambient_incident, incident
from invrender.shading.models import ModelSpec, get_model


@dataclass
class GBuffer:
    """The covered sub-pixel samples of one camera, flattened (``N`` samples).

    Attributes:
        pixel: ``[N]`` int64 index of the output pixel (``row · W + col``).
        uv: ``[N, 2]``; uv_grad: ``[N, 4]`` ``(du/dx, dv/dx, du/dy, dv/dy)`` per
            sub-pixel (the footprint each sample is prefiltered over when mipmapping);
            position, normal, tangent, bitangent, view_dir: ``[N, 3]`` (unit shading
            frame; ``bitangent = w · normal × tangent``).
        weight: box-filter weight of one sample, ``1/s²``.
        coverage: ``[H·W]`` fraction of each pixel's samples on the mesh.
    """

    pixel: torch.Tensor
    uv: torch.Tensor
    uv_grad: torch.Tensor
    position: torch.Tensor
    normal: torch.Tensor
    tangent: torch.Tensor
    bitangent: torch.Tensor
    view_dir: torch.Tensor
    weight: float
    coverage: torch.Tensor
    height: int
    width: int

    @property
    def num_samples(self) -> int:
        return int(self.pixel.shape[0])


def build_gbuffer(mesh: Mesh, camera: Camera, supersample: int = 2, *,
                  positions: torch.Tensor | None = None, normals: torch.Tensor | None = None,
                  world_to_camera: torch.Tensor | None = None) -> GBuffer:
    """Rasterize ``mesh`` for ``camera`` at ``supersample²`` samples per pixel.

    Args:
        positions, normals: ``[V, 3]`` vertex positions and normals to use instead of the
            mesh's (the refined geometry of :mod:`invrender.fit.geometry`).
        world_to_camera: ``[4, 4]`` pose to use instead of the camera's (its
            intrinsics are kept).
    Returns:
        The covered samples; differentiable with respect to ``positions``, ``normals``
        and ``world_to_camera`` (through the barycentrics; coverage is not).
    """
    if supersample < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    s = supersample
    big = camera.scaled(s)
    pos = mesh.positions if positions is None else positions
    nrm = mesh.normals if normals is None else normals
    w2c = (torch.as_tensor(camera.world_to_camera(), dtype=torch.float64)
           if world_to_camera is None else world_to_camera.double())
    clip_m = torch.as_tensor(big.projection(), dtype=torch.float64) @ w2c
    pos_h = torch.cat([pos.double(), torch.ones(len(pos), 1, dtype=torch.float64)], 1)
    clip = (pos_h @ clip_m.T)[None]
    rast = rasterize(clip, mesh.faces, (big.height, big.width))
    covered = rast.mask[0].view(-1)
    idx = torch.nonzero(covered).squeeze(1)
    attrs = torch.cat([mesh.uvs.to(pos.dtype), pos, nrm.to(pos.dtype),
                       mesh.tangents.to(pos.dtype)], dim=1).float()
    a = interpolate(attrs, rast, mesh.faces)[0].view(-1, attrs.shape[1])[idx]
    _, uv_grad = interpolate(mesh.uvs.double(), rast, mesh.faces, with_grad=True)
    uv_grad = uv_grad[0].reshape(-1, 4)[idx].float()
    uv, p, n, t = a[:, 0:2], a[:, 2:5], a[:, 5:8], a[:, 8:12]
    n = safe_normalize(n)
    tan = safe_normalize(t[:, :3] - n * (n * t[:, :3]).sum(-1, keepdim=True))
    sign = torch.where(t[:, 3:4] < 0, -1.0, 1.0)
    bit = sign * torch.linalg.cross(n, tan)
    eye = torch.linalg.inv(w2c)[:3, 3].float()
    view = safe_normalize(eye - p)
    row = idx // big.width
    col = idx % big.width
    pixel = (row // s) * camera.width + (col // s)
    coverage = torch.zeros(camera.height * camera.width).index_add_(
        0, pixel, torch.full((len(pixel),), 1.0 / (s * s)))
    return GBuffer(pixel, uv, uv_grad, p, n, tan, bit, view, 1.0 / (s * s), coverage,
                   camera.height, camera.width)


def light_tables(position: torch.Tensor, normal: torch.Tensor, view_dir: torch.Tensor,
                 frame_lights: Sequence[Sequence[Light]], light_samples: int = 16,
                 ambient_samples: int = 256) -> tuple[torch.Tensor, torch.Tensor]:
    """Per sample and frame, the light sample directions and incident factors.

    Args:
        position, normal, view_dir: ``[N, 3]`` of one camera's samples (``normal`` is
            the interpolated surface normal that decides what is above the horizon).
        frame_lights: per frame, the lights that were on.
        light_samples: stratified samples per point for area and volume lights.
        ambient_samples: cosine-weighted hemisphere samples for an ambient light (a
            uniform environment, :func:`~invrender.shading.lights.ambient_incident`;
            glossy lobes need many: 256 is within 2 % of the converged directional albedo
            of GGX at roughness 0.3 except at grazing views).
    Returns:
        ``(light_dir, light_scale)``, both ``[N, F, K, 3]`` (``K`` = the most light samples
        of any frame; padding and samples below the horizon, or seen from below, have a
        zero scale). Differentiable with respect to the inputs.
    """
    frames = []
    for lights in frame_lights:
        inc = [ambient_incident(lt, normal, ambient_samples) if isinstance(lt, AmbientLight)
               else incident(lt, position, light_samples) for lt in lights]
        if not inc:
            z = position.new_zeros(len(position), 1, 3)
            frames.append((z, z))
            continue
        frames.append((torch.cat([i.direction for i in inc], 1),
                       torch.cat([i.radiance for i in inc], 1)))
    K = max([d.shape[1] for d, _ in frames], default=1)
    pad = [(torch.nn.functional.pad(d, (0, 0, 0, K - d.shape[1])),
            torch.nn.functional.pad(e, (0, 0, 0, K - e.shape[1]))) for d, e in frames]
    light_dir = torch.stack([d for d, _ in pad], 1)
    light_scale = torch.stack([e for _, e in pad], 1)
    above = ((normal[:, None, None] * light_dir).sum(-1, keepdim=True) > 0) & (
        (normal * view_dir).sum(-1, keepdim=True)[:, None, None] > 0)
    return light_dir, torch.where(above, light_scale, torch.zeros_like(light_scale))


@dataclass
class SampleBatch:
    """The G-buffers of several cameras concatenated into one flat batch, with the
    frames of each camera padded to ``F``.

    Shading all samples of all frames at once keeps the tensor shapes fixed, so the
    whole step compiles into a few fused kernels.

    Attributes:
        uv ``[N, 2]``; uv_grad ``[N, 4]``; position, normal, tangent, bitangent,
        view_dir ``[N, 3]``; sample_camera ``[N]`` and sample_pixel ``[N]`` (index into
        the ``P`` covered pixels); lights: per camera, per frame, the lights that were on;
        targets ``[P, F, 3]``; frame_valid ``[P, F]`` (1 where the pixel's camera has
        that frame); frame_ids ``[C][F]`` dataset frame indices (``-1`` for padding);
        pixel_camera, pixel_index ``[P]`` (camera and ``row·W + col`` of each pixel).
    """

    uv: torch.Tensor
    uv_grad: torch.Tensor
    position: torch.Tensor
    normal: torch.Tensor
    tangent: torch.Tensor
    bitangent: torch.Tensor
    view_dir: torch.Tensor
    sample_camera: torch.Tensor
    sample_pixel: torch.Tensor
    lights: list[list[list[Light]]]
    targets: torch.Tensor
    frame_valid: torch.Tensor
    frame_ids: list[list[int]]
    pixel_camera: torch.Tensor
    pixel_index: torch.Tensor
    weight: float

    @property
    def num_samples(self) -> int:
        return int(self.uv.shape[0])

    @property
    def frames(self) -> int:
        return int(self.frame_valid.shape[1])


def make_batch(gbuffers: Sequence[GBuffer], frame_ids: Sequence[Sequence[int]],
               lights: Sequence[Sequence[Sequence[Light]]],
               targets: Sequence[torch.Tensor] | None) -> SampleBatch:
    """Concatenate cameras' G-buffers and their frames.

    Args:
        gbuffers: one per camera (same supersampling).
        frame_ids: per camera, the dataset indices of its frames.
        lights: per camera, per frame, the lights that were on.
        targets: per camera ``[Fr, H·W, 3]`` images, or None (zeros).
    """
    if not gbuffers:
        raise ValueError("make_batch needs at least one camera")
    F_ = max(len(f) for f in frame_ids)
    parts: dict[str, list[torch.Tensor]] = {k: [] for k in (
        "uv", "uv_grad", "position", "normal", "tangent", "bitangent", "view_dir",
        "sample_camera", "sample_pixel", "targets", "frame_valid", "pixel_camera",
        "pixel_index")}
    offset = 0
    for c, gb in enumerate(gbuffers):
        pix = torch.nonzero(gb.coverage > 0).squeeze(1)
        compact = torch.full((gb.height * gb.width,), -1, dtype=torch.long)
        compact[pix] = torch.arange(len(pix)) + offset
        for k in ("uv", "uv_grad", "position", "normal", "tangent", "bitangent", "view_dir"):
            parts[k].append(getattr(gb, k))
        parts["sample_camera"].append(torch.full((gb.num_samples,), c, dtype=torch.long))
        parts["sample_pixel"].append(compact[gb.pixel])
        n_fr = len(frame_ids[c])
        tgt = torch.zeros(len(pix), F_, 3)
        if targets is not None:
            tgt[:, :n_fr] = targets[c][:, pix].permute(1, 0, 2)
        parts["targets"].append(tgt)
        valid = torch.zeros(len(pix), F_)
        valid[:, :n_fr] = 1.0
        parts["frame_valid"].append(valid)
        parts["pixel_camera"].append(torch.full((len(pix),), c, dtype=torch.long))
        parts["pixel_index"].append(pix)
        offset += len(pix)
    cat = {k: torch.cat(v) for k, v in parts.items()}
    ids = [list(f) + [-1] * (F_ - len(f)) for f in frame_ids]
    return SampleBatch(lights=[[list(fl) for fl in cam] for cam in lights], frame_ids=ids,
                       weight=gbuffers[0].weight, **cat)


@dataclass
class FixedShading:
    """Everything of a :class:`SampleBatch` that stays constant while only the maps
    change: the bilinear lookups as a sparse operator, the box filter as a sparse
    operator, and per (sample, frame, light sample) the unit direction toward the light
    and the incident factor ``E`` (a point light's ``I / (kc + kl·d + kq·d²)``, a
    directional light's irradiance, an area or volume light's stratified sample
    weights; zero where light or viewer is below the geometric normal).

    Attributes:
        lookup: ``[N, R·R]`` operator; resolve: ``[P, N]`` operator (weights ``1/s²``).
        light_dir, light_scale: ``[N, F·K, 3]`` (``K`` light samples per frame, padded).
    """

    lookup: LinearOperator
    resolve: LinearOperator
    tangent: torch.Tensor
    bitangent: torch.Tensor
    normal: torch.Tensor
    view_dir: torch.Tensor
    light_dir: torch.Tensor
    light_scale: torch.Tensor
    frames: int
    lights: int
    minification: float = 0.0
    map_size: tuple[int, int] | None = None  # set when ``lookup`` reads the pyramid

    @property
    def mipmapped(self) -> bool:
        return self.map_size is not None

    def look_up(self, texels_table: torch.Tensor) -> torch.Tensor:
        """``[N, C]`` map values at the samples from the ``[R·R, C]`` texel table
        (through the pyramid when mipmapped)."""
        if self.map_size is not None:
            h, w = self.map_size
            texels_table = mip_table(build_mips(texels_table.reshape(h, w, -1)))
        return self.lookup(texels_table)


@dataclass(frozen=True)
class TextureFilter:
    """How the fit looks up its maps (OpenGL semantics, see :func:`invrender.ops.sample`).

    ``mip="linear"`` prefilters every sample over its sub-pixel footprint (trilinear,
    anisotropic up to ``max_anisotropy`` probes where the footprint is elongated); the
    pyramid is skipped when no sample is minified (then all modes read level 0).
    """

    mip: str = "linear"
    max_anisotropy: int = 16
    wrap: str = "clamp"


DEFAULT_TEXTURE = TextureFilter()


def prepare_fixed(batch: SampleBatch, map_size: tuple[int, int],
                  texture: TextureFilter = DEFAULT_TEXTURE, light_samples: int = 16,
                  ambient_samples: int = 256) -> FixedShading:
    """Precompute the fixed parts of shading ``batch`` with maps of ``map_size``.

    Args:
        texture: the lookup filter (mipmapping only where some sample is minified).
        light_samples, ambient_samples: see :func:`light_tables`.
    """
    b = batch
    F_ = b.frames
    per_camera = []
    for c, cam_lights in enumerate(b.lights):
        sel = b.sample_camera == c
        per_camera.append(light_tables(b.position[sel], b.normal[sel], b.view_dir[sel],
                                       cam_lights, light_samples, ambient_samples))
    K = max([d.shape[2] for d, _ in per_camera], default=1)
    n = b.num_samples
    light_dir = torch.zeros(n, F_, K, 3)
    light_scale = torch.zeros(n, F_, K, 3)
    for c, (d, e) in enumerate(per_camera):
        idx = torch.nonzero(b.sample_camera == c).squeeze(1)
        light_dir[idx, : d.shape[1], : d.shape[2]] = d
        light_scale[idx, : e.shape[1], : e.shape[2]] = e
    P = b.targets.shape[0]
    resolve = LinearOperator(b.sample_pixel, torch.arange(n),
                             torch.full((n,), float(b.weight)), (P, n))
    rho = max_minification(b.uv_grad, map_size) if b.num_samples else 0.0
    mipmapped = texture.mip != "none" and rho > 1.0
    if mipmapped:
        lookup = mip_operator(b.uv, b.uv_grad, map_size, filter="linear", mip=texture.mip,
                              wrap=texture.wrap, max_anisotropy=texture.max_anisotropy)
    else:  # nothing minified: every mip mode reads level 0 only
        lookup = bilinear_operator(b.uv, map_size, texture.wrap)
    return FixedShading(lookup, resolve, b.tangent, b.bitangent, b.normal, b.view_dir,
                        light_dir.view(n, F_ * K, 3).contiguous(),
                        light_scale.view(n, F_ * K, 3).contiguous(), F_, K, rho,
                        tuple(map_size) if mipmapped else None)


def render(mesh: Mesh, maps: MaterialMaps | dict[str, torch.Tensor], camera: Camera,
           lights: Sequence[Light], material: dict, supersample: int = 2,
           light_samples: int = 16, texture: TextureFilter = DEFAULT_TEXTURE,
           ambient_samples: int = 256) -> torch.Tensor:
    """Render one image ``[H, W, 3]`` of ``mesh`` with ``maps`` under ``lights`` (summed).

    The PyTorch counterpart of the Mitsuba dataset renderer (direct lighting, no
    shadows, box-filtered pixels with ``supersample²`` samples), through the same fixed
    shading path as the fit.

    Args:
        maps: :class:`MaterialMaps` (``lambert_ggx``) or ``{param: [R, R, C], "normal":
            [R, R, 3]}`` for any registered model.
    """
    values = maps.as_dict() if isinstance(maps, MaterialMaps) else maps
    spec = get_model(material.get("model", "lambert_ggx"))
    gb = build_gbuffer(mesh, camera, supersample)
    batch = make_batch([gb], [[0]], [[list(lights)]], None)
    size = tuple(values["normal"].shape[:2])
    fixed = prepare_fixed(batch, size, texture, light_samples, ambient_samples)
    pix = render_fixed(stack_maps(values, spec), fixed, material)[:, 0]
    out = pix.new_zeros(camera.height * camera.width, 3)
    out[batch.pixel_index] = pix
    return out.view(camera.height, camera.width, 3)


def stack_maps(values: dict[str, torch.Tensor], spec: ModelSpec) -> torch.Tensor:
    """``[R·R, C + 3]`` texel table for ``lookup``: the model's parameter maps in the
    order of ``spec.params``, then the tangent-space normal map.

    Args:
        values: ``{param name: [R, R, channels], "normal": [R, R, 3]}``.
    """
    parts = [values[p.name] for p in spec.params] + [values["normal"]]
    return torch.cat(parts, dim=-1).reshape(-1, sum(spec.channels()) + 3)


def shade_fixed_samples(texels: torch.Tensor, tangent: torch.Tensor, bitangent: torch.Tensor,
                        normal: torch.Tensor, view_dir: torch.Tensor, light_dir: torch.Tensor,
                        light_scale: torch.Tensor, frames: int, lights: int, model: str,
                        constants: dict[str, float]) -> torch.Tensor:
    """Per-sample radiance ``[N, F·3]`` from looked-up texels ``[N, C + 3]`` (pure
    elementwise work: the part worth compiling)."""
    spec = get_model(model)
    params, start = {}, 0
    for p in spec.params:
        params[p.name] = texels[:, None, start:start + p.channels]
        start += p.channels
    nt = safe_normalize(texels[:, start:start + 3])
    n = safe_normalize(nt[:, 0:1] * tangent + nt[:, 1:2] * bitangent + nt[:, 2:3] * normal)
    n_ = n[:, None]
    if getattr(spec, "needs_tangent", False):
        t = safe_normalize(tangent - n * (n * tangent).sum(-1, keepdim=True))
        params["tangent"] = t[:, None]
        params["bitangent"] = torch.linalg.cross(n, t)[:, None]
    f = spec.brdf(n_, light_dir, view_dir[:, None], **params, **constants)
    cos_l = (n_ * light_dir).sum(-1, keepdim=True).clamp_min(0.0)
    rad = f * light_scale * cos_l
    return rad.view(-1, frames, lights, 3).sum(2).reshape(-1, frames * 3)


def render_fixed(texels_table: torch.Tensor, fixed: FixedShading, material: dict,
                 shade_fn=shade_fixed_samples) -> torch.Tensor:
    """Radiance ``[P, F, 3]`` of every covered pixel in every frame.

    Args:
        texels_table: ``[R·R, C + 3]`` from :func:`stack_maps`.
        material: the dataset's ``{"model": name, **constants}``.
        shade_fn: :func:`shade_fixed_samples` or a compiled version of it.
    """
    fx = fixed
    spec = get_model(material.get("model", "lambert_ggx"))
    tex = fx.look_up(texels_table)
    rad = shade_fn(tex, fx.tangent, fx.bitangent, fx.normal, fx.view_dir, fx.light_dir,
                   fx.light_scale, fx.frames, fx.lights, spec.name,
                   spec.resolve_constants(material))
    return fx.resolve(rad).view(-1, fx.frames, 3)
