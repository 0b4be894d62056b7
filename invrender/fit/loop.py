"""The deferred fit: rasterize each camera once, then optimise the maps with Adam.

All frames seen from one camera share that camera's G-buffer. With the geometry and
the cameras fixed (the default) nothing is re-rasterized during the fit; with
``fit.refine_cameras`` or ``fit.refine_vertices`` every step rasterizes the train
cameras again (:mod:`invrender.fit.geometry`).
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
    DEFAULT_TEXTURE,
    FixedShading,
    SampleBatch,
    TextureFilter,
    build_gbuffer,
    make_batch,
    prepare_fixed,
    render_fixed,
    shade_fixed_samples,
    stack_maps,
)
from invrender.fit.geometry import (
    GeometryParams,
    ViewTarget,
    render_view,
    soft_silhouette,
    texel_levels,
)
from invrender.fit.losses import image_loss
from invrender.fit.metrics import map_errors
from invrender.fit.params import MaterialParams, laplacian_penalty
from invrender.io import atomic_path, write_exr, write_json, write_png, write_text
from invrender.scene.maps import encode_normal
from invrender.scene.mesh import Mesh, save_obj
from invrender.shading.models import ModelSpec, get_model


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
    groups: list[list[int]]  # per camera, its dataset frame indices
    coverage: list[torch.Tensor]  # per camera ``[H·W]`` at the start
    images: list[torch.Tensor] | None = None  # per camera ``[F, H·W, 3]`` if kept

    @property
    def frames(self) -> int:
        return int(sum(1 for cam in self.batch.frame_ids for i in cam if i >= 0))


def group_by_camera(dataset: Dataset, frame_ids: list[int]) -> list[list[int]]:
    """``frame_ids`` grouped by their camera (first-seen order)."""
    by_cam: dict[tuple, list[int]] = {}
    for i in frame_ids:
        by_cam.setdefault(_camera_key(dataset.frames[i].camera), []).append(i)
    return list(by_cam.values())


def build_views(dataset: Dataset, fs: FrameSet, first_index: int) -> list[ViewTarget]:
    """The re-rasterizing path's cameras of a frame set built with ``keep_images``: per
    camera, its images, the loss mask (pixels fully covered at the start) and the
    dataset's silhouette where a frame has one."""
    assert fs.images is not None
    views = []
    for k, fids in enumerate(fs.groups):
        mask = next((m for m in (dataset.load_mask(i) for i in fids) if m is not None), None)
        views.append(ViewTarget(dataset.frames[fids[0]].camera, first_index + k,
                                [dataset.frames[i].lights for i in fids], fs.images[k],
                                fs.coverage[k] >= 1.0 - 1e-6,
                                None if mask is None else torch.from_numpy(mask).double()))
    return views


def build_frame_set(dataset: Dataset, mesh: Mesh, frame_ids: list[int], supersample: int,
                    map_size: tuple[int, int], light_samples: int = 16,
                    texture: TextureFilter = DEFAULT_TEXTURE, ambient_samples: int = 256,
                    keep_images: bool = False) -> FrameSet | None:
    """Rasterize each distinct camera of ``frame_ids`` once and load the images (kept
    whole, per camera, with ``keep_images``: the re-rasterizing path needs them)."""
    if not frame_ids:
        return None
    gbs, ids, lights, targets = [], [], [], []
    groups = group_by_camera(dataset, frame_ids)
    for fids in groups:
        gbs.append(build_gbuffer(mesh, dataset.frames[fids[0]].camera, supersample))
        ids.append(fids)
        lights.append([dataset.frames[i].lights for i in fids])
        targets.append(torch.stack([torch.from_numpy(dataset.load_image(i)).reshape(-1, 3)
                                    for i in fids]))
    batch = make_batch(gbs, ids, lights, targets)
    return FrameSet(batch, prepare_fixed(batch, map_size, texture, light_samples,
                                         ambient_samples), len(gbs), groups,
                    [gb.coverage for gb in gbs], targets if keep_images else None)


