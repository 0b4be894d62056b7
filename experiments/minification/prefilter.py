"""A candidate change to the shading kernel (``invrender.render.core.shade_texels``'s
elementwise part) for mipmapped lookups, tried here without touching the library.

A mip level stores the *average* of unit normals; its length ``|n̄| ≤ 1`` says how much
the normals under the footprint disagree. The library renormalises it, which shades the
footprint as if it were flat at the mean orientation. For a Lambert term the exact
footprint average is ``albedo/π · (n̄ · l)`` (linear in ``n``, away from the horizon),
so this version keeps ``|n̄|`` as a factor on the cosine; for models with a
``roughness`` parameter it also widens the lobe the Toksvig way
(``α'² = α² + (1 − |n̄|)/|n̄|``, ``α = roughness²``) and divides the factor back out of
the specular part only approximately (it scales the whole radiance, which is exact for
the diffuse part and a first-order correction for the lobe).

``shade_prefiltered`` has the signature of a shading kernel (the ``kernel`` argument of
``invrender.fit.forward.render_fixed``). ``install()`` makes every
``invrender.fit.loop.Fitter`` shade with it (its ``kernel``, run eagerly: the
``compiled`` entry of such a fit's ``metrics.json`` only says that a kernel other than
the library's default was used); ``python prefilter.py <invrender args>`` runs the CLI
with it installed, e.g. ``python prefilter.py fit configs/demo_minified.yaml --out ...``.
"""

from __future__ import annotations

import sys

import invrender.fit.loop as loop
from invrender.mapping.frame import SurfaceFrame, perturb_normal
from invrender.render.core import split_texels
from invrender.shading.brdf import safe_normalize
from invrender.shading.models import get_model


def shade_prefiltered(texels, tangent, bitangent, normal, view_dir, light_dir, light_scale,
                      frames, lights, model, constants):
    """The library's shading kernel with the mean normal's length kept (module doc)."""
    spec = get_model(model)
    params, raw = split_texels(texels, spec)
    params = {k: v[:, None] for k, v in params.items()}
    length = raw.norm(dim=-1, keepdim=True).clamp(1e-4, 1.0)
    n = perturb_normal(SurfaceFrame(normal, tangent, bitangent), raw)
    n_ = n[:, None]
    if "roughness" in params:
        a2 = params["roughness"] ** 4 + ((1 - length) / length)[:, None]
        params["roughness"] = a2.clamp_max(1.0) ** 0.25
    if spec.needs_tangent:
        t = safe_normalize(tangent - n * (n * tangent).sum(-1, keepdim=True))
        params["tangent"] = t[:, None]
    f = spec.brdf(n_, light_dir, view_dir[:, None], **params, **constants)
    cos_l = (n_ * light_dir).sum(-1, keepdim=True).clamp_min(0.0) * length[:, None]
    rad = f * light_scale * cos_l
    return rad.view(-1, frames, lights, rad.shape[-1]).sum(2).reshape(-1, frames * 3)


def install() -> None:
    """Every Fitter created from now on shades with :func:`shade_prefiltered`."""
    init = loop.Fitter.__init__

    def patched(self, *args, **kwargs):
        init(self, *args, **kwargs)
        self.kernel = shade_prefiltered

    loop.Fitter.__init__ = patched


if __name__ == "__main__":
    install()
    from invrender.cli import main

    raise SystemExit(main(sys.argv[1:]))
