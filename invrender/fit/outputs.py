"""What a fit writes: maps, the convergence curve, refined cameras."""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

import numpy as np
import torch

from invrender.data.dataset import Dataset
from invrender.fit.geometry import GeometryParams
from invrender.fit.observation import Observation
from invrender.io import write_exr, write_png, write_text
from invrender.scene.maps import encode_normal
from invrender.shading.models import ModelSpec

__all__ = ["save_maps", "write_observation", "write_curve", "camera_rows", "run_info"]


def save_maps(out_dir: Path, maps: dict[str, torch.Tensor], spec: ModelSpec) -> None:
    """Write every map as EXR (the normal encoded as ``0.5·n + 0.5``) and a PNG preview."""
    for p in spec.params:
        m = maps[p.name].detach().cpu().numpy()
        write_exr(out_dir / f"{p.name}.exr", m)
        write_png(out_dir / f"{p.name}.png", (m - p.lo) / (p.hi - p.lo) if p.hi > p.lo
                  else m, srgb=p.srgb)
    h = maps["height"].detach().cpu().numpy()
    write_exr(out_dir / "height.exr", h)
    write_png(out_dir / "height.png", (h - h.min()) / max(float(h.max() - h.min()), 1e-9),
              srgb=False)
    n = encode_normal(maps["normal"].detach().cpu()).numpy()
    write_exr(out_dir / "normal.exr", n)
    write_png(out_dir / "normal.png", n, srgb=False)


def write_observation(maps_dir: Path, obs: Observation,
                      constrained: torch.Tensor | None) -> None:
    """The observation's maps next to the fitted ones: ``confidence.png``,
    ``shading_confidence.png`` (:class:`~invrender.fit.observation.Observation`),
    ``observed.png``, ``lobe_confidence.png`` and ``constrained.png`` where known."""
    images = {"confidence": obs.confidence, "shading_confidence": obs.shading_confidence,
              "observed": obs.observed.float(), "lobe_confidence": obs.lobe_confidence,
              "constrained": None if constrained is None else constrained.float()}
    for name, image in images.items():
        if image is not None:
            write_png(maps_dir / f"{name}.png", image.cpu().numpy(), srgb=False)


def write_curve(path: Path, rows: list[dict]) -> None:
    """``curve.csv``: one row per step (columns: the union of the rows' keys)."""
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    for r in rows:
        w.writerow(r)
    write_text(path, buf.getvalue())


def _relative(path: Path, root: Path) -> str:
    try:
        return Path(path).relative_to(root).as_posix()
    except ValueError:
        return str(path)


def camera_rows(dataset: Dataset, groups: list[list[int]], geometry: GeometryParams
                ) -> list[dict]:
    """``cameras.json`` rows: per frame its refined ``camera_to_world``."""
    rows = []
    for k, fids in enumerate(groups):
        c2w = geometry.camera_to_world(k).detach().cpu().numpy()
        rows += [{"frame": i, "file_path": _relative(dataset.frames[i].image_path, dataset.root),
                  "transform_matrix": np.asarray(c2w).tolist()} for i in fids]
    return rows


def run_info(f: Any) -> dict:
    """The run's facts for ``metrics.json``: steps, timings, sizes and the plan's decisions
    of a finished :class:`~invrender.fit.loop.Fitter`."""
    fixed, step_fixed = f.train.fixed, f._batch_now().fixed
    return {
        "model": f.spec.name, "steps": f.step, "stop_reason": f.stop_reason,
        "planned_steps": f.planned_steps,
        "fit_seconds": round(f.elapsed, 2),
        "seconds_per_step": round(f.elapsed / max(f.step, 1), 4),
        "setup_seconds": round(f.setup_seconds, 2),
        "train_frames": f.train.frames,
        "test_frames": f.test.frames if f.test is not None else 0,
        "cameras_rasterized": f.train.cameras + (
            f.test.cameras if f.test is not None else 0),
        "rasterizations": f.rasterizations,
        "refined": [k for k, on in (("cameras", f.cfg.geometry.refine_cameras),
                                    ("vertices", f.cfg.geometry.refine_vertices)) if on],
        "shaded_samples_per_step": step_fixed.shaded_samples,
        "table_entries_per_step": step_fixed.table_entries,
        "lit_entries": f.lit_plan[0], "lobe_held": bool(f.lobe_reason),
        "height_held": bool(f.height_reason), "dark_lights": f.dark_lights,
        "pixel_batches": max(len(f.batches), 1), "lr": f.lr,
        "batch_pixels": round(f.batch_pixels, 4),
        "compiled": f.compiled_from_step is not None,
        "compile_plan": f.compile_plan,
        "compiled_from_step": f.compiled_from_step, "lobe_search_step": f.hold.search_step,
        "lobe_release_step": f.hold.release_step,
        "lobe_search_from_step": f.hold.returned_to,
        "lobe_search_costs": [round(c, 3) for c in f.hold.costs],
        "lobe_search_texels": f.hold.search_changed,
        "lobe_researches": [list(r) for r in f.hold.researches],
        "lobe_outliers_reset": [list(r) for r in f.hold.outliers],
        "lobe_research_batches": f.hold.research_batches(f),
        "anneal_start_step": None if f.anneal is None else f.anneal.start,
        "shadows": None if f.occlusion is None else f.occlusion.backend,
        "loss_scale": f.loss_scale, "noise_rms": f.dataset.noise_rms,
        "radiance_level": f.radiance_level,
        "relief": f.relief, "relief_reason": f.relief_reason,
        "max_minification": round(fixed.minification, 3), "mipmapped": fixed.mipmapped,
        "resolution": list(f.resolution), "height_scale": f.height_scale,
        "tangent_frame": f.cfg.render.tangent_frame,
        "uv_scale": list(f.uv_scale), "device": str(f.device),
        "threads": torch.get_num_threads(), **f.observation.summary(),
        "well_observed_fraction": round(float((f.observation.confidence > 0.5)
                                              .float().mean()), 4),
        **({} if f.observation.lobe_confidence is None else {
            "lobe_well_observed_fraction": round(float(
                (f.observation.lobe_confidence > 0.5).float().mean()), 4)}),
        **({} if f.constrained is None else {
            "constrained_fraction": round(float(f.constrained.float().mean()), 4)}),
    }
