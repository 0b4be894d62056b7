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
  where ``a mod b = a − b·⌊a/b⌋``.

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
