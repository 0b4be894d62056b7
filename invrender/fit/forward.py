"""The fit's cached forward model: rasterize once, precompute what stays fixed, shade.

With the geometry and the cameras fixed, every camera is rasterized once into a
:class:`~invrender.render.gbuffer.GBuffer`; the G-buffers of a split are concatenated
into one :class:`SampleBatch` (all frames shaded in one pass, so the tensor shapes are
fixed and the step compiles into a few fused kernels). What does not depend on the
maps is then precomputed once (:class:`FixedShading`): the map lookups at the fixed uv
as a sparse operator (prefiltered over each sample's footprint where it is minified),
and per sample, frame and light sample the direction and the weight ``E`` with the
horizon rule and the shadow rays already applied. A step is then one sparse product,
the shading core (:func:`~invrender.render.core.shade_texels`) and the box filter.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import cached_property

import torch

from invrender.fit.relief import ReliefLookup
from invrender.mapping.frame import SurfaceFrame
from invrender.ops.texture import (
    LinearOperator,
    bilinear_operator,
    build_mips,
    max_minification,
    mip_operator,
    mip_table,
    scatter_operator,
)
from invrender.render.core import (
    Kernel,
    LightSamples,
    SurfacePoints,
    frame_incident,
    shade_texels,
)
from invrender.render.gbuffer import GBuffer
from invrender.scene.lights import Light, is_dark
from invrender.shading.lights import Occlusion
from invrender.shading.models import Material
from invrender.shading.settings import RenderSettings

__all__ = ["SampleBatch", "make_batch", "FixedShading", "prepare_fixed", "render_fixed",
           "PixelBatch", "pixel_batches", "pixel_union", "LitEntries", "with_lit_entries",
           "dark_lights"]

_GB_FIELDS = ("uv", "uv_grad", "position", "view_dir", "face_normal")


@dataclass(frozen=True)
class SampleBatch:
    """The G-buffers of several cameras concatenated (``N`` samples, ``P`` covered
    pixels), with the frames of each camera padded to ``F``.

    Attributes:
        uv ``[N, 2]``; uv_grad ``[N, 4]``; position, view_dir, face_normal ``[N, 3]``;
        frame: the samples' surface frames; sample_camera, sample_pixel ``[N]`` (index
        into the ``P`` covered pixels); stratum ``[N]`` (place in the pixel, as
        :attr:`GBuffer.stratum`); lights: per camera, per frame, the lights that
        were on; targets ``[P, F, 3]``; frame_valid ``[P, F]`` (1 where the pixel's
        camera has that frame); frame_ids ``[C][F]`` dataset frame indices (``-1`` for
        padding); pixel_camera, pixel_index ``[P]`` (camera and ``row·W + col``);
        weight: the box filter's ``1/s²``.
    """

    uv: torch.Tensor
    uv_grad: torch.Tensor
    position: torch.Tensor
    view_dir: torch.Tensor
    face_normal: torch.Tensor
    frame: SurfaceFrame
    sample_camera: torch.Tensor
    sample_pixel: torch.Tensor
    stratum: torch.Tensor
    lights: list[list[list[Light]]]
    targets: torch.Tensor
    frame_valid: torch.Tensor
    frame_ids: list[list[int]]
    pixel_camera: torch.Tensor
    pixel_index: torch.Tensor
    weight: float

    @property
    def num_samples(self) -> int:
        return int(self.uv.shape[0])

    @property
    def num_pixels(self) -> int:
        return int(self.targets.shape[0])

    @property
    def frames(self) -> int:
        return int(self.frame_valid.shape[1])


def make_batch(gbuffers: Sequence[GBuffer], frame_ids: Sequence[Sequence[int]],
               lights: Sequence[Sequence[Sequence[Light]]],
               targets: Sequence[torch.Tensor] | None) -> SampleBatch:
    """Concatenate cameras' G-buffers (same supersampling, device and dtype) and their
    frames.

    Args:
        frame_ids: per camera, the dataset indices of its frames.
        lights: per camera, per frame, the lights that were on.
        targets: per camera ``[Fr, H·W, 3]`` images, or None (zeros).
    """
    if not gbuffers:
        raise ValueError("make_batch needs at least one camera")
    dev, dtype = gbuffers[0].uv.device, gbuffers[0].uv.dtype
    n_frames = max(len(f) for f in frame_ids)
    parts: dict[str, list[torch.Tensor]] = {k: [] for k in (
        *_GB_FIELDS, "normal", "tangent", "bitangent", "sample_camera", "sample_pixel",
        "stratum", "targets", "frame_valid", "pixel_camera", "pixel_index")}
    offset = 0
    for c, gb in enumerate(gbuffers):
        pix = torch.nonzero(gb.coverage > 0).squeeze(1)
        compact = torch.full((gb.height * gb.width,), -1, dtype=torch.long, device=dev)
        compact[pix] = torch.arange(len(pix), device=dev) + offset
        for k in _GB_FIELDS:
            parts[k].append(getattr(gb, k))
        for k in ("normal", "tangent", "bitangent"):
            parts[k].append(getattr(gb.frame, k))
        parts["sample_camera"].append(torch.full((gb.num_samples,), c, dtype=torch.long,
                                                 device=dev))
        parts["sample_pixel"].append(compact[gb.pixel])
        parts["stratum"].append(gb.stratum)
        n_fr = len(frame_ids[c])
        tgt = torch.zeros(len(pix), n_frames, 3, dtype=dtype, device=dev)
        if targets is not None:
            tgt[:, :n_fr] = targets[c].to(dev, dtype)[:, pix].permute(1, 0, 2)
        parts["targets"].append(tgt)
        valid = torch.zeros(len(pix), n_frames, dtype=dtype, device=dev)
        valid[:, :n_fr] = 1.0
        parts["frame_valid"].append(valid)
        parts["pixel_camera"].append(torch.full((len(pix),), c, dtype=torch.long, device=dev))
        parts["pixel_index"].append(pix)
        offset += len(pix)
    cat = {k: torch.cat(v) for k, v in parts.items()}
    frame = SurfaceFrame(cat.pop("normal"), cat.pop("tangent"), cat.pop("bitangent"))
    ids = [list(f) + [-1] * (n_frames - len(f)) for f in frame_ids]
    return SampleBatch(frame=frame, lights=[[list(fl) for fl in cam] for cam in lights],
                       frame_ids=ids, weight=gbuffers[0].weight, **cat)


@dataclass(frozen=True)
class LitEntries:
    """The ``E`` non-zero (sample, light slot) pairs of a :class:`FixedShading`'s light
    table, with what shading them needs gathered once.

    Attributes:
        sample: ``[E]`` the entry's sample; flat: ``[E]`` its row of the ``[N·F·K]``
        light table (``sample·F·K + slot``); out: ``[E]`` its pixel and frame
        (``pixel·F + frame``, into ``[P + padded, F]``); frame, view_dir: the sample's,
        ``[E, 3]`` each; light: the entry's direction and weight (``[E, 1, 3]``, one
        frame of one sample). Padding entries (equal shapes across pixel batches) have
        zero weight. lookup: the map lookups of the entries' samples (the rows
        ``sample`` of the samples' operator: one product instead of a product and a
        gather); pixel_filter: the box filter from the entries into ``[P + padded, F]``
        (:func:`~invrender.ops.texture.scatter_operator`).
    """

    sample: torch.Tensor
    flat: torch.Tensor
    out: torch.Tensor
    frame: SurfaceFrame
    view_dir: torch.Tensor
    light: LightSamples
    lookup: LinearOperator
    pixel_filter: LinearOperator

    @property
    def count(self) -> int:
        return int(self.sample.shape[0])


@dataclass(frozen=True)
class FixedShading:
    """Everything of a :class:`SampleBatch` that stays constant while only the maps
    change.

    Attributes:
        lookup: ``[N, M]`` operator from the texel table (``M = R·R``, or every level of
            the pyramid when mipmapped) to the samples.
        light: per sample, frame and light sample the direction and the weight ``E`` (a
            point light's ``I / (kc + kl·d + kq·d²)``, an area light's stratified sample
            weights, …), zero where the horizon rule or a shadow ray rejects it.
        minification: the largest texels-per-pixel of any sample.
        map_size: the maps' size when ``lookup`` reads the pyramid, else None.
        padded: some samples are padding (copies resolved into an extra pixel that is
            dropped), so that every pixel batch of a split has the same shapes.
        relief: the parallax-aware lookups (:mod:`invrender.fit.relief`), or None: the
            maps are read at the fixed uv.
        entries: the lit entries (:func:`with_lit_entries`): :func:`render_fixed` shades
            only those; None: the whole table.
    """

    lookup: LinearOperator
    sample_pixel: torch.Tensor
    num_pixels: int
    weight: float
    frame: SurfaceFrame
    view_dir: torch.Tensor
    light: LightSamples
    minification: float = 0.0
    map_size: tuple[int, int] | None = None
    padded: bool = False
    relief: ReliefLookup | None = None
    entries: LitEntries | None = None

    @property
    def mipmapped(self) -> bool:
        return self.map_size is not None

    @property
    def frames(self) -> int:
        return self.light.frames

    @property
    def table_entries(self) -> int:
        """Samples × frames × light samples: the size of the light table."""
        return int(self.light.direction.shape[0] * self.light.direction.shape[1])

    @property
    def shaded_samples(self) -> int:
        """The shading evaluations of one pass: the lit entries where they are listed,
        else the whole light table."""
        return self.table_entries if self.entries is None else self.entries.count

    def lit_count(self) -> int:
        """The light table's non-zero entries."""
        return int((self.light.weight != 0).any(-1).sum())

    @cached_property
    def pixel_filter(self) -> LinearOperator:
        """The box filter from the samples into ``[P + padded]`` pixels
        (:func:`~invrender.ops.texture.scatter_operator`, built on first use)."""
        return scatter_operator(self.sample_pixel, self.weight, self.num_pixels + self.padded)

    def look_up(self, texels_table: torch.Tensor, lookup: LinearOperator | None = None
                ) -> torch.Tensor:
        """``[N, C]`` map values at the samples from the ``[R·R, C]`` texel table
        (through the pyramid when mipmapped); ``lookup``: another operator on the same
        table (default :attr:`lookup`)."""
        if self.map_size is not None:
            h, w = self.map_size
            texels_table = mip_table(build_mips(texels_table.reshape(h, w, -1)))
        return (self.lookup if lookup is None else lookup)(texels_table)


