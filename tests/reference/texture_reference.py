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
"""

from __future__ import annotations

import math

import torch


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
