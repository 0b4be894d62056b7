"""Building blocks of the BRDFs: guarded elementwise maths, microfacet distributions
``D``, shadowing-masking ``G`` and Fresnel ``F`` terms, and the half-precision guard.

Numerical guards (documented once here, used by every model):

- **Clamped cosines**: a cosine that divides is clamped to ``COS_EPS`` first; a cosine
  that only multiplies is clamped at 0. Every model is zero where ``n·l ≤ 0`` or
  ``n·v ≤ 0`` (selected with ``torch.where`` on the *unclamped* cosine), and the
  branch that is not selected is itself finite, so no ``0 · inf`` reaches a gradient.
- **Safe normalise / safe sqrt**: :func:`safe_normalize` adds an epsilon under the
  root (finite at ``x = 0``, e.g. ``l = −v`` or a zero-length input);
  :func:`safe_sqrt` clamps its argument at ``TINY`` and returns 0 below it, so its
  gradient is bounded by ``0.5/√TINY``.
- **Roughness floor**: every microfacet ``α`` is clamped at ``ALPHA_MIN`` (``1e-4``),
  so ``D`` stays finite (``≤ 1/(π α²) ≈ 3·10⁷``) at roughness 0.
- **Powers**: ``x^n`` is ``exp(n · log(max(x, TINY)))`` masked to 0 where ``x ≤ 0``,
  finite in value and gradient (in ``x`` and ``n``) for shininess up to ``10⁴`` and more.
- **Angles** come from ``atan2(|a × b|, a·b)``, never ``acos`` (whose gradient is
  infinite at 0).
- **Half precision**: :func:`half_safe` evaluates a BRDF in float32 when any input is
  float16/bfloat16 and casts the result back clamped to the finite range of the
  type; the gradients on the way back are clamped the same way.

References for the terms are given in each docstring.
"""

from __future__ import annotations

import math

import torch

from invrender.shading.brdf import (
    ALPHA_MIN,
    COS_EPS,
    TINY,
    _dot,
    half_safe,
    safe_normalize,
    safe_sqrt,
)

DISTRIBUTIONS = ("beckmann", "ggx", "gaussian")
GEOMETRIES = ("vcavity", "smith", "smith_correlated")
FRESNELS = ("none", "schlick", "dielectric", "conductor")

__all__ = ["COS_EPS", "ALPHA_MIN", "TINY", "dot", "safe_normalize", "safe_sqrt", "safe_pow",
           "angle_between", "half_safe", "is_zero", "beckmann_d", "ggx_d_aniso",
           "gaussian_d", "gaussian_norm", "distribution", "smith_g1", "smith_lambda",
           "vcavity_g", "shadowing", "fresnel_schlick", "fresnel_dielectric",
           "fresnel_conductor", "DISTRIBUTIONS", "GEOMETRIES", "FRESNELS"]


def dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a · b`` over the last axis, kept: ``[..., 3] × [..., 3] → [..., 1]``."""
    return _dot(a, b)


def safe_pow(x: torch.Tensor, n: torch.Tensor | float) -> torch.Tensor:
    """``max(x, 0)^n`` as ``exp(n·log(max(x, TINY)))``, 0 where ``x ≤ 0``; finite value
    and gradients in ``x`` and ``n`` (``n ≥ 0``)."""
    xc = x.clamp_min(TINY)
    return torch.where(x > 0, torch.exp(n * torch.log(xc)), torch.zeros_like(xc))


def angle_between(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Angle ``[..., 1]`` in ``[0, π]`` between ``a`` and ``b`` as
    ``atan2(|a × b|, a·b)`` (accurate near 0 and π, finite gradient)."""
    c = torch.linalg.cross(a, b, dim=-1)
    s = safe_sqrt((c * c).sum(-1, keepdim=True))
    return torch.atan2(s, dot(a, b))


def is_zero(x) -> bool:
    """True for a Python number equal to 0 or ``None``: the lobe it weights is skipped
    (a tensor is never skipped, so shapes and compiled graphs stay fixed)."""
    return x is None or (isinstance(x, int | float) and not isinstance(x, bool) and x == 0)