def _light_tables(batch: SampleBatch, settings: RenderSettings,
                  occlusion: Occlusion | None) -> tuple[torch.Tensor, torch.Tensor, int]:
    """``[N, F, K, 3]`` light directions and weights of every camera's samples (lights
    that emit nothing have no slot: :func:`dark_lights`)."""
    per_camera = []
    for c, cam_lights in enumerate(batch.lights):
        sel = torch.nonzero(batch.sample_camera == c).squeeze(1)
        points = SurfacePoints(batch.position[sel], batch.view_dir[sel],
                               batch.frame.rows(sel), batch.face_normal[sel],
                               batch.stratum[sel], round(1.0 / batch.weight))
        per_camera.append((sel, *frame_incident(cam_lights, points, settings, occlusion)))
    k = max([d.shape[2] for _, d, _ in per_camera], default=1)
    n, f = batch.num_samples, batch.frames
    light_dir = batch.uv.new_zeros(n, f, k, 3)
    light_scale = batch.uv.new_zeros(n, f, k, 3)
    for sel, d, e in per_camera:
        light_dir[sel, :d.shape[1], :d.shape[2]] = d
        light_scale[sel, :e.shape[1], :e.shape[2]] = e
    return light_dir, light_scale, k


def dark_lights(batch: SampleBatch) -> int:
    """The (frame, light) pairs of ``batch`` whose light emits nothing."""
    return sum(is_dark(lt) for cam in batch.lights for lights in cam for lt in lights)


