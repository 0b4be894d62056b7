"""Differentiable primitives, functions first: rasterize, interpolate, sample."""

from invrender.ops.raster import Rasterization, interpolate, rasterize
from invrender.ops.soft_raster import SoftRasterization, soft_aggregate, soft_rasterize
from invrender.ops.texture import build_mips, sample

__all__ = ["Rasterization", "rasterize", "interpolate", "SoftRasterization", "soft_rasterize",
           "soft_aggregate", "sample", "build_mips"]
