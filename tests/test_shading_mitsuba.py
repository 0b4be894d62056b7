"""Every material model against Mitsuba 3's own ``BSDF.eval``.

The Mitsuba BSDF is built exactly as the dataset writer builds it
(``material_bsdf`` → :mod:`invrender.data.mitsuba_bsdfs`, parameters as 4×4 constant
bitmaps): native plugins where Mitsuba has them (``diffuse``, ``roughconductor``,
``principled``, ``blendbsdf``), the Dr.Jit plugins of
:mod:`invrender.data.mitsuba_plugins` otherwise. Where both exist the plugin is
checked against the native one as well.

Mitsuba's ``eval`` returns ``f_r · cos θ_o`` with ``si.wi`` toward the viewer and
``wo`` toward the light, in the local frame (``+z`` normal, ``+x = ∂p/∂u`` tangent);
the torch model is evaluated in float64 on the same float32 directions and parameters.
Asserted: relative error ≤ 1e-4 wherever the value exceeds 1e-6, on ≥ 10⁴ pairs per
parameter set, and exactly zero below the horizon.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import invrender.shading  # noqa: F401
from invrender.data.mitsuba_bsdfs import uses_plugin
from invrender.data.mitsuba_scene import material_bsdf
from invrender.shading.models import DEFAULT_MODEL, MODELS, Material
from tests import mitsuba_utils

pytestmark = pytest.mark.mitsuba

REL_TOL = 1e-4
FLOOR = 1e-6
MIN_PAIRS = 10 ** 4


@pytest.fixture(scope="module")
def mi():
    m = mitsuba_utils.require_mitsuba()
    if mitsuba_utils.is_scalar(m):
        pytest.skip("vectorised comparison needs a JIT variant (llvm_ad_rgb)")
    from invrender.data.mitsuba_plugins import register_plugins

    register_plugins(m)
    return m


def unit_sphere(rng, n):
    z = rng.uniform(-1.0, 1.0, n)
    phi = rng.uniform(0.0, 2.0 * math.pi, n)
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)


def pairs(seed: int, n_upper: int = 12500, n_mirror: int = 2000, n_lower: int = 1500):
    """float32 ``(wi, wo, upper)``: uniform upper-hemisphere pairs, pairs near the
    mirror direction (the lobes' peaks), and pairs with one or both below."""
    rng = np.random.default_rng(seed)
    wi = unit_sphere(rng, n_upper + n_mirror)
    wi[:, 2] = np.abs(wi[:, 2])
    wo = unit_sphere(rng, n_upper)
    wo[:, 2] = np.abs(wo[:, 2])
    mirror = wi[n_upper:] * np.array([-1.0, -1.0, 1.0]) + 0.05 * rng.standard_normal((n_mirror, 3))
    mirror[:, 2] = np.abs(mirror[:, 2])
    wo = np.concatenate([wo, mirror])
    li, lo = unit_sphere(rng, n_lower), unit_sphere(rng, n_lower)
    li[: n_lower // 2, 2] = -np.abs(li[: n_lower // 2, 2])
    lo[n_lower // 3:, 2] = -np.abs(lo[n_lower // 3:, 2])
    wi = np.concatenate([wi, li])
    wo = np.concatenate([wo, lo])
    wi = (wi / np.linalg.norm(wi, axis=-1, keepdims=True)).astype(np.float32)
    wo = (wo / np.linalg.norm(wo, axis=-1, keepdims=True)).astype(np.float32)
    upper = np.zeros(len(wi), bool)
    upper[: n_upper + n_mirror] = True
    return wi, wo, upper


def mitsuba_eval(mi, bsdf: dict, wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
    import drjit as dr

    b = mi.load_dict(bsdf)
    n = len(wi)
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.n = mi.Normal3f(0, 0, 1)
    si.sh_frame = mi.Frame3f(mi.Vector3f(1, 0, 0), mi.Vector3f(0, 1, 0), mi.Vector3f(0, 0, 1))
    si.dp_du, si.dp_dv = mi.Vector3f(1, 0, 0), mi.Vector3f(0, 1, 0)
    si.uv = mi.Point2f(0.5, 0.5)
    si.wi = mi.Vector3f(wi[:, 0], wi[:, 1], wi[:, 2])
    val = b.eval(mi.BSDFContext(), si, mi.Vector3f(wo[:, 0], wo[:, 1], wo[:, 2]))
    return mitsuba_utils.to_numpy(val).reshape(n, 3)


VALUES = [  # two parameter sets; each model takes the names it has
    {"albedo": (0.8, 0.4, 0.1), "specular": (0.3, 0.2, 0.1), "shininess": 15.0, "sigma": 0.3,
     "roughness": 0.3, "f0": (0.9, 0.6, 0.2), "eta": (0.2, 0.9, 1.5), "k": (3.0, 2.4, 1.8),
     "alpha_x": 0.15, "alpha_y": 0.4, "base_color": (0.8, 0.4, 0.1), "metallic": 0.0,
     "k_s": 0.6, "eta_const": 1.5, "specular_const": 0.5},
    {"albedo": (0.2, 0.6, 0.9), "specular": (0.6, 0.6, 0.6), "shininess": 120.0, "sigma": 0.9,
     "roughness": 0.7, "f0": (0.04, 0.04, 0.04), "eta": (1.3, 0.5, 0.2), "k": (1.0, 2.0, 3.0),
     "alpha_x": 0.5, "alpha_y": 0.2, "base_color": (0.2, 0.6, 0.9), "metallic": 0.6,
     "k_s": 1.0, "eta_const": 2.0, "specular_const": 0.3},
]


def model_inputs(name: str, values: dict):
    """``(maps for material_bsdf, torch kwargs, material dict)`` of one parameter set."""
    spec = MODELS[name]
    maps, kw = {}, {}
    for p in spec.params:
        x = np.broadcast_to(np.asarray(values[p.name], np.float32), (p.channels,))
        maps[p.name] = torch.from_numpy(np.ascontiguousarray(np.broadcast_to(x, (4, 4,
                                                                              p.channels))))
        kw[p.name] = torch.tensor(x, dtype=torch.float64)[None]
    constants = {}
    for k in spec.constants:
        v = values["eta_const"] if k == "eta" else values["specular_const"] \
            if k == "specular" else values[k]
        constants[k] = kw[k] = float(np.float32(v))
    if name in ("gaussian", DEFAULT_MODEL):  # these default to a smaller k_s
        constants["k_s"] = kw["k_s"] = 0.5
    return maps, kw, Material(name, constants)


def torch_values(name: str, kw: dict, wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
    spec = MODELS[name]
    v = torch.tensor(wi, dtype=torch.float64)
    l = torch.tensor(wo, dtype=torch.float64)
    n = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand_as(l)
    extra = {}
    if spec.needs_tangent:
        extra = {"tangent": torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64).expand_as(l)}
    f = spec.brdf(n, l, v, **{k: (x.expand(len(l), -1) if isinstance(x, torch.Tensor) else x)
                              for k, x in kw.items()}, **extra)
    return (f * l[:, 2:3]).expand(len(l), 3).numpy()


def check(got: np.ndarray, want: np.ndarray, upper: np.ndarray, label: str) -> float:
    big = upper[:, None] & (want > FLOOR)
    rel = np.abs(got - want)[big] / want[big]
    n_pairs = int(big.all(-1).sum())
    print(f"\n[{label}] pairs={len(got)} compared={n_pairs} max rel err={rel.max():.3e}")
    assert n_pairs >= MIN_PAIRS, label
    assert rel.max() <= REL_TOL, f"{label}: max relative error {rel.max():.3e}"
    small = upper[:, None] & ~big
    assert np.abs(got - want)[small].max(initial=0.0) <= REL_TOL * FLOOR, label
    low = ~upper
    assert np.all(got[low] == 0.0) and np.all(want[low] == 0.0), label
    return float(rel.max())


@pytest.mark.parametrize("name", sorted(MODELS))
def test_model_matches_mitsuba_eval(mi, name):
    for i, values in enumerate(VALUES):
        maps, kw, material = model_inputs(name, values)
        wi, wo, upper = pairs(seed=1000 * i + len(name))
        bsdf = material_bsdf(mi, maps, material)
        want = torch_values(name, kw, wi, wo)
        kind = "plugin" if uses_plugin(name, maps) else "native"
        assert (bsdf["type"].startswith("invrender_")) == (kind == "plugin") or \
            bsdf["type"] == "blendbsdf"
        check(mitsuba_eval(mi, bsdf, wi, wo), want, upper, f"{name} set {i} {kind}")
        if name.startswith("cook_torrance") and kind == "native":
            # The plugin agrees where Mitsuba has a native BSDF too.
            from invrender.data.mitsuba_bsdfs import parse_cook_torrance, texture

            d, g, fr = parse_cook_torrance(name)
            plug = {"type": "invrender_cook_torrance", "distribution": d, "geometry": g,
                    "fresnel": fr, "k_s": material.constants["k_s"],
                    "albedo": texture(mi, maps["albedo"].numpy(), True),
                    "roughness": texture(mi, maps["roughness"].numpy(), False)}
            for k in ("f0", "eta", "k"):
                if k in maps:
                    plug[k] = texture(mi, maps[k].numpy(), True)
            if fr == "dielectric":
                plug["eta"] = material.constants["eta"]
            check(mitsuba_eval(mi, plug, wi, wo), want, upper, f"{name} set {i} plugin")


def test_writers_pick_native_plugins_where_mitsuba_has_them(mi):
    r = torch.full((4, 4, 1), 0.5)
    c = torch.full((4, 4, 3), 0.5)
    native = {"lambert": "diffuse", "principled": "principled",
              "cook_torrance_ggx_smith_conductor": "blendbsdf",
              "cook_torrance_beckmann_smith_none": "blendbsdf",
              "cook_torrance_ggx_smith_schlick": "blendbsdf"}
    for name, kind in native.items():
        maps = {p.name: (c if p.channels == 3 else r) for p in MODELS[name].params}
        consts = {"k_s": 0.5} if "k_s" in MODELS[name].constants else {}
        assert material_bsdf(mi, maps, Material(name, consts))["type"] == kind
    for name in ("phong", "oren_nayar", "ward", "gaussian", "cook_torrance"):
        maps = {p.name: (c if p.channels == 3 else r) for p in MODELS[name].params}
        assert material_bsdf(mi, maps, Material(name))["type"].startswith(
            "invrender_"), name
    # principled floors alpha at 0.001: a low roughness goes to the plugin instead.
    low = {"albedo": c, "roughness": torch.full((4, 4, 1), 0.02), "f0": c}
    assert material_bsdf(mi, low, Material.of("cook_torrance_ggx_smith_schlick",
                                              k_s=1.0))["type"] == "invrender_cook_torrance"
    # No normal map: the bare BSDF.
    assert material_bsdf(mi, {"albedo": c}, Material("lambert"))["type"] == "diffuse"


@pytest.mark.parametrize("name", ["ward", "blinn_phong_normalized", "oren_nayar"])
def test_plugins_under_normalmap_follow_the_perturbed_frame(mi, name):
    """A plugin inside ``normalmap`` with a constant tilted normal equals the torch
    model with that normal and the tangent ``∂p/∂u`` re-orthogonalised against it."""
    maps, kw, material = model_inputs(name, VALUES[0])
    nt = torch.tensor([0.3, -0.25, 0.9])
    nt = nt / nt.norm()
    maps["normal"] = nt.expand(4, 4, 3).clone()
    bsdf = material_bsdf(mi, maps, material)
    rng = np.random.default_rng(3)
    wi = unit_sphere(rng, 20000)
    wi[:, 2] = np.abs(wi[:, 2])
    wo = unit_sphere(rng, 20000)
    wi = (wi / np.linalg.norm(wi, axis=-1, keepdims=True)).astype(np.float32)
    wo = (wo / np.linalg.norm(wo, axis=-1, keepdims=True)).astype(np.float32)
    got = mitsuba_eval(mi, bsdf, wi, wo)
    from invrender.scene.maps import encode_normal

    enc = encode_normal(maps["normal"][0, 0]).double()
    nw = 2.0 * enc - 1.0
    nw = (nw / nw.norm()).expand(len(wi), 3)
    v = torch.tensor(wi, dtype=torch.float64)
    l = torch.tensor(wo, dtype=torch.float64)
    extra = {}
    if MODELS[name].needs_tangent:
        extra["tangent"] = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64).expand_as(l)
    f = MODELS[name].brdf(nw, l, v, **{k: (x.expand(len(l), -1) if isinstance(x, torch.Tensor)
                                           else x) for k, x in kw.items()}, **extra)
    cos_t = (nw * l).sum(-1, keepdim=True)
    want = (f * cos_t.clamp_min(0)).numpy()
    lit = ((wo[:, 2:3] > 0) & (wi[:, 2:3] > 0) & (cos_t.numpy() > 1e-2)
           & ((nw * v).sum(-1, keepdim=True).numpy() > 1e-2))
    strict = lit & (want > FLOOR)
    rel = np.abs(got - want)[strict] / want[strict]
    print(f"\n[normalmap {name}] compared={int(strict.all(-1).sum())} max rel {rel.max():.3e}")
    assert strict.all(-1).sum() > 5000
    assert rel.max() <= REL_TOL
    dark = (wo[:, 2] <= 0) | ((nw * l).sum(-1).numpy() <= 0)
    assert np.all(got[dark] == 0.0)
