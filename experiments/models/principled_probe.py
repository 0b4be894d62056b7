"""How strongly the train frames of the per-model study's principled dataset constrain
metallic at fixed diffuse reflectance, texel by texel, against the error of a fit.

    .venv/bin/python experiments/models/principled_probe.py runs/models_principled/NAME

Moves metallic by +0.1 and the base colour so that ``(1 - metallic) base_color`` (the
diffuse reflectance) stays, shades the train samples with the true maps and the moved
ones, and takes per texel the largest change of ``log(1 + L/c)`` (the loss's
compression, with the fit's c) over the frames. Prints the fit's metallic and base
colour errors grouped by that sensitivity and by the true roughness.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from invrender.config import load_config
from invrender.data.dataset import read_dataset
from invrender.fit.loop import Fitter
from invrender.io import read_exr
from invrender.render.core import shade_texels, texel_table


def main() -> int:
    fit_dir = Path(sys.argv[1])
    ds_dir = Path(sys.argv[2] if len(sys.argv) > 2 else "runs/models/principled/dataset")
    cfg = load_config("configs/model_principled.yaml", ["fit.compile=false"])
    fitter = Fitter(read_dataset(ds_dir), cfg.fit, Path("runs/models_principled/_probe"))
    true, spec, fx, c = fitter.true, fitter.spec, fitter.train.fixed, fitter.loss_scale
    m = true["metallic"]
    moved = dict(true)
    moved["metallic"] = (m + 0.1).clamp(0, 1)
    moved["base_color"] = (true["base_color"] * (1 - m) / (1 - moved["metallic"])).clamp(0, 1)
    args = (fx.frame, fx.view_dir, fx.light, fitter.material)
    with torch.no_grad():
        a = shade_texels(fx.look_up(texel_table(true, spec)), *args)
        b = shade_texels(fx.look_up(texel_table(moved, spec)), *args)
        d = (torch.log1p(b / c) - torch.log1p(a / c)).abs().view(-1, fx.frames, 3)
        d = d.mean(-1).amax(1)
        R = m.shape[0]
        uv = fitter.train.batch.uv
        col = (uv[:, 0] * R).long().clamp(0, R - 1)
        row = (uv[:, 1] * R).long().clamp(0, R - 1)
        sens = torch.zeros(R * R).scatter_reduce_(0, row * R + col, d, reduce="amax")
    sens = sens.view(R, R).numpy()
    fm = np.asarray(read_exr(fit_dir / "maps" / "metallic.exr"))[..., 0]
    fb = np.asarray(read_exr(fit_dir / "maps" / "base_color.exr"))
    em = fm - m[..., 0].numpy()
    eb = np.sqrt(((fb - true["base_color"].numpy()) ** 2).mean(-1))
    rough = true["roughness"][..., 0].numpy()
    print(f"sensitivity (max over frames of |Δ log(1 + L/{c})| for Δmetallic = 0.1 at fixed "
          "diffuse): quartiles", np.quantile(sens, [0, 0.25, 0.5, 0.75, 1]).round(4))
    qs = np.quantile(sens, [0, 0.25, 0.5, 0.75, 1.0])
    for lo, hi in zip(qs[:-1], qs[1:], strict=True):
        s = (sens >= lo) & (sens <= hi)
        print(f"  sens {lo:.4f}-{hi:.4f}: {s.sum():5d} texels, metallic rmse "
              f"{np.sqrt((em[s] ** 2).mean()):.4f}, base colour rmse "
              f"{np.sqrt((eb[s] ** 2).mean()):.4f}, mean true roughness {rough[s].mean():.2f}")
    for lo, hi in [(0.0, 0.3), (0.3, 0.45), (0.45, 0.6), (0.6, 1.0)]:
        s = (rough >= lo) & (rough < hi)
        print(f"  roughness {lo:.2f}-{hi:.2f}: {s.sum():5d} texels, metallic rmse "
              f"{np.sqrt((em[s] ** 2).mean()):.4f}, base colour rmse "
              f"{np.sqrt((eb[s] ** 2).mean()):.4f}, median sensitivity {np.median(sens[s]):.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
