"""Numerical stability of every model: no NaN/Inf in values or gradients.

1. A hypothesis stress test: batches of direction triples drawn from random unit
   vectors, grazing (``z ∈ {0, ±1e-7, ±1e-4}``), below the horizon, ``l = v``, ``h = n``
   (mirror pairs), ``l = −v`` and zero-length vectors; parameters at their extremes
   (roughness 0, 1e-7, 1; shininess up to 1e4; F0 0 and 1; …) or anywhere in range;
   float32, float16 and bfloat16 inputs and float16/bfloat16 CPU autocast.
2. The deterministic sweep of ``invrender.bench.stability`` (all models × parameter
   sets × modes) reports zero NaN/Inf.
3. float64 ``gradcheck`` of every model at interior points (all parameters and the
   three directions).
"""

from __future__ import annotations

import contextlib
import math

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import invrender.shading  # noqa: F401
from invrender.bench import stability
from invrender.shading.models import MODELS

MODEL_NAMES = sorted(MODELS)
MODES = ("float32", "float16", "bfloat16", "autocast_float16", "autocast_bfloat16")


def _unit(x):
    n = math.sqrt(sum(c * c for c in x))
    return [c / n for c in x] if n > 0 else [0.0, 0.0, 0.0]


angles = st.tuples(st.floats(0.0, math.pi), st.floats(0.0, 2 * math.pi))
special_z = st.sampled_from([0.0, 1e-7, -1e-7, 1e-4, -1e-4])


@st.composite
def direction(draw):
    kind = draw(st.sampled_from(["random", "grazing", "below", "zero", "normal"]))
    if kind == "zero":
        return [0.0, 0.0, 0.0]
    if kind == "normal":
        return [0.0, 0.0, 1.0]
    th, ph = draw(angles)
    d = [math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)]
    if kind == "grazing":
        d[2] = draw(special_z)
    elif kind == "below":
        d[2] = -abs(d[2]) - 1e-3
    return _unit(d)


@st.composite
def triple(draw):
    """``(n, l, v)`` with one of the special relations between them."""
    n = draw(st.sampled_from([[0.0, 0.0, 1.0], _unit([0.3, -0.4, 0.8]), [0.0, 0.0, 0.0]]))
    v = draw(direction())
    rel = draw(st.sampled_from(["independent", "l=v", "h=n", "l=-v"]))
    if rel == "independent":
        l = draw(direction())
    elif rel == "l=v":
        l = list(v)
    elif rel == "l=-v":
        l = [-c for c in v]
    else:  # mirror of v about n: h = n
        d = sum(a * b for a, b in zip(n, v, strict=True))
        l = [2 * d * a - b for a, b in zip(n, v, strict=True)]
    return n, l, v


@st.composite
def params_for(draw, spec):
    out = {}
    for p in spec.params:
        ext = stability.EXTREMES.get(p.name, (p.lo, p.hi))
        out[p.name] = draw(st.one_of(st.sampled_from(ext),
                                     st.floats(min(ext[0], p.lo), max(ext[-1], p.hi))))
    consts = {k: draw(st.sampled_from(stability.CONSTANT_EXTREMES.get(k, (v,))))
              for k, v in spec.constants.items()}
    return out, consts


@st.composite
def case(draw):
    name = draw(st.sampled_from(MODEL_NAMES))
    spec = MODELS[name]
    triples = draw(st.lists(triple(), min_size=1, max_size=12))
    params, consts = draw(params_for(spec))
    mode = draw(st.sampled_from(MODES))
    return name, triples, params, consts, mode


