"""Rasterizer benchmark: hard forward and soft forward(+backward), ms per view and memory.

Each (mesh, resolution, mode) runs in a fresh subprocess so that its peak resident
memory can be read (``ru_maxrss`` minus the resident size once the mesh, cameras and
clip coordinates are built). 8 views around the mesh (the PyTorch3D tutorial's
distance 2.7 and 60° field of view), float32 clip coordinates, one thread by default.

* ``hard``: ``rasterize`` (triangle ids, perspective-correct barycentrics, depth and
  their screen derivatives), no culling.
* ``soft``: ``soft_rasterize`` (σ = 1e-5, γ = 1e-4, 8 faces per pixel) + ``soft_aggregate``
  of per-vertex colours, then ``backward`` of a loss on the colour and the silhouette.

Run: ``.venv/bin/python benchmarks/raster/bench.py [--threads 1] [--out DIR]``; a
single case: ``--one hard icosphere5k 256``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

MESHES = {"quad2": 2, "icosphere5k": 5120, "torus100k": 100_000, "torus1m": 1_000_000}
VIEWS = 8


def make_mesh(name: str) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices [V, 3], faces [F, 3])``, all about unit size around the origin."""
    import trimesh

    if name == "quad2":
        v = np.array([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0]])
        return v, np.array([[0, 1, 2], [0, 2, 3]])
    if name == "icosphere5k":
        m = trimesh.creation.icosphere(subdivisions=4)
        return np.asarray(m.vertices), np.asarray(m.faces)
    sections = {"torus100k": (250, 200), "torus1m": (1000, 500)}[name]
    m = trimesh.creation.torus(major_radius=0.8, minor_radius=0.35,
                               major_sections=sections[0], minor_sections=sections[1])
    return np.asarray(m.vertices), np.asarray(m.faces)


def clip_coords(verts: np.ndarray, res: int) -> torch.Tensor:
    from invrender.scene import orbit_cameras

    cams = orbit_cameras(VIEWS, 2.7, [20.0, -10.0, 40.0], res, res, 60.0)
    vh = np.concatenate([verts, np.ones((len(verts), 1))], 1)
    return torch.tensor(np.stack([vh @ c.world_to_clip().T for c in cams]), dtype=torch.float32)


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def run_one(mode: str, mesh: str, res: int, reps: int) -> dict:
    from invrender.ops.raster import rasterize
    from invrender.ops.soft_raster import soft_aggregate, soft_rasterize

    verts, faces = make_mesh(mesh)
    clip0 = clip_coords(verts, res)
    tris = torch.tensor(faces)
    colours = torch.rand(len(verts), 3)
    base = rss_mb()
    fwd, total, extra = [], [], {}
    for _ in range(reps):
        if mode == "hard":
            t0 = time.perf_counter()
            r = rasterize(clip0, tris, (res, res))
            fwd.append(time.perf_counter() - t0)
            extra["coverage"] = float(r.mask.float().mean())
            del r
        else:
            clip = clip0.clone().requires_grad_(True)
            t0 = time.perf_counter()
            soft = soft_rasterize(clip, tris, (res, res), sigma=1e-5, gamma=1e-4,
                                  faces_per_pixel=8)
            rgb = soft_aggregate(colours, soft, tris)
            t1 = time.perf_counter()
            ((rgb - 0.5) ** 2).mean().add(soft.alpha.mean()).backward()
            t2 = time.perf_counter()
            fwd.append(t1 - t0)
            total.append(t2 - t0)
            extra["slots_filled"] = float((soft.face_ids >= 0).float().mean())
            del soft, rgb, clip
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out = {"mode": mode, "mesh": mesh, "faces": int(len(faces)), "res": res, "views": VIEWS,
           "threads": torch.get_num_threads(), "reps": reps,
           "fwd_ms_per_view": 1000 * min(fwd) / VIEWS, "peak_mb": peak - base, **extra}
    if total:
        out["fwd_bwd_ms_per_view"] = 1000 * min(total) / VIEWS
    return out


def reps_for(mesh: str, res: int, mode: str) -> int:
    work = MESHES[mesh] * (4 if mode == "soft" else 1) + res * res * 8
    return 5 if work < 2e6 else (2 if work < 2e7 else 1)


def table(rows: list[dict]) -> str:
    """Markdown table of the results."""
    lines = ["| mesh | faces | res | hard fwd ms/view | hard peak MB | soft fwd ms/view | "
             "soft fwd+bwd ms/view | soft peak MB |", "|---|---|---|---|---|---|---|---|"]
    by = {(r["mesh"], r["res"], r["mode"]): r for r in rows}
    for mesh in MESHES:
        for res in (256, 512):
            h, s = by.get((mesh, res, "hard")), by.get((mesh, res, "soft"))
            if h is None and s is None:
                continue

            def f(d, k, fmt="{:.1f}"):
                return fmt.format(d[k]) if d is not None and k in d else "—"

            lines.append(f"| {mesh} | {MESHES[mesh]:,} | {res}² | {f(h, 'fwd_ms_per_view')} | "
                         f"{f(h, 'peak_mb', '{:.0f}')} | {f(s, 'fwd_ms_per_view')} | "
                         f"{f(s, 'fwd_bwd_ms_per_view')} | {f(s, 'peak_mb', '{:.0f}')} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--one", nargs=3, metavar=("MODE", "MESH", "RES"))
    ap.add_argument("--meshes", nargs="+", default=list(MESHES))
    ap.add_argument("--res", nargs="+", type=int, default=[256, 512])
    ap.add_argument("--modes", nargs="+", default=["hard", "soft"])
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.one:
        mode, mesh, res = args.one[0], args.one[1], int(args.one[2])
        print(json.dumps(run_one(mode, mesh, res, reps_for(mesh, res, mode))))
        return
    rows = []
    for mesh in args.meshes:
        for res in args.res:
            for mode in args.modes:
                cmd = [sys.executable, __file__, "--threads", str(args.threads), "--one", mode,
                       mesh, str(res)]
                t0 = time.perf_counter()
                p = subprocess.run(cmd, capture_output=True, text=True)
                if p.returncode != 0:
                    print(f"{mode} {mesh} {res}: failed\n{p.stderr[-2000:]}", file=sys.stderr)
                    continue
                row = json.loads(p.stdout.strip().splitlines()[-1])
                rows.append(row)
                print(json.dumps(row), f"({time.perf_counter() - t0:.0f} s)", flush=True)
    print(table(rows))
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "results.json").write_text(json.dumps(rows, indent=1))
        (args.out / "table.md").write_text(table(rows) + "\n")
    assert all(math.isfinite(r["fwd_ms_per_view"]) for r in rows)


if __name__ == "__main__":
    main()
