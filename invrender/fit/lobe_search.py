"""A global search of the specular lobe per texel, with the diffuse colour solved in
closed form for each candidate (variable projection).

Gradient descent on the lobe (roughness, shininess, …) stalls in local minima: the
diffuse colour absorbs whatever the lobe gets wrong early, and the two settle on a
combination that fits the train pixels but not a new view. Once the normals have settled
(at the end of the lobe's hold, :mod:`invrender.fit.lobe_hold`), the fit therefore
searches the lobe directly: for each candidate value ``t`` of the lobe parameters
(:data:`CANDIDATES` values over each lobe parameter's range, finer toward the narrow
lobes, :func:`candidate_value`; all lobe parameters moved together), the radiance of every sample
is affine in the diffuse colour ``a`` (``L = a·D(t) + S(t)``, both terms from two
evaluations of the shading core), so the least-squares colour of each texel is
``a_t = Σ w D (y − S) / Σ w D²`` over the pixel-frames that see it (sums spread over the
texels through the adjoint of the map lookups). The candidate with the lowest image
loss at each texel (costs blurred over a few texels, so neighbours choose coherently)
wins; then each texel's winner is refined by two more candidates half a spacing either
side of it (:data:`REFINE`). The well-observed texels where the winner beats the current
maps at that texel by a clear margin, and beats no lobe at all (:data:`BARE_MARGIN`),
move to it
(:meth:`~invrender.fit.params.MaterialParams.move_to`; the others keep their values).
Models whose radiance is not affine in their diffuse parameter (``principled``: the base
colour tints the specular) skip it.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from invrender.fit.forward import PixelBatch
from invrender.fit.losses import TargetLoss
from invrender.fit.observation import _splat
from invrender.render.core import shade_texels, texel_table
from invrender.shading.models import Material, ParamSpec

__all__ = ["lobe_search", "LobeFound", "BARE_MARGIN", "CANDIDATES", "SPREAD",
           "MoveTest", "FIRST_MOVES", "candidate_value", "candidate_position"]

#: Values of the lobe tried per texel (spread over each lobe parameter's range).
CANDIDATES = 12

#: Then, per texel, its best candidate offset by these fractions of the spacing.
REFINE = (-0.5, 0.5)

#: A texel moves only where its best candidate's blurred cost is below the cost with no
#: lobe at all (the diffuse colour solved alone) by more than this fraction of it.
BARE_MARGIN = 0.05

#: A texel moves only where the worst candidate's blurred cost exceeds the best's by
#: more than this fraction of it.
SPREAD = 0.25


class MoveTest(NamedTuple):
    """Where :func:`lobe_search` moves a texel to its best candidate."""

    margin: float = 0.25
    """Its cost below ``1 − margin`` times the current maps' cost at that texel."""
    bare: float | None = BARE_MARGIN
    """Its blurred cost below the diffuse term's alone by this fraction of it (None: no
    such test)."""


#: The first search's test (and :func:`lobe_search`'s default).
FIRST_MOVES = MoveTest()


class LobeFound(NamedTuple):
    """What :func:`lobe_search` found."""

    values: dict[str, torch.Tensor]
    """``{lobe param: [H, W, 1], diffuse param: [H, W, C]}`` the best candidate per texel."""
    moved: torch.Tensor
    """``[H, W]`` bool: the texels to move to it."""
    cost: float
    """The best candidates' image loss summed over the texels allowed to move (comparable
    between two searches over the same pixels)."""


class _Best(NamedTuple):
    """The best candidate so far per texel: blurred and own cost, ``t``, diffuse."""

    cost: torch.Tensor
    raw: torch.Tensor
    t: torch.Tensor
    diffuse: torch.Tensor

    def merge(self, other: _Best) -> _Best:
        """Per texel, whichever has the lower blurred cost."""
        better = other.cost < self.cost
        return _Best(torch.where(better, other.cost, self.cost),
                     torch.where(better, other.raw, self.raw),
                     torch.where(better, other.t, self.t),
                     torch.where(better[..., None], other.diffuse, self.diffuse))


def candidate_value(p: ParamSpec, t: float | torch.Tensor) -> float | torch.Tensor:
    """The candidate at ``t`` in ``[0, 1]`` of ``p``'s range: geometric for a ``log``
    parameter; for a non-negative one uniform in its square root (roughness 0.02–1:
    0.02, 0.048, 0.088, 0.14, …, 0.84, 1), so the narrow lobes, whose highlights change
    fastest with it, are sampled finer than a linear spacing would, and the broad ones
    coarser than a geometric one; else linear."""
    if p.log:
        return p.lo * (p.hi / p.lo) ** t
    if p.lo >= 0:
        return (math.sqrt(p.lo) + t * (math.sqrt(p.hi) - math.sqrt(p.lo))) ** 2
    return p.lo + t * (p.hi - p.lo)


