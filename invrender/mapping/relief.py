"""Height-field ray marching in tangent space: steep parallax, parallax occlusion
mapping, relief mapping and the relief's self-shadowing, as differentiable PyTorch.

The relief is the height field ``H(uv) = s · h(uv) − b`` above the base surface (``s``
the height scale, ``b`` the lecture notes' bias; with ``b = 0`` the base mesh is the
``h = 0`` surface, as :func:`invrender.mapping.displace.displace` builds it), so it
lies in the layer ``z ∈ [−b, s − b]``. The eye ray that reached the base surface at
``uv₀`` passed, at height ``z``, over ``uv(z) = uv₀ + P · (V.xy / V.z) · z``, with ``V``
the unit view vector in tangent space and ``P`` the fragment's surface metric (a
surface step along ``T, B`` → a uv step, :func:`~invrender.mapping.metric.vertex_uv_metric`).
``V.z`` is clamped to :data:`MIN_COS` (the ray's uv travel stays bounded at grazing
views). The march starts at the layer's top, ``z₀ = s − b``, and steps down in ``n``
equal layers, ``n = round(mix(max_layers, min_layers, V.z))`` (more layers at grazing
views), to the first ``z_i ≤ H(uv(z_i))``:

- **steep parallax** (Kaneko et al. 2001; McGuire & McGuire 2005): ``uv(z_i)``;
- **parallax occlusion mapping** (Tatarchuk 2006): the ray's intersection with the
  line through the last two layers' samples, ``z* = z_{i−1} + w (z_i − z_{i−1})``,
  ``w = d_{i−1} / (d_{i−1} − d_i)``, ``d = z − H``;
- **relief mapping** (Policarpo, Oliveira & Comba 2005): the linear search, then
  ``refine_steps`` halvings of the bracket (binary search), then the same secant step.

The search itself is discrete (run without gradients); the final secant step reads
the two bracketing heights with gradients, so POM and relief are differentiable with
respect to the height map (the hit moves with ``H``), as with respect to the other maps
read at the hit. Steep parallax's hit is a layer, so the height gets no gradient there.

**Self-shadowing** (Policarpo et al. 2005; Tatarchuk 2006's soft variant): from the hit
``(uv*, z*)`` toward the tangent-space light direction ``L``, ``shadow_layers`` samples
``z_j = z* + (j / m)(s − b − z*)`` at ``uv* + P (L.xy / L.z)(z_j − z*)``; the light is
dimmed by how far the relief rises above the ray relative to the distance travelled,
``vis = clamp(1 − k · max_j (H_j − z_j) / t_j, 0, 1)``, ``t_j = (z_j − z*) / L.z``,
``k`` = ``shadow_sharpness`` (large: hard shadows).

The viewer's GLSL (``shaders/technique_*.glsl``) runs the same arithmetic, and the tests
hold the two to the same pictures. Heights are read bilinearly at level 0 in the
march (GLSL ``textureLod(·, 0)``: a loop has no screen-space derivatives).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from invrender.mapping.frame import SurfaceFrame, to_tangent
from invrender.shading.settings import ReliefSettings

__all__ = ["MIN_COS", "HeightRay", "height_ray", "layer_counts", "march", "relief_visibility"]

MIN_COS = 0.05
"""Smallest ``V.z`` (and ``L.z``) the marches divide by."""

Lookup = Callable[[torch.Tensor], torch.Tensor]


class HeightRay:
    """The eye ray of ``N`` samples through the relief layer.

    Attributes:
        uv0: ``[N, 2]`` uv where the ray meets the base surface; slope: ``[N, 2]`` uv
            change per unit of height (``P · V.xy / V.z``); view_z: ``[N]`` ``V.z``.
        top, bottom: the layer's heights ``s − b`` and ``−b`` (world units).
    """

    def __init__(self, uv0: torch.Tensor, slope: torch.Tensor, view_z: torch.Tensor,
                 height_map: Lookup, height_scale: float, bias: float,
                 span: tuple[float, float] = (0.0, 1.0)) -> None:
        self.uv0, self.slope, self.view_z = uv0, slope, view_z
        self.height_map = height_map
        self.scale, self.bias = float(height_scale), float(bias)
        self.top = self.scale * float(span[1]) - self.bias
        self.bottom = self.scale * float(span[0]) - self.bias

    def rows(self, index: torch.Tensor) -> HeightRay:
        """The rays of the samples ``index`` ``[M]``."""
        ray = HeightRay(self.uv0[index], self.slope[index], self.view_z[index],
                        self.height_map, self.scale, self.bias)
        ray.top, ray.bottom = self.top, self.bottom
        return ray

    def uv(self, z: torch.Tensor) -> torch.Tensor:
        """``[N, ..., 2]`` uv of the ray at heights ``z [N, ...]``."""
        shape = (len(self.uv0),) + (1,) * (z.ndim - 1) + (2,)
        return self.uv0.view(shape) + self.slope.view(shape) * z[..., None]

    def position(self, base: torch.Tensor, view_dir: torch.Tensor, z: torch.Tensor
                 ) -> torch.Tensor:
        """``[N, 3]`` world point of the eye ray at height ``z [N]`` above the base point
        ``base [N, 3]``: ``base + view_dir · z / V.z`` (where the hit is lit from)."""
        return base + view_dir * (z / self.view_z.clamp_min(MIN_COS))[:, None]

    def heights(self, uv: torch.Tensor) -> torch.Tensor:
        """``H = s·h − b`` ``[...]`` at ``uv [..., 2]``."""
        h = self.height_map(uv.reshape(-1, 2))[..., 0]
        return (self.scale * h - self.bias).view(uv.shape[:-1])


def height_ray(frame: SurfaceFrame, view_dir: torch.Tensor, uv: torch.Tensor,
               uv_per_world: torch.Tensor, height_map: Lookup, height_scale: float,
               bias: float = 0.0, span: tuple[float, float] = (0.0, 1.0)) -> HeightRay:
    """The :class:`HeightRay` of samples at ``uv [N, 2]`` seen along ``view_dir [N, 3]``
    (unit, toward the eye) with the surface metric ``uv_per_world [N, 2, 2]``; ``span``:
    the range of ``h`` (the layer is ``[s·lo − b, s·hi − b]``)."""
    v = to_tangent(frame, view_dir)
    vz = v[..., 2].clamp_min(MIN_COS)
    slope = (uv_per_world @ (v[..., :2] / vz[..., None])[..., None])[..., 0]
    return HeightRay(uv, slope, v[..., 2], height_map, height_scale, bias, span)


def layer_counts(view_z: torch.Tensor, settings: ReliefSettings) -> torch.Tensor:
    """``[N]`` layers of the linear search, ``round(mix(max, min, clamp(V.z, 0, 1)))``."""
    lo, hi = float(settings.min_layers), float(settings.max_layers)
    return torch.floor(hi + (lo - hi) * view_z.clamp(0.0, 1.0) + 0.5).clamp_min(1.0)


def _linear_search(ray: HeightRay, settings: ReliefSettings
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(z_above, z_below)`` ``[N]``: the last layer above the relief and the first
    on or below it (both ``top`` where the top layer already touches it)."""
    n = layer_counts(ray.view_z, settings)
    steps = torch.arange(settings.max_layers + 1, dtype=ray.uv0.dtype, device=ray.uv0.device)
    depth = ray.top - ray.bottom
    z = ray.top - depth * steps[None, :] / n[:, None]
    below = (z <= ray.heights(ray.uv(z))) | (steps[None, :] >= n[:, None])
    first = below.to(torch.int64).argmax(-1)
    z_below = z.gather(1, first[:, None])[:, 0]
    z_above = z.gather(1, (first - 1).clamp_min(0)[:, None])[:, 0]
    return z_above, z_below


