"""Lights in PyTorch behind one interface: what arrives at a shading point.

:func:`incident` turns any light of :mod:`invrender.scene.lights` into a fixed set of
``S`` samples per shading point — unit directions ``l_j`` toward the light and weights
``E_j`` (``[..., S, C]``) such that the reflected radiance is

``L_o = Σ_j f_r(n, l_j, v) · E_j · max(n·l_j, 0)``.

- point: ``S = 1``, ``E = I / (kc + kl·d + kq·d²)`` (plain ``I/d²`` — no ``sqrt`` — for
  the physical default ``kc = kl = 0, kq = 1``);
- directional: ``S = 1``, ``l = −direction``, ``E = irradiance``;
- rectangle / disk (one-sided, area sampling): stratified points ``y_j`` (midpoints of
  a ``k × k`` grid, concentric map for the disk), ``E_j = L_e cos θ_y A / (S d_j²)``;
- sphere: stratified directions uniform in the cone the sphere subtends,
  ``E_j = L_e Ω / S``, ``Ω = 2π(1 − cos θ_max)``;
- box / sphere volume (optically thin, uniform emission ``ε``): stratified directions
  in the cone of the volume's bounding sphere, ``E_j = ε · chord(x, l_j) · Ω / S``
  (the radiance along a ray through such a volume is ``ε`` times the chord length);
- ambient: :func:`shade` adds the classic ``L_a · ρ_d`` (the model's diffuse
  reflectance; the lecture notes' ambient term), and skips it when ``L_a = 0``.
  :func:`ambient_incident` gives instead the sample set of a uniform environment of
  radiance ``L_a`` (what Mitsuba's ``constant`` emitter is): stratified cosine-weighted
  directions about the normal, ``E_j = π L_a / (S cos θ_j)``, so that every model's
  glossy lobe sees it too (for a Lambertian surface both agree). The fit uses this one.

The sample sets are deterministic (a fixed ``k × k`` grid, ``k = round(√samples)``)
so the rendered image is a smooth function of every parameter (no noise in the loss).
No shadows are traced: a sample is dark where it is below the geometric normal.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from invrender.scene.lights import (
    AmbientLight,
    BoxVolumeLight,
    DirectionalLight,
    DiskLight,
    Light,
    PointLight,
    RectangleLight,
    SphereLight,
    SphereVolumeLight,
)
from invrender.shading.brdf import safe_normalize

__all__ = ["IncidentLight", "incident", "ambient_incident", "shade", "ambient_radiance", "grid",
           "orthonormal_basis", "DEFAULT_SAMPLES"]

DEFAULT_SAMPLES = 64


@dataclass
class IncidentLight:
    """Light arriving at ``[...]`` shading points from ``S`` samples.

    Attributes:
        direction: ``[..., S, 3]`` unit vectors toward the light.
        radiance: ``[..., S, C]`` weights ``E_j`` (see the module docstring).
    """

    direction: torch.Tensor
    radiance: torch.Tensor

    @property
    def samples(self) -> int:
        return int(self.direction.shape[-2])


def _t(x, like: torch.Tensor) -> torch.Tensor:
    return torch.as_tensor(x, dtype=like.dtype, device=like.device)


def grid(samples: int, dtype=torch.float32, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Midpoints ``(s, t)`` ``[k²]`` of a ``k × k`` grid on the unit square,
    ``k = max(1, round(√samples))``."""
    k = max(1, int(round(math.sqrt(samples))))
    c = (torch.arange(k, dtype=dtype, device=device) + 0.5) / k
    s, t = torch.meshgrid(c, c, indexing="ij")
    return s.reshape(-1), t.reshape(-1)


