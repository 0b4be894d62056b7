"""The surface metric of a uv layout: how a step on the surface becomes a step in uv.

A height map displaces the surface along its normal, so the normal it implies depends
on how long a texel is on the surface: on a UV sphere a texel near the pole is far
shorter along ``u`` than one at the equator, and a texture atlas packs charts at
different scales. :class:`SurfaceMetric` holds, per texel, the matrix ``P`` that turns
a surface step ``a·T + b·B`` (world units along the tangent frame) into the uv step
``(Δu, Δv) = P (a, b)``; by the chain rule the slope of a surface function ``h`` along
``(T, B)`` is then ``Pᵀ (∂h/∂u, ∂h/∂v)``.

On a triangle with ``J = [∂p/∂u, ∂p/∂v]`` (``3 × 2``) and ``G = JᵀJ``, the uv
coordinates as functions on the surface have the gradients ``J G⁻¹``, so
``P = G⁻¹ Jᵀ [T B]`` (exact for any affine map on the triangle, skewed or not). The
metric is rasterized from the mesh into uv space at the texel centres (``T``, ``B``
from the interpolated vertex frame, as the shading uses them); texels outside every
triangle take the values of the nearest covered texel, so lookups that straddle a
chart's edge read sensible data. Charts (faces connected through shared vertices) are
recorded per texel: finite differences never cross from one chart to another, since
texels that are neighbours in the image need not be neighbours on the surface.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from invrender.mapping.frame import surface_frame
from invrender.ops.raster import interpolate, rasterize
from invrender.scene.mesh import Mesh, face_uv_derivatives
from invrender.shading.settings import check_tangent_frame

__all__ = ["SurfaceMetric", "texel_metric", "affine_metric", "vertex_uv_metric",
           "face_charts"]


@dataclass(frozen=True)
class SurfaceMetric:
    """Per-texel uv-per-world-unit matrices of a mesh's uv layout.

    Attributes:
        uv_per_world: ``[H, W, 2, 2]`` ``P`` with ``(Δu, Δv) = P (a, b)`` for a surface
            step ``a·T + b·B``.
        chart: ``[H, W]`` int64 chart of each texel (texels of different charts are not
            neighbours on the surface).
        covered: ``[H, W]`` bool, the texel centre lies on the mesh (others copy the
            nearest covered texel).
        handedness: ``[H, W]`` ``±1``, the tangent frame's handedness ``w`` (``-1`` on
            mirrored charts, where ``B = −N × T``).
    """

    uv_per_world: torch.Tensor
    chart: torch.Tensor
    covered: torch.Tensor
    handedness: torch.Tensor | None = None

    @property
    def size(self) -> tuple[int, int]:
        return int(self.chart.shape[0]), int(self.chart.shape[1])

    def to(self, device: torch.device | str | None = None,
           dtype: torch.dtype | None = None) -> SurfaceMetric:
        hand = None if self.handedness is None else self.handedness.to(device)
        return SurfaceMetric(self.uv_per_world.to(device=device, dtype=dtype),
                             self.chart.to(device), self.covered.to(device), hand)

    def resized(self, size: tuple[int, int]) -> SurfaceMetric:
        """The metric sampled at another texel grid (nearest texel)."""
        h, w = self.size
        rows = ((torch.arange(size[0]) + 0.5) * h / size[0]).long().clamp_max(h - 1)
        cols = ((torch.arange(size[1]) + 0.5) * w / size[1]).long().clamp_max(w - 1)
        rows, cols = rows.to(self.chart.device), cols.to(self.chart.device)
        hand = None if self.handedness is None else self.handedness[rows][:, cols]
        return SurfaceMetric(self.uv_per_world[rows][:, cols], self.chart[rows][:, cols],
                             self.covered[rows][:, cols], hand)

    def world_per_texel(self) -> torch.Tensor:
        """``[H, W, 2]`` world length of one texel step along ``u`` and along ``v``."""
        h, w = self.size
        inv = torch.linalg.inv(self.uv_per_world)  # (a, b) per unit (Δu, Δv)
        return torch.stack([inv[..., :, 0].norm(dim=-1) / w, inv[..., :, 1].norm(dim=-1) / h],
                           -1)


def affine_metric(uv_scale: tuple[float, float], size: tuple[int, int],
                  dtype: torch.dtype = torch.float32, device=None) -> SurfaceMetric:
    """The metric of an affine, axis-aligned uv layout with ``|∂p/∂u| = uv_scale[0]``
    and ``|∂p/∂v| = uv_scale[1]`` (``B`` toward decreasing ``v``), e.g. a quad."""
    su, sv = float(uv_scale[0]), float(uv_scale[1])
    if su <= 0 or sv <= 0:
        raise ValueError(f"uv_scale must be positive, got {uv_scale}")
    p = torch.tensor([[1.0 / su, 0.0], [0.0, -1.0 / sv]], dtype=dtype, device=device)
    h, w = size
    return SurfaceMetric(p.expand(h, w, 2, 2).clone(),
                         torch.zeros(h, w, dtype=torch.long, device=device),
                         torch.ones(h, w, dtype=torch.bool, device=device),
                         torch.ones(h, w, device=device))


def face_charts(faces: torch.Tensor, num_vertices: int) -> torch.Tensor:
    """``[F]`` int64 chart of each face: faces connected through shared vertices (uv is
    per vertex, so a uv seam splits the vertices and separates the charts)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = faces.detach().cpu().long().numpy()
    if len(f) == 0:
        return torch.zeros(0, dtype=torch.long)
    rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    adj = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(num_vertices, num_vertices))
    _, label = connected_components(adj, directed=False)
    return torch.from_numpy(label[f[:, 0]].astype(np.int64))