def candidate_position(p: ParamSpec, v: torch.Tensor) -> torch.Tensor:
    """``[H, W]`` the place ``t`` in ``[0, 1]`` of ``p``'s range of the map ``v [H, W, C]``
    (its first channel, clamped to the range): the inverse of :func:`candidate_value`."""
    x = v[..., 0].clamp(p.lo, p.hi)
    if p.log:
        t = torch.log(x / p.lo) / math.log(p.hi / p.lo)
    elif p.lo >= 0:
        t = (x.sqrt() - math.sqrt(p.lo)) / (math.sqrt(p.hi) - math.sqrt(p.lo))
    else:
        t = (x - p.lo) / (p.hi - p.lo)
    return t.clamp(0.0, 1.0)


def _blur(x: torch.Tensor, sigma: float = 1.5) -> torch.Tensor:
    """``[H, W]`` separable Gaussian blur (edges replicated)."""
    r = int(math.ceil(3 * sigma))
    k = torch.exp(-0.5 * (torch.arange(-r, r + 1, dtype=x.dtype, device=x.device) / sigma) ** 2)
    k = (k / k.sum()).view(1, 1, -1)
    y = torch.nn.functional.pad(x[None, None], (r, r, r, r), mode="replicate")
    y = torch.nn.functional.conv2d(y, k[..., None, :])
    return torch.nn.functional.conv2d(y, k[..., :, None])[0, 0]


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
        self.target_loss = TargetLoss(self.targets, *loss)
        self.sharing = False  # share_diffuse
        self.shared: tuple[torch.Tensor, torch.Tensor] | None = None  # the kept term

    def texels_with(self, lobe_t: float | torch.Tensor, a: float | torch.Tensor
                    ) -> torch.Tensor:
        """The looked-up texels with the lobe at ``lobe_t`` (one value, or ``[H, W]`` per
        texel) and the diffuse parameter at ``a``."""
        m = dict(self.maps)
        for p in self.spec.lobe_params:
            ref = self.maps[p.name]
            v = candidate_value(p, lobe_t)
            m[p.name] = (torch.full_like(ref, v) if isinstance(v, float)
                         else v[..., None].to(ref.dtype).expand_as(ref))
        ref = self.maps[self.d]
        m[self.d] = torch.as_tensor(a, dtype=ref.dtype, device=ref.device).expand_as(ref)
        return self.fixed.look_up(texel_table(m, self.spec))

    def shade(self, texels: torch.Tensor) -> torch.Tensor:
        fx = self.fixed
        return shade_texels(texels, fx.frame, fx.view_dir, fx.light, self.material)

    def cost_of(self, lit: torch.Tensor) -> torch.Tensor:
        """``[H, W]`` the image loss of radiance ``lit [N, F·3]`` per texel."""
        per = self.target_loss(lit) * self.valid
        w = self.fixed.weight * per.sum(1, keepdim=True)
        return _splat(None, self.size, w, self.fixed)[..., 0]

    def _den(self, dd: torch.Tensor) -> torch.Tensor:
        fx = self.fixed
        n, frames = fx.sample_pixel.numel(), fx.frames
        return _splat(None, self.size, (fx.weight * self.valid * dd * dd)
                      .view(n, frames, 3).sum(1), fx)

    def _probe(self, t: float, a: float, probe: int = 4096) -> torch.Tensor:
        """The radiance of the first ``probe`` samples with the lobe at ``t`` and the
        diffuse parameter at ``a``."""
        fx, m = self.fixed, probe
        return shade_texels(self.texels_with(t, a)[:m], fx.frame.rows(slice(m)),
                            fx.view_dir[:m], fx.light.rows(slice(m)), self.material)

    def affine(self) -> bool:
        """Whether the radiance is affine in the diffuse parameter (checked at one
        point, on the probe samples)."""
        lit = [self._probe(0.5, a) for a in (0.0, 0.5, 1.0)]
        mid = 0.5 * (lit[0] + lit[2])
        return bool(torch.allclose(lit[1], mid, rtol=1e-4,
                                   atol=1e-6 * float(mid.abs().max())))

    def share_diffuse(self) -> bool:
        """Where the diffuse term does not depend on the lobe (checked on the probe
        samples at both ends of its range: Lambert beside GGX, not Oren-Nayar's sigma),
        the first candidate's is kept for every later one; returns whether it is."""
        lit = {(t, a): self._probe(t, a) for t in (0.0, 1.0) for a in (0.0, 1.0)}
        lo, hi = lit[0.0, 1.0] - lit[0.0, 0.0], lit[1.0, 1.0] - lit[1.0, 0.0]
        # the difference of two radiances carries their rounding: a narrow lobe's peak
        # sets the tolerance
        tol = 1e-5 * max(float(lit[0.0, 1.0].abs().max()), float(lit[1.0, 1.0].abs().max()),
                         1e-30)
        self.sharing = bool(torch.allclose(lo, hi, rtol=1e-4, atol=tol))
        return self.sharing

    def candidate(self, t: float | torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(cost [H, W], diffuse [H, W, C], observation weight [H, W])`` of the lobe at
        ``t`` with the least-squares diffuse colour of every texel."""
        s0 = self.shade(self.texels_with(t, 0.0))
        if self.shared is not None:
            dd, den = self.shared
        else:
            dd = self.shade(self.texels_with(t, 1.0)) - s0
            den = self._den(dd)
            if self.sharing:
                self.shared = (dd, den)
        return self._solved(s0, dd, den)

    def without_lobe(self) -> torch.Tensor:
        """``[H, W]`` :meth:`candidate`'s cost with the lobe off: the diffuse term alone,
        its colour solved (where that term is kept for every candidate,
        :meth:`share_diffuse`)."""
        assert self.shared is not None
        dd, den = self.shared
        return self._solved(torch.zeros_like(dd), dd, den)[0]

    def _solved(self, s0: torch.Tensor, dd: torch.Tensor, den: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`candidate`'s figures from the radiance ``s0 [N, F·3]`` at diffuse 0, its
        derivative ``dd`` in the diffuse parameter and ``den``, the splatted ``dd²``."""
        fx = self.fixed
        n, frames, dp = fx.sample_pixel.numel(), fx.frames, self.spec.param(self.d)
        num = _splat(None, self.size, (fx.weight * self.valid * dd * (self.targets - s0))
                     .view(n, frames, 3).sum(1), fx)
        a = (num / den.clamp_min(1e-12)).clamp(dp.lo, dp.hi)[..., :dp.channels]
        a_s = fx.look_up(a.reshape(-1, dp.channels))
        a_s = a_s.repeat(1, frames) if dp.channels == 3 else a_s.expand(-1, frames * 3)
        return self.cost_of(a_s * dd + s0), a, den.sum(-1)


def lobe_search(pixels: PixelBatch, maps: dict[str, torch.Tensor], material: Material,
                size: tuple[int, int], loss: tuple[str, float],
                trust: torch.Tensor | None = None, *, moves: MoveTest = FIRST_MOVES,
                blur: float = 1.5) -> LobeFound | None:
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
        moves: where a texel moves (:class:`MoveTest`). It moves only where the best
            candidate's cost at that texel is below ``1 − margin`` times the current
            maps' cost there; where the candidates' blurred costs differ by more than
            :data:`SPREAD` of the best (the lobe is informative there: elsewhere the
            winner would be arbitrary); and, where the diffuse term does not depend on
            the lobe, where the best beats the diffuse term alone by ``bare`` (off its
            peak a narrow lobe shows nothing, so on pixels that show no highlight the
            narrowest candidates all fit as well as no lobe: the data does not show the
            lobe's width there).
        blur: the standard deviation, in texels, of the blur of the costs.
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
        if not search.affine():
            return None
        search.share_diffuse()
        raw_current = search.cost_of(search.shade(fixed.look_up(texel_table(maps, spec))))
        best: _Best | None = None
        worst_cost = seen_weight = None
        for t in torch.linspace(0.0, 1.0, CANDIDATES, device="cpu").tolist():
            raw, a, seen_weight = search.candidate(t)
            found = _Best(_blur(raw, blur), raw, torch.full_like(raw, t), a)
            worst_cost = found.cost if worst_cost is None else torch.maximum(worst_cost,
                                                                            found.cost)
            best = found if best is None else best.merge(found)
        coarse_t, spacing = best.t, 1.0 / (CANDIDATES - 1)
        for offset in REFINE:  # each texel's winner, offset
            t = (coarse_t + offset * spacing).clamp(0.0, 1.0)
            raw, a, _ = search.candidate(t)
            best = best.merge(_Best(_blur(raw, blur), raw, t, a))
        best_cost, best_raw, best_t, best_a = best
        # the narrow lobes show no highlight off their peak: where the best candidate
        # barely beats no lobe at all, the texel's pixels do not show its lobe
        lobe_shown = torch.ones_like(best_cost, dtype=torch.bool)
        if search.shared is not None and moves.bare is not None:
            bare = _blur(search.without_lobe(), blur)
            lobe_shown = bare - best_cost > moves.bare * best_cost
        # texels no frame sees keep their values, and so do those the search does not
        # improve by a clear margin (it escapes local minima; it does not add noise).
        # The blur makes neighbours choose coherently, but a texel moves alone: whether
        # it gains is its own cost against its own (a blurred current cost would mix in
        # neighbours that already fit, and keep a small wrong patch where it is)
        seen = seen_weight > 1e-9
        moved = (seen & lobe_shown & (best_raw < (1.0 - moves.margin) * raw_current)
                 & (worst_cost - best_cost > SPREAD * best_cost))
        if trust is not None:
            moved &= trust
            seen &= trust
        cost = float(best_raw[seen].sum())
    out = {spec.diffuse_param: best_a}
    for p in spec.lobe_params:
        out[p.name] = candidate_value(p, best_t)[..., None].expand(*best_t.shape, p.channels)
    return LobeFound(out, moved, cost)
