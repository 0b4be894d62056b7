"""Settings shared by every renderer: the PyTorch deferred renderer, the fit's forward
model and the real-time viewer read the same objects, with one set of defaults.

Each field carries its documentation and range in the field metadata (``help``,
``min``, ``max``, ``choices``), which the config loader (:mod:`invrender.config`) reads,
so these dataclasses are config sections as they are (``fit.render``, ``view.render``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from invrender.errors import InvrenderError

__all__ = ["RenderSettings", "TextureFilter", "ReliefSettings", "AlphaSettings", "setting",
           "AMBIENT_MODES", "ALPHA_MODES", "SHADOW_MODES", "TANGENT_FRAMES", "check_tangent_frame",
           "grid_size"]

AMBIENT_MODES = ("environment", "classic")
ALPHA_MODES = ("opaque", "test", "blend")
SHADOW_MODES = ("auto", "on", "off")
#: where a normal map's tangent comes from: the mesh's per-vertex tangents interpolated
#: (glTF's frame, the real-time viewer's) or each face's own ``∂p/∂u`` (Mitsuba 3's
#: ``normalmap``, whose shading frame is ``s = ∂p/∂u`` made orthogonal to the shading normal)
TANGENT_FRAMES = ("vertex", "face")


def check_tangent_frame(tangent_frame: str) -> None:
    """ValueError unless ``tangent_frame`` is one of :data:`TANGENT_FRAMES` (the check of
    the functions that take one)."""
    if tangent_frame not in TANGENT_FRAMES:
        raise ValueError(f"tangent_frame must be one of {TANGENT_FRAMES}, got {tangent_frame!r}")


MIP_MODES = ("none", "nearest", "linear")
WRAP_MODES = ("repeat", "mirror", "clamp", "border")


def setting(default: Any, help: str, **meta: Any) -> Any:
    """A dataclass field with its documentation and range (``min``, ``max``, ``choices``,
    ``length``) in the metadata; list and dict defaults are copied per instance."""
    if isinstance(default, list | dict):
        return field(default_factory=lambda d=default: type(d)(d), metadata={"help": help, **meta})
    return field(default=default, metadata={"help": help, **meta})


def grid_size(samples: int) -> int:
    """``k`` of the ``k × k`` stratified grid used for ``samples`` samples."""
    return max(1, int(round(math.sqrt(samples))))


def _check_range(obj: Any, name: str) -> None:
    meta = obj.__dataclass_fields__[name].metadata
    value = getattr(obj, name)
    if "choices" in meta and value not in meta["choices"]:
        raise InvrenderError(f"{type(obj).__name__}.{name} must be one of {meta['choices']}, "
                             f"got {value!r}")
    if "min" in meta and not value >= meta["min"]:
        raise InvrenderError(f"{type(obj).__name__}.{name} must be >= {meta['min']}, "
                             f"got {value!r}")
    if "max" in meta and not value <= meta["max"]:
        raise InvrenderError(f"{type(obj).__name__}.{name} must be <= {meta['max']}, "
                             f"got {value!r}")


def _check_numbers(obj: Any, names: tuple[str, ...], integer: bool) -> None:
    """Each field of ``names`` is an integer (``integer``) or a number (not a bool), and
    within its range."""
    kinds, what = (int, "an integer") if integer else (int | float, "a number")
    for name in names:
        value = getattr(obj, name)
        if isinstance(value, bool) or not isinstance(value, kinds):
            raise InvrenderError(f"{type(obj).__name__}.{name} must be {what}, got {value!r}")
        _check_range(obj, name)


@dataclass(frozen=True)
class TextureFilter:
    """How maps are looked up (OpenGL semantics, :func:`invrender.ops.texture.sample`):
    bilinear within a level; with ``mip="linear"`` every sample is prefiltered over its
    pixel footprint (trilinear, anisotropic up to ``max_anisotropy`` probes where the
    footprint is elongated). The pyramid is skipped when no sample is minified (then
    every mode reads level 0)."""

    mip: str = setting("linear", "'linear' = trilinear mipmapping over each sample's "
                       "footprint, 'nearest' = nearest level, 'none' = bilinear only",
                       choices=list(MIP_MODES))
    max_anisotropy: int = setting(16, "anisotropic probes at most (1 = isotropic)", min=1,
                                  max=16)
    wrap: str = setting("clamp", "wrap mode outside [0, 1]: 'clamp', 'repeat', 'mirror' or "
                        "'border'", choices=list(WRAP_MODES))

    def __post_init__(self) -> None:
        for name in ("mip", "max_anisotropy", "wrap"):
            _check_range(self, name)


@dataclass(frozen=True)
class ReliefSettings:
    """How the height-field techniques march the relief (steep parallax, POM, relief
    mapping and its self-shadowing; :mod:`invrender.mapping.relief`), and how finely
    displacement mapping subdivides."""

    min_layers: int = setting(8, "layers of the linear search seen head-on (the count "
                              "grows linearly to max_layers at grazing views)", min=1, max=256)
    max_layers: int = setting(32, "layers of the linear search at grazing views", min=1,
                              max=256)
    refine_steps: int = setting(5, "binary-search halvings after relief mapping's linear "
                                "search", min=0, max=16)
    shadow_layers: int = setting(16, "samples of the relief's self-shadow ray toward each "
                                 "light", min=1, max=256)
    shadow_sharpness: float = setting(16.0, "k of the soft self-shadow: visibility = 1 - k * "
                                      "(height above the light ray / distance along it); "
                                      "large = hard shadows", min=0.0, max=1e6)
    texels_per_edge: float = setting(1.0, "displacement: subdivide until no triangle edge "
                                     "spans more than this many height-map texels",
                                     min=0.05, max=64.0)
    silhouettes: str = setting("auto", "the marching techniques also drawn on the relief "
                               "layer's top shell, so relief standing above the mesh's open "
                               "borders shows past its outline "
                               "(invrender.mapping.silhouette): 'auto' (planar meshes with uv "
                               "in [0, 1]), 'on' or 'off'", choices=["auto", "on", "off"])

    def __post_init__(self) -> None:
        _check_numbers(self, ("min_layers", "max_layers", "refine_steps", "shadow_layers"),
                       integer=True)
        _check_numbers(self, ("shadow_sharpness", "texels_per_edge"), integer=False)
        _check_range(self, "silhouettes")
        if self.min_layers > self.max_layers:
            raise InvrenderError(f"ReliefSettings.min_layers ({self.min_layers}) must be <= "
                                 f"max_layers ({self.max_layers})")


@dataclass(frozen=True)
class RenderSettings:
    """How a renderer turns surfaces and lights into pixels."""

    supersample: int = setting(2, "s: s x s stratified samples per pixel, box filtered (as "
                               "Mitsuba's box pixel filter)", min=1, max=8)
    light_samples: int = setting(16, "stratified samples per shading point for each area "
                                 "and volume light (rounded to a square k x k; a fixed "
                                 "set, so the fit's loss is smooth)", min=1, max=1024)
    interleaved_lights: bool = setting(True, "deal those samples (and the ambient "
                                       "environment's) out over each pixel's s x s "
                                       "sub-pixel samples (where k is a multiple of s): "
                                       "each shades k²/s² of them, the pixel all k², at "
                                       "1/s² of the cost (the CPU renderers: the fit and "
                                       "`render`)")
    ambient_samples: int = setting(256, "cosine-weighted hemisphere samples per shading "
                                   "point for an ambient light with ambient='environment' "
                                   "(glossy lobes need many; rounded to a square)", min=1,
                                   max=65536)
    ambient: str = setting("environment", "ambient light: 'environment' (a uniform "
                           "environment of radiance L_a, integrated against the BRDF: "
                           "Mitsuba's constant emitter) or 'classic' (the lecture notes' "
                           "L_a times the diffuse reflectance)", choices=list(AMBIENT_MODES))
    background: tuple[float, float, float] = setting((0.0, 0.0, 0.0), "linear RGB behind "
                                                     "the mesh", length=3)
    shadows: str = setting("auto", "shadows of the mesh on itself: 'auto' (traced where the "
                           "mesh can shadow itself, skipped for planar and convex meshes), "
                           "'on' or 'off'", choices=list(SHADOW_MODES))
    tangent_frame: str = setting("vertex", "a normal map's tangent: 'vertex' (the mesh's "
                                 "per-vertex tangents interpolated, as glTF) or 'face' (each "
                                 "face's own dp/du, as Mitsuba 3's normalmap); a fit's "
                                 "package records it and the viewer draws the package in it",
                                 choices=list(TANGENT_FRAMES))
    texture: TextureFilter = field(default_factory=TextureFilter,
                                   metadata={"help": "map lookups"})
    relief: ReliefSettings = field(default_factory=ReliefSettings,
                                   metadata={"help": "height-field techniques"})

    def __post_init__(self) -> None:
        _check_numbers(self, ("supersample", "light_samples", "ambient_samples"), integer=True)
        _check_range(self, "ambient")
        _check_range(self, "shadows")
        _check_range(self, "tangent_frame")
        bg = tuple(float(x) for x in self.background)
        if len(bg) != 3 or not all(math.isfinite(x) for x in bg):
            raise InvrenderError(f"RenderSettings.background must be 3 finite numbers, got "
                                 f"{self.background!r}")
        object.__setattr__(self, "background", bg)


@dataclass(frozen=True)
class AlphaSettings:
    """How an alpha map is applied (the glTF ``alphaMode`` semantics)."""

    mode: str = setting("opaque", "'opaque' (alpha ignored), 'test' (fragments with alpha < "
                        "cutoff are discarded) or 'blend' (alpha * L + (1 - alpha) * "
                        "background over the nearest surface)", choices=list(ALPHA_MODES))
    cutoff: float = setting(0.5, "alpha-test threshold", min=0.0, max=1.0)

    def __post_init__(self) -> None:
        _check_range(self, "mode")
        _check_range(self, "cutoff")
