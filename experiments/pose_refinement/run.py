"""Camera refinement on a Mitsuba dataset whose camera poses are slightly wrong.

Renders the demo scene with Mitsuba at reduced size (``configs/demo.yaml`` with the
overrides below), then moves every camera but the first by a random rigid motion
(rotation and translation of standard deviation ``--sigma`` radians / scene units per
axis) in a copy of ``transforms.json`` — as a calibration error would — and fits it
twice: cameras fixed (the default: each camera rasterized once) and
``fit.geometry.refine_cameras=true`` (re-rasterized every step). Scores: the largest reprojection
error (pixels) of a 9×9 grid of points on the quad between each train camera's pose and
its true pose, before and after; the map errors; the PSNRs; seconds per step.

Run: ``.venv/bin/python experiments/pose_refinement/run.py [--sigma 0.01] [--steps 200]``
(prints a markdown table; outputs under ``runs/pose_refinement``).
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np

from invrender.config import load_config
from invrender.data.dataset import read_dataset
from invrender.fit.geometry import perturb_camera_poses, reprojection_error_px
from invrender.fit.loop import Fitter
from invrender.pipeline import render_stage

OVERRIDES = ["render.views=6", "render.test_views=1", "render.width=64", "render.height=64",
             "render.spp=64", "scene.map_resolution=64", "fit.compile=false"]


def fixed_steps(steps: int) -> list[str]:
    """Overrides for a fit of exactly ``steps`` Adam steps (no time budget, no
    convergence stop)."""
    return [f"fit.stop.max_steps={steps}", "fit.stop.time_budget_s=0", "fit.stop.tolerance=0"]


def quad_points() -> np.ndarray:
    """``[81, 3]`` a 9×9 grid of points on the demo's quad (``y = 0``)."""
    g = np.linspace(-0.9, 0.9, 9)
    x, z = np.meshgrid(g, g)
    return np.stack([x.ravel(), np.zeros(x.size), z.ravel()], 1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sigma", type=float, default=0.01)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("runs/pose_refinement"))
    args = ap.parse_args()
    cfg = load_config("configs/demo.yaml", OVERRIDES + fixed_steps(args.steps))
    clean = args.out / "dataset"
    if not (clean / "transforms.json").is_file():
        render_stage(cfg, clean)
    moved = args.out / f"dataset_sigma{args.sigma:g}"
    shutil.rmtree(moved, ignore_errors=True)
    shutil.copytree(clean, moved)
    true = perturb_camera_poses(moved / "transforms.json", args.sigma, args.seed)
    ds = read_dataset(moved)
    rows = {}
    for name, refine in (("cameras fixed", False), ("refine_cameras", True)):
        fit_cfg = load_config("configs/demo.yaml", OVERRIDES + fixed_steps(args.steps) + [
            f"fit.geometry.refine_cameras={str(refine).lower()}"]).fit
        out = args.out / f"fit_{'refined' if refine else 'fixed'}_sigma{args.sigma:g}"
        shutil.rmtree(out, ignore_errors=True)
        metrics = Fitter(ds, fit_cfg, out).run(progress=False)
        cam = ds.frames[0].camera
        train = set(ds.split["train"])
        if refine:
            poses = {r["frame"]: np.array(r["transform_matrix"]) for r in
                     json.loads((out / "cameras.json").read_text())["frames"]}
        else:
            poses = {i: f.camera.camera_to_world for i, f in enumerate(ds.frames)}
        reproj = [reprojection_error_px(cam, poses[i], true[ds.frames[i].image_path
                                                             .relative_to(moved).as_posix()],
                                        quad_points()) for i in sorted(train)]
        rows[name] = dict(metrics, reprojection_px_max=max(reproj),
                          reprojection_px_mean=float(np.mean(reproj)))
    before = rows["cameras fixed"]
    keys = ["reprojection_px_mean", "reprojection_px_max", "albedo_rmse",
            "roughness_rmse_constrained", "normal_mae_deg", "psnr_train", "psnr_test",
            "seconds_per_step", "rasterizations"]
    print(f"sigma {args.sigma:g} rad / scene units per axis, {args.steps} steps; "
          f"before refinement: mean {before['reprojection_px_mean']:.3f} px")
    print("| fit | " + " | ".join(keys) + " |")
    print("|---|" + "---|" * len(keys))
    for name, m in rows.items():
        print(f"| {name} | " + " | ".join(f"{m[k]:.4g}" for k in keys) + " |")
    (args.out / f"results_sigma{args.sigma:g}.json").write_text(json.dumps(
        {k: {kk: m[kk] for kk in keys} for k, m in rows.items()}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
