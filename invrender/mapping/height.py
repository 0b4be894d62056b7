"""Height map → slopes and tangent-space normals, with each texel's own surface metric.

The surface displaced by ``height_scale · h`` along its normal has, over a locally flat
base, the normal ``normalize(−s·∂h/∂T, −s·∂h/∂B, 1)`` in the tangent frame ``(T, B, N)``,
where ``∂h/∂T, ∂h/∂B`` are the slopes of ``h`` along the surface. With the texel's metric
``P`` (:class:`~invrender.mapping.metric.SurfaceMetric`) those are
``Pᵀ (∂h/∂u, ∂h/∂v)`` and the uv derivatives are central differences at the texel
centres: ``∂h/∂u ≈ W (h[i, j+1] − h[i, j−1]) / 2``, ``∂h/∂v ≈ H (h[i+1, j] − h[i−1, j]) / 2``.
Where a neighbour is missing (the map's border with ``wrap="clamp"``) or belongs to
another chart, the one-sided difference is used (zero when both are). For an affine
axis-aligned layout (:func:`~invrender.mapping.metric.affine_metric`) this is the
classic rule ``dX = s (h[i, j+1] − h[i, j−1]) / (2Δx)`` with ``Δx = |∂p/∂u| / W``.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from invrender.mapping.metric import SurfaceMetric

__all__ = ["uv_derivatives", "height_slopes", "normal_from_height", "normal_rule"]

WRAPS = ("clamp", "repeat")


def _neighbours(x: torch.Tensor, dim: int, wrap: str) -> tuple[torch.Tensor, torch.Tensor]:
    """``(previous, next)`` along ``dim`` (``wrap="clamp"`` repeats the edge, and the
    caller masks those out as missing)."""
    if wrap == "repeat":
        return torch.roll(x, 1, dim), torch.roll(x, -1, dim)
    n = x.shape[dim]
    first, last = x.narrow(dim, 0, 1), x.narrow(dim, n - 1, 1)
    prev = torch.cat([first, x.narrow(dim, 0, n - 1)], dim)
    nxt = torch.cat([x.narrow(dim, 1, n - 1), last], dim)
    return prev, nxt


def _edge_mask(n: int, dim: int, ndim: int, device) -> tuple[torch.Tensor, torch.Tensor]:
    """Bool masks of the positions that have a previous / next sample (clamp wrap)."""
    idx = torch.arange(n, device=device)
    shape = [1] * ndim
    shape[dim] = n
    return (idx > 0).view(shape), (idx < n - 1).view(shape)


def uv_derivatives(height: torch.Tensor, chart: torch.Tensor | None = None,
                   wrap: str = "clamp") -> tuple[torch.Tensor, torch.Tensor]:
    """``(∂h/∂u, ∂h/∂v)`` ``[H, W]`` of a height map ``[H, W]`` in uv units (central
    differences, one-sided at chart borders and, with ``"clamp"``, at the map's border).

    Args:
        chart: ``[H, W]`` int chart ids (None: one chart).
        wrap: ``"clamp"`` or ``"repeat"`` (the map's left/right and top/bottom edges are
            neighbours).
    """
    if wrap not in WRAPS:
        raise ValueError(f"wrap must be one of {WRAPS}, got {wrap!r}")
    rows, cols = height.shape
    out = []
    for dim, n in ((1, cols), (0, rows)):
        prev, nxt = _neighbours(height, dim, wrap)
        has_prev = torch.ones_like(height, dtype=torch.bool)
        has_next = torch.ones_like(height, dtype=torch.bool)
        if wrap == "clamp":
            p_ok, n_ok = _edge_mask(n, dim, 2, height.device)
            has_prev, has_next = has_prev & p_ok, has_next & n_ok
        if chart is not None:
            c_prev, c_next = _neighbours(chart, dim, wrap)
            has_prev = has_prev & (c_prev == chart)
            has_next = has_next & (c_next == chart)
        hp = has_prev.to(height.dtype)
        hn = has_next.to(height.dtype)
        span = hp + hn  # 2 central, 1 one-sided, 0 isolated
        diff = hn * (nxt - height) + hp * (height - prev)
        out.append(diff * n / span.clamp_min(1.0))
    return out[0], out[1]


def height_slopes(height: torch.Tensor, height_scale: float, metric: SurfaceMetric,
                  wrap: str = "clamp") -> tuple[torch.Tensor, torch.Tensor]:
    """World-space slopes ``(dX, dY)`` ``[H, W]`` of the displaced surface along ``T`` and
    ``B`` (``B`` toward decreasing ``v``, the normal map's ``+Y``).

    Args:
        height: ``[H, W, 1]`` or ``[H, W]`` in height-map units.
        height_scale: world units of ``height = 1``.
        metric: the uv layout's metric at the map's resolution.
        wrap: see :func:`uv_derivatives`.
    """
    h = height[..., 0] if height.ndim == 3 else height
    if h.ndim != 2:
        raise ValueError(f"height must be [H, W, 1] or [H, W], got {tuple(height.shape)}")
    if metric.size != tuple(h.shape):
        raise ValueError(f"metric is {metric.size} but height is {tuple(h.shape)}; build the "
                         "metric at the map's resolution (texel_metric(mesh, size))")
    h_u, h_v = uv_derivatives(h, metric.chart, wrap)
    p = metric.uv_per_world.to(h.dtype)
    d_x = height_scale * (p[..., 0, 0] * h_u + p[..., 1, 0] * h_v)
    d_y = height_scale * (p[..., 0, 1] * h_u + p[..., 1, 1] * h_v)
    return d_x, d_y


def normal_from_height(height: torch.Tensor, height_scale: float, metric: SurfaceMetric,
                       wrap: str = "clamp") -> torch.Tensor:
    """Tangent-space unit normals ``[H, W, 3]`` of the surface displaced by ``height``:
    ``normalize(−dX, −dY, 1)`` with the slopes of :func:`height_slopes`."""
    d_x, d_y = height_slopes(height, height_scale, metric, wrap)
    n = torch.stack([-d_x, -d_y, torch.ones_like(d_x)], dim=-1)
    return n / n.norm(dim=-1, keepdim=True)


def normal_rule(height_scale: float, metric: SurfaceMetric, wrap: str = "clamp"
                ) -> Callable[[torch.Tensor], torch.Tensor]:
    """``height [H, W, 1] -> normals [H, W, 3]`` of a mesh's layout (what scene
    generators such as :func:`invrender.data.procedural.procedural_maps` take)."""
    return lambda height: normal_from_height(height, height_scale, metric, wrap)
