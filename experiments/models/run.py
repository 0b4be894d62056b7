"""Per-model study: render a dataset with Mitsuba using each material model, fit it
back with the same model, and tabulate map errors, held-out PSNR and time.

    .venv/bin/python experiments/models/run.py [--steps 200] [--models lambert phong ...] \
        [key=value ...]

Each model runs the demo scene at reduced size (64x64 maps, 128x128 images, 6 + 2
cameras x 3 lights) through `invrender render` and `invrender fit`; the results go to
runs/models/<model>/ and the table to stdout (paste it into README.md here). Trailing
``key=value`` config overrides apply to every model after the study's own.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import yaml

from invrender.cli import main as cli
from invrender.io import read_yaml
from invrender.shading.models import get_model

BASE_CONFIG = Path("configs/demo.yaml")

DEFAULT_MODELS = ["lambert", "lambert_ggx", "phong_normalized", "blinn_phong_normalized",
                  "oren_nayar", "cook_torrance_ggx_smith_correlated_schlick",
                  "cook_torrance_beckmann_vcavity_dielectric", "ward", "gaussian",
                  "principled"]

# Models whose fit needs more than --steps: principled's metallic and base colour are
# coupled (only the specular colour tells them apart), and on its low-roughness texels
# they converge about 3x slower than the other models' maps (README.md here).
STEPS_FACTOR = {"principled": 3}


def fixed_steps(steps: int) -> list[str]:
    """Overrides for a fit of exactly ``steps`` Adam steps (no time budget, no
    convergence stop)."""
    return [f"fit.stop.max_steps={steps}", "fit.stop.time_budget_s=0", "fit.stop.tolerance=0"]


def model_config(model: str, out: Path) -> Path:
    """Write ``<out>/configs/<model>.yaml``: :data:`BASE_CONFIG` with ``material.model``
    set to ``model`` and those of the demo's material constants that the model has (the
    demo's ``k_s`` for the models with a ``k_s``; the model's defaults for the rest)."""
    data = read_yaml(BASE_CONFIG.read_text())
    given = (data.get("material") or {}).get("constants") or {}
    known = get_model(model).constants
    data["material"] = {"model": model,
                        "constants": {k: v for k, v in given.items() if k in known}}
    path = out / "configs" / f"{model}.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=200,
                    help="Adam steps (times STEPS_FACTOR for the models listed there)")
    ap.add_argument("--models", nargs="*", default=DEFAULT_MODELS)
    ap.add_argument("--out", default="runs/models")
    ap.add_argument("--table-only", action="store_true",
                    help="print the table of every finished model under --out, run nothing")
    ap.add_argument("overrides", nargs="*", help="more config overrides for every model, "
                    "after the study's (e.g. render.width=32 fit.compile=false for a quick "
                    "check)")
    args = ap.parse_args()
    rows = []
    if args.table_only:
        for path in sorted(Path(args.out).glob("*/fit/metrics.json")):
            rows.append((path.parent.parent.name, json.loads(path.read_text())))
        print_table(rows)
        return 0
    for model in args.models:
        common = [str(model_config(model, Path(args.out))), f"output_dir={args.out}",
                  f"name={model}", "scene.map_resolution=64", "render.width=128",
                  "render.height=128", "render.views=8", "render.test_views=2",
                  "render.spp=64", *fixed_steps(args.steps * STEPS_FACTOR.get(model, 1)),
                  "fit.eval_every=50", *args.overrides]
        t0 = time.perf_counter()
        for cmd in ("render", "fit"):
            code = cli([cmd, *common, "--overwrite"])
            if code != 0:
                print(f"{model}: `invrender {cmd}` failed with {code}")
                break
        else:
            m = json.loads((Path(args.out) / model / "fit" / "metrics.json").read_text())
            m["wall_seconds"] = time.perf_counter() - t0
            rows.append((model, m))
    print_table(rows)
    return 0


def table_key(model: str, key: str) -> bool:
    """The map errors of the table: every parameter's RMSE over all texels, and for the
    lobe parameters also over the texels some highlight constrains (``_constrained``);
    no world-unit or well-observed (``_well``) variants."""
    if "_rmse" not in key or "world" in key or key.endswith("_well"):
        return False
    if key.endswith("_constrained"):
        return key.split("_rmse")[0] in {p.name for p in get_model(model).lobe_params}
    return True


def print_table(rows: list[tuple[str, dict]]) -> None:
    keys = sorted({k for model, m in rows for k in m if table_key(m.get("model", model), k)})
    head = ["model", *keys, "normal_mae_deg", "psnr_test", "steps", "seconds_per_step",
            "fit_seconds"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for model, m in rows:
        cells = [model] + [f"{m[k]:.4g}" if isinstance(m.get(k), int | float) else "—"
                           for k in head[1:]]
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    raise SystemExit(main())
