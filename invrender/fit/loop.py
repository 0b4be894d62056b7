"""The deferred fit: rasterize each camera once, then optimise the maps with Adam.

All frames seen from one camera share that camera's G-buffer (the geometry and the
cameras are fixed, so nothing is re-rasterized during the fit).
"""

from __future__ import annotations

import csv
import io
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from invrender.config import FitConfig
from invrender.data.dataset import Dataset
from invrender.errors import InvrenderError
from invrender.fit.forward import (
    FixedShading,
    SampleBatch,
    build_gbuffer,
    make_batch,
    prepare_fixed,
    render_fixed,
    shade_fixed_samples,
    stack_maps,
)
from invrender.fit.losses import image_loss
from invrender.fit.metrics import map_errors
from invrender.fit.params import MaterialParams, laplacian_penalty
from invrender.io import atomic_path, write_exr, write_json, write_png, write_text
from invrender.scene.maps import MaterialMaps, encode_normal
from invrender.scene.mesh import Mesh


def _camera_key(cam) -> tuple:
    return (tuple(np.round(cam.camera_to_world, 9).ravel()), cam.width, cam.height,
            round(cam.fl_x, 6), round(cam.fl_y, 6), round(cam.cx, 6), round(cam.cy, 6))


@dataclass
class FrameSet:
    """Frames of a split, grouped by camera (each camera rasterized once) and flattened
    into one :class:`SampleBatch` with its :class:`FixedShading`."""

    batch: SampleBatch
    fixed: FixedShading
    cameras: int

    @property
    def frames(self) -> int:
        return int(sum(1 for cam in self.batch.frame_ids for i in cam if i >= 0))


def build_frame_set(dataset: Dataset, mesh: Mesh, frame_ids: list[int], supersample: int,
                    map_size: tuple[int, int]) -> FrameSet | None:
    """Rasterize each distinct camera of ``frame_ids`` once and load the images."""
    if not frame_ids:
        return None
    by_cam: dict[tuple, list[int]] = {}
    for i in frame_ids:
        by_cam.setdefault(_camera_key(dataset.frames[i].camera), []).append(i)
    gbs, ids, lights, targets = [], [], [], []
    for fids in by_cam.values():
        gbs.append(build_gbuffer(mesh, dataset.frames[fids[0]].camera, supersample))
        ids.append(fids)
        lights.append([dataset.frames[i].lights for i in fids])
        targets.append(torch.stack([torch.from_numpy(dataset.load_image(i)).reshape(-1, 3)
                                    for i in fids]))
    batch = make_batch(gbs, ids, lights, targets)
    return FrameSet(batch, prepare_fixed(batch, map_size), len(gbs))


def masked_psnr(pred: torch.Tensor, fs: FrameSet) -> float:
    """PSNR (clip to [0, 1], peak 1) over the covered pixels of every real frame."""
    p = pred.clamp(0, 1)
    t = fs.batch.targets.clamp(0, 1)
    valid = fs.batch.frame_valid
    mse = float((((p - t) ** 2).mean(-1) * valid).sum() / valid.sum())
    return float("inf") if mse <= 0 else -10 * math.log10(mse)


def constrained_texels(fs: FrameSet, true: MaterialMaps, material: dict,
                       threshold: float = 0.1) -> torch.Tensor:
    """``[R, R]`` bool: texels where, in some frame, the specular term is at least
    ``threshold`` of a sample's radiance (some frame shows their highlight), i.e. where
    the roughness is observable at all."""
    R_h, R_w = true.roughness.shape[:2]
    k_s = float(material.get("k_s", 0.0))
    if k_s == 0:
        return torch.zeros(R_h, R_w, dtype=torch.bool)
    fx = fs.fixed
    with torch.no_grad():
        tex = fx.lookup(stack_maps(true.albedo, true.roughness, true.normal))
        args = (fx.tangent, fx.bitangent, fx.normal, fx.view_dir, fx.light_dir,
                fx.light_scale, fx.frames, fx.lights, material["model"])
        full = shade_fixed_samples(tex, *args, k_s).view(-1, fx.frames, 3).sum(-1)
        diff = shade_fixed_samples(tex, *args, 0.0).view(-1, fx.frames, 3).sum(-1)
        frac = ((full - (1 - k_s) * diff) / full.clamp_min(1e-8)).amax(1)
        uv = fs.batch.uv
        col = (uv[:, 0] * R_w).long().clamp(0, R_w - 1)
        row = (uv[:, 1] * R_h).long().clamp(0, R_h - 1)
        best = torch.zeros(R_h * R_w).scatter_reduce_(0, row * R_w + col, frac, reduce="amax")
    return best.view(R_h, R_w) >= threshold


def _lr_at(step: int, total: int, lr: float, final: float) -> float:
    if total <= 1:
        return lr
    t = step / (total - 1)
    return lr * (final + (1 - final) * 0.5 * (1 + math.cos(math.pi * t)))