def _face_uv_per_world(mesh: Mesh) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per face ``J`` ``[F, 3, 2]``, ``G⁻¹`` ``[F, 2, 2]`` and a validity mask ``[F]``
    (non-degenerate in uv and in world space)."""
    dpdu, dpdv, _ = face_uv_derivatives(mesh.positions.double(), mesh.faces,
                                        mesh.uvs.double())
    jac = torch.stack([dpdu, dpdv], -1)
    gram = jac.transpose(-1, -2) @ jac
    det = torch.linalg.det(gram)
    scale = (gram[:, 0, 0] * gram[:, 1, 1]).clamp_min(1e-300)
    ok = (det > 1e-10 * scale) & torch.isfinite(det) & (det > 0)
    safe = torch.where(ok[:, None, None], gram, torch.eye(2, dtype=gram.dtype).expand_as(gram))
    return jac, torch.linalg.inv(safe), ok


def texel_metric(mesh: Mesh, size: tuple[int, int], tangent_frame: str = "vertex"
                 ) -> SurfaceMetric:
    """Rasterize the metric of ``mesh``'s uv layout at the centres of an ``H × W`` grid.

    uv outside ``[0, 1]`` (tiled layouts) is not unwrapped: where no texel centre lies on
    a usable triangle the mesh's mean affine metric (:meth:`Mesh.uv_scale`) is used.
    ``tangent_frame`` is the frame ``T``, ``B`` of the shading
    (:attr:`~invrender.shading.settings.RenderSettings.tangent_frame`: ``"face"`` takes
    each face's own ``∂p/∂u``, :meth:`Mesh.with_face_tangents`).

    Returns:
        :class:`SurfaceMetric` on the CPU, float32.
    """
    check_tangent_frame(tangent_frame)
    h, w = int(size[0]), int(size[1])
    jac, gram_inv, ok = _face_uv_per_world(mesh)
    uv = mesh.uvs.double().cpu()
    clip = torch.stack([2 * uv[:, 0] - 1, 1 - 2 * uv[:, 1], torch.zeros_like(uv[:, 0]),
                        torch.ones_like(uv[:, 0])], -1)
    faces = mesh.faces.cpu()
    rast = rasterize(clip[None], faces, (h, w))
    tri = rast.tri_id[0]
    covered = tri >= 0
    covered &= ok[tri.clamp_min(0)]
    framed = mesh.with_face_tangents() if tangent_frame == "face" else mesh
    frame_attr = torch.cat([framed.normals, framed.tangents], 1).double().cpu()
    attrs = interpolate(frame_attr, rast, framed.faces.cpu())[0]
    fr = surface_frame(attrs[..., :3], attrs[..., 3:7])
    tb = torch.stack([fr.tangent, fr.bitangent], -1)  # [H, W, 3, 2]
    t = tri.clamp_min(0)
    p = gram_inv[t] @ jac[t].transpose(-1, -2) @ tb  # [H, W, 2, 2]
    chart = face_charts(faces, len(mesh.positions))[t] if len(faces) else t
    if not bool(covered.any()):
        return affine_metric(mesh.uv_scale(), (h, w))
    from scipy.ndimage import distance_transform_edt

    _, (ri, ci) = distance_transform_edt(~covered.numpy(), return_indices=True)
    ri, ci = torch.from_numpy(ri), torch.from_numpy(ci)
    hand = torch.where(attrs[..., 6] < 0, -1.0, 1.0)
    return SurfaceMetric(p[ri, ci].float().contiguous(), chart[ri, ci].contiguous(), covered,
                         hand[ri, ci].float().contiguous())


def vertex_uv_metric(mesh: Mesh) -> torch.Tensor:
    """``[V, 4]`` per-vertex ``P`` (row-major ``P00, P01, P10, P11``), the area-weighted
    mean over the vertex's usable faces with the vertex's own frame: the per-fragment
    metric of the viewer's parallax (interpolated like any attribute). A vertex on no
    usable face gets the mesh's mean affine metric."""
    jac, gram_inv, ok = _face_uv_per_world(mesh)
    _, _, area = face_uv_derivatives(mesh.positions.double(), mesh.faces, mesh.uvs.double())
    fr = surface_frame(mesh.normals.double(), mesh.tangents.double())
    tb = torch.stack([fr.tangent, fr.bitangent], -1)  # [V, 3, 2]
    f = mesh.faces.long()
    weight = torch.where(ok, area, torch.zeros_like(area))
    total = torch.zeros(len(mesh.positions), 4, dtype=torch.float64)
    wsum = torch.zeros(len(mesh.positions), dtype=torch.float64)
    for k in range(3):
        pk = gram_inv @ jac.transpose(-1, -2) @ tb[f[:, k]]  # [F, 2, 2]
        total.index_add_(0, f[:, k], pk.reshape(-1, 4) * weight[:, None])
        wsum.index_add_(0, f[:, k], weight)
    fallback = affine_metric(mesh.uv_scale(), (1, 1), torch.float64).uv_per_world[0, 0]
    mean = total / wsum.clamp_min(1e-300)[:, None]
    return torch.where(wsum[:, None] > 0, mean, fallback.reshape(1, 4)).float()
