"""A Mitsuba 3 AD baseline for the map fit (Mitsuba differentiates its own bitmaps).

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
  frame is used equally) with Mitsuba's ``direct`` integrator (one emitter and one BSDF
  sample per pixel sample, MIS; shadow rays traced), differentiated by Dr.Jit's AD
  through the whole render (``integrator="prb"``, ``max_depth = 2``, is the
  alternative), at ``spp`` samples with a new seed every render, and back-propagates the
  loss of each frame before the next is rendered;
- loss: the mean over all pixels of ``|log(1 + I/c) − log(1 + T/c)|`` (L2 is ruled by a few
  highlights of ~100-800), ``c`` from the train images' mean covered radiance and their
  noise as in invrender's fit (``loss_scale``);
- coarse to fine: the maps start at ``start_resolution`` and double (bilinear
  upsampling of the parameters, Adam state reset) at the fractions ``level_at`` of the
  budget until they reach the dataset's true-map resolution (or ``resolution``);
- learning rate: ``lr`` (albedo and slopes), ``lr · roughness_lr_factor`` for the
  roughness, cosine decay over the wall-time budget to ``lr_final_factor · lr``; the
  roughness can be held for the first ``lobe_delay`` of the budget (as invrender's fit
  does by default; tuning found no gain here, so it is 0).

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

Tuning (``experiments/generalization/tune_baseline.py``; results in its ``tuning.json``) was
done on ONE scene, ``quad_flash`` (the other five scenes were never used), at a 30 s budget on
the 2-core CPU with llvm_ad_rgb, while other jobs shared the machine (load average 2-4: the
iteration counts of equal settings varied up to 2x, so differences below that noise were not
acted on). Each row changes one setting from its round's base; a constant map scores albedo
0.232, roughness 0.286 RMSE here.

| 30 s on quad_flash | albedo | roughness | normal ° | PSNR | steps |
|---|---|---|---|---|---|
| round 1 base (B1, below) | 0.079 | 0.271 | 7.60 | 19.9 | 52 |
| spp 2 / 8 / 16 | .086/.097/.109 | .292/.260/.248 | 7.2/9.6/9.0 | 20.4/19.9/21.6 | 80/30/21 |
| 1 / 4 frames per step | .085/.080 | .310/.239 | 7.16/7.98 | 20.0/19.9 | 154/30 |
| lr 0.1 / 0.01 | .107/.091 | .452/.258 | 8.05/9.44 | 23.1/20.4 | 73/78 |
| L2 / L1 loss on linear radiance | .146/.111 | .285/.321 | 7.56/8.10 | 21.6/21.9 | 77/79 |
| no coarse to fine (128² from the start) | 0.072 | 0.283 | 6.84 | 21.1 | 149 |
| no lobe delay (*) | 0.068 | 0.248 | 6.10 | 21.4 | 83 |
| roughness lr x1 | 0.083 | 0.303 | 6.49 | 20.4 | 98 |
| direct integrator | 0.075 | 0.302 | 7.18 | 20.6 | 129 |
| round 2 base: round 1 with lobe delay 0 | 0.068 | 0.233 | 7.25 | 18.9 | 67 |
| direct integrator (*) | 0.070 | 0.280 | 4.13 | 23.8 | 147 |
| no coarse to fine / from 32² | .075/.070 | .262/.255 | 7.30/6.57 | 20.4/21.0 | 77/79 |
| Adam mask_updates | 0.076 | 0.259 | 6.35 | 20.9 | 79 |
| lr 0.1 | 0.091 | 0.358 | 6.46 | 25.8 | 82 |
| roughness lr x1 | 0.075 | 0.272 | 4.54 | 22.4 | 65 |
| round 3 base: round 2 with direct (the defaults) | 0.058 | 0.217 | 5.97 | 20.9 | 80 |
| spp 2 | 0.070 | 0.260 | 5.37 | 21.2 | 98 |
| 4 frames per step | 0.075 | 0.251 | 6.30 | 21.3 | 54 |
| lr 0.1 | 0.086 | 0.344 | 5.31 | 27.0 | 131 |
| roughness lr x1 | 0.071 | 0.301 | 2.84 | 25.8 | 165 |
| 60 s: the defaults | 0.062 | 0.273 | 2.02 | 28.8 | 445 |
| 60 s: roughness lr x1 | 0.065 | 0.294 | 2.06 | 28.5 | 240 |

(B1: prb, spp 4, 2 frames per step, lr 0.03, log-L1, coarse to fine from 16², roughness lr x0.5,
lobe delay 0.2. normal: mean angular error; PSNR: held-out, dB; * kept.) Chosen: the round-3
base (``direct``, spp 4, 2 frames per step, lr 0.03 with roughness x0.5, cosine decay to x0.1,
log-L1, coarse to fine from 16², no lobe delay). Higher learning rates buy held-out PSNR (wider,
brighter highlights) at the cost of every map error, and the maps are what is scored. The
``direct`` integrator wins because on these scenes (point lights, one bounce) PRB's second
(replay) pass costs more than Dr.Jit's AD of a 4-spp frame. The roughness is the weak spot at
these budgets: it stays near the constant's error (its gradient reaches a texel only when a
highlight falls on it).

The tuning runs above changed the bitmaps' resolution at each coarse-to-fine level, which made
Dr.Jit compile every scene's kernels again per level (1.5-9 s each, per light set); the bitmaps
now stay at the final resolution and the coarse parameters are upsampled into them
differentiably, so each scene compiles once (``blob_area``, 40 s: 39 steps instead of 19). The
defaults rerun so, 30 s on ``quad_flash`` at load average 5: albedo 0.068, roughness 0.261,
normal 7.38°, PSNR 21.1 dB, 70 steps.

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
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from invrender.data import mitsuba_scene as ms
from invrender.data.dataset import Dataset, read_dataset
from invrender.errors import InvrenderError
from invrender.fit.film import resolve_film
from invrender.fit.losses import loss_scale, radiance_level
from invrender.shading.models import DEFAULT_MODEL

__all__ = ["BaselineConfig", "MitsubaFit", "render_dataset_frames", "image_psnr",
           "score_maps", "load_well_mask", "read_maps", "main"]

SUPPORTED_MODELS = (DEFAULT_MODEL, "lambert")
MAX_SLOPE = 4.0


@dataclass
class BaselineConfig:
    """Settings of the baseline (the defaults are the tuned ones; module docstring)."""

    seconds: float = 60.0
    spp: int = 4
    frames_per_step: int = 2
    integrator: str = "direct"
    lr: float = 0.03
    roughness_lr_factor: float = 0.5
    lr_final_factor: float = 0.1
    lobe_delay: float = 0.0
    start_resolution: int = 16
    level_at: tuple[float, ...] = (0.1, 0.25, 0.45, 0.65)
    resolution: int = 0
    loss: str = "log_l1"
    relative_scale: float = 1.0
    noise_multiple: float = 120.0
    mask_updates: bool = False
    test_spp: int = 64
    seed: int = 0
    max_iterations: int = 0
    init: dict[str, float] = field(default_factory=lambda: {"albedo": 0.5, "roughness": 0.5})


def _numpy(t) -> np.ndarray:
    """A Dr.Jit tensor (or anything array-like) as a float32 numpy array."""
    return np.asarray(t, dtype=np.float32)


def _resize(arr: np.ndarray, size: int) -> np.ndarray:
    """``[h, w, C]`` → ``[size, size, C]`` bilinear (texel centres, no corner alignment)."""
    if arr.shape[0] == size and arr.shape[1] == size:
        return arr
    x = torch.from_numpy(np.ascontiguousarray(arr)).permute(2, 0, 1)[None]
    y = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False)
    return y[0].permute(1, 2, 0).contiguous().numpy()


def _bilinear_operator(r: int, R: int, C: int) -> tuple[np.ndarray, np.ndarray]:
    """``(indices [4, R·R·C] uint32, weights [4, R·R·C] float32)``: bilinear upsampling
    of a flattened ``[r, r, C]`` map to ``[R, R, C]`` at texel centres, edges clamped
    (the same as ``F.interpolate(..., align_corners=False)``)."""
    src = np.clip((np.arange(R) + 0.5) * r / R - 0.5, 0.0, r - 1)
    i0 = np.floor(src).astype(np.int64)
    i1 = np.minimum(i0 + 1, r - 1)
    f = src - i0
    idx, wts = [], []
    for rows, wr in ((i0, 1 - f), (i1, f)):
        for cols, wc in ((i0, 1 - f), (i1, f)):
            texel = rows[:, None] * r + cols[None, :]
            idx.append((texel[..., None] * C + np.arange(C)).reshape(-1).astype(np.uint32))
            wts.append(np.repeat((wr[:, None] * wc[None, :]).reshape(-1), C).astype(np.float32))
    return np.stack(idx), np.stack(wts)


def _slopes_to_normals(s: np.ndarray) -> np.ndarray:
    """Slopes ``[..., 2]`` → unit tangent-space normals ``normalize(−s_x, −s_y, 1)``."""
    n = np.concatenate([-s, np.ones_like(s[..., :1])], -1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def _light_key(lights: Sequence) -> str:
    """A frame's light set as a hashable key (one Mitsuba scene per key)."""
    return json.dumps([lt.to_json() for lt in lights], sort_keys=True)