def masked_psnr(pred: torch.Tensor, fs: FrameSet) -> float:
    """PSNR (clip to [0, 1], peak 1) over the covered pixels of every real frame."""
    p = pred.clamp(0, 1)
    t = fs.batch.targets.clamp(0, 1)
    valid = fs.batch.frame_valid
    mse = float((((p - t) ** 2).mean(-1) * valid).sum() / valid.sum())
    return float("inf") if mse <= 0 else -10 * math.log10(mse)


def constrained_texels(fs: FrameSet, true: dict[str, torch.Tensor], material: dict,
                       step: float = 0.05, threshold: float = 0.01) -> torch.Tensor:
    """``[R, R]`` bool: texels whose lobe parameters (roughness, shininess, ...) the
    train frames constrain: in some frame, moving every lobe parameter by ``step`` of
    its range changes a sample's radiance by at least ``threshold`` (relative). Where
    no frame shows a texel's highlight this is false: the images say nothing about
    its lobe. A model without lobe parameters constrains nothing."""
    spec = get_model(material["model"])
    R_h, R_w = true["normal"].shape[:2]
    if not any(p.lobe for p in spec.params):
        return torch.zeros(R_h, R_w, dtype=torch.bool)
    fx = fs.fixed
    constants = spec.resolve_constants(material)
    args = (fx.tangent, fx.bitangent, fx.normal, fx.view_dir, fx.light_dir, fx.light_scale,
            fx.frames, fx.lights, spec.name, constants)
    with torch.no_grad():
        base = shade_fixed_samples(fx.look_up(stack_maps(true, spec)), *args)
        base = base.view(-1, fx.frames, 3).sum(-1)
        change = torch.zeros_like(base)
        for sign in (-1.0, 1.0):
            moved = dict(true)
            for p in spec.params:
                if p.lobe:
                    moved[p.name] = (true[p.name] + sign * step * (p.hi - p.lo)).clamp(
                        p.lo, p.hi)
            other = shade_fixed_samples(fx.look_up(stack_maps(moved, spec)), *args)
            other = other.view(-1, fx.frames, 3).sum(-1)
            change = torch.maximum(change, (other - base).abs())
        frac = (change / base.clamp_min(1e-8)).amax(1)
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