def save_maps(out_dir: Path, maps: MaterialMaps) -> None:
    """Write the maps as EXR (normal encoded as ``0.5·n + 0.5``) and PNG previews."""
    m = maps.detach()
    write_exr(out_dir / "albedo.exr", m.albedo.numpy())
    write_exr(out_dir / "roughness.exr", m.roughness.numpy())
    write_exr(out_dir / "height.exr", m.height.numpy())
    write_exr(out_dir / "normal.exr", encode_normal(m.normal).numpy())
    write_png(out_dir / "albedo.png", m.albedo.numpy(), srgb=True)
    write_png(out_dir / "roughness.png", m.roughness.numpy(), srgb=False)
    h = m.height.numpy()
    write_png(out_dir / "height.png", (h - h.min()) / max(float(h.max() - h.min()), 1e-9),
              srgb=False)
    write_png(out_dir / "normal.png", encode_normal(m.normal).numpy(), srgb=False)


class Fitter:
    """Fits maps to a dataset; writes ``maps/``, ``metrics.json``, ``curve.csv`` and
    ``checkpoints/`` under ``out_dir``."""

    def __init__(self, dataset: Dataset, cfg: FitConfig, out_dir: Path,
                 resolution: tuple[int, int] | None = None):
        self.dataset = dataset
        self.cfg = cfg
        self.out_dir = Path(out_dir)
        self.mesh = dataset.load_mesh()
        self.material = dict(dataset.material)
        self.true = dataset.load_true_maps()
        if resolution is None:
            if cfg.map_resolution > 0:
                resolution = (cfg.map_resolution, cfg.map_resolution)
            elif self.true is not None:
                resolution = tuple(self.true.albedo.shape[:2])
            else:
                resolution = (256, 256)
        if self.true is not None and tuple(self.true.albedo.shape[:2]) != tuple(resolution):
            self.true = None  # map errors need the true maps' resolution; images still score
        self.resolution = resolution
        uv_scale = self.mesh.uv_scale()
        hs = dataset.height_scale
        if hs <= 0:  # no declared height: fit one at a nominal scale for the normal map
            hs = 0.01 * max(uv_scale)
        self.height_scale = hs
        self.uv_scale = uv_scale
        torch.manual_seed(cfg.seed)
        self.params = MaterialParams(resolution, cfg.pyramid_levels, hs, uv_scale,
                                     cfg.albedo_init, cfg.roughness_init)
        self.opt = torch.optim.Adam([
            {"params": list(self.params.albedo.parameters()), "factor": 1.0},
            {"params": list(self.params.height.parameters()), "factor": 1.0},
            {"params": list(self.params.roughness.parameters()),
             "factor": cfg.roughness_lr_factor, "delay": cfg.roughness_delay},
        ], lr=cfg.lr)
        self.step = 0
        self.elapsed = 0.0
        self.curve_rows: list[dict] = []
        t0 = time.perf_counter()
        self.train = build_frame_set(dataset, self.mesh, dataset.split["train"],
                                     cfg.supersample, resolution)
        self.test = build_frame_set(dataset, self.mesh, dataset.split["test"],
                                    cfg.supersample, resolution)
        self.setup_seconds = time.perf_counter() - t0
        self.constrained = (constrained_texels(self.train, self.true, self.material)
                            if self.true is not None else None)
        self.shade_fn = shade_fixed_samples
        if cfg.compile:
            self.shade_fn = _compiled_shading()

    # -- checkpoints ---------------------------------------------------------------
    @property
    def checkpoint_path(self) -> Path:
        return self.out_dir / "checkpoints" / "last.pt"

    def save_checkpoint(self) -> None:
        state = {"step": self.step, "elapsed": self.elapsed, "params": self.params.state_dict(),
                 "opt": self.opt.state_dict(), "curve": self.curve_rows}
        with atomic_path(self.checkpoint_path) as tmp:
            torch.save(state, tmp)

    def load_checkpoint(self) -> bool:
        if not self.checkpoint_path.is_file():
            return False
        try:
            state = torch.load(self.checkpoint_path, weights_only=False)
            self.params.load_state_dict(state["params"])
            self.opt.load_state_dict(state["opt"])
        except Exception as e:
            raise InvrenderError(f"cannot resume from {self.checkpoint_path} ({e}); "
                                 "start again with --overwrite") from None
        self.step = int(state["step"])
        self.elapsed = float(state["elapsed"])
        self.curve_rows = list(state["curve"])
        return True

    # -- optimisation ---------------------------------------------------------------
    def render(self, fs: FrameSet, maps: MaterialMaps) -> torch.Tensor:
        """``[P, F, 3]`` radiance of a frame set's covered pixels."""
        return render_fixed(stack_maps(maps.albedo, maps.roughness, maps.normal), fs.fixed,
                            self.material, self.shade_fn)

    def loss(self, maps: MaterialMaps) -> torch.Tensor:
        cfg = self.cfg
        fs = self.train
        pred = self.render(fs, maps)
        valid = fs.batch.frame_valid[..., None]
        per = image_loss(pred, fs.batch.targets, cfg.loss, cfg.loss_scale, reduce=False)
        loss = (per * valid).sum() / (valid.sum() * 3)
        if cfg.height_smoothness > 0:
            loss = loss + cfg.height_smoothness * laplacian_penalty(maps.height)
        return loss

    def evaluate(self, with_images: bool = True) -> dict:
        with torch.no_grad():
            maps = self.params()
            out: dict = {}
            if self.true is not None:
                out.update(map_errors(maps, self.true, self.constrained, self.height_scale))
            if with_images:
                for name, fs in (("train", self.train), ("test", self.test)):
                    if fs is not None:
                        out[f"psnr_{name}"] = masked_psnr(self.render(fs, maps), fs)
        return out

    def run(self, resume: bool = False, progress: bool = True) -> dict:
        cfg = self.cfg
        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)
        if resume and self.load_checkpoint():
            print(f"[fit] resumed at step {self.step}/{cfg.steps}")
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=cfg.steps, initial=self.step, desc="fit", unit="step",
                       dynamic_ncols=True, mininterval=1.0)
        while self.step < cfg.steps:
            t0 = time.perf_counter()
            for group in self.opt.param_groups:
                held = self.step < group.get("delay", 0.0) * cfg.steps
                group["lr"] = 0.0 if held else group["factor"] * _lr_at(
                    self.step, cfg.steps, cfg.lr, cfg.lr_final_factor)
            self.opt.zero_grad(set_to_none=True)
            maps = self.params()
            loss = self.loss(maps)
            if not torch.isfinite(loss):
                raise InvrenderError(f"the loss became {float(loss)} at step {self.step}; "
                                     "lower fit.lr or check the dataset images")
            loss.backward()
            self.opt.step()
            self.step += 1
            self.elapsed += time.perf_counter() - t0
            row = {"step": self.step, "seconds": round(self.elapsed, 3),
                   "loss": float(loss.detach())}
            if self.step % cfg.eval_every == 0 or self.step == cfg.steps:
                row.update(self.evaluate(with_images=False))
            self.curve_rows.append(row)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{float(loss.detach()):.5f}")
            if self.step % cfg.checkpoint_every == 0 or self.step == cfg.steps:
                self.save_checkpoint()
                self.write_curve()
        if bar is not None:
            bar.close()
        return self.finish()

    def write_curve(self) -> None:
        keys: list[str] = []
        for r in self.curve_rows:
            keys += [k for k in r if k not in keys]
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=keys)
        w.writeheader()
        for r in self.curve_rows:
            w.writerow(r)
        write_text(self.out_dir / "curve.csv", buf.getvalue())

    def finish(self) -> dict:
        maps = self.params().detach()
        save_maps(self.out_dir / "maps", maps)
        metrics = self.evaluate(with_images=True)
        if self.true is not None:
            floor = {}
            with torch.no_grad():
                for name, fs in (("train", self.train), ("test", self.test)):
                    if fs is not None:
                        floor[f"psnr_{name}_true_maps"] = masked_psnr(
                            self.render(fs, self.true), fs)
            metrics.update(floor)
        metrics.update({
            "steps": self.step,
            "fit_seconds": round(self.elapsed, 2),
            "seconds_per_step": round(self.elapsed / max(self.step, 1), 4),
            "setup_seconds": round(self.setup_seconds, 2),
            "train_frames": self.train.frames,
            "test_frames": self.test.frames if self.test is not None else 0,
            "cameras_rasterized": self.train.cameras + (
                self.test.cameras if self.test is not None else 0),
            "shaded_samples_per_step": self.train.batch.num_samples * self.train.fixed.frames,
            "compiled": self.shade_fn is not shade_fixed_samples,
            "resolution": list(self.resolution),
            "height_scale": self.height_scale,
            "uv_scale": list(self.uv_scale),
            "threads": torch.get_num_threads(),
        })
        if self.constrained is not None:
            write_png(self.out_dir / "maps" / "constrained.png",
                      self.constrained.float().numpy(), srgb=False)
        write_json(self.out_dir / "metrics.json", metrics)
        self.write_curve()
        return metrics


def _compiled_shading():
    """``shade_fixed_samples`` compiled with Inductor, or the eager function when
    compilation is unavailable (the first call compiles; failures fall back)."""
    try:
        compiled = torch.compile(shade_fixed_samples, dynamic=False)
    except Exception:  # no compiler back end on this platform
        return shade_fixed_samples
    state = {"fn": compiled}

    def call(*args):
        try:
            return state["fn"](*args)
        except Exception as e:  # a failing C++ toolchain surfaces at the first call
            if state["fn"] is shade_fixed_samples:
                raise
            print(f"[fit] torch.compile failed ({type(e).__name__}); running eager")
            state["fn"] = shade_fixed_samples
            return shade_fixed_samples(*args)

    return call
