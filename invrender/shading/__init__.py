"""Shading: BRDFs as pure functions in a string registry, lights, and ``shade``.

Importing the package registers every model (:mod:`~invrender.shading.classic`,
:mod:`~invrender.shading.microfacet`) in ``BRDFS`` and ``MODELS``.
"""

from invrender.shading import classic, microfacet  # noqa: F401  (registers the BRDFs)
from invrender.shading.brdf import (
    BRDFS,
    get_brdf,
    ggx_d,
    lambert_ggx,
    register_brdf,
    safe_normalize,
    smith_g1_ggx,
)
from invrender.shading.classic import (
    blinn_phong,
    blinn_phong_normalized,
    lambert,
    oren_nayar,
    oren_nayar_qualitative,
    phong,
    phong_normalized,
    shininess_from_gloss,
)
from invrender.shading.microfacet import (
    CONFIGURATIONS,
    cook_torrance,
    cook_torrance_config,
    gaussian,
    principled,
    ward,
)
from invrender.shading.models import MODELS, ModelSpec, ParamSpec, get_model, register_model
from invrender.shading.shade import shade_point_lights

__all__ = ["BRDFS", "get_brdf", "register_brdf", "safe_normalize", "lambert_ggx", "ggx_d",
           "smith_g1_ggx", "lambert", "phong", "phong_normalized", "blinn_phong",
           "blinn_phong_normalized", "oren_nayar", "oren_nayar_qualitative",
           "shininess_from_gloss", "cook_torrance", "cook_torrance_config", "CONFIGURATIONS",
           "gaussian", "ward", "principled", "shade_point_lights", "MODELS", "ModelSpec",
           "ParamSpec", "get_model", "register_model"]
