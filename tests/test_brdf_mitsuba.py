"""``lambert_ggx`` (PyTorch) against Mitsuba 3's own BSDF evaluation.

Mitsuba's ``BSDF.eval(ctx, si, wo)`` takes ``si.wi`` (toward the viewer) and ``wo``
(toward the light) in the local shading frame and returns ``f_r · cos θ_o``; the torch
side is evaluated in float64 on the very float32 directions Mitsuba got, and multiplied
by the cosine.

1. The plain ``blendbsdf(weight=k_s, diffuse, roughconductor(ggx, material='none'))``,
   written by hand and as ``material_bsdf`` writes it (bitmaps), at ≥ 10⁴ direction
   pairs per parameter set, plus directions below the horizon (zero in both).
2. The same through ``normalmap`` with a constant tilted normal, against
   the torch BRDF with that normal under the one horizon rule (the sides of the
   geometric and the mapped normal decide together what is dark).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from invrender.data.mitsuba_scene import material_bsdf
from invrender.scene.maps import MaterialMaps, encode_normal
from invrender.shading.brdf import lambert_ggx
from invrender.shading.lights import horizon_mask
from invrender.shading.models import DEFAULT_MODEL, Material
from tests import mitsuba_utils

pytestmark = pytest.mark.mitsuba

REL_TOL = 1e-4
FLOOR = 1e-6  # relative error is asserted where the value exceeds this
SCALAR_SUBSET = 400  # pairs evaluated one by one on a scalar_* variant


@pytest.fixture(scope="module")
def mi():
    return mitsuba_utils.require_mitsuba()


def unit_sphere(rng: np.random.Generator, n: int) -> np.ndarray:
    z = rng.uniform(-1.0, 1.0, n)
    phi = rng.uniform(0.0, 2.0 * math.pi, n)
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)


def normalized32(d: np.ndarray) -> np.ndarray:
    return (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)


def direction_pairs(seed: int, n_upper: int = 12000, n_specular: int = 2000,
                    n_lower: int = 3000) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(wi, wo, upper)`` float32 ``[N, 3]`` in the local frame (``+z`` = normal):
    uniform upper-hemisphere pairs, pairs near the mirror direction (the GGX peak), and
    pairs with ``wi`` and/or ``wo`` below the horizon; ``upper`` marks the first two."""
    rng = np.random.default_rng(seed)
    wi = unit_sphere(rng, n_upper + n_specular)
    wi[:, 2] = np.abs(wi[:, 2])
    wo = unit_sphere(rng, n_upper)
    wo[:, 2] = np.abs(wo[:, 2])
    spec_i = wi[n_upper:]
    mirror = spec_i * np.array([-1.0, -1.0, 1.0])
    spec_o = mirror + 0.08 * rng.standard_normal(mirror.shape)
    spec_o[:, 2] = np.abs(spec_o[:, 2])
    wo = np.concatenate([wo, spec_o])
    li, lo = unit_sphere(rng, n_lower), unit_sphere(rng, n_lower)
    third = n_lower // 3  # wi below; wo below; both below
    li[:third, 2] = -np.abs(li[:third, 2])
    lo[:third, 2] = np.abs(lo[:third, 2])
    li[third:2 * third, 2] = np.abs(li[third:2 * third, 2])
    lo[third:2 * third, 2] = -np.abs(lo[third:2 * third, 2])
    li[2 * third:, 2] = -np.abs(li[2 * third:, 2])
    lo[2 * third:, 2] = -np.abs(lo[2 * third:, 2])
    wi = normalized32(np.concatenate([wi, li]))
    wo = normalized32(np.concatenate([wo, lo]))
    upper = np.zeros(len(wi), bool)
    upper[: n_upper + n_specular] = True
    return wi, wo, upper


def mitsuba_eval(mi, bsdf_dict: dict, wi: np.ndarray, wo: np.ndarray,
                 uv=(0.5, 0.5)) -> tuple[np.ndarray, np.ndarray]:
    """``(values [M, 3], index [M])``: Mitsuba's ``eval`` (``f_r · cos θ_o``) at the
    pairs ``index`` (all of them on a vectorised variant, a subset on a scalar one), with
    the identity shading frame, ``dp_du = +x`` and the given uv."""
    bsdf = mi.load_dict(bsdf_dict)
    ctx = mi.BSDFContext()
    if mitsuba_utils.is_scalar(mi):
        idx = np.unique(np.linspace(0, len(wi) - 1, SCALAR_SUBSET).astype(int))  # spread
        out = []
        for k in idx:
            si = mi.SurfaceInteraction3f()
            si.n = mi.Normal3f(0, 0, 1)
            si.sh_frame = mi.Frame3f(mi.Vector3f(1, 0, 0), mi.Vector3f(0, 1, 0),
                                     mi.Vector3f(0, 0, 1))
            si.dp_du, si.dp_dv = mi.Vector3f(1, 0, 0), mi.Vector3f(0, 1, 0)
            si.uv = mi.Point2f(*uv)
            si.wi = mi.Vector3f(*map(float, wi[k]))
            out.append(np.array(bsdf.eval(ctx, si, mi.Vector3f(*map(float, wo[k]))),
                                dtype=np.float64).reshape(3))
        return np.stack(out), idx
    import drjit as dr

    n = len(wi)
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.n = mi.Normal3f(0, 0, 1)
    si.sh_frame = mi.Frame3f(mi.Vector3f(1, 0, 0), mi.Vector3f(0, 1, 0), mi.Vector3f(0, 0, 1))
    si.dp_du, si.dp_dv = mi.Vector3f(1, 0, 0), mi.Vector3f(0, 1, 0)
    si.uv = mi.Point2f(*uv)
    si.wi = mi.Vector3f(wi[:, 0], wi[:, 1], wi[:, 2])
    val = bsdf.eval(ctx, si, mi.Vector3f(wo[:, 0], wo[:, 1], wo[:, 2]))
    return mitsuba_utils.to_numpy(val).reshape(n, 3), np.arange(n)


