"""Every shading model: registry and ModelSpecs, closed-form values, the terms skipped
for zero weights, reciprocity, ``f ≥ 0``, and the white furnace (directional albedo).

The directional albedo ``a(v) = ∫ f_r(l, v) cos θ_l dω`` is estimated with a stratified
midpoint rule over ``(θ, φ)`` (deterministic; Lambert comes out at 1 to 1e-5).
"""

from __future__ import annotations

import math

import pytest
import torch

import invrender.shading as S
from invrender.bench.stability import param_sets, stress_directions
from invrender.shading import terms
from invrender.shading.models import MODELS, Material, get_model

F64 = torch.float64
NONRECIPROCAL = {"phong", "blinn_phong"}


def unit(x: torch.Tensor) -> torch.Tensor:
    return x / x.norm(dim=-1, keepdim=True)


def random_pairs(n: int, seed: int = 0, upper: bool = True):
    g = torch.Generator().manual_seed(seed)
    l = unit(torch.randn(n, 3, generator=g, dtype=F64))
    v = unit(torch.randn(n, 3, generator=g, dtype=F64))
    if upper:
        l[:, 2] = l[:, 2].abs()
        v[:, 2] = v[:, 2].abs()
    nrm = torch.tensor([0.0, 0.0, 1.0], dtype=F64).expand(n, 3)
    return nrm, l, v


def default_args(spec, m: int, dtype=F64, **over) -> dict:
    args = {p.name: torch.full((m, p.channels), float(over.get(p.name, p.default)), dtype=dtype)
            for p in spec.params}
    args.update({k: over.get(k, v) for k, v in spec.constants.items()})
    if spec.needs_tangent:
        args["tangent"] = torch.tensor([1.0, 0.0, 0.0], dtype=dtype).expand(m, 3)
    return args


def test_every_brdf_has_a_model_spec_and_the_fit_interface_works():
    """``spec.brdf(n, l, v, **maps, **constants)`` with ``n, l, v`` ``[N, K, 3]`` and
    maps ``[N, 1, C]`` returns ``[N, K, 3]`` for every registered model."""
    # one declaration per model: the spec names its torch function, GLSL function and
    # Mitsuba writer (the writer registry is keyed by what the specs name)
    from invrender.data.mitsuba_bsdfs import WRITERS

    for spec in MODELS.values():
        assert callable(spec.brdf) and spec.glsl is not None and spec.mitsuba in WRITERS
    for name in ("lambert", "phong", "phong_normalized", "blinn_phong",
                 "blinn_phong_normalized", "oren_nayar", "oren_nayar_qualitative",
                 "cook_torrance", "gaussian", "ward", "principled", "lambert_ggx"):
        assert name in MODELS
    assert len(S.CONFIGURATIONS) == 2 * 3 * 4 + 4 + 1
    N, K = 5, 4
    _, l, v = random_pairs(N * K)
    n = torch.tensor([0.0, 0.0, 1.0]).expand(N, K, 3)
    l, v = l.float().view(N, K, 3), v.float().view(N, K, 3)
    for name, spec in MODELS.items():
        maps = {p.name: torch.full((N, 1, p.channels), p.default) for p in spec.params}
        for p in spec.params:
            assert p.lo <= p.default <= p.hi, (name, p)
            assert p.name not in ("height", "normal"), name
        extra = {}
        if spec.needs_tangent:
            extra = {"tangent": torch.tensor([1.0, 0.0, 0.0]).expand(N, 1, 3)}
        f = spec.brdf(n, l, v, **maps, **Material(name).constants, **extra)
        assert f.shape == (N, K, 3), name
        assert f.dtype == torch.float32 and torch.isfinite(f).all(), name
        assert spec.diffuse_param in {p.name for p in spec.params}, name
    assert get_model("ward").needs_tangent and not get_model("phong").needs_tangent


