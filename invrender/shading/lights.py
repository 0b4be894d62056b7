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
- ambient: the classic ``L_a · ρ_d`` (the model's diffuse reflectance; the lecture
  notes' ambient term, :func:`ambient_radiance`, skipped when ``L_a = 0``), or
  :func:`ambient_incident`: the sample set of a uniform environment of
  radiance ``L_a`` (what Mitsuba's ``constant`` emitter is): stratified cosine-weighted
  directions about the normal, ``E_j = π L_a / (S cos θ_j)``, so that every model's
  glossy lobe sees it too (for a Lambertian surface both agree). The fit uses this one.

The sample sets are deterministic (a fixed ``k × k`` grid, ``k = round(√samples)``)
so the rendered image is a smooth function of every parameter (no noise in the loss).
:func:`gather_incident` concatenates the sets of all lights at a point and applies the
one horizon rule (:func:`horizon_mask`) and, when given, a shadow test (an
:data:`Occlusion`; :mod:`invrender.render.visibility` casts the rays); every sample
carries its distance to the emitter for that test.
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
    is_dark,
)
from invrender.shading.brdf import safe_normalize
from invrender.shading.settings import RenderSettings

__all__ = ["IncidentLight", "incident", "ambient_incident", "gather_incident", "horizon_mask",
           "ambient_radiance", "Occlusion", "grid",
           "orthonormal_basis", "DEFAULT_SAMPLES"]

DEFAULT_SAMPLES = 64


@dataclass
class IncidentLight:
    """Light arriving at ``[...]`` shading points from ``S`` samples.

    Attributes:
        direction: ``[..., S, 3]`` unit vectors toward the light.
        radiance: ``[..., S, C]`` weights ``E_j`` (see the module docstring).
        distance: ``[..., S, 1]`` distance along ``direction`` to the emitter (where a
            shadow ray ends; ``inf`` for directional and ambient light).
    """

    direction: torch.Tensor
    radiance: torch.Tensor
    distance: torch.Tensor

    @property
    def samples(self) -> int:
        return int(self.direction.shape[-2])


def _t(x, like: torch.Tensor) -> torch.Tensor:
    return torch.as_tensor(x, dtype=like.dtype, device=like.device)


def _infinity(x: torch.Tensor) -> torch.Tensor:
    """``[..., 1, 1]`` of ``inf`` (the distance to a light at infinity)."""
    return torch.full((*x.shape[:-1], 1, 1), math.inf, dtype=x.dtype, device=x.device)


def grid(samples: int, dtype=torch.float32, device=None, stratum: torch.Tensor | None = None,
         strata: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """Midpoints ``(s, t)`` ``[k²]`` of a ``k × k`` grid on the unit square,
    ``k = max(1, round(√samples))``.

    With ``stratum`` (``[...]`` int in ``[0, strata)``, ``strata = m²``) and ``k`` a
    multiple of ``m``: each point's share ``[..., (k/m)²]`` of an interleaved split
    (Keller & Heidrich 2001, "Interleaved sampling"), the cells ``(i, j)`` with
    ``(i mod m, j mod m) = divmod(stratum, m)``: ``m²`` points with different strata (a
    pixel's sub-pixel samples) hold every cell once between them, each spread over the
    whole square."""
    k = max(1, int(round(math.sqrt(samples))))
    m = math.isqrt(strata)
    if stratum is not None and m > 1 and m * m == strata and k % m == 0:
        c = torch.arange(0, k, m, dtype=dtype, device=device)
        a, b = torch.meshgrid(c, c, indexing="ij")
        row, col = (stratum // m).to(dtype)[..., None], (stratum % m).to(dtype)[..., None]
        return ((a.reshape(-1) + row + 0.5) / k, (b.reshape(-1) + col + 0.5) / k)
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
    return IncidentLight(l[..., None, :], e[..., None, :], torch.sqrt(d2)[..., None, :])


def _directional(light: DirectionalLight, x: torch.Tensor) -> IncidentLight:
    l = safe_normalize(-_t(light.direction, x)).expand(*x.shape[:-1], 3)
    e = _t(light.irradiance, x).expand(*x.shape[:-1], 3)
    return IncidentLight(l[..., None, :], e[..., None, :], _infinity(x))


def _area_points(x: torch.Tensor, y: torch.Tensor, normal: torch.Tensor, area: float,
                 radiance: torch.Tensor) -> IncidentLight:
    """Area sampling: ``y`` ``[S, 3]`` (or ``[..., S, 3]``) points on a one-sided
    emitter with ``normal``."""
    d = y - x[..., None, :]
    d2 = (d * d).sum(-1, keepdim=True).clamp_min(1e-12)
    l = d * torch.rsqrt(d2)
    cos_y = (-(l * normal).sum(-1, keepdim=True)).clamp_min(0.0)
    e = radiance * (cos_y * (area / y.shape[-2]) / d2)
    return IncidentLight(l, e, torch.sqrt(d2))


def _rectangle(light: RectangleLight, x: torch.Tensor, samples: int,
               split: tuple[torch.Tensor | None, int]) -> IncidentLight:
    s, t = grid(samples, x.dtype, x.device, *split)
    c, u, v = (_t(a, x) for a in (light.center, light.u_axis, light.v_axis))
    y = c + (2.0 * s - 1.0)[..., None] * u + (2.0 * t - 1.0)[..., None] * v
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


def _disk(light: DiskLight, x: torch.Tensor, samples: int,
          split: tuple[torch.Tensor | None, int]) -> IncidentLight:
    s, t = grid(samples, x.dtype, x.device, *split)
    dx, dy = concentric_disk(s, t)
    nrm = safe_normalize(_t(light.normal, x))
    a, b = orthonormal_basis(nrm)
    y = _t(light.center, x) + light.radius * (dx[..., None] * a + dy[..., None] * b)
    return _area_points(x, y, nrm, math.pi * light.radius ** 2, _t(light.radiance, x))


def _cone(x: torch.Tensor, center: torch.Tensor, radius: float, samples: int,
          split: tuple[torch.Tensor | None, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Stratified unit directions ``[..., S, 3]`` uniform in the cone from ``x`` around
    the sphere ``(center, radius)`` (the whole sphere of directions from inside it), and
    the cone's solid angle ``[..., 1, 1]``."""
    s, t = grid(samples, x.dtype, x.device, *split)
    oc = center - x
    d2 = (oc * oc).sum(-1, keepdim=True).clamp_min(1e-12)
    w = oc * torch.rsqrt(d2)
    sin2 = (radius * radius) / d2
    # sqrt of at least 1e-24: a finite gradient on the sphere itself (sin2 = 1) and for
    # a sphere too far to subtend an angle (cos_t = 1)
    cos_max = torch.where(sin2 < 1.0, torch.sqrt((1.0 - sin2).clamp_min(1e-24)),
                          -torch.ones_like(sin2))
    cos_t = 1.0 - s * (1.0 - cos_max)  # [..., S]
    sin_t = torch.sqrt((1.0 - cos_t * cos_t).clamp_min(1e-24))
    phi = 2.0 * math.pi * t
    a, b = orthonormal_basis(w)
    l = (sin_t * torch.cos(phi))[..., None] * a[..., None, :] + \
        (sin_t * torch.sin(phi))[..., None] * b[..., None, :] + cos_t[..., None] * w[..., None, :]
    omega = 2.0 * math.pi * (1.0 - cos_max)
    return l, omega[..., None]


def _sphere_entry(x: torch.Tensor, l: torch.Tensor, center: torch.Tensor,
                  radius: float) -> torch.Tensor:
    """Distance ``[..., S, 1]`` along ``l`` from ``x`` to where the ray enters the sphere
    (0 from inside; the closest approach where the ray misses it)."""
    oc = (center - x)[..., None, :]
    b = (oc * l).sum(-1, keepdim=True)
    disc = b * b - ((oc * oc).sum(-1, keepdim=True) - radius * radius)
    return (b - torch.sqrt(disc.clamp_min(0.0))).clamp_min(0.0)


def _sphere(light: SphereLight, x: torch.Tensor, samples: int,
            split: tuple[torch.Tensor | None, int]) -> IncidentLight:
    c = _t(light.center, x)
    l, omega = _cone(x, c, light.radius, samples, split)
    outside = ((c - x) ** 2).sum(-1, keepdim=True)[..., None] > light.radius ** 2
    e = _t(light.radiance, x) * (omega / l.shape[-2])
    e = torch.where(outside, e, torch.zeros_like(e)).expand(*l.shape[:-1], e.shape[-1])
    return IncidentLight(l, e, _sphere_entry(x, l, c, light.radius))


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
            samples: int, split: tuple[torch.Tensor | None, int]) -> IncidentLight:
    c = _t(light.center, x)
    if isinstance(light, SphereVolumeLight):
        bound = float(light.radius)
        l, omega = _cone(x, c, bound, samples, split)
        chord = sphere_chord(x, l, c, bound)
    else:
        half = _t(light.half_size, x)
        bound = float(half.norm())
        l, omega = _cone(x, c, bound, samples, split)
        chord = box_chord(x, l, c, half)
    e = _t(light.emission, x) * (chord * (omega / l.shape[-2]))
    return IncidentLight(l, e, _sphere_entry(x, l, c, bound))


def incident(light: Light, position: torch.Tensor, samples: int = DEFAULT_SAMPLES,
             stratum: torch.Tensor | None = None, strata: int = 1) -> IncidentLight:
    """The fixed sample set of ``light`` at ``position`` ``[..., 3]``.

    Args:
        samples: samples per shading point for area and volume lights (rounded to a
            square ``k²``); point and directional lights use one.
        stratum, strata: ``[...]`` each point's share of an interleaved split of the
            area and volume lights' samples (:func:`grid`; None: all of them).
    Raises:
        TypeError: ambient lights (see :func:`ambient_radiance`) or unknown types.
    """
    if position.shape[-1:] != (3,):
        raise ValueError(f"position must be [..., 3], got {tuple(position.shape)}")
    if isinstance(light, PointLight):
        return _point(light, position)
    if isinstance(light, DirectionalLight):
        return _directional(light, position)
    split = (stratum, strata)
    if isinstance(light, RectangleLight):
        return _rectangle(light, position, samples, split)
    if isinstance(light, DiskLight):
        return _disk(light, position, samples, split)
    if isinstance(light, SphereLight):
        return _sphere(light, position, samples, split)
    if isinstance(light, BoxVolumeLight | SphereVolumeLight):
        return _volume(light, position, samples, split)
    raise TypeError(f"no incident samples for {type(light).__name__}; ambient light is added "
                    "by shade()")


def ambient_incident(light: AmbientLight, normal: torch.Tensor,
                     samples: int = DEFAULT_SAMPLES, stratum: torch.Tensor | None = None,
                     strata: int = 1) -> IncidentLight:
    """A uniform environment of radiance ``L_a`` over the hemisphere of ``normal``
    ``[..., 3]`` (unit) as ``S`` stratified cosine-weighted samples (Malley's method on
    the concentric disk): ``l_j`` and ``E_j = π L_a / (S max(n·l_j, 10⁻⁴))``, so that
    ``Σ_j f_r E_j (n·l_j) → ∫ f_r L_a cos θ dω`` (Pharr et al., PBRT 13.6.3).

    Args:
        samples: rounded to a square ``k²`` as :func:`grid` does.
        stratum, strata: each point's share of an interleaved split (:func:`grid`).
    """
    s, t = grid(samples, normal.dtype, normal.device, stratum, strata)
    dx, dy = concentric_disk(s, t)
    dz = torch.sqrt((1.0 - dx * dx - dy * dy).clamp_min(1e-8))
    a, b = orthonormal_basis(normal)
    l = (dx[..., None] * a[..., None, :] + dy[..., None] * b[..., None, :]
         + dz[..., None] * normal[..., None, :])
    weight = (math.pi / s.shape[-1]) / dz.clamp_min(1e-4)
    e = _t(light.radiance, normal) * weight[..., None]
    return IncidentLight(l, e.expand(*l.shape[:-1], e.shape[-1]),
                         _infinity(normal).expand(*l.shape[:-1], 1))


def ambient_radiance(lights: Sequence[Light], like: torch.Tensor) -> torch.Tensor | None:
    """Sum ``[C]`` of the non-zero ambient lights' radiance, or None when there is none
    (so :func:`shade` skips the term)."""
    total = None
    for lt in lights:
        if isinstance(lt, AmbientLight) and not is_dark(lt):
            r = _t(lt.radiance, like)
            total = r if total is None else total + r
    return total


#: ``occlusion(position [N, 3], incident) -> [N, S, 1]`` visibility in ``[0, 1]`` of each
#: sample toward the light (a shadow test; see :mod:`invrender.render.visibility`).
Occlusion = Callable[[torch.Tensor, IncidentLight], torch.Tensor]


def horizon_mask(normal: torch.Tensor, direction: torch.Tensor,
                 face_normal: torch.Tensor | None = None) -> torch.Tensor:
    """The one horizon rule: ``[..., S, 1]`` True where the light sample may reach the
    point, i.e. ``l`` is above the interpolated (unmapped) ``normal [..., 3]`` (Mitsuba's
    ``normalmap`` keeps light only on the same side of the shading normal and the mapped
    one; the BRDF then clamps against the mapped one) and, with ``face_normal``, above
    the triangle's plane (a closed mesh blocks a shadow ray that enters it)."""
    ok = (normal[..., None, :] * direction).sum(-1, keepdim=True) > 0
    if face_normal is not None:
        ok = ok & ((face_normal[..., None, :] * direction).sum(-1, keepdim=True) > 0)
    return ok


def gather_incident(lights: Sequence[Light], position: torch.Tensor, normal: torch.Tensor,
                    settings: RenderSettings, *, face_normal: torch.Tensor | None = None,
                    occlusion: Occlusion | None = None,
                    stratum: torch.Tensor | None = None, strata: int = 1) -> IncidentLight:
    """Every light's sample set at ``position [N, 3]``, concatenated ``[N, K, ·]``, with
    the horizon rule (:func:`horizon_mask`) and ``occlusion`` applied to the weights.

    Args:
        normal: ``[N, 3]`` unit interpolated surface normal.
        settings: the sample counts per area/volume and ambient light, and the ambient
            convention: ``"environment"`` (ambient lights as :func:`ambient_incident`)
            or ``"classic"`` (ambient lights are left out: the caller adds ``L_a · ρ_d``,
            :func:`ambient_radiance`).
        face_normal: ``[N, 3]`` unit geometric normal (see :func:`horizon_mask`).
        occlusion: shadow test of the samples (None: nothing but the horizon occludes).
        stratum, strata: ``[N]`` each point's sub-pixel sample in ``[0, strata)``
            (``strata = s²`` of its G-buffer): with ``settings.interleaved_lights`` the
            area, volume and environment lights' samples are split over a pixel's
            sub-pixel samples (:func:`grid`).
    Returns:
        ``K = 0`` samples when no light contributes a sample set (lights that emit
        nothing contribute none).
    """
    parts = []
    strata = strata if settings.interleaved_lights else 1
    for light in lights:
        if is_dark(light):
            continue
        if isinstance(light, AmbientLight):
            if settings.ambient == "classic":
                continue
            parts.append(ambient_incident(light, normal, settings.ambient_samples, stratum,
                                          strata))
        else:
            parts.append(incident(light, position, settings.light_samples, stratum, strata))
    if not parts:
        z = position.new_zeros(*position.shape[:-1], 0, 3)
        return IncidentLight(z, z, z[..., :1])
    inc = IncidentLight(*(torch.cat([getattr(p, k) for p in parts], -2)
                          for k in ("direction", "radiance", "distance")))
    lit = horizon_mask(normal, inc.direction, face_normal).to(inc.radiance.dtype)
    if occlusion is not None:
        lit = lit * occlusion(position, inc)
    return IncidentLight(inc.direction, inc.radiance * lit, inc.distance)
