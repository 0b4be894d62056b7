"""The deferred fit: rasterize each camera once, then optimise the maps with Adam.

All frames seen from one camera share that camera's G-buffer. With the geometry and the
cameras fixed (the default) nothing is re-rasterized during the fit; with
``fit.geometry.refine_cameras`` or ``refine_vertices`` every step rasterizes the train
cameras again (:mod:`invrender.fit.geometry`). Before the first step the train G-buffers
give each texel's observation statistics (:mod:`invrender.fit.observation`): they set the
map resolution when the dataset does not, how much detail each region may take, where
the priors act, and the rate for the pixel batches (:func:`batch_rate_scale`).

Stopping: at convergence (the smoothed loss improves by less than ``fit.stop.tolerance``
over ``patience`` steps), at ``fit.stop.time_budget_s`` wall seconds from the start of
the fit, or at ``max_steps``. The rate's schedule runs over steps planned once from the
measured seconds per step (kept in the checkpoint), so a resumed fit repeats an
uninterrupted one exactly.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from functools import cached_property
from pathlib import Path

import torch

from invrender.config import FitConfig
from invrender.data.dataset import Dataset
from invrender.errors import InvrenderError, first_line
from invrender.fit.adam import Adam
from invrender.fit.film import resolve_film
from invrender.fit.forward import (
    PixelBatch,
    dark_lights,
    pixel_batches,
    render_fixed,
    with_lit_entries,
)
from invrender.fit.frames import FrameSet, group_by_camera, masked_psnr, rasterize_frames
from invrender.fit.geometry import GeometryParams
from invrender.fit.lobe_hold import LobeHold
from invrender.fit.losses import TargetLoss, loss_scale, radiance_level
from invrender.fit.metrics import constrained_texels, map_errors, resample_maps
from invrender.fit.observation import (
    choose_resolution,
    level_masks,
    lobe_sensitivity,
    observe,
)
from invrender.fit.outputs import (
    camera_rows,
    run_info,
    save_maps,
    write_curve,
    write_observation,
)
from invrender.fit.params import MaterialParams
from invrender.fit.plan import (
    fit_plan,
    height_held,
    lobe_held,
    lobe_unconstrained,
    native_plan,
    use_lit_entries,
    write_plan,
)
from invrender.fit.priors import odd_even_penalty, odd_even_runs, prior_weights, weak_data_prior
from invrender.fit.refine import RefinePath
from invrender.fit.relief import relief_lookup, relief_plan
from invrender.fit.schedule import ANNEAL_ABOVE, ANNEAL_WINDOWS, Anneal, batch_rate_scale, cosine
from invrender.io import atomic_path, write_json
from invrender.mapping.metric import texel_metric
from invrender.render.compile import BackgroundKernel, compile_plan
from invrender.render.core import Kernel, eager_kernel, texel_table
from invrender.render.visibility import occluder_for
from invrender.scene.mesh import save_obj

__all__ = ["Fitter", "resolve_device"]


def resolve_device(name: str) -> torch.device:
    """The torch device ``fit.device`` names; a one-line error where it does not exist."""
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise InvrenderError(f"fit.device is {name!r} but this torch has no CUDA device; "
                                 "use fit.device=cpu")
        idx = int(name[5:]) if ":" in name else 0
        if idx >= torch.cuda.device_count():
            raise InvrenderError(f"fit.device is {name!r} but only {torch.cuda.device_count()}"
                                 " CUDA device(s) exist")
    return torch.device(name)


class Fitter:
    """Fits maps to a dataset; writes ``maps/``, ``metrics.json``, ``curve.csv`` and
    ``checkpoints/`` under ``out_dir``.

    Args:
        resolution: the maps' ``(H, W)`` (default: ``fit.map_resolution``, else the
            dataset's true maps', else chosen from the sampling density).
    """

    def __init__(self, dataset: Dataset, cfg: FitConfig, out_dir: Path,
                 resolution: tuple[int, int] | None = None):
        self.t_start = time.perf_counter()
        self.cfg, self.out_dir = cfg, Path(out_dir)
        self.device = resolve_device(cfg.device)
        self.material, self.spec = dataset.material, dataset.material.spec
        mesh_cpu = dataset.load_mesh()
        dataset.check_height_scale(mesh_cpu)
        self.dataset, self.film = resolve_film(dataset, mesh_cpu)  # the images' film filter
        dataset = self.dataset
        self.mesh = mesh_cpu.to(self.device)
        true = dataset.load_maps([p.name for p in self.spec.params] + ["height", "normal"])
        self.true = None if true is None else {k: v.to(self.device) for k, v in true.items()}
        settings = cfg.render
        self.occlusion = occluder_for(mesh_cpu, settings.shadows)
        self.refining = cfg.geometry.refine_cameras or cfg.geometry.refine_vertices
        train = rasterize_frames(dataset, self.mesh, dataset.split["train"], settings.supersample,
                                 settings.tangent_frame)
        if train is None or train.batch.num_samples == 0:
            raise InvrenderError(f"{dataset.root}: no train frame sees the mesh; check the "
                                 "cameras' transform_matrix (OpenGL axes: the camera looks "
                                 "down -z) and the split")
        self.resolution = self._resolution(resolution, train.batch)
        self.train = train.prepare(self.resolution, settings, self.occlusion, self.refining)
        level = radiance_level(self.train.batch.targets[self.train.batch.frame_valid > 0])
        self.radiance_level, self.loss_scale = level, loss_scale(  # exposure and noise
            cfg.loss.relative_scale, cfg.loss.noise_multiple, dataset.noise_rms, level)
        self.test_cameras = len(group_by_camera(dataset, dataset.split["test"]))
        self.observation = observe(self.train.batch, self.train.fixed, self.resolution,
                                   cfg.priors.confidence_pixels)
        if not bool(self.observation.observed.any()):
            raise InvrenderError(f"{dataset.root}: no train frame lights the surface its "
                                 "cameras see (every light is behind it or shadowed); check "
                                 "the lights' positions")
        self.height_reason = height_held(dataset.flat, cfg.skip)
        self.lobe_reason = lobe_held(self.material, cfg.skip)
        self.dark_lights = dark_lights(self.train.batch)
        self._init_params(mesh_cpu, dataset)
        self.relief, self.relief_reason = relief_plan(cfg.relief, dataset.surface,
                                                      dataset.height_scale)
        self.train = self._with_relief(self.train)
        self.rasterizations = self.train.cameras + self.test_cameras
        self.refine = RefinePath(self, dataset) if self.refining else None
        self._init_optimizer()
        self._loss_cache: dict[int, tuple] = {}
        self.native, self.native_why = native_plan(self)
        self.batches = self._pixel_batches()
        self.batch_pixels = self.observation.batch_pixels(len(self.batches))
        self.lr = cfg.optim.lr * batch_rate_scale(self.batch_pixels, len(self.batches),
                                                  cfg.optim.lr_reference_pixels)
        self.kernel: Kernel | None = None  # the steps' shading kernel (run()); None: native
        self.compile_plan, self.stop_reason = "", ""  # set by run() (compiled or why not)
        self.hold = LobeHold()
        self.compiled_from_step: int | None = None
        self.step, self.planned_steps, self.elapsed = 0, 0, 0.0
        self.anneal: Anneal | None = None  # started by a plateau at a high rate
        self.setup_seconds = time.perf_counter() - self.t_start
        self.curve_rows: list[dict] = []
        self.losses: list[float] = []

    # -- set-up ---------------------------------------------------------------------
    def _resolution(self, given: tuple[int, int] | None, batch) -> tuple[int, int]:
        if given is not None:
            return tuple(given)
        if self.cfg.map_resolution > 0:
            return (self.cfg.map_resolution, self.cfg.map_resolution)
        if self.true is not None:
            return tuple(self.true["normal"].shape[:2])
        r = choose_resolution(batch)
        return (r, r)

    def _init_params(self, mesh_cpu, dataset: Dataset) -> None:
        cfg = self.cfg
        metric = texel_metric(mesh_cpu, self.resolution, cfg.render.tangent_frame)
        self.metric = metric
        self.odd_even_runs = odd_even_runs(metric.to(self.device))
        hs = dataset.height_scale
        if hs <= 0:  # no declared height: fit one at a nominal scale for the normal map
            hs = 0.01 * max(mesh_cpu.uv_scale())
        self.height_scale = hs
        self.uv_scale = mesh_cpu.uv_scale()
        obs = self.observation
        masks = (level_masks(obs.pixels, cfg.pyramid_levels)
                 if cfg.priors.adaptive_resolution else None)
        torch.manual_seed(cfg.seed)
        self.params = MaterialParams(self.spec, self.resolution, cfg.pyramid_levels, hs,
                                     metric, dict(cfg.init.values), masks, self.device)
        kappa = cfg.priors.confidence_pixels
        self.observations = float(self.train.batch.frame_valid.sum())
        informative = None
        if self.spec.lobe_params:
            if self.lobe_reason:  # the lobe is off: nothing to measure
                conf = informative = torch.zeros_like(obs.confidence)
            else:
                with torch.no_grad():
                    start = self.train.fixed.look_up(texel_table(self.params(), self.spec))
                s = lobe_sensitivity(self.train.batch, self.train.fixed, start, self.material,
                                     self.resolution, self.loss_scale)
                informative = 1.0 - torch.exp(-s / kappa)
                conf = informative * obs.confidence
                self.lobe_reason = lobe_unconstrained(conf, cfg.skip)
                if cfg.priors.adaptive_resolution:  # the lobe resolved where seen
                    masks = level_masks(obs.pixels * informative, cfg.pyramid_levels)
                    self.params.set_masks([p.name for p in self.spec.lobe_params], masks)
            self.observation = replace(obs, lobe_confidence=conf)
        self.prior_weights = prior_weights(obs, informative, kappa,
                                           cfg.priors.ambiguity_weight)
        held = [p.name for p in self.spec.lobe_params] if self.lobe_reason else []
        self.params.freeze(held + (["height"] if self.height_reason else []))

    def _with_relief(self, fs: FrameSet) -> FrameSet:
        """``fs`` with the parallax-aware lookups where :attr:`relief` is on."""
        if self.relief == "off":
            return fs
        r = self.cfg.render
        lookup = relief_lookup(fs.batch.uv, fs.batch.uv_grad, fs.batch.sample_pixel,
                               self.metric, self.height_scale, self.relief, r.relief, r.texture)
        return replace(fs, fixed=replace(fs.fixed, relief=lookup))

    def _init_optimizer(self) -> None:
        cfg = self.cfg
        groups = [{"params": self.params.trainable("height"), "factor": 1.0}]
        for p in self.spec.params:
            group = {"params": self.params.trainable(p.name), "factor": 1.0}
            if p.lobe:
                group.update(factor=cfg.optim.lobe_lr_factor, delay=cfg.optim.lobe_delay)
            groups.append(group)
        groups = [g for g in groups if g["params"]]  # frozen maps: nothing to move
        if self.refine is not None:
            geo = [t for t in self.refine.geometry.parameters() if t.requires_grad]
            groups.append({"params": geo, "factor": cfg.geometry.lr / max(cfg.optim.lr, 1e-12)})
        self.opt = Adam(groups, lr=cfg.optim.lr)

    def _pixel_batches(self) -> list[PixelBatch]:
        """The train pixels in batches of about ``fit.optim.samples_per_step`` shaded
        samples (none: every step shades them all)."""
        limit = self.cfg.optim.samples_per_step
        fixed = self.train.fixed
        if self.refining:
            self.lit_plan = (False, "the geometry is refined: the tables change every step")
            return []
        shaded = fixed.table_entries  # lit entries or not, the same batches: the same steps
        self.lit_plan = use_lit_entries(fixed, self.cfg.skip, self.native)
        lit = self.lit_plan[0]
        if limit <= 0 or shaded <= limit:
            return [PixelBatch(with_lit_entries(fixed), self.train.batch.targets,
                               self.train.batch.frame_valid)] if lit else []
        count = min(math.ceil(shaded / limit), self.train.batch.num_pixels)
        return pixel_batches(self.train.batch, fixed, count, self.cfg.seed, lit)

    def _loss_terms(self, batch: PixelBatch) -> tuple[TargetLoss, torch.Tensor, float]:
        """The data term's parts for ``batch``, made at its first step: the loss against
        its targets, the ``[P, F, 1]`` valid mask and the normaliser (valid × 3)."""
        cached = self._loss_cache.get(id(batch))
        if cached is None or cached[0] is not batch:
            valid = batch.frame_valid[..., None]
            cached = (batch, TargetLoss(batch.targets, self.cfg.loss.kind, self.loss_scale),
                      valid, float(valid.sum()) * 3)
            self._loss_cache[id(batch)] = cached
        return cached[1:]

    def _batch_now(self) -> PixelBatch:
        """This step's pixel batch: every batch once per epoch, in an order drawn from
        the seed and the epoch (so a resumed fit repeats an uninterrupted one); all the
        train pixels without batches."""
        if not self.batches:
            return self.train.pixels
        n = len(self.batches)
        epoch, k = divmod(self.step, n)
        gen = torch.Generator().manual_seed(self.cfg.seed * 1_000_003 + epoch)
        return self.batches[int(torch.randperm(n, generator=gen)[k])]

    @cached_property
    def test(self) -> FrameSet | None:
        """The held-out frames, rasterized and prepared on first use (the fit itself
        never reads them, so the set-up does not wait for them)."""
        raster = rasterize_frames(self.dataset, self.mesh, self.dataset.split["test"],
                                  self.cfg.render.supersample, self.cfg.render.tangent_frame)
        return None if raster is None else self._with_relief(raster.prepare(
            self.resolution, self.cfg.render, self.occlusion, self.refining))

    @cached_property
    def constrained(self) -> torch.Tensor | None:
        """Lobe-constrained texels at the true maps' resolution (None without them);
        computed on first use, by the scores."""
        if self.true is None:
            return None
        true_here = resample_maps(self.true, self.resolution)
        mask = constrained_texels(self.train.fixed, self.train.batch.uv, true_here, self.material)
        size = tuple(self.true["normal"].shape[:2])
        if tuple(mask.shape) != size:
            mask = resample_maps({"m": mask[..., None].float()}, size)["m"][..., 0] > 0.5
        return mask

    @property
    def geometry(self) -> GeometryParams | None:
        return None if self.refine is None else self.refine.geometry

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
        state = {"step": self.step, "planned_steps": self.planned_steps,
                 "elapsed": self.elapsed, "params": self.params.state_dict(),
                 "opt": self.opt.state_dict(), "curve": self.curve_rows,
                 "losses": self.losses, "rasterizations": self.rasterizations,
                 "compiled_from_step": self.compiled_from_step, "hold": self.hold.state_dict(),
                 "anneal": self.anneal.state_dict() if self.anneal else None}
        if self.geometry is not None:
            state["geometry"] = self.geometry.state_dict()
        with atomic_path(self.checkpoint_path) as tmp:
            torch.save(state, tmp)

    def load_checkpoint(self) -> bool:
        if not self.checkpoint_path.is_file():
            return False
        try:
            state = torch.load(self.checkpoint_path, map_location=self.device,
                               weights_only=True)  # tensors and plain data: no pickled code
            self.params.load_state_dict(state["params"])
            if self.geometry is not None:
                self.geometry.load_state_dict(state["geometry"])
            self.opt.load_state_dict(state["opt"])
            self.step, self.planned_steps = int(state["step"]), int(state["planned_steps"])
            self.elapsed = float(state["elapsed"])
            self.curve_rows, self.losses = list(state["curve"]), list(state["losses"])
            self.rasterizations = int(state["rasterizations"])
            self.compiled_from_step = state.get("compiled_from_step")
            self.hold.load_state_dict(state.get("hold", {}))
            self.anneal = Anneal.from_state(state.get("anneal"))
        except Exception as e:
            why = first_line(e, 200)
            raise InvrenderError(f"cannot resume from {self.checkpoint_path}: it is damaged or "
                                 f"from another version ({why}); start again with --overwrite"
                                 ) from None
        return True

    # -- the objective --------------------------------------------------------------
    def render(self, fs: FrameSet, maps: dict[str, torch.Tensor],
               kernel: Kernel | None = None) -> torch.Tensor:
        """``[P, F, 3]`` radiance of a frame set's covered pixels (eager shading unless a
        ``kernel`` is given: the train loss uses the compiled one)."""
        return render_fixed(texel_table(maps, self.spec), fs.fixed, self.material, kernel,
                            maps["height"])

    def loss(self, maps: dict[str, torch.Tensor]) -> torch.Tensor:
        cfg = self.cfg
        if self.refine is not None:
            loss = self.refine.loss(maps)
        else:
            batch = self._batch_now()
            pred = render_fixed(texel_table(maps, self.spec), batch.fixed, self.material,
                                self.kernel, maps["height"])
            target, valid, count = self._loss_terms(batch)
            loss = (target(pred) * valid).sum() / count
        if cfg.priors.height_smoothness > 0:
            loss = loss + cfg.priors.height_smoothness * odd_even_penalty(
                maps["height"], self.odd_even_runs)
        if cfg.priors.weak_weight > 0:
            loss = loss + cfg.priors.weak_weight * weak_data_prior(
                maps, self.spec, self.prior_weights, self.observations)
        return loss

    # -- scores ---------------------------------------------------------------------
    def score_masks(self) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """At the true maps' resolution: ``_well`` (confidence > 0.5) for every map, and
        for the lobe parameters ``_well`` from their own confidence and ``_constrained``
        (the true maps' highlights are seen, :func:`constrained_texels`)."""
        size = tuple(self.true["normal"].shape[:2])
        obs = self.observation

        def well(c: torch.Tensor) -> torch.Tensor:
            return resample_maps({"c": c[..., None]}, size)["c"][..., 0] > 0.5

        lobe = {}
        if self.spec.lobe_params:
            lobe["_well"] = well(obs.lobe_confidence)
            if self.constrained is not None:
                lobe["_constrained"] = self.constrained
        return {"_well": well(obs.confidence)}, lobe

    def evaluate(self, with_images: bool = True) -> dict:
        with torch.no_grad():
            maps = self.params()
            out: dict = {}
            if self.true is not None:
                out.update(map_errors(maps, self.true, self.spec, self.height_scale,
                                      *self.score_masks()))
            if with_images:
                out.update(self.image_scores(maps, ""))
        return out

    def image_scores(self, maps: dict[str, torch.Tensor], suffix: str) -> dict[str, float]:
        """``psnr_train<suffix>`` / ``psnr_test<suffix>`` of ``maps``."""
        if self.refine is not None:
            return self.refine.image_scores(maps, suffix)
        out = {}
        for name, fs in (("train", self.train), ("test", self.test)):
            if fs is not None:
                out[f"psnr_{name}{suffix}"] = masked_psnr(self.render(fs, maps), fs)
        return out

    # -- optimisation ---------------------------------------------------------------
    def _progress(self) -> float:
        """Fraction of the planned schedule done: 0 at the first step, 1 at the last."""
        return self.step / max((self.planned_steps or self.cfg.stop.max_steps) - 1, 1)

    def _rate(self) -> float:
        """The schedule's rate now: the cosine over the plan, or the anneal's."""
        if self.anneal is not None:
            return self.anneal.rate(self.step)
        return cosine(self._progress(), self.lr, self.cfg.optim.lr_final_factor)

    def _set_lr(self) -> None:
        o = self.cfg.optim
        self.params.unlock(self._progress(), o.coarse_to_fine)
        released = self.hold.released(self)
        rate = self._rate()
        for group in self.opt.param_groups:
            held = "delay" in group and group["delay"] > 0 and not released
            group["lr"] = 0.0 if held else group["factor"] * rate

    def _plan(self, wall: float) -> None:
        """The step count the schedule runs over: ``max_steps`` without a time budget;
        with one, the steps that fit in the budget at the recent seconds per step (the
        median of the last 10, so one slow step such as the lobe search does not shorten
        the plan), planned at step 4 and revised every 10 steps (so a compiled kernel
        taking over, or a machine that slows down, moves the schedule's end with it)."""
        stop = self.cfg.stop
        if stop.time_budget_s <= 0:
            self.planned_steps = stop.max_steps
            return
        if self.step < 4 or (self.planned_steps and self.step % 10):
            return
        rows = self.curve_rows[-11:]
        seconds = [r["seconds"] for r in rows]
        durations = sorted(b - a for a, b in zip(seconds[:-1], seconds[1:], strict=True))
        per_step = max(durations[len(durations) // 2], 1e-6)  # the median: not the search
        left = stop.time_budget_s - wall
        self.planned_steps = int(min(stop.max_steps, self.step + max(left, 0.0) / per_step))
        self.planned_steps = max(self.planned_steps, self.step)

    def _should_stop(self, wall: float) -> str:
        stop = self.cfg.stop
        if self.step >= stop.max_steps:
            return "max_steps"
        if self.anneal is not None and self.step >= self.anneal.end:
            return "converged"
        if self.planned_steps and self.step >= self.planned_steps:
            return "time_budget"
        if stop.time_budget_s > 0 and wall > 1.05 * stop.time_budget_s and self.step >= 4:
            return "time_budget (hard limit)"
        n = stop.patience
        # the whole window must follow the settling phase: the loss is flat while the
        # lobe is held, and the lobe search runs at its end
        total = max((self.planned_steps or stop.max_steps) - 1, 1)
        held = self.hold.release_step
        held = self.cfg.optim.lobe_delay * total if held is None else held
        settled = max(self.cfg.optim.coarse_to_fine * total, held)
        if stop.tolerance > 0 and len(self.losses) >= 2 * n and self.step - 2 * n > settled:
            recent = sum(self.losses[-n:]) / n
            before = sum(self.losses[-2 * n:-n]) / n
            if before - recent < stop.tolerance * abs(before):
                return self._on_plateau()
        return ""

    def _on_plateau(self) -> str:
        """A plateau: "converged" where the rate is near its final value, or where the
        plan ends within an anneal anyway; else an anneal starts
        (:mod:`invrender.fit.schedule`) and the fit goes on."""
        if self.anneal is not None:  # annealing: it ends at its own step
            return ""
        o, n = self.cfg.optim, ANNEAL_WINDOWS * self.cfg.stop.patience
        rate, final = self._rate(), self.lr * o.lr_final_factor
        left = (self.planned_steps or self.cfg.stop.max_steps) - self.step
        if rate <= ANNEAL_ABOVE * final or left <= n:
            return "converged"
        self.anneal = Anneal(self.step, n, rate, final)
        return ""

    def _one_step(self) -> float:
        self.hold.before_step(self)
        self._set_lr()
        self.opt.zero_grad(set_to_none=True)
        maps = self.params()
        loss = self.loss(maps)
        if not torch.isfinite(loss):
            if self.step == 0:  # the images are checked finite: the model or its inputs
                raise InvrenderError(f"the loss is {float(loss.detach())} at the first step, "
                                     "before any update: the forward model is not finite "
                                     "for this dataset; check its lights, material "
                                     "constants and height_scale")
            raise InvrenderError(f"the loss became {float(loss.detach())} at step "
                                 f"{self.step}; lower fit.optim.lr")
        loss.backward()
        self.opt.step()
        self.step += 1
        k = self.kernel
        if (self.compiled_from_step is None and isinstance(k, BackgroundKernel)
                and k.compiled_from is not None):
            self.compiled_from_step = self.step
        return float(loss.detach())

    def run(self, resume: bool = False, progress: bool = True) -> dict:
        cfg = self.cfg
        resumed = resume and self.load_checkpoint()
        if cfg.stop.time_budget_s <= 0:  # a step-count schedule: the config's, always
            self.planned_steps = cfg.stop.max_steps
        if resumed:
            print(f"[fit] resumed at step {self.step}/{self.planned_steps or cfg.stop.max_steps}")
        switched = self.compiled_from_step is not None
        self.compile_plan = compile_plan(cfg, self.setup_seconds, self.refine is not None,
                                         switched, self.native)
        for line in write_plan(self.out_dir / "plan.json", fit_plan(self)):
            print(line)
        if self.compile_plan == "compiled":
            # compiles in the background while the first steps shade eagerly; a fit
            # resumed after the switch compiles first, to repeat the run's numerics
            self.kernel = BackgroundKernel(blocking=switched)
        elif not self.native:
            self.kernel = eager_kernel
        t_run = time.perf_counter() - self.elapsed  # elapsed counts the set-up once
        if not resume or self.step == 0:
            t_run = self.t_start
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=cfg.stop.max_steps, initial=self.step, desc="fit", unit="step",
                       dynamic_ncols=True, mininterval=1.0)
        while True:
            self.stop_reason = self._should_stop(time.perf_counter() - t_run)
            if self.stop_reason:
                break
            loss = self._one_step()
            self.elapsed = time.perf_counter() - t_run
            self.losses.append(loss)
            row = {"step": self.step, "seconds": round(self.elapsed, 3), "loss": loss}
            if self.step % cfg.eval_every == 0:
                row.update(self.evaluate(with_images=False))
            self.curve_rows.append(row)
            self._plan(self.elapsed)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{loss:.5f}")
            if self.step % cfg.checkpoint_every == 0:
                self.save_checkpoint()
                write_curve(self.out_dir / "curve.csv", self.curve_rows)
        if bar is not None:
            bar.close()
        self.save_checkpoint()
        metrics = self.finish()
        if isinstance(self.kernel, BackgroundKernel):  # a short fit can end mid-compilation
            self.kernel.close()
        return metrics

    # -- outputs --------------------------------------------------------------------
    def save_geometry(self) -> None:
        """``mesh.obj`` (refined vertices) and ``cameras.json`` (refined train and
        held-out camera poses, per frame) next to the maps."""
        assert self.geometry is not None
        if self.cfg.geometry.refine_vertices:
            save_obj(self.geometry.refined_mesh(), self.out_dir / "mesh.obj")
        with torch.no_grad():
            rows = camera_rows(self.dataset, self.camera_groups, self.geometry)
        write_json(self.out_dir / "cameras.json", {"frames": rows})

    def finish(self) -> dict:
        with torch.no_grad():
            maps = self.params()
        save_maps(self.out_dir / "maps", maps, self.spec)
        write_observation(self.out_dir / "maps", self.observation, self.constrained)
        aligned = self.refine.align_test_cameras(maps) if self.refine is not None else {}
        metrics = self.evaluate(with_images=True)
        metrics.update(aligned)
        if self.true is not None:
            with torch.no_grad():
                true_here = resample_maps(self.true, self.resolution)
                metrics.update(self.image_scores(true_here, "_true_maps"))
        if self.geometry is not None:
            self.save_geometry()
            metrics.update({k: round(v, 6) for k, v in self.geometry.pose_change().items()})
        metrics.update(run_info(self))
        write_json(self.out_dir / "metrics.json", metrics)
        write_curve(self.out_dir / "curve.csv", self.curve_rows)
        return metrics