def prepare_fixed(batch: SampleBatch, map_size: tuple[int, int],
                  settings: RenderSettings | None = None,
                  occlusion: Occlusion | None = None) -> FixedShading:
    """Precompute the fixed parts of shading ``batch`` with maps of ``map_size``.

    Args:
        settings: light and ambient sample counts, ambient convention and the texture
            filter (mipmapping only where some sample is minified).
        occlusion: the shadow test (None: the horizon rule only).
    """
    settings = RenderSettings() if settings is None else settings
    light_dir, light_scale, k = _light_tables(batch, settings, occlusion)
    n, f = batch.num_samples, batch.frames
    tex = settings.texture
    rho = max_minification(batch.uv_grad, map_size) if n else 0.0
    mipmapped = tex.mip != "none" and rho > 1.0
    if mipmapped:
        lookup = mip_operator(batch.uv, batch.uv_grad, map_size, filter="linear", mip=tex.mip,
                              wrap=tex.wrap, max_anisotropy=tex.max_anisotropy)
    else:  # nothing minified: every mip mode reads level 0 only
        lookup = bilinear_operator(batch.uv, map_size, tex.wrap)
    light = LightSamples(light_dir.view(n, f * k, 3).contiguous(),
                         light_scale.view(n, f * k, 3).contiguous(), f)
    return FixedShading(lookup, batch.sample_pixel, batch.num_pixels, batch.weight,
                        batch.frame, batch.view_dir, light, rho,
                        tuple(map_size) if mipmapped else None)


