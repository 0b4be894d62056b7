"""A slow, obviously-correct rasterizer: one loop over pixels, one over triangles, plain
Python floats (float64), for small images only.

Conventions (those of :mod:`invrender.ops.raster`): pixel ``(row i, col j)`` has its
centre at ``(j + 0.5, i + 0.5)`` in screen space with ``y`` down; NDC ``x = −1`` is the
left edge and NDC ``y = +1`` the top edge. A pixel is covered when its centre lies inside
the triangle, an edge through the centre counting only when it is a *top* edge (exactly
horizontal, the triangle below it) or a *left* edge (the triangle to its right) — the
top-left rule, written here from its geometric definition. Triangles with zero screen
area are dropped; with ``cull_backfaces``, so are those that are not counter-clockwise in
NDC (``y`` up). The depth test keeps the smallest NDC ``z`` (screen-linear), among values
in ``[−1, 1]``, the lower triangle index on a tie. Barycentrics are perspective-correct:
screen weights ``λ_k`` divided by ``w_k`` and renormalised; depth is ``Σ b_k w_k`` (the
clip ``w`` of the surface point).

Near-plane clipping, written independently of the fast rasterizer's polygon clipping: a
triangle with a vertex outside the near plane (clip ``z < −w``) is tested per pixel in
homogeneous form. The pixel's ray ``P = (x_ndc, y_ndc, 1)`` meets the triangle's plane at
``Σ b_k V_k`` with ``b = M⁻¹P / Σ M⁻¹P`` (``M`` the columns ``(x_k, y_k, w_k)``); the pixel
is covered when all ``b_k ≥ 0``, the point is in front of the eye (``Σ b_k w_k > 0``) and
its NDC ``z = Σ b_k z_k / Σ b_k w_k`` lies in ``[−1, 1]``; its winding is the sign of
``det M``. A triangle in front of the near plane with a vertex at ``w ≤ 0`` (beyond the
far plane, behind the eye: no ordinary projection makes one) is dropped.
"""

from __future__ import annotations

import numpy as np


def _screen(v, height: int, width: int) -> tuple[float, float, float, float]:
    x, y, z, w = (float(c) for c in v)
    return (x / w + 1.0) * 0.5 * width, (1.0 - y / w) * 0.5 * height, z / w, w


def _edge(a, b, p) -> float:
    """Twice the signed area of (a, b, p) in screen space (y down)."""
    return (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])


def _is_top_left(a, b, c) -> bool:
    """Whether edge a–b of triangle (a, b, c) is a top or a left edge (screen, y down)."""
    if a[1] == b[1]:  # horizontal: a top edge when the third vertex is below it
        return c[1] > a[1]
    # Not horizontal: a left edge when the triangle lies to its right, i.e. the third
    # vertex is right of the edge's line at the third vertex's height.
    x_line = a[0] + (c[1] - a[1]) * (b[0] - a[0]) / (b[1] - a[1])
    return c[0] > x_line


def _homogeneous(verts, p, height: int, width: int):
    """Perspective-correct barycentrics, clip ``w`` and NDC ``z`` where the ray of pixel
    centre ``p`` meets the triangle's plane, or None when it is parallel to it."""
    m = np.array([[float(v[0]) for v in verts], [float(v[1]) for v in verts],
                  [float(v[3]) for v in verts]])
    pv = np.array([2.0 * p[0] / width - 1.0, 1.0 - 2.0 * p[1] / height, 1.0])
    q = [float(np.dot(np.cross(m[:, (k + 1) % 3], m[:, (k + 2) % 3]), pv)) for k in range(3)]
    tot = sum(q)
    if tot == 0.0:
        return None
    b = [qk / tot for qk in q]
    w = sum(bk * float(v[3]) for bk, v in zip(b, verts, strict=True))
    z = sum(bk * float(v[2]) for bk, v in zip(b, verts, strict=True))
    return b, w, (z / w if w > 0 else np.inf)


