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
an odd size ``2m + 1``. It is linear in the base texture, so a fixed sparse map of the
pyramid (:func:`mip_operator`) composed with it is a linear map of the texture.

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
by explicit gathers (:mod:`invrender.ops.texture_torch`). At an exact texel centre the
bilinear interpolant has a kink; its uv gradient there is one of the two one-sided
derivatives (decided by rounding), as with any implementation of ``floor``.

The fixed sparse operators of the fit (:class:`LinearOperator`, :func:`bilinear_operator`,
:func:`mip_operator`, :func:`mip_table`) live in :mod:`invrender.ops.texture_operators`
and are re-exported here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import torch

from invrender.ops import texture_kernel
from invrender.ops.texture_torch import _downsample, _probes, _sample_torch

if TYPE_CHECKING:  # re-exported lazily (module __getattr__ below)
    from invrender.ops.texture_operators import (
        LinearOperator,
        bilinear_operator,
        mip_operator,
        mip_table,
        scatter_operator,
        upsample_operator,
    )

__all__ = ["FILTERS", "MIPS", "WRAPS", "LODS", "MAX_ANISOTROPY", "CUBIC_BC", "sample",
           "build_mips", "max_minification", "mip_sizes", "LinearOperator",
           "bilinear_operator", "mip_operator", "mip_table", "scatter_operator",
           "upsample_operator"]

FILTERS = ("nearest", "linear", "cubic", "bspline")
MIPS = ("none", "nearest", "linear")
WRAPS = ("repeat", "mirror", "clamp", "border")
LODS = ("gl", "area")
MAX_ANISOTROPY = 16

# Whether sample() and build_mips() may use the fused CPU kernel where it is available
# (tests switch it off to hold the PyTorch lookups to the reference too).
_USE_KERNEL = True

# Mitchell–Netravali (B, C) of the cubic filters.
CUBIC_BC = {"cubic": (0.0, 0.5), "bspline": (1.0, 0.0)}


# --------------------------------------------------------------------------- pyramid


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
        levels.append(_downsample(levels[-1], _USE_KERNEL))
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
    else:
        out = _sample_torch(levels, uvf, g, batch, filter, mip, wrap, border_t,
                           max_anisotropy, bias, lod)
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
        return texture_kernel._sample_kernel(levels[:1], uv, None, 0.0, None, per_item, border,
                                            filter=filter, mip="none", wrap=wrap, lod="gl")
    if max_anisotropy == 1:
        return texture_kernel._sample_kernel(levels, uv, g, bias, None, per_item, border,
                                            filter=filter, mip=mip, wrap=wrap, lod=lod)
    uv_p, batch_p, probe_sample, probe_weight, lam = _probes(
        uv, g, batch, (H, W), max_anisotropy, bias, lod)
    per_batch = 0  # probe p reads batch_p[p] (None: the one texture)
    if probe_sample is None:  # every footprint isotropic: probe p is sample p
        batch_p, per_batch = None, per_item
    out = texture_kernel._sample_kernel(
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


# --------------------------------------------------------------------------- operators

# The fit's fixed sparse operators build on this module's options and mip_sizes, so
# their module imports this one; they are re-exported here on first access.
_OPERATORS = frozenset({"LinearOperator", "bilinear_operator", "mip_operator", "mip_table",
                        "scatter_operator", "upsample_operator"})


def __getattr__(name: str) -> Any:
    """``LinearOperator``, ``bilinear_operator``, ``mip_operator``, ``mip_table``,
    ``scatter_operator`` and ``upsample_operator`` from
    :mod:`invrender.ops.texture_operators` (PEP 562)."""
    if name in _OPERATORS:
        from invrender.ops import texture_operators

        return getattr(texture_operators, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | _OPERATORS)
