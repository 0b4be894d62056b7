"""Soft rasterization (SoftRas, Liu et al. 2019): silhouettes, depth and interpolated
attributes that are differentiable with respect to the vertex positions.

Each triangle ``j`` covers a pixel with probability ``D_j = sigmoid(δ_j · d_j² / σ)``,
``d_j`` the screen distance from the pixel centre to the triangle (0 inside it), ``δ_j =
+1`` inside and ``−1`` outside. The silhouette is ``A = 1 − Π_j (1 − D_j)``; colours and
other attributes are blended with the depth-aware softmax weights
``w_j = D_j · exp(z_j / γ) / (Σ_k D_k · exp(z_k / γ) + exp(ε / γ))``, with
``z = (z_far − depth) / (z_far − z_near)`` (larger is nearer) and the attribute of the
triangle's closest point to the pixel (perspective-correct barycentrics, clamped to the
triangle), the remaining weight going to the background.

Distances are in NDC units of the image's shorter side (a pixel is ``2 / min(H, W)``), as
in SoftRas and PyTorch3D, so ``σ = 1e-5`` blurs over about a pixel at 256².

Only the ``faces_per_pixel`` nearest triangles (by depth) among those with
``D_j ≥ 1e-4`` enter a pixel; they are found by enumerating, for every triangle, the
pixels of its bounding box dilated by the distance at which ``D`` falls to ``1e-4`` —
on dense blocks of triangles bucketed by box size, no Python loop over faces or pixels,
and with a running top-K so that memory stays bounded. That selection is discrete (no
gradient); the probabilities, depths and barycentrics of the selected pairs are
recomputed with autograd from ``clip_pos``.

Triangles that cross the near plane (clip ``z = −w``) are clipped to it, as the hard
rasterizer does, differentiably: each piece's vertices are clip-space interpolations of
its triangle's, so gradients reach the original vertices, and the barycentrics are
mapped back to the original triangle (``face_ids`` name it). Pieces (and triangles)
entirely in front of the near plane are dropped; there is no far-plane test.
"""

from __future__ import annotations

import math

import torch
import torch.utils.checkpoint

from invrender.ops.raster import _check_clip_tris
from invrender.ops.raster_clip import _clip_plane

_CANDIDATE_BUDGET = 1 << 19  # (pixel, triangle) pairs evaluated per block
_PRIM_CHUNK = 1 << 18  # (view, triangle) primitives set up at once
_PROB_CUTOFF = 1e-4  # pairs with a smaller D are left out
_PAIR_CHUNK = 1 << 17  # (pixel, triangle) pairs evaluated differentiably at once


class SoftRasterization:
    """Output of :func:`soft_rasterize`; ``K`` = ``faces_per_pixel``, slots sorted by
    depth (nearest first), empty slots have ``face_ids = −1`` and zeros elsewhere.

    ``alpha``, ``bg_weight`` and ``face_ids`` are stored; the per-slot fields are kept
    only for the pixels that have a triangle (``pixels``, ``[P]`` flat indices into
    ``B·H·W``, with the ``[P, K]`` blocks ``block_*``) and expanded to full ``[B, H, W,
    K]`` images when their properties are read (each read builds a new tensor).

    Attributes:
        face_ids: ``[B, H, W, K]`` int64 triangle of each slot.
        alpha: ``[B, H, W]`` silhouette ``A = 1 − Π (1 − D)``.
        bg_weight: ``[B, H, W]`` the background's weight (``Σ w + bg_weight = 1``).
    Properties (``[B, H, W, K]``):
        prob: coverage probability ``D``; dist: signed squared distance ``δ·d²`` (NDC
        units², > 0 inside); bary (``[..., K, 3]``): perspective-correct barycentrics of
        the triangle's point closest to the pixel centre; depth: view depth (clip
        ``w``) of that point; weights: blending weights ``w``.
    """

    def __init__(self, face_ids: torch.Tensor, alpha: torch.Tensor, bg_weight: torch.Tensor,
                 pixels: torch.Tensor, blocks: dict[str, torch.Tensor]):
        self.face_ids = face_ids
        self.alpha = alpha
        self.bg_weight = bg_weight
        self.pixels = pixels
        self.blocks = blocks

    def _full(self, name: str) -> torch.Tensor:
        blk = self.blocks[name]
        B, H, W, K = self.face_ids.shape
        out = blk.new_zeros((B * H * W,) + blk.shape[1:])
        return out.index_copy(0, self.pixels, blk).view(B, H, W, *blk.shape[1:])

    @property
    def prob(self) -> torch.Tensor:
        return self._full("prob")

    @property
    def dist(self) -> torch.Tensor:
        return self._full("dist")

    @property
    def bary(self) -> torch.Tensor:
        return self._full("bary")

    @property
    def depth(self) -> torch.Tensor:
        return self._full("depth")

    @property
    def weights(self) -> torch.Tensor:
        return self._full("weights")

    def aggregate(self, attr: torch.Tensor, tris: torch.Tensor,
                  background: torch.Tensor | float | None = None) -> torch.Tensor:
        """See :func:`soft_aggregate`."""
        return soft_aggregate(attr, self, tris, background)