def _binary_search(ray: HeightRay, z_above: torch.Tensor, z_below: torch.Tensor,
                   steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    for _ in range(steps):
        mid = 0.5 * (z_above + z_below)
        hit = mid <= ray.heights(ray.uv(mid))
        z_below = torch.where(hit, mid, z_below)
        z_above = torch.where(hit, z_above, mid)
    return z_above, z_below


def _secant(ray: HeightRay, z_above: torch.Tensor, z_below: torch.Tensor) -> torch.Tensor:
    """``[N]`` the height where the ray crosses the line through the bracket's two
    relief samples (read with gradients)."""
    d_above = z_above - ray.heights(ray.uv(z_above))
    d_below = z_below - ray.heights(ray.uv(z_below))
    denom = d_above - d_below
    ok = denom > 1e-12
    w = torch.where(ok, d_above / torch.where(ok, denom, torch.ones_like(denom)),
                    torch.zeros_like(denom)).clamp(0.0, 1.0)
    return z_above + w * (z_below - z_above)


MARCHES = ("steep", "pom", "relief")


def march(ray: HeightRay, settings: ReliefSettings, kind: str) -> tuple[torch.Tensor,
                                                                       torch.Tensor]:
    """``(uv [N, 2], z [N])``: where the eye ray meets the relief, by ``kind`` =
    ``"steep"``, ``"pom"`` or ``"relief"`` (module docstring)."""
    if kind not in MARCHES:
        raise ValueError(f"kind must be one of {MARCHES}, got {kind!r}")
    with torch.no_grad():
        z_above, z_below = _linear_search(ray, settings)
        if kind == "relief":
            z_above, z_below = _binary_search(ray, z_above, z_below, settings.refine_steps)
    z = z_below if kind == "steep" else _secant(ray, z_above, z_below)
    return ray.uv(z), z


def relief_visibility(ray: HeightRay, uv: torch.Tensor, z: torch.Tensor, frame: SurfaceFrame,
                      uv_per_world: torch.Tensor, light_dir: torch.Tensor,
                      settings: ReliefSettings) -> torch.Tensor:
    """``[N, K, 1]`` soft self-shadowing of the relief at the hit ``(uv [N, 2], z [N])``
    toward ``K`` unit light directions ``light_dir [N, K, 3]`` (1 where the light is
    below the base surface's horizon: the horizon rule dims those already)."""
    tangent_frame = SurfaceFrame(frame.normal[:, None], frame.tangent[:, None],
                                 frame.bitangent[:, None])
    lt = to_tangent(tangent_frame, light_dir)  # [N, K, 3]
    lz = lt[..., 2].clamp_min(MIN_COS)
    slope = (uv_per_world[:, None] @ (lt[..., :2] / lz[..., None])[..., None])[..., 0]
    m = settings.shadow_layers
    frac = torch.arange(1, m + 1, dtype=uv.dtype, device=uv.device) / m
    rise = (ray.top - z)[:, None, None] * frac  # [N, 1, m]: z_j − z*
    uv_j = uv[:, None, None] + slope[:, :, None] * rise[..., None]  # [N, K, m, 2]
    z_j = z[:, None, None] + rise
    excess = ray.heights(uv_j) - z_j
    travel = rise / lz[..., None]
    ratio = excess / travel.clamp_min(1e-12)
    occluded = ratio.amax(-1) if m else torch.zeros_like(lz)
    vis = (1.0 - settings.shadow_sharpness * occluded).clamp(0.0, 1.0)
    vis = torch.where((lt[..., 2] > 0) & (rise[..., -1] > 0), vis, torch.ones_like(vis))
    return vis[..., None]