def render_fixed(texels_table: torch.Tensor, fixed: FixedShading, material: Material,
                 kernel: Kernel | None = None, height: torch.Tensor | None = None
                 ) -> torch.Tensor:
    """Radiance ``[P, F, 3]`` of every covered pixel in every frame.

    Args:
        texels_table: ``[R·R, C + 3]`` from :func:`~invrender.render.core.texel_table`.
        kernel: the shading kernel (default eager;
            :mod:`invrender.render.compile`).
        height: ``[R, R, 1]`` the height map, for the parallax-aware lookups where
            ``fixed.relief`` is set (None: the maps are read at the fixed uv).
    """
    fx = fixed
    ent = fx.entries
    relief = fx.relief is not None and height is not None
    if relief:
        texels, light = fx.relief.surface(texels_table, height, fx.frame, fx.view_dir, fx.light)
    elif ent is None:
        texels, light = fx.look_up(texels_table), fx.light
    if ent is None:
        rad = shade_texels(texels, fx.frame, fx.view_dir, light, material, kernel)
        return fx.pixel_filter(rad)[:fx.num_pixels].view(-1, fx.frames, 3)
    if not relief:  # the entries' own lookups: no gather
        texels, entry_light = fx.look_up(texels_table, ent.lookup), ent.light
    else:
        texels, entry_light = texels.index_select(0, ent.sample), ent.light
        if light is not fx.light:  # the relief's self-shadow changed the weights
            flat = (light.direction.reshape(-1, 3)[ent.flat],
                    light.weight.reshape(-1, 3)[ent.flat])
            entry_light = LightSamples(flat[0][:, None], flat[1][:, None], 1)
    rad = shade_texels(texels, ent.frame, ent.view_dir, entry_light, material, kernel)
    rows = fx.num_pixels + fx.padded
    return ent.pixel_filter(rad).view(rows, fx.frames, 3)[:fx.num_pixels]


def with_lit_entries(fixed: FixedShading, size: int | None = None) -> FixedShading:
    """``fixed`` with its lit entries listed (:class:`LitEntries`), padded with
    zero-weight entries to ``size`` (default: no padding; at least the lit count)."""
    fk, k = int(fixed.light.weight.shape[1]), fixed.light.per_frame
    flat = torch.nonzero((fixed.light.weight != 0).any(-1).reshape(-1)).squeeze(1)
    lit = len(flat)
    if size is not None and size > lit:  # copies of the first entry (or sample 0)
        flat = torch.cat([flat, flat[:1].expand(size - lit) if lit else
                          flat.new_zeros(size - lit)])
    sample = torch.div(flat, fk, rounding_mode="floor")
    out = fixed.sample_pixel[sample] * fixed.frames + torch.div(flat - sample * fk, k,
                                                                rounding_mode="floor")
    weight = fixed.light.weight.reshape(-1, 3)[flat]
    weight[lit:] = 0.0  # the padding lights nothing
    light = LightSamples(fixed.light.direction.reshape(-1, 3)[flat][:, None], weight[:, None], 1)
    rows = (fixed.num_pixels + fixed.padded) * fixed.frames
    entries = LitEntries(sample, flat, out, fixed.frame.rows(sample), fixed.view_dir[sample],
                         light, fixed.lookup.rows(sample),
                         scatter_operator(out, fixed.weight, rows))
    return replace(fixed, entries=entries)


