"""Hard rasterization of triangles into a G-buffer (triangle id + barycentrics).

Screen conventions: pixel ``(row i, col j)`` has its centre at ``(j + 0.5, i + 0.5)``;
NDC ``x = −1`` is the left edge, NDC ``y = +1`` the top edge (row 0), as the
OpenGL projection of :class:`invrender.scene.Camera` produces. Coverage follows
the top-left fill rule, so pixels on an edge shared by two triangles belong to
exactly one. The search is vectorised per triangle over its pixel bounding box
(candidates are generated in bounded chunks of triangles), followed by a depth
test done with scatter reductions — no Python loop over pixels or faces within a
chunk.

Barycentrics are perspective-correct and, for covered pixels, differentiable with
respect to ``clip_pos`` (the visibility decision itself is not).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

_CANDIDATE_BUDGET = 1 << 22  # (pixel, triangle) pairs tested per chunk


@dataclass
class Rasterization:
    """Output of :func:`rasterize`.

    Attributes:
        tri_id: ``[B, H, W]`` int64 triangle index, ``-1`` for background.
        bary: ``[B, H, W, 2]`` perspective-correct barycentrics ``(b0, b1)`` of the
            triangle's first two vertices (``b2 = 1 − b0 − b1``); 0 on background.
        depth: ``[B, H, W]`` view depth (clip ``w``, i.e. distance along the camera's
            viewing axis for a perspective projection); 0 on background.
    """

    tri_id: torch.Tensor
    bary: torch.Tensor
    depth: torch.Tensor

    @property
    def mask(self) -> torch.Tensor:
        """``[B, H, W]`` bool, True where a triangle covers the pixel centre."""
        return self.tri_id >= 0


def _edge(ax, ay, bx, by, px, py):
    """Edge function of the directed edge a→b at p (positive on its right in y-down)."""
    return (bx - ax) * (py - ay) - (by - ay) * (px - ax)


def _edge_watertight(ax, ay, bx, by, px, py):
    """:func:`_edge`, always evaluated from the edge's (y, x)-smaller endpoint and negated
    when a→b runs the other way, so that two triangles sharing an edge get exactly
    opposite values (in floating point too) and a pixel centre on it is owned by one."""
    swap = (ay > by) | ((ay == by) & (ax > bx))
    e = _edge(torch.where(swap, bx, ax), torch.where(swap, by, ay),
              torch.where(swap, ax, bx), torch.where(swap, ay, by), px, py)
    return torch.where(swap, -e, e)


def _rasterize_one(clip: torch.Tensor, tris: torch.Tensor, height: int, width: int,
                   cull_backfaces: bool, near_w: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Visibility for one view: ``tri_id [H*W]`` and screen depth buffer."""
    dev = clip.device
    c = clip.detach().double()
    w = c[:, 3]
    valid_v = w > near_w
    sx = (c[:, 0] / torch.where(valid_v, w, torch.ones_like(w)) + 1.0) * (0.5 * width)
    sy = (1.0 - c[:, 1] / torch.where(valid_v, w, torch.ones_like(w))) * (0.5 * height)
    sz = c[:, 2] / torch.where(valid_v, w, torch.ones_like(w))

    x = sx[tris]  # [F, 3]
    y = sy[tris]
    z = sz[tris]
    ok = valid_v[tris].all(dim=1)
    area = _edge(x[:, 0], y[:, 0], x[:, 1], y[:, 1], x[:, 2], y[:, 2])
    # In y-down screen space a counter-clockwise (front-facing) triangle has area < 0.
    ok &= area != 0
    if cull_backfaces:
        ok &= area < 0
    orient = torch.where(area < 0, -1.0, 1.0).to(area.dtype)

    x_lo = torch.ceil(x.min(1).values - 0.5).clamp(0, width - 1)
    x_hi = torch.floor(x.max(1).values - 0.5).clamp(-1, width - 1)
    y_lo = torch.ceil(y.min(1).values - 0.5).clamp(0, height - 1)
    y_hi = torch.floor(y.max(1).values - 0.5).clamp(-1, height - 1)
    bw = (x_hi - x_lo + 1).clamp_min(0)
    bh = (y_hi - y_lo + 1).clamp_min(0)
    ok &= (bw > 0) & (bh > 0) & torch.isfinite(x).all(1) & torch.isfinite(y).all(1)
    # Also drop triangles entirely outside the depth range.
    ok &= ~((z < -1).all(1) | (z > 1).all(1))
    counts = torch.where(ok, bw * bh, torch.zeros_like(bw)).long()

    # Top-left rule: an edge owns its exact-zero pixels when the interior lies to
    # its right (gradient A > 0), or below it for a horizontal edge (A == 0, B > 0).
    def owns_zero(ax, ay, bx, by, o):
        a_coef = -(by - ay) * o
        b_coef = (bx - ax) * o
        return (a_coef > 0) | ((a_coef == 0) & (b_coef > 0))

    zbuf = torch.full((height * width,), float("inf"), dtype=torch.float64, device=dev)
    tbuf = torch.full((height * width,), -1, dtype=torch.int64, device=dev)
    face_ids = torch.nonzero(counts > 0).squeeze(1)
    if face_ids.numel() == 0:
        return tbuf, zbuf
    cum = torch.cumsum(counts[face_ids], 0)
    start = 0
    while start < face_ids.numel():
        base = cum[start - 1] if start > 0 else torch.zeros((), dtype=cum.dtype, device=dev)
        stop = int(torch.searchsorted(cum, base + _CANDIDATE_BUDGET, right=True))
        stop = max(stop, start + 1)
        fids = face_ids[start:stop]
        cnt = counts[fids]
        tri_of = torch.repeat_interleave(torch.arange(fids.numel(), device=dev), cnt)
        offs = torch.cumsum(cnt, 0) - cnt
        local = torch.arange(int(cnt.sum()), device=dev) - offs[tri_of]
        f = fids[tri_of]
        bwf = bw[f].long()
        px = x_lo[f] + (local % bwf).double() + 0.5
        py = y_lo[f] + (local // bwf).double() + 0.5
        xf, yf, of = x[f], y[f], orient[f]
        e0 = _edge_watertight(xf[:, 1], yf[:, 1], xf[:, 2], yf[:, 2], px, py) * of
        e1 = _edge_watertight(xf[:, 2], yf[:, 2], xf[:, 0], yf[:, 0], px, py) * of
        e2 = _edge_watertight(xf[:, 0], yf[:, 0], xf[:, 1], yf[:, 1], px, py) * of
        inside = ((e0 > 0) | ((e0 == 0) & owns_zero(xf[:, 1], yf[:, 1], xf[:, 2], yf[:, 2], of)))
        inside &= ((e1 > 0) | ((e1 == 0) & owns_zero(xf[:, 2], yf[:, 2], xf[:, 0], yf[:, 0], of)))
        inside &= ((e2 > 0) | ((e2 == 0) & owns_zero(xf[:, 0], yf[:, 0], xf[:, 1], yf[:, 1], of)))
        tot = (e0 + e1 + e2)
        zc = (e0 * z[f, 0] + e1 * z[f, 1] + e2 * z[f, 2]) / tot
        inside &= (zc >= -1) & (zc <= 1)
        pid = (py - 0.5).long() * width + (px - 0.5).long()
        pid, zc, f = pid[inside], zc[inside], f[inside]
        # Depth test against what earlier chunks wrote; ties go to the lower face id
        # (chunks run in increasing face order, so an earlier chunk wins a tie).
        old_z = zbuf.clone()
        zbuf.scatter_reduce_(0, pid, zc, reduce="amin")
        win = zc == zbuf[pid]
        cand = torch.full_like(tbuf, torch.iinfo(torch.int64).max)
        cand.scatter_reduce_(0, pid[win], f[win], reduce="amin")
        tbuf = torch.where(zbuf < old_z, cand, tbuf)
        start = stop
    return tbuf, zbuf


def rasterize(clip_pos: torch.Tensor, tris: torch.Tensor, resolution: tuple[int, int],
              cull_backfaces: bool = False, near_w: float = 1e-6) -> Rasterization:
    """Rasterize triangles given in clip space.

    Args:
        clip_pos: ``[B, V, 4]`` (or ``[V, 4]``) homogeneous clip coordinates.
        tris: ``[F, 3]`` int vertex indices.
        resolution: ``(H, W)``.
        cull_backfaces: drop triangles that are clockwise on screen (counter-clockwise
            in object space is front-facing, as OpenGL's default).
        near_w: triangles with a vertex at clip ``w ≤ near_w`` are dropped (no
            near-plane clipping yet).
    Returns:
        :class:`Rasterization` with ``[B, H, W]`` buffers.
    """
    if clip_pos.ndim == 2:
        clip_pos = clip_pos[None]
    if clip_pos.ndim != 3 or clip_pos.shape[-1] != 4:
        raise ValueError(f"clip_pos must be [B, V, 4] or [V, 4], got {tuple(clip_pos.shape)}")
    if tris.ndim != 2 or tris.shape[-1] != 3:
        raise ValueError(f"tris must be [F, 3], got {tuple(tris.shape)}")
    height, width = int(resolution[0]), int(resolution[1])
    if height <= 0 or width <= 0:
        raise ValueError(f"resolution must be positive (H, W), got {resolution}")
    tris = tris.long().to(clip_pos.device)
    if tris.numel() and (int(tris.min()) < 0 or int(tris.max()) >= clip_pos.shape[1]):
        raise ValueError(f"tris index vertices outside [0, {clip_pos.shape[1]})")
    ids, bary, depth = [], [], []
    for b in range(clip_pos.shape[0]):
        tri_id, _ = _rasterize_one(clip_pos[b], tris, height, width, cull_backfaces, near_w)
        bar, dep = _barycentrics(clip_pos[b], tris, tri_id, height, width)
        ids.append(tri_id.view(height, width))
        bary.append(bar.view(height, width, 2))
        depth.append(dep.view(height, width))
    return Rasterization(torch.stack(ids), torch.stack(bary), torch.stack(depth))


def _barycentrics(clip: torch.Tensor, tris: torch.Tensor, tri_id: torch.Tensor, height: int,
                  width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Perspective-correct barycentrics ``[H*W, 2]`` and view depth ``[H*W]``,
    differentiable with respect to ``clip``."""
    n = height * width
    covered = torch.nonzero(tri_id >= 0).squeeze(1)
    bary = clip.new_zeros(n, 2)
    depth = clip.new_zeros(n)
    if covered.numel() == 0:
        return bary, depth
    f = tris[tri_id[covered]]
    v = clip[f]  # [N, 3, 4]
    w = v[..., 3]
    sx = (v[..., 0] / w + 1.0) * (0.5 * width)
    sy = (1.0 - v[..., 1] / w) * (0.5 * height)
    px = (covered % width).to(clip.dtype) + 0.5
    py = (covered // width).to(clip.dtype) + 0.5
    e0 = _edge(sx[:, 1], sy[:, 1], sx[:, 2], sy[:, 2], px, py)
    e1 = _edge(sx[:, 2], sy[:, 2], sx[:, 0], sy[:, 0], px, py)
    e2 = _edge(sx[:, 0], sy[:, 0], sx[:, 1], sy[:, 1], px, py)
    # Screen-space weights divided by w give perspective-correct weights.
    q = torch.stack([e0, e1, e2], -1) / w
    qs = q.sum(-1, keepdim=True)
    b = q / qs
    bary = bary.index_put((covered,), b[:, :2])
    depth = depth.index_put((covered,), (b * w).sum(-1))
    return bary, depth


def interpolate(attr: torch.Tensor, rast: Rasterization, tris: torch.Tensor) -> torch.Tensor:
    """Interpolate per-vertex attributes with the rasterized barycentrics.

    Args:
        attr: ``[V, C]`` or ``[B, V, C]``.
        rast: output of :func:`rasterize` with ``[B, H, W]`` buffers.
        tris: ``[F, 3]`` the same triangles.
    Returns:
        ``[B, H, W, C]``, zero on background pixels.
    """
    B, H, W = rast.tri_id.shape
    if attr.ndim == 2:
        attr = attr[None].expand(B, -1, -1)
    if attr.ndim != 3 or attr.shape[0] != B:
        raise ValueError(f"attr must be [V, C] or [B={B}, V, C], got {tuple(attr.shape)}")
    tris = tris.long().to(attr.device)
    tid = rast.tri_id.clamp_min(0).view(B, -1)
    f = tris[tid]  # [B, HW, 3]
    b0, b1 = rast.bary.view(B, -1, 2).unbind(-1)
    w = torch.stack([b0, b1, 1.0 - b0 - b1], -1).to(attr.dtype)
    vals = torch.gather(attr, 1, f.view(B, -1, 1).expand(-1, -1, attr.shape[-1]))
    vals = vals.view(B, H * W, 3, -1)
    out = (vals * w[..., None]).sum(2)
    out = torch.where(rast.mask.view(B, -1, 1), out, torch.zeros_like(out))
    return out.view(B, H, W, -1)
