"""Shading: BRDFs as pure functions, one :class:`ModelSpec` declaration per material
model (:data:`MODELS`), lights (what arrives at a point, with the one horizon rule) and
the settings every renderer shares."""

from invrender.shading.brdf import ggx_d, lambert_ggx, safe_normalize, smith_g1_ggx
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
from invrender.shading.models import (
    DEFAULT_MODEL,
    MODELS,
    GlslFunction,
    Material,
    ModelSpec,
    ParamSpec,
    get_brdf,
    get_model,
    register_model,
)
from invrender.shading.settings import AlphaSettings, RenderSettings, TextureFilter

__all__ = ["get_brdf", "safe_normalize", "lambert_ggx", "ggx_d", "smith_g1_ggx", "lambert",
           "phong", "phong_normalized", "blinn_phong", "blinn_phong_normalized", "oren_nayar",
           "oren_nayar_qualitative", "shininess_from_gloss", "cook_torrance",
           "cook_torrance_config", "CONFIGURATIONS", "gaussian", "ward", "principled",
           "MODELS", "DEFAULT_MODEL", "ModelSpec", "ParamSpec", "GlslFunction", "Material",
           "get_model", "register_model", "RenderSettings", "TextureFilter",
           "AlphaSettings"]
