"""Per-texel observation statistics of the train frames, and what the fit makes of them.

From the fixed G-buffers, before the first step: how many pixels see each texel (all
cameras, the pixel area of every sub-pixel sample spread over the texels it reads —
its whole footprint where it is minified —, so foreshortening and minification are
counted), in how many lit frames,
from how many cameras, how foreshortened on average, and how many distinct light
directions light it (the effective rank of ``Σ l lᵀ``: 1 for one direction, 3 for
directions spanning space, which photometric stereo needs to fix a normal from diffuse
shading alone).

The fit uses them three ways:

- **Confidence** ``c = 1 − exp(−pixel_frames / κ)``: the priors of
  :mod:`invrender.fit.priors` act with weight ``1 − c``, so well-observed texels follow
  the data and poorly observed ones stay smooth and flat.
- **Shading confidence**: the same of the pixel frames that fix the albedo once the
  normal is free too (:func:`albedo_pixel_frames`). A texel lit from one direction at a
  grazing angle is seen by many pixel frames, but a darker albedo under a normal tilted
  toward the light shades it alike; the albedo's and the lobe's priors act there.
- **Resolvable detail**: the pixels that see a block of ``2^k × 2^k`` texels are the sum
  of its texels' pixels; level ``k`` of the map pyramid adds detail only where that sum
  reaches one pixel (:func:`level_masks`), so no texel is fitted from less than about
  one pixel — minified or grazing regions keep only the detail their pixels resolve.
  The lobe maps (roughness, shininess, …) count each pixel by how much it shows the
  lobe, ``1 − exp(−s / κ)`` with ``s`` the :func:`lobe_sensitivity`: a pixel that never
  sees the texel's highlight resolves none of its lobe (generalization suite, 30/60-s
  A/B: ``quad_minified``'s roughness RMSE 0.136 → 0.121, ``blob_area``'s 0.157 → 0.144 on
  the well-observed texels).
- **Map resolution** (:func:`choose_resolution`) when the dataset does not fix one: the
  largest power of two at which the median observed texel is still seen by a pixel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from invrender.fit.forward import FixedShading, SampleBatch
from invrender.fit.params import pyramid_shapes
from invrender.ops.texture import bilinear_operator
from invrender.render.core import shade_texels
from invrender.shading.models import Material

__all__ = ["Observation", "observe", "albedo_pixel_frames", "lobe_sensitivity", "level_masks",
           "choose_resolution", "block_confidences", "search_level"]


@dataclass(frozen=True)
class Observation:
    """Per-texel statistics ``[H, W]`` of a frame set.

    Attributes:
        pixels: pixel area that sees the texel, summed over the cameras.
        pixel_frames: the same, counted once per frame in which the sample is lit.
        cameras: number of cameras that see the texel (at least 0.05 pixel).
        foreshortening: mean ``cos θ`` between the view and the surface.
        light_rank: effective number of distinct light directions (1 to 3).
        confidence: ``(1 − exp(−pixel_frames / κ)) · min(1, pixels)``: observed in lit
            frames, and by at least a pixel (a texel seen only minified is not resolved,
            however many frames see it).
        lobe_confidence: the same for the lobe parameters (roughness, shininess, …),
            from how much the frames' radiance at the texel moves with them
            (:func:`lobe_sensitivity`); None until set.
        albedo_pixel_frames: the pixel frames that fix the albedo with the normal free
            (:func:`albedo_pixel_frames`); None: unknown.
        shading_confidence: ``confidence`` made from them; None: ``confidence``.
    """

    pixels: torch.Tensor
    pixel_frames: torch.Tensor
    cameras: torch.Tensor
    foreshortening: torch.Tensor
    light_rank: torch.Tensor
    confidence: torch.Tensor
    lobe_confidence: torch.Tensor | None = None
    albedo_pixel_frames: torch.Tensor | None = None
    shading_confidence: torch.Tensor | None = None

    @property
    def observed(self) -> torch.Tensor:
        """``[H, W]`` bool: some lit frame sees the texel."""
        return self.pixel_frames > 0

    @property
    def median_pixels(self) -> float:
        """The pixels that see the median observed texel (0 where none is observed)."""
        obs = self.observed
        return float(self.pixels[obs].median()) if bool(obs.any()) else 0.0

    def batch_pixels(self, batches: int) -> float:
        """The pixels one of ``batches`` equal pixel batches shows the median observed
        texel in; where the maps are minified, its block at :func:`search_level` (the
        detail the pixels resolve). 0 where no texel is observed."""
        return self.median_pixels * 4 ** search_level(self) / max(batches, 1)

    def summary(self, well: float = 0.5) -> dict[str, float]:
        """Counts for ``metrics.json``: texels unobserved, well observed (confidence >
        ``well``), and the median pixels per observed texel."""
        obs = self.observed
        return {"texels": int(obs.numel()), "texels_unobserved": int((~obs).sum()),
                "texels_well_observed": int((self.confidence > well).sum()),
                "median_pixels_per_texel": round(self.median_pixels, 4)}


def _splat(batch: SampleBatch | None, size: tuple[int, int], values: torch.Tensor,
           fixed: FixedShading | None = None) -> torch.Tensor:
    """``[H, W, C]`` the adjoint of the map lookups: each sample's ``values [N, C]``
    spread over the texels it reads — over its whole footprint where the lookups are
    prefiltered (``fixed``, the fit's own operator), else bilinearly."""
    if fixed is None:
        op = bilinear_operator(batch.uv, size, "clamp")
        m_t = op.matrix_t.to(dtype=values.dtype, device=values.device)
        return (m_t @ values).reshape(size[0], size[1], -1)
    table = values.new_zeros(size[0] * size[1], values.shape[1]).requires_grad_(True)
    with torch.enable_grad():
        (grad,) = torch.autograd.grad((fixed.look_up(table) * values).sum(), table)
    return grad.reshape(size[0], size[1], -1)


def observe(batch: SampleBatch, fixed: FixedShading, size: tuple[int, int],
            kappa: float = 1.0) -> Observation:
    """The statistics of ``batch`` (and its light tables ``fixed``) on an ``H × W`` grid."""
    n, f, k = batch.num_samples, fixed.frames, fixed.light.per_frame
    w = torch.full((n, 1), batch.weight, dtype=batch.uv.dtype, device=batch.uv.device)
    scale = fixed.light.weight.view(n, f, k, 3)
    lit = (scale.abs().sum(-1) > 0)  # [N, F, K]
    lit_frames = lit.any(-1).to(w.dtype)  # [N, F]
    cos_v = (batch.face_normal * batch.view_dir).sum(-1, keepdim=True).clamp(0.0, 1.0)
    # the light direction of each lit frame: the mean of its lit samples
    dirs = (fixed.light.direction.view(n, f, k, 3) * lit[..., None]).sum(2)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    outer = dirs[..., :, None] * dirs[..., None, :]  # [N, F, 3, 3]
    outer = (outer * lit_frames[..., None, None]).sum(1).reshape(n, 9)
    per_cam = torch.stack([(batch.sample_camera == c).to(w.dtype)
                           for c in range(int(batch.sample_camera.max()) + 1)], -1) \
        if n else w.new_zeros(0, 1)
    info = _shading_gradients(dirs, batch.face_normal, lit_frames)
    stats = _splat(batch, size, torch.cat([w, w * lit_frames.sum(1, keepdim=True), w * cos_v,
                                           w * outer, w * info, w * per_cam], 1), fixed)
    pixels, pf = stats[..., 0], stats[..., 1]
    fore = stats[..., 2] / pixels.clamp_min(1e-12)
    cov = stats[..., 3:12].reshape(*size, 3, 3)
    ev = torch.linalg.eigvalsh(cov.double().nan_to_num(0.0, 0.0, 0.0)).clamp_min(0.0)
    p = ev / ev.sum(-1, keepdim=True).clamp_min(1e-30)
    rank = torch.exp(-(p * torch.log(p.clamp_min(1e-30))).sum(-1)).to(w.dtype)
    rank = torch.where(pf > 0, rank, torch.zeros_like(rank))
    cameras = (stats[..., 22:] > 0.05).sum(-1).to(w.dtype)
    albedo_pf = albedo_pixel_frames(_symmetric4(stats[..., 12:22]))
    return Observation(pixels, pf, cameras, fore, rank, _confidence(pf, pixels, kappa),
                       albedo_pixel_frames=albedo_pf,
                       shading_confidence=_confidence(albedo_pf, pixels, kappa))


#: The prior on a texel's tilt in :func:`albedo_pixel_frames`, per pixel frame: its
#: normal is not free but tied to its neighbours' through the height.
TILT_PRIOR = 0.1

_UPPER = [(i, j) for i in range(4) for j in range(i, 4)]


def _shading_gradients(directions: torch.Tensor, normal: torch.Tensor,
                       lit: torch.Tensor) -> torch.Tensor:
    """``[N, 10]``: per sample, the upper triangle of ``Σ_f lit_f g_f g_fᵀ`` over its
    frames, ``g = (1, l_t / cos θ_l)`` the gradient of a diffuse pixel's log radiance
    ``log a + log(n · l)`` in ``log a`` and in the normal's tilt (``l_t``: the light
    direction's part in the tangent plane). ``directions [N, F, 3]``, ``normal [N, 3]``,
    ``lit [N, F]``."""
    n = normal[:, None, :]
    cos = (directions * n).sum(-1, keepdim=True).clamp_min(0.05)
    g = torch.cat([torch.ones_like(cos), (directions - cos * n) / cos], -1)  # [N, F, 4]
    return torch.stack([(g[..., i] * g[..., j] * lit).sum(1) for i, j in _UPPER], -1)


def _symmetric4(upper: torch.Tensor) -> torch.Tensor:
    """``[..., 4, 4]`` from the upper triangles ``[..., 10]`` of :func:`_shading_gradients`."""
    m = upper.new_zeros(*upper.shape[:-1], 4, 4)
    for k, (i, j) in enumerate(_UPPER):
        m[..., i, j] = m[..., j, i] = upper[..., k]
    return m


def albedo_pixel_frames(information: torch.Tensor, tilt_prior: float = TILT_PRIOR
                        ) -> torch.Tensor:
    """``[H, W]``: the pixel frames a texel's albedo is worth once its normal is free.

    ``information [H, W, 4, 4]`` is ``J = Σ g gᵀ`` over the pixel frames that see the
    texel (:func:`_shading_gradients`; ``J₀₀`` its pixel frames), in ``(log a, tilt)``.
    The albedo's share is the Schur complement ``J₀₀ − bᵀ (C + ε J₀₀ I)⁻¹ b`` (``b``,
    ``C``: ``J``'s tilt column and block; ``ε`` :data:`tilt_prior`), i.e. ``1 /
    (J⁻¹)₀₀`` with the tilt held by a prior of ``ε`` per pixel frame. It is ``J₀₀``
    where the light falls square on (a tilt then changes ``n · l`` to second order
    only) or comes from spread directions, and a small fraction of it where one light
    grazes the texel: the classical albedo–normal ambiguity of photometric stereo
    (Woodham 1980: three light directions fix both, one fixes neither)."""
    j00 = information[..., 0, 0]
    b = information[..., 1:, 0]
    eye = torch.eye(3, dtype=information.dtype, device=information.device)
    c = information[..., 1:, 1:] + tilt_prior * j00.clamp_min(1e-12)[..., None, None] * eye
    seen = j00 > 0
    out = torch.zeros_like(j00)
    if bool(seen.any()):
        x = torch.linalg.solve(c[seen], b[seen][..., None])[..., 0]
        out[seen] = (j00[seen] - (b[seen] * x).sum(-1)).clamp(0.0)
    return torch.minimum(out, j00.clamp_min(0.0))


def _confidence(pixel_frames: torch.Tensor, pixels: torch.Tensor, kappa: float
                ) -> torch.Tensor:
    """:attr:`Observation.confidence` from its pixel frames and pixels."""
    return (1.0 - torch.exp(-pixel_frames / kappa)) * pixels.clamp(0.0, 1.0)


def _block_sum(x: torch.Tensor, k: int) -> torch.Tensor:
    """``[H, W]`` each texel's block of ``2^k × 2^k`` texels' sum (``x`` at ``k = 0``)."""
    if k == 0:
        return x
    b = 2 ** k
    pooled = F.avg_pool2d(x[None, None], b, ceil_mode=True) * (b * b)
    return F.interpolate(pooled, scale_factor=b, mode="nearest")[0, 0, :x.shape[0],
                                                                   :x.shape[1]]


def block_confidences(obs: Observation, k: int, kappa: float
                      ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """``([H, W], [H, W] or None)``: the confidence and lobe confidence of each texel's
    block of ``2^k × 2^k`` texels (``obs``'s own at ``k = 0``), made from the blocks'
    sums as ``obs``'s are from a texel's: the block's pixel frames and pixels, and for
    the lobe ``1 − exp(−Σ s / κ) = 1 − Π (1 − informative)``, each texel's
    ``informative`` being its lobe confidence over its confidence."""
    if k == 0:
        return obs.confidence, obs.lobe_confidence
    conf = _confidence(_block_sum(obs.pixel_frames, k), _block_sum(obs.pixels, k), kappa)
    if obs.lobe_confidence is None:
        return conf, None
    informative = torch.where(obs.confidence > 0, obs.lobe_confidence
                              / obs.confidence.clamp_min(1e-12),
                              torch.zeros_like(obs.confidence)).clamp(0.0, 1.0)
    log_miss = torch.log1p(-informative.clamp(max=1.0 - 1e-6))
    return conf, (1.0 - torch.exp(_block_sum(log_miss, k))) * conf


def search_level(obs: Observation) -> int:
    """The scale ``k`` the search ranks its candidates at: the least ``k ≥ 0`` at which
    the median observed texel's block of ``2^k × 2^k`` texels is seen by a pixel. 0
    unless the maps are minified; where they are (``quad_minified``: 0.064 pixels per
    texel, ``k = 2``) no texel is well observed alone, but a block of them is, and the
    lobe is searched over such blocks (a blur ``2^k`` times wider; the trust summed
    over them) instead of not at all."""
    if not bool(obs.observed.any()):
        return 0
    median = obs.median_pixels
    if median >= 1.0:
        return 0
    return min(int(math.ceil(-math.log2(max(median, 1e-6)) / 2)), 8)


#: The most shading evaluations (samples × light samples) :func:`lobe_sensitivity`
#: spends; beyond it every m-th sample stands for its neighbours.
SENSITIVITY_EVALUATIONS = 8_000_000


def lobe_sensitivity(batch: SampleBatch, fixed: FixedShading, texels: torch.Tensor,
                     material: Material, size: tuple[int, int], loss_scale: float,
                     step: float = 0.05) -> torch.Tensor:
    """``[H, W]``: per texel, how much the train frames' radiance (in the log loss's units,
    ``log(1 + L/c)``) moves per unit of the lobe parameters, summed over the pixel-frames
    that see it (pixel area weighted): ``Σ |Δy| / step`` for a change of ``step`` of every
    lobe parameter's range, at the maps ``texels [N, C + 3]`` (the fit's start). Where no
    frame shows a texel's highlight this is near zero: the images say little about its
    lobe, however many pixels see it. With many light samples (area lights) every m-th
    sample is shaded, weighted m, so that at most :data:`SENSITIVITY_EVALUATIONS`
    evaluations are spent (a sample's neighbours see the same texels)."""
    spec = material.spec
    if not spec.lobe_params:
        return torch.zeros(size, dtype=batch.uv.dtype, device=batch.uv.device)
    n = len(texels)
    stride = max(1, math.ceil(fixed.table_entries / SENSITIVITY_EVALUATIONS))
    rows = torch.arange(0, n, stride, device=texels.device)
    args = (fixed.frame.rows(rows), fixed.view_dir[rows], fixed.light.rows(rows), material)
    with torch.no_grad():
        sub = texels[rows]
        base = shade_texels(sub, *args)
        moved = sub.clone()
        start = 0
        for p in spec.params:
            if p.lobe:
                sl = slice(start, start + p.channels)
                moved[:, sl] = (moved[:, sl] + step * (p.hi - p.lo)).clamp(p.lo, p.hi)
            start += p.channels
        other = shade_texels(moved, *args)
        dy = (torch.log1p(other / loss_scale) - torch.log1p(base / loss_scale)).abs()
        per_sample = texels.new_zeros(n, 1)
        per_sample[rows] = stride * dy.view(len(rows), fixed.frames, 3).mean(-1).sum(
            -1, keepdim=True)
        w = batch.weight * per_sample / step
    return _splat(batch, size, w, fixed)[..., 0]


def level_masks(pixels: torch.Tensor, levels: int, resolve_pixels: float = 1.0
                ) -> list[torch.Tensor]:
    """Per pyramid level ``k`` (:func:`~invrender.fit.params.pyramid_shapes`) a detail
    mask ``[h_k, w_k]`` in ``[0, 1]``: the pixels that see each level-``k`` texel (the
    sum over the level-0 texels it covers) divided by ``resolve_pixels``, clamped."""
    h, w = pixels.shape
    masks = []
    for hk, wk in pyramid_shapes(h, w, levels):
        area = (h / hk) * (w / wk)
        block = F.adaptive_avg_pool2d(pixels[None, None].float(), (hk, wk))[0, 0] * area
        masks.append((block / resolve_pixels).clamp(0.0, 1.0))
    return masks


def choose_resolution(batch: SampleBatch, reference: int = 256, lo: int = 32,
                      hi: int = 2048) -> int:
    """The largest power of two ``R`` in ``[lo, hi]`` at which the median observed
    texel of an ``R × R`` map is seen by at least one pixel (pixels per texel scale as
    ``1/R²``, measured once at ``reference``)."""
    w = torch.full((batch.num_samples, 1), batch.weight, dtype=batch.uv.dtype,
                   device=batch.uv.device)
    pixels = _splat(batch, (reference, reference), w)[..., 0]
    seen = pixels > 0
    if not bool(seen.any()):
        return reference
    med = float(pixels[seen].median())
    best = reference * math.sqrt(max(med, 1e-12))
    r = 2 ** int(math.floor(math.log2(max(best, 1.0))))
    return int(min(max(r, lo), hi))
