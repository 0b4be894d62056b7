"""Light descriptions (plain data). Shading of lights lives in ``invrender.shading``.

Every light has ``to_json()`` (the dataset's ``"lights"`` entries) and
:func:`light_from_json` reads any of them back. Radiometric units: point lights have
intensity (W/sr), directional lights irradiance (W/m²), area lights and the ambient
light radiance (W/(m²·sr)), volume lights an emission per unit volume and solid angle
(W/(m³·sr), i.e. radiance per unit length of a ray through the optically thin volume).
All colours are linear ``[r, g, b]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field


def _vec(x, n: int = 3) -> list[float]:
    if isinstance(x, int | float):
        return [float(x)] * n
    out = [float(v) for v in x]
    if len(out) != n:
        raise ValueError(f"expected {n} numbers, got {len(out)}")
    return out


@dataclass
class PointLight:
    """An isotropic point light.

    Attributes:
        position: world position ``[x, y, z]``.
        intensity: radiant intensity per channel ``[r, g, b]`` in W/sr.
        kc, kl, kq: attenuation ``1 / (kc + kl·d + kq·d²)``; the physical default
            ``kc = kl = 0, kq = 1`` is Mitsuba's ``point`` emitter.
    """

    position: list[float]
    intensity: list[float]
    kc: float = 0.0
    kl: float = 0.0
    kq: float = 1.0
    type: str = field(default="point", init=False)

    def to_json(self) -> dict:
        d = {"type": "point", "position": list(map(float, self.position)),
             "intensity": list(map(float, self.intensity))}
        if (self.kc, self.kl, self.kq) != (0.0, 0.0, 1.0):
            d.update(kc=self.kc, kl=self.kl, kq=self.kq)
        return d

    @property
    def is_physical(self) -> bool:
        """True when the attenuation is the inverse-square law alone."""
        return self.kc == 0.0 and self.kl == 0.0 and self.kq == 1.0


@dataclass
class DirectionalLight:
    """A light at infinity: parallel rays travelling along ``direction``.

    Attributes:
        direction: direction the light travels (from the light toward the scene);
            the to-light vector is ``−direction/|direction|``. Mitsuba's ``directional``.
        irradiance: ``[r, g, b]`` W/m² on a surface facing the light.
    """

    direction: list[float]
    irradiance: list[float]
    type: str = field(default="directional", init=False)

    def to_json(self) -> dict:
        return {"type": "directional", "direction": _vec(self.direction),
                "irradiance": _vec(self.irradiance)}


@dataclass
class RectangleLight:
    """A one-sided emitting parallelogram ``center + s·u_axis + t·v_axis``,
    ``s, t ∈ [−1, 1]`` (``u_axis``, ``v_axis`` are half-edge vectors, orthogonal),
    emitting ``radiance`` toward ``normal = u_axis × v_axis / |…|``. Mitsuba's
    ``rectangle`` shape with an ``area`` emitter.
    """

    center: list[float]
    u_axis: list[float]
    v_axis: list[float]
    radiance: list[float]
    type: str = field(default="rectangle", init=False)

    def to_json(self) -> dict:
        return {"type": "rectangle", "center": _vec(self.center), "u_axis": _vec(self.u_axis),
                "v_axis": _vec(self.v_axis), "radiance": _vec(self.radiance)}

    @property
    def area(self) -> float:
        u, v = self.u_axis, self.v_axis
        c = (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])
        return 4.0 * math.sqrt(sum(x * x for x in c))


@dataclass
class DiskLight:
    """A one-sided emitting disk of ``radius`` at ``center`` facing ``normal``.
    Mitsuba's ``disk`` shape with an ``area`` emitter."""

    center: list[float]
    normal: list[float]
    radius: float
    radiance: list[float]
    type: str = field(default="disk", init=False)

    def to_json(self) -> dict:
        return {"type": "disk", "center": _vec(self.center), "normal": _vec(self.normal),
                "radius": float(self.radius), "radiance": _vec(self.radiance)}


@dataclass
class SphereLight:
    """An emitting sphere (outward ``radiance``). Mitsuba's ``sphere`` + ``area``."""

    center: list[float]
    radius: float
    radiance: list[float]
    type: str = field(default="sphere", init=False)

    def to_json(self) -> dict:
        return {"type": "sphere", "center": _vec(self.center), "radius": float(self.radius),
                "radiance": _vec(self.radiance)}


@dataclass
class BoxVolumeLight:
    """Uniform isotropic emission inside the axis-aligned box ``center ± half_size``
    (optically thin: no absorption). ``emission`` in W/(m³·sr)."""

    center: list[float]
    half_size: list[float]
    emission: list[float]
    type: str = field(default="box_volume", init=False)

    def to_json(self) -> dict:
        return {"type": "box_volume", "center": _vec(self.center),
                "half_size": _vec(self.half_size), "emission": _vec(self.emission)}


@dataclass
class SphereVolumeLight:
    """Uniform isotropic emission inside a sphere (optically thin), W/(m³·sr)."""

    center: list[float]
    radius: float
    emission: list[float]
    type: str = field(default="sphere_volume", init=False)

    def to_json(self) -> dict:
        return {"type": "sphere_volume", "center": _vec(self.center),
                "radius": float(self.radius), "emission": _vec(self.emission)}


