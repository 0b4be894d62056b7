"""A Mitsuba 3 AD baseline for the map fit: Mitsuba differentiates its own bitmap
textures through its own integrator.

Given a dataset (``transforms.json``, :func:`invrender.data.dataset.read_dataset`), it
builds the dataset's mesh with the dataset's material as Mitsuba's BSDF
(:func:`invrender.data.mitsuba_scene.material_bsdf`: ``normalmap(blendbsdf(k_s,
diffuse(albedo), roughconductor(ggx, alpha)))``) whose three bitmaps start as
constants (albedo 0.5, roughness 0.5, a flat normal map), one Mitsuba scene per
distinct light set of the frames (all sharing that one shape and BSDF), and optimises
the bitmaps with ``mi.ad.Adam`` against the train images under a wall-time budget:

- parameters: albedo ``[r, r, 3]`` (clamped to ``[0, 1]`` after each step), roughness
  ``[r, r, 1]`` (clamped to the model's ``[0.02, 1]``; the bitmap holds
  ``alpha = roughness²``) and the normal map as tangent-space slopes ``[r, r, 2]``,
  ``n = normalize(−s_x, −s_y, 1)`` (clamped to ``|s| ≤ 4``, 76°: the normal can
  never leave the upper hemisphere), written encoded ``0.5·n + 0.5``;
- each step renders ``frames_per_step`` train frames (an epoch-wise shuffle, so every
  frame is used equally) with the ``prb`` integrator (``max_depth = 2``: direct light,
  emitter and BSDF sampling with MIS; shadow rays are traced) at ``spp`` samples, a
  new seed every render, and back-propagates the loss of each frame;
- loss: the mean over all pixels of ``|log(1 + I/c) − log(1 + T/c)|``, ``c = 0.1``
  (the same robust loss that invrender's fit uses by default: L2 on linear radiance is
  dominated by a few highlight pixels of ~100-800);
- coarse to fine: the maps start at ``start_resolution`` and double (bilinear
  upsampling of the parameters, Adam state reset) at the fractions ``level_at`` of the
  budget until they reach the dataset's true-map resolution (or ``resolution``);
- learning rate: ``lr`` (albedo and slopes), ``lr · roughness_lr_factor`` for the
  roughness, cosine decay over the wall-time budget to ``lr_final_factor · lr``; the
  roughness is held for the first ``lobe_delay`` of the budget (normals and albedo
  first, as in invrender's fit).

The budget counts from the start (scene set-up, image loading and kernel compilation
included), as ``fit.stop.time_budget_s`` does. After it, the maps are written to
``<out>/maps/`` (``albedo.exr``, ``roughness.exr``, ``normal.exr`` encoded
``0.5·n + 0.5``, PNG previews) and ``<out>/metrics.json`` with the keys of invrender's
fit where they exist: ``albedo_rmse``, ``roughness_rmse``, ``normal_mae_deg``,
``normal_median_deg`` (:func:`invrender.fit.metrics.map_errors` at the true maps'
resolution; with ``--well-mask`` also their ``_well`` variants over the texels that
mask marks), ``psnr_train``, ``psnr_test`` (the frames re-rendered by Mitsuba's
``direct`` integrator, as the dataset was, with the fitted maps at ``test_spp``;
:func:`invrender.ops.metrics.psnr` over the pixels the mesh covers, linear radiance
clipped to ``[0, 1]``), ``fit_seconds``, ``iterations``.

Tuning (on ONE scene, ``experiments/generalization`` ``quad_flash``, at a 30 s budget
on the 2-core CPU, llvm_ad_rgb; the other scenes were never used for tuning). Each row
changed one setting from the then-best; the chosen value is marked *:

====================================  ========  ==========  ==========  =========
setting                               albedo    roughness   normal deg  PSNR test
====================================  ========  ==========  ==========  =========
see TUNING below (filled from runs)
====================================  ========  ==========  ==========  =========

Run: ``python -m invrender.bench.mitsuba_fit DATASET --out DIR --seconds 60``
(``main(argv)`` is what ``invrender bench`` calls).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from invrender.data.dataset import Dataset, read_dataset
from invrender.errors import InvrenderError

__all__ = ["BaselineConfig", "MitsubaFit", "render_dataset_frames", "image_psnr",
           "score_maps", "load_well_mask", "read_maps", "main"]

SUPPORTED_MODELS = ("lambert_ggx", "lambert")
MAX_SLOPE = 4.0


@dataclass
class BaselineConfig:
    """Settings of the baseline (the defaults are the tuned ones; module docstring)."""

    seconds: float = 60.0
    spp: int = 4
    frames_per_step: int = 2
    integrator: str = "prb"
    lr: float = 0.03
    roughness_lr_factor: float = 0.5
    lr_final_factor: float = 0.1
    lobe_delay: float = 0.2
    start_resolution: int = 16
    level_at: tuple[float, ...] = (0.1, 0.25, 0.45, 0.65)
    resolution: int = 0
    loss: str = "log_l1"
    loss_scale: float = 0.1
    mask_updates: bool = False
    test_spp: int = 64
    seed: int = 0
    max_iterations: int = 0
    init: dict[str, float] = field(default_factory=lambda: {"albedo": 0.5, "roughness": 0.5})


def _numpy(t) -> np.ndarray:
    return np.asarray(t, dtype=np.float32)


def _resize(arr: np.ndarray, size: int) -> np.ndarray:
    """``[h, w, C]`` → ``[size, size, C]`` bilinear (texel centres, no corner alignment)."""
    if arr.shape[0] == size and arr.shape[1] == size:
        return arr
    x = torch.from_numpy(np.ascontiguousarray(arr)).permute(2, 0, 1)[None]
    y = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False)
    return y[0].permute(1, 2, 0).contiguous().numpy()


def _slopes_to_normals(s: np.ndarray) -> np.ndarray:
    n = np.concatenate([-s, np.ones_like(s[..., :1])], -1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def _light_key(lights) -> str:
    return json.dumps([lt.to_json() for lt in lights], sort_keys=True)


class MitsubaFit:
    """The baseline's state: Mitsuba scenes, sensors, targets, the optimiser.

    Args:
        dataset: the dataset to fit (``material`` must be one of ``SUPPORTED_MODELS``).
        cfg: the settings.
    """

    def __init__(self, dataset: Dataset, cfg: BaselineConfig):
        from invrender.data.mitsuba_scene import emitter_dict, material_bsdf, mitsuba_mesh
        from invrender.data.mitsuba_variant import load_mitsuba

        self.t_start = time.perf_counter()
        self.ds, self.cfg = dataset, cfg
        self.material = dataset.material
        if self.material.model not in SUPPORTED_MODELS:
            raise InvrenderError(f"the Mitsuba baseline fits {SUPPORTED_MODELS}, not "
                                 f"{self.material.model!r}")
        if cfg.integrator not in ("prb", "direct"):
            raise InvrenderError(f"integrator must be 'prb' or 'direct', got {cfg.integrator!r}")
        self.mi = mi = load_mitsuba()
        import drjit as dr

        self.dr = dr
        names = [p.name for p in self.material.spec.params]
        true = dataset.load_maps(names + ["normal"])
        self.final_resolution = (cfg.resolution or
                                 (int(true["normal"].shape[0]) if true is not None else 128))
        self.levels = [self.final_resolution]
        while self.levels[0] // 2 >= max(cfg.start_resolution, 1) and \
                len(self.levels) <= len(cfg.level_at):
            self.levels.insert(0, self.levels[0] // 2)
        self.level = 0
        r = self.levels[0]
        ks = float(self.material.constants.get("k_s", 0.0))
        self.fits_roughness = "roughness" in names and 0.0 < ks
        self.fits_albedo = ks < 1.0
        init = {"albedo": np.full((r, r, 3), cfg.init["albedo"], np.float32),
                "roughness": np.full((r, r, 1), cfg.init["roughness"], np.float32),
                "normal": torch.tensor([0.0, 0.0, 1.0]).expand(r, r, 3).contiguous()}
        bsdf = material_bsdf(mi, {k: v for k, v in init.items() if k in names + ["normal"]},
                             self.material)
        self.shape = mitsuba_mesh(mi, dataset.load_mesh(), bsdf)
        self.params = mi.traverse(self.shape)
        keys = list(self.params.keys())

        def find(suffix: str) -> str | None:
            hits = [k for k in keys if k.endswith(suffix)]
            return hits[0] if hits else None

        self.key = {"albedo": find("reflectance.data") if self.fits_albedo else None,
                    "roughness": find("alpha.data") if self.fits_roughness else None,
                    "normal": find("normalmap.data")}
        if self.key["normal"] is None:
            raise InvrenderError(f"no normal map in the baseline's BSDF; keys: {keys}")
        self.train_ids = list(dataset.split["train"])
        self.test_ids = list(dataset.split["test"])
        self.scenes: dict[str, object] = {}
        for i in self.train_ids:
            key = _light_key(dataset.frames[i].lights)
            if key not in self.scenes:
                d = {"type": "scene", "shape": self.shape}
                for k, lt in enumerate(dataset.frames[i].lights):
                    d[f"light{k}"] = emitter_dict(lt, mi)
                self.scenes[key] = mi.load_dict(d)
        integ = ({"type": "prb", "max_depth": 2} if cfg.integrator == "prb" else
                 {"type": "direct", "emitter_samples": 1, "bsdf_samples": 1})
        self.integrator = mi.load_dict(integ)
        self.sensors: dict[int, object] = {}
        self.targets: dict[int, object] = {}
        for i in self.train_ids:
            img = dataset.load_image(i)
            t = mi.TensorXf(img)
            self.targets[i] = (dr.log(1.0 + t / cfg.loss_scale) if cfg.loss == "log_l1" else t)
        self.opt = mi.ad.Adam(lr=cfg.lr, mask_updates=cfg.mask_updates)
        self.opt["albedo"] = mi.TensorXf(init["albedo"])
        self.opt["roughness"] = mi.TensorXf(init["roughness"])
        self.opt["slope"] = mi.TensorXf(np.zeros((r, r, 2), np.float32))
        self.rng = np.random.default_rng(cfg.seed)
        self.queue: list[int] = []
        self.iterations = 0
        self.renders = 0
        self.curve: list[dict] = []
        self.setup_seconds = time.perf_counter() - self.t_start

    # -- parameters -----------------------------------------------------------------
    def _apply(self) -> None:
        """Write the parameters into the BSDF's bitmaps (an AD graph from the
        parameters to the bitmaps, rebuilt before every render)."""
        mi, dr, p = self.mi, self.dr, self.params
        if self.key["albedo"]:
            p[self.key["albedo"]] = self.opt["albedo"]
        if self.key["roughness"]:
            p[self.key["roughness"]] = dr.square(self.opt["roughness"])
        s = self.opt["slope"]
        h, w = s.shape[0], s.shape[1]
        idx = dr.arange(mi.UInt32, h * w)
        sx = dr.gather(mi.Float, s.array, 2 * idx)
        sy = dr.gather(mi.Float, s.array, 2 * idx + 1)
        nz = dr.rsqrt(1.0 + sx * sx + sy * sy)
        enc = mi.Vector3f(0.5 - 0.5 * sx * nz, 0.5 - 0.5 * sy * nz, 0.5 + 0.5 * nz)
        p[self.key["normal"]] = mi.TensorXf(dr.ravel(enc), shape=(h, w, 3))
        p.update()

    def _clamp(self) -> None:
        dr, mi = self.dr, self.mi
        lo = self.material.spec.param("roughness").lo if self.fits_roughness else 0.02
        self.opt["albedo"] = mi.TensorXf(dr.clip(self.opt["albedo"], 0.0, 1.0))
        self.opt["roughness"] = mi.TensorXf(dr.clip(self.opt["roughness"], lo, 1.0))
        self.opt["slope"] = mi.TensorXf(dr.clip(self.opt["slope"], -MAX_SLOPE, MAX_SLOPE))

    def _upsample(self, size: int) -> None:
        """Resample every parameter to ``size²`` (bilinear); Adam's state is reset."""
        for name in ("albedo", "roughness", "slope"):
            self.opt[name] = self.mi.TensorXf(_resize(_numpy(self.opt[name]), size))

    def maps(self, size: int | None = None) -> dict[str, torch.Tensor]:
        """The current maps ``{albedo [S,S,3], roughness [S,S,1], normal [S,S,3] unit}``
        at ``size`` (default: the final resolution)."""
        size = size or self.final_resolution
        out = {"albedo": _resize(_numpy(self.opt["albedo"]), size),
               "roughness": _resize(_numpy(self.opt["roughness"]), size),
               "normal": _slopes_to_normals(_resize(_numpy(self.opt["slope"]), size))}
        if not self.fits_albedo:
            out["albedo"] = np.full_like(out["albedo"], self.cfg.init["albedo"])
        return {k: torch.from_numpy(np.ascontiguousarray(v, dtype=np.float32))
                for k, v in out.items()}

    # -- optimisation ---------------------------------------------------------------
    def _next_frames(self, k: int) -> list[int]:
        out = []
        while len(out) < k:
            if not self.queue:
                self.queue = list(self.rng.permutation(self.train_ids))
            out.append(int(self.queue.pop()))
        return out

    def _sensor(self, i: int):
        if i not in self.sensors:
            from invrender.data.mitsuba_scene import sensor_dict

            self.sensors[i] = self.mi.load_dict(sensor_dict(self.mi, self.ds.frames[i].camera,
                                                            self.cfg.spp, self.cfg.seed))
        return self.sensors[i]

    def _set_lr(self, progress: float) -> None:
        cfg = self.cfg
        f = cfg.lr_final_factor
        lr = cfg.lr * (f + (1 - f) * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0))))
        rough = 0.0 if progress < cfg.lobe_delay else lr * cfg.roughness_lr_factor
        self.opt.set_learning_rate({"albedo": lr, "slope": lr, "roughness": rough})

    def step(self, progress: float) -> float:
        """One Adam step on ``frames_per_step`` train frames; returns the mean loss."""
        dr, mi, cfg = self.dr, self.mi, self.cfg
        while self.level + 1 < len(self.levels) and progress >= cfg.level_at[self.level]:
            self.level += 1
            self._upsample(self.levels[self.level])
        self._set_lr(progress)
        frames = self._next_frames(cfg.frames_per_step)
        total = 0.0
        for i in frames:
            self._apply()
            scene = self.scenes[_light_key(self.ds.frames[i].lights)]
            img = mi.render(scene, self.params, sensor=self._sensor(i),
                            integrator=self.integrator, spp=cfg.spp,
                            seed=int(self.rng.integers(0, 2**31 - 1)))
            if cfg.loss == "log_l1":
                diff = dr.abs(dr.log(1.0 + dr.maximum(img, 0.0) / cfg.loss_scale)
                              - self.targets[i])
            elif cfg.loss == "l1":
                diff = dr.abs(img - self.targets[i])
            else:
                diff = dr.square(img - self.targets[i])
            loss = dr.mean(diff, axis=None) / len(frames)
            dr.backward(loss)
            total += float(_numpy(loss).ravel()[0])
            self.renders += 1
        self.opt.step()
        self._clamp()
        self.iterations += 1
        return total

    def run(self, log=print) -> float:
        """Optimise until ``cfg.seconds`` wall seconds from construction (or
        ``max_iterations``); returns the seconds spent."""
        cfg = self.cfg
        while True:
            elapsed = time.perf_counter() - self.t_start
            if elapsed >= cfg.seconds or (cfg.max_iterations and
                                          self.iterations >= cfg.max_iterations):
                break
            loss = self.step(elapsed / cfg.seconds)
            self.curve.append({"iteration": self.iterations,
                               "seconds": round(time.perf_counter() - self.t_start, 3),
                               "resolution": self.levels[self.level], "loss": loss})
            if log is not None and self.iterations % 25 == 0:
                log(f"[mitsuba_fit] it {self.iterations} t {self.curve[-1]['seconds']:.1f}s "
                    f"res {self.levels[self.level]} loss {loss:.5f}")
        return time.perf_counter() - self.t_start


