"""Where a fit step's time goes, against its floor: the fused shading kernel alone.

For each dataset, the default fit (``configs/demo.yaml``'s fit section) is set up with
the kernel its plan picks (the native one, :mod:`invrender.render.native`, where it
applies; else the compiled one, compiled before timing; ``--kernel compiled`` forces
the latter); ``--steps`` steps are timed, then as many run under the PyTorch profiler
(for the table by operator only: the profiler's own cost per operator would inflate
the step). The floor is the
step's kernel's forward + backward alone on that step's inputs (what shading the
samples costs at the least, with nothing around it), timed in the same run, as is the
other fused kernel's (native and compiled side by side). Printed per dataset: the
median step, the floors, the ratio of the step to its kernel's floor (the floor is the
best of four runs; the ratio of the fastest step to it too), the time to the
first step from a cold start of the process (``--cold``: a fresh process with an empty
compile cache) and the step's time by operator (self CPU time, the compiled kernel's
calls grouped).

    .venv/bin/python benchmarks/fit_step.py [--dataset DIR ...] [--steps 12] [--threads 2]
        [--cold] [--precision]

``--precision`` also times the floor with the kernel's per-sample geometry (frame, view
and light directions, light weights) stored in float16 and in bfloat16 and converted to
float32 inside the compiled kernel (half the bytes read), with the radiance's error
against the float32 floor (median and 99th percentile of ``|Δ log(1 + L/c)|``, the
loss's units): whether mixed precision buys time where its error allows.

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


def profile_steps(dataset: Path, steps: int, precision: bool = False,
                  kernel: str = "auto") -> dict:
    from torch.profiler import ProfilerActivity, profile

    from invrender.config import load_config
    from invrender.data.dataset import read_dataset
    from invrender.fit.loop import Fitter
    from invrender.render.compile import BackgroundKernel
    from invrender.render.core import texel_table

    cfg = load_config(ROOT / "configs" / "demo.yaml",
                      ["fit.stop.time_budget_s=0", "fit.stop.max_steps=1000",
                       f"fit.native={str(kernel != 'compiled').lower()}"])
    with tempfile.TemporaryDirectory() as tmp:
        f = Fitter(read_dataset(dataset), cfg.fit, Path(tmp))
        f.planned_steps = cfg.fit.stop.max_steps
        f.kernel = None if f.native else BackgroundKernel(blocking=True)
        for _ in range(3):  # compile, then warm
            f._one_step()
        times = []  # timed without the profiler, which adds its own cost to every op
        for _ in range(steps):
            t = time.perf_counter()
            f._one_step()
            times.append(time.perf_counter() - t)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(steps):
                f._one_step()
        batch = f._batch_now().fixed
        table = texel_table({k: v.detach() for k, v in f.params().items()}, f.spec)
        compiled_floor, radiance = kernel_floor(f, batch, table)
        native_floor = kernel_floor(f, batch, table, native=True)[0] if f.native else None
        floor = native_floor if f.native else compiled_floor
        mixed = precision_floors(f, batch, table, radiance) if precision else None
    ops: dict[str, float] = {}
    for evt in prof.key_averages():
        name = ("compiled shading kernel (fwd + bwd)" if evt.key.startswith("## Call Compiled")
                else evt.key)
        ops[name] = ops.get(name, 0.0) + evt.self_cpu_time_total / 1e6 / steps
    top = dict(sorted(ops.items(), key=lambda kv: -kv[1])[:14])
    step = statistics.median(times)
    return {"dataset": dataset.name, "kernel": "native" if f.native else "compiled",
            "step_s": step, "floor_s": floor, "ratio": step / floor,
            "step_best_s": min(times), "ratio_best": min(times) / floor,
            "compiled_floor_s": compiled_floor, "native_floor_s": native_floor,
            "shaded": batch.shaded_samples, "table_entries": batch.table_entries,
            "ops_s": {k: round(v, 5) for k, v in top.items()},
            **({"mixed_precision_floor": mixed} if mixed else {})}


def _upcast_kernel(texels, *args):
    """The shading kernel with its six geometry inputs converted to the texels' dtype."""
    from invrender.render.core import _shade_kernel

    return _shade_kernel(texels, *(a.to(texels.dtype) for a in args[:6]), *args[6:])