# --------------------------------------------------------------------------- distributions
def beckmann_d(cos_h: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """Beckmann distribution (Beckmann & Spizzichino 1963; Walter et al. 2007, eq. 25):

    ``D(h) = exp(−tan²θ_h / α²) / (π α² cos⁴θ_h)`` for ``n·h > 0``, else 0.
    ``tan²θ_h = (1 − cos²)/cos²`` with the cosine clamped at ``COS_EPS``.
    """
    c = cos_h.clamp_min(COS_EPS)
    c2 = c * c
    a2 = alpha * alpha
    tan2 = ((1.0 - c2) / c2).clamp_min(0.0)
    d = torch.exp(-tan2 / a2) / (math.pi * a2 * c2 * c2)
    return torch.where(cos_h > 0, d, torch.zeros_like(d))


def ggx_d_aniso(hx: torch.Tensor, hy: torch.Tensor, hz: torch.Tensor, alpha_x: torch.Tensor,
                alpha_y: torch.Tensor) -> torch.Tensor:
    """Anisotropic GGX (Walter et al. 2007; Heitz 2014, eq. 85) in the local frame:
    ``D = 1 / (π αx αy ((hx/αx)² + (hy/αy)² + hz²)²)`` for ``hz > 0``."""
    s = (hx / alpha_x) ** 2 + (hy / alpha_y) ** 2 + hz * hz
    d = 1.0 / (math.pi * alpha_x * alpha_y * s.clamp_min(TINY) ** 2)
    return torch.where(hz > 0, d, torch.zeros_like(d))


# Gauss-Legendre nodes/weights on [0, 1] for the Gaussian distribution's normalisation.
_GL_N = 24


def _gauss_legendre() -> tuple[list[float], list[float]]:
    import numpy as np

    x, w = np.polynomial.legendre.leggauss(_GL_N)
    return [float(0.5 * (xi + 1.0)) for xi in x], [float(0.5 * wi) for wi in w]


GL_NODES, GL_WEIGHTS = _gauss_legendre()
GAUSSIAN_CUTOFF = 6.0  # the integrand is below e^-36 past 6 m


def gaussian_norm(m: torch.Tensor) -> torch.Tensor:
    """Normalisation of the Gaussian distribution,
    ``Z(m) = 2π ∫₀^{π/2} exp(−(θ/m)²) cos θ sin θ dθ``, so that ``∫ D cos θ_h dω = 1``.

    Computed with 24-point Gauss-Legendre on ``[0, b]``, ``b = min(π/2, 6m)``
    (relative error below 1e-9 for ``m`` in ``[1e-4, 1]``; tested against a dense
    trapezoid rule).
    """
    b = torch.clamp(GAUSSIAN_CUTOFF * m, max=0.5 * math.pi)
    total = torch.zeros_like(m)
    for x, w in zip(GL_NODES, GL_WEIGHTS, strict=True):
        t = b * x
        total = total + w * torch.exp(-(t / m) ** 2) * torch.sin(2.0 * t) * 0.5
    return 2.0 * math.pi * b * total


def gaussian_d(theta_h: torch.Tensor, cos_h: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """Gaussian microfacet distribution in the angle ``θ_h`` between ``n`` and ``h``
    (Cook & Torrance 1982, eq. 7 "D = c·exp(−(α/m)²)", with ``c = 1/Z(m)`` from
    :func:`gaussian_norm` so that it is a normalised microfacet distribution):

    ``D(h) = exp(−(θ_h/m)²) / Z(m)`` for ``n·h > 0``, else 0.
    """
    d = torch.exp(-(theta_h / m) ** 2) / gaussian_norm(m)
    return torch.where(cos_h > 0, d, torch.zeros_like(d))


def distribution(kind: str, cos_h: torch.Tensor, theta_h: torch.Tensor | None,
                 alpha: torch.Tensor) -> torch.Tensor:
    """``D`` by name: ``beckmann`` | ``ggx`` | ``gaussian`` (isotropic, ``α`` floored)."""
    from invrender.shading.brdf import ggx_d

    if kind == "beckmann":
        return beckmann_d(cos_h, alpha)
    if kind == "ggx":
        return ggx_d(cos_h, alpha)
    if kind == "gaussian":
        if theta_h is None:
            raise ValueError("the gaussian distribution needs theta_h")
        return gaussian_d(theta_h, cos_h, alpha)
    raise ValueError(f"unknown microfacet distribution {kind!r}; known: {DISTRIBUTIONS}")


# --------------------------------------------------------------------------- shadowing
def _tan2(cos_w: torch.Tensor) -> torch.Tensor:
    c = cos_w.clamp_min(COS_EPS)
    c2 = c * c
    return ((1.0 - c2) / c2).clamp_min(0.0)


def smith_g1(kind: str, cos_w: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """Smith masking ``G1(w)`` for ``n·w > 0`` (0 otherwise; the microfacet side check
    ``w·h > 0`` always holds for reflection with both directions above):

    - ``ggx``: ``2 / (1 + √(1 + α² tan²θ))`` (Walter et al. 2007, eq. 34);
    - ``beckmann``: Walter et al.'s rational approximation (eq. 27) with
      ``a = 1/(α tan θ)``: ``(3.535a + 2.181a²)/(1 + 2.276a + 2.577a²)`` for
      ``a < 1.6``, else 1 — the form Mitsuba 3 evaluates (< 0.35 % from the exact
      ``1/(1 + Λ)``).
    """
    t2 = _tan2(cos_w)
    if kind == "ggx":
        g = 2.0 / (1.0 + torch.sqrt(1.0 + alpha * alpha * t2))
    elif kind == "beckmann":
        # a = 1/(α tanθ); written as a² = 1/(α² tan²θ) with the zero-tangent case → a large.
        a = torch.rsqrt((alpha * alpha * t2).clamp_min(TINY))
        g = torch.where(a >= 1.6, torch.ones_like(a),
                        (3.535 * a + 2.181 * a * a) / (1.0 + 2.276 * a + 2.577 * a * a))
    else:
        raise ValueError(f"Smith shadowing is defined here for 'ggx' and 'beckmann', not {kind!r}")
    return torch.where(cos_w > 0, g, torch.zeros_like(g))


def smith_lambda(kind: str, cos_w: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """Smith's ``Λ(w)`` with ``G1 = 1/(1 + Λ)`` (Heitz 2014, eqs. 72 and 86):
    GGX ``(−1 + √(1 + α² tan²θ))/2``; Beckmann ``1/G1 − 1`` of the rational
    approximation above (consistent with the separable form)."""
    if kind == "ggx":
        t2 = _tan2(cos_w)
        return 0.5 * (torch.sqrt(1.0 + alpha * alpha * t2) - 1.0)
    g1 = smith_g1(kind, cos_w.clamp_min(COS_EPS), alpha)
    return 1.0 / g1.clamp_min(TINY) - 1.0


def vcavity_g(cos_l: torch.Tensor, cos_v: torch.Tensor, cos_h: torch.Tensor,
              l_dot_h: torch.Tensor) -> torch.Tensor:
    """Cook-Torrance V-cavity shadowing-masking (Cook & Torrance 1982, eq. 4;
    Torrance & Sparrow 1967): ``G = min(1, 2(n·h)(n·v)/(v·h), 2(n·h)(n·l)/(l·h))``
    (``v·h = l·h`` for the half vector)."""
    lh = l_dot_h.clamp_min(COS_EPS)
    two = 2.0 * cos_h.clamp_min(0.0) / lh
    g = torch.minimum(torch.ones_like(two), torch.minimum(two * cos_v.clamp_min(0.0),
                                                          two * cos_l.clamp_min(0.0)))
    return g


def shadowing(kind: str, dist: str, cos_l: torch.Tensor, cos_v: torch.Tensor,
              cos_h: torch.Tensor, l_dot_h: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """``G(l, v)`` by name:

    - ``vcavity``: :func:`vcavity_g` (any ``D``);
    - ``smith``: separable ``G1(l)·G1(v)`` (Walter et al. 2007, eq. 23);
    - ``smith_correlated``: height-correlated ``1/(1 + Λ(l) + Λ(v))`` (Heitz 2014,
      eq. 99).

    Smith forms need the distribution's ``Λ``: defined for ``ggx`` and ``beckmann``.
    """
    if kind == "vcavity":
        return vcavity_g(cos_l, cos_v, cos_h, l_dot_h)
    if dist not in ("ggx", "beckmann"):
        raise ValueError(f"Smith shadowing needs a distribution with a closed-form Λ "
                         f"('ggx' or 'beckmann'), not {dist!r}; use 'vcavity'")
    if kind == "smith":
        return smith_g1(dist, cos_l, alpha) * smith_g1(dist, cos_v, alpha)
    if kind == "smith_correlated":
        g = 1.0 / (1.0 + smith_lambda(dist, cos_l, alpha) + smith_lambda(dist, cos_v, alpha))
        return torch.where((cos_l > 0) & (cos_v > 0), g, torch.zeros_like(g))
    raise ValueError(f"unknown shadowing term {kind!r}; known: {GEOMETRIES}")


# --------------------------------------------------------------------------- Fresnel
def schlick_weight(c: torch.Tensor) -> torch.Tensor:
    """``(1 − c)⁵`` with ``c`` clamped into ``[0, 1]`` (Schlick 1994)."""
    m = (1.0 - c).clamp(0.0, 1.0)
    m2 = m * m
    return m2 * m2 * m


def fresnel_schlick(f0: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """Schlick's approximation ``F = F0 + (1 − F0)(1 − cos)⁵`` (Schlick 1994, eq. 24)."""
    return f0 + (1.0 - f0) * schlick_weight(c)


def fresnel_dielectric(c: torch.Tensor, eta: torch.Tensor | float) -> torch.Tensor:
    """Unpolarised Fresnel reflectance of a dielectric interface, light arriving from
    outside at ``cos θ_i = c ≥ 0``, relative index ``η = n_t/n_i`` (Born & Wolf;
    Walter et al. 2007, eq. 22 in the ``(g − c)/(g + c)`` form):

    ``g² = η² − 1 + c²``; ``F = ½ ((g − c)/(g + c))² (1 + ((c(g + c) − 1)/(c(g − c) + 1))²)``,
    ``F = 1`` under total internal reflection (``g² ≤ 0``, only for ``η < 1``).
    """
    c = c.clamp(0.0, 1.0)
    g2 = eta * eta - 1.0 + c * c
    g = safe_sqrt(g2)
    a = (g - c) / (g + c).clamp_min(TINY)
    b = (c * (g + c) - 1.0) / (c * (g - c) + 1.0).clamp_min(TINY)
    f = 0.5 * a * a * (1.0 + b * b)
    return torch.where(g2 > 0, f, torch.ones_like(f))


def fresnel_conductor(c: torch.Tensor, eta: torch.Tensor | float,
                      k: torch.Tensor | float) -> torch.Tensor:
    """Unpolarised Fresnel reflectance of a conductor with complex index ``η + i k``
    at ``cos θ_i = c`` (exact; Moeller, *Optics* 1988, as in Mitsuba 3's
    ``fresnel_conductor``; Pharr et al., PBRT 3e §8.2.1):

    ``t = η² − k² − sin²θ``, ``a²+b² = √(t² + 4η²k²)``, ``a = √(½(a²+b² + t))``,
    ``R_s = (a²+b² + cos² − 2a cos)/(a²+b² + cos² + 2a cos)``,
    ``R_p = R_s ((a²+b²) cos² + sin⁴ − 2a cos sin²)/((a²+b²) cos² + sin⁴ + 2a cos sin²)``,
    ``F = (R_s + R_p)/2``.
    """
    c = c.clamp(0.0, 1.0)
    c2 = c * c
    s2 = 1.0 - c2
    s4 = s2 * s2
    t1 = eta * eta - k * k - s2
    a2pb2 = safe_sqrt(t1 * t1 + 4.0 * eta * eta * k * k)
    a = safe_sqrt(0.5 * (a2pb2 + t1))
    term1 = a2pb2 + c2
    term2 = 2.0 * c * a
    rs = (term1 - term2) / (term1 + term2).clamp_min(TINY)
    term3 = a2pb2 * c2 + s4
    term4 = term2 * s2
    rp = rs * (term3 - term4) / (term3 + term4).clamp_min(TINY)
    return 0.5 * (rs + rp)
