"""The PyTorch back end of :func:`invrender.ops.texture.sample` (the semantics are in
that module's docs): the pyramid's box filter, the plan of a lookup (level of detail,
anisotropic probes, level choice and blend weights), explicit tap gathers for every
filter and the bilinear path through one ``grid_sample`` call on a padded atlas of all
levels. ``sample`` runs these where the fused CPU kernel (:mod:`.texture_kernel`) does
not apply; :mod:`.texture_operators` reuses the plan and the taps for its sparse maps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from invrender.ops import texture_kernel

# --------------------------------------------------------------------------- helpers


def _wrap_index(i: torch.Tensor, size: int | torch.Tensor, wrap: str) -> torch.Tensor:
    """Table 8.20 on integer texel coordinates ``i`` (``size`` an int or a tensor that
    broadcasts with ``i``). ``"border"`` returns ``clamp(i, −1, size)``: ``−1`` and
    ``size`` stand for the border colour."""
    if wrap == "repeat":
        return torch.remainder(i, size)
    if wrap == "clamp":
        if isinstance(size, int):
            return i.clamp(0, size - 1)
        return torch.minimum(i.clamp_min(0), size - 1)
    if wrap == "border":
        if isinstance(size, int):
            return i.clamp(-1, size)
        return torch.minimum(i.clamp_min(-1), size)
    # mirror: period 2·size, reflected second half (GL_MIRRORED_REPEAT)
    m = torch.remainder(i, 2 * size)
    return torch.where(m < size, m, 2 * size - 1 - m)


def _cubic_weights(t: torch.Tensor, kind: str) -> list[torch.Tensor]:
    """Weights of the taps at ``⌊x⌋ − 1 .. ⌊x⌋ + 2`` for ``t = frac x`` (closed forms of the
    Mitchell–Netravali kernel; the reference evaluates the kernel itself)."""
    t2 = t * t
    t3 = t2 * t
    if kind == "cubic":  # Catmull-Rom
        return [0.5 * (-t3 + 2 * t2 - t), 0.5 * (3 * t3 - 5 * t2 + 2),
                0.5 * (-3 * t3 + 4 * t2 + t), 0.5 * (t3 - t2)]
    s = 1 - t
    return [s * s * s / 6, (3 * t3 - 6 * t2 + 4) / 6, (-3 * t3 + 3 * t2 + 3 * t + 1) / 6,
            t3 / 6]



# --------------------------------------------------------------------------- pyramid


def _box_weights(n: int) -> tuple[int, list[int], list[torch.Tensor]] | None:
    """The 1-D area-weighted box from ``n`` to ``m = max(1, n//2)`` texels as strided taps:
    ``out[j] = Σ_k w_k[j] · in[s_k + 2j]``. ``None`` when ``n == 1`` (identity)."""
    if n == 1:
        return None
    m = n // 2
    if n % 2 == 0:
        half = torch.full((m,), 0.5, dtype=torch.float64)
        return m, [0, 1], [half, half]
    j = torch.arange(m, dtype=torch.float64)
    scale = 1.0 / (2.0 + 1.0 / m)
    return m, [0, 1, 2], [(1 - j / m) * scale, torch.full((m,), scale, dtype=torch.float64),
                          (j + 1) / m * scale]


def _strided(x: torch.Tensor, dim: int, start: int, m: int) -> torch.Tensor:
    return x.narrow(dim, start, 2 * m - 1)[(slice(None),) * dim + (slice(None, None, 2),)]


class _Box2x2(torch.autograd.Function):
    """The 2×2 mean of ``[..., 2m, 2n, C]`` (strided adds, or the kernel's box filter
    where ``use_kernel`` and it is built; the backward spreads ``g/4``)."""

    @staticmethod
    def forward(ctx, x, use_kernel):
        if use_kernel:
            out = texture_kernel.box2x2(x)
            if out is not None:
                return out
        a = x[..., 0::2, 0::2, :] + x[..., 1::2, 0::2, :]
        a = a + x[..., 0::2, 1::2, :]
        return (a + x[..., 1::2, 1::2, :]) * 0.25

    @staticmethod
    def backward(ctx, g):
        *lead, m, n, c = g.shape
        q = (g * 0.25)[..., :, None, :, None, :].expand(*lead, m, 2, n, 2, c)
        return q.reshape(*lead, 2 * m, 2 * n, c), None


def _downsample(x: torch.Tensor, use_kernel: bool) -> torch.Tensor:
    """One pyramid step of ``[..., H, W, C]`` (area-weighted box per axis; the 2×2 mean of
    even sizes through the fused kernel where ``use_kernel`` and it is built)."""
    hdim, wdim = x.ndim - 3, x.ndim - 2
    if x.shape[hdim] % 2 == 0 and x.shape[wdim] % 2 == 0:
        return _Box2x2.apply(x, use_kernel)
    out = x
    for dim in (hdim, wdim):
        n = out.shape[dim]
        bw = _box_weights(n)
        if bw is None:
            continue
        m, starts, weights = bw
        if n % 2 == 0:
            out = out.unflatten(dim, (m, 2)).mean(dim + 1)
            continue
        shape = [1] * out.ndim
        shape[dim] = m
        acc = None
        for s, w in zip(starts, weights, strict=True):
            term = _strided(out, dim, s, m) * w.to(dtype=out.dtype, device=out.device).view(shape)
            acc = term if acc is None else acc + term
        out = acc
    return out



# --------------------------------------------------------------------------- planning


@dataclass
class _Plan:
    """Where to look: ``P`` probes (lookups before the mip blend) of ``S`` samples.

    ``probe_sample [P]`` (None: probes are the samples), ``probe_weight [P]`` (1/N),
    ``uv [P, 2]``, ``batch [P]`` (None: unbatched), and per mip lookup a level index
    ``[P]`` (None: level 0) with its blend weight ``[P]``: one lookup (weight None: 1)
    or two, ``(d, 1 − f), (min(d + 1, q), f)``. (:mod:`.texture_operators` reads these
    fields; keep them.)
    """

    uv: torch.Tensor
    batch: torch.Tensor | None
    probe_sample: torch.Tensor | None
    probe_weight: torch.Tensor | None
    lookups: list[tuple[torch.Tensor | None, torch.Tensor | None]]
    samples: int


def _lod_and_probes(uv: torch.Tensor, uv_grad: torch.Tensor, size: tuple[int, int],
                    max_anisotropy: int, lod_bias: torch.Tensor | float, lod: str):
    """``λ [S]`` and the anisotropic probes: ``(lam, n_probes [S] or None, major [S, 2])``."""
    H, W = size
    g = uv_grad
    w2, h2 = float(W * W), float(H * H)
    m = torch.tensor([[w2, 0.0], [h2, 0.0], [0.0, w2], [0.0, h2]], dtype=g.dtype,
                     device=g.device)
    p2 = torch.mm(g * g, m)  # [S, 2]: P_x², P_y² in texels²
    px2, py2 = p2[:, 0], p2[:, 1]
    tiny = torch.finfo(uv.dtype).tiny
    n = None
    if max_anisotropy > 1:
        with torch.no_grad():
            pmax2 = torch.maximum(px2, py2)
            pmin2 = torch.minimum(px2, py2)
            ratio = torch.sqrt(pmax2 / pmin2)  # inf where P_min = 0, nan where both are
            n = torch.ceil(torch.nan_to_num(ratio, nan=1.0, posinf=float(max_anisotropy)))
            n = n.clamp(1, max_anisotropy)
        if bool((n > 1).any()):
            major = torch.where((px2 > py2)[:, None], g[:, 0:2], g[:, 2:4])
        else:
            n = None
    if lod == "gl":
        lam = torch.log2(p2.amax(1).clamp_min(tiny)) * 0.5
        if n is not None:
            lam = lam - torch.log2(n)
    else:
        det = (g[:, 0] * g[:, 3] - g[:, 1] * g[:, 2]).abs() * float(W * H)
        if n is not None:
            det = det / n
        lam = 0.5 * torch.log2(det.clamp_min(tiny))
    if isinstance(lod_bias, torch.Tensor) or lod_bias != 0.0:
        lam = lam + lod_bias
    return lam, n, (major if n is not None else None)


def _probes(uv: torch.Tensor, uv_grad: torch.Tensor, batch: torch.Tensor | None,
            size: tuple[int, int], max_anisotropy: int, lod_bias: torch.Tensor | float,
            lod: str):
    """The anisotropic probes of ``S`` samples: ``(uv [P, 2], batch [P] or None,
    probe_sample [P] or None, probe_weight [P] or None, λ [P])`` (``P = S`` and None
    for the sample index / weight where every footprint is isotropic)."""
    S = uv.shape[0]
    lam, n, major = _lod_and_probes(uv, uv_grad, size, max_anisotropy, lod_bias, lod)
    if n is None:
        return uv, batch, None, None, lam
    counts = n.long()
    probe_sample = torch.repeat_interleave(torch.arange(S, device=uv.device), counts)
    first = torch.cumsum(counts, 0) - counts
    i = (torch.arange(probe_sample.shape[0], device=uv.device)
         - first.index_select(0, probe_sample) + 1).to(uv.dtype)
    n_p = n.index_select(0, probe_sample)
    offset = i / (n_p + 1) - 0.5
    uv = torch.addcmul(uv.index_select(0, probe_sample), offset[:, None],
                       major.index_select(0, probe_sample))
    lam = lam.index_select(0, probe_sample)
    if batch is not None:
        batch = batch.index_select(0, probe_sample)
    return uv, batch, probe_sample, 1.0 / n_p, lam


def _plan(uv: torch.Tensor, uv_grad: torch.Tensor | None, batch: torch.Tensor | None,
          size: tuple[int, int], levels: int, mip: str, max_anisotropy: int,
          lod_bias: torch.Tensor | float, lod: str) -> _Plan:
    S = uv.shape[0]
    if uv_grad is None:
        return _Plan(uv, batch, None, None, [(None, None)], S)
    uv, batch, probe_sample, probe_weight, lam = _probes(
        uv, uv_grad, batch, size, max_anisotropy, lod_bias, lod)
    q = levels - 1
    if mip == "none" or q == 0:
        lookups = [(None, None)]
    else:
        lam = torch.nan_to_num(lam, nan=-math.inf)
        if mip == "nearest":
            with torch.no_grad():
                d = torch.where(lam > 0.5, torch.ceil(lam + 0.5) - 1, torch.zeros_like(lam))
                lookups = [(d.clamp(0, q).long(), None)]
        else:
            lc = lam.clamp_min(0.0)
            with torch.no_grad():
                fl = torch.floor(lc).clamp_max_(q)
                d1 = fl.long()
                d2 = (d1 + 1).clamp_max_(q)
            f = lc - fl  # frac λ where λ < q; at λ ≥ q both levels are q
            lookups = [(d1, 1 - f), (d2, f)]
    return _Plan(uv, batch, probe_sample, probe_weight, lookups, S)


# --------------------------------------------------------------------------- lookups


class _Pyramid:
    """The levels ``[B, H_l, W_l, C]`` plus per-level tables (sizes, offsets) as tensors."""

    def __init__(self, levels: list[torch.Tensor]):
        self.levels = levels
        self.B, _, _, self.C = levels[0].shape
        self.sizes = [(int(lv.shape[1]), int(lv.shape[2])) for lv in levels]
        dev = levels[0].device
        self.h_i = torch.tensor([s[0] for s in self.sizes], device=dev)
        self.w_i = torch.tensor([s[1] for s in self.sizes], device=dev)
        counts = [h * w for h, w in self.sizes]
        self.count = sum(counts)
        self.base = torch.tensor([0] + list(torch.tensor(counts).cumsum(0)[:-1].tolist()),
                                 device=dev)
        self._table: torch.Tensor | None = None

    def table(self) -> torch.Tensor:
        """``[B·M, C]``: every level's texels, level after level, batch after batch."""
        if self._table is None:
            if len(self.levels) == 1:
                self._table = self.levels[0].reshape(-1, self.C)
            else:
                self._table = torch.cat([lv.reshape(self.B, -1, self.C) for lv in self.levels],
                                        1).reshape(-1, self.C)
        return self._table


def _axis_taps(coord: torch.Tensor, size_i: torch.Tensor | int, filter: str, wrap: str
               ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Wrapped integer texel coordinates ``[P, K]`` (``−1``/``size`` = border for
    ``"border"``) and their weights ``[P, K]`` (None for nearest) along one axis."""
    size_f = size_i if isinstance(size_i, int) else size_i.to(coord.dtype)
    x = coord * size_f
    if filter == "nearest":
        i = torch.floor(x.detach()).long()
        return _wrap_index(i, size_i, wrap)[:, None], None
    x = x - 0.5
    x0 = torch.floor(x.detach())
    t = x - x0
    i0 = x0.long()
    size_b = size_i if isinstance(size_i, int) else size_i[:, None]
    if filter == "linear":
        offs = torch.arange(2, device=coord.device)
        w = torch.stack([1 - t, t], 1)
    else:
        offs = torch.arange(-1, 3, device=coord.device)
        w = torch.stack(_cubic_weights(t, filter), 1)
    return _wrap_index(i0[:, None] + offs, size_b, wrap), w


def _taps(pyr: _Pyramid, uv: torch.Tensor, level: torch.Tensor | None,
          batch: torch.Tensor | None, filter: str, wrap: str
          ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
    """Flat table indices ``[P, K]`` into :meth:`_Pyramid.table`, weights ``[P, K]`` (None:
    one tap of weight 1) and the border mask ``[P, K]`` (None unless ``wrap="border"``;
    masked taps carry an arbitrary valid index)."""
    if level is None:
        h, w = pyr.sizes[0]
        base = 0
    else:
        h, w, base = pyr.h_i[level], pyr.w_i[level], pyr.base[level]
    iy, wy = _axis_taps(uv[:, 1], h, filter, wrap)
    ix, wx = _axis_taps(uv[:, 0], w, filter, wrap)
    w_b = w if isinstance(w, int) else w[:, None]
    h_b = h if isinstance(h, int) else h[:, None]
    mask = None
    if wrap == "border":
        vy = (iy >= 0) & (iy < h_b)
        vx = (ix >= 0) & (ix < w_b)
        mask = (vy[:, :, None] & vx[:, None, :]).flatten(1)
        iy = _wrap_index(iy, h_b, "clamp")
        ix = _wrap_index(ix, w_b, "clamp")
    w_bb = w if isinstance(w, int) else w[:, None, None]
    idx = (iy[:, :, None] * w_bb + ix[:, None, :]).flatten(1)
    if not isinstance(base, int):
        idx = idx + base[:, None]
    if batch is not None:
        idx = idx + (batch * pyr.count)[:, None]
    if wy is None:
        weight = None
    else:
        weight = (wy[:, :, None] * wx[:, None, :]).flatten(1)
    return idx, weight, mask


def _gather_lookup(pyr: _Pyramid, uv: torch.Tensor, level: torch.Tensor | None,
                   batch: torch.Tensor | None, filter: str, wrap: str,
                   border: torch.Tensor | None) -> torch.Tensor:
    """``[P, C]`` by explicit taps (any filter)."""
    idx, weight, mask = _taps(pyr, uv, level, batch, filter, wrap)
    P, K = idx.shape
    vals = pyr.table().index_select(0, idx.reshape(-1)).view(P, K, pyr.C)
    if mask is not None:
        vals = torch.where(mask[:, :, None], vals, border)
    if weight is None:
        return vals[:, 0]
    return torch.bmm(weight[:, None, :].to(vals.dtype), vals)[:, 0]


class _Atlas:
    """All levels, each padded by its wrap mode (1 texel, 2 after for ``"border"``), in one
    channels-last image ``[B·Ha, Wa, C]`` (batches stacked vertically) that one
    ``grid_sample`` call reads bilinearly at any level: level 0 fills the left block, the
    others are stacked in a column to its right.

    ``table [L, 8]`` holds per level ``(a_x, a_y, b_x, b_y)`` with
    ``grid = a · u' + b`` (``u'`` the prewrapped coordinate, :func:`_prewrap`) in
    grid_sample's normalised coordinates, then the ``"border"`` clamp range
    ``(−½/W_l, 1 + ½/W_l, −½/H_l, 1 + ½/H_l)``.
    """

    def __init__(self, pyr: _Pyramid, wrap: str, border: torch.Tensor | None):
        lo, hi = 1, (2 if wrap == "border" else 1)
        ref = pyr.levels[0]
        blocks = [(h + lo + hi, w + lo + hi) for h, w in pyr.sizes]
        w0 = blocks[0][1]
        self.Ha = max(blocks[0][0], sum(b[0] for b in blocks[1:]))
        self.Wa = w0 + (blocks[1][1] if len(blocks) > 1 else 0)
        corners = [(0, 0)]
        y = 0
        for bh, _ in blocks[1:]:
            corners.append((y, w0))
            y += bh
        layout = _AtlasLayout(wrap, lo, hi, corners, self.Ha, self.Wa)
        b = border if border is not None else ref.new_zeros(pyr.C)
        atlas = _AtlasFn.apply(layout, b, *pyr.levels)
        self.image = atlas.reshape(pyr.B * self.Ha, self.Wa, pyr.C)
        Ht = pyr.B * self.Ha
        rows = []
        for (h, w), (y0, x0) in zip(pyr.sizes, corners, strict=True):
            rows.append([2.0 * w / self.Wa, 2.0 * h / Ht,
                         2.0 * (x0 + lo) / self.Wa - 1.0, 2.0 * (y0 + lo) / Ht - 1.0,
                         -0.5 / w, 1.0 + 0.5 / w, -0.5 / h, 1.0 + 0.5 / h])
        self.rows = rows
        self.table = torch.tensor(rows, dtype=ref.dtype, device=ref.device)
        q = len(rows) - 1
        self.pairs = torch.tensor([rows[d] + rows[min(d + 1, q)] for d in range(q + 1)],
                                  dtype=ref.dtype, device=ref.device)  # [L, 16]
        self.table_t = self.table.t().contiguous()  # [8, L]
        self.pairs_t = self.pairs.t().contiguous()  # [16, L]
        self.batch_step = 2.0 * self.Ha / Ht


@dataclass
class _AtlasLayout:
    wrap: str
    lo: int
    hi: int
    corners: list[tuple[int, int]]
    Ha: int
    Wa: int


def _pad_index(n: int, lo: int, hi: int, wrap: str, device) -> tuple[torch.Tensor, torch.Tensor]:
    before = _wrap_index(torch.arange(-lo, 0, device=device), n, wrap)
    after = _wrap_index(torch.arange(n, n + hi, device=device), n, wrap)
    return before, after


class _AtlasFn(torch.autograd.Function):
    """Levels → padded atlas ``[B, Ha, Wa, C]``: one copy per level forward; the backward
    slices each level's block and folds the padding's gradient back onto the texels it
    copies (or onto the border colour)."""

    @staticmethod
    def forward(ctx, layout: _AtlasLayout, border, *levels):
        lo, hi, wrap = layout.lo, layout.hi, layout.wrap
        B, _, _, C = levels[0].shape
        atlas = levels[0].new_empty(B, layout.Ha, layout.Wa, C)
        (h0, w0) = levels[0].shape[1:3]
        atlas[:, h0 + lo + hi:, :w0 + lo + hi] = 0  # gaps: below level 0, right of and
        bottom = 0                                # below the column of the other levels
        for lv, (y0, x0) in zip(levels[1:], layout.corners[1:], strict=True):
            atlas[:, y0:y0 + lv.shape[1] + lo + hi, x0 + lv.shape[2] + lo + hi:] = 0
            bottom = y0 + lv.shape[1] + lo + hi
        if len(levels) > 1:
            atlas[:, bottom:, w0 + lo + hi:] = 0
        for lv, (y0, x0) in zip(levels, layout.corners, strict=True):
            h, w = lv.shape[1], lv.shape[2]
            blk = atlas[:, y0:y0 + h + lo + hi, x0:x0 + w + lo + hi]
            blk[:, lo:lo + h, lo:lo + w] = lv
            if wrap == "border":
                blk[:, :lo] = border
                blk[:, lo + h:] = border
                blk[:, :, :lo] = border
                blk[:, :, lo + w:] = border
                continue
            before, after = _pad_index(h, lo, hi, wrap, lv.device)
            blk[:, :lo, lo:lo + w] = lv.index_select(1, before)
            blk[:, lo + h:, lo:lo + w] = lv.index_select(1, after)
            before, after = _pad_index(w, lo, hi, wrap, lv.device)
            blk[:, :, :lo] = blk[:, :, lo + before]
            blk[:, :, lo + w:] = blk[:, :, lo + after]
        ctx.layout = layout
        ctx.sizes = [(lv.shape[1], lv.shape[2]) for lv in levels]
        return atlas

    @staticmethod
    def backward(ctx, g):
        layout = ctx.layout
        lo, hi, wrap = layout.lo, layout.hi, layout.wrap
        grads = []
        g_border = None
        for (h, w), (y0, x0) in zip(ctx.sizes, layout.corners, strict=True):
            blk = g[:, y0:y0 + h + lo + hi, x0:x0 + w + lo + hi]
            if wrap == "border":
                grads.append(blk[:, lo:lo + h, lo:lo + w].clone())
                total = blk.sum((0, 1, 2)) - grads[-1].sum((0, 1, 2))
                g_border = total if g_border is None else g_border + total
                continue
            # undo the column padding (over the padded height), then the row padding
            rows = blk[:, :, lo:lo + w].clone()
            before, after = _pad_index(w, lo, hi, wrap, g.device)
            rows.index_add_(2, before, blk[:, :, :lo])
            rows.index_add_(2, after, blk[:, :, lo + w:])
            lv = rows[:, lo:lo + h].clone()
            before, after = _pad_index(h, lo, hi, wrap, g.device)
            lv.index_add_(1, before, rows[:, :lo])
            lv.index_add_(1, after, rows[:, lo + h:])
            grads.append(lv)
        return (None, g_border, *grads)


def _prewrap(c: torch.Tensor, wrap: str) -> torch.Tensor:
    """A continuous coordinate mapped into the level's base period, where the padded
    level reproduces the wrap mode exactly (and differentiably) for bilinear taps
    (``"border"`` is clamped per level, in :func:`_grid_lookup`)."""
    if wrap == "repeat":
        return c - torch.floor(c.detach())
    if wrap == "mirror":
        t = c - 2 * torch.floor(c.detach() * 0.5)
        return 1 - (t - 1).abs()
    if wrap == "clamp":
        return c.clamp(0.0, 1.0)
    return c


def _grid_lookup(pyr: _Pyramid, uv: torch.Tensor, levels: list[torch.Tensor | None],
                 batch: torch.Tensor | None, wrap: str, border: torch.Tensor | None
                 ) -> torch.Tensor:
    """Bilinear lookups at each entry of ``levels`` (a level index per probe, None for
    level 0), all in one ``grid_sample`` call: ``[C, P, K]`` for ``K = len(levels)``."""
    single = len(pyr.levels) == 1 or all(lv is None for lv in levels)
    P, K = uv.shape[0], len(levels)
    if single and pyr.B == 1 and wrap in ("clamp", "mirror", "border"):
        # grid_sample's own padding is CLAMP_TO_EDGE / MIRRORED_REPEAT for bilinear taps;
        # CLAMP_TO_BORDER is its zero padding of (texture − border colour), plus the colour
        # (taps outside read the colour: Σ_in w (τ − b) + b = Σ_in w τ + (1 − Σ_in w) b).
        grid = (2.0 * uv - 1.0).view(1, P, 1, 2)
        img = pyr.levels[0]
        zero_border = border is None or (not border.requires_grad and not bool(border.any()))
        if wrap == "border" and not zero_border:
            img = img - border
        pad = {"clamp": "border", "mirror": "reflection", "border": "zeros"}[wrap]
        out = F.grid_sample(img.permute(0, 3, 1, 2), grid, mode="bilinear", padding_mode=pad,
                            align_corners=False)
        if wrap == "border" and not zero_border:
            out = out + border[None, :, None, None]
        return out[0].expand(-1, -1, K)
    atlas = _Atlas(pyr if not single else _Pyramid(pyr.levels[:1]), wrap, border)
    img = atlas.image.permute(2, 0, 1)[None]
    uvp = uv if wrap == "border" else _prewrap(uv, wrap)
    if single:
        ax, ay, bx, b_y, ulo, uhi, vlo, vhi = atlas.rows[0]
        if wrap == "border":
            uvp = torch.stack([uv[:, 0].clamp(ulo, uhi), uv[:, 1].clamp(vlo, vhi)], 1)
        scale = torch.tensor([ax, ay], dtype=uv.dtype, device=uv.device)
        offset = torch.tensor([bx, b_y], dtype=uv.dtype, device=uv.device)
        grid = torch.addcmul(offset, uvp, scale)[:, None, :]  # [P, 1, 2]
    else:
        # K = 2 lookups are always levels (d, min(d + 1, q)) (see _plan): one gather of
        # both levels' coefficients by d
        # one gather of the levels' coefficients, transposed so that each is a
        # contiguous [P] row: (a_x, a_y, b_x, b_y[, ranges]) per lookup
        width = 8 if wrap == "border" else 4  # the clamp ranges only for "border"
        tab = (atlas.pairs_t if K == 2 else atlas.table_t)[: K * 8].view(K, 8, -1)
        coef = tab[:, :width].reshape(K * width, -1).index_select(1, levels[0])
        coef = coef.view(K, width, P)
        u, v = uvp[:, 0], uvp[:, 1]
        cols = []
        for k in range(K):
            uu, vv = u, v
            if wrap == "border":  # clamp to [−1, size] texels at this lookup's level
                uu = torch.minimum(torch.maximum(u, coef[k, 4]), coef[k, 5])
                vv = torch.minimum(torch.maximum(v, coef[k, 6]), coef[k, 7])
            cols += [torch.addcmul(coef[k, 2], uu, coef[k, 0]),
                     torch.addcmul(coef[k, 3], vv, coef[k, 1])]
        grid = torch.stack(cols, -1).view(P, K, 2)
    if batch is not None:
        grid = grid + torch.stack([torch.zeros_like(batch, dtype=uv.dtype),
                                   batch.to(uv.dtype) * atlas.batch_step], -1)[:, None, :]
    out = F.grid_sample(img, grid[None], mode="bilinear", padding_mode="border",
                        align_corners=False)
    return out[0]




# --------------------------------------------------------------------------- sample


def _sample_torch(levels: list[torch.Tensor], uv: torch.Tensor, g: torch.Tensor | None,
                 batch: torch.Tensor | None, filter: str, mip: str, wrap: str,
                 border: torch.Tensor | None, max_anisotropy: int, bias: torch.Tensor | float,
                 lod: str) -> torch.Tensor:
    """``[S, C]``: :func:`~invrender.ops.texture.sample`'s lookups of ``uv [S, 2]`` into
    ``levels`` (each ``[B, H_l, W_l, C]``) as PyTorch operations, with ``g`` the
    footprints ``uv_grad [S, 4]`` (None: level 0, no probes), ``batch [S]`` (None: one
    texture), ``border [C]`` (None unless ``wrap="border"``) and ``bias`` a float or
    ``[S]``: bilinear lookups in one ``grid_sample`` call, the others by explicit taps,
    anisotropic probes averaged."""
    B, H, W, C = levels[0].shape
    S = uv.shape[0]
    plan = _plan(uv, g, batch, (H, W), len(levels), mip, max_anisotropy, bias, lod)
    pyr = _Pyramid(levels)
    weights = [w for _, w in plan.lookups]
    if filter == "linear":
        v = _grid_lookup(pyr, plan.uv, [lv for lv, _ in plan.lookups], plan.batch, wrap,
                         border)  # [C, P, K]
        if len(weights) == 2:  # (1 − f) τ₁ + f τ₂
            out = torch.lerp(v[:, :, 0], v[:, :, 1], weights[1]).t()
        else:
            out = v[:, :, 0].t()
    else:
        vals = [_gather_lookup(pyr, plan.uv, lv, plan.batch, filter, wrap, border)
                for lv, _ in plan.lookups]
        out = vals[0] if len(vals) == 1 else torch.lerp(vals[0], vals[1], weights[1][:, None])
    if plan.probe_sample is not None:
        out = out.new_zeros(S, C).index_add(0, plan.probe_sample,
                                            out * plan.probe_weight[:, None])
    return out