@settings(max_examples=400, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(case())
def test_hypothesis_stress_no_nan_or_inf(c):
    name, triples, params, consts, mode = c
    spec = MODELS[name]
    dirs = tuple(torch.tensor([t[k] for t in triples], dtype=torch.float64) for k in range(3))
    fmax, gmax, bad = stability.evaluate(spec, params, consts, dirs, mode)
    assert bad == 0, (name, mode, params, consts, triples)
    assert math.isfinite(fmax) and math.isfinite(gmax)


def test_deterministic_sweep_reports_no_nan_or_inf():
    results = stability.run(n_random=64)
    assert len(results) == len(MODELS)
    bad = {r.model: r.worst for r in results if r.nonfinite}
    assert not bad, bad


def test_stability_report_main_prints_a_table(capsys):
    rc = stability.main(["--models", "lambert,ward", "--modes", "float32,bfloat16",
                         "--random", "16"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "lambert" in out and "ward" in out and "NaN/Inf total: 0" in out
    assert stability.main(["--models", "nope", "--random", "4"]) == 2


def test_half_inputs_return_their_own_type():
    spec = MODELS["cook_torrance_ggx_smith_correlated_schlick"]
    n, l, v = (t.to(torch.float16) for t in stability.stress_directions(16))
    m = n.shape[0]
    maps = {p.name: torch.full((m, p.channels), 0.0 if p.name == "roughness" else p.default,
                               dtype=torch.float16, requires_grad=True) for p in spec.params}
    f = spec.brdf(n, l, v, **maps, k_s=1.0)
    assert f.dtype == torch.float16 and torch.isfinite(f).all()
    f.float().sum().backward()
    assert maps["albedo"].grad is None  # k_s = 1: the diffuse lobe is not evaluated
    for k in ("roughness", "f0"):
        assert maps[k].grad.dtype == torch.float16 and torch.isfinite(maps[k].grad).all()
    with torch.autocast(device_type="cpu", dtype=torch.bfloat16):
        g = spec.brdf(n.float(), l.float(), v.float(), **{k: x.float() for k, x in maps.items()},
                      k_s=1.0)
    assert torch.isfinite(g).all()


def _interior(spec, seed: int, m: int = 6):
    """Directions well inside the upper hemisphere (away from the kinks of V-cavity
    and Oren-Nayar by chance only), parameters inside their ranges."""
    g = torch.Generator().manual_seed(seed)

    def hemi():
        th = 0.15 + 1.0 * torch.rand(m, generator=g, dtype=torch.float64)
        ph = 2 * math.pi * torch.rand(m, generator=g, dtype=torch.float64)
        return torch.stack([th.sin() * ph.cos(), th.sin() * ph.sin(), th.cos()], -1)

    n = torch.tensor([0.1, -0.05, 1.0], dtype=torch.float64)
    n = (n / n.norm()).expand(m, 3).clone()
    l, v = hemi(), hemi()
    args = {}
    for p in spec.params:
        lo, hi = max(p.lo, 0.05), min(p.hi, 50.0 if p.name == "shininess" else p.hi)
        if p.name in ("roughness", "alpha_x", "alpha_y", "sigma"):
            lo, hi = 0.2, 0.9
        args[p.name] = lo + (hi - lo) * (0.2 + 0.6 * torch.rand(m, p.channels, generator=g,
                                                                 dtype=torch.float64))
    return n, l, v, args


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_gradcheck_float64_interior(name):
    spec = MODELS[name]
    n, l, v, args = _interior(spec, seed=len(name))
    consts = {k: (0.5 if k == "k_s" else val) for k, val in spec.constants.items()}
    keys = list(args)
    tangent = torch.tensor([1.0, 0.2, 0.0], dtype=torch.float64).expand(n.shape[0], 3).clone()
    inputs = [n, l, v, *args.values()] + ([tangent] if spec.needs_tangent else [])
    inputs = [x.clone().requires_grad_(True) for x in inputs]

    def fn(n_, l_, v_, *rest):
        kw = dict(zip(keys, rest[: len(keys)], strict=True))
        if spec.needs_tangent:
            kw["tangent"] = rest[len(keys)]
        return spec.brdf(n_, l_, v_, **kw, **consts)

    with contextlib.nullcontext():
        assert torch.autograd.gradcheck(fn, tuple(inputs), eps=1e-6, atol=1e-5, rtol=1e-4)
