"""What a fit writes: maps, the convergence curve, refined cameras."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np
import torch

from invrender.data.dataset import Dataset
from invrender.fit.geometry import GeometryParams
from invrender.io import write_exr, write_png, write_text
from invrender.scene.maps import encode_normal
from invrender.shading.models import ModelSpec

__all__ = ["save_maps", "write_curve", "camera_rows"]


def save_maps(out_dir: Path, maps: dict[str, torch.Tensor], spec: ModelSpec) -> None:
    """Write every map as EXR (the normal encoded as ``0.5·n + 0.5``) and a PNG preview."""
    for p in spec.params:
        m = maps[p.name].detach().cpu().numpy()
        write_exr(out_dir / f"{p.name}.exr", m)
        write_png(out_dir / f"{p.name}.png", (m - p.lo) / (p.hi - p.lo) if p.hi > p.lo
                  else m, srgb=p.srgb)
    h = maps["height"].detach().cpu().numpy()
    write_exr(out_dir / "height.exr", h)
    write_png(out_dir / "height.png", (h - h.min()) / max(float(h.max() - h.min()), 1e-9),
              srgb=False)
    n = encode_normal(maps["normal"].detach().cpu()).numpy()
    write_exr(out_dir / "normal.exr", n)
    write_png(out_dir / "normal.png", n, srgb=False)


def write_curve(path: Path, rows: list[dict]) -> None:
    """``curve.csv``: one row per step (columns: the union of the rows' keys)."""
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    for r in rows:
        w.writerow(r)
    write_text(path, buf.getvalue())


def _relative(path: Path, root: Path) -> str:
    try:
        return Path(path).relative_to(root).as_posix()
    except ValueError:
        return str(path)


def camera_rows(dataset: Dataset, groups: list[list[int]], geometry: GeometryParams
                ) -> list[dict]:
    """``cameras.json`` rows: per frame its refined ``camera_to_world``."""
    rows = []
    for k, fids in enumerate(groups):
        c2w = geometry.camera_to_world(k).detach().cpu().numpy()
        rows += [{"frame": i, "file_path": _relative(dataset.frames[i].image_path, dataset.root),
                  "transform_matrix": np.asarray(c2w).tolist()} for i in fids]
    return rows