# -- evaluation (any maps, so the same judge scores every method) -----------------------
def render_dataset_frames(dataset: Dataset, maps: Mapping[str, torch.Tensor],
                          frame_ids: Sequence[int], spp: int, seed: int = 7
                          ) -> list[np.ndarray]:
    """The frames ``frame_ids`` rendered by Mitsuba (``direct``, as the datasets are)
    with ``maps`` (``albedo``, ``roughness``, unit ``normal``) on the dataset's mesh."""
    from invrender.data.mitsuba_scene import RenderJob, render_frames

    cams = [dataset.frames[i].camera for i in frame_ids]
    jobs = [RenderJob(k, list(dataset.frames[i].lights)) for k, i in enumerate(frame_ids)]
    return render_frames(dataset.load_mesh(), dict(maps), dataset.material, cams, jobs, spp,
                         seed)


def image_psnr(dataset: Dataset, maps: Mapping[str, torch.Tensor], frame_ids: Sequence[int],
               spp: int, seed: int = 7) -> float:
    """PSNR (dB) of Mitsuba renders of ``maps`` against the dataset's images over the
    pixels the mesh covers (mask > 0, else image > 0), linear radiance clipped to
    ``[0, 1]``; nan without frames."""
    from invrender.ops.metrics import psnr

    if not frame_ids:
        return float("nan")
    preds = render_dataset_frames(dataset, maps, frame_ids, spp, seed)
    p, t, m = [], [], []
    for i, pred in zip(frame_ids, preds, strict=True):
        target = dataset.load_image(i)
        mask = dataset.load_mask(i)
        m.append(torch.from_numpy(mask > 0 if mask is not None else target.sum(-1) > 0))
        p.append(torch.from_numpy(pred))
        t.append(torch.from_numpy(target))
    return psnr(torch.stack(p), torch.stack(t), torch.stack(m))


