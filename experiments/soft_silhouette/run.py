"""Deform a sphere to match the silhouettes of a target mesh (the SoftRas demo).

A unit icosphere's vertex offsets are fitted with Adam so that its soft silhouettes
(``soft_rasterize(...).alpha``) match the target's hard silhouettes from several views,
with a soft IoU loss plus Laplacian and normal-consistency regularisers; ``σ`` is
annealed. The result is scored with the hard rasterizer: IoU of the silhouettes on the
training views and on held-out views.

Run: ``.venv/bin/python experiments/soft_silhouette/run.py`` (about a minute per target
on one thread); ``--out DIR`` writes a PNG of target / initial / fitted silhouettes.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
import trimesh

from invrender.ops.raster import rasterize
from invrender.ops.soft_raster import soft_rasterize
from invrender.scene import orbit_cameras


def target_mesh(name: str) -> trimesh.Trimesh:
    """The targets: a rotated box (flat faces, sharp corners) and a three-lobed blob
    (smooth, with concave saddles between the lobes)."""
    if name == "box":
        m = trimesh.creation.box(extents=(1.5, 0.9, 1.15))
        m.apply_transform(trimesh.transformations.euler_matrix(0.4, 0.7, 0.2))
        return m
    if name == "blob":
        m = trimesh.creation.icosphere(subdivisions=4)
        p = m.vertices
        lobes = np.array([[1.0, 0.2, 0.0], [-0.5, 0.3, 0.85], [-0.5, -0.4, -0.8]])
        lobes /= np.linalg.norm(lobes, axis=1, keepdims=True)
        r = 0.62 + 0.55 * np.exp(-6.0 * (1 - p @ lobes.T)).sum(1)
        return trimesh.Trimesh(p * r[:, None], m.faces, process=False)
    raise ValueError(f"unknown target {name!r} (box, blob)")


def clip_of(pos: torch.Tensor, mats: torch.Tensor) -> torch.Tensor:
    """``[V, 3]`` world positions → ``[B, V, 4]`` clip coordinates."""
    ph = torch.cat([pos, torch.ones(len(pos), 1, dtype=pos.dtype)], 1)
    return torch.einsum("vj,bij->bvi", ph, mats)


def neighbours(faces: np.ndarray, n: int) -> torch.Tensor:
    """Sparse uniform-Laplacian operator ``L = I − D⁻¹A`` of the mesh graph."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.unique(np.sort(e, 1), axis=0)
    e = np.concatenate([e, e[:, ::-1]])
    deg = np.bincount(e[:, 0], minlength=n).astype(np.float64)
    rows = np.concatenate([np.arange(n), e[:, 0]])
    cols = np.concatenate([np.arange(n), e[:, 1]])
    vals = np.concatenate([np.ones(n), -1.0 / deg[e[:, 0]]])
    return torch.sparse_coo_tensor(np.stack([rows, cols]), vals, (n, n),
                                   check_invariants=True).float().coalesce()


def normal_consistency(pos: torch.Tensor, faces: torch.Tensor, pairs: torch.Tensor):
    """Mean ``1 − cos`` between the normals of faces sharing an edge."""
    n = torch.linalg.cross(pos[faces[:, 1]] - pos[faces[:, 0]],
                           pos[faces[:, 2]] - pos[faces[:, 0]])
    n = torch.nn.functional.normalize(n, dim=-1)
    return (1 - (n[pairs[:, 0]] * n[pairs[:, 1]]).sum(-1)).mean()


def face_pairs(faces: np.ndarray) -> torch.Tensor:
    """Pairs of faces that share an edge (closed manifold mesh)."""
    edges = {}
    for f, tri in enumerate(faces):
        for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
            edges.setdefault((min(a, b), max(a, b)), []).append(f)
    return torch.tensor([v for v in edges.values() if len(v) == 2])


def silhouettes(pos: torch.Tensor, faces: torch.Tensor, mats: torch.Tensor, res: int):
    return rasterize(clip_of(pos.double(), mats.double()), faces, (res, res)).mask


def iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Per-view IoU of ``[B, H, W]`` bool masks."""
    return (a & b).sum((1, 2)).float() / (a | b).sum((1, 2)).clamp_min(1).float()


def fit(name: str, steps: int, res: int, views: int, seed: int, w_lap: float = 10.0,
        w_nc: float = 0.1, log_every: int = 50):
    torch.manual_seed(seed)
    target = target_mesh(name)
    t_pos = torch.tensor(target.vertices)
    t_faces = torch.tensor(np.asarray(target.faces))
    train = orbit_cameras(views, 3.2, [25.0, -15.0, 50.0, 5.0], res, res, 45.0)
    held = orbit_cameras(8, 3.2, [40.0, -35.0, 0.0], 2 * res, 2 * res, 45.0,
                         azimuth_offset_deg=17.0)
    mats = torch.tensor(np.stack([c.world_to_clip() for c in train])).float()
    mats_h = torch.tensor(np.stack([c.world_to_clip() for c in held]))
    mats_t2 = torch.tensor(np.stack([c.scaled(2).world_to_clip() for c in train]))
    goal = silhouettes(t_pos, t_faces, mats, res).float()

    src = trimesh.creation.icosphere(subdivisions=3)
    base = torch.tensor(src.vertices, dtype=torch.float32)
    faces = torch.tensor(np.asarray(src.faces))
    lap = neighbours(np.asarray(src.faces), len(base))
    pairs = face_pairs(np.asarray(src.faces))
    offset = torch.zeros_like(base, requires_grad=True)
    opt = torch.optim.Adam([offset], lr=0.01, betas=(0.5, 0.99))
    sigma0, sigma1 = 3e-4, 2e-5  # NDC² at 64²-ish images: ~1.5 px → 0.4 px of blur
    history = []
    t0 = time.perf_counter()
    for step in range(steps):
        frac = step / max(steps - 1, 1)
        sigma = sigma0 * (sigma1 / sigma0) ** frac
        pos = base + offset
        soft = soft_rasterize(clip_of(pos, mats), faces, (res, res), sigma=sigma,
                              faces_per_pixel=6)
        a = soft.alpha
        inter = (a * goal).sum((1, 2))
        union = (a + goal - a * goal).sum((1, 2))
        loss_iou = (1 - inter / union).mean()
        loss_lap = (torch.sparse.mm(lap, offset) ** 2).sum(1).mean()  # smooth deformation
        loss_nc = normal_consistency(pos, faces, pairs)
        loss = loss_iou + w_lap * loss_lap + w_nc * loss_nc
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % log_every == 0 or step == steps - 1:
            rec = {"step": step, "sigma": sigma, "soft_iou_loss": loss_iou.item(),
                   "laplacian": loss_lap.item(), "normal_consistency": loss_nc.item()}
            history.append(rec)
            print(f"[{name}] step {step:4d} σ={sigma:.1e} 1-softIoU={rec['soft_iou_loss']:.4f} "
                  f"lap={rec['laplacian']:.2e} nc={rec['normal_consistency']:.4f}", flush=True)
    seconds = time.perf_counter() - t0
    with torch.no_grad():
        pos = (base + offset).double()
        res2 = 2 * res
        score = {
            "train_iou": iou(silhouettes(pos, faces, mats_t2, res2),
                             silhouettes(t_pos, t_faces, mats_t2, res2)),
            "heldout_iou": iou(silhouettes(pos, faces, mats_h, res2),
                               silhouettes(t_pos, t_faces, mats_h, res2)),
            "initial_heldout_iou": iou(silhouettes(base.double(), faces, mats_h, res2),
                                       silhouettes(t_pos, t_faces, mats_h, res2)),
        }
    return {"target": name, "steps": steps, "train_res": res, "train_views": views,
            "w_laplacian": w_lap, "w_normal_consistency": w_nc,
            "faces": int(faces.shape[0]), "seconds": seconds,
            "seconds_per_step": seconds / steps,
            **{k: float(v.mean()) for k, v in score.items()},
            "heldout_iou_min": float(score["heldout_iou"].min()),
            "history": history}, (pos, faces, t_pos, t_faces, mats_h, res2)


def save_png(path: Path, results) -> None:
    from PIL import Image

    rows = []
    for _, (pos, faces, t_pos, t_faces, mats_h, res2) in results:
        tgt = silhouettes(t_pos, t_faces, mats_h[:4], res2)
        got = silhouettes(pos, faces, mats_h[:4], res2)
        # White: both, red: target only, blue: fit only (4 held-out views per row).
        img = torch.stack([tgt, got & tgt, got], -1).float()
        rows.append(torch.cat(list(img), 1))
    arr = (torch.cat(rows, 0).numpy() * 255).astype(np.uint8)
    Image.fromarray(arr).save(path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets", nargs="+", default=["box", "blob"])
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--res", type=int, default=64)
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--w-lap", type=float, default=10.0, help="Laplacian weight")
    ap.add_argument("--w-nc", type=float, default=0.1, help="normal-consistency weight")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    results = [fit(t, args.steps, args.res, args.views, args.seed, args.w_lap, args.w_nc)
               for t in args.targets]
    for r, _ in results:
        print(json.dumps({k: v for k, v in r.items() if k != "history"}))
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "results.json").write_text(json.dumps([r for r, _ in results], indent=1))
        save_png(args.out / "silhouettes.png", results)
    assert all(math.isfinite(r["heldout_iou"]) for r, _ in results)


if __name__ == "__main__":
    main()
