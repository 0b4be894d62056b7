"""The G-buffer: every covered sub-pixel sample of one camera, flattened.

Built from :func:`~invrender.ops.raster.rasterize` and
:func:`~invrender.ops.raster.interpolate` at ``s × s`` stratified samples per pixel
(``s = supersample``, the pixel centres of the camera scaled by ``s``), or, for a
camera whose film has a wider pixel filter (``Camera.pixel_filter``), at the ``s²``
offsets of :meth:`~invrender.scene.pixel_filter.PixelFilter.pattern` (one rasterization
per offset, each of the camera's own size); only samples that land on the mesh are stored,
so every later stage costs in proportion to the covered area. Tensors live on the
mesh's device, in the dtype of its positions (or of ``positions`` when given).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import torch

from invrender.mapping.frame import SurfaceFrame, surface_frame
from invrender.ops.raster import Rasterization, interpolate, rasterize
from invrender.render.core import SurfacePoints
from invrender.scene.camera import Camera, clip_range
from invrender.scene.mesh import Mesh, face_normals, face_tangents
from invrender.shading.brdf import safe_normalize
from invrender.shading.settings import check_tangent_frame

__all__ = ["GBuffer", "build_gbuffer", "build_gbuffers", "fitted_world_to_clip",
           "pixel_coverage", "resolve", "sample_hits"]

_VIEWS_PER_PASS = 8  # views rasterized together (bounds the full-image buffers' memory)
#: The G-buffer's fields with a row per sample (besides the frame's).
_PER_SAMPLE = ("pixel", "face", "bary", "uv", "uv_grad", "position", "view_dir", "face_normal",
               "sample")
_FRAME = ("normal", "tangent", "bitangent")


@dataclass(frozen=True)
class GBuffer:
    """The covered sub-pixel samples of one camera (``N`` of them).

    Attributes:
        pixel: ``[N]`` int64 output pixel ``row · W + col`` of each sample.
        face: ``[N]`` int64 triangle of each sample; bary: ``[N, 3]`` its perspective-
            correct barycentric weights (of the triangle's vertices 0, 1, 2).
        uv: ``[N, 2]``; uv_grad: ``[N, 4]`` ``(∂u/∂x, ∂v/∂x, ∂u/∂y, ∂v/∂y)`` per
            sub-pixel (the footprint a lookup is prefiltered over).
        position, view_dir: ``[N, 3]`` world position and unit direction to the eye.
        frame: the unit shading frame (interpolated normal, tangent, bitangent).
        face_normal: ``[N, 3]`` unit geometric normal of the sample's triangle.
        coverage: ``[H·W]`` fraction of each pixel's samples on the mesh.
        height, width: the image size; supersample: ``s``.
        sample: ``[N]`` int64 sub-pixel sample ``row · W·s + col`` of the ``s``-times
            larger grid (which samples of two G-buffers of one camera coincide); with a
            wider pixel filter, sample ``(ky, kx)`` of pixel ``(r, c)`` is ``(r·s + ky) ·
            W·s + c·s + kx``, the sorted order.
    """

    pixel: torch.Tensor
    face: torch.Tensor
    bary: torch.Tensor
    uv: torch.Tensor
    uv_grad: torch.Tensor
    position: torch.Tensor
    view_dir: torch.Tensor
    frame: SurfaceFrame
    face_normal: torch.Tensor
    coverage: torch.Tensor
    height: int
    width: int
    supersample: int
    sample: torch.Tensor

    @property
    def num_samples(self) -> int:
        return int(self.pixel.shape[0])

    @property
    def weight(self) -> float:
        """Box-filter weight of one sample, ``1/s²``."""
        return 1.0 / (self.supersample * self.supersample)

    @property
    def normal(self) -> torch.Tensor:
        return self.frame.normal

    @property
    def stratum(self) -> torch.Tensor:
        """``[N]`` each sample's place in its pixel, ``(row mod s) · s + (col mod s)``."""
        s, width = self.supersample, self.width * self.supersample
        return (self.sample // width % s) * s + self.sample % width % s

    @property
    def points(self) -> SurfacePoints:
        """The samples as :class:`~invrender.render.core.SurfacePoints`."""
        return SurfacePoints(self.position, self.view_dir, self.frame, self.face_normal,
                             self.stratum, self.supersample ** 2)

    def select(self, index: torch.Tensor) -> GBuffer:
        """The samples ``index`` (an index or a mask ``[N]``), the coverage kept."""
        frame = SurfaceFrame(*(getattr(self.frame, k)[index] for k in _FRAME))
        return replace(self, frame=frame, **{k: getattr(self, k)[index] for k in _PER_SAMPLE})

    @staticmethod
    def concatenated(parts: Sequence[GBuffer], coverage: torch.Tensor) -> GBuffer:
        """The samples of ``parts`` (of one camera and ``s``) in turn, with ``coverage``."""
        frame = SurfaceFrame(*(torch.cat([getattr(g.frame, k) for g in parts]) for k in _FRAME))
        return replace(parts[0], frame=frame, coverage=coverage,
                       **{k: torch.cat([getattr(g, k) for g in parts]) for k in _PER_SAMPLE})

    @staticmethod
    def merged(first: GBuffer, keep_first: torch.Tensor, second: GBuffer,
               keep_second: torch.Tensor) -> GBuffer:
        """The samples ``keep_first`` of ``first`` followed by ``keep_second`` of
        ``second`` (a G-buffer of the same camera and ``s``), coverage recounted."""
        joined = GBuffer.concatenated([first.select(keep_first), second.select(keep_second)],
                                      first.coverage)
        pixel = joined.pixel
        coverage = torch.zeros_like(first.coverage).index_add_(
            0, pixel, torch.full((len(pixel),), first.weight, dtype=first.coverage.dtype,
                                 device=pixel.device))
        return replace(joined, coverage=coverage)

    def interpolate(self, vertex_values: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
        """Per-vertex values ``[V, C]`` at the samples ``[N, C]`` (barycentric)."""
        corners = vertex_values[faces.to(self.face.device)[self.face]]  # [N, 3, C]
        return (corners * self.bary.to(corners.dtype)[..., None]).sum(1)


def fitted_world_to_clip(camera: Camera, pos_h: torch.Tensor, w2c: torch.Tensor
                         ) -> tuple[torch.Tensor, float, float]:
    """``(world_to_clip [4, 4], near, far)`` for ``camera`` at the pose ``w2c`` (float64,
    differentiable in it), its depth range fitted to the homogeneous vertices ``pos_h``
    ``[V, 4]`` (:func:`~invrender.scene.camera.clip_range`)."""
    depth = -(pos_h.detach() @ w2c.detach()[2])
    near, far = clip_range(float(depth.min()), float(depth.max())) if len(depth) else (1, 2)
    proj = torch.as_tensor(camera.projection(near, far), dtype=torch.float64,
                           device=pos_h.device)
    return proj @ w2c, near, far


def _clip(camera: Camera, s: int, pos_h: torch.Tensor, w2c: torch.Tensor) -> torch.Tensor:
    """Clip-space vertices ``[V, 4]`` of ``camera`` at ``s x`` its resolution."""
    return pos_h @ fitted_world_to_clip(camera.scaled(s), pos_h, w2c)[0].T


def _gbuffer(mesh: Mesh, rast: Rasterization, camera: Camera, s: int, pos: torch.Tensor,
             nrm: torch.Tensor, w2c: torch.Tensor, tangent_frame: str) -> GBuffer:
    """The covered samples of one view's rasterization ``[1, H·s, W·s]``."""
    dtype, device = pos.dtype, pos.device
    width = camera.width * s
    idx = torch.nonzero(rast.mask[0].view(-1)).squeeze(1)
    # the covered samples only, as a [1, 1, N] rasterization (interpolating the whole
    # image and keeping its covered part does the same work on every background pixel)
    grad = None if rast.bary_grad is None else rast.bary_grad[0].reshape(-1, 4)[idx]
    covered = Rasterization(rast.tri_id[0].view(-1)[idx].view(1, 1, -1),
                            rast.bary[0].reshape(-1, 2)[idx].view(1, 1, -1, 2),
                            rast.depth[0].reshape(-1)[idx].view(1, 1, -1),
                            None if grad is None else grad.view(1, 1, -1, 4))
    face = covered.tri_id.view(-1)
    b01 = covered.bary.view(-1, 2).to(dtype)
    bary = torch.cat([b01, 1.0 - b01.sum(-1, keepdim=True)], -1)
    attrs = torch.cat([mesh.uvs.to(dtype), pos, nrm, mesh.tangents.to(dtype)], dim=1)
    a = interpolate(attrs, covered, mesh.faces).view(-1, attrs.shape[1])
    _, uv_grad = interpolate(mesh.uvs.to(device, torch.float64), covered, mesh.faces,
                             with_grad=True)
    uv_grad = uv_grad.reshape(-1, 4).to(dtype)
    p = a[:, 2:5]
    tangent = a[:, 8:12]
    if tangent_frame == "face":
        tangent = face_tangents(pos, mesh.faces.to(device), mesh.uvs.to(device, dtype), face,
                                tangent)
    frame = surface_frame(a[:, 5:8], tangent)
    eye = torch.linalg.inv(w2c)[:3, 3].to(dtype)
    geo = face_normals(pos, mesh.faces.to(device), nrm)[face]
    row, col = idx // width, idx % width
    pixel = (row // s) * camera.width + (col // s)
    coverage = torch.zeros(camera.height * camera.width, dtype=dtype, device=device).index_add_(
        0, pixel, torch.full((len(pixel),), 1.0 / (s * s), dtype=dtype, device=device))
    return GBuffer(pixel, face, bary, a[:, 0:2], uv_grad, p, safe_normalize(eye - p), frame,
                   geo.to(dtype), coverage, camera.height, camera.width, s, idx)


def _check(supersample: int, tangent_frame: str) -> None:
    if supersample < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    check_tangent_frame(tangent_frame)


def build_gbuffer(mesh: Mesh, camera: Camera, supersample: int = 2, *,
                  positions: torch.Tensor | None = None, normals: torch.Tensor | None = None,
                  world_to_camera: torch.Tensor | None = None,
                  tangent_frame: str = "vertex") -> GBuffer:
    """Rasterize ``mesh`` for ``camera`` at ``supersample²`` samples per pixel.

    Args:
        positions, normals: ``[V, 3]`` vertex positions and normals to use instead of the
            mesh's (refined geometry); their dtype is the G-buffer's.
        world_to_camera: ``[4, 4]`` pose to use instead of the camera's (intrinsics kept).
        tangent_frame: the frame's tangent, ``"vertex"`` or ``"face"``
            (:data:`~invrender.shading.settings.TANGENT_FRAMES`).
    Returns:
        The covered samples; differentiable with respect to ``positions``, ``normals``
        and ``world_to_camera`` through the barycentrics (coverage is not).
    """
    _check(supersample, tangent_frame)
    pos = mesh.positions if positions is None else positions
    nrm = (mesh.normals if normals is None else normals).to(pos.dtype)
    w2c = (_world_to_camera(camera, pos.device) if world_to_camera is None
           else world_to_camera.to(torch.float64))
    make = _rasterized if camera.pixel_filter.is_box else _filtered
    return make([camera], supersample, mesh, pos, nrm, _homogeneous(pos), [w2c],
                tangent_frame)[0]


def build_gbuffers(mesh: Mesh, cameras: Sequence[Camera], supersample: int = 2, *,
                   tangent_frame: str = "vertex") -> list[GBuffer]:
    """:func:`build_gbuffer` of several cameras, those of one image size (and pixel
    filter) rasterized in one pass (the rasterizer bins every view's triangles
    together)."""
    _check(supersample, tangent_frame)
    pos, nrm = mesh.positions, mesh.normals.to(mesh.positions.dtype)
    pos_h = _homogeneous(pos)
    w2cs = [_world_to_camera(c, pos.device) for c in cameras]
    out: list[GBuffer | None] = [None] * len(cameras)
    by_filter: dict = {}
    for k, c in enumerate(cameras):
        by_filter.setdefault(c.pixel_filter, []).append(k)
    for film, ks in by_filter.items():
        make = _rasterized if film.is_box else _filtered
        views = make([cameras[k] for k in ks], supersample, mesh, pos, nrm, pos_h,
                     [w2cs[k] for k in ks], tangent_frame)
        for k, gb in zip(ks, views, strict=True):
            out[k] = gb
    return out


def _rasterized(cameras: list[Camera], s: int, mesh: Mesh, pos: torch.Tensor,
                nrm: torch.Tensor, pos_h: torch.Tensor, w2cs: list[torch.Tensor],
                tangent_frame: str) -> list[GBuffer]:
    """The views' G-buffers on their ``s``-times grids, by image size and in passes of
    at most ``_VIEWS_PER_PASS`` views."""
    out: list[GBuffer | None] = [None] * len(cameras)
    by_size: dict[tuple[int, int], list[int]] = {}
    for k, c in enumerate(cameras):
        by_size.setdefault((c.height, c.width), []).append(k)
    for (h, w), ks in by_size.items():
        for start in range(0, len(ks), _VIEWS_PER_PASS):
            chunk = ks[start:start + _VIEWS_PER_PASS]
            clip = torch.stack([_clip(cameras[k], s, pos_h, w2cs[k]) for k in chunk])
            rast = rasterize(clip, mesh.faces, (h * s, w * s))
            for b, k in enumerate(chunk):
                one = Rasterization(rast.tri_id[b:b + 1], rast.bary[b:b + 1],
                                    rast.depth[b:b + 1], rast.bary_grad[b:b + 1])
                out[k] = _gbuffer(mesh, one, cameras[k], s, pos, nrm, w2cs[k], tangent_frame)
    return out


def _filtered(cameras: list[Camera], s: int, mesh: Mesh, pos: torch.Tensor,
              nrm: torch.Tensor, pos_h: torch.Tensor, w2cs: list[torch.Tensor],
              tangent_frame: str) -> list[GBuffer]:
    """The views' G-buffers (of cameras with one pixel filter) with sample ``k`` of each
    pixel at the filter's offset ``pattern(s)[k]``: one rasterization per offset of the
    cameras with their principal points moved by ``−(dx, dy)``, interleaved into the
    ``s``-times grid's sample numbers (``k`` as the stratum ``(k // s, k % s)``)."""
    parts: list[list[GBuffer]] = [[] for _ in cameras]
    for dx, dy in cameras[0].pixel_filter.pattern(s):
        moved = [replace(c, cx=c.cx - float(dx), cy=c.cy - float(dy)) for c in cameras]
        for k, gb in enumerate(_rasterized(moved, 1, mesh, pos, nrm, pos_h, w2cs,
                                           tangent_frame)):
            parts[k].append(gb)
    return [_interleaved(views, cam, s) for views, cam in zip(parts, cameras, strict=True)]


def _interleaved(parts: list[GBuffer], camera: Camera, s: int) -> GBuffer:
    """One G-buffer of ``s²`` one-sample-per-pixel ``parts`` (offset ``(ky, kx)`` at
    ``parts[ky · s + kx]``), its samples in the order of their numbers."""
    width = camera.width
    numbered = [replace(gb, supersample=s, uv_grad=gb.uv_grad / s,
                        sample=(gb.pixel // width * s + k // s) * (width * s)
                        + gb.pixel % width * s + k % s) for k, gb in enumerate(parts)]
    coverage = torch.stack([gb.coverage for gb in parts]).sum(0) / (s * s)
    joined = GBuffer.concatenated(numbered, coverage)
    return joined.select(torch.argsort(joined.sample))


def _homogeneous(positions: torch.Tensor) -> torch.Tensor:
    """``[V, 4]`` float64 homogeneous vertices of ``positions [V, 3]``."""
    return torch.cat([positions.double(), torch.ones(len(positions), 1, dtype=torch.float64,
                                                     device=positions.device)], 1)


def _world_to_camera(camera: Camera, device: torch.device) -> torch.Tensor:
    return torch.as_tensor(camera.world_to_camera(), dtype=torch.float64, device=device)


def sample_hits(mesh: Mesh, camera: Camera, supersample: int) -> torch.Tensor:
    """``[H·s, W·s]`` bool: which of each pixel's ``s × s`` stratified samples land on
    ``mesh`` (the rasterizer's coverage alone: nothing interpolated)."""
    pos_h = _homogeneous(mesh.positions)
    w2c = _world_to_camera(camera, pos_h.device)
    s, h, w = supersample, camera.height, camera.width
    return rasterize(_clip(camera, s, pos_h, w2c)[None], mesh.faces, (h * s, w * s)).mask[0]


def pixel_coverage(mesh: Mesh, camera: Camera, supersample: int) -> torch.Tensor:
    """``[H, W]`` the fraction of each pixel's ``supersample²`` samples on ``mesh``."""
    s, h, w = supersample, camera.height, camera.width
    return sample_hits(mesh, camera, s).view(h, s, w, s).double().mean((1, 3))


def resolve(values: torch.Tensor, pixel: torch.Tensor, weight: float | torch.Tensor,
            num_pixels: int) -> torch.Tensor:
    """The box filter: per pixel the weighted sum ``[P, C]`` of sample values ``[N, C]``
    (``pixel [N]`` in ``[0, P)``; ``weight`` a number or ``[N, 1]``)."""
    out = values.new_zeros(num_pixels, values.shape[-1])
    return out.index_add(0, pixel, values * weight)