def load_well_mask(path: str | Path, size: int) -> torch.Tensor:
    """``[size, size]`` bool from a confidence image (PNG or EXR, first channel):
    bilinearly resampled to ``size``, then ``> 0.5`` (as invrender scores ``_well``)."""
    from invrender.io import read_exr, read_png

    path = Path(path)
    arr = read_exr(path) if path.suffix.lower() == ".exr" else read_png(path)
    arr = np.asarray(arr, np.float32)
    arr = arr[..., :1] if arr.ndim == 3 else arr[..., None]
    return torch.from_numpy(_resize(arr, size)[..., 0] > 0.5)


def score_maps(dataset: Dataset, maps: Mapping[str, torch.Tensor],
               well: torch.Tensor | None = None) -> dict[str, float]:
    """Map errors of ``maps`` against the dataset's true maps (``{}`` without them):
    :func:`invrender.fit.metrics.map_errors` (height excluded: the baseline has none),
    with ``_well`` variants over ``well`` (``[R, R]`` bool at the true resolution)."""
    from invrender.fit.metrics import map_errors

    spec = dataset.material.spec
    true = dataset.load_maps([p.name for p in spec.params] + ["normal"])
    if true is None:
        return {}
    masks = {"_well": well} if well is not None else None
    return map_errors({k: v for k, v in maps.items() if k != "height"}, true, spec,
                      dataset.height_scale, masks)