def orthonormal_basis(w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Two unit vectors ``a, b`` with ``(a, b, w)`` orthonormal (Duff et al. 2017,
    "Building an orthonormal basis, revisited"); ``w`` ``[..., 3]`` unit."""
    x, y, z = w.unbind(-1)
    sign = torch.where(z >= 0, torch.ones_like(z), -torch.ones_like(z))
    a = -1.0 / (sign + z)
    b = x * y * a
    t = torch.stack([1.0 + sign * x * x * a, sign * b, -sign * x], -1)
    s = torch.stack([b, sign + y * y * a, -y], -1)
    return t, s


def _point(light: PointLight, x: torch.Tensor) -> IncidentLight:
    d = _t(light.position, x) - x
    d2 = (d * d).sum(-1, keepdim=True).clamp_min(1e-12)
    l = d * torch.rsqrt(d2)
    inten = _t(light.intensity, x)
    if light.is_physical:  # the default: skip the attenuation polynomial
        e = inten / d2
    else:
        dist = torch.sqrt(d2)
        e = inten / (light.kc + light.kl * dist + light.kq * d2).clamp_min(1e-12)
    return IncidentLight(l[..., None, :], e[..., None, :])


def _directional(light: DirectionalLight, x: torch.Tensor) -> IncidentLight:
    l = safe_normalize(-_t(light.direction, x)).expand(*x.shape[:-1], 3)
    e = _t(light.irradiance, x).expand(*x.shape[:-1], 3)
    return IncidentLight(l[..., None, :], e[..., None, :])


def _area_points(x: torch.Tensor, y: torch.Tensor, normal: torch.Tensor, area: float,
                 radiance: torch.Tensor) -> IncidentLight:
    """Area sampling: ``y`` ``[S, 3]`` points on a one-sided emitter with ``normal``."""
    d = y - x[..., None, :]
    d2 = (d * d).sum(-1, keepdim=True).clamp_min(1e-12)
    l = d * torch.rsqrt(d2)
    cos_y = (-(l * normal).sum(-1, keepdim=True)).clamp_min(0.0)
    e = radiance * (cos_y * (area / y.shape[0]) / d2)
    return IncidentLight(l, e)


def _rectangle(light: RectangleLight, x: torch.Tensor, samples: int) -> IncidentLight:
    s, t = grid(samples, x.dtype, x.device)
    c, u, v = (_t(a, x) for a in (light.center, light.u_axis, light.v_axis))
    y = c + (2.0 * s - 1.0)[:, None] * u + (2.0 * t - 1.0)[:, None] * v
    nrm = torch.linalg.cross(u, v, dim=-1)
    area = 4.0 * float(nrm.norm())
    return _area_points(x, y, nrm / nrm.norm(), area, _t(light.radiance, x))


def concentric_disk(s: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Shirley & Chiu 1997 concentric map of ``[0, 1]²`` to the unit disk."""
    a, b = 2.0 * s - 1.0, 2.0 * t - 1.0
    use_a = a.abs() > b.abs()
    safe_a = torch.where(a == 0, torch.ones_like(a), a)
    safe_b = torch.where(b == 0, torch.ones_like(b), b)
    r = torch.where(use_a, a, b)
    phi = torch.where(use_a, (math.pi / 4) * (b / safe_a),
                      (math.pi / 2) - (math.pi / 4) * (a / safe_b))
    return r * torch.cos(phi), r * torch.sin(phi)


def _disk(light: DiskLight, x: torch.Tensor, samples: int) -> IncidentLight:
    s, t = grid(samples, x.dtype, x.device)
    dx, dy = concentric_disk(s, t)
    nrm = safe_normalize(_t(light.normal, x))
    a, b = orthonormal_basis(nrm)
    y = _t(light.center, x) + light.radius * (dx[:, None] * a + dy[:, None] * b)
    return _area_points(x, y, nrm, math.pi * light.radius ** 2, _t(light.radiance, x))


def _cone(x: torch.Tensor, center: torch.Tensor, radius: float, samples: int
          ) -> tuple[torch.Tensor, torch.Tensor]:
    """Stratified unit directions ``[..., S, 3]`` uniform in the cone from ``x`` around
    the sphere ``(center, radius)`` (the whole sphere of directions from inside it), and
    the cone's solid angle ``[..., 1, 1]``."""
    s, t = grid(samples, x.dtype, x.device)
    oc = center - x
    d2 = (oc * oc).sum(-1, keepdim=True).clamp_min(1e-12)
    w = oc * torch.rsqrt(d2)
    sin2 = (radius * radius) / d2
    cos_max = torch.where(sin2 < 1.0, torch.sqrt((1.0 - sin2).clamp_min(0.0)),
                          -torch.ones_like(sin2))
    cos_t = 1.0 - s * (1.0 - cos_max)  # [..., S]
    sin_t = torch.sqrt((1.0 - cos_t * cos_t).clamp_min(0.0))
    phi = 2.0 * math.pi * t
    a, b = orthonormal_basis(w)
    l = (sin_t * torch.cos(phi))[..., None] * a[..., None, :] + \
        (sin_t * torch.sin(phi))[..., None] * b[..., None, :] + cos_t[..., None] * w[..., None, :]
    omega = 2.0 * math.pi * (1.0 - cos_max)
    return l, omega[..., None]


def _sphere(light: SphereLight, x: torch.Tensor, samples: int) -> IncidentLight:
    c = _t(light.center, x)
    l, omega = _cone(x, c, light.radius, samples)
    outside = ((c - x) ** 2).sum(-1, keepdim=True)[..., None] > light.radius ** 2
    e = _t(light.radiance, x) * (omega / l.shape[-2])
    return IncidentLight(l, torch.where(outside, e, torch.zeros_like(e)))


def sphere_chord(x: torch.Tensor, l: torch.Tensor, center: torch.Tensor,
                 radius: float) -> torch.Tensor:
    """Length ``[..., S, 1]`` of the ray ``x + t l`` (``t ≥ 0``) inside a sphere."""
    oc = (center - x)[..., None, :]
    b = (oc * l).sum(-1, keepdim=True)
    disc = b * b - ((oc * oc).sum(-1, keepdim=True) - radius * radius)
    root = torch.sqrt(disc.clamp_min(0.0))
    t0 = (b - root).clamp_min(0.0)
    t1 = b + root
    return torch.where(disc > 0, (t1 - t0).clamp_min(0.0), torch.zeros_like(disc))


def box_chord(x: torch.Tensor, l: torch.Tensor, center: torch.Tensor,
              half: torch.Tensor) -> torch.Tensor:
    """Length ``[..., S, 1]`` of the ray ``x + t l`` (``t ≥ 0``) inside an axis-aligned
    box ``center ± half`` (slab method)."""
    o = x[..., None, :]
    safe = torch.where(l.abs() < 1e-12, torch.full_like(l, 1e-12), l)
    inv = 1.0 / safe
    ta = (center - half - o) * inv
    tb = (center + half - o) * inv
    t0 = torch.minimum(ta, tb).amax(-1, keepdim=True).clamp_min(0.0)
    t1 = torch.maximum(ta, tb).amin(-1, keepdim=True)
    return (t1 - t0).clamp_min(0.0)


def _volume(light: BoxVolumeLight | SphereVolumeLight, x: torch.Tensor,
            samples: int) -> IncidentLight:
    c = _t(light.center, x)
    if isinstance(light, SphereVolumeLight):
        bound = float(light.radius)
        l, omega = _cone(x, c, bound, samples)
        chord = sphere_chord(x, l, c, bound)
    else:
        half = _t(light.half_size, x)
        bound = float(half.norm())
        l, omega = _cone(x, c, bound, samples)
        chord = box_chord(x, l, c, half)
    e = _t(light.emission, x) * (chord * (omega / l.shape[-2]))
    return IncidentLight(l, e)


def incident(light: Light, position: torch.Tensor,
             samples: int = DEFAULT_SAMPLES) -> IncidentLight:
    """The fixed sample set of ``light`` at ``position`` ``[..., 3]``.

    Args:
        samples: samples per shading point for area and volume lights (rounded to a
            square ``k²``); point and directional lights use one.
    Raises:
        TypeError: ambient lights (see :func:`ambient_radiance`) or unknown types.
    """
    if position.shape[-1:] != (3,):
        raise ValueError(f"position must be [..., 3], got {tuple(position.shape)}")
    if isinstance(light, PointLight):
        return _point(light, position)
    if isinstance(light, DirectionalLight):
        return _directional(light, position)
    if isinstance(light, RectangleLight):
        return _rectangle(light, position, samples)
    if isinstance(light, DiskLight):
        return _disk(light, position, samples)
    if isinstance(light, SphereLight):
        return _sphere(light, position, samples)
    if isinstance(light, BoxVolumeLight | SphereVolumeLight):
        return _volume(light, position, samples)
    raise TypeError(f"no incident samples for {type(light).__name__}; ambient light is added "
                    "by shade()")


def ambient_incident(light: AmbientLight, normal: torch.Tensor,
                     samples: int = DEFAULT_SAMPLES) -> IncidentLight:
    """A uniform environment of radiance ``L_a`` over the hemisphere of ``normal``
    ``[..., 3]`` (unit) as ``S`` stratified cosine-weighted samples (Malley's method on
    the concentric disk): ``l_j`` and ``E_j = π L_a / (S max(n·l_j, 10⁻⁴))``, so that
    ``Σ_j f_r E_j (n·l_j) → ∫ f_r L_a cos θ dω`` (Pharr et al., PBRT 13.6.3).

    Args:
        samples: rounded to a square ``k²`` as :func:`grid` does.
    """
    s, t = grid(samples, normal.dtype, normal.device)
    dx, dy = concentric_disk(s, t)
    dz = torch.sqrt((1.0 - dx * dx - dy * dy).clamp_min(1e-8))
    a, b = orthonormal_basis(normal)
    l = (dx[:, None] * a[..., None, :] + dy[:, None] * b[..., None, :]
         + dz[:, None] * normal[..., None, :])
    weight = (math.pi / s.shape[0]) / dz.clamp_min(1e-4)
    e = _t(light.radiance, normal) * weight[:, None]
    return IncidentLight(l, e.expand(*l.shape[:-1], e.shape[-1]))


def ambient_radiance(lights: Sequence[Light], like: torch.Tensor) -> torch.Tensor | None:
    """Sum ``[C]`` of the non-zero ambient lights' radiance, or None when there is none
    (so :func:`shade` skips the term)."""
    total = None
    for lt in lights:
        if isinstance(lt, AmbientLight) and not lt.is_zero:
            r = _t(lt.radiance, like)
            total = r if total is None else total + r
    return total


def _expand(x):
    """Parameters ``[..., C]`` get a sample axis ``[..., 1, C]`` (numbers and 1-D
    constants broadcast as they are)."""
    return x[..., None, :] if isinstance(x, torch.Tensor) and x.ndim >= 2 else x


def shade(brdf: Callable[..., torch.Tensor], params: dict, position: torch.Tensor,
          normal: torch.Tensor, view_dir: torch.Tensor, lights: Sequence[Light], *,
          geometric_normal: torch.Tensor | None = None, samples: int = DEFAULT_SAMPLES,
          diffuse: torch.Tensor | None = None, per_light: bool = False,
          ambient: str = "classic") -> torch.Tensor:
    """Reflected radiance ``[..., C]`` toward the viewer from any lights (no shadows).

    ``L_o = Σ_lights Σ_j f_r(n, l_j, v) E_j max(n·l_j, 0) + ambient term``, the ambient
    term being ``L_a · ρ_d`` (``ambient="classic"``, the lecture notes' and the real-time
    viewer's) or the uniform environment ``∫ f_r L_a cos θ dω`` over ``samples``
    cosine-weighted directions (``ambient="environment"``: Mitsuba's ``constant``
    emitter, what the fit assumes; :func:`ambient_incident`). Both agree for Lambert.
    A sample is dark where ``l_j`` or ``v`` is below ``geometric_normal`` (default: the
    shading normal), as in :func:`~invrender.shading.shade.shade_point_lights`.

    Args:
        brdf: a registered BRDF; params: its keyword arguments (tensors ``[..., C]`` or
            numbers; ``tangent``/``bitangent`` ``[..., 3]`` for anisotropic models).
        position, normal, view_dir: ``[..., 3]`` (unit normal and view direction).
        lights: any of :mod:`invrender.scene.lights`.
        samples: per area/volume light (see :func:`incident`).
        diffuse: ``[..., C]`` diffuse reflectance for the ambient term (skipped when
            None or when no ambient light is non-zero).
        per_light: return ``[..., K, C]`` (one per non-ambient light, ambient last if any).
        ambient: ``"classic"`` or ``"environment"`` (above).
    """
    if ambient not in ("classic", "environment"):
        raise ValueError(f"ambient must be 'classic' or 'environment', got {ambient!r}")
    for name, t in (("position", position), ("normal", normal), ("view_dir", view_dir)):
        if t.shape[-1:] != (3,):
            raise ValueError(f"{name} must be [..., 3], got {tuple(t.shape)}")
    ng = normal if geometric_normal is None else geometric_normal
    n = normal[..., None, :]
    v = view_dir[..., None, :]
    p = {k: _expand(t) for k, t in params.items()}
    view_ok = ((ng * view_dir).sum(-1, keepdim=True) > 0)[..., None, :]
    out = []
    for light in lights:
        if isinstance(light, AmbientLight):
            if ambient == "classic" or light.is_zero:
                continue
            inc = ambient_incident(light, ng, samples)
        else:
            inc = incident(light, position, samples)
        l = inc.direction
        f = brdf(n, l, v, **p)
        cos_l = (n * l).sum(-1, keepdim=True).clamp_min(0.0)
        above = ((ng[..., None, :] * l).sum(-1, keepdim=True) > 0) & view_ok
        rad = torch.where(above, f * inc.radiance * cos_l, torch.zeros_like(f))
        out.append(rad.sum(-2))
    amb = (ambient_radiance(lights, position) if diffuse is not None and ambient == "classic"
           else None)
    if amb is not None:
        d = diffuse * amb
        out.append(torch.where(view_ok[..., 0, :], d, torch.zeros_like(d)))
    if not out:
        return torch.zeros_like(position)
    return torch.stack(out, -2) if per_light else sum(out[1:], out[0])
