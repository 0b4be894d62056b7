"""Texture sampling throughput: forward and forward+backward samples/s of
``ops.texture.sample`` for each mode at 1M samples from a 1024² RGBA float32 texture,
next to ``torch.nn.functional.grid_sample`` on the same job, and the peak memory of the
backward pass against the forward's.

Run from the repository root: ``.venv/bin/python -m benchmarks.texture.bench``
(``--threads N``, default 1; ``--quick`` for 64k samples). Prints the Markdown table of
``README.md``.

- Inputs: uv uniform in [0, 1]² (random access: the cache-unfriendly case); footprints
  ``uv_grad`` of random orientation with ρ = 2^U(−2, 4) texels per pixel (magnified to
  4 levels down), the x axis stretched 2^U(0, 3) more for the anisotropic rows.
- Forward+backward: gradients with respect to the texture and uv (a sum of the output
  as the loss). Mipmapped rows build the pyramid from the texture inside the timed
  region (the fit's case: the texture changes every step); "prebuilt" rows pass the
  pyramid instead (forward only: the time of the lookups themselves).
- grid_sample runs on the same ``[1, C, H, W]`` view of the channels-last texture with
  ``padding_mode="border"`` (= our ``wrap="clamp"``), bilinear, ``align_corners=False``.
- Time: the minimum over repetitions, each mode interleaved with a grid_sample run so
  that both see the same machine load. Memory: the peak of live tensor bytes allocated
  during the call (profiler allocation events; inputs excluded), forward alone vs
  forward+backward; and the same with the inputs the call reads (texture or pyramid,
  uv, uv_grad) counted, as a GPU allocator's peak would count them.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import torch
import torch.nn.functional as F

MODES = [
    # name, kwargs of sample, needs uv_grad, anisotropic inputs, prebuilt pyramid
    ("bilinear, clamp", dict(filter="linear", wrap="clamp"), False, False, False),
    ("bilinear, repeat", dict(filter="linear", wrap="repeat"), False, False, False),
    ("bilinear, mirror", dict(filter="linear", wrap="mirror"), False, False, False),
    ("bilinear, border", dict(filter="linear", wrap="border"), False, False, False),
    ("nearest, clamp", dict(filter="nearest", wrap="clamp"), False, False, False),
    ("bicubic (Catmull-Rom), clamp", dict(filter="cubic", wrap="clamp"), False, False, False),
    ("bilinear + mip nearest, clamp", dict(filter="linear", mip="nearest", wrap="clamp"),
     True, False, False),
    ("trilinear, clamp", dict(filter="linear", mip="linear", wrap="clamp"), True, False,
     False),
    ("trilinear, repeat", dict(filter="linear", mip="linear", wrap="repeat"), True, False,
     False),
    ("trilinear, clamp, prebuilt pyramid", dict(filter="linear", mip="linear",
                                                wrap="clamp"), True, False, True),
    ("trilinear + aniso 4, clamp", dict(filter="linear", mip="linear", wrap="clamp",
                                        max_anisotropy=4), True, True, False),
    ("trilinear + aniso 16, clamp", dict(filter="linear", mip="linear", wrap="clamp",
                                         max_anisotropy=16), True, True, False),
    ("bicubic + mip linear, clamp", dict(filter="cubic", mip="linear", wrap="clamp"), True,
     False, False),
]


def make_inputs(n: int, size: int, channels: int, aniso: bool, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    tex = torch.rand(size, size, channels, generator=g)
    uv = torch.rand(n, 2, generator=g)
    rho = torch.exp2(torch.rand(n, generator=g) * 6 - 2) / size
    a = torch.rand(n, generator=g) * 2 * math.pi
    c, s = torch.cos(a), torch.sin(a)
    stretch = torch.exp2(torch.rand(n, generator=g) * 3) if aniso else torch.ones(n)
    uv_grad = torch.stack([c * stretch, s * stretch, -s, c], 1) * rho[:, None]
    return tex, uv, uv_grad


class Timer:
    """Keeps inputs across repetitions (only the call is timed)."""

    def __init__(self, mode: int, n: int, size: int, channels: int):
        from invrender.ops.texture import build_mips, sample

        self.sample, self.build_mips = sample, build_mips
        self.mode = mode
        aniso = mode >= 0 and MODES[mode][3]
        self.tex, self.uv, self.uv_grad = make_inputs(n, size, channels, aniso)
        self.mips = build_mips(self.tex) if mode >= 0 and MODES[mode][4] else None

    def __call__(self, backward: bool) -> float:
        tex = self.tex.detach().requires_grad_(backward)
        uv = self.uv.detach().requires_grad_(backward)
        t0 = time.perf_counter()
        if self.mode < 0:
            out = F.grid_sample(tex.permute(2, 0, 1)[None], (2 * uv - 1).view(1, -1, 1, 2),
                                mode="bilinear", padding_mode="border", align_corners=False)
        else:
            _, kw, needs_grad, _, prebuilt = MODES[self.mode]
            if prebuilt:
                src = self.build_mips(tex) if backward else self.mips
            else:
                src = tex
            out = self.sample(src, uv, self.uv_grad if needs_grad else None, **kw)
        if backward:
            out.sum().backward()
        return time.perf_counter() - t0


def input_memory(timer: Timer) -> float:
    """MiB of the inputs the call reads (texture or prebuilt pyramid, uv, uv_grad)."""
    if timer.mode < 0:
        ts = [timer.tex, timer.uv]
    else:
        _, _, needs_grad, _, prebuilt = MODES[timer.mode]
        ts = ([*timer.mips] if prebuilt else [timer.tex]) + [timer.uv]
        ts += [timer.uv_grad] if needs_grad else []
    return sum(t.numel() * t.element_size() for t in ts) / 2 ** 20


def peak_memory(timer: Timer, backward: bool) -> float:
    """Peak bytes (MiB) of tensors allocated and alive at once during one call, from the
    profiler's allocation events (inputs excluded)."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        timer(backward)
    cur = peak = 0
    for e in sorted(prof.events(), key=lambda e: e.time_range.start):
        cur += e.cpu_memory_usage if e.name == "[memory]" else e.self_cpu_memory_usage
        peak = max(peak, cur)
    return peak / 2 ** 20


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--no-memory", action="store_true")
    ap.add_argument("--json", default=None)
    ap.add_argument("--only", default=None, help="run the modes whose name contains this")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    n = 65536 if args.quick else 1_000_000
    size, channels = 1024, 4
    load = os.getloadavg()[0]
    print(f"{n} samples, {size}² × {channels} float32 texture, torch {torch.__version__}, "
          f"{args.threads} thread(s), load average at start {load:.1f}\n")
    ref = Timer(-1, n, size, channels)
    rows = []
    gs_mem = (None, None)
    if not args.no_memory:
        gs_mem = (peak_memory(ref, False), peak_memory(ref, True), input_memory(ref))
    for k, (name, *_rest) in enumerate(MODES):
        if args.only and args.only not in name:
            continue
        t = Timer(k, n, size, channels)
        best = {"f": math.inf, "fb": math.inf, "gf": math.inf, "gfb": math.inf}
        t(False)
        ref(False)
        for _ in range(args.reps):
            best["gf"] = min(best["gf"], ref(False))
            best["f"] = min(best["f"], t(False))
            best["gfb"] = min(best["gfb"], ref(True))
            best["fb"] = min(best["fb"], t(True))
        mem = (None, None)
        if not args.no_memory:
            mem = (peak_memory(t, False), peak_memory(t, True), input_memory(t))
        rows.append((name, best, mem))
        print(f"  {name}: fwd {best['f'] * 1e3:.1f} ms (grid_sample {best['gf'] * 1e3:.1f}), "
              f"fwd+bwd {best['fb'] * 1e3:.1f} ms (grid_sample {best['gfb'] * 1e3:.1f}), "
              f"memory {mem}", file=sys.stderr, flush=True)
    print("| mode | forward (M samples/s) | × grid_sample time | forward+backward "
          "(M samples/s) | × grid_sample time | peak memory fwd / fwd+bwd (MiB) "
          "| bwd / fwd | with inputs fwd / fwd+bwd (MiB) | bwd / fwd |")
    print("|---|---|---|---|---|---|---|---|---|")
    gf = min(r[1]["gf"] for r in rows)
    gfb = min(r[1]["gfb"] for r in rows)
    def mem_cells(mem) -> str:
        if mem[0] is None:
            return "– | – | – | –"
        f, fb, i = mem
        return (f"{f:.0f} / {fb:.0f} | {fb / f:.2f} | {f + i:.0f} / {fb + i:.0f} | "
                f"{(fb + i) / (f + i):.2f}")

    print(f"| grid_sample (bilinear, border) | {n / gf / 1e6:.1f} | 1.00 | "
          f"{n / gfb / 1e6:.2f} | 1.00 | {mem_cells(gs_mem)} |")
    for name, b, mem in rows:
        print(f"| {name} | {n / b['f'] / 1e6:.2f} | {b['f'] / b['gf']:.2f} | "
              f"{n / b['fb'] / 1e6:.2f} | {b['fb'] / b['gfb']:.2f} | {mem_cells(mem)} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": [(nm, b, m) for nm, b, m in rows], "gs_mem": gs_mem,
                       "threads": args.threads, "n": n, "load": load}, f, indent=1)


if __name__ == "__main__":
    main()
