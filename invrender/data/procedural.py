"""Procedural ground-truth maps for synthetic scenes (deterministic from a seed)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from invrender.scene.maps import MaterialMaps


def _value_noise(rng: np.random.Generator, res: int, cells: int) -> np.ndarray:
    """Smooth value noise ``[res, res]`` in [0, 1]: a ``cells²`` random grid, bicubic-smoothstep
    interpolated at texel centres."""
    grid = rng.random((cells + 1, cells + 1))
    t = (np.arange(res) + 0.5) / res * cells
    i0 = np.floor(t).astype(int)
    f = t - i0
    f = f * f * (3 - 2 * f)
    a = grid[i0][:, i0]
    b = grid[i0][:, i0 + 1]
    c = grid[i0 + 1][:, i0]
    d = grid[i0 + 1][:, i0 + 1]
    fx, fy = f[None, :], f[:, None]
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


def _fbm(rng: np.random.Generator, res: int, base_cells: int, octaves: int) -> np.ndarray:
    out = np.zeros((res, res))
    amp, total = 1.0, 0.0
    for o in range(octaves):
        out += amp * _value_noise(rng, res, base_cells * 2**o)
        total += amp
        amp *= 0.5
    return out / total


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


NormalRule = Callable[[torch.Tensor], torch.Tensor]


def procedural_maps(resolution: int, normal_from_height: NormalRule, seed: int = 0,
                    roughness_range: tuple[float, float] = (0.15, 0.8),
                    tiles: int = 4, bricks: tuple[int, int] = (4, 8)) -> MaterialMaps:
    """Ground truth for the demo scene.

    - albedo: ``tiles × tiles`` coloured tiles with multiplicative noise, in [0.04, 0.9];
    - roughness: diagonal bands times a smooth noise field (independent of the albedo's
      pattern), in ``roughness_range``;
    - height: bevelled bricks (running bond) with shallow bumps, in [0, 1];
    - normal: derived from the height by ``normal_from_height``.

    Args:
        resolution: square map resolution ``R`` (maps are ``[R, R, C]``).
        normal_from_height: ``[R, R, 1]`` height → ``[R, R, 3]`` tangent-space normals
            (the mesh's rule: :func:`invrender.mapping.height.normal_from_height` with
            its height scale and texel metric).
    """
    rng = np.random.default_rng(seed)
    R = resolution
    t = (np.arange(R) + 0.5) / R
    u, v = np.meshgrid(t, t, indexing="xy")  # u along columns, v along rows

    palette = rng.uniform(0.08, 0.85, size=(tiles * tiles, 3))
    tile = (np.floor(v * tiles) * tiles + np.floor(u * tiles)).astype(int)
    noise = _fbm(rng, R, 8, 3)
    albedo = palette[tile] * (0.75 + 0.5 * noise[..., None])
    albedo = np.clip(albedo, 0.04, 0.9)

    bands = 0.5 + 0.5 * np.sin(2 * np.pi * 2.5 * (u + 0.6 * v) + 0.7)
    rnoise = _fbm(rng, R, 3, 2)
    r = 0.55 * bands + 0.45 * rnoise
    r = (r - r.min()) / max(r.max() - r.min(), 1e-9)
    lo, hi = roughness_range
    roughness = lo + (hi - lo) * r

    rows, cols = bricks
    bv = v * rows
    row_idx = np.floor(bv)
    bu = u * cols + 0.5 * (row_idx % 2)
    fu = bu - np.floor(bu)
    fv = bv - row_idx
    # distance to the mortar in brick-local units, bevel a few texels wide
    edge = np.minimum(np.minimum(fu, 1 - fu) / cols * R, np.minimum(fv, 1 - fv) / rows * R)
    brick = _smoothstep(0.8, 4.0, edge)
    bumps = _fbm(rng, R, 6, 2)
    height = 0.1 + 0.7 * brick + 0.2 * brick * bumps
    height = (height - height.min()) / max(height.max() - height.min(), 1e-9)

    h = torch.tensor(height, dtype=torch.float32)[..., None]
    normal = normal_from_height(h)
    return MaterialMaps(albedo=torch.tensor(albedo, dtype=torch.float32),
                        roughness=torch.tensor(roughness, dtype=torch.float32)[..., None],
                        height=h, normal=normal)


def _default_range(p) -> tuple[float, float]:
    """15 %–80 % of the parameter's range (of its log range for ``log`` parameters)."""
    if getattr(p, "log", False) and p.lo > 0:
        a, b = np.log(p.lo), np.log(p.hi)
        return float(np.exp(a + 0.15 * (b - a))), float(np.exp(a + 0.8 * (b - a)))
    return p.lo + 0.15 * (p.hi - p.lo), p.lo + 0.8 * (p.hi - p.lo)


def procedural_param_maps(params, resolution: int, normal_from_height: NormalRule,
                          seed: int = 0, roughness_range: tuple[float, float] = (0.15, 0.8)
                          ) -> dict[str, torch.Tensor]:
    """Ground truth for any material model: one map per parameter description.

    ``params`` are objects with ``name``, ``channels``, ``lo``, ``hi`` (and optionally
    ``demo_range = (lo, hi)``) — a model's ``ParamSpec`` list. Colour parameters get
    noisy coloured tiles, scalar ones smooth bands with their own orientation and phase
    (so no two maps share a pattern), both inside ``demo_range`` (default: 15 %–80 % of
    ``[lo, hi]``). ``albedo`` and ``roughness`` are those of :func:`procedural_maps`
    (clipped to the parameter's range), so ``lambert_ggx`` gets the demo's maps. Also
    returns ``height`` and ``normal``.
    """
    base = procedural_maps(resolution, normal_from_height, seed, roughness_range)
    out: dict[str, torch.Tensor] = {"height": base.height, "normal": base.normal}
    rng = np.random.default_rng(seed + 1)
    R = resolution
    t = (np.arange(R) + 0.5) / R
    u, v = np.meshgrid(t, t, indexing="xy")
    for k, p in enumerate(params):
        lo, hi = getattr(p, "demo_range", None) or _default_range(p)
        if p.name == "albedo" and p.channels == 3:
            x = np.clip(base.albedo.numpy(), p.lo, p.hi)
        elif p.name == "roughness" and p.channels == 1:
            x = np.clip(base.roughness.numpy(), p.lo, p.hi)
        elif p.channels == 3:
            tiles = 3 + k % 3
            palette = rng.uniform(0.0, 1.0, size=(tiles * tiles, 3))
            tile = (np.floor(v * tiles) * tiles + np.floor(u * tiles)).astype(int)
            noise = _fbm(rng, R, 6, 2)
            x = lo + (hi - lo) * np.clip(palette[tile] * (0.8 + 0.4 * noise[..., None]), 0, 1)
        else:
            angle = 0.7 + 1.3 * k
            w = np.cos(angle) * u + np.sin(angle) * v
            bands = 0.5 + 0.5 * np.sin(2 * np.pi * (1.5 + k % 2) * w + k)
            r = 0.6 * bands + 0.4 * _fbm(rng, R, 3, 2)
            r = (r - r.min()) / max(r.max() - r.min(), 1e-9)
            if getattr(p, "log", False) and lo > 0:  # log-uniform over the decades
                x = np.exp(np.log(lo) + (np.log(hi) - np.log(lo)) * r)
            else:
                x = lo + (hi - lo) * r
        x = np.asarray(x, dtype=np.float32)
        out[p.name] = torch.from_numpy(x if x.ndim == 3 else x[..., None]).reshape(
            R, R, p.channels).contiguous()
    return out
