"""Shading: BRDFs as pure functions in a string registry, lights, and ``shade``."""

from invrender.shading.brdf import BRDFS, get_brdf, ggx_d, lambert_ggx, register_brdf, smith_g1_ggx
from invrender.shading.models import MODELS, ModelSpec, ParamSpec, get_model, register_model
from invrender.shading.shade import shade_point_lights

__all__ = ["BRDFS", "get_brdf", "register_brdf", "lambert_ggx", "ggx_d", "smith_g1_ggx",
           "shade_point_lights", "MODELS", "ModelSpec", "ParamSpec", "get_model",
           "register_model"]
