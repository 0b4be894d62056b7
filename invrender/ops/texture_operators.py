"""The texture lookups of :func:`invrender.ops.texture.sample` at fixed coordinates as
fixed sparse linear operators, for the fit (whose geometry, and so whose ``uv`` /
``uv_grad``, does not change between steps): :func:`bilinear_operator` maps the texture,
:func:`mip_operator` the concatenated pyramid (:func:`mip_table`) of any filter, mip
mode, wrap mode and anisotropy. Both return a :class:`LinearOperator`: one sparse
product forward, one with the stored transpose backward, instead of the gathers and
scatter-adds of ``sample``. The weights are those of the PyTorch lookups (:mod:`.texture_torch`),
computed in the coordinates' dtype, at least float32 (:func:`bilinear_operator`'s in float64).
:func:`scatter_operator` (the fit's box filter) and :func:`upsample_operator` (its
parameter pyramid) are fixed operators of the same kind. On the CPU the products run in
the native extension (``sparse_kernel.cpp``: rows in parallel, each summed in stored
order, so the values are torch's CSR product's), elsewhere in torch.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence

import torch

from invrender.ops import texture_kernel
from invrender.ops.texture import (
    WRAPS,
    _bias_tensor,
    _check_options,
    _check_uv_grad,
    mip_sizes,
)
from invrender.ops.texture_torch import _plan, _Pyramid, _taps, _wrap_index


class _SparseApply(torch.autograd.Function):
    """``y = M @ x`` with a fixed sparse ``M`` (a :class:`LinearOperator`); the backward
    multiplies by its stored transpose."""

    @staticmethod
    def forward(ctx, x, op):
        ctx.op = op
        return _csr_product(op.matrix, x)

    @staticmethod
    def backward(ctx, g):
        return _csr_product(ctx.op.matrix_t, g.contiguous()), None


def _csr_product(matrix: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``matrix @ x`` for a CSR ``matrix`` and a contiguous dense ``[cols, C]`` ``x`` of
    its dtype: the native row-parallel product where it applies (3–4× faster than
    torch's sparse ``addmm`` on the fit's lookups), else torch's."""
    native = _native(matrix.col_indices(), matrix.values()) if x.dim() == 2 else None
    if native is None:
        return matrix @ x
    return native.csr_matmul(matrix.crow_indices(), matrix.col_indices(), matrix.values(), x)


def _stored_dtype(uv: torch.Tensor) -> torch.dtype:
    """The dtype an operator stores its weights in: ``uv``'s floating dtype, else float32."""
    return uv.dtype if uv.dtype.is_floating_point else torch.float32