def constant_maps(albedo, roughness: float, normal=(0.0, 0.0, 1.0), res: int = 4
                  ) -> MaterialMaps:
    n = torch.tensor(normal, dtype=torch.float64)
    n = (n / n.norm()).float()
    return MaterialMaps(albedo=torch.tensor(albedo, dtype=torch.float32).expand(res, res, 3)
                        .clone(),
                        roughness=torch.full((res, res, 1), roughness),
                        height=torch.zeros(res, res, 1),
                        normal=n.expand(res, res, 3).clone())


def torch_params(albedo, roughness: float, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """float64 albedo ``[n, 3]`` and the roughness whose square is Mitsuba's float32
    ``alpha``, ``[n, 1]``."""
    alpha32 = float(np.float32(np.float32(roughness) ** 2))
    alb = torch.tensor(np.asarray(albedo, np.float32), dtype=torch.float64).expand(n, 3)
    return alb, torch.full((n, 1), math.sqrt(alpha32), dtype=torch.float64)


PARAMS = [  # (roughness, k_s, albedo)
    (0.15, 0.2, (0.8, 0.4, 0.1)),
    (0.5, 0.5, (0.2, 0.6, 0.9)),
    (0.8, 0.9, (0.5, 0.5, 0.5)),
    (0.3, 1.0, (0.7, 0.2, 0.3)),
    (0.5, 0.0, (0.3, 0.9, 0.6)),  # k_s the constant 0: the specular lobe is skipped
]


@pytest.mark.parametrize("source", ["hand", "material_bsdf"])
@pytest.mark.parametrize("roughness,k_s,albedo", PARAMS)
def test_lambert_ggx_matches_mitsuba_blendbsdf(mi, source, roughness, k_s, albedo):
    if source == "hand":
        bsdf = {"type": "blendbsdf", "weight": k_s,
                "bsdf_0": {"type": "diffuse",
                           "reflectance": {"type": "rgb", "value": list(albedo)}},
                "bsdf_1": {"type": "roughconductor", "distribution": "ggx",
                           "material": "none", "alpha": roughness ** 2}}
    else:  # the inner BSDF exactly as the dataset writer builds it
        bsdf = material_bsdf(mi, constant_maps(albedo, roughness),
                             Material.of(DEFAULT_MODEL, k_s=k_s))["bsdf"]
    wi, wo, upper = direction_pairs(seed=int(roughness * 100) + int(k_s * 10))
    got, idx = mitsuba_eval(mi, bsdf, wi, wo)
    wi64, wo64 = torch.tensor(wi[idx], dtype=torch.float64), torch.tensor(wo[idx],
                                                                          dtype=torch.float64)
    alb, rough = torch_params(albedo, roughness, len(idx))
    nrm = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(len(idx), 3)
    f = lambert_ggx(nrm, wo64, wi64, alb, rough, k_s)
    want = (f * wo64[:, 2:3]).numpy()
    up = upper[idx]

    big = up[:, None] & (want > FLOOR)
    rel = np.abs(got - want)[big] / want[big]
    print(f"\n[{source} r={roughness} k_s={k_s}] pairs={len(idx)} "
          f"compared={int(big.all(-1).sum())} max rel err={rel.max():.3e}")
    min_pairs = 10 ** 4 if not mitsuba_utils.is_scalar(mi) else SCALAR_SUBSET // 2
    assert big.all(-1).sum() >= min_pairs
    assert rel.max() <= REL_TOL, f"max relative error {rel.max():.3e}"
    # Values under the floor agree absolutely (nothing hides below it).
    small = up[:, None] & ~big
    assert np.abs(got - want)[small].max(initial=0.0) <= REL_TOL * FLOOR
    # Below the horizon (wi, wo or both): exactly zero in both.
    low = ~up
    assert low.sum() > 0
    assert np.all(want[low] == 0.0)
    assert np.all(got[low] == 0.0)
    # The specular lobe was exercised: somewhere it dominates the diffuse part.
    if k_s > 0:
        diffuse = (1 - k_s) * np.asarray(albedo) / math.pi * wo[idx][:, 2:3]
        assert (want[up] > 5 * diffuse[up]).any()


TILTED = [(0.4, -0.3, 0.8), (-0.55, 0.35, 0.6)]


@pytest.mark.parametrize("tilted", TILTED)
@pytest.mark.parametrize("roughness,k_s", [(0.15, 0.3), (0.5, 0.2), (0.8, 0.6)])
def test_normalmap_matches_shade_with_tilted_normal(mi, tilted, roughness, k_s):
    """``normalmap(...)`` as ``material_bsdf`` writes it, with a constant tilted normal,
    against the torch BRDF with that normal (a unit light at distance 1 in the
    direction ``wo``, so ``L = f_r · max(n·l, 0)`` where the geometric checks pass).

    The local shading frame is ``s = ∂p/∂u = +x``, ``t = n × s = +y``, ``n = +z``: the
    map's ``+X`` is the tangent and ``+Y`` the bitangent ``w·N×T`` with ``w = +1``.
    Views are above the geometric normal (as any camera ray that reaches a front face);
    lights anywhere on the sphere.
    """
    albedo = (0.6, 0.3, 0.2)
    maps = constant_maps(albedo, roughness, tilted)
    bsdf = material_bsdf(mi, maps, Material.of(DEFAULT_MODEL, k_s=k_s))
    rng = np.random.default_rng(7)
    n_pairs = 40000
    wi = unit_sphere(rng, n_pairs)
    wi[:, 2] = np.abs(wi[:, 2])
    wo = unit_sphere(rng, n_pairs)
    wi, wo = normalized32(wi), normalized32(wo)
    got, idx = mitsuba_eval(mi, bsdf, wi, wo)
    m = len(idx)

    # The normal exactly as Mitsuba decodes the stored float32 texel.
    enc = encode_normal(maps.normal[0, 0]).double()
    nt = 2.0 * enc - 1.0
    nt = nt / nt.norm()
    T = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    N = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    B = torch.linalg.cross(N, T)  # w = +1
    n_world = (nt[0] * T + nt[1] * B + nt[2] * N).expand(m, 3)
    v = torch.tensor(wi[idx], dtype=torch.float64)
    l = torch.tensor(wo[idx], dtype=torch.float64)
    alb, rough = torch_params(albedo, roughness, m)
    # the torch side's rule: the horizon of the interpolated (here: geometric) normal,
    # then f_r · max(n·l, 0) with the mapped normal (the BRDF clamps n·v itself)
    f = lambert_ggx(n_world, l, v, alb, rough, k_s)
    lit_t = horizon_mask(N.expand(m, 3), l[:, None, :])[:, 0]
    want = torch.where(lit_t, f * (n_world * l).sum(-1, keepdim=True).clamp_min(0.0),
                       torch.zeros_like(f)).numpy()

    cos_t = (n_world * l).sum(-1, keepdim=True).numpy()
    geo_l, geo_v = wo[idx][:, 2:3] > 0, wi[idx][:, 2:3] > 0
    map_l, map_v = cos_t > 0, (n_world * v).sum(-1, keepdim=True).numpy() > 0
    lit = geo_l & geo_v & map_l & map_v
    assert np.all(want[~lit[:, 0]] == 0.0)

    # Relative error where the value is not tiny and the cosine is not so small that
    # Mitsuba's float32 rotation into the perturbed frame dominates; a mixed bound
    # (float32 cosine error × f_r) everywhere else.
    f_r = np.where(lit, want / np.where(lit, cos_t, 1.0), 0.0)
    strict = lit & (want > FLOOR) & (cos_t > 1e-2)
    rel = np.abs(got - want)[strict] / want[strict]
    mixed = np.abs(got - want) <= REL_TOL * want + 5e-7 * f_r + 1e-12
    print(f"\n[normalmap n={tilted} r={roughness} k_s={k_s}] pairs={m} "
          f"compared={int(strict.any(-1).sum())} max rel err={rel.max():.3e}")
    assert strict.any(-1).sum() >= (10 ** 4 if not mitsuba_utils.is_scalar(mi)
                                    else SCALAR_SUBSET // 4)
    assert rel.max() <= REL_TOL, f"max relative error {rel.max():.3e}"
    assert mixed.all(), f"{int((~mixed).sum())} values off the mixed bound"

    # The geometric-side cases, each present and dark in both renderers.
    cases = {
        "light below geometric, above mapped normal": ~geo_l & map_l,
        "light above geometric, below mapped normal": geo_l & ~map_l,
        "view above geometric, below mapped normal": geo_v & ~map_v,
    }
    for name, case in cases.items():
        case = case[:, 0]
        assert case.sum() >= 20, name
        assert np.all(want[case] == 0.0), name
        assert np.all(got[case] == 0.0), f"Mitsuba is not dark where {name}"
