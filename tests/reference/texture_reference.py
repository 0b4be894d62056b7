"""A per-sample loop reference of OpenGL texture lookups, from the OpenGL 4.5 core
specification, §8.14 (texture minification; no mipmaps), written with scalar torch
operations so that autograd differentiates it (tiny sizes only).

With the texture ``[H, W, C]`` (``w_t = W`` texels along ``s``, ``h_t = H`` rows along
``t``) and a coordinate ``(s, t) = uv``:

- ``u = s · w_t``, ``v = t · h_t`` (eq. 8.9, no LOD bias or offsets);
- ``GL_NEAREST`` (eq. 8.10): ``i = wrap(⌊u⌋)``, ``j = wrap(⌊v⌋)``, the texel ``τ_ij``;
- ``GL_LINEAR`` (eq. 8.11): ``i0 = wrap(⌊u − ½⌋)``, ``j0 = wrap(⌊v − ½⌋)``,
  ``i1 = wrap(⌊u − ½⌋ + 1)``, ``j1 = wrap(⌊v − ½⌋ + 1)``, ``α = frac(u − ½)``,
  ``β = frac(v − ½)`` and
  ``τ = (1−α)(1−β) τ_i0j0 + α(1−β) τ_i1j0 + (1−α)β τ_i0j1 + αβ τ_i1j1``;
- the wrap functions of table 8.20, on an integer texel coordinate ``c`` and a size:
  ``GL_CLAMP_TO_EDGE``: ``clamp(c, 0, size − 1)``; ``GL_REPEAT``: ``c mod size``;
  ``GL_MIRRORED_REPEAT``: ``(size − 1) − mirror((c mod 2·size) − size)`` with
  ``mirror(a) = a`` for ``a ≥ 0`` and ``−(1 + a)`` otherwise;
  ``GL_CLAMP_TO_BORDER``: ``clamp(c, −1, size)``, where ``−1`` and ``size`` read the
  border colour; where ``a mod b = a − b·⌊a/b⌋``.

The texel ``τ_ij`` is row ``j`` (from ``v``), column ``i`` (from ``u``) of the array:
``uv = (0, 0)`` is the top-left corner of row 0 (DESIGN.md).

Also here: :func:`texture_operator`, the fixed lookups as one sparse map of the base
texture (the pyramid's box filter folded into every row), the unfactored counterpart of
the library's ``mip_operator``.
"""

from __future__ import annotations

import math

import torch

from invrender.ops.texture_operators import (
    LinearOperator,
    _check_operator_inputs,
    _lookup_entries,
)
from invrender.ops.texture_torch import _box_weights


def _mod(a: int, b: int) -> int:
    return a - b * math.floor(a / b)


def _mirror(a: int) -> int:
    return a if a >= 0 else -(1 + a)


def wrap_coord(c: int, size: int, wrap: str) -> int:
    """Table 8.20 for one integer texel coordinate."""
    if wrap == "clamp":
        return min(max(c, 0), size - 1)
    if wrap == "repeat":
        return _mod(c, size)
    if wrap == "mirror":
        return (size - 1) - _mirror(_mod(c, 2 * size) - size)
    if wrap == "border":
        return min(max(c, -1), size)
    raise ValueError(wrap)


def sample_reference(tex: torch.Tensor, uv: torch.Tensor, filter: str, wrap: str
                     ) -> torch.Tensor:
    """``tex [H, W, C]``, ``uv [N, 2]`` → ``[N, C]``, one sample at a time."""
    H, W, _ = tex.shape
    out = []
    for n in range(uv.shape[0]):
        u = uv[n, 0] * W
        v = uv[n, 1] * H
        if filter == "nearest":
            i = wrap_coord(math.floor(float(u.detach())), W, wrap)
            j = wrap_coord(math.floor(float(v.detach())), H, wrap)
            out.append(tex[j, i])
            continue
        if filter != "linear":
            raise ValueError(filter)
        us, vs = u - 0.5, v - 0.5
        fu, fv = math.floor(float(us.detach())), math.floor(float(vs.detach()))
        alpha = us - fu  # frac(u − ½), a differentiable function of uv
        beta = vs - fv
        i0, i1 = wrap_coord(fu, W, wrap), wrap_coord(fu + 1, W, wrap)
        j0, j1 = wrap_coord(fv, H, wrap), wrap_coord(fv + 1, H, wrap)
        out.append((1 - alpha) * (1 - beta) * tex[j0, i0] + alpha * (1 - beta) * tex[j0, i1]
                   + (1 - alpha) * beta * tex[j1, i0] + alpha * beta * tex[j1, i1])
    return torch.stack(out)


