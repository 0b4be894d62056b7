"""What a fit leaves out where the scene does not need it, and why.

Each decision is taken once, before the first step, from the dataset and the train
G-buffers (``fit.skip`` turns the optional ones off, to measure them). The resolved plan
is printed when the fit starts and written to ``fit/plan.json``: one entry per stage of
the model, with ``used`` (False: skipped) and the reason in words.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from invrender.config import SkipConfig
from invrender.fit.forward import FixedShading
from invrender.fit.losses import SCALE_CEILING, SCALE_FLOOR
from invrender.io import write_json
from invrender.ops import texture_kernel
from invrender.render.native import native_applies
from invrender.shading.models import Material

__all__ = ["PlanEntry", "LIT_FRACTION", "lobe_held", "lobe_unconstrained", "height_held",
           "use_lit_entries", "native_plan", "fit_plan", "write_plan", "loss_entry"]

#: Shade only the lit entries where at most this share of the light table is lit. A
#: lit entry costs about 1.3–1.4× a dense one (its gathers, and the scatter into pixels
#: and frames), measured on the compiled CPU step of the generalization suite: the
#: break-even is near 0.72.
LIT_FRACTION = 0.7


@dataclass(frozen=True)
class PlanEntry:
    """One stage of the fit's model: ``used`` or skipped, and why."""

    name: str
    used: bool
    why: str


def lobe_held(material: Material, skip: SkipConfig) -> str:
    """Why the lobe maps are held constant before anything is measured (``""``: they
    are not): the model's lobe weight is the constant 0."""
    if not material.spec.lobe_params or not skip.constant_lobe or not material.lobe_off:
        return ""
    return (f"{material.spec.lobe_weight} = 0: the material has no lobe, so its lobe maps "
            "stay at their initial values")


def lobe_unconstrained(lobe_confidence: torch.Tensor | None, skip: SkipConfig) -> str:
    """Why the lobe maps are held constant after the observation statistics (``""``:
    they are not): no frame's radiance moves with them at any texel. A low confidence
    everywhere is not enough: on a heavily minified quad (``quad_minified``, at most
    0.02) the frames together still constrain a smooth roughness (RMSE 0.134 fitted,
    0.178 held)."""
    if lobe_confidence is None or not skip.constant_lobe or bool((lobe_confidence > 0).any()):
        return ""
    return ("no train frame's radiance moves with the lobe parameters at any texel: the "
            "lobe maps stay at their initial values")


def height_held(flat: bool, skip: SkipConfig) -> str:
    """Why no height is fitted (``""``: one is)."""
    if not (flat and skip.flat_height):
        return ""
    return "the dataset declares height_scale 0 (no relief): flat normals, no height"


def use_lit_entries(fixed: FixedShading, skip: SkipConfig, native: bool = False
                    ) -> tuple[bool, str]:
    """Whether the step shades only the lit entries of ``fixed``'s light table, and why
    (``native``: the native kernel shades the steps)."""
    total, lit = fixed.table_entries, fixed.lit_count()
    share = lit / max(total, 1)
    what = f"{lit:,} of {total:,} light-table entries lit ({100 * share:.1f} %)"
    if not skip.unlit:
        return False, f"{what}; fit.skip.unlit is off"
    k = fixed.light.per_frame
    if native and k > 1:
        # the native kernel reads a sample's maps once for all its light samples and
        # skips the unlit ones itself; an entry per light sample repeats the lookup
        # (blob_area, 5 samples: 35 ms dense against 59 ms lit)
        return False, (f"{what}: with the native kernel and {k} light samples per frame "
                       "the dense table is faster")
    if share > LIT_FRACTION:
        return False, (f"{what}: above {100 * LIT_FRACTION:.0f} %, the dense table is "
                       "faster")
    return True, (f"{what}: only those are shaded (back-facing, unlit, shadowed and "
                  "padded entries skipped)")