@dataclass(frozen=True)
class PixelBatch:
    """A subset of a split's covered pixels with all their samples and frames: what one
    step of a fit with pixel batches shades.

    Attributes:
        fixed: the subset's :class:`FixedShading`; targets ``[P_b, F, 3]``;
        frame_valid ``[P_b, F]``; pixels ``[P_b]``: their rows in the whole split's
        ``[P, ...]`` tensors (None: the whole split, in order).
    """

    fixed: FixedShading
    targets: torch.Tensor
    frame_valid: torch.Tensor
    pixels: torch.Tensor | None = None


def _subset(fixed: FixedShading, pixels: torch.Tensor, size: int) -> FixedShading:
    """The samples of ``pixels`` ``[P_b]`` padded to ``size`` samples."""
    dev = fixed.sample_pixel.device
    local_of = torch.full((fixed.num_pixels,), -1, dtype=torch.long, device=dev)
    local_of[pixels] = torch.arange(len(pixels), device=dev)
    local = local_of[fixed.sample_pixel]
    samples = torch.nonzero(local >= 0).squeeze(1)
    pixel = local[samples]
    pad = size - len(samples)
    if pad > 0:
        samples = torch.cat([samples, samples[:1].expand(pad)])
        pixel = torch.cat([pixel, pixel.new_full((pad,), len(pixels))])
    return FixedShading(
        fixed.lookup.rows(samples), pixel, len(pixels), fixed.weight,
        fixed.frame.rows(samples), fixed.view_dir[samples], fixed.light.rows(samples),
        fixed.minification, fixed.map_size, pad > 0,
        None if fixed.relief is None else fixed.relief.rows(samples, pixel))


def pixel_batches(batch: SampleBatch, fixed: FixedShading, count: int,
                  seed: int = 0, lit_entries: bool = False) -> list[PixelBatch]:
    """The covered pixels of ``batch`` dealt at random into ``count`` batches of equal
    size (± 1 pixel), each with its samples padded to the largest batch's sample count
    (one set of shapes, so a compiled kernel compiles once); with ``lit_entries`` each
    lists its lit entries (:func:`with_lit_entries`), padded to the largest batch's."""
    dev = batch.targets.device
    gen = torch.Generator().manual_seed(seed)
    order = torch.randperm(batch.num_pixels, generator=gen).to(dev)
    parts = [torch.sort(order[b::count]).values for b in range(count)]
    per_pixel = torch.bincount(fixed.sample_pixel, minlength=fixed.num_pixels)
    size = max(int(per_pixel[p].sum()) for p in parts)
    subsets = [_subset(fixed, p, size) for p in parts]
    if lit_entries:
        entries = max(s.lit_count() for s in subsets)
        subsets = [with_lit_entries(s, entries) for s in subsets]
    return [PixelBatch(s, batch.targets[p], batch.frame_valid[p], p)
            for s, p in zip(subsets, parts, strict=True)]


def pixel_union(batch: SampleBatch, fixed: FixedShading, parts: Sequence[PixelBatch]
                ) -> PixelBatch:
    """The pixels of several :func:`pixel_batches` of ``batch`` as one batch (in the
    split's order, unpadded, without lit entries)."""
    pixels = torch.sort(torch.cat([p.pixels for p in parts])).values
    size = int(torch.bincount(fixed.sample_pixel, minlength=fixed.num_pixels)[pixels].sum())
    return PixelBatch(_subset(fixed, pixels, size), batch.targets[pixels],
                      batch.frame_valid[pixels], pixels)
