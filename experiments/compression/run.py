"""BC1 (albedo) and BC5 (normals) on the demo's true maps: PSNR, angular error, timing,
figures. Baselines: plain 8-bit storage, and (where an OpenGL context exists) the
compressor the GL driver runs on raw texels uploaded with a compressed internal format.

Run from the repository root: ``.venv/bin/python experiments/compression/run.py``
(writes ``results.json`` and ``figures/*.png`` next to this file and prints the tables
of ``README.md``).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from invrender.data.procedural import procedural_maps  # noqa: E402
from invrender.io import linear_to_srgb, read_exr, srgb_to_linear, write_png  # noqa: E402
from invrender.mapping.height import normal_rule  # noqa: E402
from invrender.mapping.metric import affine_metric  # noqa: E402
from invrender.ops.compress import (  # noqa: E402
    decode_bc1,
    decode_normals_bc5,
    encode_bc1,
    encode_normals_bc5,
)
from invrender.ops.metrics import angular_error_deg, psnr  # noqa: E402

HERE = Path(__file__).resolve().parent


def true_maps() -> tuple[torch.Tensor, torch.Tensor, str]:
    gt = ROOT / "runs" / "demo" / "dataset" / "gt"
    if (gt / "albedo.exr").exists() and (gt / "normal.exr").exists():
        albedo = torch.from_numpy(read_exr(gt / "albedo.exr")[..., :3])
        normal = torch.from_numpy(read_exr(gt / "normal.exr")[..., :3])
        if normal.min() >= 0:  # stored as 0.5 n + 0.5
            normal = 2 * normal - 1
        return (albedo.float(), torch.nn.functional.normalize(normal.float(), dim=-1),
                str(gt.relative_to(ROOT)))
    rule = normal_rule(0.02, affine_metric((2.0, 2.0), (128, 128)))
    maps = procedural_maps(128, rule, seed=0)
    return (maps.albedo.float(), maps.normal.float(),
            "procedural_maps(128, normal_rule(0.02, affine_metric((2, 2), (128, 128))), 0)")


def srgb(x: torch.Tensor) -> torch.Tensor:
    return torch.from_numpy(linear_to_srgb(x.numpy()).astype(np.float32))


def lin(x: torch.Tensor) -> torch.Tensor:
    return torch.from_numpy(srgb_to_linear(x.numpy()).astype(np.float32))


def q8(x: torch.Tensor) -> torch.Tensor:
    return torch.round(x.clamp(0, 1) * 255) / 255


def z_from_xy(xy: torch.Tensor) -> torch.Tensor:
    z = (1 - (xy * xy).sum(-1, keepdim=True)).clamp_min(0).sqrt()
    return torch.nn.functional.normalize(torch.cat([xy, z], -1), dim=-1)


def driver_baselines(albedo_srgb8: np.ndarray, normal_rg8: np.ndarray):
    """The GL driver's own compressors (``None`` without a GL context)."""
    try:
        from invrender.viewer import create_gl_context
        from tests.test_compress_gl import (
            COMPRESSED_RG_RGTC2,
            COMPRESSED_RGB_S3TC_DXT1,
            RG,
            RGB,
            GLTexels,
        )

        ctx = create_gl_context("egl")
    except Exception as e:  # no GL here
        print(f"(no driver baseline: {e})")
        return None
    t = GLTexels(ctx)
    tex = t.driver_compressed(albedo_srgb8, COMPRESSED_RGB_S3TC_DXT1, RGB)
    alb = t.read(tex)[..., :3].float() / 255
    tex.release()
    tex = t.driver_compressed(np.ascontiguousarray(normal_rg8), COMPRESSED_RG_RGTC2, RG)
    rg = t.read(tex)[..., :2].float() / 255
    tex.release()
    return alb, rg, ctx.info["GL_RENDERER"]


def timed(fn, *args, **kw):
    t0 = time.perf_counter()
    out = fn(*args, **kw)
    return out, time.perf_counter() - t0


