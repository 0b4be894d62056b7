"""Tune the Mitsuba AD baseline on ONE scene (``quad_flash``): one setting changed at a
time from the defaults of ``invrender.bench.mitsuba_fit.BaselineConfig``.

    .venv/bin/python experiments/generalization/tune_baseline.py [--seconds 30]
        [--scene quad_flash] [--variants default,spp8,...]

Each variant is a fit at the same wall-time budget, one at a time; the results go to
``runs/generalization/tune/<variant>/`` and a table to ``tuning.json`` and stdout (the
module docstring of ``mitsuba_fit.py`` quotes it).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
sys.path.insert(0, str(HERE))

from invrender.bench.mitsuba_fit import BaselineConfig, fit_dataset  # noqa: E402

VARIANTS: dict[str, dict] = {
    "default": {},
    "spp2": {"spp": 2}, "spp8": {"spp": 8}, "spp16": {"spp": 16},
    "frames1": {"frames_per_step": 1}, "frames4": {"frames_per_step": 4},
    "lr0.01": {"lr": 0.01}, "lr0.1": {"lr": 0.1},
    "loss_l2": {"loss": "l2"}, "loss_l1": {"loss": "l1"},
    "no_coarse_to_fine": {"start_resolution": 10_000},
    "start32": {"start_resolution": 32},
    "no_lobe_delay": {"lobe_delay": 0.0},
    "roughness_lr1": {"roughness_lr_factor": 1.0},
    "mask_updates": {"mask_updates": True},
    "direct": {"integrator": "direct"},
    "no_lr_decay": {"lr_final_factor": 1.0},
}

KEYS = ("albedo_rmse", "roughness_rmse", "normal_mae_deg", "psnr_test", "iterations")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--scene", default="quad_flash")
    ap.add_argument("--variants", help=f"comma-separated subset of {', '.join(VARIANTS)}")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "generalization" / "tune")
    ap.add_argument("--base", default="{}", help="JSON overrides applied to every variant "
                    "(the rows of tuning.json are keyed by scene, budget, variant and base)")
    ap.add_argument("--tag", default="", help="a note appended to the rows' keys")
    args = ap.parse_args(argv)
    names = [v for v in (args.variants or "").split(",") if v] or list(VARIANTS)
    base = json.loads(args.base)
    results_path = HERE / "tuning.json"
    results = json.loads(results_path.read_text()) if results_path.is_file() else {}
    for name in names:
        over = {**base, **VARIANTS[name]}
        cfg = dataclasses.replace(BaselineConfig(), seconds=args.seconds, **over)
        t0 = time.perf_counter()
        m = fit_dataset(HERE / "data" / args.scene, args.out / name, cfg, log=None)
        row = {k: m.get(k) for k in KEYS}
        row.update(overrides=over, seconds=args.seconds, wall=round(time.perf_counter() - t0, 1))
        tag = f"{args.scene}/{args.seconds:g}s/{name}"
        results[tag + (f" {args.base}" if base else "") + (f" [{args.tag}]" if args.tag else "")
                ] = row
        results_path.write_text(json.dumps(results, indent=1) + "\n")
        print(f"{name:20s} " + " ".join(f"{k} {row[k]:.4g}" for k in KEYS), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
