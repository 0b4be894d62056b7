"""Numerical stability report of every registered material model.

For each model, every parameter set of :func:`param_sets` (defaults, then each
parameter at its extremes: roughness 0, 1e-7, 1; shininess 0, 1, 1e4; F0 0, 1; …;
constants such as ``k_s`` at 0, 0.5, 1) is evaluated at the direction set of
:func:`stress_directions` (random pairs plus grazing, exactly tangent, below the
horizon, ``l = v``, ``h = n``, ``l = −v``, zero-length vectors) in float32, float64,
float16 and bfloat16 inputs, and under float16/bfloat16 CPU autocast. It records the
largest ``|f_r|``, the largest gradient magnitude (of every parameter and of ``n, l,
v``) and the number of NaN/Inf values or gradients (which must be 0).

``invrender bench stability`` runs :func:`main`: this table, then the sections of
:mod:`invrender.bench.stress` (the GLSL BRDFs and techniques, the soft rasterizer, the
height-to-normal conversion, shading points on and inside emitters); exit status 1 when
any NaN/Inf.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import time
from dataclasses import dataclass

import torch

from invrender.bench import stress

EXTREMES: dict[str, tuple[float, ...]] = {
    "roughness": (0.0, 1e-7, 1.0),
    "shininess": (0.0, 1.0, 1e4),
    "f0": (0.0, 1.0),
    "sigma": (0.0, 1e-7, 1.0, 1.5),
    "alpha_x": (0.0, 1e-7, 1.0),
    "alpha_y": (0.0, 1e-7, 1.0),
    "metallic": (0.0, 1.0),
    "albedo": (0.0, 1.0),
    "base_color": (0.0, 1.0),
    "specular": (0.0, 1.0),
    "eta": (0.05, 1.0, 5.0),
    "k": (0.0, 10.0),
}
CONSTANT_EXTREMES: dict[str, tuple[float, ...]] = {
    "k_s": (0.0, 0.5, 1.0),
    "eta": (1.0, 1.5, 3.0),
    "specular": (0.0, 0.5, 1.0),
}
DTYPES = ("float32", "float64", "float16", "bfloat16", "autocast_float16", "autocast_bfloat16")


def _unit(x: torch.Tensor) -> torch.Tensor:
    return x / x.norm(dim=-1, keepdim=True).clamp_min(1e-30)


def stress_directions(n_random: int = 256, seed: int = 0
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """float64 ``(n, l, v)`` ``[M, 3]``: random pairs on the sphere around ``n = +z``
    (both above, one or both below), then the edge cases: grazing (``z = 1e-7``),
    exactly tangent (``z = 0``), ``l = v``, ``h = n`` (mirror pairs), ``l = −v``,
    ``l = v = n``, zero-length ``n``, ``l`` and ``v``, and tilted normals."""
    g = torch.Generator().manual_seed(seed)
    z = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    rl = _unit(torch.randn(n_random, 3, generator=g, dtype=torch.float64))
    rv = _unit(torch.randn(n_random, 3, generator=g, dtype=torch.float64))
    rl[: n_random // 2, 2] = rl[: n_random // 2, 2].abs()
    rv[: 3 * n_random // 4, 2] = rv[: 3 * n_random // 4, 2].abs()
    ls, vs = [rl], [rv]

    def d(x, y, zz):
        return _unit(torch.tensor([[x, y, zz]], dtype=torch.float64))

    up = d(0.3, -0.2, 0.9)
    cases = [
        (d(1, 0, 1e-7), up), (up, d(0, 1, 1e-7)), (d(1, 0, 1e-7), d(-1, 0, 1e-7)),
        (d(1, 0, 0), up), (up, d(0, 1, 0)), (d(1, 0, 0), d(0, 1, 0)), (d(1, 0, 0), d(-1, 0, 0)),
        (d(1, 0, 0), d(1, 0, 0)),
        (d(0.3, 0.1, -0.9), up), (up, d(0.3, 0.1, -0.9)), (d(0.3, 0.1, -0.9), d(0, 0.2, -1)),
        (up, up), (d(0.8, 0.1, 0.05), d(0.8, 0.1, 0.05)),
        (up, d(-0.3, 0.2, 0.9)), (d(0.9, 0.1, 0.01), d(-0.9, -0.1, 0.01)),
        (up, -up), (d(1, 0, 1e-7), d(-1, 0, -1e-7)),
        (z[None], z[None]), (z[None], up), (up, z[None]),
    ]
    for lc, vc in cases:
        ls.append(lc)
        vs.append(vc)
    l = torch.cat(ls)
    v = torch.cat(vs)
    n = z.expand_as(l).clone()
    # Zero-length inputs.
    zero = torch.zeros(1, 3, dtype=torch.float64)
    n = torch.cat([n, zero, z[None], z[None], zero])
    l = torch.cat([l, up, zero, up, zero])
    v = torch.cat([v, up, up, zero, zero])
    # A tilted normal with random directions.
    tn = _unit(torch.tensor([0.5, -0.4, 0.7], dtype=torch.float64)).expand(32, 3)
    n = torch.cat([n, tn])
    l = torch.cat([l, _unit(torch.randn(32, 3, generator=g, dtype=torch.float64))])
    v = torch.cat([v, _unit(torch.randn(32, 3, generator=g, dtype=torch.float64))])
    return n, l, v


def param_sets(spec) -> list[tuple[dict[str, float], dict[str, float]]]:
    """``(params, constants)`` value sets for a ``ModelSpec``: the defaults, each
    parameter at each of its extremes, each constant at its extremes, all parameters
    at their lowest extreme, and all at their highest."""
    base = {p.name: p.default for p in spec.params}
    consts = dict(spec.constants)
    out = [(dict(base), dict(consts))]
    for p in spec.params:
        for x in EXTREMES.get(p.name, (p.lo, p.hi)):
            out.append(({**base, p.name: x}, dict(consts)))
    for k in consts:
        for x in CONSTANT_EXTREMES.get(k, (consts[k],)):
            out.append((dict(base), {**consts, k: x}))
    lo = {p.name: EXTREMES.get(p.name, (p.lo, p.hi))[0] for p in spec.params}
    hi = {p.name: EXTREMES.get(p.name, (p.lo, p.hi))[-1] for p in spec.params}
    out += [(lo, dict(consts)), (hi, dict(consts))]
    return out


@dataclass
class Result:
    """Worst case of one model over all parameter sets and directions, per dtype."""

    model: str
    max_value: float = 0.0
    max_grad: float = 0.0
    nonfinite: int = 0
    evaluations: int = 0
    worst: str = ""

    def update(self, value: float, grad: float, bad: int, n: int, where: str) -> None:
        if bad and not self.nonfinite:
            self.worst = where
        self.max_value = max(self.max_value, value)
        self.max_grad = max(self.max_grad, grad)
        self.nonfinite += bad
        self.evaluations += n


def _dtype_context(mode: str) -> tuple[torch.dtype, contextlib.AbstractContextManager]:
    if mode.startswith("autocast_"):
        dt = getattr(torch, mode.removeprefix("autocast_"))
        return torch.float32, torch.autocast(device_type="cpu", dtype=dt)
    return getattr(torch, mode), contextlib.nullcontext()


def evaluate(spec, params: dict[str, float], constants: dict[str, float],
             dirs: tuple[torch.Tensor, torch.Tensor, torch.Tensor], mode: str
             ) -> tuple[float, float, int]:
    """``(max |f|, max |gradient|, NaN/Inf count)`` of one parameter set in one mode.
    Gradients of ``sum(f)`` with respect to every parameter map and to ``n, l, v``."""
    dtype, ctx = _dtype_context(mode)
    n, l, v = (t.to(dtype).clone().requires_grad_(True) for t in dirs)
    m = n.shape[0]
    maps = {}
    chans = {p.name: p.channels for p in spec.params}
    for name, x in params.items():
        maps[name] = torch.full((m, chans[name]), float(x), dtype=dtype, requires_grad=True)
    extra = {}
    if spec.needs_tangent:
        t = torch.tensor([1.0, 0.0, 0.0], dtype=dtype).expand(m, 3).clone()
        t[-1] = 0.0  # a zero-length tangent too
        extra = {"tangent": t.requires_grad_(True)}
    with ctx:
        f = spec.brdf(n, l, v, **maps, **constants, **extra)
    bad = int((~torch.isfinite(f)).sum())
    fmax = float(f.detach().abs().float().nan_to_num(0.0).max())
    leaves = [n, l, v, *maps.values(), *[x for x in extra.values() if x.requires_grad]]
    grads = torch.autograd.grad(f.sum(), leaves, allow_unused=True)
    gmax = 0.0
    for g in grads:
        if g is None:
            continue
        bad += int((~torch.isfinite(g)).sum())
        gmax = max(gmax, float(g.abs().float().nan_to_num(0.0).max()))
    return fmax, gmax, bad


def run(models: list[str] | None = None, modes: tuple[str, ...] = DTYPES,
        n_random: int = 256) -> list[Result]:
    """A :class:`Result` per model (worst over parameter sets, directions, modes)."""
    import invrender.shading  # noqa: F401  (registers the models)
    from invrender.shading.models import MODELS

    dirs = stress_directions(n_random)
    out = []
    for name in models or sorted(MODELS):
        spec = MODELS[name]
        res = Result(name)
        for params, consts in param_sets(spec):
            for mode in modes:
                fmax, gmax, bad = evaluate(spec, params, consts, dirs, mode)
                res.update(fmax, gmax, bad, dirs[0].shape[0],
                           f"{mode} params={params} constants={consts}")
        out.append(res)
    return out


def format_table(results: list[Result]) -> str:
    lines = [f"{'model':52s} {'max |f_r|':>11s} {'max |grad|':>11s} {'NaN/Inf':>8s} "
             f"{'evals':>8s}"]
    for r in results:
        lines.append(f"{r.model:52s} {r.max_value:11.3e} {r.max_grad:11.3e} {r.nonfinite:8d} "
                     f"{r.evaluations:8d}")
        if r.nonfinite:
            lines.append(f"    first failure: {r.worst}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``invrender bench stability [--models a,b] [--modes float32,...] [--random N]``:
    print the table; return 0 when no model produced a NaN/Inf, else 1."""
    ap = argparse.ArgumentParser(prog="invrender bench stability",
                                 description="worst values/gradients and NaN/Inf counts of "
                                             "every material model under stress inputs")
    ap.add_argument("--models", default="", help="comma-separated model names (default: all)")
    ap.add_argument("--modes", default=",".join(DTYPES),
                    help=f"comma-separated evaluation modes from {list(DTYPES)}")
    ap.add_argument("--random", type=int, default=256, help="random direction pairs")
    ap.add_argument("--sections", default=",".join(stress.SECTIONS),
                    help=f"comma-separated sections after the model table, from "
                         f"{list(stress.SECTIONS)} ('' for none)")
    args = ap.parse_args(argv)
    sections = tuple(s for s in args.sections.split(",") if s)
    if any(s not in stress.SECTIONS for s in sections):
        ap.error(f"unknown section(s) {[s for s in sections if s not in stress.SECTIONS]}; "
                 f"use {list(stress.SECTIONS)}")
    modes = tuple(m for m in args.modes.split(",") if m)
    unknown = [m for m in modes if m not in DTYPES]
    if unknown:
        ap.error(f"unknown mode(s) {unknown}; use {list(DTYPES)}")
    models = [m for m in args.models.split(",") if m] or None
    t0 = time.perf_counter()
    try:
        results = run(models, modes, args.random)
    except KeyError as e:
        print(f"[bench stability] {e.args[0] if e.args else e}")
        return 2
    dirs = stress_directions(args.random)[0].shape[0]
    print(f"[bench stability] {len(results)} models x parameter sets x {dirs} direction "
          f"pairs x modes {list(modes)} ({time.perf_counter() - t0:.1f} s, "
          f"{torch.get_num_threads()} threads)")
    print(format_table(results))
    extra = stress.run_sections(sections) if sections else []
    if extra:
        print(stress.format_sections(extra))
    bad = sum(r.nonfinite for r in results) + sum(s.nonfinite for s in extra)
    print(f"[bench stability] NaN/Inf total: {bad}" + ("" if bad == 0 else "  FAIL"))
    return 0 if bad == 0 and all(math.isfinite(r.max_value) for r in results) else 1


if __name__ == "__main__":
    raise SystemExit(main())