def save_maps(out_dir: Path, maps: dict[str, torch.Tensor], spec: ModelSpec) -> None:
    """Write every map as EXR (the normal encoded as ``0.5·n + 0.5``) and a PNG preview."""
    for p in spec.params:
        m = maps[p.name].detach().numpy()
        write_exr(out_dir / f"{p.name}.exr", m)
        write_png(out_dir / f"{p.name}.png", (m - p.lo) / (p.hi - p.lo) if p.hi > p.lo
                  else m, srgb=p.srgb)
    h = maps["height"].detach().numpy()
    write_exr(out_dir / "height.exr", h)
    write_png(out_dir / "height.png", (h - h.min()) / max(float(h.max() - h.min()), 1e-9),
              srgb=False)
    n = encode_normal(maps["normal"].detach()).numpy()
    write_exr(out_dir / "normal.exr", n)
    write_png(out_dir / "normal.png", n, srgb=False)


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
        try:
            self.spec = get_model(self.material.get("model", "lambert_ggx"))
            self.spec.resolve_constants(self.material)
        except KeyError as e:
            raise InvrenderError(f"{dataset.root}: {e.args[0]}") from None
        names = [p.name for p in self.spec.params] + ["height", "normal"]
        self.true = dataset.load_maps(names)
        if resolution is None:
            if cfg.map_resolution > 0:
                resolution = (cfg.map_resolution, cfg.map_resolution)
            elif self.true is not None:
                resolution = tuple(self.true["normal"].shape[:2])
            else:
                resolution = (256, 256)
        if self.true is not None and tuple(self.true["normal"].shape[:2]) != tuple(resolution):
            self.true = None  # map errors need the true maps' resolution; images still score
        self.resolution = resolution
        uv_scale = self.mesh.uv_scale()
        hs = dataset.height_scale
        if hs <= 0:  # no declared height: fit one at a nominal scale for the normal map
            hs = 0.01 * max(uv_scale)
        self.height_scale = hs
        self.uv_scale = uv_scale
        torch.manual_seed(cfg.seed)
        self.params = MaterialParams(self.spec, resolution, cfg.pyramid_levels, hs, uv_scale,
                                     {"albedo": cfg.albedo_init,
                                      "roughness": cfg.roughness_init})
        groups = [{"params": list(self.params.height.parameters()), "factor": 1.0}]
        for p in self.spec.params:
            group = {"params": list(self.params.maps[p.name].parameters()), "factor": 1.0}
            if p.lobe:
                group.update(factor=cfg.roughness_lr_factor, delay=cfg.roughness_delay)
            groups.append(group)
        self.step = 0
        self.elapsed = 0.0
        self.curve_rows: list[dict] = []
        t0 = time.perf_counter()
        texture = TextureFilter(cfg.mip, cfg.max_anisotropy)
        refining = cfg.refine_cameras or cfg.refine_vertices
        self.train = build_frame_set(dataset, self.mesh, dataset.split["train"],
                                     cfg.supersample, resolution, cfg.light_samples, texture,
                                     cfg.ambient_samples, keep_images=refining)
        self.test = build_frame_set(dataset, self.mesh, dataset.split["test"],
                                    cfg.supersample, resolution, cfg.light_samples, texture,
                                    cfg.ambient_samples, keep_images=refining)
        self.rasterizations = self.train.cameras + (self.test.cameras if self.test else 0)
        self.texture = texture
        self.geometry: GeometryParams | None = None
        self.views: list[ViewTarget] = []
        self.test_views: list[ViewTarget] = []
        if refining:
            cams = [dataset.frames[g[0]].camera for g in self.camera_groups]
            self.geometry = GeometryParams(self.mesh, cams, cfg.refine_vertices,
                                           cfg.refine_cameras)
            self.views = build_views(dataset, self.train, 0)
            if self.test is not None:
                self.test_views = build_views(dataset, self.test, self.train.cameras)
            geo = [t for t in self.geometry.parameters() if t.requires_grad]
            groups.append({"params": geo, "factor": cfg.geometry_lr / max(cfg.lr, 1e-12)})
        self.opt = torch.optim.Adam(groups, lr=cfg.lr)
        self.setup_seconds = time.perf_counter() - t0
        self.constrained = (constrained_texels(self.train, self.true, self.material)
                            if self.true is not None else None)
        self.shade_fn = shade_fixed_samples
        if cfg.compile:
            self.shade_fn = _compiled_shading()

    @property
    def camera_groups(self) -> list[list[int]]:
        """The frames of each train camera, then of each held-out camera (the rows of
        :class:`GeometryParams`)."""
        return self.train.groups + (self.test.groups if self.test is not None else [])

    # -- checkpoints ---------------------------------------------------------------
    @property
    def checkpoint_path(self) -> Path:
        return self.out_dir / "checkpoints" / "last.pt"

    def save_checkpoint(self) -> None:
        state = {"step": self.step, "elapsed": self.elapsed, "params": self.params.state_dict(),
                 "opt": self.opt.state_dict(), "curve": self.curve_rows,
                 "rasterizations": self.rasterizations}
        if self.geometry is not None:
            state["geometry"] = self.geometry.state_dict()
        with atomic_path(self.checkpoint_path) as tmp:
            torch.save(state, tmp)

    def load_checkpoint(self) -> bool:
        if not self.checkpoint_path.is_file():
            return False
        try:
            state = torch.load(self.checkpoint_path, weights_only=False)
            self.params.load_state_dict(state["params"])
            if self.geometry is not None:
                self.geometry.load_state_dict(state["geometry"])
            self.opt.load_state_dict(state["opt"])
        except Exception as e:
            raise InvrenderError(f"cannot resume from {self.checkpoint_path} ({e}); "
                                 "start again with --overwrite") from None
        self.step = int(state["step"])
        self.elapsed = float(state["elapsed"])
        self.curve_rows = list(state["curve"])
        self.rasterizations = int(state.get("rasterizations", self.rasterizations))
        return True

    # -- optimisation ---------------------------------------------------------------
    def render(self, fs: FrameSet, maps: dict[str, torch.Tensor]) -> torch.Tensor:
        """``[P, F, 3]`` radiance of a frame set's covered pixels."""
        return render_fixed(stack_maps(maps, self.spec), fs.fixed, self.material,
                            self.shade_fn)

    def render_views(self, views: list[ViewTarget], maps: dict[str, torch.Tensor]
                     ) -> list[torch.Tensor]:
        """Re-rasterize ``views`` with the current geometry: per view ``[F, H·W, 3]``."""
        assert self.geometry is not None
        levels = texel_levels(stack_maps(maps, self.spec), self.resolution, self.cfg.mip)
        positions = self.geometry.positions()
        normals = self.geometry.normals(positions)
        constants = self.spec.resolve_constants(self.material)
        out = []
        for v in views:
            img, _ = render_view(self.geometry, v, levels, self.spec, constants, self.texture,
                                 self.cfg.supersample, self.cfg.light_samples,
                                 self.cfg.ambient_samples, positions, normals)
            out.append(img)
        self.rasterizations += len(views)
        return out

    def views_psnr(self, views: list[ViewTarget], maps: dict[str, torch.Tensor]) -> float:
        """PSNR (clip to [0, 1]) over the loss pixels of every frame of ``views``."""
        se, count = 0.0, 0
        with torch.no_grad():
            for v, img in zip(views, self.render_views(views, maps), strict=True):
                d = (img[:, v.mask].clamp(0, 1) - v.targets[:, v.mask].clamp(0, 1)) ** 2
                se += float(d.mean(-1).sum())
                count += int(d.shape[0] * d.shape[1])
        mse = se / max(count, 1)
        return float("inf") if mse <= 0 else -10 * math.log10(mse)

    def views_loss(self, views: list[ViewTarget], maps: dict[str, torch.Tensor]
                   ) -> torch.Tensor:
        """The image loss over the loss pixels of every frame of ``views``, re-rasterized
        with the current geometry (mean over pixels, frames and channels)."""
        cfg = self.cfg
        total, count = 0.0, 0
        for v, img in zip(views, self.render_views(views, maps), strict=True):
            per = image_loss(img[:, v.mask], v.targets[:, v.mask], cfg.loss, cfg.loss_scale,
                             reduce=False)
            total = total + per.sum()
            count += per.numel()
        return total / max(count, 1)

    def loss(self, maps: dict[str, torch.Tensor]) -> torch.Tensor:
        cfg = self.cfg
        if self.geometry is not None:
            loss = self.views_loss(self.views, maps)
            with_masks = [v for v in self.views if v.silhouette is not None]
            if cfg.silhouette_weight > 0 and with_masks:
                sil = sum(((soft_silhouette(self.geometry, v, cfg.silhouette_sigma)
                            - v.silhouette) ** 2).mean() for v in with_masks)
                loss = loss + cfg.silhouette_weight * sil / len(with_masks)
                self.rasterizations += len(with_masks)
            if cfg.refine_vertices and cfg.vertex_smoothness > 0:
                loss = loss + cfg.vertex_smoothness * self.geometry.smoothness()
        else:
            fs = self.train
            pred = self.render(fs, maps)
            valid = fs.batch.frame_valid[..., None]
            per = image_loss(pred, fs.batch.targets, cfg.loss, cfg.loss_scale, reduce=False)
            loss = (per * valid).sum() / (valid.sum() * 3)
        if cfg.height_smoothness > 0:
            loss = loss + cfg.height_smoothness * laplacian_penalty(maps["height"])
        return loss

    def evaluate(self, with_images: bool = True) -> dict:
        with torch.no_grad():
            maps = self.params()
            out: dict = {}
            if self.true is not None:
                out.update(map_errors(maps, self.true, self.spec, self.constrained,
                                      self.height_scale))
            if with_images:
                out.update(self.image_scores(maps, ""))
        return out

    def image_scores(self, maps: dict[str, torch.Tensor], suffix: str) -> dict[str, float]:
        """``psnr_train<suffix>`` / ``psnr_test<suffix>`` of ``maps``."""
        out = {}
        if self.geometry is not None:
            for name, views in (("train", self.views), ("test", self.test_views)):
                if views:
                    out[f"psnr_{name}{suffix}"] = self.views_psnr(views, maps)
            return out
        for name, fs in (("train", self.train), ("test", self.test)):
            if fs is not None:
                out[f"psnr_{name}{suffix}"] = masked_psnr(self.render(fs, maps), fs)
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

    def save_geometry(self) -> None:
        """``mesh.obj`` (refined vertices) and ``cameras.json`` (refined train and
        held-out camera poses, per frame) next to the maps."""
        assert self.geometry is not None
        if self.cfg.refine_vertices:
            save_obj(self.geometry.refined_mesh(), self.out_dir / "mesh.obj")
        with torch.no_grad():
            rows = _camera_rows(self.dataset, self.camera_groups, self.geometry)
        write_json(self.out_dir / "cameras.json", {"frames": rows})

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

    def align_test_cameras(self, maps: dict[str, torch.Tensor]) -> dict[str, float]:
        """Refine the held-out cameras' poses against their images with the fitted maps
        and geometry frozen (``fit.test_pose_steps`` Adam steps), so that the held-out
        PSNR scores the maps rather than the held-out poses' calibration error (the
        protocol of pose-refining NeRFs). Returns the PSNR before the alignment."""
        assert self.geometry is not None
        before = {"psnr_test_before_alignment": self.views_psnr(self.test_views, maps)}
        rows = torch.tensor([v.index for v in self.test_views])
        rot = self.geometry.rotation.detach()[rows].clone().requires_grad_(True)
        tr = self.geometry.translation.detach()[rows].clone().requires_grad_(True)
        opt = torch.optim.Adam([rot, tr], lr=self.cfg.geometry_lr)
        geo = self.geometry
        frozen = {k: m.detach() for k, m in maps.items()}
        for _ in range(self.cfg.test_pose_steps):
            opt.zero_grad(set_to_none=True)
            geo.pose_override = {int(r): (rot[k], tr[k]) for k, r in enumerate(rows)}
            try:
                self.views_loss(self.test_views, frozen).backward()
            finally:
                geo.pose_override = {}
            opt.step()
        with torch.no_grad():
            geo.rotation[rows] = rot.detach()
            geo.translation[rows] = tr.detach()
        return before

    def finish(self) -> dict:
        with torch.no_grad():
            maps = self.params()
        save_maps(self.out_dir / "maps", maps, self.spec)
        aligned = {}
        if (self.geometry is not None and self.cfg.refine_cameras and self.test_views
                and self.cfg.test_pose_steps > 0):
            aligned = self.align_test_cameras(maps)
        metrics = self.evaluate(with_images=True)
        metrics.update(aligned)
        if self.true is not None:
            with torch.no_grad():
                metrics.update(self.image_scores(self.true, "_true_maps"))
        if self.geometry is not None:
            self.save_geometry()
            metrics.update({k: round(v, 6) for k, v in self.geometry.pose_change().items()})
        metrics.update({
            "model": self.spec.name,
            "steps": self.step,
            "fit_seconds": round(self.elapsed, 2),
            "seconds_per_step": round(self.elapsed / max(self.step, 1), 4),
            "setup_seconds": round(self.setup_seconds, 2),
            "train_frames": self.train.frames,
            "test_frames": self.test.frames if self.test is not None else 0,
            "cameras_rasterized": self.train.cameras + (
                self.test.cameras if self.test is not None else 0),
            "rasterizations": self.rasterizations,
            "refined": [k for k, on in (("cameras", self.cfg.refine_cameras),
                                        ("vertices", self.cfg.refine_vertices)) if on],
            "shaded_samples_per_step": self.train.batch.num_samples * self.train.fixed.frames,
            "compiled": self.shade_fn is not shade_fixed_samples,
            "max_minification": round(self.train.fixed.minification, 3),
            "mipmapped": self.train.fixed.mipmapped,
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


def _relative(path: Path, root: Path) -> str:
    try:
        return Path(path).relative_to(root).as_posix()
    except ValueError:
        return str(path)


def _camera_rows(dataset: Dataset, groups: list[list[int]], geometry: GeometryParams
                 ) -> list[dict]:
    rows = []
    for k, fids in enumerate(groups):
        c2w = geometry.camera_to_world(k).detach().numpy()
        rows += [{"frame": i, "file_path": _relative(dataset.frames[i].image_path, dataset.root),
                  "transform_matrix": c2w.tolist()} for i in fids]
    return rows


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
