"""PyTorch3D's CPU mesh rasterizer on the cases of ``bench.py`` (same meshes, cameras,
resolutions, σ, faces per pixel), in a separate environment that has PyTorch3D.

* ``hard``: ``MeshRasterizer`` forward (blur 0, 1 face per pixel, ``bin_size=0``: the
  naive CPU path, the only one PyTorch3D has on the CPU).
* ``soft``: ``MeshRenderer(MeshRasterizer(blur_radius = σ·ln(1/1e-4 − 1), 8 faces per
  pixel), SoftPhongShader)`` with per-vertex colours, forward + backward of the same
  loss as ``bench.py`` (on RGB and alpha) with respect to the vertex positions — the
  configuration the issue quotes.
* ``soft_blend``: the same rasterizer, the per-vertex colours sampled at the fragments
  and ``softmax_rgb_blend`` (no lighting): the operation ``bench.py``'s ``soft`` times.

Run with the PyTorch3D environment's Python, from the repository root:
``PYTHONPATH=. /path/to/p3d/python benchmarks/raster/pytorch3d_bench.py --out DIR``.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench import MESHES, VIEWS, make_mesh, rss_mb  # noqa: E402

SIGMA, GAMMA, K = 1e-5, 1e-4, 8


def cameras(res: int):
    """PyTorch3D cameras equal to bench.py's orbit cameras (PyTorch3D's view frame is
    the OpenGL one turned half a turn about y: +x left, looking down +z)."""
    from pytorch3d.renderer import FoVPerspectiveCameras

    from invrender.scene import orbit_cameras

    flip = np.diag([-1.0, 1.0, -1.0])
    R, T = [], []
    for c in orbit_cameras(VIEWS, 2.7, [20.0, -10.0, 40.0], res, res, 60.0):
        w2c = c.world_to_camera()
        m = flip @ w2c[:3, :3]
        R.append(m.T)  # row vectors: X_view = X_world @ R + T
        T.append(flip @ w2c[:3, 3])
    return FoVPerspectiveCameras(R=torch.tensor(np.stack(R), dtype=torch.float32),
                                 T=torch.tensor(np.stack(T), dtype=torch.float32),
                                 fov=60.0, znear=0.01, zfar=100.0)


def run_one(mode: str, mesh: str, res: int, reps: int) -> dict:
    from pytorch3d.renderer import (
        BlendParams,
        MeshRasterizer,
        MeshRenderer,
        PointLights,
        RasterizationSettings,
        SoftPhongShader,
        TexturesVertex,
    )
    from pytorch3d.renderer.blending import softmax_rgb_blend
    from pytorch3d.structures import Meshes

    verts, faces = make_mesh(mesh)
    cams = cameras(res)
    v0 = torch.tensor(verts, dtype=torch.float32)
    f = torch.tensor(faces)
    colours = torch.rand(len(verts), 3)
    base = rss_mb()
    fwd, total, extra = [], [], {}
    for _ in range(reps):
        if mode == "hard":
            meshes = Meshes([v0] * VIEWS, [f] * VIEWS)
            settings = RasterizationSettings(image_size=res, blur_radius=0.0,
                                             faces_per_pixel=1, bin_size=0)
            rast = MeshRasterizer(cameras=cams, raster_settings=settings)
            t0 = time.perf_counter()
            frags = rast(meshes)
            fwd.append(time.perf_counter() - t0)
            extra["coverage"] = float((frags.pix_to_face[..., 0] >= 0).float().mean())
            del frags
        else:
            v = v0.clone().requires_grad_(True)
            meshes = Meshes([v] * VIEWS, [f] * VIEWS,
                            textures=TexturesVertex([colours] * VIEWS))
            settings = RasterizationSettings(
                image_size=res, blur_radius=math.log(1 / 1e-4 - 1) * SIGMA,
                faces_per_pixel=K, bin_size=0)
            rasterizer = MeshRasterizer(cameras=cams, raster_settings=settings)
            blend = BlendParams(sigma=SIGMA, gamma=GAMMA, background_color=(0.0, 0.0, 0.0))
            if mode == "soft":
                renderer = MeshRenderer(rasterizer=rasterizer, shader=SoftPhongShader(
                    cameras=cams, lights=PointLights(location=[[0, 2, 3]]), blend_params=blend))
            else:
                def renderer(m, rasterizer=rasterizer, blend=blend):
                    frags = rasterizer(m)
                    return softmax_rgb_blend(m.sample_textures(frags), frags, blend)
            t0 = time.perf_counter()
            img = renderer(meshes)
            t1 = time.perf_counter()
            ((img[..., :3] - 0.5) ** 2).mean().add(img[..., 3].mean()).backward()
            t2 = time.perf_counter()
            fwd.append(t1 - t0)
            total.append(t2 - t0)
            del img, v, meshes
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out = {"mode": mode, "mesh": mesh, "faces": int(len(faces)), "res": res, "views": VIEWS,
           "threads": torch.get_num_threads(), "reps": reps, "impl": "pytorch3d",
           "fwd_ms_per_view": 1000 * min(fwd) / VIEWS, "peak_mb": peak - base, **extra}
    if total:
        out["fwd_bwd_ms_per_view"] = 1000 * min(total) / VIEWS
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--one", nargs=3, metavar=("MODE", "MESH", "RES"))
    ap.add_argument("--meshes", nargs="+", default=["quad2", "icosphere5k"])
    ap.add_argument("--res", nargs="+", type=int, default=[256])
    ap.add_argument("--modes", nargs="+", default=["hard", "soft", "soft_blend"])
    ap.add_argument("--reps", type=int, default=1)
    ap.add_argument("--timeout", type=float, default=1800.0)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.one:
        print(json.dumps(run_one(args.one[0], args.one[1], int(args.one[2]), args.reps)))
        return
    rows = []
    for mesh in args.meshes:
        for res in args.res:
            for mode in args.modes:
                cmd = [sys.executable, __file__, "--threads", str(args.threads), "--reps",
                       str(args.reps), "--one", mode, mesh, str(res)]
                t0 = time.perf_counter()
                try:
                    p = subprocess.run(cmd, capture_output=True, text=True,
                                       timeout=args.timeout)
                except subprocess.TimeoutExpired:
                    print(f"{mode} {mesh} {res}: over {args.timeout:.0f} s", flush=True)
                    continue
                if p.returncode != 0:
                    print(f"{mode} {mesh} {res}: failed\n{p.stderr[-3000:]}", flush=True)
                    continue
                row = json.loads(p.stdout.strip().splitlines()[-1])
                rows.append(row)
                print(json.dumps(row), f"({time.perf_counter() - t0:.0f} s)", flush=True)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "pytorch3d.json").write_text(json.dumps(rows, indent=1))
    assert MESHES  # the cases come from bench.py


if __name__ == "__main__":
    main()
