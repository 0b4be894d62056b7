"""Classic local illumination models: Lambert, Phong, Blinn-Phong (classic OpenGL and
energy-normalised forms) and Oren-Nayar (full and qualitative).

All are pure functions of unit vectors ``n, l, v`` ``[..., 3]`` (normal, to-light,
to-viewer) and parameters that broadcast against ``[..., 1]``; they return ``f_r``
``[..., C]`` (shading multiplies by ``max(n·l, 0)``) and are zero where ``n·l ≤ 0`` or
``n·v ≤ 0``. The numerical guards are those of :mod:`invrender.shading.terms`.

A lobe whose weight is the Python number 0 (``specular=0.0``) is not evaluated.
"""

from __future__ import annotations

import math

import torch

from invrender.shading.brdf import COS_EPS, half_safe
from invrender.shading.terms import angle_between, dot, is_zero, safe_normalize, safe_pow

__all__ = ["lambert", "phong", "phong_normalized", "blinn_phong", "blinn_phong_normalized",
           "oren_nayar", "oren_nayar_qualitative", "shininess_from_gloss"]


def _zero_outside(f: torch.Tensor, cos_l: torch.Tensor, cos_v: torch.Tensor) -> torch.Tensor:
    front = (cos_l > 0) & (cos_v > 0)
    return torch.where(front, f, torch.zeros_like(f))


def _diffuse(albedo, like: torch.Tensor) -> torch.Tensor:
    """``albedo/π`` broadcast against ``like`` (0 when ``albedo`` is skipped)."""
    if is_zero(albedo):
        return torch.zeros_like(like)
    return albedo * (1.0 / math.pi) + torch.zeros_like(like)


def shininess_from_gloss(gloss: torch.Tensor, max_shininess: float = 1e4) -> torch.Tensor:
    """Phong exponent from a gloss map in ``[0, 1]``: ``n = max_shininess^gloss``
    (``gloss = 0`` → 1, ``gloss = 1`` → ``max_shininess``), the exponential encoding
    that gives a gloss map even perceptual steps."""
    return torch.exp(gloss.clamp(0.0, 1.0) * math.log(max_shininess))


@half_safe
def lambert(n: torch.Tensor, l: torch.Tensor, v: torch.Tensor,
            albedo: torch.Tensor) -> torch.Tensor:
    """Lambertian diffuse reflection (Lambert 1760): ``f = albedo/π``.

    Args:
        n, l, v: ``[..., 3]`` unit vectors; albedo: ``[..., C]``.
    Returns:
        ``[..., C]``; Mitsuba 3's ``diffuse``.
    """
    cos_l, cos_v = dot(n, l), dot(n, v)
    return _zero_outside(_diffuse(albedo, cos_l), cos_l, cos_v)


def _phong_family(n, l, v, albedo, specular, shininess, half_vector: bool,
                  normalized: bool) -> torch.Tensor:
    cos_l, cos_v = dot(n, l), dot(n, v)
    f = _diffuse(albedo, cos_l)
    if not is_zero(specular):
        if half_vector:
            h = safe_normalize(l + v)
            c = dot(n, h)
        else:
            # R = −L + 2 (L·N) N, so R·V = 2 (L·N)(N·V) − L·V.
            c = 2.0 * cos_l * cos_v - dot(l, v)
        # ≤ 1 for unit vectors; clamped so that rounded (e.g. bfloat16) inputs cannot
        # raise a cosine slightly above 1 to the power 10⁴.
        lobe = safe_pow(c.clamp_max(1.0), shininess)
        if normalized:
            norm = (shininess + 8.0) / (8.0 * math.pi) if half_vector else \
                (shininess + 2.0) / (2.0 * math.pi)
            f = f + specular * norm * lobe
        else:
            f = f + specular * lobe / (math.pi * cos_l.clamp_min(COS_EPS))
    return _zero_outside(f, cos_l, cos_v)


