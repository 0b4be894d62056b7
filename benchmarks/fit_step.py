"""Where a fit step's time goes, against its floor: the fused shading kernel alone.

For each dataset, the default fit (``configs/demo.yaml``'s fit section) is set up, its
shading kernel compiled before timing, and ``--steps`` steps run under the PyTorch
profiler. The floor is the compiled kernel's forward + backward on that step's inputs
(what shading the samples costs at the least, with nothing around it), timed alone in
the same run. Printed per dataset: the median step, the floor, their ratio, the time to
the first step from a cold start of the process (``--cold``: a fresh process with an
empty compile cache, so the first step shades eagerly) and the step's time by operator
(self CPU time, the compiled kernel's calls grouped).

    .venv/bin/python benchmarks/fit_step.py [--dataset DIR ...] [--steps 12] [--threads 2]

The datasets default to the generalization suite's ``quad_flash`` and ``atlas_obj``
(``experiments/generalization/make_datasets.py``). Writes
``runs/fit_step/results.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
SUITE = ROOT / "experiments" / "generalization" / "data"


def profile_steps(dataset: Path, steps: int) -> dict:
    from torch.profiler import ProfilerActivity, profile

    from invrender.config import load_config
    from invrender.data.dataset import read_dataset
    from invrender.fit.loop import Fitter
    from invrender.render.compile import BackgroundKernel
    from invrender.render.core import texel_table

    cfg = load_config(ROOT / "configs" / "demo.yaml",
                      ["fit.stop.time_budget_s=0", "fit.stop.max_steps=1000"])
    with tempfile.TemporaryDirectory() as tmp:
        f = Fitter(read_dataset(dataset), cfg.fit, Path(tmp))
        f.planned_steps = cfg.fit.stop.max_steps
        f.kernel = BackgroundKernel(blocking=True)
        for _ in range(3):  # compile, then warm
            f._one_step()
        times = []
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(steps):
                t = time.perf_counter()
                f._one_step()
                times.append(time.perf_counter() - t)
        batch = f._batch_now().fixed
        floor = kernel_floor(f, batch, texel_table({k: v.detach() for k, v in f.params().items()},
                                                   f.spec))
    ops: dict[str, float] = {}
    for evt in prof.key_averages():
        name = ("compiled shading kernel (fwd + bwd)" if evt.key.startswith("## Call Compiled")
                else evt.key)
        ops[name] = ops.get(name, 0.0) + evt.self_cpu_time_total / 1e6 / steps
    top = dict(sorted(ops.items(), key=lambda kv: -kv[1])[:14])
    step = statistics.median(times)
    return {"dataset": dataset.name, "step_s": step, "floor_s": floor, "ratio": step / floor,
            "shaded": batch.shaded_samples, "table_entries": batch.table_entries,
            "ops_s": {k: round(v, 5) for k, v in top.items()}}


def kernel_floor(f, fixed, table) -> float:
    """Compiled kernel forward + backward alone on the step's shading inputs."""
    from invrender.render.compile import compiled_kernel
    from invrender.render.core import _shade_kernel

    kernel = compiled_kernel() or _shade_kernel
    texels = fixed.look_up(table).detach()
    if fixed.entries is not None:
        e = fixed.entries
        texels, frame, view, light = texels[e.sample], e.frame, e.view_dir, e.light
    else:
        frame, view, light = fixed.frame, fixed.view_dir, fixed.light
    texels.requires_grad_(True)
    args = (frame.tangent, frame.bitangent, frame.normal, view, light.direction, light.weight,
            light.frames, light.per_frame, f.material.model, dict(f.material.constants))
    times = []
    for _ in range(6):
        t = time.perf_counter()
        out = kernel(texels, *args)
        out.sum().backward()
        times.append(time.perf_counter() - t)
    return min(times[2:])


def cold_first_step(dataset: Path) -> float:
    """Seconds from the start of a fresh ``invrender fit`` to its first step's end (its
    ``curve.csv``), with an empty compile cache."""
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": str(Path(tmp) / "cache")}
        out = Path(tmp) / "fit"
        cmd = [str(Path(sys.executable).parent / "invrender"), "fit", "configs/demo.yaml",
               "--dataset", str(dataset), "--out", str(out), "fit.stop.max_steps=3",
               "fit.stop.time_budget_s=0", "fit.checkpoint_every=1"]
        subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, check=True)
        first = (out / "curve.csv").read_text().splitlines()[1].split(",")
        return float(first[1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", type=Path, nargs="*",
                    default=[SUITE / "quad_flash", SUITE / "atlas_obj"])
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cold", action="store_true", help="also time a cold start")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    results = []
    for ds in args.dataset:
        r = profile_steps(ds, args.steps)
        if args.cold:
            r["cold_first_step_s"] = cold_first_step(ds)
        results.append(r)
        print(f"{r['dataset']}: step {1e3 * r['step_s']:.0f} ms, floor {1e3 * r['floor_s']:.0f} "
              f"ms, ratio {r['ratio']:.2f}; shaded {r['shaded']:,} of {r['table_entries']:,}"
              + (f"; cold start to the first step {r['cold_first_step_s']:.1f} s"
                 if "cold_first_step_s" in r else ""))
        for name, s in r["ops_s"].items():
            print(f"    {1e3 * s:8.1f} ms  {name}")
    out = ROOT / "runs" / "fit_step"
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps({"threads": args.threads,
                                                  "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