@dataclass
class AmbientLight:
    """A constant ambient term: uniform incident ``radiance`` from every direction,
    unoccluded. Shading adds ``radiance × ρ_d`` (``ρ_d`` the model's diffuse
    reflectance) — exactly what a Lambertian surface reflects under it; Mitsuba's
    ``constant`` emitter."""

    radiance: list[float]
    type: str = field(default="ambient", init=False)

    def to_json(self) -> dict:
        return {"type": "ambient", "radiance": _vec(self.radiance)}


Light = (PointLight | DirectionalLight | RectangleLight | DiskLight | SphereLight
         | BoxVolumeLight | SphereVolumeLight | AmbientLight)

LIGHT_TYPES = ("point", "directional", "rectangle", "disk", "sphere", "box_volume",
               "sphere_volume", "ambient")

_FIELDS: dict[str, tuple[type, tuple[str, ...], dict]] = {
    "point": (PointLight, ("position", "intensity"), {"kc": 0.0, "kl": 0.0, "kq": 1.0}),
    "directional": (DirectionalLight, ("direction", "irradiance"), {}),
    "rectangle": (RectangleLight, ("center", "u_axis", "v_axis", "radiance"), {}),
    "disk": (DiskLight, ("center", "normal", "radius", "radiance"), {}),
    "sphere": (SphereLight, ("center", "radius", "radiance"), {}),
    "box_volume": (BoxVolumeLight, ("center", "half_size", "emission"), {}),
    "sphere_volume": (SphereVolumeLight, ("center", "radius", "emission"), {}),
    "ambient": (AmbientLight, ("radiance",), {}),
}
_SCALARS = {"radius", "kc", "kl", "kq"}
_COLOURS = ("intensity", "irradiance", "radiance", "emission")


def is_dark(light: Light) -> bool:
    """The light emits nothing (its colour is zero): it lights no point."""
    colour = next(getattr(light, k) for k in _COLOURS if hasattr(light, k))
    return all(float(x) == 0.0 for x in colour)


_NON_NEGATIVE = {"intensity", "irradiance", "radiance", "emission", "kc", "kl", "kq",
                 "half_size"}
_NON_ZERO = {"direction", "normal", "u_axis", "v_axis"}
#: Larger magnitudes are refused: a unit mix-up, and their squares overflow float32.
LIGHT_VALUE_LIMIT = 1e12


def _check_light(kind: str, kw: dict) -> None:
    """Finite values, non-negative colours and attenuation, non-zero directions and
    sizes (ValueError naming the key)."""
    for k, v in kw.items():
        values = v if isinstance(v, list) else [v]
        if not all(math.isfinite(x) for x in values):
            raise ValueError(f"a {kind} light's '{k}' must be finite, got {v}")
        if max(abs(x) for x in values) > LIGHT_VALUE_LIMIT:
            raise ValueError(f"a {kind} light's '{k}' must lie within ±{LIGHT_VALUE_LIMIT:g}, "
                             f"got {v}")
        if k in _NON_NEGATIVE and min(values) < 0:
            raise ValueError(f"a {kind} light's '{k}' must be >= 0, got {v}")
        if k in _NON_ZERO and not any(x != 0 for x in values):
            raise ValueError(f"a {kind} light's '{k}' must not be the zero vector")
    if kind == "point" and not kw["kc"] + kw["kl"] + kw["kq"] > 0:
        raise ValueError("a point light needs kc + kl + kq > 0 (attenuation "
                         "1 / (kc + kl d + kq d^2))")
    if kind == "box_volume" and not min(kw["half_size"]) > 0:
        raise ValueError(f"a box_volume light needs 'half_size' > 0, got {kw['half_size']}")
    if kind == "rectangle" and not RectangleLight(**kw).area > 0:
        raise ValueError("a rectangle light's 'u_axis' and 'v_axis' must not be parallel")


def light_from_json(d: dict) -> Light:
    """The light of a ``to_json()`` dict (``type`` defaults to ``point``; a colour may be
    one number for grey).

    Raises:
        ValueError: unknown type, missing key, or a malformed value: non-finite, a
            negative colour or attenuation, a zero direction or size (one line, naming
            the type and its keys).
    """
    if not isinstance(d, dict):
        raise ValueError(f"a light must be a JSON object like {{\"type\": \"point\", ...}}, "
                         f"got {type(d).__name__}")
    kind = d.get("type", "point")
    if not isinstance(kind, str) or kind not in _FIELDS:
        raise ValueError(f"light type {kind!r} is not supported; use one of {list(LIGHT_TYPES)}")
    cls, required, optional = _FIELDS[kind]
    try:
        kw = {}
        for k in required:
            kw[k] = float(d[k]) if k in _SCALARS else _vec(d[k])
        for k, default in optional.items():
            kw[k] = float(d.get(k, default))
    except (KeyError, TypeError, ValueError):
        keys = ", ".join(f"'{k}'" for k in required)
        raise ValueError(f"a {kind} light needs {keys} (3 numbers each for vectors and "
                         "colours)") from None
    if "radius" in kw and not kw["radius"] > 0:
        raise ValueError(f"a {kind} light needs 'radius' > 0, got {kw['radius']}")
    _check_light(kind, kw)
    return cls(**kw)
