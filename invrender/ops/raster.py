"""Hard rasterization of triangles into a G-buffer (triangle id, barycentrics, depth and
their screen-space derivatives), and attribute interpolation.

Screen conventions: pixel ``(row i, col j)`` has its centre at ``(x, y) = (j + 0.5,
i + 0.5)`` in screen space with ``y`` down; NDC ``x = −1`` is the left edge, NDC
``y = +1`` the top edge (row 0), as the OpenGL projection of
:class:`invrender.scene.Camera` produces. Screen-space derivatives are per pixel along
``+x`` (one column right) and ``+y`` (one row down).

Coverage follows the top-left fill rule with edge functions that are exactly opposite on
a shared edge (in floating point too), so pixels on an edge shared by two triangles
belong to exactly one: a closed mesh covers every pixel of its silhouette exactly twice
(front and back) and, with back faces culled, exactly once.

Clipping: triangles that cross the near plane (clip ``z = −w``) are clipped against it
in clip space (one or two sub-triangles that keep the parent's id and barycentrics);
the far plane and the near plane's rounding are applied per pixel (NDC ``z`` in
``[−1, 1]``). A (sub-)triangle with a vertex at ``w ≤ 0`` after near clipping (only a
projection whose near plane is not in front of the eye produces one) is dropped.

The search is binned per triangle and per row: every triangle is cut into the pixel
rows its bounding box spans, each row's span of candidate pixels comes from the three
edges' intersections with the row (one pixel of slack each side), and the candidates
are tested exactly and depth-tested with scatter reductions, on flat tensors over every
view and triangle at once in bounded chunks (no Python loop over pixels or faces). On
the CPU the native extension runs the same tests, and the barycentrics where no
gradient is asked for, in C++ loops (``raster_kernel.cpp``): the same buffers, bit for bit.

Barycentrics are perspective-correct, computed from homogeneous clip coordinates
(valid for clipped triangles too), and differentiable with respect to ``clip_pos`` for
covered pixels (the visibility decision itself is not; see
:mod:`invrender.ops.soft_raster` for gradients of silhouettes).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from invrender.ops.raster_clip import _clip_triangles

_PRIM_CHUNK = 1 << 18  # (view, triangle) primitives set up at once
_ROW_BUDGET = 1 << 20  # (primitive, row) spans per inner chunk
_PIXEL_BUDGET = 1 << 21  # (pixel, primitive) candidates tested per inner chunk
_INTERP_CHUNK = 1 << 20  # covered pixels per barycentric chunk
_INT_MAX = torch.iinfo(torch.int64).max


@dataclass
class Rasterization:
    """Output of :func:`rasterize`.

    Attributes:
        tri_id: ``[B, H, W]`` int64 triangle index, ``-1`` for background.
        bary: ``[B, H, W, 2]`` perspective-correct barycentrics ``(b0, b1)`` of the
            triangle's first two vertices (``b2 = 1 − b0 − b1``); 0 on background.
        depth: ``[B, H, W]`` view depth (clip ``w``, i.e. distance along the camera's
            viewing axis for a perspective projection); 0 on background.
        bary_grad: ``[B, H, W, 4]`` screen-space derivatives of the barycentrics,
            ``(∂b0/∂x, ∂b1/∂x, ∂b0/∂y, ∂b1/∂y)`` per pixel (``x`` one column right,
            ``y`` one row down); 0 on background. (nvdiffrast's ``rast_db`` holds the
            same numbers in the order ``(∂b0/∂x, ∂b0/∂y, ∂b1/∂x, ∂b1/∂y)``.)
    """

    tri_id: torch.Tensor
    bary: torch.Tensor
    depth: torch.Tensor
    bary_grad: torch.Tensor | None = None

    @property
    def mask(self) -> torch.Tensor:
        """``[B, H, W]`` bool, True where a triangle covers the pixel centre."""
        return self.tri_id >= 0


def _edge(ax, ay, bx, by, px, py):
    """Edge function of the directed edge a→b at p (positive on its right in y-down)."""
    return (bx - ax) * (py - ay) - (by - ay) * (px - ax)


# --------------------------------------------------------------------------- coverage


def _raster_prims(sx: torch.Tensor, sy: torch.Tensor, sz: torch.Tensor, base: torch.Tensor,
                  face: torch.Tensor, height: int, width: int, cull_backfaces: bool,
                  zbuf: torch.Tensor, tbuf: torch.Tensor) -> None:
    """Rasterize screen-space triangles into ``zbuf``/``tbuf`` (``[B·H·W]``, in place).

    Args:
        sx, sy, sz: ``[P, 3]`` float64 screen x, y (pixels, y down) and NDC z.
        base: ``[P]`` int64 offset of the primitive's view in the buffers (``b·H·W``).
        face: ``[P]`` int64 triangle id written into ``tbuf``.
    """
    x0, x1, x2 = sx.unbind(1)
    y0, y1, y2 = sy.unbind(1)
    area = _edge(x0, y0, x1, y1, x2, y2)
    ok = (area != 0) & torch.isfinite(sx).all(1) & torch.isfinite(sy).all(1)
    # In y-down screen space a counter-clockwise (front-facing) triangle has area < 0.
    if cull_backfaces:
        ok &= area < 0
    ok &= ~((sz < -1).all(1) | (sz > 1).all(1))
    y_lo = torch.ceil(sy.min(1).values - 0.5).clamp(0, height - 1)
    y_hi = torch.floor(sy.max(1).values - 0.5).clamp(-1, height - 1)
    x_lo = torch.ceil(sx.min(1).values - 0.5).clamp(0, width - 1)
    x_hi = torch.floor(sx.max(1).values - 0.5).clamp(-1, width - 1)
    ok &= (y_hi >= y_lo) & (x_hi >= x_lo)
    sel = torch.nonzero(ok).squeeze(1)
    if sel.numel() == 0:
        return
    sx, sy, sz, base, face = sx[sel], sy[sel], sz[sel], base[sel], face[sel]
    y_lo, y_hi, x_lo, x_hi = y_lo[sel], y_hi[sel], x_lo[sel], x_hi[sel]
    orient = torch.where(area[sel] < 0, -1.0, 1.0).to(sx.dtype)

    # Per edge k (opposite vertex k, from a = k+1 to b = k+2): the edge function is always
    # evaluated from the (y, x)-smaller endpoint and negated when a→b runs the other way,
    # so that two triangles sharing an edge get exactly opposite values and a pixel centre
    # on it is owned by one (the top-left rule decides which).
    ax = sx[:, [1, 2, 0]]
    ay = sy[:, [1, 2, 0]]
    bx = sx[:, [2, 0, 1]]
    by = sy[:, [2, 0, 1]]
    swap = (ay > by) | ((ay == by) & (ax > bx))
    ox, oy = torch.where(swap, bx, ax), torch.where(swap, by, ay)
    dx = torch.where(swap, ax, bx) - ox
    dy = torch.where(swap, ay, by) - oy
    sign = torch.where(swap, -1.0, 1.0).to(sx.dtype) * orient[:, None]
    sdx, sdy = dx * sign, dy * sign  # exact: a sign flip commutes with rounding
    # Top-left rule: an edge owns its exact-zero pixels when the interior lies to its right
    # (x-gradient of the inside-positive edge function > 0), or below it when horizontal.
    a_coef = -(by - ay) * orient[:, None]
    b_coef = (bx - ax) * orient[:, None]
    own = (a_coef > 0) | ((a_coef == 0) & (b_coef > 0))
    # The inside-positive edge function is e_k = sdx·(y − oy) − sdy·(x − ox) = α·x + β(y)
    # with α = −sdy: its zero crossing on a row is x = −β/α, a lower bound of the covered
    # span where α > 0 and an upper one where α < 0 (a horizontal edge, α = 0, passes or
    # fails the whole row).
    flat = sdy == 0
    inv = torch.where(flat, 0.0, 1.0 / torch.where(flat, torch.ones_like(sdy), sdy))
    # NDC z is affine on screen: z = z0 + gx·(x − x0) + gy·(y − y0).
    ex1, ey1, ez1 = sx[:, 1] - sx[:, 0], sy[:, 1] - sy[:, 0], sz[:, 1] - sz[:, 0]
    ex2, ey2, ez2 = sx[:, 2] - sx[:, 0], sy[:, 2] - sy[:, 0], sz[:, 2] - sz[:, 0]
    det = ex1 * ey2 - ex2 * ey1
    gx = (ez1 * ey2 - ez2 * ey1) / det
    gy = (ex1 * ez2 - ex2 * ez1) / det
    z_at0 = sz[:, 0] - gx * sx[:, 0] - gy * sy[:, 0]  # z at the screen origin
    own_f = own.to(sx.dtype)
    kernel = _native_loops(zbuf)
    if kernel is not None:  # the same tests in one loop (raster_kernel.cpp)
        kernel.raster_coverage(torch.stack([y_lo, y_hi, x_lo, x_hi], 1).contiguous(),
                               torch.stack([gx, gy, z_at0], 1).contiguous(),
                               torch.stack([sdx, sdy, ox, oy, own_f], 2).contiguous(),
                               torch.stack([base, face], 1).long().contiguous(), width,
                               zbuf, tbuf)
        return
    _raster_buckets(y_lo, y_hi, (x_lo, x_hi, sdx, oy, sdy, ox, inv, own_f, gx, gy, z_at0,
                                 base, face), width, _Pending(zbuf, tbuf))


def _raster_buckets(y_lo: torch.Tensor, y_hi: torch.Tensor, per_prim: tuple, width: int,
                    pending: _Pending) -> None:
    """The PyTorch spans: :func:`_raster_rows` over the primitives bucketed by the power
    of two above their row count (``per_prim``: its per-primitive arguments after
    ``y_lo``), each bucket worked on as a dense ``[P_b, h_b]`` block."""
    height_of = (y_hi - y_lo + 1).long()
    bucket = torch.ceil(torch.log2(height_of.to(torch.float64))).long()
    for lb in torch.unique(bucket).tolist():
        hb = 1 << int(lb)
        members = torch.nonzero(bucket == lb).squeeze(1)
        per_chunk = max(1, _ROW_BUDGET // hb)
        for m0 in range(0, members.numel(), per_chunk):
            _raster_rows(members[m0:m0 + per_chunk], hb, height_of, y_lo, *per_prim, width,
                         pending)
    pending.flush()


def _native_loops(like: torch.Tensor, *inputs: torch.Tensor):
    """The native loops of ``raster_kernel.cpp`` (texture_kernel's extension) where they
    apply: ``like`` a float32 / float64 CPU tensor and no gradient asked of ``inputs``;
    else None (the PyTorch path)."""
    if like.device.type != "cpu" or like.dtype not in (torch.float32, torch.float64):
        return None
    if torch.is_grad_enabled() and any(t.requires_grad for t in inputs):
        return None
    return _coverage_kernel()


def _coverage_kernel():
    """The native extension, or None where it is unavailable."""
    from invrender.ops import texture_kernel

    return texture_kernel.native_module()


class _Pending:
    """Fragments ``(pixel, z, face)`` collected until a pixel budget's worth, then
    depth-tested together (fewer, larger scatter reductions)."""

    def __init__(self, zbuf: torch.Tensor, tbuf: torch.Tensor):
        self.zbuf, self.tbuf = zbuf, tbuf
        self.parts: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []
        self.count = 0

    def add(self, pid: torch.Tensor, z: torch.Tensor, fid: torch.Tensor) -> None:
        if pid.numel() == 0:
            return
        self.parts.append((pid, z, fid))
        self.count += pid.numel()
        if self.count >= _PIXEL_BUDGET:
            self.flush()

    def flush(self) -> None:
        if not self.parts:
            return
        if len(self.parts) == 1:
            pid, z, fid = self.parts[0]
        else:
            pid, z, fid = (torch.cat(x) for x in zip(*self.parts, strict=True))
        self.parts, self.count = [], 0
        _depth_test(pid, z, fid, self.zbuf, self.tbuf)


def _raster_rows(ids, hb, height_of, y_lo, x_lo, x_hi, sdx, oy, sdy, ox, inv, own_f, gx, gy,
                 z_at0, base, face, width, pending: _Pending) -> None:
    """Rows ``[P_b, hb]`` of the primitives ``ids``: exact covered spans, then the pixels."""
    dev = ids.device

    def g(x: torch.Tensor) -> torch.Tensor:  # per-primitive value, broadcast along rows
        return x.index_select(0, ids)[:, None]

    def gk(x: torch.Tensor, k: int) -> torch.Tensor:
        return x[:, k].index_select(0, ids)[:, None]

    rows = torch.arange(hb, device=dev, dtype=sdx.dtype)[None]
    py = g(y_lo) + rows + 0.5  # [P_b, hb]
    valid = rows < g(height_of).to(sdx.dtype)
    a_row, sdy_k, ox_k, own_k = [], [], [], []
    lo = hi = None
    flat_ok = valid
    for k in range(3):
        sdyk, oxk, ownk, invk = gk(sdy, k), gk(ox, k), gk(own_f, k) > 0, gk(inv, k)
        ak = gk(sdx, k) * (py - gk(oy, k))  # the y part of e_k, exact
        a_row.append(ak)
        sdy_k.append(sdyk)
        ox_k.append(oxk)
        own_k.append(ownk)
        # The span from e_k = α·x + β ≥ 0 (α = −sdy), with slack (the bound is not exact).
        bound = (ak + sdyk * oxk) * invk
        lk = torch.where(invk < 0, bound, -float("inf"))
        hk = torch.where(invk > 0, bound, float("inf"))
        lo = lk if lo is None else torch.maximum(lo, lk)
        hi = hk if hi is None else torch.minimum(hi, hk)
        # A horizontal edge's e_k is a_row exactly: it must be > 0, or 0 and owned.
        flat_ok = flat_ok & ((invk != 0) | (ak > 0) | ((ak == 0) & ownk))
    width_f = float(width)
    j_lo = torch.maximum(torch.floor(lo - 0.5).clamp_(-1, width_f), g(x_lo))
    j_hi = torch.minimum(torch.ceil(hi - 0.5).clamp_(-1, width_f), g(x_hi))
    # Exact tests of the two pixels at each end of the span; the pixels between them lie
    # at least a pixel inside every sloped edge, so they are covered.
    ok4 = []
    for px in (j_lo + 0.5, j_lo + 1.5, j_hi - 0.5, j_hi + 0.5):
        ok = None
        for k in range(3):
            e = a_row[k] - sdy_k[k] * (px - ox_k[k])
            okk = (e > 0) | ((e == 0) & own_k[k])
            ok = okk if ok is None else ok & okk
        ok4.append(ok)
    first = torch.where(ok4[0], j_lo, torch.where(ok4[1], j_lo + 1, j_lo + 2))
    last = torch.where(ok4[3], j_hi, torch.where(ok4[2], j_hi - 1, j_hi - 2))
    n = torch.where(flat_ok, last - first + 1, torch.zeros_like(first)).clamp_min_(0)
    keep = torch.nonzero(n.view(-1) > 0).squeeze(1)
    if keep.numel() == 0:
        return
    _emit_spans(keep, n, first, py, ids, hb, z_at0, gx, gy, base, face, width, pending)


def _emit_spans(keep, n, first, py, ids, hb, z_at0, gx, gy, base, face, width,
                pending: _Pending) -> None:
    """The pixels of the kept row spans (``first`` column, ``n`` pixels) with their
    depth, depth-clipped and handed to ``pending``."""
    dev = ids.device
    # Per kept row: first column, count, depth z = zr + gx·x, pixel id of column 0, face.
    n = n.view(-1).index_select(0, keep).long()
    first = first.view(-1).index_select(0, keep)
    py = py.view(-1).index_select(0, keep)
    prim = keep // hb
    sel = ids.index_select(0, prim)
    zr = z_at0.index_select(0, sel) + gy.index_select(0, sel) * py
    gxr = gx.index_select(0, sel)
    rowbase = base.index_select(0, sel) + (py - 0.5).long() * width
    facer = face.index_select(0, sel)
    # Spans bucketed by length as well: dense [R_b, n_b] blocks of pixels.
    lbs = torch.ceil(torch.log2(n.to(torch.float64))).long()
    for ls in torch.unique(lbs).tolist():
        nb = 1 << int(ls)
        members = torch.nonzero(lbs == ls).squeeze(1)
        per_chunk = max(1, _PIXEL_BUDGET // nb)
        cols = torch.arange(nb, device=dev)[None]
        for m0 in range(0, members.numel(), per_chunk):
            r = members[m0:m0 + per_chunk]
            fr = first.index_select(0, r)[:, None]
            colx = fr + cols.to(fr.dtype)  # [R_b, nb]
            zc = zr.index_select(0, r)[:, None] + gxr.index_select(0, r)[:, None] * (colx + 0.5)
            inside = (cols < n.index_select(0, r)[:, None]) & (zc >= -1) & (zc <= 1)
            pid = rowbase.index_select(0, r)[:, None] + colx.long()
            fid = facer.index_select(0, r)[:, None].expand(-1, nb)
            if bool(inside.all()):
                pid, zc, fid = pid.reshape(-1), zc.reshape(-1), fid.reshape(-1)
            else:
                pid, zc, fid = pid[inside], zc[inside], fid[inside]
            pending.add(pid, zc, fid)


def _depth_test(pid: torch.Tensor, z: torch.Tensor, face: torch.Tensor, zbuf: torch.Tensor,
                tbuf: torch.Tensor) -> None:
    """Keep the smallest ``z`` per pixel, the lowest face id among equal ``z`` (in place;
    independent of the order in which chunks arrive)."""
    old = zbuf[pid]
    zbuf.scatter_reduce_(0, pid, z, reduce="amin")
    new = zbuf[pid]
    improved = pid[new < old]
    tbuf[improved] = _INT_MAX
    win = z == new
    tbuf.scatter_reduce_(0, pid[win], face[win], reduce="amin")


def _visibility(clip: torch.Tensor, tris: torch.Tensor, height: int, width: int,
                cull_backfaces: bool) -> torch.Tensor:
    """``tri_id [B·H·W]`` of every view (``clip [B, V, 4]`` float64, no grad)."""
    B = clip.shape[0]
    F = tris.shape[0]
    dev = clip.device
    zbuf = torch.full((B * height * width,), float("inf"), dtype=torch.float64, device=dev)
    tbuf = torch.full((B * height * width,), -1, dtype=torch.int64, device=dev)
    if F == 0:
        return tbuf
    faces_per_chunk = max(1, _PRIM_CHUNK // B)
    for f0 in range(0, F, faces_per_chunk):
        ft = tris[f0:f0 + faces_per_chunk]
        nf = ft.shape[0]
        v = clip[:, ft].reshape(B * nf, 3, 4)  # primitive = (view, face), view-major
        v, parent = _clip_triangles(v)
        w = v[..., 3]
        sx = (v[..., 0] / w + 1.0) * (0.5 * width)
        sy = (1.0 - v[..., 1] / w) * (0.5 * height)
        sz = v[..., 2] / w
        base = (parent // nf) * (height * width)
        face = parent % nf + f0
        _raster_prims(sx, sy, sz, base, face, height, width, cull_backfaces, zbuf, tbuf)
    return tbuf


# --------------------------------------------------------------------------- barycentrics


def _bary_with_grad(clip: torch.Tensor, tris: torch.Tensor, tri_id: torch.Tensor,
                    height: int, width: int
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Perspective-correct barycentrics ``[B·H·W, 2]``, view depth ``[B·H·W]`` and their
    screen derivatives ``[B·H·W, 4]``, differentiable with respect to ``clip [B, V, 4]``.

    Homogeneous form (valid whatever the signs of the vertices' ``w``): with the columns
    ``V_k = (x_k, y_k, w_k)`` and the pixel's ``P = (x_ndc, y_ndc, 1)``, the weights are
    ``q_k = (V_{k+1} × V_{k+2}) · P`` and ``b = q / Σq``; ``q`` is affine in the pixel
    position, so ``∂b_k = (∂q_k − b_k ∂Σq) / Σq``.
    """
    B, V = clip.shape[:2]
    F = tris.shape[0]
    n = B * height * width
    covered = torch.nonzero(tri_id >= 0).squeeze(1)
    if covered.numel() == 0:
        return clip.new_zeros(n, 2), clip.new_zeros(n), clip.new_zeros(n, 4)
    hw = height * width
    view = covered // hw
    key = view * F + tri_id.index_select(0, covered)
    if B * F <= covered.numel():  # coefficients of every (view, face)
        prim, inv = torch.arange(B * F, device=clip.device), key
    else:  # only of those that are seen
        prim, inv = torch.unique(key, return_inverse=True)
    vid = tris.index_select(0, prim % F) + ((prim // F) * V)[:, None]  # [U, 3]
    v = clip.reshape(B * V, 4).index_select(0, vid.view(-1)).view(-1, 3, 4)
    x, y, w = v[..., 0], v[..., 1], v[..., 3]  # [U, 3]
    i1, i2 = [1, 2, 0], [2, 0, 1]
    # c_k = V_{k+1} × V_{k+2}, one contiguous column per component and vertex.
    cx = (y[:, i1] * w[:, i2] - w[:, i1] * y[:, i2]).t().contiguous()
    cy = (w[:, i1] * x[:, i2] - x[:, i1] * w[:, i2]).t().contiguous()
    cz = (x[:, i1] * y[:, i2] - y[:, i1] * x[:, i2]).t().contiguous()
    wt = w.t().contiguous()
    kernel = _native_loops(clip, clip)
    if kernel is not None:  # forward only: the same expressions in one loop
        out = clip.new_zeros(n, 2), clip.new_zeros(n), clip.new_zeros(n, 4)
        kernel.raster_barycentrics(covered, inv.contiguous(), cx, cy, cz, wt, height, width,
                                   *out)
        return out
    parts = []
    for c0 in range(0, covered.numel(), _INTERP_CHUNK):
        sl = slice(c0, c0 + _INTERP_CHUNK)
        parts.append(_bary_chunk(covered[sl] % hw, inv[sl], cx, cy, cz, wt, height, width))
    b_all, d_all, g_all = (torch.cat(x) for x in zip(*parts, strict=True))
    bary = clip.new_zeros(n, 2).index_put((covered,), b_all)
    depth = clip.new_zeros(n).index_put((covered,), d_all)
    grad = clip.new_zeros(n, 4).index_put((covered,), g_all)
    return bary, depth, grad


def _bary_chunk(pix, inv, cx, cy, cz, wt, height: int, width: int):
    """:func:`_bary_with_grad` for the covered pixels ``pix`` (within the view) whose
    primitive coefficients are at ``inv``: ``(b [N, 2], depth [N], grad [N, 4])``."""
    dt = cx.dtype
    nx = ((pix % width).to(dt) + 0.5) * (2.0 / width) - 1.0
    ny = 1.0 - ((pix // width).to(dt) + 0.5) * (2.0 / height)
    cxs = [cx[k].index_select(0, inv) for k in range(3)]
    cys = [cy[k].index_select(0, inv) for k in range(3)]
    q = [cxs[k] * nx + cys[k] * ny + cz[k].index_select(0, inv) for k in range(3)]
    qs = q[0] + q[1] + q[2]
    rq = 1.0 / qs
    b = [qk * rq for qk in q]
    depth_c = sum(b[k] * wt[k].index_select(0, inv) for k in range(3))
    sx_, sy_ = 2.0 / width, -2.0 / height
    tx = (cxs[0] + cxs[1] + cxs[2]) * sx_
    ty = (cys[0] + cys[1] + cys[2]) * sy_
    grads = [(cxs[k] * sx_ - b[k] * tx) * rq for k in range(2)] + [
        (cys[k] * sy_ - b[k] * ty) * rq for k in range(2)]
    return torch.stack(b[:2], 1), depth_c, torch.stack(grads, 1)


# --------------------------------------------------------------------------- public API


def _check_clip_tris(clip_pos: torch.Tensor, tris: torch.Tensor,
                     resolution: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor, int, int]:
    if not isinstance(clip_pos, torch.Tensor) or not isinstance(tris, torch.Tensor):
        raise ValueError(f"clip_pos and tris must be tensors, got {type(clip_pos).__name__}"
                         f" and {type(tris).__name__}")
    if clip_pos.ndim == 2:
        clip_pos = clip_pos[None]
    if clip_pos.ndim != 3 or clip_pos.shape[-1] != 4:
        raise ValueError(f"clip_pos must be [B, V, 4] or [V, 4], got {tuple(clip_pos.shape)}")
    if not clip_pos.is_floating_point():
        raise ValueError(f"clip_pos must be floating point, got {clip_pos.dtype}")
    if tris.ndim != 2 or tris.shape[-1] != 3:
        raise ValueError(f"tris must be [F, 3], got {tuple(tris.shape)}")
    if tris.is_floating_point() or tris.is_complex():
        raise ValueError(f"tris must be an integer tensor, got {tris.dtype}")
    try:
        height, width = int(resolution[0]), int(resolution[1])
    except (TypeError, IndexError, ValueError) as err:
        raise ValueError(f"resolution must be (H, W), got {resolution!r}") from err
    if height <= 0 or width <= 0 or len(resolution) != 2:
        raise ValueError(f"resolution must be positive (H, W), got {resolution}")
    tris = tris.long().to(clip_pos.device)
    if tris.numel() and (int(tris.min()) < 0 or int(tris.max()) >= clip_pos.shape[1]):
        raise ValueError(f"tris index vertices outside [0, {clip_pos.shape[1]}) "
                         f"(clip_pos {tuple(clip_pos.shape)}, tris {tuple(tris.shape)})")
    return clip_pos, tris, height, width


def rasterize(clip_pos: torch.Tensor, tris: torch.Tensor, resolution: tuple[int, int],
              cull_backfaces: bool = False) -> Rasterization:
    """Rasterize triangles given in clip space (every view in one pass).

    Args:
        clip_pos: ``[B, V, 4]`` (or ``[V, 4]``) homogeneous clip coordinates, one set per
            view; float32 or float64 (coverage is decided in float64 either way).
        tris: ``[F, 3]`` int vertex indices, shared by all views.
        resolution: ``(H, W)``.
        cull_backfaces: drop triangles that are clockwise on screen (counter-clockwise
            in object space is front-facing, as OpenGL's default).
    Returns:
        :class:`Rasterization` with ``[B, H, W]`` buffers; ``bary``, ``depth`` and
        ``bary_grad`` have ``clip_pos``'s dtype and are differentiable with respect to it.
    Raises:
        ValueError: on shapes or indices that do not fit (the message shows them).
    """
    clip_pos, tris, height, width = _check_clip_tris(clip_pos, tris, resolution)
    B = clip_pos.shape[0]
    with torch.no_grad():
        tri_id = _visibility(clip_pos.detach().double(), tris, height, width, cull_backfaces)
    bary, depth, grad = _bary_with_grad(clip_pos, tris, tri_id, height, width)
    return Rasterization(tri_id.view(B, height, width), bary.view(B, height, width, 2),
                         depth.view(B, height, width), grad.view(B, height, width, 4))


def interpolate(attr: torch.Tensor, rast: Rasterization, tris: torch.Tensor,
                with_grad: bool = False) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Interpolate per-vertex attributes with the rasterized barycentrics.

    Args:
        attr: ``[V, C]`` or ``[B, V, C]``.
        rast: output of :func:`rasterize` with ``[B, H, W]`` buffers.
        tris: ``[F, 3]`` the same triangles.
        with_grad: also return the analytic screen-space derivatives.
    Returns:
        ``out [B, H, W, C]``, zero on background pixels; with ``with_grad``,
        ``(out, out_grad)`` where ``out_grad [B, H, W, 2·C]`` is
        ``(∂a/∂x for the C channels, then ∂a/∂y for the C channels)`` per pixel (``x``
        one column right, ``y`` one row down). For ``attr = uv`` that is the texture
        sampler's ``uv_grad = (∂u/∂x, ∂v/∂x, ∂u/∂y, ∂v/∂y)`` in uv units per pixel.
        Both are differentiable with respect to ``attr`` and the rasterization's
        barycentrics (hence ``clip_pos``).
    Raises:
        ValueError: on shapes that do not fit, or ``with_grad`` on a rasterization
            without ``bary_grad``.
    """
    if rast.tri_id.ndim != 3:
        raise ValueError(f"rast.tri_id must be [B, H, W], got {tuple(rast.tri_id.shape)}")
    B, H, W = rast.tri_id.shape
    if not isinstance(attr, torch.Tensor) or attr.ndim not in (2, 3):
        shape = tuple(attr.shape) if isinstance(attr, torch.Tensor) else type(attr).__name__
        raise ValueError(f"attr must be [V, C] or [B={B}, V, C], got {shape}")
    if attr.ndim == 2:
        attr = attr[None].expand(B, -1, -1)
    if attr.shape[0] != B:
        raise ValueError(f"attr must be [V, C] or [B={B}, V, C], got {tuple(attr.shape)}")
    if tris.ndim != 2 or tris.shape[-1] != 3:
        raise ValueError(f"tris must be [F, 3], got {tuple(tris.shape)}")
    if with_grad and (rast.bary_grad is None or rast.bary_grad.shape != (B, H, W, 4)):
        got = None if rast.bary_grad is None else tuple(rast.bary_grad.shape)
        raise ValueError(f"with_grad needs rast.bary_grad [B={B}, H={H}, W={W}, 4], got {got}")
    tris = tris.long().to(attr.device)
    C = attr.shape[-1]
    inputs = (attr, rast.bary) + ((rast.bary_grad,) if with_grad else ())
    kernel = _native_loops(attr, *inputs) if B * H * W else None
    if kernel is not None:  # the same sums in one loop
        shared = attr.stride(0) == 0  # one attribute set for every view
        out, grad = kernel.raster_interpolate(
            (attr[:1] if shared else attr).contiguous(), tris.contiguous(),
            rast.tri_id.reshape(-1).long().contiguous(),
            rast.bary.to(attr.dtype).reshape(-1, 2).contiguous(),
            rast.bary_grad.to(attr.dtype).reshape(-1, 4).contiguous() if with_grad
            else attr.new_empty(0), B * H * W if shared else H * W)
        out = out.view(B, H, W, C)
        return (out, grad.view(B, H, W, 2 * C)) if with_grad else out
    tid = rast.tri_id.clamp_min(0).view(B, -1)
    f = tris[tid]  # [B, HW, 3]
    vals = torch.gather(attr, 1, f.view(B, -1, 1).expand(-1, -1, C)).view(B, H * W, 3, C)
    b0, b1 = rast.bary.view(B, -1, 2).to(attr.dtype).unbind(-1)
    w = torch.stack([b0, b1, 1.0 - b0 - b1], -1)
    mask = rast.mask.view(B, -1, 1)
    out = (vals * w[..., None]).sum(2)
    out = torch.where(mask, out, torch.zeros_like(out)).view(B, H, W, C)
    if not with_grad:
        return out
    d0 = vals[:, :, 0] - vals[:, :, 2]
    d1 = vals[:, :, 1] - vals[:, :, 2]
    g = rast.bary_grad.view(B, -1, 4).to(attr.dtype)
    gx = g[..., 0:1] * d0 + g[..., 1:2] * d1
    gy = g[..., 2:3] * d0 + g[..., 3:4] * d1
    grad = torch.cat([gx, gy], -1)
    grad = torch.where(mask, grad, torch.zeros_like(grad)).view(B, H, W, 2 * C)
    return out, grad