# ---------------------------------------------------------------------------------------
# Everything else of §8.14 (mipmaps, LOD), EXT_texture_filter_anisotropic, the border
# colour and the cubic filters, one sample at a time.
#
# - Cubic filters: the Mitchell–Netravali kernel k_{B,C}(d) (Mitchell & Netravali 1988,
#   eq. 8), applied separably to the 4×4 texels ⌊u − ½⌋ − 1 .. ⌊u − ½⌋ + 2 at distances
#   d = (u − ½) − texel; Catmull-Rom is (B, C) = (0, ½), the cubic B-spline (1, 0).
# - Mip pyramid: level l+1 is max(1, ⌊size/2⌋) per axis; each of its texels averages the
#   part of level l it covers (the overlap of [k, k+1) with [j·n/m, (j+1)·n/m), divided
#   by n/m), computed from the overlaps directly.
# - LOD (eq. 8.7, 8.8): ρ = max(√((∂u/∂x)² + (∂v/∂x)²), √((∂u/∂y)² + (∂v/∂y)²)) in texels,
#   λ = log₂ ρ + bias ("area": ρ = √(|∂u/∂x ∂v/∂y − ∂v/∂x ∂u/∂y| / N)); λ ≤ 0 is
#   magnification (c = 0): level 0.
# - NEAREST_MIPMAP (eq. 8.12): d = 0 if λ ≤ ½; ⌈λ + ½⌉ − 1 if λ ≤ q + ½; q otherwise.
#   LINEAR_MIPMAP (eq. 8.13): d₁ = q if λ ≥ q else ⌊λ⌋; d₂ = q if λ ≥ q else d₁ + 1;
#   τ = (1 − frac λ) τ₁ + frac λ · τ₂.
# - Anisotropy (the extension's text): P_x, P_y as above, N = min(⌈P_max/P_min⌉, maxAniso),
#   λ' = log₂(P_max/N), τ = 1/N Σ_{i=1..N} τ(uv + (i/(N+1) − ½)·∂uv/∂x) for P_x > P_y,
#   else along ∂uv/∂y.
# ---------------------------------------------------------------------------------------

CUBIC_BC = {"cubic": (0.0, 0.5), "bspline": (1.0, 0.0)}


def mitchell_netravali(d, B: float, C: float):
    """k_{B,C}(d) (works on floats and on 0-d tensors)."""
    a = abs(d)
    af = float(a.detach()) if isinstance(a, torch.Tensor) else float(a)
    if af < 1:
        return ((12 - 9 * B - 6 * C) * a ** 3 + (-18 + 12 * B + 6 * C) * a ** 2
                + (6 - 2 * B)) / 6
    if af < 2:
        return ((-B - 6 * C) * a ** 3 + (6 * B + 30 * C) * a ** 2 + (-12 * B - 48 * C) * a
                + (8 * B + 24 * C)) / 6
    return 0.0 * a