def _coalesce(rows: torch.Tensor, cols: torch.Tensor, values: torch.Tensor,
              shape: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(rows, cols, values)`` with duplicate ``(row, col)`` entries summed, in row-major
    order: one sort of the linear keys (about 2.5x faster than coalescing a COO tensor)."""
    key, order = torch.sort(rows.long() * shape[1] + cols.long())
    uniq, inv = torch.unique_consecutive(key, return_inverse=True)
    vals = torch.zeros(len(uniq), dtype=values.dtype, device=values.device).index_add_(
        0, inv, values.index_select(0, order))
    return uniq // shape[1], uniq % shape[1], vals


def _native(cols: torch.Tensor, values: torch.Tensor):
    """The native extension where it handles these entries (CPU, float32 / float64
    values), else None."""
    if cols.device.type != "cpu" or values.dtype not in (torch.float32, torch.float64):
        return None
    return texture_kernel.native_module()


def _csr_sorted(rows: torch.Tensor, cols: torch.Tensor, values: torch.Tensor,
                shape: tuple[int, int]) -> torch.Tensor:
    """A CSR matrix from entries in row-major order, free of duplicates."""
    crow = torch.zeros(shape[0] + 1, dtype=torch.long, device=values.device)
    crow[1:] = torch.cumsum(torch.bincount(rows, minlength=shape[0]), 0)
    return torch.sparse_csr_tensor(crow, cols, values, shape)


class LinearOperator:
    """A fixed sparse linear map ``[rows, cols]`` (CSR) applied to ``[cols, C]`` tensors,
    differentiable with respect to its input (the transpose is built at the first
    backward and stored, so the backward is one sparse product too; an operator only
    read forward never sorts its entries by column). Duplicate ``(row, col)`` entries
    are summed.

    Args:
        rows, cols, values: ``[E]`` entries, in any order (:meth:`from_csr` takes a CSR
            matrix as it is).
        row_major: the entries are in row order already (rows nondecreasing, a row's
            entries in any order): merged row by row in the native kernel instead of
            one sort of all of them.
    """

    def __init__(self, rows: torch.Tensor, cols: torch.Tensor, values: torch.Tensor,
                 shape: tuple[int, int], row_major: bool = False):
        self.shape = shape
        native = _native(cols, values) if row_major else None
        with warnings.catch_warnings():  # "sparse CSR support is in beta"
            warnings.simplefilter("ignore", UserWarning)
            if native is not None:
                crow, cols, values = native.csr_merge_rows(
                    rows.long().contiguous(), cols.long().contiguous(), values.contiguous(),
                    shape[0])
                self.matrix = torch.sparse_csr_tensor(crow, cols, values, shape)
            else:
                self.matrix = _csr_sorted(*_coalesce(rows, cols, values, shape), shape)
        self._matrix_t: torch.Tensor | None = None

    @classmethod
    def from_csr(cls, matrix: torch.Tensor) -> LinearOperator:
        """The operator of a CSR ``matrix`` (rows in order, free of duplicates)."""
        op = cls.__new__(cls)
        op.shape, op.matrix, op._matrix_t = tuple(matrix.shape), matrix, None
        return op

    @property
    def matrix_t(self) -> torch.Tensor:
        """The transpose (CSR), built from :attr:`matrix` on first use."""
        if self._matrix_t is None:
            m = self.matrix
            crow, cols, values = m.crow_indices(), m.col_indices(), m.values()
            t_shape = (self.shape[1], self.shape[0])
            native = _native(cols, values)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                if native is not None:  # a counting sort, O(E)
                    crow_t, t_cols, t_values = native.csr_transpose(
                        crow.long().contiguous(), cols.long().contiguous(),
                        values.contiguous(), self.shape[1])
                    self._matrix_t = torch.sparse_csr_tensor(crow_t, t_cols, t_values,
                                                             t_shape)
                else:  # a stable sort by column keeps each column's rows in order
                    rows = torch.repeat_interleave(
                        torch.arange(self.shape[0], device=crow.device), crow.diff(),
                        output_size=len(cols))
                    cols_t, by_col = torch.sort(cols, stable=True)
                    self._matrix_t = _csr_sorted(cols_t, rows.index_select(0, by_col),
                                                 values.index_select(0, by_col), t_shape)
        return self._matrix_t

    def rows(self, index: torch.Tensor) -> LinearOperator:
        """The operator of the rows ``index`` ``[R]`` (long, repeats allowed), in that
        order: ``op.rows(i)(x) == op(x)[i]``."""
        m = self.matrix
        crow, col, val = m.crow_indices(), m.col_indices(), m.values()
        index = index.to(crow.device, torch.long)
        shape = (len(index), self.shape[1])
        native = _native(col, val)
        if native is not None:  # one pass, rows copied in parallel
            new_crow, cols, vals = native.csr_select_rows(
                crow.contiguous(), col.contiguous(), val.contiguous(), index.contiguous())
        else:
            counts = crow[index + 1] - crow[index]
            total = int(counts.sum())
            new_crow = torch.zeros(len(index) + 1, dtype=torch.long, device=crow.device)
            new_crow[1:] = torch.cumsum(counts, 0)
            # entry k of new row r is old entry crow[index[r]] + (k − new_crow[r])
            offset = torch.repeat_interleave(crow[index] - new_crow[:-1], counts,
                                             output_size=total)
            entry = torch.arange(total, device=crow.device) + offset
            cols, vals = col.index_select(0, entry), val.index_select(0, entry)
        with warnings.catch_warnings():  # rows stay sorted and free of duplicates
            warnings.simplefilter("ignore", UserWarning)
            return LinearOperator.from_csr(torch.sparse_csr_tensor(new_crow, cols, vals,
                                                                   shape))

    def transposed(self) -> LinearOperator:
        """The operator of the transpose (sharing this one's two matrices)."""
        op = LinearOperator.from_csr(self.matrix_t)
        op._matrix_t = self.matrix
        return op

    @property
    def nnz(self) -> int:
        """Stored entries (after summing duplicates)."""
        return int(self.matrix.values().numel())

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[0] != self.shape[1]:
            raise ValueError(f"operator takes [{self.shape[1]}, C], got {tuple(x.shape)}")
        if x.dtype != self.matrix.dtype or x.device != self.matrix.device:
            self.matrix = self.matrix.to(dtype=x.dtype, device=x.device)
            if self._matrix_t is not None:
                self._matrix_t = self._matrix_t.to(dtype=x.dtype, device=x.device)
        return _SparseApply.apply(x.contiguous(), self)


def scatter_operator(index: torch.Tensor, weight: float | torch.Tensor, size: int
                     ) -> LinearOperator:
    """The ``[size, N]`` operator that sums ``N`` rows into rows ``index`` ``[N]`` (long,
    in ``[0, size)``) with weights ``weight`` (a number or ``[N]``): ``op(x)`` equals
    ``x.new_zeros(size, C).index_add(0, index, x * weight[:, None])``, each row summed in
    the order of ``index``; the backward is the gather ``weight[:, None] * g[index]``.
    Built in O(N) (the gather's CSR, then its transpose)."""
    n = int(index.shape[0])
    dev = index.device
    if isinstance(weight, torch.Tensor):
        values = weight.reshape(n).to(torch.float32)
    else:
        values = torch.full((n,), float(weight), dtype=torch.float32, device=dev)
    if n and (int(index.min()) < 0 or int(index.max()) >= size):
        raise ValueError(f"scatter_operator: index out of [0, {size})")
    crow = torch.arange(n + 1, dtype=torch.long, device=dev)
    with warnings.catch_warnings():  # "sparse CSR support is in beta"
        warnings.simplefilter("ignore", UserWarning)
        gather = torch.sparse_csr_tensor(crow, index.long().contiguous(), values, (n, size))
    return LinearOperator.from_csr(gather).transposed()


def _upsample_axis(n_in: int, n_out: int, dtype: torch.dtype
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per output index of one axis: the two input indices and their weights of
    ``F.interpolate(mode="bilinear", align_corners=False)``, in its arithmetic for
    ``dtype``."""
    scale = torch.tensor(n_in, dtype=dtype) / n_out
    src = ((torch.arange(n_out, dtype=dtype) + 0.5) * scale - 0.5).clamp_min(0.0)
    i0 = torch.floor(src).long().clamp_max(n_in - 1)
    lam = (src - i0.to(dtype)).clamp(0.0, 1.0)
    i1 = torch.where(i0 < n_in - 1, i0 + 1, i0)
    return i0, i1, 1.0 - lam, lam


def upsample_operator(sizes: Sequence[tuple[int, int]], size: tuple[int, int],
                      dtype: torch.dtype = torch.float32) -> LinearOperator:
    """The ``[H·W, Σ h_k·w_k]`` operator that bilinearly upsamples images of ``sizes``
    to ``size = (H, W)`` and sums them: applied to the images' texels ``[h_k·w_k, C]``
    (row-major, level after level, as :func:`mip_table` concatenates them) it equals the
    sum of ``F.interpolate(level, size, mode="bilinear", align_corners=False)`` on
    ``dtype`` images (to ``dtype``'s rounding: the weights, computed in ``dtype`` as
    there, are the products of its per-axis weights)."""
    H, W = size
    cols, vals = [], []  # per tap, [H·W] each
    base = 0
    for h, w in sizes:
        y0, y1, wy0, wy1 = _upsample_axis(h, H, dtype)
        x0, x1, wx0, wx1 = _upsample_axis(w, W, dtype)
        for yi, wy in ((y0, wy0), (y1, wy1)):
            for xi, wx in ((x0, wx0), (x1, wx1)):
                cols.append((base + yi[:, None] * w + xi[None, :]).reshape(-1))
                vals.append((wy[:, None] * wx[None, :]).reshape(-1))
        base += h * w
    # the taps side by side per output texel: the entries in row order, no sort
    taps = len(cols)
    rows = torch.arange(H * W).repeat_interleave(taps)
    return LinearOperator(rows, torch.stack(cols, 1).reshape(-1),
                          torch.stack(vals, 1).reshape(-1), (H * W, base), row_major=True)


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
    dtype = _stored_dtype(uv)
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


def _lookup_entries(uv: torch.Tensor, uv_grad: torch.Tensor | None, size: tuple[int, int],
                    n_levels: int, filter: str, mip: str, wrap: str, max_anisotropy: int,
                    lod_bias, lod: str, max_levels: int | None, table_levels: int | None = None):
    """Per mip lookup ``(level [P] or None, table index [P, K], weight [P, K], row [P, K])``
    of the lookups at fixed ``uv`` / ``uv_grad`` (in ``uv``'s floating dtype, at least
    float32, on the CPU) into the concatenated pyramid of a ``size`` texture; weights
    include probe and blend weights, zero for border taps."""
    H, W = size
    lead = uv.shape[:-1]
    S = math.prod(lead)
    dt = torch.promote_types(_stored_dtype(uv), torch.float32)  # half: in float32
    uvd = uv.detach().reshape(S, 2).to("cpu", dt)
    g = uv_grad.detach().reshape(S, 4).to("cpu", dt) if uv_grad is not None else None
    bias = _bias_tensor(lod_bias.detach().cpu() if isinstance(lod_bias, torch.Tensor)
                        else lod_bias, lead, S, dt, "cpu")
    plan = _plan(uvd, g, None, (H, W), n_levels, mip, max_anisotropy, bias, lod)
    sizes = mip_sizes((H, W), max_levels)[:table_levels or n_levels]
    pyr = _Pyramid([torch.empty(1, h, w, 1) for h, w in sizes])
    P = plan.uv.shape[0]
    prow = plan.probe_sample if plan.probe_sample is not None else torch.arange(P)
    pw = plan.probe_weight if plan.probe_weight is not None else torch.ones(P, dtype=dt)
    out = []
    native = _native(plan.uv, plan.uv)
    for lv, lw in plan.lookups:
        if native is not None:  # the same taps in one loop
            none = torch.empty(0, dtype=torch.long)
            idx, wgt = native.lookup_taps(
                plan.uv.contiguous(), none if lv is None else lv.contiguous(), pyr.h_i,
                pyr.w_i, pyr.base, texture_kernel.FILTER_CODE[filter],
                texture_kernel.WRAP_CODE[wrap], pw.contiguous(),
                none.to(dt) if lw is None else lw.contiguous())
        else:
            idx, weight, mask = _taps(pyr, plan.uv, lv, None, filter, wrap)
            wgt = torch.ones(idx.shape, dtype=dt) if weight is None else weight
            wgt = wgt * pw[:, None]
            if lw is not None:
                wgt = wgt * lw[:, None]
            if mask is not None:
                wgt = wgt * mask
        out.append((lv, idx, wgt, prow[:, None].expand(P, idx.shape[1])))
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


def mip_table(levels: Sequence[torch.Tensor]) -> torch.Tensor:
    """``[M, C]``: the texels of every level ``[H_l, W_l, C]`` (as :func:`build_mips`
    returns them), level after level, each row-major — the input of :func:`mip_operator`."""
    return torch.cat([lv.reshape(-1, lv.shape[-1]) for lv in levels], 0)


def mip_operator(uv: torch.Tensor, uv_grad: torch.Tensor | None, size: tuple[int, int], *,
                 filter: str = "linear", mip: str = "linear", wrap: str = "clamp",
                 max_anisotropy: int = 1, lod_bias: float | torch.Tensor = 0.0
                 ) -> LinearOperator:
    """Lookups at fixed ``uv`` ``[..., 2]`` / ``uv_grad`` ``[..., 4]`` (``S`` samples) as a
    sparse map of the *pyramid*: ``op(mip_table(build_mips(tex)))`` equals
    ``sample(build_mips(tex), uv, uv_grad, ...)`` (flattened to ``[S, C]``, the GL level
    of detail ``lod="gl"``, every level) forward and backward, with respect to ``tex``
    through the pyramid.

    Each row keeps only the taps of its ``N`` probes (at most ``k² · 2 · N`` entries:
    ``k = 1, 2, 4`` for nearest, linear, cubic), and the pyramid is rebuilt from the base
    texture when it changes (one box filter per level); folding the box filter into the
    weights instead, for one map of the base texture, would take ``O(ρ²)`` entries per
    row at a minification ``ρ``. ``wrap="border"`` uses border colour 0 (a colour ``b``
    adds ``b · (1 − row sum)``). Weights are computed in ``uv``'s floating dtype (at least
    float32) and stored in it (float32 otherwise).

    Args:
        uv, uv_grad: as :func:`~invrender.ops.texture.sample`; ``uv_grad`` may be None
            for ``mip="none"`` with ``max_anisotropy=1``.
        size: ``(H, W)`` of the base texture.
        filter, mip, wrap, max_anisotropy, lod_bias: as ``sample``.
    Returns:
        :class:`LinearOperator` ``[S, M]``, ``M`` the texels of all ``len(mip_sizes(size))``
        levels (also for ``mip="none"``, which reads level 0 only).
    """
    lod, max_levels = "gl", None
    H, W, S, n_levels, need_grad = _check_operator_inputs(
        uv, uv_grad, size, filter, mip, wrap, max_anisotropy, lod, max_levels)
    out_dtype = _stored_dtype(uv)
    with torch.no_grad():
        entries, pyr = _lookup_entries(uv, uv_grad if need_grad else None, (H, W), n_levels,
                                       filter, mip, wrap, max_anisotropy, lod_bias, lod,
                                       max_levels, len(mip_sizes((H, W), max_levels)))
        # every lookup has the same probes, whose samples are nondecreasing: the
        # lookups' taps side by side per probe are the entries in row order
        native = _native(entries[0][1], entries[0][2])
        if native is not None:  # the non-zero taps in one pass
            row, idx, wgt = native.taps_entries(
                entries[0][3][:, 0].contiguous(), [e[1].contiguous() for e in entries],
                [e[2].contiguous() for e in entries])
        else:
            idx = torch.cat([e[1] for e in entries], 1).reshape(-1)
            wgt = torch.cat([e[2] for e in entries], 1).reshape(-1)
            taps = sum(e[1].shape[1] for e in entries)
            row = entries[0][3][:, :1].expand(-1, taps).reshape(-1)
            keep = torch.nonzero(wgt).squeeze(1)  # once for all three
            row, idx, wgt = (t.index_select(0, keep) for t in (row, idx, wgt))
        return LinearOperator(row.to(uv.device), idx.to(uv.device),
                              wgt.to(out_dtype).to(uv.device), (S, pyr.count),
                              row_major=True)