def rasterize_reference(clip, tris, height: int, width: int, cull_backfaces: bool = False):
    """One view: ``clip [V, 4]``, ``tris [F, 3]`` → ``(tri_id [H, W] int64,
    bary [H, W, 2], depth [H, W])`` numpy float64 arrays (zeros on background)."""
    clip = np.asarray(clip, dtype=np.float64)
    tris = np.asarray(tris, dtype=np.int64)
    tri_id = np.full((height, width), -1, dtype=np.int64)
    bary = np.zeros((height, width, 2))
    depth = np.zeros((height, width))
    zbuf = np.full((height, width), np.inf)

    prepared = []
    for f, (i0, i1, i2) in enumerate(tris):
        verts = [clip[i0], clip[i1], clip[i2]]
        if any(float(v[2]) < -float(v[3]) for v in verts):  # crosses (or is behind) near
            m = np.array([[float(v[0]) for v in verts], [float(v[1]) for v in verts],
                          [float(v[3]) for v in verts]])
            det = float(np.linalg.det(m))
            if det == 0.0 or (cull_backfaces and det <= 0.0):
                continue
            prepared.append((f, verts, None, None))
            continue
        if any(float(v[3]) <= 0.0 for v in verts):
            continue
        s = [_screen(v, height, width) for v in verts]
        area = _edge(s[0], s[1], s[2])
        if area == 0.0:
            continue
        if cull_backfaces:
            ndc = [(float(v[0]) / float(v[3]), float(v[1]) / float(v[3])) for v in verts]
            ndc_area = ((ndc[1][0] - ndc[0][0]) * (ndc[2][1] - ndc[0][1])
                        - (ndc[2][0] - ndc[0][0]) * (ndc[1][1] - ndc[0][1]))
            if ndc_area <= 0.0:  # not counter-clockwise with y up
                continue
        owns = [_is_top_left(s[1], s[2], s[0]), _is_top_left(s[2], s[0], s[1]),
                _is_top_left(s[0], s[1], s[2])]
        prepared.append((f, s, area, owns))

    for i in range(height):
        for j in range(width):
            p = (j + 0.5, i + 0.5)
            for f, s, area, owns in prepared:
                if area is None:  # clipped at the near plane: the homogeneous test
                    hom = _homogeneous(s, p, height, width)
                    if hom is None:
                        continue
                    b, w, z = hom
                    if min(b) < 0.0 or not (w > 0.0 and -1.0 <= z <= 1.0):
                        continue
                    if z < zbuf[i, j]:
                        zbuf[i, j] = z
                        tri_id[i, j] = f
                        bary[i, j] = (b[0], b[1])
                        depth[i, j] = w
                    continue
                # e_k: the edge opposite vertex k, made positive inside.
                e = [_edge(s[1], s[2], p) / area, _edge(s[2], s[0], p) / area,
                     _edge(s[0], s[1], p) / area]
                if not all(ek > 0.0 or (ek == 0.0 and own) for ek, own in zip(e, owns,
                                                                              strict=True)):
                    continue
                lam = e  # screen-space barycentrics (they sum to 1)
                z = sum(lk * sk[2] for lk, sk in zip(lam, s, strict=True))
                if not (-1.0 <= z <= 1.0):
                    continue
                if z < zbuf[i, j]:  # strict: an equal z keeps the earlier (lower) index
                    q = [lk / sk[3] for lk, sk in zip(lam, s, strict=True)]
                    tot = sum(q)
                    b = [qk / tot for qk in q]
                    zbuf[i, j] = z
                    tri_id[i, j] = f
                    bary[i, j] = (b[0], b[1])
                    depth[i, j] = sum(bk * sk[3] for bk, sk in zip(b, s, strict=True))
    return tri_id, bary, depth


def _closest_on_segment(p, a, b):
    """Closest point of segment a–b to p and its parameter t ∈ [0, 1]."""
    ex, ey = b[0] - a[0], b[1] - a[1]
    l2 = ex * ex + ey * ey
    t = 0.0 if l2 == 0 else min(1.0, max(0.0, ((p[0] - a[0]) * ex + (p[1] - a[1]) * ey) / l2))
    return (a[0] + t * ex, a[1] + t * ey), t