class MitsubaFit:
    """The baseline's state: Mitsuba scenes, sensors, targets, the optimiser.

    Args:
        dataset: the dataset to fit (``material`` must be one of ``SUPPORTED_MODELS``).
        cfg: the settings.
    """

    def __init__(self, dataset: Dataset, cfg: BaselineConfig):
        from invrender.data.mitsuba_variant import load_mitsuba

        self.t_start = time.perf_counter()
        self.ds, self.cfg = dataset, cfg
        self.material = dataset.material
        if self.material.model not in SUPPORTED_MODELS:
            raise InvrenderError(f"the Mitsuba baseline fits {SUPPORTED_MODELS}, not "
                                 f"{self.material.model!r}")
        if cfg.integrator not in ("prb", "direct"):
            raise InvrenderError(f"integrator must be 'prb' or 'direct', got {cfg.integrator!r}")
        if cfg.loss not in ("log_l1", "l1", "l2"):
            raise InvrenderError(f"loss must be 'log_l1', 'l1' or 'l2', got {cfg.loss!r}")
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
        ks = float(self.material.constants.get("k_s", 0.0))
        self.fits_roughness = "roughness" in names and 0.0 < ks
        self.fits_albedo = ks < 1.0
        self.train_ids = list(dataset.split["train"])
        self.test_ids = list(dataset.split["test"])
        self._build_scenes(names)
        integ = ({"type": "prb", "max_depth": 2} if cfg.integrator == "prb" else
                 {"type": "direct", "emitter_samples": 1, "bsdf_samples": 1})
        self.integrator = mi.load_dict(integ)
        self.sensors: dict[int, object] = {}
        self.targets: dict[int, object] = {}
        images = {i: dataset.load_image(i) for i in self.train_ids}
        covered = [(im if (m := dataset.load_mask(i)) is None else im[m > 0.5]).reshape(-1)
                   for i, im in images.items()]  # where a frame has no mask: all its pixels
        self.loss_c = loss_scale(cfg.relative_scale, cfg.noise_multiple, dataset.noise_rms,
                                 radiance_level(np.concatenate(covered)))
        for i, image in images.items():
            t = mi.TensorXf(image)
            self.targets[i] = (dr.log(1.0 + t / self.loss_c) if cfg.loss == "log_l1" else t)
        self._init_optimizer(self.levels[0])
        self.rng = np.random.default_rng(cfg.seed)
        self.queue: list[int] = []
        self.iterations = 0
        self.renders = 0
        self.curve: list[dict] = []
        self.setup_seconds = time.perf_counter() - self.t_start

    def _build_scenes(self, names: list[str]) -> None:
        """The shape with the material's BSDF (constant bitmaps at the final resolution),
        the keys of its bitmaps, and one scene per distinct light set of the train frames."""
        mi, cfg, R = self.mi, self.cfg, self.final_resolution
        init = {"albedo": np.full((R, R, 3), cfg.init["albedo"], np.float32),
                "roughness": np.full((R, R, 1), cfg.init["roughness"], np.float32),
                "normal": torch.tensor([0.0, 0.0, 1.0]).expand(R, R, 3).contiguous()}
        maps = {k: v for k, v in init.items() if k in names + ["normal"]}
        bsdf = ms.material_bsdf(mi, maps, self.material)
        mesh = self.ds.load_mesh()
        self.shape = ms.mitsuba_mesh(mi, mesh, bsdf)
        self.points = ms.scene_points(mesh, [lt for fr in self.ds.frames for lt in fr.lights])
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
        self.scenes: dict[str, object] = {}
        for i in self.train_ids:
            key = _light_key(self.ds.frames[i].lights)
            if key not in self.scenes:
                d = {"type": "scene", "shape": self.shape}
                for k, lt in enumerate(self.ds.frames[i].lights):
                    d[f"light{k}"] = ms.emitter_dict(lt, mi)
                self.scenes[key] = mi.load_dict(d)

    def _init_optimizer(self, r: int) -> None:
        """Adam on the constant initial parameters at ``r x r``."""
        mi, cfg = self.mi, self.cfg
        self.opt = mi.ad.Adam(lr=cfg.lr, mask_updates=cfg.mask_updates)
        self._operators: dict[tuple[int, int], tuple[list, list]] = {}
        self.opt["albedo"] = mi.TensorXf(np.full((r, r, 3), cfg.init["albedo"], np.float32))
        self.opt["roughness"] = mi.TensorXf(np.full((r, r, 1), cfg.init["roughness"], np.float32))
        self.opt["slope"] = mi.TensorXf(np.zeros((r, r, 2), np.float32))

    # -- parameters -----------------------------------------------------------------
    def _upsampled(self, name: str):
        """Parameter ``name`` bilinearly resampled to the bitmaps' (final) resolution,
        differentiably (gathers with fixed weights; the identity at the final level)."""
        mi, dr = self.mi, self.dr
        t = self.opt[name]
        r, R, C = int(t.shape[0]), self.final_resolution, int(t.shape[2])
        if r == R:
            return t
        key = (r, C)
        if key not in self._operators:
            idx, w = _bilinear_operator(r, R, C)
            self._operators[key] = ([mi.UInt32(x) for x in idx], [mi.Float(x) for x in w])
        idx, w = self._operators[key]
        out = w[0] * dr.gather(mi.Float, t.array, idx[0])
        for k in range(1, 4):
            out += w[k] * dr.gather(mi.Float, t.array, idx[k])
        return mi.TensorXf(out, shape=(R, R, C))

    def _apply(self) -> None:
        """Write the parameters into the BSDF's bitmaps (an AD graph from the
        parameters to the bitmaps, rebuilt before every render). The bitmaps stay at
        the final resolution through the coarse-to-fine schedule (the coarse parameters
        are upsampled into them), so Dr.Jit compiles each scene's kernels once."""
        mi, dr, p = self.mi, self.dr, self.params
        if self.key["albedo"]:
            p[self.key["albedo"]] = self._upsampled("albedo")
        if self.key["roughness"]:
            p[self.key["roughness"]] = dr.square(self._upsampled("roughness"))
        s = self._upsampled("slope")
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
            self.sensors[i] = self.mi.load_dict(ms.sensor_dict(
                self.mi, self.ds.frames[i].camera, self.cfg.spp, self.cfg.seed,
                points=self.points))
        return self.sensors[i]

    def _set_lr(self, progress: float) -> None:
        cfg, f = self.cfg, self.cfg.lr_final_factor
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
                diff = dr.abs(dr.log(1.0 + dr.maximum(img, 0.0) / self.loss_c)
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
    cams = [dataset.frames[i].camera for i in frame_ids]
    jobs = [ms.RenderJob(k, list(dataset.frames[i].lights)) for k, i in enumerate(frame_ids)]
    return ms.render_frames(dataset.load_mesh(), dict(maps), dataset.material, cams, jobs, spp,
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
               well: torch.Tensor | None = None, lobe_well: torch.Tensor | None = None
               ) -> dict[str, float]:
    """Map errors of ``maps`` against the dataset's true maps (``{}`` without them):
    :func:`invrender.fit.metrics.map_errors` (height excluded: the baseline has none),
    with ``_well`` variants over ``well`` (``[R, R]`` bool at the true resolution), the
    lobe's (roughness) over ``lobe_well`` where given, as invrender scores its own."""
    from invrender.fit.metrics import map_errors

    spec = dataset.material.spec
    true = dataset.load_maps([p.name for p in spec.params] + ["normal"])
    if true is None:
        return {}
    masks = {"_well": well} if well is not None else None
    lobe = {"_well": lobe_well} if lobe_well is not None and well is not None else None
    return map_errors({k: v for k, v in maps.items() if k != "height"}, true, spec,
                      dataset.height_scale, masks, lobe)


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
                well_mask: str | Path | None = None, log=print,
                lobe_mask: str | Path | None = None) -> dict:
    """Fit, write ``<out>/maps``, ``<out>/metrics.json`` (``_well`` on the masks); the metrics."""
    ds, out = read_dataset(dataset_dir), Path(out)
    ds = resolve_film(ds, ds.load_mesh())[0]  # the film invrender's fit models too
    fit = MitsubaFit(ds, cfg)
    seconds = fit.run(log=log)
    t_eval = time.perf_counter()
    maps = fit.maps()
    well = load_well_mask(well_mask, fit.final_resolution) if well_mask else None
    lobe = load_well_mask(lobe_mask, fit.final_resolution) if lobe_mask else None
    metrics: dict = dict(score_maps(ds, maps, well, lobe))
    metrics["psnr_train"] = image_psnr(ds, maps, fit.train_ids, cfg.test_spp)
    metrics["psnr_test"] = image_psnr(ds, maps, fit.test_ids, cfg.test_spp)
    metrics.update({
        "method": "mitsuba_ad", "fit_seconds": round(seconds, 2),
        "setup_seconds": round(fit.setup_seconds, 2), "iterations": fit.iterations,
        "renders": fit.renders, "resolution": fit.final_resolution, "loss_scale": fit.loss_c,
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
    """``python -m invrender.bench.mitsuba_fit DATASET --out DIR --seconds 60``: one
    option per :class:`BaselineConfig` field (``--frames-per-step``, ``--level-at
    0.1,0.25``, ``--mask-updates``, ...), plus ``--well-mask`` and ``--lobe-mask``."""
    ap = argparse.ArgumentParser(prog="invrender bench mitsuba_fit",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("dataset", help="dataset folder (transforms.json)")
    ap.add_argument("--out", required=True, help="output folder (maps/, metrics.json)")
    ap.add_argument("--well-mask", help="confidence image whose texels > 0.5 are scored "
                    "as well observed (e.g. an invrender fit's maps/confidence.png)")
    ap.add_argument("--lobe-mask", help="the same for the lobe parameters (roughness), as "
                    "invrender scores its own (an invrender fit's maps/lobe_confidence.png)")
    defaults = BaselineConfig()
    for f in fields(BaselineConfig):
        if f.name == "init":
            continue
        flag, value = "--" + f.name.replace("_", "-"), getattr(defaults, f.name)
        if isinstance(value, bool):
            ap.add_argument(flag, action="store_true", default=value)
        elif isinstance(value, tuple):
            ap.add_argument(flag, default=",".join(f"{x:g}" for x in value),
                            help="comma-separated numbers")
        else:
            ap.add_argument(flag, type=type(value), default=value, help=f"default {value}")
    args = vars(ap.parse_args(argv))
    dataset, out, well, lobe = (args.pop(k) for k in ("dataset", "out", "well_mask", "lobe_mask"))
    args["level_at"] = tuple(float(x) for x in args["level_at"].split(",") if x.strip())
    try:
        fit_dataset(dataset, out, BaselineConfig(**args), well, lobe_mask=lobe)
    except InvrenderError as e:
        print(f"error: {e}")
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
