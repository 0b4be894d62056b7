"""Mipmapped vs bilinear lookups in the fit of a strongly minified scene.

    .venv/bin/invrender run configs/demo_minified.yaml
    .venv/bin/invrender fit configs/demo_minified.yaml fit.mip=none \\
        --out runs/demo_minified/fit_bilinear
    .venv/bin/python experiments/minification/compare.py [runs/demo_minified]

Prints the table and writes albedo.png: true albedo, recovered with mipmapping,
recovered with bilinear lookups, and the two absolute errors (x4).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from invrender.io import linear_to_srgb, read_exr, write_png


def main() -> int:
    run = Path(sys.argv[1] if len(sys.argv) > 1 else "runs/demo_minified")
    fits = {"mipmapped (trilinear, up to 16x anisotropic)": run / "fit",
            "bilinear (fit.mip=none)": run / "fit_bilinear"}
    keys = ["albedo_rmse", "roughness_rmse_all", "normal_mae_deg", "psnr_train", "psnr_test",
            "psnr_test_true_maps", "max_minification", "seconds_per_step"]
    print("| lookups | " + " | ".join(keys) + " |")
    print("|---|" + "---|" * len(keys))
    for name, d in fits.items():
        m = json.loads((d / "metrics.json").read_text())
        print(f"| {name} | " + " | ".join(f"{m[k]:.4g}" for k in keys) + " |")
    true = read_exr(run / "dataset" / "gt" / "albedo.exr")
    mip = read_exr(run / "fit" / "maps" / "albedo.exr")
    bil = read_exr(run / "fit_bilinear" / "maps" / "albedo.exr")
    tiles = [linear_to_srgb(true), linear_to_srgb(mip), linear_to_srgb(bil),
             np.clip(4 * np.abs(mip - true), 0, 1), np.clip(4 * np.abs(bil - true), 0, 1)]
    pad = np.ones((true.shape[0], 6, 3))
    img = np.concatenate(sum(([t, pad] for t in tiles), [])[:-1], 1)
    write_png(Path(__file__).parent / "albedo.png", img, srgb=False)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
