"""The pixel (reconstruction) filter a dataset's images were made with.

A renderer's pixel is a weighted mean of the radiance around its centre: Mitsuba's film
splats every sample onto the pixels within its filter's radius, ``I(p) = Σ w(x − p)
L(x) / Σ w(x − p)``, so with many samples a pixel is the image plane's radiance
convolved with the filter. Mitsuba's ``box`` (radius ½) keeps each sample in its own
pixel; its default film filter is ``gaussian`` (standard deviation ½ pixel, cut at 4
of them: ``w(x) = max(0, exp(−x²/2σ²) − exp(−8))``, separable), which blurs twice as
wide. A fit that models the one and reads images made with the other bends its maps to
make up the blur: ``quad_flash`` rendered through Mitsuba's default filter and fitted
as box-filtered lost its normals from 0.72° to 1.50° at 60 s.

The fit keeps its ``s × s`` samples per pixel and equal weights, and puts them where the
filter weighs the image plane: on a rotated grid whose ``s²`` offsets along each axis are
the filter's quantiles ``(k + ½)/s²``, spread so that their mean square is the filter's
variance (exact for every quadratic image; the cross moment is 0). A product grid of the
``s`` per-axis nodes would do as well inside one pixel, but for Mitsuba's Gaussian at
``s = 2`` its nodes are ``±σ = ±½`` pixel: every sample would sit on a pixel corner, shared
by four pixels, and the fit would see the image plane at one point per pixel. The ``box``
keeps the stratified sub-pixel grid, ``(k + ½)/s − ½``, each pixel's stratum centres.
Every pixel keeps its own samples, so the pixel batches, the light samples dealt over the
strata and the sample counts stay as they are; a wider filter only moves the samples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from invrender.errors import InvrenderError

__all__ = ["PixelFilter", "BOX", "FILTER_TYPES", "pixel_filter_from_json"]

#: The filters a dataset may declare (Mitsuba's names); the others Mitsuba has
#: (``lanczos``, ``mitchell``, ``catmullrom``) weigh some samples negatively.
FILTER_TYPES = ("box", "tent", "gaussian")
_GRID = 20001  # points of the numerical quantiles


@dataclass(frozen=True)
class PixelFilter:
    """A separable pixel filter: ``kind`` one of :data:`FILTER_TYPES`; ``radius`` (pixels)
    for ``tent`` (Mitsuba's default 1); ``stddev`` (pixels) for ``gaussian`` (default ½,
    cut at 4 of them as in Mitsuba)."""

    kind: str = "box"
    radius: float = 1.0
    stddev: float = 0.5

    def __post_init__(self) -> None:
        if self.kind not in FILTER_TYPES:
            raise InvrenderError(f"pixel_filter: 'type' must be one of {list(FILTER_TYPES)}, "
                                 f"got {self.kind!r}")
        for name in ("radius", "stddev"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise InvrenderError(f"pixel_filter: {name!r} must be a positive number of "
                                     f"pixels, got {value!r}")

    @property
    def is_box(self) -> bool:
        return self.kind == "box"

    @property
    def support(self) -> float:
        """The radius in pixels beyond which the weight is 0."""
        return {"box": 0.5, "tent": self.radius, "gaussian": 4.0 * self.stddev}[self.kind]

    def weight(self, x: np.ndarray) -> np.ndarray:
        """The 1-D weight at offsets ``x`` (pixels), unnormalised, as Mitsuba evaluates it."""
        x = np.abs(np.asarray(x, dtype=np.float64))
        if self.kind == "box":
            return (x <= 0.5).astype(np.float64)
        if self.kind == "tent":
            return np.maximum(0.0, 1.0 - x / self.radius)
        a = -0.5 / self.stddev ** 2
        return np.maximum(0.0, np.exp(a * x * x) - math.exp(a * self.support ** 2))

    def variance(self) -> float:
        """The filter's variance along one axis (pixels²)."""
        x = np.linspace(-self.support, self.support, _GRID)
        w = self.weight(x)
        return float((w * x * x).sum() / w.sum())

    def offsets(self, n: int) -> np.ndarray:
        """``[n]`` float64 offsets from the pixel centre along one axis (pixels), in
        increasing order: the box's stratum centres ``(k + ½)/n − ½``; another filter's
        quantiles at ``(k + ½)/n`` spread to its variance (module docstring)."""
        if n < 1:
            raise ValueError(f"supersample must be >= 1, got {n}")
        centres = (np.arange(n) + 0.5) / n
        if self.is_box:
            return centres - 0.5
        x = np.linspace(-self.support, self.support, _GRID)
        cdf = np.cumsum(self.weight(x))
        nodes = np.interp(centres, cdf / cdf[-1], x)
        nodes -= nodes.mean()
        spread = float(np.sqrt((nodes ** 2).mean()))
        return nodes * (math.sqrt(self.variance()) / spread) if spread > 0 else nodes

    def pattern(self, s: int) -> np.ndarray:
        """``[s², 2]`` float64 offsets ``(dx, dy)`` (pixels) of a pixel's ``s²`` samples,
        sample ``k`` the stratum ``(k // s, k % s)``. The box: its ``s × s`` stratum
        centres. Another filter: the rotated grid of ``s²`` distinct offsets per axis
        (:meth:`offsets` of ``s²``), ``dx`` the ``k``-th and ``dy`` the
        ``(k mod s)·s + s − 1 − ⌊k/s⌋``-th, so that no two pixels share a sample
        position and each axis sees ``s²`` of them, as on the box's grid."""
        k = np.arange(s * s)
        if self.is_box:
            d = self.offsets(s)
            return np.stack([d[k % s], d[k // s]], 1)
        d = self.offsets(s * s)
        return np.stack([d[k], d[(k % s) * s + s - 1 - k // s]], 1)

    def mitsuba_dict(self) -> dict:
        """The film's ``rfilter`` of Mitsuba 3 that makes images with this filter (its
        parameters named as Mitsuba names them)."""
        params = {"box": {}, "tent": {"radius": self.radius},
                  "gaussian": {"stddev": self.stddev}}[self.kind]
        return {"type": self.kind, **params}

    def to_json(self) -> str | dict:
        """``transforms.json``'s ``"pixel_filter"``: ``"box"``, or Mitsuba's mapping."""
        return "box" if self.is_box else self.mitsuba_dict()


BOX = PixelFilter()


def pixel_filter_from_json(value: Any, where: str = "pixel_filter") -> PixelFilter:
    """``"box"`` / ``"tent"`` / ``"gaussian"``, or ``{"type": ..., "radius" | "stddev":
    ...}`` (``transforms.json`` ``"pixel_filter"``) as a :class:`PixelFilter`."""
    if isinstance(value, str):
        value = {"type": value}
    if not isinstance(value, dict) or not isinstance(value.get("type"), str):
        raise InvrenderError(f"{where}: give a filter name {list(FILTER_TYPES)} or "
                             "{\"type\": NAME, ...}, got " + repr(value)[:80])
    allowed = {"type"} | {"tent": {"radius"}, "gaussian": {"stddev"}}.get(value["type"], set())
    extra = sorted(set(value) - allowed)
    if extra:
        raise InvrenderError(f"{where}: unknown key(s) {extra} for a {value['type']!r} filter "
                             f"(it takes {sorted(allowed)})")
    try:
        return PixelFilter(value["type"], **{k: v for k, v in value.items() if k != "type"})
    except InvrenderError as e:
        raise InvrenderError(f"{where}: {str(e).removeprefix('pixel_filter: ')}") from None
