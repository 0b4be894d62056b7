"""Differentiable primitives, functions first: rasterize, interpolate, sample."""

from invrender.ops.raster import Rasterization, interpolate, rasterize
from invrender.ops.texture import sample

__all__ = ["Rasterization", "rasterize", "interpolate", "sample"]
