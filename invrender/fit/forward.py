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
from invrender.ops.texture import sample
from invrender.scene.camera import Camera
from invrender.scene.lights import PointLight
from invrender.scene.maps import MaterialMaps
from invrender.scene.mesh import Mesh
from invrender.shading.brdf import get_brdf, safe_normalize
from invrender.shading.shade import point_light_tensors, shade_point_lights


@dataclass
class GBuffer:
    """The covered sub-pixel samples of one camera, flattened (``N`` samples).

    Attributes:
        pixel: ``[N]`` int64 index of the output pixel (``row · W + col``).
        uv: ``[N, 2]``; position, normal, tangent, bitangent, view_dir: ``[N, 3]``
            (unit shading frame; ``bitangent = w · normal × tangent``).
        weight: box-filter weight of one sample, ``1/s²``.
        coverage: ``[H·W]`` fraction of each pixel's samples on the mesh.
    """

    pixel: torch.Tensor
    uv: torch.Tensor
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


def build_gbuffer(mesh: Mesh, camera: Camera, supersample: int = 2) -> GBuffer:
    """Rasterize ``mesh`` for ``camera`` at ``supersample²`` samples per pixel."""
    if supersample < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    s = supersample
    big = camera.scaled(s)
    clip_m = torch.as_tensor(big.world_to_clip(), dtype=torch.float64)
    pos_h = torch.cat([mesh.positions.double(), torch.ones(len(mesh.positions), 1,
                                                           dtype=torch.float64)], 1)
    clip = (pos_h @ clip_m.T)[None]
    rast = rasterize(clip, mesh.faces, (big.height, big.width))
    attrs = torch.cat([mesh.uvs, mesh.positions, mesh.normals, mesh.tangents], dim=1)
    rast.bary = rast.bary.float()
    a = interpolate(attrs.float(), rast, mesh.faces)[0].view(-1, attrs.shape[1])
    covered = rast.mask[0].view(-1)
    idx = torch.nonzero(covered).squeeze(1)
    a = a[idx]
    uv, p, n, t = a[:, 0:2], a[:, 2:5], a[:, 5:8], a[:, 8:12]
    n = safe_normalize(n)
    tan = safe_normalize(t[:, :3] - n * (n * t[:, :3]).sum(-1, keepdim=True))
    sign = torch.where(t[:, 3:4] < 0, -1.0, 1.0)
    bit = sign * torch.linalg.cross(n, tan)
    eye = torch.as_tensor(camera.position, dtype=torch.float32)
    view = safe_normalize(eye - p)
    row = idx // big.width
    col = idx % big.width
    pixel = (row // s) * camera.width + (col // s)
    coverage = torch.zeros(camera.height * camera.width).index_add_(
        0, pixel, torch.full((len(pixel),), 1.0 / (s * s)))
    return GBuffer(pixel, uv, p, n, tan, bit, view, 1.0 / (s * s), coverage,
                   camera.height, camera.width)


def sample_material(gb: GBuffer, maps: MaterialMaps, wrap: str = "clamp"
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Bilinear lookups at the G-buffer's uv: albedo ``[N, 3]``, roughness ``[N, 1]`` and
    the mapped world normal ``[N, 3]`` (tangent-space normal through the TBN)."""
    albedo = sample(maps.albedo, gb.uv, filter="linear", wrap=wrap)
    rough = sample(maps.roughness, gb.uv, filter="linear", wrap=wrap)
    nt = safe_normalize(sample(maps.normal, gb.uv, filter="linear", wrap=wrap))
    n = safe_normalize(nt[:, 0:1] * gb.tangent + nt[:, 1:2] * gb.bitangent
                       + nt[:, 2:3] * gb.normal)
    return albedo, rough, n


def frame_lights(frames_lights: Sequence[Sequence[PointLight]]
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Pad per-frame light lists to ``[Fr, K, 3]`` positions and intensities (padding has
    intensity 0)."""
    k = max(len(x) for x in frames_lights)
    pos = torch.zeros(len(frames_lights), k, 3)
    inten = torch.zeros(len(frames_lights), k, 3)
    for i, lights in enumerate(frames_lights):
        p, e, _ = point_light_tensors(lights)
        pos[i, : len(lights)] = p
        inten[i, : len(lights)] = e
    return pos, inten


def shade_samples(gb: GBuffer, albedo: torch.Tensor, roughness: torch.Tensor,
                  normal: torch.Tensor, light_pos: torch.Tensor, light_int: torch.Tensor,
                  material: dict) -> torch.Tensor:
    """Radiance ``[N, Fr, 3]`` of every sample for ``Fr`` frames with lights
    ``[Fr, K, 3]`` (each frame sums its K lights)."""
    brdf = get_brdf(material.get("model", "lambert_ggx"))
    fr, k = light_pos.shape[:2]
    params = {"albedo": albedo, "roughness": roughness,
              "k_s": float(material.get("k_s", 0.0))}
    rad = shade_point_lights(brdf, gb.position, normal, gb.normal, gb.view_dir,
                             light_pos.reshape(fr * k, 3), light_int.reshape(fr * k, 3),
                             params, per_light=True)
    return rad.view(-1, fr, k, 3).sum(2)


def resolve(gb: GBuffer, radiance: torch.Tensor) -> torch.Tensor:
    """Box-filter sample radiance ``[N, Fr, 3]`` into images ``[Fr, H·W, 3]``."""
    fr = radiance.shape[1]
    out = radiance.new_zeros(gb.height * gb.width, fr * 3)
    out = out.index_add(0, gb.pixel, radiance.reshape(-1, fr * 3) * gb.weight)
    return out.view(-1, fr, 3).permute(1, 0, 2)


def render(mesh: Mesh, maps: MaterialMaps, camera: Camera, lights: Sequence[PointLight],
           material: dict, supersample: int = 2) -> torch.Tensor:
    """Render one image ``[H, W, 3]`` of ``mesh`` with ``maps`` under ``lights`` (summed).

    This is the PyTorch counterpart of the Mitsuba dataset renderer: direct lighting
    from point lights, no shadows, box-filtered pixels with ``supersample²`` samples.
    """
    gb = build_gbuffer(mesh, camera, supersample)
    albedo, rough, n = sample_material(gb, maps)
    pos, inten = frame_lights([list(lights)])
    rad = shade_samples(gb, albedo, rough, n, pos, inten, material)
    return resolve(gb, rad)[0].view(camera.height, camera.width, 3)