@half_safe
def phong(n: torch.Tensor, l: torch.Tensor, v: torch.Tensor, albedo: torch.Tensor,
          specular: torch.Tensor | float, shininess: torch.Tensor | float) -> torch.Tensor:
    """Phong's model in the classic OpenGL form of the lecture notes (Phong 1975):

    ``L_o = E · (k_d (N·L) + k_s max(R·V, 0)^n) / π`` with ``R = −L + 2(L·N)N``, i.e.

    ``f = k_d/π + k_s max(R·V, 0)^n / (π (N·L))``.

    The fixed-function specular term carries no ``N·L`` factor, so ``f`` divides by it
    (clamped at ``COS_EPS``); the common factor ``1/π`` makes ``k_d`` the albedo of a
    Lambertian surface while keeping OpenGL's diffuse/specular ratio. Not reciprocal
    and not energy conserving (use :func:`phong_normalized` to fit physically).

    Args:
        albedo (``k_d``, diffuse map), specular (``k_s``, specular map): ``[..., C]``;
        shininess (``n``, gloss map via :func:`shininess_from_gloss`): ``[..., 1]``.
    """
    return _phong_family(n, l, v, albedo, specular, shininess, False, False)


@half_safe
def phong_normalized(n: torch.Tensor, l: torch.Tensor, v: torch.Tensor, albedo: torch.Tensor,
                     specular: torch.Tensor | float,
                     shininess: torch.Tensor | float) -> torch.Tensor:
    """Energy-normalised (modified) Phong (Lewis 1994; Lafortune & Willems 1994):

    ``f = k_d/π + k_s (n + 2)/(2π) max(R·V, 0)^n``, ``R = −L + 2(L·N)N``.

    Reciprocal; the directional albedo is at most ``k_d + k_s`` (equality for the
    lobe at normal incidence), so ``k_d + k_s ≤ 1`` conserves energy.
    """
    return _phong_family(n, l, v, albedo, specular, shininess, False, True)


@half_safe
def blinn_phong(n: torch.Tensor, l: torch.Tensor, v: torch.Tensor, albedo: torch.Tensor,
                specular: torch.Tensor | float, shininess: torch.Tensor | float) -> torch.Tensor:
    """Blinn-Phong in the classic OpenGL form (Blinn 1977), half vector
    ``H = (L + V)/|L + V|``:

    ``f = k_d/π + k_s max(N·H, 0)^n / (π (N·L))`` (see :func:`phong` for the factors).
    """
    return _phong_family(n, l, v, albedo, specular, shininess, True, False)


@half_safe
def blinn_phong_normalized(n: torch.Tensor, l: torch.Tensor, v: torch.Tensor,
                           albedo: torch.Tensor, specular: torch.Tensor | float,
                           shininess: torch.Tensor | float) -> torch.Tensor:
    """Energy-normalised Blinn-Phong (Akenine-Möller, Haines & Hoffman, *Real-Time
    Rendering* 3e, eq. 7.49):

    ``f = k_d/π + k_s (n + 8)/(8π) max(N·H, 0)^n``.

    Reciprocal. ``(n + 8)/(8π)`` is the usual approximate normalisation: at normal
    incidence the lobe's albedo is ``(n + 8)/(8π) · 2π ∫ cos^n(θ/2) cos θ sin θ dθ``,
    slightly above ``k_s`` for large ``n`` (see the white-furnace test).
    """
    return _phong_family(n, l, v, albedo, specular, shininess, True, True)


def _oren_nayar_angles(n, l, v):
    cos_l, cos_v = dot(n, l), dot(n, v)
    theta_i = angle_between(n, l)
    theta_r = angle_between(n, v)
    alpha = torch.maximum(theta_i, theta_r)
    beta = torch.minimum(theta_i, theta_r)
    # cos(φ_r − φ_i) from the projections on the tangent plane (0 where one vanishes).
    lt = safe_normalize(l - n * cos_l)
    vt = safe_normalize(v - n * cos_v)
    cos_phi = dot(lt, vt).clamp(-1.0, 1.0)
    return cos_l, cos_v, alpha, beta, cos_phi


def _tan(x: torch.Tensor) -> torch.Tensor:
    return torch.sin(x) / torch.cos(x).clamp_min(COS_EPS)