def fit_plan(fitter: Any) -> list[PlanEntry]:
    """The resolved plan of a :class:`~invrender.fit.loop.Fitter` (after its set-up)."""
    f, cfg = fitter, fitter.cfg
    fixed = f.train.fixed
    spec = f.spec
    entries = [PlanEntry("lit_entries", *f.lit_plan)]
    dark = f.dark_lights
    entries.append(PlanEntry("cull_dark_lights", dark > 0, (
        f"{dark} (frame, light) pairs of zero emission left out of the light tables"
        if dark else "none: every light of every train frame emits")))
    occ = f.occlusion
    shadows = cfg.render.shadows
    entries.append(PlanEntry("shadows", occ is not None, (
        f"shadow rays ({occ.backend}): the mesh can shadow itself" if occ is not None else
        "render.shadows is off" if shadows == "off" else
        "the mesh cannot shadow itself (planar or convex): no shadow rays")))
    entries.append(loss_entry(f))
    film, s = f.film.pixel_filter, cfg.render.supersample
    spots = ", ".join(f"({dx:+.3f}, {dy:+.3f})" for dx, dy in film.pattern(s))
    entries.append(PlanEntry("pixel_filter", not film.is_box, (
        f"{f.film.reason}; {s * s} samples a pixel at {spots} pixel from its centre"
        if not film.is_box else f"{f.film.reason}; the {s} x {s} stratified grid")))
    pixels, lr = f.batch_pixels, cfg.optim.lr
    entries.append(PlanEntry("rate_for_batches", f.lr < lr, (
        f"lr {f.lr:.3g} = {lr:g} x sqrt({pixels:.3g} / {cfg.optim.lr_reference_pixels:g}): "
        f"each of the {max(len(f.batches), 1)} pixel batches shows the median observed "
        f"texel in {pixels:.3g} pixels" if f.lr < lr else
        f"lr {lr:g}: each pixel batch shows the median observed texel in {pixels:.3g} "
        "pixels")))
    entries.append(PlanEntry("mipmaps", fixed.mipmapped, (
        f"texels minified up to {fixed.minification:.1f}x: prefiltered lookups"
        if fixed.mipmapped else
        f"nothing minified (at most {fixed.minification:.2f} texels per pixel): level 0 only")))
    if spec.lobe_params:
        names = ", ".join(p.name for p in spec.lobe_params)
        o = cfg.optim
        early = ""
        if o.lobe_early_search:
            early = (" (an early search held for the rest of the hold, kept to return to)"
                     if o.lobe_early_hold else " (an early search kept to return to)")
        hold = (f"{names} fitted: held until the held fit's plateau (at most "
                f"{100 * o.lobe_delay:.0f} % of the fit), then searched per texel{early}"
                + (f", searched again up to {o.lobe_researches}x after its release"
                   if o.lobe_researches else ""))
        entries.append(PlanEntry("lobe_maps", not f.lobe_reason, f.lobe_reason or hold))
    entries.append(PlanEntry("height", not f.height_reason, f.height_reason or (
        f"fitted at height_scale {f.height_scale:g}" + (
            "" if f.dataset.height_scale > 0 else
            " (nominal: the dataset declares none)"))))
    entries.append(PlanEntry("relief", f.relief != "off", f"{f.relief}: {f.relief_reason}"))
    entries.append(PlanEntry("rasterize_each_step", f.refine is not None, (
        "the geometry or cameras are refined: the train cameras are rasterized every step"
        if f.refine is not None else
        f"fixed geometry: {f.train.cameras} train cameras rasterized once")))
    entries.append(PlanEntry("native_kernel", f.native, f.native_why))
    entries.append(PlanEntry("compile", f.compile_plan == "compiled", f.compile_plan))
    return entries


def loss_entry(f: Any) -> PlanEntry:
    """The loss's ``c`` and where it came from (:func:`~invrender.fit.losses.loss_scale`):
    ``used`` where the images' noise set it."""
    c, noise, loss, level = f.loss_scale, f.dataset.noise_rms, f.cfg.loss, f.radiance_level
    if loss.kind != "log_l1":
        return PlanEntry("loss_scale_from_noise", False, f"loss {loss.kind!r}: no log scale")
    levels = f"{c / level:.3g} x the train images' level {level:.3g}"
    if noise is not None and loss.noise_multiple > 0:
        return PlanEntry("loss_scale_from_noise", True, (
            f"log_l1 c {c:.3g} ({levels}): {loss.noise_multiple:g} x the images' noise RMS "
            f"{noise:.2e} (render_info.json), within [{SCALE_FLOOR:g}, {SCALE_CEILING:g}] "
            "levels"))
    why = ("fit.loss.noise_multiple is 0" if loss.noise_multiple <= 0 else
           "the dataset gives no noise RMS (render_info.json)")
    return PlanEntry("loss_scale_from_noise", False,
                     f"log_l1 c {c:.3g} ({levels}, fit.loss.relative_scale): {why}")


def native_plan(f) -> tuple[bool, str]:
    """Whether the fused native kernel shades fitter ``f``'s steps, and why or why not:
    ``fit.native``, fixed geometry, no relief, and a model, device and dtype it
    handles."""
    if not f.cfg.native:
        return False, "fit.native is off"
    if f.refine is not None:
        return False, "the geometry is refined: the gradients reach it, not only the maps"
    if f.relief != "off":
        return False, "the relief's lookups move the light weights with the height"
    dtype = f.train.fixed.view_dir.dtype
    if native_applies(f.material.model, dict(f.material.constants), f.device, dtype):
        return True, "the fused CPU kernel shades the steps (forward and analytic backward)"
    if not texture_kernel.available():
        return False, ("the native kernels are unavailable (no C++ compiler, a failed "
                       "build, or INVRENDER_TEXTURE_NATIVE=0): the PyTorch kernel shades")
    return False, (f"it shades lambert_ggx with a constant k_s in float32/64 on the CPU "
                   f"(here {f.material.model} on {f.device.type}, {dtype})")


def write_plan(path: Path, entries: list[PlanEntry]) -> list[str]:
    """Write ``plan.json`` and return the plan as printable lines."""
    write_json(path, {"plan": [asdict(e) for e in entries]})
    return [f"[plan] {e.name}: {'used' if e.used else 'skipped'} - {e.why}" for e in entries]