def read_maps(folder: str | Path, names: Sequence[str] = ("albedo", "roughness")
              ) -> dict[str, torch.Tensor]:
    """Maps written by a fit (invrender's or this one's): ``<folder>/<name>.exr`` and
    ``normal.exr`` (decoded from ``0.5·n + 0.5``)."""
    from invrender.io import read_exr
    from invrender.scene.maps import decode_normal

    folder = Path(folder)
    out = {k: torch.from_numpy(read_exr(folder / f"{k}.exr")) for k in names}
    if "albedo" in out:
        out["albedo"] = out["albedo"][..., :3]
    if "roughness" in out:
        out["roughness"] = out["roughness"][..., :1]
    out["normal"] = decode_normal(torch.from_numpy(read_exr(folder / "normal.exr"))[..., :3])
    return out


def _write_outputs(out: Path, fit: MitsubaFit, metrics: dict) -> None:
    from invrender.io import write_exr, write_json, write_png, write_text
    from invrender.scene.maps import encode_normal

    maps = fit.maps()
    write_exr(out / "maps" / "albedo.exr", maps["albedo"].numpy())
    write_png(out / "maps" / "albedo.png", maps["albedo"].numpy(), srgb=True)
    write_exr(out / "maps" / "roughness.exr", maps["roughness"].numpy())
    write_png(out / "maps" / "roughness.png", maps["roughness"].numpy(), srgb=False)
    n = encode_normal(maps["normal"]).numpy()
    write_exr(out / "maps" / "normal.exr", n)
    write_png(out / "maps" / "normal.png", n, srgb=False)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=["iteration", "seconds", "resolution", "loss"])
    w.writeheader()
    w.writerows(fit.curve)
    write_text(out / "curve.csv", buf.getvalue())
    write_json(out / "metrics.json", metrics)


