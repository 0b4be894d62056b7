"""Lobe outliers: texels whose lobe sits far from their neighbourhood's, moved back to it
before each re-search of the lobe.

Gradient descent and the per-texel search can leave a patch of texels in a joint wrong
basin of lobe, diffuse colour and normal: a broad lobe with a darker diffuse colour
where the truth is a narrow lobe, and normals bent so that a narrow lobe would put its
highlight where the images have none (``quad_flash``: 618 of 16384 texels at roughness
≈ 1 where the truth is ≈ 0.1, their normals 11.6° off against 1.1° elsewhere; at their
normals the true lobe costs 5–10 times what no lobe costs, so neither the search nor a
gradient step leaves the basin). Such patches are small against the smooth lobe
around them. Before each re-search (:mod:`invrender.fit.lobe_hold`) every trusted texel
whose lobe lies more than :data:`OUTLIER_SPREAD` of its range (in the search's
candidate spacing, :func:`~invrender.fit.lobe_search.candidate_position`) from the median of its
``(2r + 1)²`` neighbourhood (:data:`OUTLIER_RADIUS`) takes that median lobe and the
neighbourhood's median diffuse colour; the height is left as it is. The re-search made
right after keeps the texel there unless its pixels show a lobe that fits clearly
better (its margin and its test against no lobe at all), and the fit's steps then bend
the normals to the lobe's highlights (``quad_flash``, fixed 1000 steps, well-observed
albedo / roughness / normals: seed 0, against the search's test against no lobe alone,
0.033 / 0.151 / 1.46° → 0.020 / 0.074 / 1.22°; seed 1, against neither, 0.031 / 0.123 /
1.65° → 0.022 / 0.086 / 1.28°). Resetting the height there as well (to a fill from the
surrounding texels) did worse (0.027 / 0.099 / 1.51°).

A wrong basin need not be that far off: ``sphere_flash`` kept patches of roughness
below 0.6 where the truth is above 0.75, about 0.25 of the range off in the search's
spacing. A spread of 0.15 (0.35 before) resets them too (570–980 of 16384 texels per
re-search there, against 60–150); the re-search gives back the texels whose own pixels
fit better at a lobe of their own, so only the basins move (README, "Lobe outliers").
"""

from __future__ import annotations

import torch

from invrender.fit.lobe_search import candidate_position, candidate_value
from invrender.shading.models import ModelSpec

__all__ = ["lobe_outliers", "median_filter", "OUTLIER_RADIUS", "OUTLIER_SPREAD"]

#: The neighbourhood of a texel is the ``(2r + 1)²`` texels around it.
OUTLIER_RADIUS = 7

#: A texel is an outlier where its lobe lies more than this fraction of the lobe's range
#: (in the search's spacing) from its neighbourhood's median: 1.65 candidate spacings
#: (1/11 each), so a patch one candidate off, the search's own rounding, stays.
OUTLIER_SPREAD = 0.15

#: Rows of the map filtered at a time (bounds the median filter's memory).
_ROWS = 64


def median_filter(x: torch.Tensor, radius: int) -> torch.Tensor:
    """``[H, W]`` the median of each texel's ``(2·radius + 1)²`` neighbourhood of ``x
    [H, W]`` (edges replicated; the lower median of an even count does not arise)."""
    if radius <= 0:
        return x.clone()
    h, w = x.shape
    k = 2 * radius + 1
    padded = torch.nn.functional.pad(x[None, None], (radius,) * 4, mode="replicate")[0, 0]
    out = torch.empty_like(x)
    for r0 in range(0, h, _ROWS):
        r1 = min(h, r0 + _ROWS)
        rows = padded[r0:r1 + 2 * radius]
        patches = rows.unfold(0, k, 1).unfold(1, k, 1)  # [r1 - r0, W, k, k]
        out[r0:r1] = patches.reshape(r1 - r0, w, k * k).median(-1).values
    return out


def lobe_outliers(maps: dict[str, torch.Tensor], spec: ModelSpec, trust: torch.Tensor,
                  radius: int = OUTLIER_RADIUS, spread: float = OUTLIER_SPREAD
                  ) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """The lobe outliers of ``maps`` and the values to move them to (module docstring).

    Args:
        maps: ``{name: [H, W, C]}`` the current maps, the model's lobe and diffuse
            parameters among them.
        trust: ``[H, W]`` bool, the texels that may move (the search's).
    Returns:
        ``({lobe params and diffuse param: [H, W, C]} neighbourhood medians, where [H, W]
        bool)``; ``where`` is all False for a model without lobe or diffuse parameter
        (and the values empty), or where no trusted texel is an outlier (the values
        then hold the lobe's medians only).
    """
    where = torch.zeros_like(trust, dtype=torch.bool)
    if not spec.lobe_params or spec.diffuse_param is None:
        return {}, where
    values: dict[str, torch.Tensor] = {}
    for p in spec.lobe_params:
        t = candidate_position(p, maps[p.name])
        median = median_filter(t, radius)
        where |= (t - median).abs() > spread
        values[p.name] = candidate_value(p, median)[..., None].expand(*t.shape, p.channels)
    where &= trust
    if not bool(where.any()):  # the diffuse medians are needed only where one moves
        return values, where
    diffuse = maps[spec.diffuse_param]
    values[spec.diffuse_param] = torch.stack(
        [median_filter(diffuse[..., c], radius) for c in range(diffuse.shape[-1])], -1)
    return values, where