def test_closed_form_values_at_normal_incidence():
    n = torch.tensor([[0.0, 0.0, 1.0]], dtype=F64)
    alb = torch.tensor([[0.2, 0.4, 0.8]], dtype=F64)
    assert torch.allclose(S.lambert(n, n, n, alb), alb / math.pi)
    # l = v = n: R·V = 1 and N·H = 1.
    for fn, norm in ((S.phong, 1 / math.pi), (S.blinn_phong, 1 / math.pi),
                     (S.phong_normalized, 12 / (2 * math.pi)),
                     (S.blinn_phong_normalized, 18 / (8 * math.pi))):
        f = fn(n, n, n, alb, 0.5, 10.0)
        assert torch.allclose(f, alb / math.pi + 0.5 * norm), fn.__name__
    # Oren-Nayar at sigma = 0 is Lambert; at normal incidence the full model adds
    # the interreflection term 0.17 ρ²/π σ²/(σ²+0.13).
    l = unit(torch.tensor([[0.5, 0.2, 0.7]], dtype=F64))
    assert torch.allclose(S.oren_nayar(n, l, n, alb, 0.0), alb / math.pi)
    s2 = 0.25
    want = alb / math.pi * (1 - 0.5 * s2 / (s2 + 0.33)) + 0.17 * alb ** 2 / math.pi * s2 / (
        s2 + 0.13)
    assert torch.allclose(S.oren_nayar(n, n, n, alb, 0.5), want)
    # Beckmann/GGX D at h = n: 1/(π α²); Fresnel limits.
    a = torch.tensor([[0.3]], dtype=F64)
    one = torch.ones(1, 1, dtype=F64)
    assert torch.allclose(terms.beckmann_d(one, a), 1 / (math.pi * a * a))
    assert torch.allclose(S.ggx_d(one, a), 1 / (math.pi * a * a))
    assert torch.allclose(terms.fresnel_dielectric(one, 1.5), torch.tensor([[0.04]], dtype=F64))
    assert torch.allclose(terms.fresnel_conductor(one, 1.5, 0.0),
                          torch.tensor([[0.04]], dtype=F64))
    eta, k = 0.2, 3.0
    r0 = ((eta - 1) ** 2 + k * k) / ((eta + 1) ** 2 + k * k)
    assert torch.allclose(terms.fresnel_conductor(one, eta, k), torch.tensor([[r0]], dtype=F64))
    assert torch.allclose(terms.fresnel_schlick(torch.tensor([[0.3]], dtype=F64), 0 * one),
                          one)


def test_gaussian_normalisation_against_a_dense_rule():
    m = torch.tensor([1e-4, 1e-3, 0.05, 0.3, 1.0, 2.0], dtype=F64)
    got = terms.gaussian_norm(m)
    th = torch.linspace(0, math.pi / 2, 400001, dtype=F64)
    f = torch.exp(-(th[None] / m[:, None]) ** 2) * torch.cos(th) * torch.sin(th)
    want = 2 * math.pi * torch.trapezoid(f, th, dim=-1)
    small = m < 0.01  # the dense rule cannot resolve these; use the small-m series
    want = torch.where(small, math.pi * m * m * (1 - 4 * m * m / 3), want)
    assert torch.allclose(got, want, rtol=1e-7)


def test_lambert_ggx_is_a_cook_torrance_configuration():
    n, l, v = random_pairs(4000, seed=3)
    alb = torch.tensor([0.3, 0.6, 0.9], dtype=F64).expand(4000, 3)
    r = torch.rand(4000, 1, dtype=F64, generator=torch.Generator().manual_seed(1)) * 0.9 + 0.05
    for k_s in (0.0, 0.3, 1.0):
        a = S.lambert_ggx(n, l, v, alb, r, k_s)
        b = S.get_brdf("cook_torrance_ggx_smith_none")(n, l, v, alb, r, k_s)
        assert torch.allclose(a, b, rtol=1e-12, atol=0), k_s
    assert S.CONFIGURATIONS["cook_torrance"] == ("beckmann", "vcavity", "schlick")


def test_zero_weights_skip_their_terms():
    """A lobe weighted by the number 0 is not evaluated: its parameters may be
    anything (even None)."""
    n, l, v = random_pairs(64)
    alb = torch.full((64, 3), 0.5, dtype=F64)
    want = S.lambert(n, l, v, alb)
    assert torch.equal(S.lambert_ggx(n, l, v, alb, None, 0.0), want)
    assert torch.equal(S.get_brdf("cook_torrance")(n, l, v, alb, None, 0.0, f0=None), want)
    assert torch.equal(S.gaussian(n, l, v, alb, None, 0.0), want)
    for fn in (S.phong, S.blinn_phong, S.phong_normalized, S.blinn_phong_normalized):
        assert torch.equal(fn(n, l, v, alb, 0.0, None), want)
    t = torch.tensor([1.0, 0.0, 0.0], dtype=F64).expand(64, 3)
    assert torch.equal(S.ward(n, l, v, alb, 0.0, None, None, t), want)
    # k_s = 1 skips the diffuse lobe (albedo unused), metallic = 1 the principled diffuse.
    spec = S.get_brdf("cook_torrance_ggx_smith_none")(n, l, v, None, 0.4, 1.0)
    assert torch.allclose(spec, S.lambert_ggx(n, l, v, alb, torch.full((64, 1), 0.4,
                                                                         dtype=F64), 1.0))
    base = torch.full((64, 3), 0.7, dtype=F64)
    m1 = S.principled(n, l, v, base, 0.4, 1.0)
    assert torch.allclose(m1, S.principled(n, l, v, base, 0.4, torch.ones(64, 1, dtype=F64)))


