"""The true-map floor: how close the fit's forward model, fed the *true* maps, comes to
the Mitsuba frames of a dataset, and where the remaining error sits.

    .venv/bin/python experiments/minification/floor.py DATASET [DATASET ...] \\
        [--ss 2,4,8] [--mip linear,none] [--frames all|test] [--images OUT.png] \\
        [--shading plain|prefiltered] [--lod-bias B] [--aniso N]

For every dataset and every (supersample, lookup) pair it prints the PSNR of the
true maps (as the fit's ``psnr_*_true_maps``) and splits the squared error of the
covered pixels into groups:

- ``edge``: silhouette pixels (some sub-pixel samples miss the mesh);
- ``far``: interior pixels whose footprint covers >= 8 texels along its long axis
  (per *pixel*, i.e. ``supersample`` x the per-sample minification), ``mid`` 2-8,
  ``near`` < 2;
- ``spec``: interior pixels where the specular lobe gives more than half the radiance
  (a render with ``k_s = 0`` tells the diffuse part);
- ``away``: interior pixels with a sample whose mapped normal (nearly) faces away from
  the eye (``n · v < 0.1``: the far sides of the bevels, seen from a low camera).

``share`` is the group's part of the total squared error, ``psnr`` the PSNR inside
the group. ``--images`` writes, for the first camera of the first dataset: Mitsuba,
ours and |ours - Mitsuba| x 8 per (supersample, lookup) pair, one row each.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import torch

from invrender.data.dataset import read_dataset
from invrender.fit.forward import render_fixed
from invrender.fit.frames import build_frame_set
from invrender.io import linear_to_srgb, write_png
from invrender.mapping.frame import perturb_normal
from invrender.render.core import Kernel, texel_table
from invrender.render.visibility import occluder_for
from invrender.shading.models import Material
from invrender.shading.settings import RenderSettings, TextureFilter


def _psnr(se_sum: float, n: float) -> float:
    return float("inf") if se_sum <= 0 else -10 * math.log10(se_sum / max(n, 1))


def camera_groups(ds) -> list[list[int]]:
    by: dict[tuple, list[int]] = {}
    for i, fr in enumerate(ds.frames):
        by.setdefault(tuple(np.round(fr.camera.camera_to_world, 9).ravel()), []).append(i)
    return list(by.values())


def floor(ds, frame_ids: list[int], ss: int, mip: str, want_image: bool = False,
          kernel: Kernel | None = None, aniso: int = 16) -> dict:
    """Squared-error sums by pixel group for ``frame_ids`` (one camera at a time).

    ``kernel``: the shading kernel of :func:`~invrender.fit.forward.render_fixed`
    (None: the library's)."""
    material = ds.material
    spec = material.spec
    true = ds.load_maps([p.name for p in spec.params] + ["height", "normal"])
    size = tuple(true["normal"].shape[:2])
    mesh = ds.load_mesh()
    k_s = material.constants.get("k_s")
    diffuse_mat = (Material(material.model, {**material.constants, "k_s": 0.0})
                   if k_s is not None else None)
    settings = RenderSettings(supersample=ss,
                              texture=TextureFilter(mip=mip, max_anisotropy=aniso))
    occlusion = occluder_for(mesh, settings.shadows)  # as the fit's forward model
    tot: dict[str, list[float]] = {}
    image = None
    wanted = set(frame_ids)
    for cam_frames in camera_groups(ds):
        fids = [i for i in cam_frames if i in wanted]
        if not fids:
            continue
        fs = build_frame_set(ds, mesh, fids, size, settings, occlusion)
        b = fs.batch
        with torch.no_grad():
            table = texel_table(true, spec)
            pred = render_fixed(table, fs.fixed, material, kernel)
            diff = None
            if diffuse_mat is not None and k_s > 0:
                diff = render_fixed(table, fs.fixed, diffuse_mat, kernel)
                diff = diff * (1 - k_s)
        P = b.targets.shape[0]
        n_s = torch.bincount(b.sample_pixel, minlength=P).float()
        coverage = n_s / (ss * ss)
        g = b.uv_grad.double()
        H, W = size
        rho = torch.maximum((g[:, 0] * W) ** 2 + (g[:, 1] * H) ** 2,
                            (g[:, 2] * W) ** 2 + (g[:, 3] * H) ** 2).sqrt() * ss
        rho_px = torch.zeros(P, dtype=torch.float64).scatter_reduce_(
            0, b.sample_pixel, rho, reduce="amax")
        p, t = pred.clamp(0, 1), b.targets.clamp(0, 1)
        se = ((p - t) ** 2).mean(-1)  # [P, F]
        valid = b.frame_valid > 0
        interior = coverage >= 1 - 1e-6
        groups = {"all": torch.ones(P, dtype=torch.bool), "edge": ~interior,
                  "near": interior & (rho_px < 2), "mid": interior & (rho_px >= 2) & (rho_px < 8),
                  "far": interior & (rho_px >= 8)}
        for name, m in groups.items():
            mm = m[:, None] & valid
            acc = tot.setdefault(name, [0.0, 0.0])
            acc[0] += float(se[mm].sum())
            acc[1] += float(mm.sum())
        with torch.no_grad():  # samples whose mapped normal (nearly) faces away from the eye
            nw = perturb_normal(b.frame, fs.fixed.look_up(table)[:, -3:])
            away = ((nw * b.view_dir).sum(-1) < 0.1).float()
        grazing = torch.zeros(P).index_add_(0, b.sample_pixel, away) > 0
        mm = grazing[:, None] & interior[:, None] & valid
        acc = tot.setdefault("away", [0.0, 0.0])
        acc[0] += float(se[mm].sum())
        acc[1] += float(mm.sum())
        if diff is not None:
            specular = (pred - diff).sum(-1) > diff.sum(-1)
            mm = specular & interior[:, None] & valid
            acc = tot.setdefault("spec", [0.0, 0.0])
            acc[0] += float(se[mm].sum())
            acc[1] += float(mm.sum())
        if want_image and image is None:
            cam = ds.frames[fids[0]].camera
            ours = torch.zeros(cam.height * cam.width, 3)
            ref = torch.zeros(cam.height * cam.width, 3)
            ours[b.pixel_index] = pred[:, 0]
            ref[b.pixel_index] = b.targets[:, 0]
            image = (ref.view(cam.height, cam.width, 3).numpy(),
                     ours.view(cam.height, cam.width, 3).numpy())
    out = {"psnr": _psnr(*tot["all"])}
    for name, (s, n) in tot.items():
        out[name] = {"share": s / max(tot["all"][0], 1e-30), "pixels": n / max(tot["all"][1], 1),
                     "psnr": _psnr(s, n)}
    out["image"] = image
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("datasets", nargs="+")
    ap.add_argument("--ss", default="2,4")
    ap.add_argument("--mip", default="linear,none")
    ap.add_argument("--frames", default="test", choices=["all", "test", "train"])
    ap.add_argument("--images", default="")
    ap.add_argument("--lod-bias", type=float, default=0.0,
                    help="added to every mip level (patches the fit's mip_operator)")
    ap.add_argument("--aniso", type=int, default=16,
                    help="fit.render.texture.max_anisotropy")
    ap.add_argument("--shading", default="plain", choices=["plain", "prefiltered"],
                    help="prefiltered: keep the mean normal's length (prefilter.py)")
    a = ap.parse_args()
    rows = []
    if a.lod_bias:
        import functools

        import invrender.fit.forward as fwd

        fwd.mip_operator = functools.partial(fwd.mip_operator, lod_bias=a.lod_bias)
    print("| dataset | supersample | lookups | floor PSNR | edge share / psnr | near | mid "
          "| far | spec | away |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for k, d in enumerate(a.datasets):
        ds = read_dataset(d)
        ids = (list(range(len(ds.frames))) if a.frames == "all" else ds.split[a.frames])
        for ss in map(int, a.ss.split(",")):
            for mip in a.mip.split(","):
                fn = None
                if a.shading == "prefiltered" and mip != "none":
                    from prefilter import shade_prefiltered as fn
                r = floor(ds, ids, ss, mip, want_image=bool(a.images) and k == 0, kernel=fn,
                          aniso=a.aniso)
                cells = []
                for gname in ("edge", "near", "mid", "far", "spec", "away"):
                    g = r.get(gname)
                    cells.append("-" if g is None or g["pixels"] == 0 else
                                 f"{100 * g['share']:.0f}% of err, {100 * g['pixels']:.0f}% px,"
                                 f" {g['psnr']:.1f} dB")
                print(f"| {Path(d).parent.name}/{Path(d).name} | {ss} | {mip} | {r['psnr']:.2f} | "
                      + " | ".join(cells) + " |", flush=True)
                if r["image"] is not None:
                    rows.append((ss, mip, r["image"]))
    if a.images and rows:
        tiles = []
        for _, _, (ref, ours) in rows:
            err = np.clip(8 * np.abs(ours - ref), 0, 1)
            pad = np.ones((ref.shape[0], 4, 3))
            tiles.append(np.concatenate([linear_to_srgb(np.clip(ref, 0, 1)), pad,
                                         linear_to_srgb(np.clip(ours, 0, 1)), pad, err], 1))
        padh = np.ones((4, tiles[0].shape[1], 3))
        img = np.concatenate(sum(([t, padh] for t in tiles), [])[:-1], 0)
        write_png(Path(a.images), img, srgb=False)
        print("rows of", a.images, ":", [(ss, mip) for ss, mip, _ in rows])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
