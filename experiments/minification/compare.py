"""Mipmapped vs bilinear lookups in the fit of a strongly minified scene.

    .venv/bin/invrender run configs/demo_minified.yaml
    .venv/bin/invrender fit configs/demo_minified.yaml fit.render.texture.mip=none \\
        --out runs/demo_minified/fit_bilinear
    .venv/bin/python experiments/minification/compare.py [runs/demo_minified]

Prints the table and writes albedo.png. Top row: true albedo, recovered with
mipmapping, recovered with bilinear lookups, then the two signed errors
(0.5 + 6 x (recovered - true), grey = exact). Bottom row: the top-right quarter of the
two error maps, enlarged 2x.

Albedo scores (all over the whole map, linear values):
- ``albedo_rmse``: full resolution, as the fit reports it;
- ``albedo_rmse_4x`` / ``albedo_rmse_8x``: both maps box-filtered to 1/4 and 1/8 of
  the resolution first (a far pixel covers about 3 x 20 texels, a far sub-pixel 1.5 x 10:
  this is the detail the cameras resolve);
- ``albedo_hf_rmse``: RMSE of the error minus its 9 x 9 box blur (its part finer than
  about 9 texels; aliasing puts its streaks there).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from invrender.io import linear_to_srgb, read_exr, write_png

FITS = {"mipmapped (trilinear, up to 16x anisotropic)": "fit",
        "bilinear (fit.mip=none)": "fit_bilinear"}
KEYS = ["albedo_rmse", "albedo_rmse_4x", "albedo_rmse_8x", "albedo_hf_rmse", "normal_mae_deg",
        "psnr_train", "psnr_test", "psnr_test_true_maps", "max_minification",
        "seconds_per_step"]


def _chw(x: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x[..., :3])).permute(2, 0, 1)[None].double()


def box_down(x: np.ndarray, k: int) -> np.ndarray:
    """``[H, W, 3]`` averaged over ``k x k`` blocks."""
    return F.avg_pool2d(_chw(x), k)[0].permute(1, 2, 0).numpy()


def high_pass(x: np.ndarray, k: int = 9) -> np.ndarray:
    """``x`` minus its ``k x k`` box blur (edges replicated)."""
    t = _chw(x)
    blur = F.avg_pool2d(F.pad(t, (k // 2,) * 4, mode="replicate"), k, stride=1)
    return (t - blur)[0].permute(1, 2, 0).numpy()


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def albedo_scores(rec: np.ndarray, true: np.ndarray) -> dict[str, float]:
    return {"albedo_rmse": rms(rec - true),
            "albedo_rmse_4x": rms(box_down(rec, 4) - box_down(true, 4)),
            "albedo_rmse_8x": rms(box_down(rec, 8) - box_down(true, 8)),
            "albedo_hf_rmse": rms(high_pass(rec - true))}


def main() -> int:
    run = Path(sys.argv[1] if len(sys.argv) > 1 else "runs/demo_minified")
    true = read_exr(run / "dataset" / "gt" / "albedo.exr")[..., :3]
    recs = {}
    print("| lookups | " + " | ".join(KEYS) + " |")
    print("|---|" + "---|" * len(KEYS))
    for name, sub in FITS.items():
        m = json.loads((run / sub / "metrics.json").read_text())
        recs[name] = read_exr(run / sub / "maps" / "albedo.exr")[..., :3]
        m.update(albedo_scores(recs[name], true))
        print(f"| {name} | " + " | ".join(f"{m[k]:.4g}" for k in KEYS) + " |")
    mip, bil = recs.values()

    def signed(err: np.ndarray) -> np.ndarray:
        return np.clip(0.5 + 6 * err, 0, 1)

    tiles = [linear_to_srgb(true), linear_to_srgb(np.clip(mip, 0, 1)),
             linear_to_srgb(np.clip(bil, 0, 1)), signed(mip - true), signed(bil - true)]
    R = true.shape[0]
    pad = np.ones((R, 6, 3))
    top = np.concatenate(sum(([t, pad] for t in tiles), [])[:-1], 1)
    q = slice(0, R // 2), slice(R // 2, R)  # top-right quarter, 2x
    zoom = [np.repeat(np.repeat(signed(x - true)[q], 2, 0), 2, 1) for x in (mip, bil)]
    bottom = np.concatenate([zoom[0], pad, zoom[1]], 1)
    bottom = np.concatenate([bottom, np.ones((R, top.shape[1] - bottom.shape[1], 3))], 1)
    img = np.concatenate([top, np.ones((6, top.shape[1], 3)), bottom], 0)
    write_png(Path(__file__).parent / "albedo.png", img, srgb=False)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
