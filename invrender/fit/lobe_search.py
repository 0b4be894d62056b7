"""A global search of the specular lobe per texel, with the diffuse colour solved in
closed form for each candidate (variable projection).

Gradient descent on the lobe (roughness, shininess, …) stalls in local minima: the
diffuse colour absorbs whatever the lobe gets wrong early, and the two settle on a
combination that fits the train pixels but not a new view. Once the normals have settled
(at the end of ``fit.optim.lobe_delay``), the fit therefore searches the lobe directly:
for each candidate value ``t`` of the lobe parameters (``G`` values spread over each
lobe parameter's range, all lobe parameters moved together), the radiance of every
sample is affine in the diffuse colour ``a`` (``L = a·D(t) + S(t)``, both terms from
two evaluations of the shading core), so the least-squares colour of each texel is
``a_t = Σ w D (y − S) / Σ w D²`` over the pixel-frames that see it (sums spread over the
texels through the adjoint of the map lookups); the candidate with the lowest image loss
at each texel (costs blurred over a few texels, so neighbours choose coherently) wins,
and the well-observed texels where it beats the current maps by a clear margin move to
it (:meth:`~invrender.fit.params.MaterialParams.move_to`; the others keep their values). Models
whose radiance is not affine in their diffuse parameter (``principled``: the base colour
tints the specular) skip it.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from invrender.fit.forward import FixedShading, PixelBatch
from invrender.fit.losses import image_loss
from invrender.fit.observation import _splat
from invrender.render.core import shade_texels, texel_table
from invrender.shading.models import Material, ParamSpec

__all__ = ["lobe_search", "LobeFound", "CANDIDATES"]

#: Values of the lobe tried per texel (spread over each lobe parameter's range).
CANDIDATES = 12


class LobeFound(NamedTuple):
    """What :func:`lobe_search` found."""

    values: dict[str, torch.Tensor]
    """``{lobe param: [H, W, 1], diffuse param: [H, W, C]}`` the best candidate per texel."""
    moved: torch.Tensor
    """``[H, W]`` bool: the texels to move to it."""
    cost: float
    """The best candidates' image loss summed over the texels allowed to move (comparable
    between two searches over the same pixels)."""


def _value(p: ParamSpec, t: float) -> float:
    if p.log:
        return math.exp(math.log(p.lo) + t * (math.log(p.hi) - math.log(p.lo)))
    return p.lo + t * (p.hi - p.lo)


def _blur(x: torch.Tensor, sigma: float = 1.5) -> torch.Tensor:
    """``[H, W]`` separable Gaussian blur (edges replicated)."""
    r = int(math.ceil(3 * sigma))
    k = torch.exp(-0.5 * (torch.arange(-r, r + 1, dtype=x.dtype, device=x.device) / sigma) ** 2)
    k = (k / k.sum()).view(1, 1, -1)
    y = torch.nn.functional.pad(x[None, None], (r, r, r, r), mode="replicate")
    y = torch.nn.functional.conv2d(y, k[..., None, :])
    return torch.nn.functional.conv2d(y, k[..., :, None])[0, 0]


def _affine(texels_of, fixed: FixedShading, material: Material, probe: int = 4096) -> bool:
    """Whether the radiance is affine in the diffuse parameter (checked at one point, on
    the first ``probe`` samples)."""
    m, fr, light = probe, fixed.frame, fixed.light
    lit = [shade_texels(texels_of(a)[:m], fr.rows(slice(m)), fixed.view_dir[:m],
                        light.rows(slice(m)), material)
           for a in (0.0, 0.5, 1.0)]
    mid = 0.5 * (lit[0] + lit[2])
    return bool(torch.allclose(lit[1], mid, rtol=1e-4, atol=1e-6 * float(mid.abs().max())))


class _Search:
    """The candidates' evaluation over one frame set (see :func:`lobe_search`)."""

    def __init__(self, pixels: PixelBatch, maps: dict[str, torch.Tensor],
                 material: Material, size: tuple[int, int], loss: tuple[str, float]):
        fixed = pixels.fixed
        self.fixed, self.maps, self.material = fixed, maps, material
        self.size, self.loss = size, loss
        self.spec = material.spec
        self.d = self.spec.diffuse_param
        n = fixed.sample_pixel.numel()
        targets, valid = pixels.targets, pixels.frame_valid
        if fixed.padded:  # padding samples read a zero-weight pixel
            targets = torch.cat([targets, targets.new_zeros(1, *targets.shape[1:])])
            valid = torch.cat([valid, valid.new_zeros(1, valid.shape[1])])
        self.targets = targets[fixed.sample_pixel].reshape(n, -1)  # [N, F·3]
        self.valid = valid[fixed.sample_pixel].repeat_interleave(3, 1)

    def texels_with(self, lobe_t: float, a: float | torch.Tensor) -> torch.Tensor:
        m = dict(self.maps)
        for p in self.spec.lobe_params:
            m[p.name] = torch.full_like(self.maps[p.name], _value(p, lobe_t))
        ref = self.maps[self.d]
        m[self.d] = torch.as_tensor(a, dtype=ref.dtype, device=ref.device).expand_as(ref)
        return self.fixed.look_up(texel_table(m, self.spec))

    def shade(self, texels: torch.Tensor) -> torch.Tensor:
        fx = self.fixed
        return shade_texels(texels, fx.frame, fx.view_dir, fx.light, self.material)

    def cost_of(self, lit: torch.Tensor) -> torch.Tensor:
        """``[H, W]`` the image loss of radiance ``lit [N, F·3]`` per texel, blurred."""
        per = image_loss(lit, self.targets, *self.loss, reduce=False) * self.valid
        w = self.fixed.weight * per.sum(1, keepdim=True)
        return _blur(_splat(None, self.size, w, self.fixed)[..., 0])

    def candidate(self, t: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(cost [H, W], diffuse [H, W, C], observation weight [H, W])`` of the lobe at
        ``t`` with the least-squares diffuse colour of every texel."""
        fx = self.fixed
        n, frames, w = fx.sample_pixel.numel(), fx.frames, fx.weight
        dp = self.spec.param(self.d)
        s0 = self.shade(self.texels_with(t, 0.0))
        dd = self.shade(self.texels_with(t, 1.0)) - s0
        num = _splat(None, self.size, (w * self.valid * dd * (self.targets - s0))
                     .view(n, frames, 3).sum(1), fx)
        den = _splat(None, self.size, (w * self.valid * dd * dd).view(n, frames, 3).sum(1), fx)
        a = (num / den.clamp_min(1e-12)).clamp(dp.lo, dp.hi)[..., :dp.channels]
        a_s = fx.look_up(a.reshape(-1, dp.channels))
        a_s = a_s.repeat(1, frames) if dp.channels == 3 else a_s.expand(-1, frames * 3)
        return self.cost_of(a_s * dd + s0), a, den.sum(-1)


def lobe_search(pixels: PixelBatch, maps: dict[str, torch.Tensor], material: Material,
                size: tuple[int, int], loss: tuple[str, float],
                trust: torch.Tensor | None = None, *, margin: float = 0.25
                ) -> LobeFound | None:
    """The best lobe parameters and diffuse colour per texel (module docstring), over
    :data:`CANDIDATES` values of the lobe.

    Args:
        pixels: the pixels the candidates are ranked on (all train pixels, or a random
            batch of them where the fit shades batches: the search then costs about as
            much as ``2·CANDIDATES`` eager steps).
        maps: the current maps (the normal and the other parameters stay as they are).
        loss: ``(kind, scale)`` of the image loss the candidates are ranked by (each
            candidate's cost per texel blurred over its neighbourhood, so neighbouring
            texels choose coherently).
        trust: ``[H, W]`` bool, the texels allowed to move (well observed).
        margin: a texel moves only where the best candidate's cost is below
            ``1 − margin`` times the current maps' cost, and where the candidates' costs
            differ by more than ``margin`` of the best (the lobe is informative there:
            elsewhere the winner would be arbitrary).
    Returns:
        a :class:`LobeFound`, or None for a model without lobe parameters, without a
        diffuse parameter, or not affine in it.
    """
    spec = material.spec
    if not spec.lobe_params or spec.diffuse_param is None:
        return None
    search = _Search(pixels, maps, material, size, loss)
    fixed = pixels.fixed
    with torch.no_grad():
        if not _affine(lambda a: search.texels_with(0.5, a), fixed, material):
            return None
        current = search.cost_of(search.shade(fixed.look_up(texel_table(maps, spec))))
        best_cost = best_t = best_a = worst_cost = seen_weight = None
        for t in torch.linspace(0.0, 1.0, CANDIDATES, device="cpu").tolist():
            cost, a, seen_weight = search.candidate(t)
            worst_cost = cost if worst_cost is None else torch.maximum(worst_cost, cost)
            if best_cost is None:
                best_cost, best_a, best_t = cost, a, torch.full_like(cost, t)
                continue
            better = cost < best_cost
            best_cost = torch.where(better, cost, best_cost)
            best_t = torch.where(better, torch.full_like(cost, t), best_t)
            best_a = torch.where(better[..., None], a, best_a)
        # texels no frame sees keep their values, and so do those the search does not
        # improve by a clear margin (it escapes local minima; it does not add noise)
        seen = seen_weight > 1e-9
        moved = (seen & (best_cost < (1.0 - margin) * current)
                 & (worst_cost - best_cost > margin * best_cost))
        if trust is not None:
            moved &= trust
            seen &= trust
        cost = float(best_cost[seen].sum())
    out = {spec.diffuse_param: best_a}
    for p in spec.lobe_params:
        lo, hi = (math.log(p.lo), math.log(p.hi)) if p.log else (p.lo, p.hi)
        v = lo + best_t * (hi - lo)
        out[p.name] = (torch.exp(v) if p.log else v)[..., None].expand(*best_t.shape,
                                                                       p.channels)
    return LobeFound(out, moved, cost)
