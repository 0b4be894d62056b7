"""Differentiable texture sampling (channels-last).

Conventions (DESIGN.md): ``uv = (0, 0)`` is the top-left corner of row 0, ``u``
right, ``v`` down; texel ``(i, j)`` has its centre at ``((j + 0.5)/W, (i + 0.5)/H)``.
Filtering and wrap modes follow OpenGL 4.5 (§8.14): ``GL_NEAREST``/``GL_LINEAR``
with ``GL_REPEAT``, ``GL_MIRRORED_REPEAT``, ``GL_CLAMP_TO_EDGE``.
"""

from __future__ import annotations

import warnings

import torch

FILTERS = ("nearest", "linear")
WRAPS = ("repeat", "mirror", "clamp")


def _wrap_index(i: torch.Tensor, size: int, wrap: str) -> torch.Tensor:
    if wrap == "repeat":
        return torch.remainder(i, size)
    if wrap == "clamp":
        return i.clamp(0, size - 1)
    # mirror: period 2·size, reflected second half (GL_MIRRORED_REPEAT)
    m = torch.remainder(i, 2 * size)
    return torch.where(m < size, m, 2 * size - 1 - m)


def sample(tex: torch.Tensor, uv: torch.Tensor, *, filter: str = "linear",
           wrap: str = "repeat") -> torch.Tensor:
    """Sample ``tex`` at ``uv``.

    Args:
        tex: ``[H, W, C]`` texture.
        uv: ``[..., 2]`` coordinates (see module docstring).
        filter: ``"nearest"`` or ``"linear"`` (bilinear).
        wrap: ``"repeat"``, ``"mirror"`` or ``"clamp"`` (clamp to edge).
    Returns:
        ``[..., C]``. Differentiable with respect to ``tex`` (both filters) and to
        ``uv`` (``"linear"``; ``"nearest"`` has zero uv gradient by definition).
    """
    if tex.ndim != 3:
        raise ValueError(f"tex must be [H, W, C], got {tuple(tex.shape)}")
    if uv.shape[-1] != 2:
        raise ValueError(f"uv must be [..., 2], got {tuple(uv.shape)}")
    if filter not in FILTERS:
        raise ValueError(f"filter must be one of {FILTERS}, got {filter!r}")
    if wrap not in WRAPS:
        raise ValueError(f"wrap must be one of {WRAPS}, got {wrap!r}")
    H, W, C = tex.shape
    lead = uv.shape[:-1]
    uv = uv.reshape(-1, 2).to(tex.dtype)
    flat = tex.reshape(H * W, C)
    x = uv[:, 0] * W
    y = uv[:, 1] * H
    if filter == "nearest":
        j = _wrap_index(torch.floor(x).long(), W, wrap)
        i = _wrap_index(torch.floor(y).long(), H, wrap)
        return flat[i * W + j].reshape(*lead, C)
    x = x - 0.5
    y = y - 0.5
    x0f = torch.floor(x)
    y0f = torch.floor(y)
    fx = (x - x0f)[:, None]
    fy = (y - y0f)[:, None]
    x0 = x0f.long()
    y0 = y0f.long()
    j0, j1 = _wrap_index(x0, W, wrap), _wrap_index(x0 + 1, W, wrap)
    i0, i1 = _wrap_index(y0, H, wrap), _wrap_index(y0 + 1, H, wrap)
    t00 = flat[i0 * W + j0]
    t01 = flat[i0 * W + j1]
    t10 = flat[i1 * W + j0]
    t11 = flat[i1 * W + j1]
    top = t00 + (t01 - t00) * fx
    bottom = t10 + (t11 - t10) * fx
    return (top + (bottom - top) * fy).reshape(*lead, C)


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
    is one sparse product too)."""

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
    ``sample(tex, uv, filter="linear", wrap=wrap)``. For fixed geometry (the fit) this
    replaces four gathers and their scatter-add backward by two sparse products."""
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
            rows.append(torch.arange(n))
            cols.append(i * W + j)
            vals.append((fx if dx else 1 - fx) * (fy if dy else 1 - fy))
    return LinearOperator(torch.cat(rows), torch.cat(cols), torch.cat(vals).to(dtype),
                          (n, H * W))
