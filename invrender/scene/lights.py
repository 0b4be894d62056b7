"""Light descriptions (plain data). Shading of lights lives in ``invrender.shading``."""

from __future__ import annotations

from dataclasses import dataclass, field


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
