"""Displacement mapping as real geometry: subdivide a mesh, then move each vertex along
its normal by the height map, ``p' = p + N · (s · h(uv) − b)`` (``s`` the height scale,
``b`` the lecture notes' bias; ``b = 0``: the base mesh is the ``h = 0`` surface, the
relief rises above it, as the parallax techniques assume).

The subdivision is linear (each triangle split into four at its edge midpoints, every
attribute interpolated linearly): the displaced surface is the height field over the
base mesh's own piecewise-flat surface, which is what a tessellation shader with
linear interpolation draws and what the parallax techniques march. Edges are shared
between their two triangles, so the result is as watertight as the input; a uv seam
(vertices split by uv) gets two midpoints at the same place, and the displaced normals
are averaged over vertices at one position, so no shading seam opens there either.

Used by ``invrender render`` (displaced ground truth for Mitsuba), by the viewer
(displacement where tessellation shaders are missing) and by the PyTorch twin of the
``displacement`` technique. Differentiable with respect to the height map.
"""

from __future__ import annotations

import math

import torch

from invrender.ops.texture import sample
from invrender.scene.mesh import Mesh, corner_normals, vertex_normals, vertex_tangents

__all__ = ["subdivide", "displace", "face_spans", "subdivision_levels", "displaced_mesh"]

MAX_FACES = 4_000_000


