"""Pixel footprint study: PyTorch forward model vs Mitsuba's box-filtered pixels.

Mitsuba integrates each pixel over its area. The forward model approximates that with
s x s stratified sub-pixel samples (s = fit.render.supersample). This script renders the demo
scene's views with Mitsuba at high spp and with the forward model for s = 1..4, and
prints PSNR (clip to [0, 1], covered pixels) and the forward model's cost per image.

    .venv/bin/python experiments/footprint/run.py [--spp 1024] [--views 4]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from invrender.config import load_config
from invrender.data.mitsuba_scene import RenderJob, render_frames
from invrender.data.procedural import procedural_maps
from invrender.mapping.height import normal_rule
from invrender.mapping.metric import texel_metric
from invrender.ops.metrics import psnr
from invrender.pipeline import scene_lights
from invrender.render.image import render
from invrender.scene import make_quad, orbit_cameras
from invrender.shading import RenderSettings


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--spp", type=int, default=1024)
    ap.add_argument("--views", type=int, default=4)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = load_config("configs/demo.yaml")
    sc, rc = cfg.scene, cfg.render
    mesh = make_quad(sc.quad_size)
    metric = texel_metric(mesh, (sc.map_resolution, sc.map_resolution))
    maps = procedural_maps(sc.map_resolution, normal_rule(sc.height_scale, metric), sc.seed,
                           tuple(sc.roughness_range))
    cams = orbit_cameras(rc.views, rc.radius, list(rc.elevations_deg), rc.width, rc.height,
                         rc.fov_deg, rc.azimuth_offset_deg)[: args.views]
    light = scene_lights(cfg)[0]
    material = cfg.material.as_material()
    refs = render_frames(mesh, maps, material, cams, [RenderJob(i, [light]) for i in
                                                      range(len(cams))], args.spp, seed=7)
    print(f"Mitsuba reference: {args.spp} spp, {len(cams)} views of {rc.width}x{rc.height}")
    print("| samples per pixel (s x s) | PSNR vs Mitsuba (dB), mean | worst view | "
          "ms per image (1 thread) |")
    print("|---|---|---|---|")
    for s in (1, 2, 3, 4):
        vals, times = [], []
        for cam, ref in zip(cams, refs, strict=True):
            t0 = time.perf_counter()
            img = render(mesh, cam, [light], material, maps.as_dict(),
                         RenderSettings(supersample=s))[..., :3].numpy()
            times.append(time.perf_counter() - t0)
            mask = (img.sum(-1) > 0) | (ref.sum(-1) > 0)
            vals.append(psnr(torch.from_numpy(img), torch.from_numpy(ref),
                             torch.from_numpy(mask)))
        print(f"| {s} x {s} | {np.mean(vals):.2f} | {np.min(vals):.2f} | "
              f"{1000 * np.median(times):.0f} |")


if __name__ == "__main__":
    main()
