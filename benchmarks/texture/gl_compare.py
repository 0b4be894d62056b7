"""Measure ``ops.texture.sample`` against the OpenGL sampler (moderngl, EGL) per mode and
print the Markdown table of ``README.md`` (max / mean |Δ| over 2048 lookups).

Run from the repository root: ``python -m benchmarks.texture.gl_compare``. The harness
and its inputs are those of ``tests/test_texture_gl.py``.
"""

from __future__ import annotations

import itertools

from invrender.ops.texture import build_mips
from invrender.viewer import create_gl_context
from tests.test_texture_gl import (
    GL_FILTERS,
    GL_MIPS,
    GL_WRAPS,
    N_SAMPLES,
    SIZE,
    SMOOTH_SIZE,
    GLSampler,
    anisotropic_errors,
    anisotropic_inputs,
    compare_isotropic,
    footprint_average,
    ours,
    random_inputs,
    random_texture,
    smooth_texture,
    subtexel_precision,
)


def main() -> None:
    ctx = create_gl_context("egl")
    print(f"GL: {ctx.info['GL_RENDERER']} / {ctx.info['GL_VERSION']}\n")
    prec = subtexel_precision(lambda lv: GLSampler(ctx, lv))
    print(f"bilinear sub-texel precision (ramp, 4096 lookups): {prec:.2e} texel\n")

    levels = build_mips(random_texture(SIZE, 0))
    glsamp = GLSampler(ctx, levels)
    uv, g = random_inputs(N_SAMPLES, SIZE, 10)
    print(f"Isotropic, textureGrad, random RGBA texture {SIZE[0]}×{SIZE[1]} in [0, 1]:\n")
    print("| filter | mip | wrap | max Δ (llvmpipe λ) | mean Δ (llvmpipe λ) "
          "| max Δ (exact λ) | mean Δ (exact λ) |")
    print("|---|---|---|---|---|---|---|")
    for filter, mip, wrap in itertools.product(GL_FILTERS, GL_MIPS, GL_WRAPS):
        d_emu, d_exact, _, _ = compare_isotropic(glsamp, levels, uv, g, filter, mip, wrap)
        print(f"| {filter} | {mip} | {wrap} | {d_emu.max():.1e} | {d_emu.mean():.1e} | "
              f"{d_exact.max():.1e} | {d_exact.mean():.1e} |")
    print("\nCubic filters (GLSL, 16 GL_NEAREST taps with GL's wrap), level 0:\n")
    print("| filter | wrap | max Δ | mean Δ |")
    print("|---|---|---|---|")
    for kind, wrap in itertools.product(("cubic", "bspline"), GL_WRAPS):
        got = glsamp.draw(uv, g, filter="nearest", mip="none", wrap=wrap, mode=kind).double()
        want = ours(levels[:1], uv, g, filter=kind, mip="none", wrap=wrap)
        d = (got - want).abs()
        print(f"| {kind} | {wrap} | {d.max():.1e} | {d.mean():.1e} |")
    glsamp.release()

    print("\nAnisotropic, wrap repeat (GL: texture() on 2×2 quads carrying the derivatives, "
          "llvmpipe's EWA; ours: the extension's probes); footprints 0.5–8 texels, "
          "stretched 1–16×; error = mean |· − footprint average| (16² bilinear points "
          "over the pixel's parallelogram):\n")
    print("| texture | filter | mip | max aniso | max GL − ours | mean GL − ours "
          "| error GL iso | error GL aniso | error ours iso | error ours aniso |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, tex, size in (("smooth 64×48", smooth_texture(SMOOTH_SIZE, 1), SMOOTH_SIZE),
                            ("random 13×10", random_texture(SIZE, 0), SIZE)):
        lv = build_mips(tex)
        gs = GLSampler(ctx, lv)
        uv2, g2 = anisotropic_inputs(N_SAMPLES, size, 12)
        truth = footprint_average(lv[0], uv2, g2)
        for filter, mip, aniso in itertools.product(GL_FILTERS, GL_MIPS, (4, 16)):
            e = anisotropic_errors(gs, lv, uv2, g2, filter, mip, aniso, truth)
            print(f"| {name} | {filter} | {mip} | {aniso} | {e['gl_vs_ours_max']:.1e} "
                  f"| {e['gl_vs_ours']:.1e} | {e['gl_iso']:.4f} | {e['gl_aniso']:.4f} "
                  f"| {e['ours_iso']:.4f} | {e['ours_aniso']:.4f} |")
        gs.release()


if __name__ == "__main__":
    main()