def _edge_midpoints(faces: torch.Tensor, num_vertices: int
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(edges [E, 2], face_edge [F, 3])``: the unique undirected edges and, per face,
    the index of its edges ``(v0 v1, v1 v2, v2 v0)``."""
    directed = torch.stack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]], 1)
    lo, hi = directed.min(-1).values, directed.max(-1).values
    key = (lo * num_vertices + hi).reshape(-1)
    unique, inverse = torch.unique(key, return_inverse=True)
    edges = torch.stack([unique // num_vertices, unique % num_vertices], -1)
    return edges, inverse.view(-1, 3)


def subdivide(mesh: Mesh, levels: int = 1) -> Mesh:
    """``mesh`` with each triangle split into ``4^levels`` (linear: positions, uvs,
    normals and tangents interpolated at the edge midpoints; normals and tangents
    renormalised, the handedness of an edge's first vertex kept).

    Args:
        levels: ``>= 0`` rounds of 1 → 4 splits.
    Returns:
        A new :class:`Mesh` ``[V', ·]``, ``[4^levels · F, 3]`` faces, same dtypes.
    """
    if isinstance(levels, bool) or int(levels) != levels or levels < 0:
        raise ValueError(f"levels must be an integer >= 0, got {levels!r}")
    if mesh.num_faces * 4 ** int(levels) > MAX_FACES:
        raise ValueError(f"{int(levels)} subdivisions of {mesh.num_faces} faces exceed "
                         f"{MAX_FACES} faces; use fewer levels")
    p, f, uv, n, t = mesh.positions, mesh.faces.long(), mesh.uvs, mesh.normals, mesh.tangents
    for _ in range(int(levels)):
        nv = len(p)
        edges, fe = _edge_midpoints(f, nv)
        a, b = edges[:, 0], edges[:, 1]
        p = torch.cat([p, 0.5 * (p[a] + p[b])])
        uv = torch.cat([uv, 0.5 * (uv[a] + uv[b])])
        n = torch.cat([n, torch.nn.functional.normalize(n[a] + n[b], dim=-1, eps=1e-30)])
        tm = torch.nn.functional.normalize(t[a, :3] + t[b, :3], dim=-1, eps=1e-30)
        t = torch.cat([t, torch.cat([tm, t[a, 3:]], -1)])
        m = fe + nv  # midpoint vertex of each face edge: (01, 12, 20)
        v0, v1, v2 = f[:, 0], f[:, 1], f[:, 2]
        m01, m12, m20 = m[:, 0], m[:, 1], m[:, 2]
        f = torch.cat([torch.stack([v0, m01, m20], -1), torch.stack([m01, v1, m12], -1),
                       torch.stack([m20, m12, v2], -1), torch.stack([m01, m12, m20], -1)])
    return Mesh(p, f, uv, n, t)


def _welded_normals(base: torch.Tensor, positions: torch.Tensor, faces: torch.Tensor
                    ) -> torch.Tensor:
    """Angle-weighted normals of ``positions`` (:func:`~invrender.scene.mesh.corner_normals`),
    summed over the vertices that share one ``base`` position (the copies of a uv seam)."""
    _, group = torch.unique(base.detach(), dim=0, return_inverse=True)
    per_vertex = torch.zeros_like(positions).index_add_(
        0, faces.reshape(-1), corner_normals(positions, faces).reshape(-1, 3))
    summed = torch.zeros(int(group.max()) + 1 if len(group) else 0, 3, dtype=positions.dtype,
                         device=positions.device).index_add_(0, group, per_vertex)
    n = summed[group]
    ok = n.norm(dim=-1, keepdim=True) > 1e-30
    return torch.where(ok, torch.nn.functional.normalize(n, dim=-1, eps=1e-30),
                       vertex_normals(positions, faces))


def displace(mesh: Mesh, height: torch.Tensor, height_scale: float, bias: float = 0.0,
             wrap: str = "clamp", *, keep_frame: bool = False) -> Mesh:
    """Move each vertex of ``mesh`` along its normal: ``p + N (s · h(uv) − b)``.

    Args:
        height: ``[H, W, 1]`` (or ``[H, W]``) height map, sampled bilinearly at the
            vertices' uvs (``wrap`` as :func:`invrender.ops.texture.sample`).
        height_scale: ``s``, world units of height 1; bias: ``b``.
        keep_frame: keep the base surface's normals and tangents (the frame a normal
            map of the relief is expressed in: what displacement mapping shades with).
    Returns:
        The displaced :class:`Mesh`: its normals are those of the displaced surface
        (area-weighted, welded across uv seams) and its tangents follow them, or with
        ``keep_frame`` the base's.
    """
    if height.ndim == 2:
        height = height[..., None]
    if height.ndim != 3 or height.shape[-1] != 1:
        raise ValueError(f"height must be [H, W, 1], got {tuple(height.shape)}")
    if not math.isfinite(float(height_scale)) or not math.isfinite(float(bias)):
        raise ValueError(f"height_scale and bias must be finite, got {height_scale}, {bias}")
    h = sample(height.to(mesh.positions.dtype), mesh.uvs, filter="linear", wrap=wrap)
    p = mesh.positions + mesh.normals * (float(height_scale) * h - float(bias))
    f = mesh.faces.long()
    if keep_frame:
        return Mesh(p, f, mesh.uvs, mesh.normals, mesh.tangents)
    n = _welded_normals(mesh.positions, p, f)
    return Mesh(p, f, mesh.uvs, n, vertex_tangents(p, f, mesh.uvs, n))


def face_spans(mesh: Mesh, map_size: tuple[int, int]) -> torch.Tensor:
    """``[F]`` float64: the most ``map_size = (H, W)`` texels any edge of each face spans,
    ``max(|du| W, |dv| H)`` (the measure of the subdivision and of the viewer's
    tessellation levels)."""
    f = mesh.faces.long()
    uv = mesh.uvs.double() * torch.tensor([map_size[1], map_size[0]], dtype=torch.float64)
    return torch.stack([(uv[f[:, a]] - uv[f[:, b]]).abs().max(-1).values
                        for a, b in ((0, 1), (1, 2), (2, 0))]).max(0).values


def subdivision_levels(mesh: Mesh, map_size: tuple[int, int], texels_per_edge: float = 1.0,
                       max_faces: int = 1_000_000) -> int:
    """The fewest 1 → 4 splits after which no edge spans more than ``texels_per_edge``
    texels of a ``map_size = (H, W)`` map (so the displaced surface resolves the height
    map), or fewer where that would exceed ``max_faces`` faces."""
    span = face_spans(mesh, map_size).max()
    want = max(0, math.ceil(math.log2(max(float(span) / texels_per_edge, 1.0))))
    budget = max(0, int(math.floor(math.log(max(max_faces / max(mesh.num_faces, 1), 1.0), 4))))
    return min(want, budget)


def displaced_mesh(mesh: Mesh, height: torch.Tensor, height_scale: float, bias: float = 0.0,
                   levels: int | None = None, *, keep_frame: bool = False,
                   wrap: str = "clamp") -> Mesh:
    """:func:`subdivide` (``levels`` rounds, default :func:`subdivision_levels` of the
    height map's size) then :func:`displace` (``wrap``: the height map's wrap mode): the
    truly displaced surface of a height map (``keep_frame``: with the base surface's
    frame, as displacement mapping draws)."""
    if levels is None:
        levels = subdivision_levels(mesh, (int(height.shape[0]), int(height.shape[1])))
    return displace(subdivide(mesh, levels), height, height_scale, bias, wrap,
                    keep_frame=keep_frame)
