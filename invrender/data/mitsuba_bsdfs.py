"""Mitsuba BSDF dicts for every invrender material model (the dataset writer's side).

:func:`model_bsdf` turns a model name, its parameter maps and its constants into the
Mitsuba BSDF that evaluates the same ``f_r`` as the PyTorch model:

- ``lambert``: ``diffuse``;
- ``lambert_ggx``: ``blendbsdf(k_s, diffuse, roughconductor(ggx, material='none'))``;
- ``cook_torrance_{ggx,beckmann}_smith_{none,conductor,dielectric}``:
  ``blendbsdf(k_s, diffuse, roughconductor)`` (dielectric as ``eta``, ``k = 0``);
- ``cook_torrance_ggx_smith_schlick``: ``blendbsdf(k_s, diffuse,
  principled(metallic=1, base_color=f0))`` where every ``roughness ≥ 0.0317``
  (principled floors ``α`` at 0.001), else the plugin;
- other ``cook_torrance_*`` and ``gaussian``: the ``invrender_cook_torrance`` plugin;
- ``phong*``, ``blinn_phong*``: ``invrender_phong``; ``oren_nayar*``:
  ``invrender_oren_nayar``; ``ward``: ``invrender_ward`` (plugins);
- ``principled``: ``principled`` (base_color, roughness, metallic, specular).

Parameters are ``[H, W, C]`` arrays (written as raw bilinear clamp-to-edge bitmaps) or
plain numbers (constants).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np

from invrender.errors import InvrenderError
from invrender.shading.models import DEFAULT_MODEL, Material, get_model

PRINCIPLED_MIN_ROUGHNESS = 0.0317  # sqrt(0.001): principled's alpha floor

#: Writer key (a ``ModelSpec.mitsuba``) → ``writer(mi, params, constants, model) -> dict``.
WRITERS: dict[str, Callable[..., dict]] = {}
#: Writer keys whose BSDF is always one of :mod:`invrender.data.mitsuba_plugins`'.
PLUGIN_WRITERS: set[str] = set()


def register_writer(key: str, plugin: bool = False) -> Callable:
    """Decorator: the writer that ``ModelSpec``s with ``mitsuba=key`` name."""

    def deco(fn: Callable) -> Callable:
        WRITERS[key] = fn
        if plugin:
            PLUGIN_WRITERS.add(key)
        return fn

    return deco


def bitmap(mi, array: np.ndarray) -> dict:
    """A raw (no colour conversion), bilinear, clamp-to-edge bitmap texture."""
    arr = np.ascontiguousarray(np.asarray(array, dtype=np.float32))
    if arr.ndim == 2:
        arr = arr[..., None]
    return {"type": "bitmap", "bitmap": mi.Bitmap(arr), "raw": True,
            "filter_type": "bilinear", "wrap_mode": "clamp"}


def texture(mi, value, color: bool):
    """A Mitsuba texture property from a map ``[H, W, C]`` or a number / 3-list."""
    if isinstance(value, int | float):
        return {"type": "rgb", "value": [float(value)] * 3} if color else float(value)
    arr = np.asarray(value, dtype=np.float32)
    if arr.ndim == 1 and arr.size in (1, 3):
        if color:
            return {"type": "rgb", "value": [float(x) for x in np.broadcast_to(arr, (3,))]}
        return float(arr.reshape(-1)[0])
    if arr.ndim != 3:
        raise InvrenderError(f"a parameter map must be [H, W, C], got shape {arr.shape}")
    if color and arr.shape[-1] == 1:
        arr = np.repeat(arr, 3, axis=-1)
    if not color:
        arr = arr[..., :1]
    return bitmap(mi, arr)


def _need(params: dict, model: str, *names: str) -> None:
    missing = [n for n in names if n not in params]
    if missing:
        raise InvrenderError(f"material model {model!r} needs parameter map(s) {missing}; "
                             f"got {sorted(params)}")


def _blend(k_s: float, diffuse: dict, specular: dict) -> dict:
    if k_s == 0.0:
        return diffuse
    if k_s == 1.0:
        return specular
    return {"type": "blendbsdf", "weight": float(k_s), "bsdf_0": diffuse, "bsdf_1": specular}


def _squared(mi, value):
    if isinstance(value, int | float):
        return float(value) ** 2
    return texture(mi, np.asarray(value, dtype=np.float64) ** 2, False)


def parse_cook_torrance(model: str) -> tuple[str, str, str]:
    """``(D, G, F)`` of ``cook_torrance`` or ``cook_torrance_<D>_<G>_<F>``."""
    if model == "cook_torrance":
        return "beckmann", "vcavity", "schlick"
    parts = model.removeprefix("cook_torrance_").split("_")
    if len(parts) < 3:
        raise InvrenderError(f"{model!r} is not a cook_torrance_<D>_<G>_<F> name")
    return parts[0], "_".join(parts[1:-1]), parts[-1]


@register_writer("lambert")
def _lambert(mi, p: dict, constants: Mapping[str, float], model: str) -> dict:
    _need(p, model, "albedo")
    return {"type": "diffuse", "reflectance": texture(mi, p["albedo"], True)}


@register_writer(DEFAULT_MODEL)
def _lambert_ggx(mi, p: dict, constants: Mapping[str, float], model: str) -> dict:
    _need(p, model, "albedo", "roughness")
    diffuse = {"type": "diffuse", "reflectance": texture(mi, p["albedo"], True)}
    specular = {"type": "roughconductor", "distribution": "ggx", "material": "none",
                "alpha": _squared(mi, p["roughness"]), "sample_visible": True}
    k_s = float(constants["k_s"])
    return {"type": "blendbsdf", "weight": k_s, "bsdf_0": diffuse, "bsdf_1": specular}


@register_writer("phong", plugin=True)
def _phong(mi, p: dict, constants: Mapping[str, float], model: str) -> dict:
    _need(p, model, "albedo", "specular", "shininess")
    return {"type": "invrender_phong",
            "form": "blinn_phong" if model.startswith("blinn") else "phong",
            "normalized": model.endswith("_normalized"),
            "albedo": texture(mi, p["albedo"], True),
            "specular": texture(mi, p["specular"], True),
            "shininess": texture(mi, p["shininess"], False)}


@register_writer("oren_nayar", plugin=True)
def _oren_nayar(mi, p: dict, constants: Mapping[str, float], model: str) -> dict:
    _need(p, model, "albedo", "sigma")
    return {"type": "invrender_oren_nayar", "qualitative": model.endswith("qualitative"),
            "albedo": texture(mi, p["albedo"], True), "sigma": texture(mi, p["sigma"], False)}


def _min(value) -> float:
    return float(np.min(np.asarray(value, dtype=np.float64)))


@register_writer("cook_torrance")
def _cook_torrance(mi, p: dict, constants: Mapping[str, float], model: str) -> dict:
    d, g, fr = ("gaussian", "vcavity", "none") if model == "gaussian" else \
        parse_cook_torrance(model)
    _need(p, model, "albedo", "roughness")
    k_s = float(constants["k_s"])
    diffuse = {"type": "diffuse", "reflectance": texture(mi, p["albedo"], True)}
    eta = p.get("eta", constants.get("eta", 1.5))
    if fr == "schlick":
        _need(p, model, "f0")
    if fr == "conductor":
        _need(p, model, "eta", "k")
    if g == "smith" and d in ("ggx", "beckmann") and fr in ("none", "conductor", "dielectric"):
        spec = {"type": "roughconductor", "distribution": d,
                "alpha": _squared(mi, p["roughness"]), "sample_visible": True}
        if fr == "none":
            spec["material"] = "none"
        elif fr == "dielectric":
            spec["eta"] = float(eta)
            spec["k"] = 0.0
        else:
            spec["eta"] = texture(mi, p["eta"], True)
            spec["k"] = texture(mi, p["k"], True)
        return _blend(k_s, diffuse, spec)
    if (d, g, fr) == ("ggx", "smith", "schlick") and \
            _min(p["roughness"]) >= PRINCIPLED_MIN_ROUGHNESS:
        spec = {"type": "principled", "metallic": 1.0, "base_color": texture(mi, p["f0"], True),
                "roughness": texture(mi, p["roughness"], False)}
        return _blend(k_s, diffuse, spec)
    out = {"type": "invrender_cook_torrance", "distribution": d, "geometry": g, "fresnel": fr,
           "k_s": k_s, "albedo": texture(mi, p["albedo"], True),
           "roughness": texture(mi, p["roughness"], False)}
    if fr == "schlick":
        out["f0"] = texture(mi, p["f0"], True)
    elif fr == "dielectric":
        out["eta"] = texture(mi, eta, True)
    elif fr == "conductor":
        out["eta"] = texture(mi, p["eta"], True)
        out["k"] = texture(mi, p["k"], True)
    return out


@register_writer("ward", plugin=True)
def _ward(mi, p: dict, constants: Mapping[str, float], model: str) -> dict:
    _need(p, model, "albedo", "specular", "alpha_x", "alpha_y")
    return {"type": "invrender_ward", "albedo": texture(mi, p["albedo"], True),
            "specular": texture(mi, p["specular"], True),
            "alpha_x": texture(mi, p["alpha_x"], False),
            "alpha_y": texture(mi, p["alpha_y"], False)}


@register_writer("principled")
def _principled(mi, p: dict, constants: Mapping[str, float], model: str) -> dict:
    _need(p, model, "base_color", "roughness")
    out = {"type": "principled", "base_color": texture(mi, p["base_color"], True),
           "roughness": texture(mi, p["roughness"], False),
           "specular": float(constants["specular"])}
    if "metallic" in p:
        out["metallic"] = texture(mi, p["metallic"], False)
    return out


def writer_for(model: str) -> Callable[..., dict]:
    """The writer that ``model``'s ``ModelSpec`` names; ``InvrenderError`` when it names
    none."""
    key = get_model(model).mitsuba
    if key is None or key not in WRITERS:
        raise InvrenderError(f"material model {model!r} has no Mitsuba scene writer "
                             f"(its ModelSpec.mitsuba is {key!r}; writers: {sorted(WRITERS)})")
    return WRITERS[key]


def uses_plugin(model: str, params: dict | None = None) -> bool:
    """True where the model's Mitsuba BSDF is one of :mod:`mitsuba_plugins`'."""
    key = get_model(model).mitsuba
    if key in PLUGIN_WRITERS or model == "gaussian":
        return True
    if key == "cook_torrance":
        d, g, fr = parse_cook_torrance(model)
        if g == "smith" and d in ("ggx", "beckmann") and fr != "schlick":
            return False
        if (d, g, fr) == ("ggx", "smith", "schlick") and params is not None \
                and _min(params["roughness"]) >= PRINCIPLED_MIN_ROUGHNESS:
            return False
        return True
    return False


def model_bsdf(mi, material: Material, params: dict) -> dict:
    """The Mitsuba BSDF dict (without the normal map) of ``material``.

    Args:
        params: parameter name → ``[H, W, C]`` array or number.
    """
    writer = writer_for(material.model)
    from invrender.data.mitsuba_plugins import register_plugins

    register_plugins(mi)  # idempotent; cheap after the first call per variant
    return writer(mi, params, material.constants, material.model)