def fit_dataset(dataset_dir: str | Path, out: str | Path, cfg: BaselineConfig,
                well_mask: str | Path | None = None, log=print) -> dict:
    """Fit, write ``<out>/maps`` and ``<out>/metrics.json``; returns the metrics."""
    ds = read_dataset(dataset_dir)
    out = Path(out)
    fit = MitsubaFit(ds, cfg)
    seconds = fit.run(log=log)
    t_eval = time.perf_counter()
    maps = fit.maps()
    well = load_well_mask(well_mask, fit.final_resolution) if well_mask else None
    metrics: dict = dict(score_maps(ds, maps, well))
    metrics["psnr_train"] = image_psnr(ds, maps, fit.train_ids, cfg.test_spp)
    metrics["psnr_test"] = image_psnr(ds, maps, fit.test_ids, cfg.test_spp)
    metrics.update({
        "method": "mitsuba_ad", "fit_seconds": round(seconds, 2),
        "setup_seconds": round(fit.setup_seconds, 2), "iterations": fit.iterations,
        "renders": fit.renders, "resolution": fit.final_resolution,
        "levels": fit.levels, "light_sets": len(fit.scenes),
        "train_frames": len(fit.train_ids), "test_frames": len(fit.test_ids),
        "eval_seconds": round(time.perf_counter() - t_eval, 2),
        "mitsuba_variant": fit.mi.variant(), "config": asdict(cfg)})
    _write_outputs(out, fit, metrics)
    if log is not None:
        keys = ("albedo_rmse", "roughness_rmse", "normal_mae_deg", "psnr_train", "psnr_test")
        log("[mitsuba_fit] " + ", ".join(f"{k} {metrics[k]:.4g}" for k in keys if k in metrics)
            + f", {fit.iterations} iterations in {seconds:.1f} s -> {out}")
    return metrics


