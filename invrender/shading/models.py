"""Material models: a BRDF function plus the description of its parameters.

The fit builds one map per :class:`ParamSpec` (in ``[lo, hi]`` through a sigmoid),
passes the model's constants (e.g. ``k_s``) from the dataset's ``"material"`` entry,
and calls ``spec.brdf(n, l, v, **maps, **constants)``. Registering a model here makes
it fittable by ``invrender fit``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from invrender.shading.brdf import lambert_ggx


@dataclass(frozen=True)
class ParamSpec:
    """One spatially varying parameter of a model.

    Attributes:
        name: keyword of the BRDF function (and file stem of its map).
        channels: 3 for a colour, 1 for a scalar.
        lo, hi: valid range; the fit maps an unconstrained value into it.
        default: initial value of the fit.
        lobe: True for parameters that shape the specular lobe (roughness, shininess…);
            the fit holds them for a while at the start (see ``fit.roughness_delay``).
        srgb: store the preview PNG with the sRGB transfer function.
    """

    name: str
    channels: int
    lo: float
    hi: float
    default: float
    lobe: bool = False
    srgb: bool = False


@dataclass(frozen=True)
class ModelSpec:
    """A registered material model."""

    name: str
    brdf: Callable[..., torch.Tensor]
    params: tuple[ParamSpec, ...]
    constants: dict[str, float] = field(default_factory=dict)
    doc: str = ""

    def channels(self) -> tuple[int, ...]:
        return tuple(p.channels for p in self.params)

    def resolve_constants(self, material: dict) -> dict[str, float]:
        """The model's constants from a dataset ``material`` entry (defaults elsewhere);
        an unknown key is a ``KeyError`` naming the known ones."""
        known = set(self.constants) | {"model"}
        extra = [k for k in material if k not in known]
        if extra:
            raise KeyError(f"material model {self.name!r} has no constant(s) {extra}; "
                           f"known: {sorted(self.constants)}")
        return {k: float(material.get(k, v)) for k, v in self.constants.items()}


MODELS: dict[str, ModelSpec] = {}


def register_model(spec: ModelSpec) -> ModelSpec:
    if spec.name in MODELS:
        raise ValueError(f"model {spec.name!r} is already registered")
    MODELS[spec.name] = spec
    return spec


def get_model(name: str) -> ModelSpec:
    """The model registered as ``name``; ``KeyError`` lists the known names."""
    try:
        return MODELS[name]
    except KeyError:
        raise KeyError(f"unknown material model {name!r}; known: {sorted(MODELS)}") from None


register_model(ModelSpec(
    name="lambert_ggx",
    brdf=lambert_ggx,
    params=(ParamSpec("albedo", 3, 0.0, 1.0, 0.5, srgb=True),
            ParamSpec("roughness", 1, 0.02, 1.0, 0.5, lobe=True)),
    constants={"k_s": 0.0},
    doc="(1 - k_s) Lambert + k_s GGX microfacet (separable Smith, Fresnel 1)",
))