def main() -> None:
    torch.set_num_threads(1)
    albedo, normal, source = true_maps()
    H, W, _ = albedo.shape
    res: dict = {"source": source, "size": [H, W], "threads": 1}

    # ---- albedo (BC1): compress sRGB-encoded values, as GL_COMPRESSED_SRGB_S3TC_DXT1
    a_srgb = srgb(albedo)
    blocks, t_enc = timed(encode_bc1, a_srgb)
    dec_srgb = decode_bc1(blocks)
    dec = lin(dec_srgb)
    blocks_lin, _ = timed(encode_bc1, albedo)
    dec_lin = decode_bc1(blocks_lin)
    pca = lin(decode_bc1(encode_bc1(a_srgb, iterations=0, search_rounds=0)))
    rows = [
        ("8-bit sRGB (uncompressed, 24 bpp)", lin(q8(a_srgb))),
        ("BC1 of sRGB values, ours (4 bpp)", dec),
        ("BC1 of sRGB values, principal axis only", pca),
        ("BC1 of linear values, ours", dec_lin),
    ]
    n_rg = 0.5 * normal[..., :2] + 0.5
    drv = driver_baselines((q8(a_srgb) * 255).to(torch.uint8).numpy(),
                           (q8(n_rg) * 255).to(torch.uint8).numpy())
    if drv is not None:
        rows.append((f"BC1 of sRGB values, GL driver ({drv[2].split(' (')[0]})", lin(drv[0])))
    res["albedo"] = {name: {"psnr_linear_db": psnr(x, albedo),
                            "psnr_srgb_db": psnr(srgb(x), a_srgb)} for name, x in rows}
    res["albedo_encode_s"] = t_enc

    # ---- normals (BC5 x, y; z reconstructed)
    nb, t_enc5 = timed(encode_normals_bc5, normal)
    dn = decode_normals_bc5(nb)
    nrows = [
        ("RGB8 0.5n+0.5 (uncompressed, 24 bpp)", torch.nn.functional.normalize(
            2 * q8(0.5 * normal + 0.5) - 1, dim=-1)),
        ("RG8 x, y + z = √(1−x²−y²) (16 bpp)", z_from_xy(2 * q8(n_rg) - 1)),
        ("BC5 x, y + reconstructed z, ours (8 bpp)", dn),
        ("BC1 of 0.5n+0.5, ours (4 bpp)", torch.nn.functional.normalize(
            2 * decode_bc1(encode_bc1(0.5 * normal + 0.5)) - 1, dim=-1)),
    ]
    if drv is not None:
        nrows.append((f"BC5, GL driver ({drv[2].split(' (')[0]})", z_from_xy(2 * drv[1] - 1)))
    res["normals"] = {}
    for name, x in nrows:
        e = angular_error_deg(x, normal)
        res["normals"][name] = {"mean_deg": float(e.mean()), "p95_deg": float(e.quantile(0.95)),
                                "max_deg": float(e.max())}
    res["normal_encode_s"] = t_enc5

    # ---- figures
    fig = HERE / "figures"
    fig.mkdir(exist_ok=True)
    err = (dec - albedo).abs().max(-1, keepdim=True).values.expand(-1, -1, 3)
    panel = torch.cat([a_srgb, srgb(dec), (err * 16).clamp(0, 1)], 1)
    write_png(fig / "albedo_bc1.png", np.kron(panel.numpy(), np.ones((2, 2, 1))), srgb=False)
    ang = angular_error_deg(dn, normal).float()
    heat = torch.stack([(ang / 2).clamp(0, 1), (ang / 2 - 1).clamp(0, 1),
                        torch.zeros_like(ang)], -1)
    panel = torch.cat([0.5 * normal + 0.5, 0.5 * dn + 0.5, heat], 1)
    write_png(fig / "normals_bc5.png", np.kron(panel.numpy(), np.ones((2, 2, 1))), srgb=False)

    (HERE / "results.json").write_text(json.dumps(res, indent=2) + "\n")
    print(f"maps: {source}, {H}×{W}; encode (1 thread): BC1 {t_enc:.2f} s, "
          f"BC5 {t_enc5:.2f} s\n")
    print("| albedo storage | PSNR linear (dB) | PSNR sRGB (dB) |\n|---|---|---|")
    for name, v in res["albedo"].items():
        print(f"| {name} | {v['psnr_linear_db']:.2f} | {v['psnr_srgb_db']:.2f} |")
    print("\n| normal storage | mean angular error (°) | 95th percentile (°) | max (°) |")
    print("|---|---|---|---|")
    for name, v in res["normals"].items():
        print(f"| {name} | {v['mean_deg']:.3f} | {v['p95_deg']:.3f} | {v['max_deg']:.3f} |")


if __name__ == "__main__":
    main()