def _box_matrix(n: int) -> torch.Tensor:
    """``[m, n]`` weights of the area-weighted box from ``n`` to ``m = max(1, n // 2)``."""
    m = max(1, n // 2)
    if n == 1:
        return torch.ones(1, 1, dtype=torch.float64)
    A = torch.zeros(m, n, dtype=torch.float64)
    scale = n / m
    for j in range(m):
        lo, hi = j * scale, (j + 1) * scale
        for k in range(n):
            overlap = max(0.0, min(hi, k + 1) - max(lo, k))
            A[j, k] = overlap / scale
    return A


def build_mips_reference(tex: torch.Tensor) -> list[torch.Tensor]:
    """``[H, W, C]`` → all levels, by the overlap weights (differentiable)."""
    levels = [tex]
    while max(levels[-1].shape[:2]) > 1:
        t = levels[-1]
        Ay = _box_matrix(t.shape[0]).to(t.dtype)
        Ax = _box_matrix(t.shape[1]).to(t.dtype)
        levels.append(torch.einsum("ip,pqc,jq->ijc", Ay, t, Ax))
    return levels


def _texel(level: torch.Tensor, j: int, i: int, border):
    """Row ``j``, column ``i`` of ``level`` or the border colour outside it."""
    H, W, _ = level.shape
    if 0 <= j < H and 0 <= i < W:
        return level[j, i]
    return border


def lookup_reference(level: torch.Tensor, s, t, filter: str, wrap: str, border):
    """One GL lookup in one level at ``(s, t)`` (0-d tensors): ``[C]``."""
    H, W, _ = level.shape
    u = s * W
    v = t * H
    if filter == "nearest":
        i = wrap_coord(math.floor(float(u.detach())), W, wrap)
        j = wrap_coord(math.floor(float(v.detach())), H, wrap)
        return _texel(level, j, i, border)
    us, vs = u - 0.5, v - 0.5
    fu, fv = math.floor(float(us.detach())), math.floor(float(vs.detach()))
    if filter == "linear":
        alpha, beta = us - fu, vs - fv
        i0, i1 = wrap_coord(fu, W, wrap), wrap_coord(fu + 1, W, wrap)
        j0, j1 = wrap_coord(fv, H, wrap), wrap_coord(fv + 1, H, wrap)
        return ((1 - alpha) * (1 - beta) * _texel(level, j0, i0, border)
                + alpha * (1 - beta) * _texel(level, j0, i1, border)
                + (1 - alpha) * beta * _texel(level, j1, i0, border)
                + alpha * beta * _texel(level, j1, i1, border))
    B, C = CUBIC_BC[filter]
    out = 0.0
    for b in range(4):
        jj = fv - 1 + b
        wv = mitchell_netravali(vs - jj, B, C)
        for a in range(4):
            ii = fu - 1 + a
            wu = mitchell_netravali(us - ii, B, C)
            out = out + wv * wu * _texel(level, wrap_coord(jj, H, wrap),
                                         wrap_coord(ii, W, wrap), border)
    return out


def _mip_tau(levels, s, t, lam, filter, mip, wrap, border):
    q = len(levels) - 1
    if mip == "none" or q == 0 or lam is None or float(lam.detach()) <= 0:
        return lookup_reference(levels[0], s, t, filter, wrap, border)
    lf = float(lam.detach())
    if mip == "nearest":
        if lf <= 0.5:
            d = 0
        elif lf <= q + 0.5:
            d = math.ceil(lf + 0.5) - 1
        else:
            d = q
        return lookup_reference(levels[d], s, t, filter, wrap, border)
    if lf >= q:
        d1 = d2 = q
    else:
        d1 = math.floor(lf)
        d2 = d1 + 1
    frac = lam - math.floor(lf)
    return ((1 - frac) * lookup_reference(levels[d1], s, t, filter, wrap, border)
            + frac * lookup_reference(levels[d2], s, t, filter, wrap, border))


def sample_reference_full(levels: list[torch.Tensor], uv: torch.Tensor,
                          uv_grad: torch.Tensor | None, *, filter: str, mip: str,
                          wrap: str, border=0.0, max_anisotropy: int = 1, lod_bias=0.0,
                          lod: str = "gl") -> torch.Tensor:
    """Levels ``[H_l, W_l, C]`` (level 0 first), ``uv [N, 2]``, ``uv_grad [N, 4]`` →
    ``[N, C]``, one sample at a time."""
    H, W, C = levels[0].shape
    border = torch.as_tensor(border, dtype=levels[0].dtype).expand(C) \
        if not isinstance(border, torch.Tensor) or border.ndim == 0 else border
    out = []
    for n in range(uv.shape[0]):
        s, t = uv[n, 0], uv[n, 1]
        bias = lod_bias[n] if isinstance(lod_bias, torch.Tensor) else lod_bias
        if uv_grad is None:
            out.append(_mip_tau(levels, s, t, None, filter, mip, wrap, border))
            continue
        dsdx, dtdx, dsdy, dtdy = uv_grad[n]
        dudx, dvdx, dudy, dvdy = dsdx * W, dtdx * H, dsdy * W, dtdy * H
        px = torch.sqrt(dudx ** 2 + dvdx ** 2)
        py = torch.sqrt(dudy ** 2 + dvdy ** 2)
        x_major = float(px.detach()) > float(py.detach())
        pmax, pmin = (px, py) if x_major else (py, px)
        N = 1
        if max_anisotropy > 1 and float(pmax.detach()) > 0:
            pm, pn = float(pmax.detach()), float(pmin.detach())
            ratio = pm / pn if pn > 0 else math.inf
            N = int(min(math.ceil(ratio), max_anisotropy))
        if lod == "gl":
            lam = torch.log2(pmax / N)
        else:
            lam = torch.log2(torch.sqrt(torch.abs(dudx * dvdy - dvdx * dudy) / N))
        lam = lam + bias
        if N == 1:
            out.append(_mip_tau(levels, s, t, lam, filter, mip, wrap, border))
            continue
        ds, dt = (dsdx, dtdx) if x_major else (dsdy, dtdy)
        acc = 0.0
        for i in range(1, N + 1):
            off = i / (N + 1) - 0.5
            acc = acc + _mip_tau(levels, s + off * ds, t + off * dt, lam, filter, mip, wrap,
                                 border)
        out.append(acc / N)
    return torch.stack(out)


# --------------------------------------------------------------------------------------
# The lookups at fixed coordinates as one sparse map of the base texture (the unfactored
# form of ``mip_operator``): the lookup weights of the library's plan and taps, composed
# with the area-weighted box of every level.


def _axis_pyramid(n: int, levels: int) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Per level ``l`` the 1-D map from base texels to level-``l`` texels as padded rows:
    ``(cols [n_l, S_l] long, weights [n_l, S_l] float64)`` (zero weight = padding)."""
    eye_c = torch.arange(n)[:, None]
    out = [(eye_c, torch.ones(n, 1, dtype=torch.float64))]
    cols, wts = out[0]
    size = n
    for _ in range(1, levels):
        bw = _box_weights(size)
        if bw is None:
            out.append((cols, wts))
            continue
        m, starts, weights = bw
        j = torch.arange(m)
        new_c, new_w = [], []
        for s, w in zip(starts, weights, strict=True):
            src = s + 2 * j
            new_c.append(cols[src])
            new_w.append(wts[src] * w[:, None])
        c = torch.cat(new_c, 1)
        wv = torch.cat(new_w, 1)
        # merge duplicate columns of each row (neighbouring supports overlap by one texel)
        lo = c.min(1, keepdim=True).values
        width = int((c.max(1).values - lo[:, 0]).max()) + 1
        dense = torch.zeros(m, width, dtype=torch.float64)
        dense.scatter_add_(1, c - lo, wv)
        cols = lo + torch.arange(width)[None]
        wts = dense
        cols = torch.minimum(cols, torch.tensor(n - 1))
        size = m
        out.append((cols, wts))
    return out



def texture_operator(uv: torch.Tensor, uv_grad: torch.Tensor | None, size: tuple[int, int], *,
                     filter: str = "linear", mip: str = "linear", wrap: str = "clamp",
                     max_anisotropy: int = 1, lod_bias: float | torch.Tensor = 0.0,
                     lod: str = "gl", max_levels: int | None = None) -> LinearOperator:
    """Lookups at fixed ``uv`` ``[N, 2]`` / ``uv_grad`` ``[N, 4]`` as one sparse linear map
    of the base texture: ``op(tex.reshape(H·W, C))`` equals
    ``sample(build_mips(tex, max_levels), uv, uv_grad, filter=..., mip=..., ...)`` forward
    and backward (with respect to ``tex``).

    The per-level lookup weights are composed with the pyramid's (area-weighted box)
    downsampling weights, so each row holds the base texels of the sample's footprint:
    about ``(k·2^l)²`` entries at level ``l`` (``k`` = 2 for linear, 4 for cubic), i.e.
    ``O(ρ²)`` for a minification ``ρ`` — the library's
    :func:`~invrender.ops.texture_operators.mip_operator` is the factored form (taps over
    the pyramid, which the fit rebuilds from the texture when it changes). Kept here as
    a second, independent composition of the lookups with the box filter: it checks the
    pyramid's linearity and the lookup weights against ``sample``.
    ``wrap="border"`` uses border colour 0 (a colour ``b`` adds ``b · (1 − row sum)``).
    Weights are computed in float64 and stored in ``uv``'s floating dtype (float32
    otherwise).

    Args:
        uv, uv_grad: as :func:`sample` (flattened to ``N`` samples); ``uv_grad`` may be
            None for ``mip="none"`` with ``max_anisotropy=1``.
        size: ``(H, W)`` of the base texture.
        filter, mip, wrap, max_anisotropy, lod_bias, lod: as :func:`sample`.
        max_levels: as :func:`build_mips`.
    Returns:
        :class:`LinearOperator` ``[N, H·W]``.
    """
    H, W, S, n_levels, need_grad = _check_operator_inputs(
        uv, uv_grad, size, filter, mip, wrap, max_anisotropy, lod, max_levels)
    out_dtype = uv.dtype if uv.dtype.is_floating_point else torch.float32
    with torch.no_grad():
        entries, pyr = _lookup_entries(uv, uv_grad if need_grad else None, (H, W), n_levels,
                                       filter, mip, wrap, max_anisotropy, lod_bias, lod,
                                       max_levels)
        ay = _axis_pyramid(H, n_levels)
        ax = _axis_pyramid(W, n_levels)
        rows, cols, vals = [], [], []
        for lv, idx, wgt, r in entries:
            P, K = idx.shape
            level = torch.zeros(P, dtype=torch.long) if lv is None else lv
            local = idx - pyr.base[level][:, None]
            wl = pyr.w_i[level][:, None]
            ti, tj = local // wl, local % wl
            for l_ in range(n_levels):
                sel = (level == l_).nonzero()[:, 0]
                if sel.numel() == 0:
                    continue
                keep = wgt[sel] != 0
                ri, ci = ti[sel][keep], tj[sel][keep]
                rr, ww = r[sel][keep], wgt[sel][keep]
                cy, wy = ay[l_]
                cx, wx = ax[l_]
                # chunk so that the expanded (taps × Sy × Sx) block stays bounded
                per = cy.shape[1] * cx.shape[1]
                step = max(1, (1 << 22) // per)
                for s0 in range(0, rr.shape[0], step):
                    sl = slice(s0, s0 + step)
                    yy, wyy = cy[ri[sl]], wy[ri[sl]]
                    xx, wxx = cx[ci[sl]], wx[ci[sl]]
                    v = ww[sl][:, None, None] * wyy[:, :, None] * wxx[:, None, :]
                    c = yy[:, :, None] * W + xx[:, None, :]
                    nz = v != 0
                    rows.append(rr[sl][:, None, None].expand_as(c)[nz])
                    cols.append(c[nz])
                    vals.append(v[nz])
        if rows:
            rows_t, cols_t, vals_t = torch.cat(rows), torch.cat(cols), torch.cat(vals)
        else:
            rows_t = cols_t = torch.zeros(0, dtype=torch.long)
            vals_t = torch.zeros(0, dtype=torch.float64)
        op = LinearOperator(rows_t.to(uv.device), cols_t.to(uv.device),
                            vals_t.to(out_dtype).to(uv.device), (S, H * W))
    return op