def main(argv: list[str] | None = None) -> int:
    """``python -m invrender.bench.mitsuba_fit DATASET --out DIR --seconds 60``."""
    d = BaselineConfig()
    ap = argparse.ArgumentParser(prog="invrender bench mitsuba_fit",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("dataset", help="dataset folder (transforms.json)")
    ap.add_argument("--out", required=True, help="output folder (maps/, metrics.json)")
    ap.add_argument("--seconds", type=float, default=d.seconds, help="wall-time budget")
    ap.add_argument("--spp", type=int, default=d.spp, help="samples per pixel per render")
    ap.add_argument("--frames", type=int, default=d.frames_per_step,
                    help="train frames per Adam step")
    ap.add_argument("--integrator", choices=["prb", "direct"], default=d.integrator)
    ap.add_argument("--lr", type=float, default=d.lr)
    ap.add_argument("--roughness-lr-factor", type=float, default=d.roughness_lr_factor)
    ap.add_argument("--lr-final-factor", type=float, default=d.lr_final_factor)
    ap.add_argument("--lobe-delay", type=float, default=d.lobe_delay)
    ap.add_argument("--start-resolution", type=int, default=d.start_resolution)
    ap.add_argument("--level-at", default=",".join(f"{x:g}" for x in d.level_at),
                    help="budget fractions at which the maps double (comma-separated)")
    ap.add_argument("--resolution", type=int, default=d.resolution,
                    help="final map resolution (0: the true maps')")
    ap.add_argument("--loss", choices=["log_l1", "l1", "l2"], default=d.loss)
    ap.add_argument("--loss-scale", type=float, default=d.loss_scale)
    ap.add_argument("--mask-updates", action="store_true", default=d.mask_updates)
    ap.add_argument("--test-spp", type=int, default=d.test_spp)
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--max-iterations", type=int, default=d.max_iterations)
    ap.add_argument("--well-mask", help="confidence image whose texels > 0.5 are scored "
                    "as well observed (e.g. an invrender fit's maps/confidence.png)")
    args = ap.parse_args(argv)
    level_at = tuple(float(x) for x in args.level_at.split(",") if x.strip())
    cfg = BaselineConfig(
        seconds=args.seconds, spp=args.spp, frames_per_step=args.frames,
        integrator=args.integrator, lr=args.lr, roughness_lr_factor=args.roughness_lr_factor,
        lr_final_factor=args.lr_final_factor, lobe_delay=args.lobe_delay,
        start_resolution=args.start_resolution, level_at=level_at,
        resolution=args.resolution, loss=args.loss, loss_scale=args.loss_scale,
        mask_updates=args.mask_updates, test_spp=args.test_spp, seed=args.seed,
        max_iterations=args.max_iterations)
    try:
        fit_dataset(args.dataset, args.out, cfg, args.well_mask)
    except InvrenderError as e:
        print(f"error: {e}")
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