def _screen(clip: torch.Tensor, height: int, width: int):
    """Screen x, y (pixels, y down) of clip points ``[..., 4]``."""
    w = clip[..., 3]
    return (clip[..., 0] / w + 1.0) * (0.5 * width), (1.0 - clip[..., 1] / w) * (0.5 * height)


def _depth_key(pid: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """int64 keys that sort by pixel, then by (positive) depth: the pixel id in the high
    32 bits, the float32 bit pattern of the depth (monotonic for positive floats) below."""
    bits = depth.float().clamp_min(1e-30).view(torch.int32).long()
    return (pid << 32) | bits


class _TopK:
    """Per-pixel running selection of the ``k`` nearest candidates (by depth key)."""

    budget = 1 << 21

    def __init__(self, n_pix: int, k: int, device):
        self.k = k
        self.key = torch.full((n_pix * k,), torch.iinfo(torch.int64).max, dtype=torch.int64,
                              device=device)
        self.face = torch.full((n_pix * k,), -1, dtype=torch.int64, device=device)
        self.parts: list[tuple[torch.Tensor, torch.Tensor]] = []
        self.count = 0

    def add(self, key: torch.Tensor, face: torch.Tensor) -> None:
        if key.numel():
            self.parts.append((key, face))
            self.count += key.numel()
            if self.count >= self.budget:
                self.flush()

    def flush(self) -> None:
        if not self.parts:
            return
        key, face = (torch.cat(x) for x in zip(*self.parts, strict=True))
        self.parts, self.count = [], 0
        k = self.k
        pid = key >> 32
        if bool((self.face >= 0).any()):  # merge with what earlier blocks kept there
            touched = torch.unique(pid)
            slots = (touched[:, None] * k + torch.arange(k, device=key.device)).view(-1)
            old_f = self.face.index_select(0, slots)
            held = torch.nonzero(old_f >= 0).squeeze(1)
            # Earlier candidates first: with the stable sort below, ties keep the order in
            # which candidates were generated, whatever the budgets.
            key = torch.cat([self.key.index_select(0, slots.index_select(0, held)), key])
            face = torch.cat([old_f.index_select(0, held), face])
            self.key.index_fill_(0, slots, torch.iinfo(torch.int64).max)
            self.face.index_fill_(0, slots, -1)
            pid = key >> 32
        key, order = torch.sort(key, stable=True)
        face = face.index_select(0, order)
        pid = key >> 32
        idx = torch.arange(key.numel(), device=key.device)
        new_run = torch.ones_like(pid, dtype=torch.bool)
        new_run[1:] = pid[1:] != pid[:-1]
        run_start = torch.cummax(torch.where(new_run, idx, torch.zeros_like(idx)), 0).values
        rank = idx - run_start
        keep = torch.nonzero(rank < k).squeeze(1)
        slot = pid.index_select(0, keep) * k + rank.index_select(0, keep)
        self.key.index_copy_(0, slot, key.index_select(0, keep))
        self.face.index_copy_(0, slot, face.index_select(0, keep))


def _select(clip: torch.Tensor, tris: torch.Tensor, height: int, width: int, radius_px: float,
            k: int, cull_backfaces: bool) -> torch.Tensor:
    """Face ids ``[B·H·W·K]`` of each pixel's nearest pairs with ``D ≥ cutoff``, by
    depth of the triangle's point closest to the pixel centre (no grad)."""
    B = clip.shape[0]
    F = tris.shape[0]
    dev = clip.device
    top = _TopK(B * height * width, k, dev)
    if F == 0:
        return top.face
    faces_per_chunk = max(1, _PRIM_CHUNK // B)
    for f0 in range(0, F, faces_per_chunk):
        _select_chunk(clip, tris[f0:f0 + faces_per_chunk], f0, height, width, radius_px,
                      cull_backfaces, top)
    top.flush()
    return top.face


def _nearest_edge_points(px, py, g, sg, edge, start, inv_l2):
    """Per pixel of a block (``px [P, 1, nw]``, ``py [P, nh, 1]``): inside the triangle
    (edge functions of the orientation ``sg``), and the squared distance to and position
    of the closest point on its edges (``g`` gathers per-primitive values)."""
    edx, edy = edge
    ax, ay = start
    inside = best = bx = by = None
    for e in range(3):
        exk, eyk, axk, ayk = g(edx[:, e]), g(edy[:, e]), g(ax[:, e]), g(ay[:, e])
        rx, ry = px - axk, py - ayk  # [P, 1, nw], [P, nh, 1]
        ins = (exk * ry - eyk * rx) * sg >= 0
        inside = ins if inside is None else inside & ins
        t = ((rx * exk + ry * eyk) * g(inv_l2[:, e])).clamp_(0.0, 1.0)
        qx, qy = axk + t * exk, ayk + t * eyk  # closest point on the edge
        d2 = (px - qx) ** 2 + (py - qy) ** 2
        if best is None:
            best, bx, by = d2, qx, qy
        else:
            closer = d2 < best
            best = torch.where(closer, d2, best)
            bx = torch.where(closer, qx, bx)
            by = torch.where(closer, qy, by)
    return inside, best, bx, by


def _select_chunk(clip: torch.Tensor, ft: torch.Tensor, f0: int, height: int, width: int,
                  radius_px: float, cull_backfaces: bool, top: _TopK) -> None:
    """Candidates of the faces ``ft`` (ids from ``f0``) in every view, into ``top``."""
    dev, dt = clip.device, clip.dtype
    v = clip[:, ft].reshape(-1, 3, 4)  # primitive = (view, face), view-major
    nf = ft.shape[0]
    w = v[..., 3]
    # (near-plane pieces have vertices on the plane up to rounding)
    front = ((v[..., 2] + w) >= -1e-6 * w.abs()).all(1) & (w > 0).all(1)
    sx, sy = _screen(v, height, width)
    area = ((sx[:, 1] - sx[:, 0]) * (sy[:, 2] - sy[:, 0])
            - (sx[:, 2] - sx[:, 0]) * (sy[:, 1] - sy[:, 0]))
    ok = front & (area != 0) & torch.isfinite(sx).all(1) & torch.isfinite(sy).all(1)
    if cull_backfaces:
        ok &= area < 0
    x0 = torch.ceil(sx.min(1).values - radius_px - 0.5).clamp(0, width)
    x1 = torch.floor(sx.max(1).values + radius_px - 0.5).clamp(-1, width - 1)
    y0 = torch.ceil(sy.min(1).values - radius_px - 0.5).clamp(0, height)
    y1 = torch.floor(sy.max(1).values + radius_px - 0.5).clamp(-1, height - 1)
    ok &= (x1 >= x0) & (y1 >= y0)
    sel = torch.nonzero(ok).squeeze(1)
    if sel.numel() == 0:
        return
    # 1/w is affine on screen: 1/w = ia·x + ib·y + ic on the triangle's plane.
    iw = 1.0 / w
    ex1, ey1, ez1 = sx[:, 1] - sx[:, 0], sy[:, 1] - sy[:, 0], iw[:, 1] - iw[:, 0]
    ex2, ey2, ez2 = sx[:, 2] - sx[:, 0], sy[:, 2] - sy[:, 0], iw[:, 2] - iw[:, 0]
    det = torch.where(area == 0, torch.ones_like(area), ex1 * ey2 - ex2 * ey1)
    ia = (ez1 * ey2 - ez2 * ey1) / det
    ib = (ex1 * ez2 - ex2 * ez1) / det
    ic = iw[:, 0] - ia * sx[:, 0] - ib * sy[:, 0]
    # Per edge k (from a = k+1 to b = k+2): direction, 1/length², start point.
    ax, ay = sx.roll(-1, 1), sy.roll(-1, 1)
    edx, edy = sx.roll(-2, 1) - ax, sy.roll(-2, 1) - ay
    inv_l2 = 1.0 / (edx * edx + edy * edy).clamp_min(1e-30)
    sgn = torch.sign(area)
    r2 = radius_px * radius_px
    bw = (x1 - x0 + 1).index_select(0, sel)
    bh = (y1 - y0 + 1).index_select(0, sel)
    key = torch.ceil(torch.log2(bw.double())).long() * 64 + torch.ceil(torch.log2(bh.double())
                                                                       ).long()
    for kk in torch.unique(key).tolist():
        nw, nh = 1 << (kk // 64), 1 << (kk % 64)
        members = sel[key == kk]
        per = max(1, _CANDIDATE_BUDGET // (nw * nh))
        cx = torch.arange(nw, device=dev, dtype=dt)[None, None, :]
        cy = torch.arange(nh, device=dev, dtype=dt)[None, :, None]
        for m0 in range(0, members.numel(), per):
            ids = members[m0:m0 + per]

            def g(t: torch.Tensor, ids=ids) -> torch.Tensor:
                return t.index_select(0, ids)[:, None, None]

            col = g(x0) + cx  # [P, 1, nw]
            row = g(y0) + cy  # [P, nh, 1]
            px, py = col + 0.5, row + 0.5
            inside, best, bx, by = _nearest_edge_points(px, py, g, g(sgn), (edx, edy), (ax, ay),
                                                        inv_l2)
            valid = inside | (best <= r2)
            valid &= (col <= g(x1)) & (row <= g(y1))
            m = torch.nonzero(valid.reshape(-1)).squeeze(1)
            if m.numel() == 0:
                continue
            # Depth at the closest point of the triangle (the pixel itself when inside).
            cxp = torch.where(inside, px, bx)
            cyp = torch.where(inside, py, by)
            depth = 1.0 / (g(ia) * cxp + g(ib) * cyp + g(ic))
            prim = ids.index_select(0, m // (nw * nh))
            rem = m % (nw * nh)
            pid = ((prim // nf) * (height * width) + (y0.index_select(0, prim).long()
                                                      + rem // nw) * width
                   + x0.index_select(0, prim).long() + rem % nw)
            top.add(_depth_key(pid, depth.reshape(-1).index_select(0, m)), prim % nf + f0)


def _entries(v: torch.Tensor, px: torch.Tensor, py: torch.Tensor, height: int, width: int):
    """Differentiable signed squared distance (pixels², > 0 inside), perspective-correct
    barycentrics ``[M, 3]`` of the closest point and its view depth for the pairs
    (pixel centre ``(px, py)``, triangle ``v [M, 3, 4]``).

    Inside a triangle the closest boundary point lies on the nearest edge's line; outside,
    on the nearest edge segment. Which edge, and inside or not, is decided without grad.
    """
    sx, sy = _screen(v, height, width)  # [M, 3]
    w = v[..., 3]
    # Columns of vertex k+1 and k+2 (the edge opposite vertex k runs from k+1 to k+2).
    sx1, sy1 = sx.roll(-1, 1), sy.roll(-1, 1)
    sx2, sy2 = sx.roll(-2, 1), sy.roll(-2, 1)
    ex_all, ey_all = sx2 - sx1, sy2 - sy1
    with torch.no_grad():
        ex, ey = ex_all.detach(), ey_all.detach()
        rx, ry = px[:, None] - sx1.detach(), py[:, None] - sy1.detach()
        e = ex * ry - ey * rx
        area = e.sum(1, keepdim=True)
        inside = (e * area >= 0).all(1)
        t = ((rx * ex + ry * ey) / (ex * ex + ey * ey).clamp_min(1e-30)).clamp(0.0, 1.0)
        d2 = (rx - t * ex) ** 2 + (ry - t * ey) ** 2
        edge = d2.argmin(1)
        clamped = (t <= 0) | (t >= 1)
        t_side = clamped.gather(1, edge[:, None])[:, 0]
    ka = ((edge + 1) % 3)[:, None]
    kb = ((edge + 2) % 3)[:, None]
    xa, ya, wa = sx.gather(1, ka)[:, 0], sy.gather(1, ka)[:, 0], w.gather(1, ka)[:, 0]
    xb, yb, wb = sx.gather(1, kb)[:, 0], sy.gather(1, kb)[:, 0], w.gather(1, kb)[:, 0]
    exs, eys = xb - xa, yb - ya
    rxs, rys = px - xa, py - ya
    l2 = (exs * exs + eys * eys).clamp_min(1e-30)
    # Outside: the closest point a + t·(b − a) on the segment; inside: the line distance.
    t_out = ((rxs * exs + rys * eys) / l2).clamp(0.0, 1.0)
    dxo, dyo = rxs - t_out * exs, rys - t_out * eys
    cross = exs * rys - eys * rxs
    d2_line = cross * cross / l2
    d2_out = torch.where(t_side, dxo * dxo + dyo * dyo, d2_line)
    signed = torch.where(inside, d2_line, -d2_out)
    # Barycentrics. Inside: edge functions / w, normalised.
    e_all = ex_all * (py[:, None] - sy1) - ey_all * (px[:, None] - sx1)
    q_in = e_all / w
    # Outside: (1 − t) on a, t on b, divided by their w.
    qa, qb = (1.0 - t_out) / wa, t_out / wb
    oh_a = torch.nn.functional.one_hot(ka[:, 0], 3).to(sx.dtype)
    oh_b = torch.nn.functional.one_hot(kb[:, 0], 3).to(sx.dtype)
    q_out = oh_a * qa[:, None] + oh_b * qb[:, None]
    q = torch.where(inside[:, None], q_in, q_out)
    qs = q.sum(1, keepdim=True)
    bary = q / qs
    depth = (bary * w).sum(1)
    return signed, bary, depth


def soft_rasterize(clip_pos: torch.Tensor, tris: torch.Tensor, resolution: tuple[int, int],
                   sigma: float = 1e-5, gamma: float = 1e-4, faces_per_pixel: int = 8,
                   z_near: float = 1.0, z_far: float = 100.0, eps: float = 1e-10,
                   cull_backfaces: bool = False) -> SoftRasterization:
    """Soft-rasterize triangles given in clip space (SoftRas aggregation).

    Args:
        clip_pos: ``[B, V, 4]`` (or ``[V, 4]``) clip coordinates; gradients flow to it.
        tris: ``[F, 3]`` int vertex indices.
        resolution: ``(H, W)``.
        sigma: sharpness of the coverage probability (NDC units², see module doc).
        gamma: depth temperature of the blending weights (in units of the normalised
            inverse depth ``z``).
        faces_per_pixel: ``K``, the nearest triangles kept per pixel.
        z_near, z_far: depth range of the normalised ``z`` used by the weights (view
            depth units; PyTorch3D's and SoftRas's defaults).
        eps: the background's ``z`` in the weights.
        cull_backfaces: leave out triangles that are clockwise on screen.
    Returns:
        :class:`SoftRasterization` with ``[B, H, W, ...]`` buffers in ``clip_pos``'s dtype.
    Raises:
        ValueError: on shapes, indices or parameters that do not fit.
    """
    clip_pos, tris, height, width = _check_clip_tris(clip_pos, tris, resolution)
    if not (sigma > 0 and gamma > 0 and faces_per_pixel >= 1 and z_far > z_near):
        raise ValueError(f"need sigma > 0, gamma > 0, faces_per_pixel >= 1, z_far > z_near; "
                         f"got sigma={sigma}, gamma={gamma}, faces_per_pixel="
                         f"{faces_per_pixel}, z_near={z_near}, z_far={z_far}")
    settings = dict(sigma=sigma, gamma=gamma, faces_per_pixel=faces_per_pixel, z_near=z_near,
                    z_far=z_far, eps=eps, cull_backfaces=cull_backfaces)
    with torch.no_grad():  # per vertex first: no vertex outside, no triangle crosses
        outside = clip_pos[..., 2] + clip_pos[..., 3] < 0  # [B, V]
        crossing = bool(outside.any()) and len(tris) > 0 and bool(outside[:, tris].any())
    if crossing:
        return _soft_rasterize_clipped(clip_pos, tris, height, width, settings)
    return _soft_rasterize(clip_pos, tris, height, width, **settings)


def _soft_rasterize_clipped(clip_pos: torch.Tensor, tris: torch.Tensor, height: int,
                            width: int, settings: dict) -> SoftRasterization:
    """:func:`soft_rasterize` of views where some triangle crosses the near plane: per
    view, the triangles are clipped (each vertex carrying its barycentric coordinates in
    its parent), the pieces soft-rasterized, and the slots mapped back to the parents."""
    results = []
    eye = torch.eye(3, dtype=clip_pos.dtype, device=clip_pos.device)
    for b in range(clip_pos.shape[0]):
        v = clip_pos[b].index_select(0, tris.reshape(-1)).view(-1, 3, 4)
        aug = torch.cat([v, eye.expand(v.shape[0], 3, 3)], -1)  # [F, 3, 7]
        pieces, parent = _clip_plane(aug, 1)
        keep = (pieces[..., 3] > 0).all(1)
        pieces, parent = pieces[keep], parent[keep]
        sub_clip = pieces[..., :4].reshape(1, -1, 4)
        sub_tris = torch.arange(sub_clip.shape[1], device=tris.device).view(-1, 3)
        r = _soft_rasterize(sub_clip, sub_tris, height, width, **settings)
        coef = pieces[..., 4:]  # [M, 3, 3]: piece vertex -> parent barycentrics
        fr = r.face_ids.view(-1, r.face_ids.shape[-1]).index_select(0, r.pixels)  # [P, K]
        has = fr >= 0
        safe = fr.clamp_min(0)
        r.blocks["bary"] = torch.where(
            has[..., None], torch.einsum("pki,pkij->pkj", r.blocks["bary"], coef[safe]),
            torch.zeros_like(r.blocks["bary"]))
        face = r.face_ids
        r.face_ids = torch.where(face >= 0, parent[face.clamp_min(0)], face)
        results.append(r)
    if len(results) == 1:
        return results[0]
    hw = height * width
    return SoftRasterization(
        torch.cat([r.face_ids for r in results]), torch.cat([r.alpha for r in results]),
        torch.cat([r.bg_weight for r in results]),
        torch.cat([r.pixels + b * hw for b, r in enumerate(results)]),
        {k: torch.cat([r.blocks[k] for r in results]) for k in results[0].blocks})


def _soft_rasterize(clip_pos: torch.Tensor, tris: torch.Tensor, height: int, width: int,
                    sigma: float, gamma: float, faces_per_pixel: int, z_near: float,
                    z_far: float, eps: float, cull_backfaces: bool) -> SoftRasterization:
    """:func:`soft_rasterize` once the inputs are checked and nothing crosses the near
    plane."""
    B, V = clip_pos.shape[:2]
    K = int(faces_per_pixel)
    hw = height * width
    n_pix = B * hw
    dt = clip_pos.dtype
    scale = 2.0 / min(height, width)  # NDC units per pixel
    radius_px = math.sqrt(sigma * math.log((1 - _PROB_CUTOFF) / _PROB_CUTOFF)) / scale
    with torch.no_grad():
        face = _select(clip_pos.detach(), tris, height, width, radius_px, K, cull_backfaces)
    # Pixels with at least one pair, as dense [P, K] blocks; the pairs, differentiable.
    face2 = face.view(n_pix, K)
    rows = torch.nonzero(face2[:, 0] >= 0).squeeze(1)
    fr = face2.index_select(0, rows)  # [P, K]
    has = fr >= 0
    entry = torch.nonzero(has.view(-1)).squeeze(1)  # into [P·K]
    pix = rows.index_select(0, entry // K)
    f = fr.view(-1).index_select(0, entry)
    vid = tris.index_select(0, f) + ((pix // hw) * V)[:, None]  # [M, 3]
    px = ((pix % hw) % width).to(dt) + 0.5
    py = ((pix % hw) // width).to(dt) + 0.5
    flat_clip = clip_pos.reshape(B * V, 4)

    def pairs(clip_flat: torch.Tensor, vid_c: torch.Tensor, px_c: torch.Tensor,
              py_c: torch.Tensor) -> tuple[torch.Tensor, ...]:
        v = clip_flat.index_select(0, vid_c.reshape(-1)).view(-1, 3, 4)
        d2, bary, depth = _entries(v, px_c, py_c, height, width)
        d2 = d2 * (scale * scale)
        return d2, torch.sigmoid(d2 / sigma), bary, depth

    # In chunks of pairs, each recomputed in backward rather than kept: memory stays at
    # a few floats per pair plus one chunk's temporaries.
    parts = []
    for c0 in range(0, vid.shape[0], _PAIR_CHUNK):
        args = (flat_clip, vid[c0:c0 + _PAIR_CHUNK], px[c0:c0 + _PAIR_CHUNK],
                py[c0:c0 + _PAIR_CHUNK])
        if flat_clip.requires_grad:
            parts.append(torch.utils.checkpoint.checkpoint(pairs, *args, use_reentrant=False))
        else:
            parts.append(pairs(*args))
    if parts:
        d2_e, prob_e, bary_e, depth_e = (torch.cat(x) for x in zip(*parts, strict=True))
    else:
        d2_e = prob_e = depth_e = clip_pos.new_zeros(0)
        bary_e = clip_pos.new_zeros(0, 3)

    P = rows.numel()

    def block(vals: torch.Tensor) -> torch.Tensor:  # [M, ...] → [P, K, ...]
        out = vals.new_zeros((P * K,) + vals.shape[1:])
        return out.index_copy(0, entry, vals).view(P, K, *vals.shape[1:])

    prob = block(prob_e)
    depth = block(depth_e)
    alpha_r = 1.0 - torch.prod(1.0 - prob, dim=-1)
    z_inv = torch.where(has, (z_far - depth) / (z_far - z_near), torch.zeros_like(depth))
    z_max = z_inv.max(-1, keepdim=True).values.clamp_min(eps).detach()
    num = prob * torch.exp((z_inv - z_max) / gamma)
    bg = torch.exp((eps - z_max) / gamma).clamp_min(eps)
    denom = num.sum(-1, keepdim=True) + bg
    weights_r = num / denom
    bg_r = (bg / denom)[:, 0]
    alpha = clip_pos.new_zeros(n_pix).index_copy(0, rows, alpha_r)
    bg_weight = clip_pos.new_ones(n_pix).index_copy(0, rows, bg_r)
    blocks = {"prob": prob, "depth": depth, "weights": weights_r, "dist": block(d2_e),
              "bary": block(bary_e)}
    return SoftRasterization(face.view(B, height, width, K), alpha.view(B, height, width),
                             bg_weight.view(B, height, width), rows, blocks)


def soft_aggregate(attr: torch.Tensor, soft: SoftRasterization, tris: torch.Tensor,
                   background: torch.Tensor | float | None = None) -> torch.Tensor:
    """Blend per-vertex attributes with the soft weights (SoftRas's colour aggregation).

    Args:
        attr: ``[V, C]`` or ``[B, V, C]`` per-vertex attributes.
        soft: output of :func:`soft_rasterize`.
        tris: ``[F, 3]`` the same triangles.
        background: ``[C]`` (or a number) weighted by ``soft.bg_weight``; 0 if None.
    Returns:
        ``[B, H, W, C]`` ``Σ_k w_k · attr_k + bg_weight · background``, with ``attr_k``
        interpolated at slot k's closest point; differentiable with respect to ``attr``
        and ``clip_pos``.
    Raises:
        ValueError: on shapes that do not fit.
    """
    B, H, W, K = soft.face_ids.shape
    if not isinstance(attr, torch.Tensor) or attr.ndim not in (2, 3) or (
            attr.ndim == 3 and attr.shape[0] != B):
        shape = tuple(attr.shape) if isinstance(attr, torch.Tensor) else type(attr).__name__
        raise ValueError(f"attr must be [V, C] or [B={B}, V, C], got {shape}")
    if tris.ndim != 2 or tris.shape[-1] != 3:
        raise ValueError(f"tris must be [F, 3], got {tuple(tris.shape)}")
    if attr.ndim == 2:
        attr = attr[None].expand(B, -1, -1)
    Vn, C = attr.shape[1], attr.shape[2]
    tris = tris.long().to(attr.device)
    fr = soft.face_ids.view(-1, K).index_select(0, soft.pixels).view(-1)
    entry = torch.nonzero(fr >= 0).squeeze(1)  # into [P·K]
    view = soft.pixels.index_select(0, entry // K) // (H * W)
    vid = tris.index_select(0, fr.index_select(0, entry)) + (view * Vn)[:, None]
    a = attr.reshape(B * Vn, C).index_select(0, vid.view(-1)).view(-1, 3, C)
    b = soft.blocks["bary"].reshape(-1, 3).index_select(0, entry).to(attr.dtype)
    w = soft.blocks["weights"].reshape(-1).index_select(0, entry).to(attr.dtype)
    val = (a * (b * w[:, None])[..., None]).sum(1)  # [M, C]
    per_pix = attr.new_zeros(soft.pixels.numel(), C).index_add(0, entry // K, val)
    out = attr.new_zeros(B * H * W, C).index_copy(0, soft.pixels, per_pix)
    if background is not None:
        bgv = torch.as_tensor(background, dtype=attr.dtype, device=attr.device)
        if bgv.ndim > 1 or (bgv.ndim == 1 and bgv.shape[0] not in (1, C)):
            raise ValueError(f"background must be a number or [C={C}], got {tuple(bgv.shape)}")
        out = out + soft.bg_weight.reshape(-1, 1).to(attr.dtype) * bgv
    return out.view(B, H, W, C)
