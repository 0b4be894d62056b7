"""Relief silhouettes: the marching techniques (steep, POM, relief, relief with
self-shadow) drawn on the relief layer's top shell as well as on the base mesh.

Drawn on the base mesh alone, a marching technique covers only the base's footprint on
screen: where relief stands above the base at an open border of the mesh (a quad's far
edge at a grazing view), it is cut off along the base's outline, while truly displaced
geometry rises past it. The **shell** is the base mesh moved along its vertex normals
to the layer's top, ``z_top = s − b`` (heights in [0, 1]). A shell sample at ``uv_s``,
``p_s`` lies on the same eye ray as the point where that ray crosses the base plane,

    ``uv₀ = uv_s − slope · z_top``,   ``p₀ = p_s − v · z_top / max(V.z, MIN_COS)``

(``slope``, ``V`` as in :mod:`invrender.mapping.relief`), so it marches the same relief
as a base sample there would. It is kept where the march meets the relief inside the
uv layout (``uv`` in [0, 1]² on a texel the mesh covers, :func:`chart_mask`) and
dropped where the ray leaves it (it passes beside the mesh). A kept shell sample is
nearer the eye than the base, so the base is drawn only where no shell sample is kept:
the viewer draws the shell, then the base with the depth test; the PyTorch twin merges
the two G-buffers per sub-pixel sample (:func:`invrender.render.image.render`).

The construction treats the layer as flat, so ``ReliefSettings.silhouettes = "auto"``
draws silhouettes on planar meshes whose uv lie in [0, 1] (no tiling) only; on a curved
mesh a flat layer would place relief beside the surface's outline where there is none.
"""

from __future__ import annotations

import torch

from invrender.mapping.metric import texel_metric
from invrender.mapping.relief import MIN_COS
from invrender.scene.mesh import Mesh

__all__ = ["SILHOUETTE_MODES", "draws_silhouettes", "shell_offset", "chart_mask",
           "inside_chart", "shell_to_base"]

SILHOUETTE_MODES = ("auto", "on", "off")

_PLANAR_COS = 0.9998  # vertex normals within about 1.1 degrees of one another


def is_planar(mesh: Mesh) -> bool:
    """Whether every vertex normal is (within about 1°) the same and every vertex lies
    on one plane (to 1e-5 of the mesh's extent)."""
    n = torch.nn.functional.normalize(mesh.normals.double(), dim=-1)
    if len(n) == 0:
        return False
    mean = torch.nn.functional.normalize(n.mean(0), dim=0)
    if not bool(((n @ mean) >= _PLANAR_COS).all()):
        return False
    p = mesh.positions.double()
    extent = float((p.amax(0) - p.amin(0)).norm())
    offsets = (p - p.mean(0)) @ mean
    return bool(offsets.abs().max() <= 1e-5 * max(extent, 1e-12))


def draws_silhouettes(mode: str, mesh: Mesh) -> bool:
    """Whether the marching techniques draw the shell (``ReliefSettings.silhouettes``):
    ``"on"``, or ``"auto"`` on a planar mesh whose uv lie in [0, 1]."""
    if mode not in SILHOUETTE_MODES:
        raise ValueError(f"silhouettes must be one of {SILHOUETTE_MODES}, got {mode!r}")
    if mode != "auto":
        return mode == "on"
    uv = mesh.uvs.double()
    return bool(len(uv)) and bool(((uv >= 0) & (uv <= 1)).all()) and is_planar(mesh)


def shell_offset(height_scale: float, bias: float) -> float:
    """How far the shell lies above the base along the normal: the layer's top
    ``s − b`` (no shell where it is ``<= 0``: the relief never rises above the base)."""
    return float(height_scale) - float(bias)


def chart_mask(mesh: Mesh, size: tuple[int, int]) -> torch.Tensor:
    """``[H, W]`` bool: the texels whose centres the mesh's uv layout covers."""
    return texel_metric(mesh, size).covered.clone()


def inside_chart(uv: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``[N]`` bool: ``uv [N, 2]`` in [0, 1]² on a covered texel of ``mask [H, W]``
    (nearest texel; the viewer's ``in_chart``)."""
    h, w = mask.shape
    inside = ((uv >= 0) & (uv <= 1)).all(-1)
    col = (uv[:, 0] * w).floor().clamp(0, w - 1).long()
    row = (uv[:, 1] * h).floor().clamp(0, h - 1).long()
    return inside & mask.to(uv.device)[row, col]


def shell_to_base(uv: torch.Tensor, position: torch.Tensor, view_dir: torch.Tensor,
                  slope: torch.Tensor, view_z: torch.Tensor, offset: float
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(uv₀ [N, 2], p₀ [N, 3])``: where the eye ray of shell samples at ``uv``,
    ``position`` (``offset`` above the base) crosses the base plane."""
    uv0 = uv - slope * offset
    p0 = position - view_dir * (offset / view_z.clamp_min(MIN_COS))[:, None]
    return uv0, p0