@pytest.mark.parametrize("name", sorted(set(MODELS) - NONRECIPROCAL))
def test_reciprocity(name):
    spec = MODELS[name]
    n, l, v = random_pairs(3000, seed=5)
    # A tilted normal too (the frame must not matter).
    tn = unit(torch.tensor([0.3, -0.2, 0.9], dtype=F64)).expand(1000, 3)
    n = torch.cat([n, tn])
    l = torch.cat([l, unit(torch.randn(1000, 3, dtype=F64))])
    v = torch.cat([v, unit(torch.randn(1000, 3, dtype=F64))])
    m = n.shape[0]
    for params, consts in param_sets(spec)[:4]:
        args = default_args(spec, m, **params, **consts)
        if spec.needs_tangent:
            args["tangent"] = unit(torch.linalg.cross(n, torch.tensor([0.0, 1.0, 0.0],
                                                                      dtype=F64).expand(m, 3)))
        a = spec.brdf(n, l, v, **args)
        b = spec.brdf(n, v, l, **args)
        assert torch.allclose(a, b, rtol=1e-9, atol=1e-12), (name, params, consts)


def test_classic_phong_forms_are_not_reciprocal_but_match_opengl():
    """The classic forms reproduce the lecture's fixed-function shader up to 1/π:
    ``f·(N·L)·π = k_d (N·L) + k_s max(R·V, 0)^n``."""
    n, l, v = random_pairs(2000, seed=2)
    kd, ks, sh = 0.6, 0.4, 12.0
    cos_l = (n * l).sum(-1, keepdim=True)
    r = -l + 2 * cos_l * n  # R = −L + 2 (L·N) N
    gl = kd * cos_l + ks * (r * v).sum(-1, keepdim=True).clamp_min(0) ** sh
    f = S.phong(n, l, v, torch.full((2000, 1), kd, dtype=F64), ks, sh)
    assert torch.allclose(f * cos_l * math.pi, gl, rtol=1e-9, atol=1e-12)
    h = unit(l + v)
    gl_b = kd * cos_l + ks * (n * h).sum(-1, keepdim=True).clamp_min(0) ** sh
    fb = S.blinn_phong(n, l, v, torch.full((2000, 1), kd, dtype=F64), ks, sh)
    assert torch.allclose(fb * cos_l * math.pi, gl_b, rtol=1e-9, atol=1e-12)
    assert not torch.allclose(f, S.phong(n, v, l, torch.full((2000, 1), kd, dtype=F64), ks, sh))


@pytest.mark.parametrize("name", sorted(MODELS))
def test_non_negative_and_zero_below_the_horizon(name):
    spec = MODELS[name]
    n, l, v = stress_directions(512, seed=7)
    m = n.shape[0]
    for params, consts in param_sets(spec):
        f = spec.brdf(n, l, v, **default_args(spec, m, **params, **consts))
        assert (f >= 0).all(), (name, params, consts)
        below = ((n * l).sum(-1) <= 0) | ((n * v).sum(-1) <= 0)
        assert (f[below] == 0).all(), (name, params, consts)


def directional_albedo(spec, args: dict, theta_v: float, nt: int = 160, nphi: int = 320
                       ) -> torch.Tensor:
    th = (torch.arange(nt, dtype=F64) + 0.5) / nt * (math.pi / 2)
    ph = (torch.arange(nphi, dtype=F64) + 0.5) / nphi * (2 * math.pi)
    T, P = torch.meshgrid(th, ph, indexing="ij")
    l = torch.stack([torch.sin(T) * torch.cos(P), torch.sin(T) * torch.sin(P), torch.cos(T)],
                    -1).reshape(-1, 3)
    v = torch.tensor([math.sin(theta_v), 0.0, math.cos(theta_v)], dtype=F64).expand_as(l)
    n = torch.tensor([0.0, 0.0, 1.0], dtype=F64).expand_as(l)
    a = {k: (x[:1].expand(l.shape[0], -1) if isinstance(x, torch.Tensor) else x)
         for k, x in args.items()}
    f = spec.brdf(n, l, v, **a)
    w = (torch.cos(T) * torch.sin(T)).reshape(-1, 1) * (math.pi / 2 / nt) * (2 * math.pi / nphi)
    return (f * w).sum(0)


QUADRATURE_TOL = 2e-3

