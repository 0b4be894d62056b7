"""Seconds per fit step on every device this torch finds (the CPU, then each CUDA
device), the same fit on each: the same dataset, config, seed and step count, with
the set-up time and the maps' errors, so a speed-up is shown with its accuracy.

    .venv/bin/python benchmarks/fit_device.py [--dataset DIR] [--steps 60] [--compile]

The dataset defaults to the generalization suite's ``quad_flash``
(``experiments/generalization/make_datasets.py``). Each device's fit runs in a fresh
process (``invrender fit ... fit.device=DEV``), so one device's warm-up does not
help the next. Prints a table and writes ``runs/fit_device/results.json``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATASET = ROOT / "experiments" / "generalization" / "data" / "quad_flash"
KEYS = ("seconds_per_step", "setup_seconds", "steps", "albedo_rmse", "roughness_rmse",
        "normal_mae_deg", "psnr_test")


def devices() -> list[str]:
    return ["cpu"] + [f"cuda:{k}" for k in range(torch.cuda.device_count())]


def run(device: str, dataset: Path, steps: int, compile_: bool, out: Path) -> dict:
    cmd = [str(Path(sys.executable).parent / "invrender"), "fit", "configs/demo.yaml",
           "--dataset", str(dataset), "--out", str(out), "--overwrite",
           f"fit.device={device}", f"fit.stop.max_steps={steps}", "fit.stop.time_budget_s=0",
           f"fit.compile={'true' if compile_ else 'false'}"]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
        return {"device": device, "error": lines[-1] if lines else f"exit {proc.returncode}"}
    metrics = json.loads((out / "metrics.json").read_text())
    name = torch.cuda.get_device_name(int(device[5:])) if device.startswith("cuda") else "CPU"
    return {"device": device, "name": name, "wall_seconds": round(wall, 1),
            **{k: metrics.get(k) for k in KEYS}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", type=Path, default=DEFAULT_DATASET)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--compile", action="store_true", help="fit.compile=true on every device")
    args = ap.parse_args()
    if not (args.dataset / "transforms.json").is_file():
        raise SystemExit(f"no dataset in {args.dataset}; run "
                         "experiments/generalization/make_datasets.py first")
    out = ROOT / "runs" / "fit_device"
    rows = [run(d, args.dataset, args.steps, args.compile, out / d.replace(":", "_"))
            for d in devices()]
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(rows, indent=1) + "\n")
    print(f"{args.steps} steps of `invrender fit` on {args.dataset.name}, "
          f"torch {torch.__version__}, {torch.get_num_threads()} CPU threads")
    print("| device | s/step | set-up s | albedo | roughness | normals ° | held-out dB |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        if "error" in r:
            print(f"| {r['device']} | error: {r['error']} | | | | | |")
            continue
        print(f"| {r['device']} ({r['name']}) | {r['seconds_per_step']:.3f} | "
              f"{r['setup_seconds']:.1f} | {r['albedo_rmse']:.4f} | {r['roughness_rmse']:.4f} | "
              f"{r['normal_mae_deg']:.2f} | {r['psnr_test']:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
