"""Differentiable texture sampling (channels-last): wrap modes, nearest / bilinear /
bicubic filtering, mipmaps, anisotropic filtering, and the same lookups as fixed sparse
operators for the fit.

Conventions (DESIGN.md): ``uv = (0, 0)`` is the top-left corner of row 0, ``u`` right,
``v`` down; texel ``(i, j)`` has its centre at ``((j + 0.5)/W, (i + 0.5)/H)``. Uploaded
row 0 first, the same array is read identically by OpenGL at ``(s, t) = (u, v)``.

What is computed follows the OpenGL 4.5 core specification, §8.14, with the texture
``[H, W, C]`` as level 0 (``w_t = W``, ``h_t = H``):

- *Wrap modes* (table 8.20), applied to integer texel coordinates ``c``:
  ``"repeat"`` ``c mod size``; ``"mirror"`` (``GL_MIRRORED_REPEAT``)
  ``(size − 1) − mirror((c mod 2·size) − size)``; ``"clamp"`` (``GL_CLAMP_TO_EDGE``)
  ``clamp(c, 0, size − 1)``; ``"border"`` (``GL_CLAMP_TO_BORDER``) ``clamp(c, −1, size)``,
  where ``−1`` and ``size`` read the border colour.
- *Filters*: ``"nearest"`` reads texel ``(⌊v·h⌋, ⌊u·w⌋)`` (eq. 8.10); ``"linear"``
  interpolates the 2×2 texels around ``(u·w − ½, v·h − ½)`` (eq. 8.11); the cubic filters
  (not in GL) read the 4×4 texels around the same point with separable Mitchell–Netravali
  weights: ``"cubic"`` is **Catmull-Rom** (``B = 0, C = ½``: interpolating, the usual
  "bicubic" of shaders) and ``"bspline"`` the **cubic B-spline** (``B = 1, C = 0``:
  smoothing, C² continuous, all weights ≥ 0). All wrap modes apply to every tap.
- *Level of detail* (eq. 8.7–8.8): with ``uv_grad = (∂u/∂x, ∂v/∂x, ∂u/∂y, ∂v/∂y)`` in
  uv units per pixel, ``P_x = ‖(W ∂u/∂x, H ∂v/∂x)‖``, ``P_y = ‖(W ∂u/∂y, H ∂v/∂y)‖``
  (texels per pixel) and ``λ = log₂ ρ + lod_bias`` with ``ρ = max(P_x, P_y)``
  (``lod="gl"``) or ``ρ = √(|det J| / N)`` (``lod="area"``, the lecture notes'
  ``log₂ √area``; ``|det J|`` is the footprint's area in texels², ``N`` the number of
  anisotropic probes below, 1 without anisotropy).
- *Mipmaps* (§8.14.3, ``c = 0``): ``λ ≤ 0`` magnifies: level 0. ``mip="nearest"``
  (``*_MIPMAP_NEAREST``): level ``0`` for ``λ ≤ ½``, else ``⌈λ + ½⌉ − 1`` clamped to the
  last level ``q``. ``mip="linear"`` (``*_MIPMAP_LINEAR``): levels ``d₁ = min(⌊λ⌋, q)``,
  ``d₂ = min(d₁ + 1, q)`` blended ``(1 − frac λ) τ₁ + frac λ · τ₂``. ``mip="none"``
  (``GL_NEAREST`` / ``GL_LINEAR`` minification) always reads level 0.
- *Anisotropy* (``EXT_texture_filter_anisotropic``): ``N = min(⌈P_max/P_min⌉,
  max_anisotropy)`` probes ``uv + (i/(N+1) − ½) · ∂uv/∂major``, ``i = 1..N``, along the
  major axis (``x`` when ``P_x > P_y``), averaged; each probe is an ordinary lookup at
  ``λ' = log₂(P_max / N) + lod_bias``. The average replaces the single lookup whenever
  ``max_anisotropy > 1`` (``N = 1`` for isotropic footprints gives the plain lookup).

Gradients: with respect to the texture or the levels (every filter; a pyramid from
:func:`build_mips` passes them on to the base texture), to ``uv`` (linear and cubic
filters; ``"nearest"`` is piecewise constant in ``uv`` and has **zero uv gradient by
definition**), to ``uv_grad`` through ``frac λ`` and the probe positions, and to the
border colour. Level choices and probe counts are piecewise constant.

Mip levels are ``max(1, ⌊size/2⌋)`` per axis, as GL. GL leaves the reduction filter to
the implementation (§8.14.4, "a box filter is recommended"); :func:`build_mips` uses the
area-weighted box: each texel of level ``l + 1`` averages the part of level ``l`` it
covers — the 2×2 mean for even sizes, 3 taps ``(1 − j/m, 1, (j+1)/m) / (2 + 1/m)`` for
an odd size ``2m + 1``. It is linear in the base texture, which
:func:`texture_operator` uses.

Implementation: on the CPU every lookup runs in the fused kernel of
:mod:`invrender.ops.texture_kernel` (level of detail, level choice, the taps of one or two
levels, wrap and blend in one pass per sample; its backward recomputes the taps instead
of keeping them), compiled on first use; anisotropic probes are placed and averaged in
PyTorch around it. Two exceptions: a forward-only bilinear lookup of one level with
``"clamp"`` / ``"mirror"`` calls ``torch.nn.functional.grid_sample`` (its ``border`` /
``reflection`` padding are exactly those modes), and where the kernel does not build
(or on other devices) the same lookups run as PyTorch operations: bilinear ones as one
``grid_sample`` call on an atlas of all levels, each padded by one texel of its wrap
mode (the coordinates are first mapped into the base period, so that the padding
reproduces ``GL_REPEAT`` / ``GL_MIRRORED_REPEAT`` / ``CLAMP_TO_EDGE`` /
``CLAMP_TO_BORDER`` exactly; one level with ``"border"`` is grid_sample's zero padding
of the texture minus the border colour, plus the colour), the nearest and cubic filters
by explicit gathers. At an exact texel centre the bilinear interpolant has a kink; its uv
gradient there is one of the two one-sided derivatives (decided by rounding), as with
any implementation of ``floor``.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from invrender.ops import texture_kernel

FILTERS = ("nearest", "linear", "cubic", "bspline")
MIPS = ("none", "nearest", "linear")
WRAPS = ("repeat", "mirror", "clamp", "border")
LODS = ("gl", "area")
MAX_ANISOTROPY = 16

# Whether sample() may use the fused CPU kernel where it is available (tests switch it
# off to hold the PyTorch lookups to the reference too).
_USE_KERNEL = True

# Mitchell–Netravali (B, C) of the cubic filters.
CUBIC_BC = {"cubic": (0.0, 0.5), "bspline": (1.0, 0.0)}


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


def mip_sizes(size: tuple[int, int], max_levels: int | None = None) -> list[tuple[int, int]]:
    """``[(H_l, W_l)]`` of the mip chain of a ``size = (H, W)`` texture: ``max(1, ⌊·/2⌋)``
    per level down to 1×1 (``⌊log₂ max(H, W)⌋ + 1`` levels), at most ``max_levels``."""
    H, W = int(size[0]), int(size[1])
    if H < 1 or W < 1:
        raise ValueError(f"texture size must be positive, got {size}")
    if max_levels is not None and max_levels < 1:
        raise ValueError(f"max_levels must be >= 1, got {max_levels}")
    sizes = [(H, W)]
    while max(sizes[-1]) > 1 and (max_levels is None or len(sizes) < max_levels):
        h, w = sizes[-1]
        sizes.append((max(1, h // 2), max(1, w // 2)))
    return sizes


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
    """The 2×2 mean of ``[..., 2m, 2n, C]`` (strided adds; the backward spreads ``g/4``)."""

    @staticmethod
    def forward(ctx, x):
        if _USE_KERNEL:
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
        return q.reshape(*lead, 2 * m, 2 * n, c)


def _downsample(x: torch.Tensor) -> torch.Tensor:
    """One pyramid step of ``[..., H, W, C]`` (area-weighted box per axis)."""
    hdim, wdim = x.ndim - 3, x.ndim - 2
    if x.shape[hdim] % 2 == 0 and x.shape[wdim] % 2 == 0:
        return _Box2x2.apply(x)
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


def build_mips(tex: torch.Tensor, max_levels: int | None = None) -> list[torch.Tensor]:
    """The mip pyramid of ``tex``, differentiable (each level is a linear function of the
    previous one, so gradients reach ``tex`` through every level).

    Args:
        tex: ``[H, W, C]`` or ``[B, H, W, C]``, any size (non-powers of two included).
        max_levels: keep at most this many levels (``GL_TEXTURE_MAX_LEVEL + 1``).
    Returns:
        ``[level_0 = tex, level_1, ...]``, level ``l`` of shape ``[(B,) H_l, W_l, C]`` with
        ``(H_l, W_l)`` from :func:`mip_sizes` (area-weighted box, see the module docs).
    """
    if not isinstance(tex, torch.Tensor) or tex.ndim not in (3, 4):
        got = tuple(tex.shape) if isinstance(tex, torch.Tensor) else type(tex).__name__
        raise ValueError(f"tex must be [H, W, C] or [B, H, W, C], got {got}")
    sizes = mip_sizes((tex.shape[-3], tex.shape[-2]), max_levels)
    levels = [tex]
    for _ in sizes[1:]:
        levels.append(_downsample(levels[-1]))
    return levels


def max_minification(uv_grad: torch.Tensor, size: tuple[int, int]) -> float:
    """The largest ``ρ = max(P_x, P_y)`` (texels per pixel at level 0) over ``uv_grad``
    ``[..., 4]`` for a ``size = (H, W)`` texture; 0 for no samples.

    Where it is ``≤ 1`` (and ``lod_bias ≤ 0``) no lookup is minified: every mip mode reads
    level 0 only, so ``sample(tex, ..., mip="none")`` (same filter, wrap, anisotropy) gives
    the mipmapped result without building the pyramid.
    """
    if uv_grad.shape[-1] != 4:
        raise ValueError(f"uv_grad must be [..., 4], got {tuple(uv_grad.shape)}")
    if uv_grad.numel() == 0:
        return 0.0
    H, W = size
    g = uv_grad.detach().reshape(-1, 4).double()
    px2 = (g[:, 0] * W) ** 2 + (g[:, 1] * H) ** 2
    py2 = (g[:, 2] * W) ** 2 + (g[:, 3] * H) ** 2
    return float(torch.maximum(px2, py2).max().sqrt())


# --------------------------------------------------------------------------- planning


@dataclass
class _Plan:
    """Where to look: ``P`` probes (lookups before the mip blend) of ``S`` samples.

    ``probe_sample [P]`` (None: probes are the samples), ``probe_weight [P]`` (1/N),
    ``uv [P, 2]``, ``batch [P]`` (None: unbatched), and per mip lookup a level index
    ``[P]`` (None: level 0) with its blend weight ``[P]``: one lookup (weight None: 1)
    or two, ``(d, 1 − f), (min(d + 1, q), f)``. (``invrender.fit.forward`` reads these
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


def _check_options(filter: str, mip: str, wrap: str, max_anisotropy: int, lod: str) -> None:
    if filter not in FILTERS:
        raise ValueError(f"filter must be one of {FILTERS}, got {filter!r}")
    if mip not in MIPS:
        raise ValueError(f"mip must be one of {MIPS}, got {mip!r}")
    if wrap not in WRAPS:
        raise ValueError(f"wrap must be one of {WRAPS}, got {wrap!r}")
    if lod not in LODS:
        raise ValueError(f"lod must be one of {LODS}, got {lod!r}")
    if (isinstance(max_anisotropy, bool) or not isinstance(max_anisotropy, int)
            or not 1 <= max_anisotropy <= MAX_ANISOTROPY):
        raise ValueError(f"max_anisotropy must be an int in 1..{MAX_ANISOTROPY}, "
                         f"got {max_anisotropy!r}")


def _as_levels(tex_or_mips, mip: str) -> tuple[list[torch.Tensor], bool]:
    """``([B, H_l, W_l, C] levels, batched)``, checking the chain's shapes."""
    if isinstance(tex_or_mips, torch.Tensor):
        tex = tex_or_mips
        if tex.ndim not in (3, 4):
            raise ValueError(f"tex must be [H, W, C] or [B, H, W, C], got {tuple(tex.shape)}")
        levels = build_mips(tex) if mip != "none" else [tex]
    elif isinstance(tex_or_mips, Sequence) and len(tex_or_mips) > 0 and all(
            isinstance(t, torch.Tensor) for t in tex_or_mips):
        levels = list(tex_or_mips)
        if mip == "none":
            levels = levels[:1]
    else:
        raise ValueError("tex_or_mips must be a texture [H, W, C] / [B, H, W, C] or a "
                         f"non-empty list of level tensors, got {type(tex_or_mips).__name__}")
    base = levels[0]
    if base.ndim not in (3, 4):
        raise ValueError(f"tex must be [H, W, C] or [B, H, W, C], got {tuple(base.shape)}")
    batched = base.ndim == 4
    want = mip_sizes((base.shape[-3], base.shape[-2]))
    if len(levels) > len(want):
        raise ValueError(f"{len(levels)} levels for a {tuple(base.shape)} base: at most "
                         f"{len(want)}")
    for k, (lv, (h, w)) in enumerate(zip(levels, want, strict=False)):
        exp = (*base.shape[:-3], h, w, base.shape[-1])
        if tuple(lv.shape) != exp:
            shapes = [tuple(t.shape) for t in levels]
            raise ValueError(f"mip level {k} must be {exp} (max(1, size >> level)), got "
                             f"levels {shapes}")
    if not batched:
        levels = [lv[None] for lv in levels]
    return levels, batched


def sample(tex_or_mips: torch.Tensor | Sequence[torch.Tensor], uv: torch.Tensor,
           uv_grad: torch.Tensor | None = None, *, filter: str = "linear", mip: str = "none",
           wrap: str = "repeat", border: float | Sequence[float] | torch.Tensor = 0.0,
           max_anisotropy: int = 1, lod_bias: float | torch.Tensor = 0.0, lod: str = "gl"
           ) -> torch.Tensor:
    """Sample a texture (or its mip pyramid) at ``uv``, as OpenGL's ``textureGrad``.

    Args:
        tex_or_mips: a texture ``[H, W, C]`` / ``[B, H, W, C]`` (its pyramid is built with
            :func:`build_mips` when ``mip != "none"``; build it once yourself to reuse it),
            or a list of levels as :func:`build_mips` returns (your own tensors too: each
            level ``l`` must be ``max(1, H >> l) × max(1, W >> l)``; fewer levels than the
            full chain act as ``GL_TEXTURE_MAX_LEVEL``).
        uv: ``[..., 2]`` coordinates (module docs); for a batched texture ``[B, ..., 2]``.
        uv_grad: ``[..., 4]`` = ``(∂u/∂x, ∂v/∂x, ∂u/∂y, ∂v/∂y)`` in uv units per pixel,
            same leading shape as ``uv``; needed for ``mip != "none"`` or
            ``max_anisotropy > 1``, ignored otherwise.
        filter: ``"nearest"``, ``"linear"`` (bilinear), ``"cubic"`` (Catmull-Rom) or
            ``"bspline"`` (cubic B-spline); used for magnification and on each level.
        mip: ``"none"``, ``"nearest"`` or ``"linear"`` (between two levels).
        wrap: ``"repeat"``, ``"mirror"``, ``"clamp"`` (to edge) or ``"border"``.
        border: the border colour for ``wrap="border"``: a float or ``[C]``.
        max_anisotropy: 1 (isotropic) to 16 probes along the footprint's major axis.
        lod_bias: added to ``λ``; a float or a tensor broadcastable to ``uv.shape[:-1]``
            (per sample, like GLSL's ``bias`` argument). Not clamped.
        lod: ``"gl"`` (``ρ = max(P_x, P_y)``) or ``"area"`` (``ρ = √(area / N)``).
    Returns:
        ``[..., C]`` in ``tex``'s dtype. Differentiable with respect to the texture / the
        levels, ``uv`` (not for ``"nearest"``: zero by definition), ``uv_grad`` and
        ``border``.
    """
    _check_options(filter, mip, wrap, max_anisotropy, lod)
    levels, batched = _as_levels(tex_or_mips, mip)
    B, H, W, C = levels[0].shape
    if uv.shape[-1] != 2 or (batched and (uv.ndim < 2 or uv.shape[0] != B)):
        want = "[B, ..., 2]" if batched else "[..., 2]"
        raise ValueError(f"uv must be {want} for tex {tuple(levels[0].shape)}, "
                         f"got uv {tuple(uv.shape)}")
    lead = uv.shape[:-1]
    need_grad = (mip != "none" and len(levels) > 1) or max_anisotropy > 1
    _check_uv_grad(uv, uv_grad, need_grad, mip, max_anisotropy)
    dtype, dev = levels[0].dtype, levels[0].device
    S = math.prod(lead)
    uvf = uv.reshape(S, 2).to(dtype)
    g = uv_grad.reshape(S, 4).to(dtype) if need_grad else None
    border_t = _border_tensor(border, C, dtype, dev) if wrap == "border" else None
    bias = _bias_tensor(lod_bias, lead, S, dtype, dev)
    batch = None
    if batched:
        batch = torch.arange(B, device=dev).repeat_interleave(S // B)
    if S == 0:
        return levels[0].new_zeros(*lead, C)
    if _kernel_applies(levels, uvf, filter, mip, wrap):
        out = _sample_with_kernel(levels, uvf, g, batch, filter, mip, wrap, border_t,
                                  max_anisotropy, bias, lod)
        return out.reshape(*lead, C)
    plan = _plan(uvf, g, batch, (H, W), len(levels), mip, max_anisotropy, bias, lod)
    pyr = _Pyramid(levels)
    weights = [w for _, w in plan.lookups]
    if filter == "linear":
        v = _grid_lookup(pyr, plan.uv, [lv for lv, _ in plan.lookups], plan.batch, wrap,
                         border_t)  # [C, P, K]
        if len(weights) == 2:  # (1 − f) τ₁ + f τ₂
            out = torch.lerp(v[:, :, 0], v[:, :, 1], weights[1]).t()
        else:
            out = v[:, :, 0].t()
    else:
        vals = [_gather_lookup(pyr, plan.uv, lv, plan.batch, filter, wrap, border_t)
                for lv, _ in plan.lookups]
        out = vals[0] if len(vals) == 1 else torch.lerp(vals[0], vals[1], weights[1][:, None])
    if plan.probe_sample is not None:
        out = out.new_zeros(S, C).index_add(0, plan.probe_sample,
                                            out * plan.probe_weight[:, None])
    return out.reshape(*lead, C)


def _kernel_applies(levels: list[torch.Tensor], uv: torch.Tensor, filter: str, mip: str,
                    wrap: str) -> bool:
    """Whether :func:`sample` uses the fused kernel (:mod:`.texture_kernel`): on the CPU,
    where it is built, except for a forward-only bilinear lookup of one level with
    ``"clamp"`` / ``"mirror"`` (grid_sample's own padding is exactly those modes, and as
    fast; its backward is the slower one)."""
    if not _USE_KERNEL or not texture_kernel.supports(levels, uv):
        return False
    single = mip == "none" or len(levels) == 1
    if (single and filter == "linear" and wrap in ("clamp", "mirror")
            and levels[0].shape[0] == 1):
        grads = torch.is_grad_enabled() and (levels[0].requires_grad or uv.requires_grad)
        if not grads:
            return False
    return texture_kernel.available()


def _sample_with_kernel(levels: list[torch.Tensor], uv: torch.Tensor, g: torch.Tensor | None,
                        batch: torch.Tensor | None, filter: str, mip: str, wrap: str,
                        border: torch.Tensor | None, max_anisotropy: int,
                        bias: torch.Tensor | float, lod: str) -> torch.Tensor:
    """``[S, C]``: :func:`sample`'s lookups of ``uv [S, 2]`` (``g [S, 4]`` or None,
    ``batch [S]`` or None) through the fused kernel; anisotropic probes are placed here
    and averaged after it."""
    B, H, W, C = levels[0].shape
    S = uv.shape[0]
    per_item = S // B if B > 1 else 0
    single = mip == "none" or len(levels) == 1
    if g is None or (max_anisotropy == 1 and single):
        return texture_kernel.sample_kernel(levels[:1], uv, None, 0.0, None, per_item, border,
                                            filter=filter, mip="none", wrap=wrap, lod="gl")
    if max_anisotropy == 1:
        return texture_kernel.sample_kernel(levels, uv, g, bias, None, per_item, border,
                                            filter=filter, mip=mip, wrap=wrap, lod=lod)
    uv_p, batch_p, probe_sample, probe_weight, lam = _probes(
        uv, g, batch, (H, W), max_anisotropy, bias, lod)
    per_batch = 0  # probe p reads batch_p[p] (None: the one texture)
    if probe_sample is None:  # every footprint isotropic: probe p is sample p
        batch_p, per_batch = None, per_item
    out = texture_kernel.sample_kernel(
        levels if not single else levels[:1], uv_p, None if single else lam, 0.0, batch_p,
        per_batch, border, filter=filter, mip="none" if single else mip, wrap=wrap,
        lod="given")
    if probe_sample is None:
        return out
    return out.new_zeros(S, C).index_add(0, probe_sample, out * probe_weight[:, None])


def _border_tensor(border, C: int, dtype, device) -> torch.Tensor:
    b = torch.as_tensor(border, dtype=dtype, device=device)
    if b.ndim == 0:
        b = b.expand(C)
    if b.shape != (C,):
        raise ValueError(f"border must be a float or [{C}], got {tuple(b.shape)}")
    return b


def _bias_tensor(lod_bias, lead: tuple[int, ...], S: int, dtype, device
                 ) -> torch.Tensor | float:
    if not isinstance(lod_bias, torch.Tensor):
        return float(lod_bias)
    try:
        return torch.broadcast_to(lod_bias.to(dtype=dtype, device=device), lead).reshape(S)
    except RuntimeError:
        raise ValueError(f"lod_bias must broadcast to {tuple(lead)}, got "
                         f"{tuple(lod_bias.shape)}") from None


# --------------------------------------------------------------------------- operators


class _SparseApply(torch.autograd.Function):
    """``y = M @ x`` with a fixed sparse ``M`` and its precomputed transpose."""

    @staticmethod
    def forward(ctx, x, m, m_t):
        ctx.m_t = m_t
        return m @ x

    @staticmethod
    def backward(ctx, g):
        return ctx.m_t @ g.contiguous(), None, None


class LinearOperator:
    """A fixed sparse linear map ``[rows, cols]`` (CSR) applied to ``[cols, C]`` tensors,
    differentiable with respect to its input (the transpose is stored, so the backward
    is one sparse product too). Duplicate ``(row, col)`` entries are summed."""

    def __init__(self, rows: torch.Tensor, cols: torch.Tensor, values: torch.Tensor,
                 shape: tuple[int, int]):
        idx = torch.stack([rows, cols])
        self.shape = shape
        with warnings.catch_warnings():  # "sparse CSR support is in beta"
            warnings.simplefilter("ignore", UserWarning)
            self.matrix = torch.sparse_coo_tensor(
                idx, values, shape, check_invariants=False).coalesce().to_sparse_csr()
            self.matrix_t = torch.sparse_coo_tensor(
                idx.flip(0), values, shape[::-1], check_invariants=False
            ).coalesce().to_sparse_csr()

    @property
    def nnz(self) -> int:
        """Stored entries (after summing duplicates)."""
        return int(self.matrix.values().numel())

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[0] != self.shape[1]:
            raise ValueError(f"operator takes [{self.shape[1]}, C], got {tuple(x.shape)}")
        if x.dtype != self.matrix.dtype or x.device != self.matrix.device:
            self.matrix = self.matrix.to(dtype=x.dtype, device=x.device)
            self.matrix_t = self.matrix_t.to(dtype=x.dtype, device=x.device)
        return _SparseApply.apply(x.contiguous(), self.matrix, self.matrix_t)


def bilinear_operator(uv: torch.Tensor, size: tuple[int, int], wrap: str = "repeat"
                      ) -> LinearOperator:
    """Precompute bilinear lookups at fixed ``uv`` ``[N, 2]`` into a ``size = (H, W)``
    texture as a sparse ``[N, H·W]`` operator: ``op(tex.reshape(H·W, C))`` equals
    ``sample(tex, uv, filter="linear", wrap=wrap)`` (``"border"``: border colour 0). For
    fixed geometry (the fit) this replaces four gathers and their scatter-add backward by
    two sparse products."""
    if wrap not in WRAPS:
        raise ValueError(f"wrap must be one of {WRAPS}, got {wrap!r}")
    H, W = size
    dtype = uv.dtype if uv.dtype.is_floating_point else torch.float32
    uv = uv.reshape(-1, 2).double()
    x = uv[:, 0] * W - 0.5
    y = uv[:, 1] * H - 0.5
    x0f, y0f = torch.floor(x), torch.floor(y)
    fx, fy = x - x0f, y - y0f
    x0, y0 = x0f.long(), y0f.long()
    n = uv.shape[0]
    rows, cols, vals = [], [], []
    for dy in (0, 1):
        for dx in (0, 1):
            i = _wrap_index(y0 + dy, H, wrap)
            j = _wrap_index(x0 + dx, W, wrap)
            v = (fx if dx else 1 - fx) * (fy if dy else 1 - fy)
            r = torch.arange(n)
            if wrap == "border":
                keep = (i >= 0) & (i < H) & (j >= 0) & (j < W)
                i, j, v, r = i[keep], j[keep], v[keep], r[keep]
            rows.append(r)
            cols.append(i * W + j)
            vals.append(v)
    return LinearOperator(torch.cat(rows), torch.cat(cols), torch.cat(vals).to(dtype),
                          (n, H * W))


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


def _lookup_entries(uv: torch.Tensor, uv_grad: torch.Tensor | None, size: tuple[int, int],
                    n_levels: int, filter: str, mip: str, wrap: str, max_anisotropy: int,
                    lod_bias, lod: str, max_levels: int | None, table_levels: int | None = None):
    """Per mip lookup ``(level [P] or None, table index [P, K], weight [P, K] float64,
    row [P, K])`` of the lookups at fixed ``uv`` / ``uv_grad`` (float64, on the CPU) into
    the concatenated pyramid of a ``size`` texture; weights include probe and blend
    weights, zero for border taps."""
    H, W = size
    lead = uv.shape[:-1]
    S = math.prod(lead)
    uvd = uv.detach().reshape(S, 2).double().cpu()
    g = uv_grad.detach().reshape(S, 4).double().cpu() if uv_grad is not None else None
    bias = _bias_tensor(lod_bias.detach().cpu() if isinstance(lod_bias, torch.Tensor)
                        else lod_bias, lead, S, torch.float64, "cpu")
    plan = _plan(uvd, g, None, (H, W), n_levels, mip, max_anisotropy, bias, lod)
    sizes = mip_sizes((H, W), max_levels)[:table_levels or n_levels]
    pyr = _Pyramid([torch.empty(1, h, w, 1) for h, w in sizes])
    P = plan.uv.shape[0]
    prow = plan.probe_sample if plan.probe_sample is not None else torch.arange(P)
    pw = plan.probe_weight if plan.probe_weight is not None else torch.ones(
        P, dtype=torch.float64)
    out = []
    for lv, lw in plan.lookups:
        idx, weight, mask = _taps(pyr, plan.uv, lv, None, filter, wrap)
        K = idx.shape[1]
        wgt = torch.ones(P, K, dtype=torch.float64) if weight is None else weight
        wgt = wgt * pw[:, None]
        if lw is not None:
            wgt = wgt * lw[:, None]
        if mask is not None:
            wgt = wgt * mask
        out.append((lv, idx, wgt, prow[:, None].expand(P, K)))
    return out, pyr


def _check_operator_inputs(uv, uv_grad, size, filter, mip, wrap, max_anisotropy, lod,
                           max_levels):
    _check_options(filter, mip, wrap, max_anisotropy, lod)
    if uv.shape[-1] != 2:
        raise ValueError(f"uv must be [..., 2], got {tuple(uv.shape)}")
    H, W = int(size[0]), int(size[1])
    lead = uv.shape[:-1]
    n_levels = len(mip_sizes((H, W), max_levels)) if mip != "none" else 1
    need_grad = (mip != "none" and n_levels > 1) or max_anisotropy > 1
    _check_uv_grad(uv, uv_grad, need_grad, mip, max_anisotropy)
    return H, W, math.prod(lead), n_levels, need_grad


def _check_uv_grad(uv: torch.Tensor, uv_grad: torch.Tensor | None, need_grad: bool, mip: str,
                   max_anisotropy: int) -> None:
    """``uv_grad`` must be ``[..., 4]`` with ``uv``'s leading shape, and is required where
    a pyramid or anisotropy needs footprints."""
    lead = uv.shape[:-1]
    if uv_grad is not None and tuple(uv_grad.shape) != (*lead, 4):
        raise ValueError(f"uv_grad must be {(*lead, 4)} for uv {tuple(uv.shape)}, got "
                         f"{tuple(uv_grad.shape)}")
    if need_grad and uv_grad is None:
        raise ValueError(f"mip={mip!r} / max_anisotropy={max_anisotropy} need uv_grad "
                         f"[..., 4] (uv {tuple(uv.shape)})")


def mip_table(levels: Sequence[torch.Tensor]) -> torch.Tensor:
    """``[M, C]``: the texels of every level ``[H_l, W_l, C]`` (as :func:`build_mips`
    returns them), level after level, each row-major — the input of :func:`mip_operator`."""
    return torch.cat([lv.reshape(-1, lv.shape[-1]) for lv in levels], 0)


def mip_operator(uv: torch.Tensor, uv_grad: torch.Tensor | None, size: tuple[int, int], *,
                 filter: str = "linear", mip: str = "linear", wrap: str = "clamp",
                 max_anisotropy: int = 1, lod_bias: float | torch.Tensor = 0.0,
                 lod: str = "gl", max_levels: int | None = None) -> LinearOperator:
    """Lookups at fixed ``uv`` / ``uv_grad`` as a sparse map of the *pyramid*:
    ``op(mip_table(build_mips(tex, max_levels)))`` equals
    ``sample(build_mips(tex, max_levels), uv, uv_grad, ...)`` forward and backward.

    The factored alternative to :func:`texture_operator`: each row keeps only the taps of
    its probes (at most ``k² · 2 · N`` entries: ``k = 1, 2, 4`` for nearest, linear,
    cubic) and the pyramid is rebuilt from the base texture when it changes (one box
    filter per level), instead of folding the pyramid into ``O(ρ²)`` weights per row.
    Arguments as :func:`texture_operator`; returns ``[N, M]`` with ``M`` the texels of
    all ``len(mip_sizes(size, max_levels))`` levels (also for ``mip="none"``, which reads
    level 0 only). ``wrap="border"`` uses border colour 0.
    """
    H, W, S, n_levels, need_grad = _check_operator_inputs(
        uv, uv_grad, size, filter, mip, wrap, max_anisotropy, lod, max_levels)
    out_dtype = uv.dtype if uv.dtype.is_floating_point else torch.float32
    with torch.no_grad():
        entries, pyr = _lookup_entries(uv, uv_grad if need_grad else None, (H, W), n_levels,
                                       filter, mip, wrap, max_anisotropy, lod_bias, lod,
                                       max_levels, len(mip_sizes((H, W), max_levels)))
        rows, cols, vals = [], [], []
        for _, idx, wgt, r in entries:
            keep = wgt != 0
            rows.append(r[keep])
            cols.append(idx[keep])
            vals.append(wgt[keep])
        return LinearOperator(torch.cat(rows).to(uv.device), torch.cat(cols).to(uv.device),
                              torch.cat(vals).to(out_dtype).to(uv.device), (S, pyr.count))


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
    ``O(ρ²)`` for a minification ``ρ`` — :func:`mip_operator` is the factored form
    (taps over the pyramid, which is then rebuilt from the texture when it changes).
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