@half_safe
def oren_nayar(n: torch.Tensor, l: torch.Tensor, v: torch.Tensor, albedo: torch.Tensor,
               sigma: torch.Tensor | float) -> torch.Tensor:
    """The full Oren-Nayar model for rough diffuse surfaces (Oren & Nayar 1994,
    "Generalization of Lambert's reflectance model", eqs. 27-30 with the
    interreflection term), with ``α = max(θ_i, θ_r)``, ``β = min(θ_i, θ_r)``, albedo
    ``ρ`` and roughness ``σ`` (standard deviation of the facet slope angle, radians):

    ``C1 = 1 − 0.5 σ²/(σ² + 0.33)``,
    ``C2 = 0.45 σ²/(σ² + 0.09) · (sin α`` if ``cos(φ_r − φ_i) ≥ 0`` else
    ``sin α − (2β/π)³)``, ``C3 = 0.125 σ²/(σ² + 0.09) (4αβ/π²)²``,

    ``f = ρ/π [C1 + cos(φ_r − φ_i) C2 tan β + (1 − |cos(φ_r − φ_i)|) C3 tan((α + β)/2)]
    + 0.17 ρ²/π σ²/(σ² + 0.13) [1 − cos(φ_r − φ_i)(2β/π)²]``.

    ``σ = 0`` is Lambert. Reciprocal. Tangents are ``sin/max(cos, COS_EPS)``; ``f`` is
    clamped at 0 (the fit of the paper goes slightly negative for ``σ ≳ 0.7`` at
    grazing, opposite azimuths).

    Args:
        albedo: ``[..., C]``; sigma: ``[..., 1]`` radians.
    """
    cos_l, cos_v, a, b, cos_phi = _oren_nayar_angles(n, l, v)
    s2 = sigma * sigma
    c1 = 1.0 - 0.5 * s2 / (s2 + 0.33)
    k2 = 0.45 * s2 / (s2 + 0.09)
    two_b_pi = 2.0 * b / math.pi
    c2 = torch.where(cos_phi >= 0, k2 * torch.sin(a), k2 * (torch.sin(a) - two_b_pi ** 3))
    c3 = 0.125 * s2 / (s2 + 0.09) * (4.0 * a * b / (math.pi * math.pi)) ** 2
    l1 = c1 + cos_phi * c2 * _tan(b) + (1.0 - cos_phi.abs()) * c3 * _tan(0.5 * (a + b))
    l2 = 0.17 * s2 / (s2 + 0.13) * (1.0 - cos_phi * two_b_pi ** 2)
    f = albedo / math.pi * l1 + albedo * albedo / math.pi * l2
    # Guard: for σ ≳ 0.7 the C2 term drives f slightly below 0 at grazing, opposite
    # azimuths (e.g. −0.015 at σ = 1.5, ρ = 0.5); clamped at 0.
    return _zero_outside(f.clamp_min(0.0), cos_l, cos_v)


@half_safe
def oren_nayar_qualitative(n: torch.Tensor, l: torch.Tensor, v: torch.Tensor,
                           albedo: torch.Tensor, sigma: torch.Tensor | float) -> torch.Tensor:
    """The qualitative Oren-Nayar model (Oren & Nayar 1994, eq. 30):

    ``f = ρ/π (A + B max(0, cos(φ_r − φ_i)) sin α tan β)``,
    ``A = 1 − 0.5 σ²/(σ² + 0.33)``, ``B = 0.45 σ²/(σ² + 0.09)``. Reciprocal.
    """
    cos_l, cos_v, a, b, cos_phi = _oren_nayar_angles(n, l, v)
    s2 = sigma * sigma
    big_a = 1.0 - 0.5 * s2 / (s2 + 0.33)
    big_b = 0.45 * s2 / (s2 + 0.09)
    f = albedo / math.pi * (big_a + big_b * cos_phi.clamp_min(0.0) * torch.sin(a) * _tan(b))
    return _zero_outside(f, cos_l, cos_v)