def kernel_floor(f, fixed, table, storage: torch.dtype | None = None, native: bool = False
                 ) -> tuple[float, torch.Tensor]:
    """Compiled (or ``native``) kernel forward + backward alone on the step's shading
    inputs: ``(best seconds, radiance)``; with ``storage``, the geometry inputs are stored
    in that dtype and converted inside the compiled kernel."""
    from invrender.mapping.frame import SurfaceFrame
    from invrender.render.compile import compiled_kernel
    from invrender.render.core import LightSamples, _shade_kernel
    from invrender.render.native import native_shade

    if native:
        def kernel(texels, tangent, bitangent, normal, view, direction, weight, frames,
                   _lights, _model, _constants):
            return native_shade(texels, SurfaceFrame(normal, tangent, bitangent), view,
                                LightSamples(direction, weight, frames), f.material)
    elif storage is None:
        kernel = compiled_kernel() or _shade_kernel
    else:
        kernel = torch.compile(_upcast_kernel, dynamic=False)
    texels = fixed.look_up(table).detach()
    if fixed.entries is not None:
        e = fixed.entries
        texels, frame, view, light = texels[e.sample], e.frame, e.view_dir, e.light
    else:
        frame, view, light = fixed.frame, fixed.view_dir, fixed.light
    texels.requires_grad_(True)
    geometry = [frame.tangent, frame.bitangent, frame.normal, view, light.direction,
                light.weight]
    if storage is not None:
        geometry = [g.to(storage) for g in geometry]
    args = (*geometry, light.frames, light.per_frame, f.material.model,
            dict(f.material.constants))
    times = []
    for _ in range(6):
        t = time.perf_counter()
        out = kernel(texels, *args)
        out.sum().backward()
        times.append(time.perf_counter() - t)
    return min(times[2:]), out.detach()


def precision_floors(f, fixed, table, reference: torch.Tensor) -> dict:
    """:func:`kernel_floor` with the geometry stored in float16 and bfloat16: seconds and
    the radiance's error against ``reference`` in the log loss's units."""
    c = f.loss_scale
    out = {}
    for name, dtype in (("float16", torch.float16), ("bfloat16", torch.bfloat16)):
        seconds, rad = kernel_floor(f, fixed, table, dtype)
        err = (torch.log1p(rad.double() / c) - torch.log1p(reference.double() / c)).abs()
        err = err.flatten()[::max(1, err.numel() // 1_000_000)]  # quantile's size limit
        out[name] = {"floor_s": seconds, "err_median": float(err.median()),
                     "err_p99": float(torch.quantile(err, 0.99))}
    return out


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
    ap.add_argument("--kernel", choices=["auto", "compiled"], default="auto",
                    help="the step's kernel: the fit's plan (auto) or the compiled one")
    ap.add_argument("--precision", action="store_true",
                    help="also time the floor with the geometry in float16 / bfloat16")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    results = []
    for ds in args.dataset:
        r = profile_steps(ds, args.steps, args.precision, args.kernel)
        if args.cold:
            r["cold_first_step_s"] = cold_first_step(ds)
        results.append(r)
        native = ("" if r["native_floor_s"] is None else
                  f", native kernel's {1e3 * r['native_floor_s']:.0f} ms")
        print(f"{r['dataset']}: step {1e3 * r['step_s']:.0f} ms ({r['kernel']} kernel), "
              f"floor {1e3 * r['floor_s']:.0f} ms (compiled kernel's "
              f"{1e3 * r['compiled_floor_s']:.0f} ms{native}), ratio {r['ratio']:.2f} "
              f"(fastest step {1e3 * r['step_best_s']:.0f} ms: {r['ratio_best']:.2f}); "
              f"shaded {r['shaded']:,} of {r['table_entries']:,}"
              + (f"; cold start to the first step {r['cold_first_step_s']:.1f} s"
                 if "cold_first_step_s" in r else ""))
        for name, m in r.get("mixed_precision_floor", {}).items():
            print(f"    floor with the geometry in {name}: {1e3 * m['floor_s']:.0f} ms, error "
                  f"(log units) median {m['err_median']:.1e}, 99th percentile "
                  f"{m['err_p99']:.1e}")
        for name, s in r["ops_s"].items():
            print(f"    {1e3 * s:8.1f} ms  {name}")
    out = ROOT / "runs" / "fit_step"
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps({"threads": args.threads,
                                                  "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
