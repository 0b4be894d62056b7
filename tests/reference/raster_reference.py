"""A slow, obviously-correct rasterizer: one loop over pixels, one over triangles, plain
Python floats (float64), for small images only.

Conventions (those of :mod:`invrender.ops.raster`): pixel ``(row i, col j)`` has its
centre at ``(j + 0.5, i + 0.5)`` in screen space with ``y`` down; NDC ``x = −1`` is the
left edge and NDC ``y = +1`` the top edge. A pixel is covered when its centre lies inside
the triangle, an edge through the centre counting only when it is a *top* edge (exactly
horizontal, the triangle below it) or a *left* edge (the triangle to its right) — the
top-left rule, written here from its geometric definition. Triangles with a vertex at
``w ≤ near_w`` or zero screen area are dropped; with ``cull_backfaces``, so are those
that are not counter-clockwise in NDC (``y`` up). The depth test keeps the smallest NDC
``z`` (screen-linear), among values in ``[−1, 1]``, the lower triangle index on a tie.
Barycentrics are perspective-correct: screen weights ``λ_k`` divided by ``w_k`` and
renormalised; depth is ``Σ b_k w_k`` (the clip ``w`` of the surface point).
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


def rasterize_reference(clip, tris, height: int, width: int, cull_backfaces: bool = False,
                        near_w: float = 1e-6):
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
        if any(float(v[3]) <= near_w for v in verts):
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