# Models whose normalisation bounds the albedo by the lobe weights, with the
# parameters that make those weights sum to 1.
FURNACE = {
    "lambert": [{"albedo": 1.0}],
    "phong_normalized": [{"albedo": 0.0, "specular": 1.0, "shininess": s} for s in (1, 20, 100)],
    "ward": [{"albedo": 0.0, "specular": 1.0, "alpha_x": ax, "alpha_y": ay}
             for ax, ay in ((0.3, 0.3), (0.2, 0.6), (0.6, 0.9))],
    "principled": [{"base_color": 1.0, "roughness": r, "metallic": 1.0} for r in (0.3, 0.6, 1.0)],
}
for _name, (_d, _g, _f) in S.CONFIGURATIONS.items():
    FURNACE[_name] = [{"albedo": 1.0, "roughness": r, "k_s": ks, "f0": 1.0, "eta": 1.5,
                       "k": 0.0} for r, ks in ((0.6, 1.0), (1.0, 1.0), (0.5, 0.5))]
FURNACE["gaussian"] = [{"albedo": 1.0, "roughness": r, "k_s": 1.0} for r in (0.6, 1.0)]
FURNACE["lambert_ggx"] = [{"albedo": 1.0, "roughness": r, "k_s": 1.0} for r in (0.6, 1.0)]


@pytest.mark.parametrize("name", sorted(FURNACE))
def test_white_furnace_directional_albedo_at_most_one(name):
    spec = MODELS[name]
    worst = 0.0
    for over in FURNACE[name]:
        args = default_args(spec, 1, **over)
        if name.endswith("_conductor"):  # eta = 1.5, k = 0: the dielectric limit
            args["eta"] = torch.full((1, 3), 1.5, dtype=F64)
        for tv in (0.0, 45.0, 75.0, 89.0):
            a = float(directional_albedo(spec, args, math.radians(tv)).max())
            worst = max(worst, a)
    print(f"\n[furnace {name}] max directional albedo {worst:.4f}")
    # The midpoint rule's own error: ≤ 1e-3 where the exact answer is 1 (Phong n = 100
    # at normal incidence), 1e-4 for Lambert.
    assert worst <= 1.0 + QUADRATURE_TOL
    if name == "lambert":
        assert worst == pytest.approx(1.0, abs=1e-4)


def test_furnace_of_the_approximately_normalised_and_unnormalised_models():
    """Measured, not claimed: Blinn-Phong's ``(n+8)/(8π)`` overshoots 1 by a few per
    cent at normal incidence; the full Oren-Nayar model (interreflection term) and
    principled's Disney diffuse (retro-reflection) exceed 1 at grazing views."""
    bp = MODELS["blinn_phong_normalized"]
    over = [float(directional_albedo(bp, default_args(bp, 1, albedo=0.0, specular=1.0,
                                                      shininess=s), 0.0).max())
            for s in (2.0, 20.0, 100.0)]
    print(f"\n[furnace blinn_phong_normalized] albedo at normal incidence n=2,20,100: {over}")
    assert all(1.0 < a < 1.07 for a in over)
    on = MODELS["oren_nayar"]
    a_on = float(directional_albedo(on, default_args(on, 1, albedo=1.0, sigma=0.5),
                                    math.radians(89.0)).max())
    pr = MODELS["principled"]
    a_pr = float(directional_albedo(pr, default_args(pr, 1, base_color=1.0, roughness=1.0,
                                                     metallic=0.0), math.radians(80.0)).max())
    print(f"[furnace] oren_nayar(σ=0.5, 89°) {a_on:.4f}, principled(r=1, 80°) {a_pr:.4f}")
    assert 1.0 < a_on < 1.05 and 1.0 < a_pr < 1.5
    onq = MODELS["oren_nayar_qualitative"]
    for tv in (0.0, 60.0, 89.0):
        assert float(directional_albedo(onq, default_args(onq, 1, albedo=1.0, sigma=1.0),
                                        math.radians(tv)).max()) <= 1.0


def test_example_configs_name_registered_models_with_their_constants():
    from pathlib import Path

    import yaml

    from invrender.config import load_config

    root = Path(__file__).resolve().parents[1] / "configs"
    files = sorted(root.glob("model_*.yaml"))
    assert len(files) >= 12
    demo = yaml.safe_load((root / "demo.yaml").read_text())
    seen = set()
    for f in files:
        raw = yaml.safe_load(f.read_text())
        material = load_config(str(f), []).material.as_material()
        spec = material.spec
        assert f.stem == f"model_{spec.name}"
        assert set(material.constants) == set(spec.constants), f.name
        assert {k: v for k, v in raw.items() if k not in ("name", "material")} == \
            {k: v for k, v in demo.items() if k not in ("name", "material")}, f.name
        seen.add(spec.name)
    for name in ("lambert", "phong", "phong_normalized", "blinn_phong", "blinn_phong_normalized",
                 "oren_nayar", "oren_nayar_qualitative", "cook_torrance", "gaussian", "ward",
                 "principled"):
        assert name in seen
