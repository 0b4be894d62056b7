"""A candidate change to ``invrender.fit.forward.shade_fixed_samples`` for mipmapped
lookups, tried here without touching the library.

A mip level stores the *average* of unit normals; its length ``|n̄| ≤ 1`` says how much
the normals under the footprint disagree. The library renormalises it, which shades the
footprint as if it were flat at the mean orientation. For a Lambert term the exact
footprint average is ``albedo/π · (n̄ · l)`` (linear in ``n``, away from the horizon),
so this version keeps ``|n̄|`` as a factor on the cosine; for models with a
``roughness`` parameter it also widens the lobe the Toksvig way
(``α'² = α² + (1 − |n̄|)/|n̄|``, ``α = roughness²``) and divides the factor back out of
the specular part only approximately (it scales the whole radiance, which is exact for
the diffuse part and a first-order correction for the lobe).

``install()`` makes the fit use it (``invrender.fit.loop`` binds the function by name
when it builds its shading); ``python prefilter.py <invrender args>`` runs the CLI with
it installed, e.g. ``python prefilter.py fit configs/demo_minified.yaml --out ...``.
"""

from __future__ import annotations

import sys

import torch

import invrender.fit.loop as loop
from invrender.shading.brdf import safe_normalize
from invrender.shading.models import get_model


def shade_prefiltered(texels, tangent, bitangent, normal, view_dir, light_dir, light_scale,
                      frames, lights, model, constants):
    """``shade_fixed_samples`` with the mean normal's length kept (see module doc)."""
    spec = get_model(model)
    params, start = {}, 0
    for p in spec.params:
        params[p.name] = texels[:, None, start:start + p.channels]
        start += p.channels
    raw = texels[:, start:start + 3]
    length = raw.norm(dim=-1, keepdim=True).clamp(1e-4, 1.0)
    nt = safe_normalize(raw)
    n = safe_normalize(nt[:, 0:1] * tangent + nt[:, 1:2] * bitangent + nt[:, 2:3] * normal)
    n_ = n[:, None]
    if "roughness" in params:
        a2 = params["roughness"] ** 4 + ((1 - length) / length)[:, None]
        params["roughness"] = a2.clamp_max(1.0) ** 0.25
    if getattr(spec, "needs_tangent", False):
        t = safe_normalize(tangent - n * (n * tangent).sum(-1, keepdim=True))
        params["tangent"] = t[:, None]
        params["bitangent"] = torch.linalg.cross(n, t)[:, None]
    f = spec.brdf(n_, light_dir, view_dir[:, None], **params, **constants)
    cos_l = (n_ * light_dir).sum(-1, keepdim=True).clamp_min(0.0) * length[:, None]
    rad = f * light_scale * cos_l
    return rad.view(-1, frames, lights, 3).sum(2).reshape(-1, frames * 3)


def install() -> None:
    loop.shade_fixed_samples = shade_prefiltered


if __name__ == "__main__":
    install()
    from invrender.cli import main

    raise SystemExit(main(sys.argv[1:]))
