"""Why the principled fit of the per-model study converges slowly: fit the study's
principled dataset (runs/models/principled/dataset, made by run.py) again with other
initial values of its ParamSpecs and other fit settings, and print the map errors.

    .venv/bin/python experiments/models/principled_init.py \
        --variant base:metallic=0.0 --variant mid:metallic=0.5 [--steps 100] \
        [--fit fit.optim.lr=0.03 ...]

Each ``--variant NAME:param=value,...`` sets the ParamSpec defaults (the fit's initial
values) of the principled model for one fit (``param.lobe=1`` sets its lobe flag);
results go to runs/models_principled/NAME.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from invrender.cli import main as cli
from invrender.shading import models

KEYS = ["base_color_rmse", "metallic_rmse", "roughness_rmse", "height_rmse",
        "normal_mae_deg", "psnr_train", "psnr_test", "psnr_test_true_maps", "steps",
        "seconds_per_step"]


def with_defaults(values: dict[str, float]) -> None:
    spec = models.MODELS["principled"]
    params = []
    for p in spec.params:
        if p.name in values:
            p = dataclasses.replace(p, default=values[p.name])
        if f"{p.name}.lobe" in values:
            p = dataclasses.replace(p, lobe=bool(values[f"{p.name}.lobe"]))
        params.append(p)
    models.MODELS["principled"] = dataclasses.replace(spec, params=tuple(params))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--variant", action="append", required=True,
                    help="NAME:param=value,... (ParamSpec defaults) or NAME: (as registered)")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--dataset", default="runs/models/principled/dataset")
    ap.add_argument("--out", default="runs/models_principled")
    ap.add_argument("--fit", nargs="*", default=[], help="extra fit.key=value overrides")
    args = ap.parse_args()
    original = models.MODELS["principled"]
    rows = []
    for v in args.variant:
        name, _, rest = v.partition(":")
        values = {k: float(x) for k, x in (kv.split("=") for kv in rest.split(",") if kv)}
        models.MODELS["principled"] = original
        with_defaults(values)
        out = Path(args.out) / name
        code = cli(["fit", "configs/model_principled.yaml",
                    f"fit.stop.max_steps={args.steps}", "fit.stop.time_budget_s=0",
                    "fit.stop.tolerance=0", "fit.eval_every=25", *args.fit,
                    "--dataset", args.dataset, "--out", str(out), "--overwrite"])
        if code != 0:
            print(f"{name}: fit failed with {code}")
            continue
        m = json.loads((out / "metrics.json").read_text())
        rows.append((name, m))
        print(name, {k: m.get(k) for k in KEYS}, flush=True)
    print("| variant | " + " | ".join(KEYS) + " |")
    print("|" + "---|" * (len(KEYS) + 1))
    for name, m in rows:
        print(f"| {name} | " + " | ".join(f"{m[k]:.4g}" if isinstance(m.get(k), int | float)
                                          else "—" for k in KEYS) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