def soft_rasterize_reference(clip, tris, height: int, width: int, sigma: float, gamma: float,
                             faces_per_pixel: int, z_near: float = 1.0, z_far: float = 100.0,
                             eps: float = 1e-10, cull_backfaces: bool = False,
                             cutoff: float = 1e-4):
    """SoftRas aggregation per pixel, from its definition (one view, float64 numpy).

    For every pixel centre and every triangle in front of the near plane: the screen
    distance ``d`` to the triangle (0 inside; distances in NDC units of the shorter image
    side, ``2 / min(H, W)`` per pixel), ``D = sigmoid(±d² / σ)`` (+ inside), the
    triangle's point closest to the pixel (the pixel itself inside), its
    perspective-correct barycentrics and view depth ``1 / Σ λ_k / w_k``. Pairs with
    ``D < cutoff`` are left out; the ``K`` nearest by that depth are kept. Then
    ``A = 1 − Π (1 − D)``, ``z = (z_far − depth) / (z_far − z_near)``,
    ``w_k = D_k e^{(z_k − z_max)/γ} / (Σ + max(e^{(ε − z_max)/γ}, ε))`` with
    ``z_max = max(max_k z_k, ε)``.

    Returns a dict of ``face_ids [H, W, K]`` (−1 empty), ``prob``, ``depth``, ``weights``
    ``[H, W, K]``, ``bary [H, W, K, 3]``, ``alpha`` and ``bg_weight`` ``[H, W]``.
    """
    clip = np.asarray(clip, dtype=np.float64)
    tris = np.asarray(tris, dtype=np.int64)
    K = faces_per_pixel
    scale = 2.0 / min(height, width)
    out = {"face_ids": np.full((height, width, K), -1, np.int64),
           "prob": np.zeros((height, width, K)), "depth": np.zeros((height, width, K)),
           "weights": np.zeros((height, width, K)), "bary": np.zeros((height, width, K, 3)),
           "alpha": np.zeros((height, width)), "bg_weight": np.ones((height, width))}
    faces = []
    for f, idx in enumerate(tris):
        verts = [clip[i] for i in idx]
        if any(float(v[2]) < -float(v[3]) or float(v[3]) <= 0 for v in verts):
            continue
        s = [_screen(v, height, width) for v in verts]
        area = _edge(s[0], s[1], s[2])
        if area == 0.0 or (cull_backfaces and area >= 0.0):
            continue
        faces.append((f, s, area))
    for i in range(height):
        for j in range(width):
            p = (j + 0.5, i + 0.5)
            pairs = []
            for f, s, area in faces:
                lam = [_edge(s[1], s[2], p) / area, _edge(s[2], s[0], p) / area,
                       _edge(s[0], s[1], p) / area]
                inside = min(lam) >= 0.0
                best = None
                for k in range(3):
                    a, b = (k + 1) % 3, (k + 2) % 3
                    c, t = _closest_on_segment(p, s[a], s[b])
                    d2 = (p[0] - c[0]) ** 2 + (p[1] - c[1]) ** 2
                    if best is None or d2 < best[0]:
                        best = (d2, a, b, t)
                d2 = best[0] * scale * scale
                if not inside:
                    lam = [0.0, 0.0, 0.0]
                    lam[best[1]], lam[best[2]] = 1.0 - best[3], best[3]
                x = d2 / sigma if inside else -d2 / sigma
                prob = 1.0 / (1.0 + np.exp(-x)) if x >= 0 else np.exp(x) / (1.0 + np.exp(x))
                if prob < cutoff:
                    continue
                q = [lk / sk[3] for lk, sk in zip(lam, s, strict=True)]
                depth = 1.0 / sum(q)
                pairs.append((depth, f, prob, [qk * depth for qk in q]))
            pairs.sort(key=lambda t: t[0])
            pairs = pairs[:K]
            if not pairs:
                continue
            z = [(z_far - d) / (z_far - z_near) for d, *_ in pairs]
            z_max = max(max(z), eps)
            num = [pr * np.exp((zk - z_max) / gamma) for (_, _, pr, _), zk in
                   zip(pairs, z, strict=True)]
            bg = max(np.exp((eps - z_max) / gamma), eps)
            den = sum(num) + bg
            a = 1.0
            for slot, (d, f, pr, bary) in enumerate(pairs):
                out["face_ids"][i, j, slot] = f
                out["prob"][i, j, slot] = pr
                out["depth"][i, j, slot] = d
                out["bary"][i, j, slot] = bary
                out["weights"][i, j, slot] = num[slot] / den
                a *= 1.0 - pr
            out["alpha"][i, j] = 1.0 - a
            out["bg_weight"][i, j] = bg / den
    return out
