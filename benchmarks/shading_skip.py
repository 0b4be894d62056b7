"""What skipping unused terms saves: each case shades the same samples twice, once
with the term's weight as the Python number 0 (or the default attenuation), which the
shading code skips, and once with an equal-valued tensor / near-default constant that
forces the term to be evaluated. The images are identical; the time is not.

Shading is the library's sum ``L_o = Σ_j f_r(n, l_j, v) · E_j · max(n·l_j, 0)`` over the
light samples of :func:`invrender.shading.lights.gather_incident` (the one horizon rule
applied), plus the classic ambient term ``L_a · ρ_d``
(:func:`invrender.render.core.classic_ambient`), with the BRDF called directly so that
its parameters may be numbers or tensors.

    python benchmarks/shading_skip.py [--samples 65536] [--lights 3] [--threads 1]

Prints milliseconds per forward and per forward+backward (median of ``--repeat``
runs, eager PyTorch on the CPU) and the speed-up.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from invrender.render.core import classic_ambient
from invrender.scene.lights import AmbientLight, PointLight
from invrender.shading import RenderSettings, get_brdf
from invrender.shading.lights import gather_incident

#: Light samples as the renderers gather them; ambient lights as ``L_a · ρ_d``.
SETTINGS = RenderSettings(ambient="classic")


def shade(brdf, params: dict, position: torch.Tensor, normal: torch.Tensor,
          view_dir: torch.Tensor, lights, diffuse: torch.Tensor | None = None
          ) -> torch.Tensor:
    """``[N, 3]`` radiance toward the viewer of points ``[N, 3]`` under ``lights``;
    ``params`` are the BRDF's keyword arguments (``[N, C]`` tensors or numbers)."""
    inc = gather_incident(lights, position, normal, SETTINGS)
    n = normal[:, None]
    p = {k: v[:, None] if isinstance(v, torch.Tensor) else v for k, v in params.items()}
    f = brdf(n, inc.direction, view_dir[:, None], **p)
    cos_l = (n * inc.direction).sum(-1, keepdim=True).clamp_min(0.0)
    out = (f * inc.radiance * cos_l).sum(-2)
    amb = None if diffuse is None else classic_ambient(lights, diffuse)
    return out if amb is None else out + amb


def _time(fn, repeat: int) -> tuple[float, float]:
    fwd, both = [], []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        t1 = time.perf_counter()
        if out.requires_grad:
            out.sum().backward()
        t2 = time.perf_counter()
        fwd.append(t1 - t0)
        both.append(t2 - t0)
    return 1e3 * statistics.median(fwd), 1e3 * statistics.median(both)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=65536, help="shading points")
    ap.add_argument("--lights", type=int, default=3, help="point lights")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(0)
    n_pts = args.samples
    pos = torch.rand(n_pts, 3, generator=g) * 2 - 1
    pos[:, 1] = 0.0
    nrm = torch.tensor([0.0, 1.0, 0.0]).expand(n_pts, 3)
    eye = torch.tensor([0.0, 3.0, 2.0])
    view = torch.nn.functional.normalize(eye - pos, dim=-1)
    albedo = torch.rand(n_pts, 3, generator=g).requires_grad_(True)
    rough = (0.2 + 0.6 * torch.rand(n_pts, 1, generator=g)).requires_grad_(True)
    spec = torch.full((n_pts, 3), 0.3, requires_grad=True)
    shin = torch.full((n_pts, 1), 30.0, requires_grad=True)
    metal = torch.zeros(n_pts, 1, requires_grad=True)
    lights = [PointLight([1.0 * k - 1.0, 2.0, 0.5], [5.0, 5.0, 5.0]) for k in range(args.lights)]
    forced = [PointLight(lt.position, lt.intensity, kc=1e-300) for lt in lights]
    zero = torch.zeros(n_pts, 1)

    def case(brdf, params, lts, diffuse=None):
        fn = get_brdf(brdf)
        return lambda: shade(fn, params, pos, nrm, view, lts, diffuse=diffuse)

    cases = [
        ("lambert_ggx k_s=0: specular lobe",
         case("lambert_ggx", {"albedo": albedo, "roughness": rough, "k_s": 0.0}, lights),
         case("lambert_ggx", {"albedo": albedo, "roughness": rough, "k_s": zero}, lights)),
        ("cook_torrance (Beckmann/V-cavity/Schlick) k_s=0",
         case("cook_torrance", {"albedo": albedo, "roughness": rough, "k_s": 0.0, "f0": spec},
              lights),
         case("cook_torrance", {"albedo": albedo, "roughness": rough, "k_s": zero, "f0": spec},
              lights)),
        ("blinn_phong_normalized specular=0",
         case("blinn_phong_normalized", {"albedo": albedo, "specular": 0.0, "shininess": shin},
              lights),
         case("blinn_phong_normalized", {"albedo": albedo, "specular": zero.expand(n_pts, 3),
                                         "shininess": shin}, lights)),
        ("principled metallic=0: Schlick metal term",
         case("principled", {"base_color": albedo, "roughness": rough, "metallic": 0.0}, lights),
         case("principled", {"base_color": albedo, "roughness": rough, "metallic": metal},
              lights)),
        ("point lights kc=kl=0, kq=1: attenuation",
         case("lambert_ggx", {"albedo": albedo, "roughness": rough, "k_s": 0.2}, lights),
         case("lambert_ggx", {"albedo": albedo, "roughness": rough, "k_s": 0.2}, forced)),
        ("ambient radiance 0: ambient term",
         case("lambert", {"albedo": albedo}, lights + [AmbientLight([0.0, 0.0, 0.0])], albedo),
         case("lambert", {"albedo": albedo}, lights + [AmbientLight([1e-30] * 3)], albedo)),
    ]
    print(f"[shading_skip] {n_pts} shading points x {args.lights} point lights, "
          f"{torch.get_num_threads()} thread(s), eager, median of {args.repeat}")
    print(f"{'term skipped':48s} {'skipped fwd':>11s} {'evaluated':>10s} {'fwd x':>6s} "
          f"{'skipped f+b':>11s} {'evaluated':>10s} {'f+b x':>6s}")
    for name, skipped, evaluated in cases:
        a, b = skipped(), evaluated()
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-12), name
        sf, sb = _time(skipped, args.repeat)
        ef, eb = _time(evaluated, args.repeat)
        print(f"{name:48s} {sf:9.1f}ms {ef:8.1f}ms {ef / sf:5.2f}x {sb:9.1f}ms {eb:8.1f}ms "
              f"{eb / sb:5.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
